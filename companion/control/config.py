"""The one place a mission's controller block becomes a controller configuration (LMPC or NMPC)."""

from __future__ import annotations

import math

from companion.control.types import MpcConfig, MpcWeights, QpSettings
from companion.mission.schema import PAPER_PAIRS, Mission
from companion.recipe.achievable import small_angle_tilt_rad

CONTROLLERS = ("lmpc", "nmpc")
# Real time: the LMPC's OSQP stops here, well inside the 15 ms budget of 40 Hz even at PX4 SITL's ~40 us per
# iteration on a loaded machine, and its iterate is flown when valid ("solved_capped", MpcConfig). On our plant
# the QP needs 10-25; PX4 SIH's tilt-saturated Lissajous (2) asked for thousands (bench/replay_lmpc_log.py).
LMPC_REALTIME_MAX_ITER = 200


def controller_config(mission: Mission, kind: str, *, lockstep: bool = False, capped: bool = True) -> MpcConfig:
    """The MpcConfig ``kind`` flies this mission with.

    The file's rate and horizon belong to the controller it names (or to both with ``auto``); the other gets the
    paper's tuned pair. The LMPC's tilt is held to its small-angle validity bound (the paper's X_L; the same
    bound its feasible set uses in the recipe), the NMPC flies the vehicle's full tilt. In lockstep the
    computation delay is modelled, not lived: a wall-clock budget there would make a run depend on how busy
    the machine is, so the fallback's budget check is off (deadline misses are still counted). ``capped=False``
    leaves out the real-time LMPC's iteration cap: the recipe's budget measures what the QP needs, not a
    cap that always fits (with it polygon_agile's recipe chose the small-angle LMPC for its 10 m/s² corners).
    """
    if kind not in CONTROLLERS:
        raise ValueError(f"controller: expected one of {CONTROLLERS}, got {kind!r}")
    ctrl = mission.controller
    rate, steps = ctrl.pair(kind) if ctrl.type in (kind, "auto") else PAPER_PAIRS[kind]
    given = {k: v for k, v in ctrl.weights.model_dump().items() if v is not None}
    weights = MpcWeights(**{k: tuple(v) if isinstance(v, list) else v for k, v in given.items()})
    # real time: OSQP stops at the budget, where the fallback would reject the solve anyway
    extra: dict = {"solve_budget_fraction": math.inf} if lockstep else {"qp": QpSettings(time_limit_s="budget")}
    if kind == "lmpc":
        extra["max_tilt_rad"] = small_angle_tilt_rad()
        if not lockstep and capped:
            extra["qp"] = QpSettings(time_limit_s="budget", max_iter=LMPC_REALTIME_MAX_ITER)
    return MpcConfig(rate_hz=float(rate), horizon_steps=int(steps), weights=weights,
                     reference_mode=ctrl.reference_mode, **extra)
