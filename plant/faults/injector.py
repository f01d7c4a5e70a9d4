"""The faults of one plant run, tied to the sim: schedule edges -> link shims, sensor filters, wind, motors
and the attitude loop, plus an event (MCAP log + STATUSTEXT) for every start and end.

``PlantSim`` calls ``update`` once per physics step (the first Offboard engagement places the ``after:
offboard`` windows), ``attitude_mode`` at every 100 Hz tick and ``motors`` before every physics step. With no
faults configured nothing is wrapped and each hook is one attribute test.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from plant.faults.config import LINK_KINDS
from plant.faults.link import IN, OUT, LinkShim
from plant.faults.schedule import Schedule, ScheduledFault, Transition
from plant.faults.sensors import FaultySensors
from plant.sensors.sensors import SensorsConfig

RUN, SKIP = "run", "skip"  # attitude_mode: run the flight stack this tick / skip it (its outputs held)
_SENSOR_KINDS = ("sensor_dropout", "sensor_bias", "sensor_outliers")


def _gust_shape(shape: str, frac: float) -> float:
    """0..1 profile of a gust over its window (frac 0 at the start, 1 at the end)."""
    if shape == "step":
        return 1.0
    if shape == "triangle":
        return 1.0 - abs(2.0 * frac - 1.0)
    return 0.5 * (1.0 - math.cos(2.0 * math.pi * frac))  # one_minus_cosine: the standard discrete gust


class GustWind:
    """The wind model plus every ``wind_gust`` fault's pulse; the model's other attributes pass through."""

    def __init__(self, base: Any, gusts: list[ScheduledFault]) -> None:
        self.base = base
        self.gusts = gusts

    def __getattr__(self, name: str) -> Any:
        return getattr(self.base, name)

    def gust_pulse_ned_mps(self, t_s: float) -> np.ndarray:
        t_us = round(t_s * 1e6)
        out = np.zeros(3)
        for sf in self.gusts:
            if sf.covers(t_us):
                f = sf.fault
                d = np.asarray(f.direction_ned, dtype=float)
                out += f.peak_mps * _gust_shape(f.shape, sf.fraction(t_us)) * d / np.linalg.norm(d)
        return out

    def velocity_ned_mps(self, t_s: float) -> np.ndarray:
        return self.base.velocity_ned_mps(t_s) + self.gust_pulse_ned_mps(t_s)


class FaultInjector:
    def __init__(self, faults: Sequence[Any], *, n_rotors: int, seed: int, sensors_cfg: SensorsConfig) -> None:
        for i, f in enumerate(faults):
            if f.kind == "weak_motor" and f.rotor >= n_rotors:
                raise ValueError(f"faults: #{i} weak_motor: rotor {f.rotor}: the airframe has {n_rotors} rotors "
                                 f"(0..{n_rotors - 1})")
        self.schedule = Schedule(faults)
        self.enabled = bool(faults)
        self.seed = int(seed)
        self.n_rotors = n_rotors
        self.sensors_cfg = sensors_cfg
        self.sensors: FaultySensors | None = None
        self.shims: list[LinkShim] = []
        self.endpoint: Any = None
        self.motor_scale: np.ndarray | None = None  # per rotor command factor while a weak motor is active
        self.loop_state = RUN
        self._stuck = False
        self._slow_divisor = 1
        self._ticks = 0
        self.started = 0
        self.ended = 0

    def _has(self, *kinds: str) -> bool:
        return any(sf.kind in kinds for sf in self.schedule.faults)

    # ---- wiring ---------------------------------------------------------------------------------------
    def wrap_sensors(self, suite: Any) -> Any:
        """The suite behind a fault filter when any sensor fault is configured (else the suite itself)."""
        if not self._has(*_SENSOR_KINDS):
            return suite
        for sf in self.schedule.faults:
            if sf.kind in _SENSOR_KINDS and sf.fault.sensor not in suite.names:
                raise ValueError(f"faults: #{sf.index} {sf.kind}: sensor {sf.fault.sensor} is disabled in the "
                                 "conditions' sensors")
        self.sensors = FaultySensors(suite, self.sensors_cfg, self.seed)
        return self.sensors

    def wrap_wind(self, wind: Any) -> Any:
        gusts = self.schedule.of_kind("wind_gust")
        return GustWind(wind, gusts) if gusts else wind

    def attach(self, endpoint: Any) -> None:
        """Give every link a datagram shim when a link fault is configured."""
        self.endpoint = endpoint
        if self._has(*LINK_KINDS):
            for link in endpoint.links:
                link.shim = LinkShim(link.name, self.seed)
                self.shims.append(link.shim)

    # ---- per step -------------------------------------------------------------------------------------
    def update(self, t_us: int, offboard: bool) -> list[str]:
        """Apply every fault edge up to ``t_us``; the texts to log and send (one per start and end)."""
        if offboard and self.schedule.offboard_us is None:
            self.schedule.engage_offboard(t_us)
        transitions = self.schedule.update(t_us)
        if not transitions:
            return []
        for tr in transitions:
            self._edge(tr, t_us)
        self._refresh()
        return [f"fault {'on' if tr.started else 'off'}: {tr.fault.label()}" for tr in transitions]

    def _edge(self, tr: Transition, t_us: int) -> None:
        f = tr.fault.fault
        if tr.started:
            self.started += 1
        else:
            self.ended += 1
        if self.sensors is None:
            return
        if f.kind == "sensor_dropout":
            if tr.started:
                self.sensors.start_dropout(f.sensor, t_us * 1e-6)
            elif not any(sf.fault.sensor == f.sensor for sf in self.schedule.active("sensor_dropout")):
                self.sensors.end_dropout(f.sensor)
        elif f.kind == "sensor_bias":
            self.sensors.add_bias(f.sensor, f.channel, f.bias, 1.0 if tr.started else -1.0)

    def _refresh(self) -> None:
        """Aggregate state from the active set (links, outliers, motors, attitude loop, endpoint hints)."""
        active = self.schedule.active()
        for shim in self.shims:
            for direction in (IN, OUT):
                shim.set_faults(direction, [sf.fault for sf in active if sf.kind in LINK_KINDS
                                            and sf.fault.link in ("both", shim.name)
                                            and sf.fault.direction in ("both", direction)])
        if self.sensors is not None:
            for sensor in self.sensors.suite.names:
                if self._has("sensor_outliers"):
                    self.sensors.set_outliers(sensor, [sf.fault for sf in active if sf.kind == "sensor_outliers"
                                                       and sf.fault.sensor == sensor])
            if self.endpoint is not None:
                self.endpoint.suppressed_msg_ids = self.sensors.suppressed_messages()
                self.endpoint.unhealthy_sensor_bits = self.sensors.unhealthy_bits()
        scale = np.ones(self.n_rotors)
        for sf in active:
            if sf.kind == "weak_motor":
                # thrust = k w^2 and w = u w_max: a thrust factor (1 - loss) is a command factor sqrt(1 - loss)
                scale[sf.fault.rotor] *= math.sqrt(max(0.0, 1.0 - sf.fault.thrust_loss_pct / 100.0))
        self.motor_scale = None if np.all(scale == 1.0) else scale
        stuck = any(sf.kind == "attitude_stuck" for sf in active)
        self._slow_divisor = max([sf.fault.divisor for sf in active if sf.kind == "attitude_slow"], default=1)
        self.loop_state = SKIP if stuck or self._slow_divisor > 1 else RUN
        self._stuck = stuck
        self._ticks = 0

    def attitude_mode(self) -> str:
        """At a 100 Hz tick: RUN the flight stack, or SKIP it (stuck: every tick; slow: all but 1 in k)."""
        if self.loop_state == RUN or self._stuck:
            return self.loop_state
        self._ticks += 1
        return RUN if self._ticks % self._slow_divisor == 1 else SKIP

    def motors(self, motor_cmd: np.ndarray) -> np.ndarray:
        """The motor commands the rotors see (a weak motor's command scaled down)."""
        scale = self.motor_scale
        return motor_cmd if scale is None else np.minimum(motor_cmd * scale, 1.0)

    # ---- reporting ------------------------------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        s = self.schedule
        return {
            "configured": [sf.label() for sf in s.faults],
            "active": [sf.label() for sf in s.active()],
            "offboard_at_s": None if s.offboard_us is None else s.offboard_us * 1e-6,
            "windows_s": {sf.label(): None if sf.start_us is None else [sf.start_us * 1e-6, sf.end_us * 1e-6]
                          for sf in s.faults},
            "started": self.started,
            "ended": self.ended,
            "links": {shim.name: shim.stats() for shim in self.shims},
            "outliers_applied": 0 if self.sensors is None else self.sensors.outliers_applied,
        }
