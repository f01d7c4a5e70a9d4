"""Controllers at their limits, side by side: the NMPC with its tilt bound active, the LMPC at its tilt bound.

Where a user needs an MPC, its constraints are active; an ADMM solver (OSQP) then needs hundreds to thousands of
iterations where an interior point needs 8-15 (issue 19). Each case flies every controller through the same
closed loop (``companion.control.closed_loop``'s pieces: the true twin with 10 % more mass and drag, a steady push,
RK4 physics), the flights stepped tick by tick in turn in a shuffled order, so the machine's load falls on all
alike and the timings compare within the run. Per controller: the whole solve's wall time (median / p90 / p99 /
max, the first cold tick left out), QP iterations, ticks at an iteration cap, ticks not solved (what the fallback
chain would have replaced), cold restarts (a tick whose guess had to start again from the reference), RMSE.

Cases (``CASES``): Lissajous (5) with the NMPC's tilt bound at 0.35 and 0.15 rad (N 30, 20 Hz), the LMPC on a
circle of radius 1 m at 1.6 m/s^2 with its tilt bound 0.15 (N 70, 40 Hz: past its feasible set). Ours: the NMPC on
its default QP method (OSQP handing over to HPIPM), on HPIPM alone and on OSQP alone, the LMPC likewise; acados on
the same OCP when it is installed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from companion.control.closed_loop import ReferenceFn, equivalent_disturbance, rk4_step, window
from companion.control.lmpc import LinearMpc
from companion.control.nmpc import NonlinearMpc
from companion.control.types import Controller, MpcConfig
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel
from mpcflight.bench.peers import PEERS, available_peers
from mpcflight.bench.problem import DEFAULT_MISSION, bench_problem

__all__ = ["CASES", "SaturatedCase", "SaturatedRow", "circle_reference", "fly_side_by_side", "run_saturated"]

CIRCLE_RADIUS_M = 1.0
CIRCLE_CENTRE_M = np.array([0.0, 0.0, 1.5])
CAPPED = ("max_iter", "time_limit")
SOLVED = ("solved", "solved_capped")


def circle_reference(a_mps2: float, radius_m: float = CIRCLE_RADIUS_M) -> ReferenceFn:
    """A circle at centripetal acceleration ``a`` (speed sqrt(a r)), its rim's speed from the first instant."""
    w = math.sqrt(a_mps2 / radius_m)

    def ref(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ph = np.asarray(t_s, dtype=float)[..., None] * w
        c, s = np.cos(ph), np.sin(ph)
        zero = np.zeros_like(c)
        pos = CIRCLE_CENTRE_M + radius_m * np.concatenate([c, s, zero], axis=-1)
        vel = radius_m * w * np.concatenate([-s, c, zero], axis=-1)
        acc = -radius_m * w * w * np.concatenate([c, s, zero], axis=-1)
        return pos, vel, acc

    return ref


@dataclass(frozen=True)
class SaturatedCase:
    label: str
    controller: str  # "nmpc" | "lmpc": which of ours, and the OCP (rate, horizon) acados solves beside it
    reference: str  # a mission name in missions/, or "circle"
    max_tilt_rad: float
    rate_hz: float
    horizon_steps: int


CASES: dict[str, SaturatedCase] = {
    "nmpc_t035": SaturatedCase("NMPC, Lissajous (5), tilt 0.35", "nmpc", "lissajous_5", 0.35, 20.0, 30),
    "nmpc_t015": SaturatedCase("NMPC, Lissajous (5), tilt 0.15", "nmpc", "lissajous_5", 0.15, 20.0, 30),
    "lmpc_circle_t015": SaturatedCase("LMPC, circle r 1 m at 1.6 m/s^2, tilt 0.15", "lmpc", "circle", 0.15, 40.0,
                                      70),
}


@dataclass
class SaturatedRow:
    case: str
    controller: str
    ticks: int
    median_ms: float
    own_median_ms: float  # the controller's own solve_time_s (acados': its solver's time_tot, inside the call)
    own_p99_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float
    iterations_median: float
    iterations_max: int
    cap_hits: int
    unsolved: int
    cold_restarts: int
    rmse_cm: float
    statuses: dict[str, int] = field(default_factory=dict)


def _ours(case: SaturatedCase) -> dict[str, Callable[[VehicleModel, MpcConfig], Controller]]:
    if case.controller == "nmpc":
        def on(solver: str) -> Callable[[VehicleModel, MpcConfig], Controller]:
            return lambda m, c: NonlinearMpc(m, MpcConfig(**{**_fields(c), "qp_solver": solver}))

        return {"nmpc": NonlinearMpc, "nmpc (hpipm)": on("hpipm"), "nmpc (osqp)": on("osqp")}

    def lmpc_on(solver: str) -> Callable[[VehicleModel, MpcConfig], Controller]:
        return lambda m, c: LinearMpc(m, MpcConfig(**{**_fields(c), "qp_solver": solver}))

    return {"lmpc": LinearMpc, "lmpc (hpipm)": lmpc_on("hpipm"), "lmpc (osqp)": lmpc_on("osqp")}


def _fields(cfg: MpcConfig) -> dict:
    return {name: getattr(cfg, name) for name in cfg.__dataclass_fields__}


def fly_side_by_side(controllers: dict[str, Controller], model: VehicleModel, truth: VehicleModel,
                     ref_fn: ReferenceFn, x0: np.ndarray, seconds: float, ext_force_enu_n: np.ndarray,
                     physics_dt_s: float = 0.002, settle_s: float = 2.0,
                     seed: int = 1) -> dict[str, tuple[list, list[float], list[float]]]:
    """Every controller flown from ``x0`` for ``seconds``, tick by tick in turn (a shuffled order each tick) ->
    {label: (outputs, position errors after ``settle_s``, wall time of each solve call)}. Timed from outside,
    the same clock for ours and a peer (acados reports its own solver time). The controllers share one rate."""
    rates = {round(c.dt_s, 9) for c in controllers.values()}
    if len(rates) != 1:
        raise ValueError(f"fly_side_by_side: the controllers' rates differ ({sorted(rates)})")
    dt = next(iter(controllers.values())).dt_s
    substeps = max(1, round(dt / physics_dt_s))
    state = {name: {"x": x0.copy(), "thrust": model.mass_kg * GRAVITY_MPS2, "out": [], "err": [], "t": []}
             for name in controllers}
    rng = np.random.default_rng(seed)
    names = list(controllers)
    for k in range(round(seconds / dt)):
        t = k * dt
        for i in rng.permutation(len(names)):
            name = names[i]
            ctrl, f = controllers[name], state[name]
            ref = window(ref_fn, t, dt, ctrl.horizon_steps)
            d = equivalent_disturbance(model, truth, f["x"], f["thrust"], ext_force_enu_n)
            t0 = time.perf_counter()
            out = ctrl.solve(f["x"], d, ref)
            f["t"].append(time.perf_counter() - t0)
            f["out"].append(out)
            if t >= settle_s:
                f["err"].append(float(np.linalg.norm(f["x"][:3] - ref.pos_enu_m[0])))
            f["thrust"] = out.thrust_n
            for _ in range(substeps):
                f["x"] = rk4_step(truth, f["x"], out.att_cmd_rad, f["thrust"], ext_force_enu_n, dt / substeps)
    return {name: (f["out"], f["err"], f["t"]) for name, f in state.items()}


def _row(case: str, name: str, outputs: list, errors: list[float], times_s: list[float]) -> SaturatedRow:
    tail = outputs[1:]  # the first tick is cold for every controller
    t_ms = np.array(times_s[1:]) * 1e3
    own_ms = np.array([o.solve_time_s for o in tail]) * 1e3
    iters = np.array([o.solver_iterations for o in tail])
    statuses: dict[str, int] = {}
    for o in tail:
        statuses[o.status] = statuses.get(o.status, 0) + 1
    return SaturatedRow(
        case=case, controller=name, ticks=len(tail),
        median_ms=float(np.median(t_ms)), own_median_ms=float(np.median(own_ms)),
        own_p99_ms=float(np.percentile(own_ms, 99)), p90_ms=float(np.percentile(t_ms, 90)),
        p99_ms=float(np.percentile(t_ms, 99)), max_ms=float(t_ms.max()),
        iterations_median=float(np.median(iters)), iterations_max=int(iters.max()),
        cap_hits=sum(o.status in CAPPED for o in tail),
        unsolved=sum(o.status not in SOLVED for o in tail),
        cold_restarts=sum(o.info.get("guess") == "reference" for o in tail),
        rmse_cm=100.0 * math.sqrt(float(np.mean(np.square(errors)))) if errors else float("nan"),
        statuses=statuses,
    )


def run_saturated(cases: list[str] | None = None, seconds: float = 10.0,
                  with_peers: bool = True) -> tuple[list[SaturatedRow], list[str]]:
    """The cases (``CASES`` keys, default all) flown side by side -> (rows, notes on what was skipped)."""
    rows: list[SaturatedRow] = []
    notes: list[str] = []
    peers = available_peers() if with_peers else {}
    for key in cases or list(CASES):
        case = CASES[key]
        mission = DEFAULT_MISSION.with_name(f"{case.reference}.yaml") if case.reference != "circle" else DEFAULT_MISSION
        problem = bench_problem(mission)
        cfg = MpcConfig(**{**_fields(problem.config(case.rate_hz, case.horizon_steps)),
                           "max_tilt_rad": case.max_tilt_rad})
        ref_fn, x0 = problem.ref_fn, problem.x0
        if case.reference == "circle":
            ref_fn = circle_reference(1.6)
            x0 = np.array([*ref_fn(np.array(0.0))[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        makers = dict(_ours(case))
        if "acados" in peers:
            if peers["acados"] is None:
                makers["acados"] = PEERS["acados"]
            elif key == next(iter(cases or list(CASES))):
                notes.append(f"acados: {peers['acados']}")
        controllers = {name: make(problem.model, cfg) for name, make in makers.items()}
        flown = fly_side_by_side(controllers, problem.model, problem.truth, ref_fn, x0, seconds,
                                 problem.ext_force_enu_n)
        rows += [_row(key, name, *flown[name]) for name in flown]
    return rows, notes


def ratio_to(rows: list[SaturatedRow], peer: str = "acados") -> list[tuple[str, str, float, float, float, float]]:
    """(case, ours, median and p99 ratios ours / peer of the wall time per call, then the same against the
    peer's own solver time) for every case the peer flew."""
    out = []
    for case in dict.fromkeys(r.case for r in rows):
        in_case = {r.controller: r for r in rows if r.case == case}
        ref = in_case.get(peer)
        if ref is None:
            continue
        for name, r in in_case.items():
            if name != peer:
                out.append((case, name, r.median_ms / ref.median_ms, r.p99_ms / ref.p99_ms,
                            r.median_ms / ref.own_median_ms, r.p99_ms / ref.own_p99_ms))
    return out
