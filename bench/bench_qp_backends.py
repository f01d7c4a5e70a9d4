"""Every QP backend on the QPs our controllers really solve, nominal and saturated (issue 19, item 1).

Capture: the NMPC (N 30, 20 Hz) and the LMPC (N 70, 40 Hz) fly in process (``closed_loop.fly``: the companion's
model against a 10 % heavier, draggier twin and a steady wind, as bench/bench_nmpc.py), and every QP they hand
to OSQP is recorded at ``mpc_common.QpSolver`` (its class methods wrapped for the capture, the controllers
untouched): P, q, A, l, u, the warm start and OSQP's own answer, iterations and solve time. The NMPC's QP is
the one OSQP sees, already scaled (``RtiQp.setup``); deviations are reported unscaled (states and inputs, m,
m/s, rad, N). Cases: Lissajous (2) nominal; Lissajous (5) with the NMPC's tilt bound at 0.35 and 0.15 rad; the
LMPC on a circle of radius 1 m at 1.6 m/s^2 with tilt 0.15 (sparse, as flown, and condensed for DAQP).

Replay: each case's sequence is solved by every backend (``companion.control.qp_backends``), one persistent
instance per backend as in flight, interleaved tick by tick in a shuffled order so that the machine's load
falls on all alike; each gets the same recorded warm start where it takes one. Timed per tick: the updates,
the warm start and the solve (what a controller pays for its QP). Per backend: median / p90 / p99 / max ms,
iterations median / max, ticks not "solved", and the largest deviation of x from a tight Clarabel solve
(1e-10). "osqp (controller)" is the capture run itself (the LMPC's rho-from-duals chunks included): its times
are OSQP's update and solve calls in the flight, not interleaved.

``--loop`` flies the cases instead with the QP solver swapped in the controller (``RtiQp.use_backend``,
``LinearMpc.use_qp_backend``), the flights stepped in turn tick by tick: closed-loop solve times, cap hits, RMSE.

OpenBLAS runs single-threaded here (``OPENBLAS_NUM_THREADS=1`` unless set): on 2 loaded cores its threads made
the small dense products of DAQP's elimination 20x slower (38 ms a tick instead of 2).

The replay is open loop: every backend sees the QPs OSQP's own solutions led to.

    .venv/bin/python bench/bench_qp_backends.py [--cases nmpc_liss5_t035 ...] [--seconds 20] [--backends ...]
"""

from __future__ import annotations

import argparse
import math
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see the module docstring
import platform
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.bench_nmpc import WIND_N, mission_reference, models, start_state  # noqa: E402
from companion.control.closed_loop import ReferenceFn, fly  # noqa: E402
from companion.control.lmpc import LinearMpc  # noqa: E402
from companion.control.mpc_common import QpSolver  # noqa: E402
from companion.control.nmpc import NonlinearMpc  # noqa: E402
from companion.control.qp_backends import BackendUnavailable, QpBackend, hpipm_settings, make_backend  # noqa: E402
from companion.control.types import Controller, MpcConfig  # noqa: E402
from mpcflight.bench.saturated import circle_reference, fly_side_by_side  # noqa: E402

# --- capture ---------------------------------------------------------------------------------------------


@dataclass
class CapturedQp:
    """One QP as OSQP got it (values in the capture's set-up patterns) and what OSQP made of it."""

    px: np.ndarray
    q: np.ndarray
    ax: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    x_warm: np.ndarray
    y_warm: np.ndarray
    p_changed: bool
    a_changed: bool
    x: np.ndarray | None = None
    y: np.ndarray | None = None
    status: str = ""
    iterations: int = 0
    solve_s: float = 0.0


@dataclass
class Capture:
    """A controller's QP sequence: the set-up problem (patterns), OSQP's settings, the QPs in order."""

    name: str
    p: sp.csc_matrix
    q: np.ndarray
    a: sp.csc_matrix
    lo: np.ndarray
    hi: np.ndarray
    settings: dict
    qps: list[CapturedQp] = field(default_factory=list)
    x_scale: np.ndarray | None = None  # unscaling of x (the NMPC's D), None = ones
    rmse_m: float = math.nan


class _Recording:
    """The mirror of one QpSolver's problem: what OSQP holds now, and the QPs it solved."""

    def __init__(self, p: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, lo: np.ndarray, hi: np.ndarray,
                 settings: dict) -> None:
        p, a = sp.triu(p, format="csc"), sp.csc_matrix(a).copy()  # OSQP keeps P's upper triangle (the LMPC's is full)
        p.sort_indices()
        a.sort_indices()
        self.capture = Capture("", p.copy(), np.array(q, float), a.copy(), np.array(lo, float),
                               np.array(hi, float), dict(settings))
        self.px, self.ax = p.data.copy(), a.data.copy()
        self.q, self.lo, self.hi = np.array(q, float), np.array(lo, float), np.array(hi, float)
        self.x, self.y = np.zeros(a.shape[1]), np.zeros(a.shape[0])
        self.dirty = True
        self.p_changed = self.a_changed = False
        self.pending_s = 0.0  # time in update calls since the last solve


_RECORDINGS: list[_Recording] = []


@contextmanager
def recording() -> Iterator[list[_Recording]]:
    """Within: every QpSolver set up records its QPs (a solve with no new data in between, the LMPC's next rho
    chunk, continues the QP before it). Yields the recordings in set-up order."""
    orig = {name: getattr(QpSolver, name) for name in ("setup", "update_vectors", "update_matrices", "warm_start",
                                                       "update_rho", "solve")}
    found: list[_Recording] = []

    def setup(self: QpSolver, p: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, lo: np.ndarray, hi: np.ndarray,
              settings: dict) -> None:
        orig["setup"](self, p, q, a, lo, hi, settings)
        self._rec = _Recording(p, q, a, lo, hi, settings)
        found.append(self._rec)

    def update_vectors(self: QpSolver, q: np.ndarray | None = None, lo: np.ndarray | None = None,
                       hi: np.ndarray | None = None) -> None:
        t0 = time.perf_counter()
        orig["update_vectors"](self, q, lo, hi)
        rec = self._rec
        rec.pending_s += time.perf_counter() - t0
        for mine, new in ((rec.q, q), (rec.lo, lo), (rec.hi, hi)):
            if new is not None:
                mine[:] = new
        rec.dirty = True

    def update_matrices(self: QpSolver, px: np.ndarray | None = None, ax: np.ndarray | None = None,
                        ax_idx: np.ndarray | None = None) -> None:
        t0 = time.perf_counter()
        orig["update_matrices"](self, px, ax, ax_idx)
        rec = self._rec
        rec.pending_s += time.perf_counter() - t0
        if px is not None:
            rec.px[:] = px
            rec.p_changed = True
        if ax is not None:
            if ax_idx is None:
                rec.ax[:] = ax
            else:
                rec.ax[ax_idx] = ax
            rec.a_changed = True
        rec.dirty = True

    def warm_start(self: QpSolver, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None:
        t0 = time.perf_counter()
        orig["warm_start"](self, x, y)
        rec = self._rec
        rec.pending_s += time.perf_counter() - t0
        if x is not None:
            rec.x[:] = x
        if y is not None:
            rec.y[:] = y
        rec.dirty = True

    def update_rho(self: QpSolver, rho: float) -> None:
        t0 = time.perf_counter()
        orig["update_rho"](self, rho)
        self._rec.pending_s += time.perf_counter() - t0

    def solve(self: QpSolver) -> tuple[np.ndarray, np.ndarray, str, int]:
        rec = self._rec
        if rec.dirty:
            rec.capture.qps.append(CapturedQp(rec.px.copy(), rec.q.copy(), rec.ax.copy(), rec.lo.copy(),
                                              rec.hi.copy(), rec.x.copy(), rec.y.copy(), rec.p_changed,
                                              rec.a_changed))
            rec.p_changed = rec.a_changed = rec.dirty = False
        t0 = time.perf_counter()
        x, y, status, iters = orig["solve"](self)
        dt = time.perf_counter() - t0
        last = rec.capture.qps[-1]
        last.x, last.y, last.status = x.copy(), y.copy(), status
        last.iterations += iters
        last.solve_s += dt + rec.pending_s  # the updates (a refactorisation among them) count with the solve
        rec.pending_s = 0.0
        rec.x[:], rec.y[:] = x, y  # OSQP's warm starting keeps its last iterate
        return x, y, status, iters

    for name, fn in (("setup", setup), ("update_vectors", update_vectors), ("update_matrices", update_matrices),
                     ("warm_start", warm_start), ("update_rho", update_rho), ("solve", solve)):
        setattr(QpSolver, name, fn)
    try:
        yield found
    finally:
        for name, fn in orig.items():
            setattr(QpSolver, name, fn)


@dataclass(frozen=True)
class Case:
    controller: str  # "nmpc" | "lmpc"
    reference: str  # a mission name, or "circle"
    max_tilt_rad: float | None
    formulation: str = "sparse"
    saturated: bool = False


CASES: dict[str, Case] = {
    "nmpc_liss2": Case("nmpc", "lissajous_2", None),
    "nmpc_liss5_t035": Case("nmpc", "lissajous_5", 0.35, saturated=True),
    "nmpc_liss5_t015": Case("nmpc", "lissajous_5", 0.15, saturated=True),
    "lmpc_liss2": Case("lmpc", "lissajous_2", None),
    "lmpc_circle_t015": Case("lmpc", "circle", 0.15, saturated=True),
    "lmpc_liss2_condensed": Case("lmpc", "lissajous_2", None, "condensed"),
    "lmpc_circle_t015_condensed": Case("lmpc", "circle", 0.15, "condensed", saturated=True),
}


def build_controller(case: Case, qp_solver: str = "osqp") -> Controller:
    """The case's controller at its default configuration, but for the tilt bound, on OSQP unless told
    (what the captures record: the QPs handed to OSQP)."""
    model, _ = models()
    if case.controller == "nmpc":
        return NonlinearMpc(model, MpcConfig(rate_hz=20.0, horizon_steps=30, max_tilt_rad=case.max_tilt_rad,
                                             qp_solver=qp_solver))  # type: ignore[arg-type]
    cfg = MpcConfig(max_tilt_rad=case.max_tilt_rad, qp_solver=qp_solver)  # type: ignore[arg-type]
    return LinearMpc(model, cfg, case.formulation)  # type: ignore[arg-type]


def case_start(case: Case) -> tuple[ReferenceFn, np.ndarray]:
    """A case's reference and the state it starts from: on the circle's first point at rest, else the mission's."""
    if case.reference == "circle":
        ref_fn = circle_reference(1.6)
        return ref_fn, np.array([*ref_fn(np.array(0.0))[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    ref_fn, _ = mission_reference(case.reference)
    return ref_fn, start_state(ref_fn)


def capture(name: str, seconds: float, physics_dt_s: float = 0.002) -> Capture:
    """Fly case ``name`` for ``seconds`` in process and return its QP sequence."""
    case = CASES[name]
    ref_fn, x0 = case_start(case)
    model, truth = models()
    with recording() as recs:
        ctrl = build_controller(case)
        res = fly(ctrl, model, truth, ref_fn, x0, seconds, ext_force_enu_n=WIND_N, physics_dt_s=physics_dt_s)
    if len(recs) != 1:
        raise AssertionError(f"{name}: expected one QP solver, got {len(recs)}")
    cap = recs[0].capture
    cap.name = name
    cap.rmse_m = res.rmse_m(min(2.0, 0.5 * seconds))
    if isinstance(ctrl, NonlinearMpc):
        cap.x_scale = ctrl._qp.unscaling[0].copy()
    return cap


# --- replay ------------------------------------------------------------------------------------------------


REFERENCE_SETTINGS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "tol_ktratio": 1e-8,
                      "max_iter": 400}


def reference_solutions(cap: Capture) -> list[np.ndarray]:
    """Each QP solved tightly by Clarabel (fresh per QP: nothing carried over)."""
    out = []
    for qp in cap.qps:
        b = make_backend("clarabel", **REFERENCE_SETTINGS)
        p, a = cap.p.copy(), cap.a.copy()
        p.data[:], a.data[:] = qp.px, qp.ax
        b.setup(p, qp.q, a, qp.lo, qp.hi)
        res = b.solve()
        if res.status != "solved":
            raise AssertionError(f"{cap.name}: reference solve {res.status}")
        out.append(res.x)
    return out


@dataclass
class Row:
    label: str
    backend: QpBackend | None
    times: list[float] = field(default_factory=list)
    iters: list[int] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)
    devs: list[float] = field(default_factory=list)


def backend_rows(cap: Capture, names: list[str]) -> list[tuple[str, Callable[[], QpBackend]]]:
    """(label, factory) of the rows to replay: OSQP as set up and tuned, then the other backends."""
    base = dict(cap.settings)
    base.pop("time_limit", None)
    lmpc = not base.get("adaptive_rho", True)  # the LMPC tunes rho itself (duals): replay OSQP's adaptation
    adaptive = {**base, "adaptive_rho": True}
    rows: list[tuple[str, Callable[[], QpBackend]]] = []
    if "osqp" in names:
        if not lmpc:
            rows.append(("osqp (as set up)", lambda: make_backend("osqp", **base)))
        rows.append(("osqp tuned", lambda: make_backend("osqp", **{**adaptive, **OSQP_TUNED})))
        rows.append(("osqp tuned eps 1e-3", lambda: make_backend("osqp", **{**adaptive, **OSQP_TUNED,
                                                                            "eps_abs": 1e-3, "eps_rel": 1e-3})))
    extra = {
        "piqp": ("piqp", {"eps_abs": 1e-6, "eps_rel": 1e-7}),
        "piqp_multistage": ("piqp", {"eps_abs": 1e-6, "eps_rel": 1e-7, "kkt_solver": "sparse_multistage"}),
        "clarabel": ("clarabel", {"tol_gap_abs": 1e-7, "tol_gap_rel": 1e-7, "tol_feas": 1e-7}),
        "proxqp": ("proxqp", PROXQP),
        "proxqp_dense": ("proxqp_dense", PROXQP),
        "daqp": ("daqp", {}),
    }
    if "hpipm" in names and not cap.name.endswith("condensed"):  # the stages come from the case's controller
        stages = build_controller(CASES[cap.name])._qp.ocp_stages()  # type: ignore[union-attr]
        extra["hpipm"] = ("hpipm", {**hpipm_settings(1e-4), "stages": stages})
    for name in names:
        if name in extra:
            backend, settings = extra[name]
            rows.append((name, lambda backend=backend, settings=settings: make_backend(backend, **settings)))
    return rows


# ProxQP: an infeasibility certificate is never right on these (always feasible) QPs, its default test gave false
# ones on the saturated NMPC; 200 iterations bound a failing solve (it ran 300000 at its defaults)
PROXQP: dict[str, Any] = {"eps_abs": 1e-5, "eps_rel": 0.0, "max_iter": 200, "max_iter_in": 200,
                          "eps_primal_inf": 1e-14}
# OSQP at its best at the controllers' eps 1e-4 on the saturated captures, of a grid over alpha (1.2, 1.6),
# adaptive_rho_interval (5, 25), adaptive_rho_tolerance (5, 2), polishing, eps (1e-4, 1e-3): docs/qp_backends.md
OSQP_TUNED: dict[str, Any] = {"alpha": 1.6, "adaptive_rho_interval": 25, "adaptive_rho_tolerance": 2.0}


def replay(cap: Capture, names: list[str], seed: int = 0) -> list[Row]:
    """Every row's backend over ``cap``'s QPs, interleaved tick by tick in a shuffled order."""
    refs = reference_solutions(cap)
    scale = np.ones(cap.a.shape[1]) if cap.x_scale is None else cap.x_scale
    rows: list[Row] = []
    for label, factory in backend_rows(cap, names):
        try:
            b = factory()
        except BackendUnavailable as exc:
            print(f"#   {label}: skipped ({exc})")
            continue
        b.setup(cap.p, cap.q, cap.a, cap.lo, cap.hi)
        rows.append(Row(label, b))
    rng = np.random.default_rng(seed)
    for qp, ref in zip(cap.qps, refs, strict=True):
        for i in rng.permutation(len(rows)):
            row = rows[i]
            b = row.backend
            assert b is not None
            t0 = time.perf_counter()
            if qp.p_changed or qp.a_changed:
                b.update_matrices(qp.px if qp.p_changed else None, qp.ax if qp.a_changed else None)
            b.update_vectors(qp.q, qp.lo, qp.hi)
            if b.warm_starts:
                b.warm_start(qp.x_warm, qp.y_warm)
            res = b.solve()
            row.times.append(time.perf_counter() - t0)
            row.iters.append(res.iterations)
            row.statuses.append(res.status)
            row.devs.append(float(np.max(np.abs((res.x - ref) * scale))))
    ctrl = Row("osqp (controller)", None)
    for qp, ref in zip(cap.qps, refs, strict=True):
        ctrl.times.append(qp.solve_s)
        ctrl.iters.append(qp.iterations)
        ctrl.statuses.append(qp.status)
        ctrl.devs.append(float(np.max(np.abs((qp.x - ref) * scale))) if qp.x is not None else math.nan)
    return [ctrl, *rows]


def print_table(cap: Capture, rows: list[Row]) -> None:
    n = len(cap.qps)
    print(f"## {cap.name}: {n} QPs, n {cap.a.shape[1]}, m {cap.a.shape[0]}, nnz(A) {cap.a.nnz}, "
          f"capture RMSE {cap.rmse_m * 1e3:.1f} mm")
    print(f"| {'backend':<20} | {'med ms':>7} | {'p90 ms':>7} | {'p99 ms':>7} | {'max ms':>7} | {'it med':>6} | "
          f"{'it max':>6} | {'!solved':>7} | {'dev med':>8} | {'dev max':>8} |")
    print(f"|{'-' * 22}|{'-' * 9}|{'-' * 9}|{'-' * 9}|{'-' * 9}|{'-' * 8}|{'-' * 8}|{'-' * 9}|{'-' * 10}|{'-' * 10}|")
    for r in rows:
        t = np.array(r.times) * 1e3
        it = np.array(r.iters)
        bad = sum(s != "solved" for s in r.statuses)
        dev = np.array(r.devs)
        print(f"| {r.label:<20} | {np.median(t):>7.3f} | {np.percentile(t, 90):>7.3f} | {np.percentile(t, 99):>7.3f} "
              f"| {t.max():>7.3f} | {np.median(it):>6.0f} | {it.max():>6d} | {bad:>7d} | {np.nanmedian(dev):>8.1e} "
              f"| {np.nanmax(dev):>8.1e} |")


# --- in the loop -------------------------------------------------------------------------------------------


def fly_interleaved(name: str, backends: list[str], seconds: float, physics_dt_s: float = 0.002) -> None:
    """Case ``name`` flown once per backend in the controller's loop (``use_backend``), the flights stepped
    tick by tick in turn (``mpcflight.bench.saturated.fly_side_by_side``: the machine's load falls on all
    alike); per flight: the solve call's wall time (median / p99 / max), QP iterations, ticks at OSQP's cap or
    not solved, RMSE after 2 s."""
    case = CASES[name]
    ref_fn, x0 = case_start(case)
    model, truth = models()
    controllers: dict[str, Controller] = {}
    for b in backends:
        ctrl = build_controller(case, "hpipm" if b == "hpipm (controller)" else "osqp")
        if b not in ("osqp (controller)", "hpipm (controller)"):
            backend, settings = LOOP_BACKENDS[b]
            if isinstance(ctrl, NonlinearMpc):
                ctrl._qp.use_backend(backend, **settings)
            else:
                ctrl.use_qp_backend(backend, **settings)
        controllers[b] = ctrl
    flown = fly_side_by_side(controllers, model, truth, ref_fn, x0, seconds, WIND_N, physics_dt_s)
    print(f"## in the loop: {name}, {len(next(iter(flown.values()))[0])} ticks per flight (the first, cold, "
          "excluded)")
    print(f"| {'QP solver':<20} | {'med ms':>7} | {'p99 ms':>7} | {'max ms':>7} | {'it med':>6} | {'it max':>6} | "
          f"{'capped':>6} | {'!solved':>7} | {'RMSE mm':>7} |")
    print(f"|{'-' * 22}|{'-' * 9}|{'-' * 9}|{'-' * 9}|{'-' * 8}|{'-' * 8}|{'-' * 8}|{'-' * 9}|{'-' * 9}|")
    for label, (outs, errs, times) in flown.items():
        t_ms = np.array(times[1:]) * 1e3
        it = np.array([o.solver_iterations for o in outs[1:]])
        st = [o.info.get("osqp_status", o.status) for o in outs[1:]]
        capped = sum(s in ("max_iter", "time_limit") for s in st)
        bad = sum(s not in ("solved", "solved_capped") for s in st)
        rmse = math.sqrt(float(np.mean(np.square(errs)))) * 1e3
        print(f"| {label:<20} | {np.median(t_ms):>7.3f} | {np.percentile(t_ms, 99):>7.3f} | {t_ms.max():>7.3f} "
              f"| {np.median(it):>6.0f} | {it.max():>6d} | {capped:>6d} | {bad:>7d} | {rmse:>7.1f} |")


LOOP_BACKENDS: dict[str, tuple[str, dict[str, Any]]] = {
    "piqp": ("piqp", {"eps_abs": 1e-6, "eps_rel": 1e-7}),
    "daqp": ("daqp", {}),
    "clarabel": ("clarabel", {"tol_gap_abs": 1e-7, "tol_gap_rel": 1e-7, "tol_feas": 1e-7}),
}


ALL_BACKENDS = ["osqp", "piqp", "piqp_multistage", "clarabel", "proxqp", "proxqp_dense", "daqp", "hpipm"]
DEFAULT_BACKENDS = ["osqp", "piqp", "clarabel", "proxqp", "daqp", "hpipm"]  # two others were 10-15x slower: docs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--seconds", type=float, default=20.0, help="flight time captured per case")
    ap.add_argument("--backends", nargs="+", default=DEFAULT_BACKENDS, choices=ALL_BACKENDS)
    loop_choices = ["osqp (controller)", "hpipm (controller)", *LOOP_BACKENDS]
    ap.add_argument("--loop", nargs="*", default=None, choices=loop_choices,
                    help="fly the cases with these QP solvers in the loop instead of replaying captures")
    args = ap.parse_args()
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, load avg {os.getloadavg()[0]:.2f}")
    if args.loop is not None:
        for name in args.cases:
            fly_interleaved(name, args.loop or ["osqp (controller)", "piqp", "daqp"], args.seconds)
            print(f"# load avg {os.getloadavg()[0]:.2f}")
        return
    print("# dev: max |x - x_ref| (unscaled) against Clarabel at 1e-10; times: updates + warm start + solve")
    for name in args.cases:
        cap = capture(name, args.seconds)
        print_table(cap, replay(cap, args.backends))
        print(f"# load avg {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
