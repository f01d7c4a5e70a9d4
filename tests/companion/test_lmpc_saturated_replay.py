"""The LMPC on tilt-saturated ticks of a PX4 SIH flight (Lissajous (2), issue 13), replayed from the log.

On those ticks the flown LMPC ran out of its 15 ms (time_limit at ~375 iterations), and offline it needed
thousands: the state's tilt octagon sat at the command's bound while the attitude reaches gain x command, a
degenerate active set, and OSQP's last digits of eps took the rest. The fixture holds four consecutive ticks
(x0, disturbance estimate, mission time; bench/replay_lmpc_log.py --ticks 602-605 --dump-ticks).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.control.config import LMPC_REALTIME_MAX_ITER, controller_config
from companion.control.lmpc import LinearMpc
from companion.control.types import ReferenceWindow
from companion.mission.reference import mission_reference
from companion.mission.schema import load_mission
from companion.model.vehicle_model import load_vehicle_model

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = json.loads((Path(__file__).parents[1] / "data_lmpc_saturated_px4_sih.json").read_text())


def _setup() -> tuple[LinearMpc, LinearMpc, list[tuple[np.ndarray, np.ndarray, ReferenceWindow]]]:
    """(real-time LMPC without its wall-clock limit, an exact LMPC, the ticks)."""
    mission = load_mission(ROOT / "missions" / "lissajous_2.yaml")
    model = load_vehicle_model("default_quad").with_hover_thrust(FIXTURE["hover_thrust"])
    cfg = controller_config(mission, "lmpc")
    cfg = replace(cfg, qp=replace(cfg.qp, time_limit_s=0.0))  # the iteration cap, not this machine's speed
    exact_cfg = replace(cfg, qp=replace(cfg.qp, max_iter=40000, eps_abs=1e-6, eps_rel=1e-6))
    ref = mission_reference(mission, **FIXTURE["placement"])
    ticks = []
    for tick in FIXTURE["ticks"]:
        t = tick["mission_t_s"] + cfg.dt_s * np.arange(cfg.horizon_steps + 1)
        s = ref.window(t)
        window = ReferenceWindow(t_s=t, pos_enu_m=s.pos_enu_m, vel_enu_mps=s.vel_enu_mps,
                                 acc_enu_mps2=s.acc_enu_mps2, yaw_rad=s.yaw_rad)
        ticks.append((np.array(tick["x0"]), np.array(tick["dist_enu_n"]), window))
    return LinearMpc(model, cfg), LinearMpc(model, exact_cfg), ticks


def test_saturated_ticks_give_accepted_plans_within_the_cap() -> None:
    """Before the fix each of these ticks ended at max_iter (1000) or the time limit and the fallback flew a
    stale plan; now each gives an accepted plan within the real-time cap, close to the exact optimum."""
    lm, exact, ticks = _setup()
    for k, (x0, dist, window) in enumerate(ticks):
        out = lm.solve(x0, dist, window)
        best = exact.solve(x0, dist, window)
        assert best.status == "solved"
        assert out.status in lm.cfg.accepted_statuses, f"tick {k}: {out.status} after {out.solver_iterations}"
        assert out.solver_iterations <= LMPC_REALTIME_MAX_ITER
        # the command flown: within 10 mrad of tilt and 0.4 N of thrust of the exact solution
        assert np.abs(out.att_cmd_rad[:2] - best.att_cmd_rad[:2]).max() < 0.010, f"tick {k}"
        assert out.thrust_n == pytest.approx(best.thrust_n, abs=0.4)
        assert lm.shifted_plan() is not None and lm.shifted_plan().shape == (lm.horizon_steps, 3)


def test_state_tilt_bound_is_the_command_bound_times_the_attitude_gain() -> None:
    """A command held at its bound brings the attitude to gain x bound: the state rows allow it."""
    lm, _, _ = _setup()
    cons = lm._cons
    gain = max(lm.model.roll.gain, lm.model.pitch.gain)
    assert cons.ux[3:7] == pytest.approx(cons.uu[:4] * gain)
    assert cons.lx[3:7] == pytest.approx(-cons.uu[:4] * gain)
