"""The plant's judgement of its conditions before it flies: the true airframe (with the mismatch) and the faults
against that airframe and the sensors. ``python -m plant``, the plant's conditions check and the tools' mission
check all call these, so a condition refused by one is refused by all."""

from __future__ import annotations

from typing import TYPE_CHECKING

from plant.dynamics.airframe import Airframe, load_airframe
from plant.faults.injector import FaultInjector
from plant.sensors.sensors import SensorSuite

if TYPE_CHECKING:
    from plant.config import PlantConfig


def build_airframe(cfg: PlantConfig) -> Airframe:
    """The true airframe with the conditions' mismatch scales applied."""
    base = load_airframe(cfg.airframe)
    m = cfg.mismatch
    if (m.mass_scale, m.drag_scale, m.thrust_scale) == (1.0, 1.0, 1.0):
        return base
    return base.model_copy(
        update={
            "mass_kg": base.mass_kg * m.mass_scale,
            "inertia_kgm2": tuple(i * m.mass_scale for i in base.inertia_kgm2),
            "drag_lin_n_per_mps": tuple(d * m.drag_scale for d in base.drag_lin_n_per_mps),
            "drag_quad_n_per_mps2": tuple(d * m.drag_scale for d in base.drag_quad_n_per_mps2),
            "thrust_coeff_n_per_radps2": base.thrust_coeff_n_per_radps2 * m.thrust_scale,
        }
    )


def check_faults(cfg: PlantConfig, airframe: Airframe) -> None:
    """Faults that need the airframe or the sensors to be judged (a rotor index, a disabled sensor)."""
    injector = FaultInjector(cfg.faults, n_rotors=len(airframe.rotors), seed=cfg.seed, sensors_cfg=cfg.sensors)
    injector.wrap_sensors(SensorSuite(cfg.sensors, seed=cfg.seed))
