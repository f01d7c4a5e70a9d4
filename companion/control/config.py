"""The one place a mission's controller block becomes a controller configuration (an MpcConfig).

``controller_config`` asks the kind's registration (``registry.ControllerKind.config``) for its builder; a kind
without one flies the shared configuration, ``base_config``. The LMPC's builder, ``lmpc_config``, lives here
beside the shared part it adds to.
"""

from __future__ import annotations

import math

from companion.control.registry import controller_kind
from companion.control.types import MpcConfig, MpcWeights, QpSettings
from companion.mission.schema import PAPER_PAIRS, Mission
from companion.model.small_angle import small_angle_tilt_rad

# Real time: the LMPC's OSQP stops here, well inside the 15 ms budget of 40 Hz even at PX4 SITL's ~40 us per
# iteration on a loaded machine, and its iterate is flown when valid ("solved_capped", MpcConfig). On our plant
# the QP needs 10-25; PX4 SIH's tilt-saturated Lissajous (2) asked for thousands (bench/replay_lmpc_log.py).
LMPC_REALTIME_MAX_ITER = 200


def controller_config(mission: Mission, kind: str, *, lockstep: bool = False, capped: bool = True) -> MpcConfig:
    """The MpcConfig ``kind`` flies this mission with: its registered builder's, else ``base_config``.

    An unknown ``kind`` raises ``registry.UnknownControllerKind`` (a ValueError naming the known kinds).
    """
    builder = controller_kind(kind).config
    if builder is None:
        return base_config(mission, kind, lockstep=lockstep)
    return builder(mission, lockstep=lockstep, capped=capped)


def base_config(mission: Mission, kind: str, *, lockstep: bool = False, **extra: object) -> MpcConfig:
    """The configuration every kind shares, from the mission's controller block; ``extra`` MpcConfig fields win.

    The file's rate and horizon belong to the controller it names (or to both with ``auto``); another kind gets
    its tuned pair (``PAPER_PAIRS``). In lockstep the computation delay is modelled, not lived: a wall-clock
    budget there would make a run depend on how busy the machine is, so the fallback's budget check is off
    (deadline misses are still counted). In real time OSQP stops at the solve budget, where the fallback would
    reject the solve anyway.
    """
    if kind not in PAPER_PAIRS:
        raise ValueError(f"controller {kind!r}: no tuned (rate, horizon) pair in companion.mission.schema.PAPER_PAIRS")
    ctrl = mission.controller
    rate, steps = ctrl.pair(kind) if ctrl.type in (kind, "auto") else PAPER_PAIRS[kind]
    given = {k: v for k, v in ctrl.weights.model_dump().items() if v is not None}
    weights = MpcWeights(**{k: tuple(v) if isinstance(v, list) else v for k, v in given.items()})
    shared: dict = {"solve_budget_fraction": math.inf} if lockstep else {"qp": QpSettings(time_limit_s="budget")}
    return MpcConfig(rate_hz=float(rate), horizon_steps=int(steps), weights=weights,
                     reference_mode=ctrl.reference_mode, qp_solver=ctrl.qp_solver, **(shared | extra))


def lmpc_config(mission: Mission, *, lockstep: bool = False, capped: bool = True) -> MpcConfig:
    """The LMPC's: ``base_config`` with the tilt held to the small-angle validity bound, and capped iterations.

    The tilt bound is the paper's X_L (the same bound its feasible set uses in the recipe); the NMPC flies the
    vehicle's full tilt. ``capped=False`` leaves out the real-time iteration cap: the recipe's budget measures
    what the QP needs, not a cap that always fits (with it polygon_agile's recipe chose the small-angle LMPC
    for its 10 m/s² corners).
    """
    extra: dict = {"max_tilt_rad": small_angle_tilt_rad()}
    if not lockstep and capped:
        extra["qp"] = QpSettings(time_limit_s="budget", max_iter=LMPC_REALTIME_MAX_ITER)
    return base_config(mission, "lmpc", lockstep=lockstep, **extra)
