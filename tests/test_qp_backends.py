"""QP backends on the QPs our controllers really solve, and reset() forgetting every solver state (issue 19).

The QPs are captured in process (bench/bench_qp_backends.py: the controllers fly ``closed_loop.fly`` and every
QP handed to OSQP is recorded), nominal (Lissajous (2)) and saturated (the NMPC's tilt bound at 0.15 rad on
Lissajous (5), the LMPC at tilt 0.15 on a radius-1 m circle at 1.6 m/s^2, where OSQP as configured hits its
1000-iteration cap). Each available backend, one instance per sequence (so from the second QP on through its
update path), must reach a tight Clarabel solve (1e-10):

* primal: max |x - x_ref| <= X_TOL = 1e-3 in the controllers' units (m, m/s, rad, N: the NMPC's scaled x
  unscaled; 1/150 of the 0.15 rad tilt bound), each solver run near its tightest tolerance (1e-8 - 1e-9).
  Tighter does not hold on the condensed LMPC: its cost is nearly flat along some input directions, where
  PIQP and Clarabel at 1e-9 differ from Clarabel at 1e-10 by up to 1.5e-4 rad; OSQP at its cap is 0.2-0.8 off;
* objective: within OBJ_TOL = 1e-6 (relative, at least 1 absolute) of the reference's;
* multipliers in OSQP's convention: the stationarity residual max |P x + q + A'y| <= STAT_TOL = 1e-4 of the
  largest term (a backend's sign or row mapping wrong fails it).

No timing is asserted: that is the benchmark's (docs/qp_backends.md).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import scipy.sparse as sp

from bench.bench_nmpc import WIND_N, models
from bench.bench_qp_backends import CASES, Capture, build_controller, capture, case_start, reference_solutions
from companion.control.closed_loop import fly
from companion.control.mpc_common import QpSolver
from companion.control.qp_backends import (
    BACKENDS,
    BackendUnavailable,
    QpBackend,
    available_backends,
    make_backend,
    require,
)

X_TOL = 1e-3
OBJ_TOL = 1e-6
STAT_TOL = 1e-4
# each backend near its tightest useful tolerance: the test is about the answer, not the speed
TIGHT = {
    "osqp": {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 200000, "polishing": True, "adaptive_rho": True,
             "check_termination": 25},
    "piqp": {"eps_abs": 1e-9, "eps_rel": 1e-10},
    "clarabel": {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9},
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0, "max_iter": 10000, "max_iter_in": 500, "eps_primal_inf": 1e-14},
    "proxqp_dense": {"eps_abs": 1e-9, "eps_rel": 0.0, "max_iter": 10000, "max_iter_in": 500,
                     "eps_primal_inf": 1e-14},
    "daqp": {"primal_tol": 1e-9, "dual_tol": 1e-9},
}
# (case, seconds flown, how many QPs of the sequence to check: the last ones and the hardest for OSQP)
SEQUENCES = {
    "nmpc_liss2": 1.5,
    "nmpc_liss5_t015": 3.0,
    "lmpc_liss2": 1.0,
    "lmpc_circle_t015": 3.0,
    "lmpc_circle_t015_condensed": 3.0,
}
PICK = 4


@pytest.fixture(scope="module")
def captures() -> dict[str, tuple[Capture, list[int], list[np.ndarray]]]:
    """Each sequence, the QPs checked (the ones OSQP iterated most on, then the last) and their references."""
    if "clarabel" not in available_backends():
        pytest.skip("the reference solves need clarabel (pip install clarabel)")
    out = {}
    for name, seconds in SEQUENCES.items():
        cap = capture(name, seconds)
        iters = np.array([qp.iterations for qp in cap.qps])
        hardest = [int(i) for i in np.argsort(-iters, kind="stable")[: PICK - 1]]
        picked = sorted({*hardest, len(cap.qps) - 1})
        sub = Capture(cap.name, cap.p, cap.q, cap.a, cap.lo, cap.hi, cap.settings, [cap.qps[i] for i in picked],
                      cap.x_scale)
        out[name] = (cap, picked, reference_solutions(sub))
    return out


def test_the_saturated_captures_are_hard_for_osqp_as_configured(captures) -> None:
    """The point of the saturated cases: OSQP as the controllers set it up hits its iteration cap there."""
    for name in ("nmpc_liss5_t015", "lmpc_circle_t015_condensed"):
        cap, _, _ = captures[name]
        assert max(qp.iterations for qp in cap.qps) >= 800, name
    cap, _, _ = captures["nmpc_liss2"]
    assert np.median([qp.iterations for qp in cap.qps[1:]]) <= 50


def _objective(p_upper: sp.csc_matrix, q: np.ndarray, x: np.ndarray) -> float:
    p_full = p_upper + sp.triu(p_upper, 1).T
    return float(0.5 * x @ (p_full @ x) + q @ x)


def _stationarity(p_upper: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, x: np.ndarray, y: np.ndarray) -> float:
    """max |P x + q + A'y| over the largest of its terms."""
    p_full = p_upper + sp.triu(p_upper, 1).T
    terms = [p_full @ x, q, a.T @ y]
    scale = max(1.0, *(float(np.abs(t).max()) for t in terms))
    return float(np.abs(sum(terms)).max()) / scale


# what the project installs (OSQP, and the `qp` extra that `make` installs): these must be there, so CI runs every
# one of them; ProxQP (proxsuite) is not installed (it failed on the saturated QPs, docs/qp_backends.md)
INSTALLED = ("osqp", "piqp", "clarabel", "daqp")


def test_the_installed_backends_are_available() -> None:
    assert set(INSTALLED) <= set(available_backends()), "pip install -e '.[qp]' (make does)"


@pytest.mark.parametrize("backend", INSTALLED)
@pytest.mark.parametrize("case", sorted(SEQUENCES))
def test_every_backend_reaches_the_same_answer(captures, backend: str, case: str) -> None:
    cap, picked, refs = captures[case]
    b: QpBackend = make_backend(backend, **{**(cap.settings if backend == "osqp" else {}), **TIGHT[backend]})
    if backend == "osqp":
        b.settings.pop("time_limit", None)
    b.setup(cap.p, cap.q, cap.a, cap.lo, cap.hi)
    scale = np.ones(cap.a.shape[1]) if cap.x_scale is None else cap.x_scale
    p, a = cap.p.copy(), cap.a.copy()
    for i, ref in zip(picked, refs, strict=True):
        qp = cap.qps[i]
        b.update_matrices(qp.px, qp.ax)
        b.update_vectors(qp.q, qp.lo, qp.hi)
        if b.warm_starts:
            b.warm_start(qp.x_warm, qp.y_warm)
        res = b.solve()
        assert res.status == "solved", (case, i, res.status, res.iterations)
        dev = float(np.max(np.abs((res.x - ref) * scale)))
        assert dev <= X_TOL, (case, i, dev)
        p.data[:], a.data[:] = qp.px, qp.ax
        f, f_ref = _objective(p, qp.q, res.x), _objective(p, qp.q, ref)
        assert abs(f - f_ref) <= OBJ_TOL * max(1.0, abs(f_ref)), (case, i, f, f_ref)
        assert _stationarity(p, qp.q, a, res.x, res.y) <= STAT_TOL, (case, i)
        lo_gap = np.where(qp.lo > -1e20, a @ res.x - qp.lo, np.inf)
        hi_gap = np.where(qp.hi < 1e20, qp.hi - a @ res.x, np.inf)
        assert min(lo_gap.min(), hi_gap.min()) >= -1e-5, (case, i)  # within the bounds


@pytest.mark.parametrize("backend", sorted(set(BACKENDS) - {"osqp"}))
def test_a_missing_package_names_what_to_install(monkeypatch, backend: str) -> None:
    module = {"proxqp": "proxsuite", "proxqp_dense": "proxsuite"}.get(backend, backend)
    monkeypatch.setitem(sys.modules, module, None)  # what Python does when the package is absent: ImportError
    with pytest.raises(BackendUnavailable, match=rf"pip install {module}"):
        make_backend(backend)
    assert backend not in available_backends()


def test_require_and_unknown_names() -> None:
    with pytest.raises(BackendUnavailable, match="pip install no-such-qp-package"):
        require("no_such_qp_module_here", "no-such-qp-package", "none")
    with pytest.raises(ValueError, match="expected one of"):
        make_backend("gurobi")


def test_qp_solver_reset_forgets_the_adapted_rho() -> None:
    """A QP on which OSQP's adaptive rho moves: after reset() the next solve repeats the first one exactly."""
    rng = np.random.default_rng(3)
    n, m = 30, 60
    g = rng.standard_normal((n, n))
    p = sp.triu(sp.csc_matrix(g @ g.T + 1e-2 * np.eye(n)), format="csc")
    a = sp.csc_matrix(rng.standard_normal((m, n)))
    q, lo, hi = rng.standard_normal(n) * 10, -np.ones(m), np.ones(m)
    solver = QpSolver()
    solver.setup(p, q, a, lo, hi, {"verbose": False, "rho": 1e-4, "adaptive_rho": True,
                                   "adaptive_rho_interval": 10, "eps_abs": 1e-8, "eps_rel": 1e-8})
    x1, _, status1, it1 = solver.solve()
    assert status1 == "solved"
    assert solver.prob._solver.info.rho_updates > 0  # rho did move: the state reset() must undo
    solver.warm_start(np.zeros(n), np.zeros(m))  # reset() as it was: the warm start alone
    _, _, _, it_old = solver.solve()
    assert it_old != it1  # ... repeats nothing: the adapted rho is still there
    solver.reset()
    x2, _, _, it2 = solver.solve()
    assert it2 == it1
    np.testing.assert_array_equal(x2, x1)


@pytest.mark.parametrize("case", ["nmpc_liss5_t035", "lmpc_circle_t015_condensed"])
def test_two_rounds_from_reset_fly_identically(case: str) -> None:
    """Saturated flights: the first round (fresh controller) and one from reset() give identical counts and
    states (the NMPC differed from its 3rd tick on while OSQP's adapted rho survived the reset)."""
    spec = CASES[case]
    model, truth = models()
    ctrl = build_controller(spec)
    ref_fn, x0 = case_start(spec)
    rounds = []
    for _ in range(2):
        res = fly(ctrl, model, truth, ref_fn, x0, 2.0, ext_force_enu_n=WIND_N, physics_dt_s=0.002)
        rounds.append(([o.solver_iterations for o in res.outputs], [o.status for o in res.outputs], res.pos_enu_m))
        ctrl.reset()
    assert max(rounds[0][0]) >= 200  # saturated: OSQP iterates long enough for its rho to move
    assert rounds[1][0] == rounds[0][0]
    assert rounds[1][1] == rounds[0][1]
    np.testing.assert_array_equal(rounds[1][2], rounds[0][2])
