"""The velocity MPC's gates on the plant as PX4 SIH (``plant/conditions/px4_sih.yaml``): PX4's velocity loop lag.

On PX4 SIH the velocity MPC's eq. 2 (the vehicle's velocity is the command) rang against PX4's horizontal velocity
loop (MPC_XY_VEL_P_ACC 1.8, I 0.4, D 0.2: a setpoint answered ~0.6 s late) and cut inside the corner before gate 1
by 32 cm (opening 60 cm): missed, RMSE 27.5 cm. The preset carries PX4's gains, so the plant shows it in lockstep
(the same inside cut at gate 1); the mission's first-order lag in the prediction (``vel_tau_s`` 0.5 s,
``vel_tau_z_s`` 0.25 s) flies the gates with margin. docs/velocity_mpc.md has the numbers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from companion.mission.schema import load_mission
from mpcflight.fly import FlyOptions, fly

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


def _gates_on_px4_sih(tmp_path: Path, name: str, velocity_mpc: dict[str, Any]) -> Any:
    preset = yaml.safe_load((REPO / "plant" / "conditions" / "px4_sih.yaml").read_text())
    preset.pop("clock")  # lockstep
    preset["sensors"]["local_position"]["z_offset_m"] = 0.0  # the summary is against the truth: no origin offset
    data = yaml.safe_load((REPO / "missions" / "gates_velocity_mpc.yaml").read_text())
    data.update(name=name, plant={**preset, "seed": 1})
    data["controller"] = {"type": "velocity_mpc", "velocity_mpc": velocity_mpc}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    result = fly(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
    assert result.summary is not None and result.companion_rc == 0, (result.companion_rc, result.plant_rc)
    return result.summary


def test_px4_s_velocity_loop_lag_is_flown_through_once_modelled(tmp_path: Path) -> None:
    shipped = load_mission(REPO / "missions" / "gates_velocity_mpc.yaml").controller.velocity_mpc
    lag = {"vel_tau_s": shipped.vel_tau_s, "vel_tau_z_s": shipped.vel_tau_z_s}
    assert lag == {"vel_tau_s": 0.5, "vel_tau_z_s": 0.25}
    eq2 = _gates_on_px4_sih(tmp_path, "gv_px4_sih_eq2", {})
    lagged = _gates_on_px4_sih(tmp_path, "gv_px4_sih_lag", lag)
    rmse_eq2, rmse_lag = 100.0 * eq2.track.rmse_m, 100.0 * lagged.track.rmse_m
    g_eq2, g_lag = eq2.gate_passes, lagged.gate_passes
    assert g_eq2 is not None and g_lag is not None
    # eq. 2: PX4's ringing, the inside cut before gate 1 (left of its northward crossing)
    assert rmse_eq2 > 18.0, rmse_eq2
    assert g_eq2.gates[1].lateral_m is not None and g_eq2.gates[1].lateral_m > 0.15, g_eq2.gates[1]
    # the lag modelled: every gate in order, well inside the openings, under half the error
    assert g_lag.in_order and g_lag.passed == 4, g_lag
    assert g_lag.min_margin_m is not None and g_lag.min_margin_m > 0.15, g_lag
    assert rmse_lag < 0.6 * rmse_eq2 and rmse_lag < 15.0, (rmse_lag, rmse_eq2)
