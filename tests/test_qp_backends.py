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

import itertools
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from bench.bench_nmpc import WIND_N, models
from bench.bench_qp_backends import CASES, Capture, Case, build_controller, capture, case_start, reference_solutions
from companion.control import hpipm_ocp
from companion.control.closed_loop import fly
from companion.control.lmpc import LinearMpc
from companion.control.mpc_common import QpSolver
from companion.control.nmpc import NonlinearMpc
from companion.control.qp_backends import (
    BACKENDS,
    BackendUnavailable,
    QpBackend,
    available_backends,
    hpipm_settings,
    make_backend,
    require,
    resolve_qp_solver,
)
from companion.control.types import MpcConfig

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
    "hpipm": hpipm_settings(1e-6, iter_max=60),  # its floor (speed_abs, the mode the NMPC flies)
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
# HPIPM comes with CasADi (the shim needs a C compiler and patchelf, both there wherever the project installs)
INSTALLED = ("osqp", "piqp", "clarabel", "daqp", "hpipm")
STAGED = ("hpipm",)  # backends that need the QP's stage layout (RtiQp.ocp_stages, the sparse LMPC's ocp_stages)


def test_the_installed_backends_are_available() -> None:
    assert set(INSTALLED) <= set(available_backends()), "pip install -e '.[qp]' (make does)"
    assert resolve_qp_solver("auto", "hpipm") == "hpipm"


def _make(backend: str, cap: Capture, case: str) -> QpBackend:
    settings = {**(cap.settings if backend == "osqp" else {}), **TIGHT[backend]}
    if backend in STAGED:
        settings["stages"] = build_controller(CASES[case])._qp.ocp_stages()  # type: ignore[union-attr]
    return make_backend(backend, **settings)


@pytest.mark.parametrize("backend", INSTALLED)
@pytest.mark.parametrize("case", sorted(SEQUENCES))
def test_every_backend_reaches_the_same_answer(captures, backend: str, case: str) -> None:
    if backend in STAGED and case.endswith("condensed"):
        pytest.skip(f"{backend} needs a stage-wise QP: the condensed LMPC has no stages")
    cap, picked, refs = captures[case]
    b = _make(backend, cap, case)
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


@pytest.mark.parametrize("backend", sorted(set(BACKENDS) - {"osqp", "hpipm"}))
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


@pytest.mark.parametrize(("case", "solver"), [("nmpc_liss5_t035", "osqp"), ("lmpc_circle_t015_condensed", "osqp"),
                                              ("nmpc_liss5_t035", "osqp+hpipm"), ("lmpc_circle_t015", "osqp+hpipm")])
def test_two_rounds_from_reset_fly_identically(case: str, solver: str) -> None:
    """Saturated flights: the first round (fresh controller) and one from reset() give identical counts and
    states (the NMPC differed from its 3rd tick on while OSQP's adapted rho survived the reset; the switching
    solver also forgets that it had handed over)."""
    spec = CASES[case]
    model, truth = models()
    ctrl = build_controller(spec, solver)
    ref_fn, x0 = case_start(spec)
    rounds = []
    for _ in range(2):
        res = fly(ctrl, model, truth, ref_fn, x0, 2.0, ext_force_enu_n=WIND_N, physics_dt_s=0.002)
        rounds.append(([o.solver_iterations for o in res.outputs], [o.status for o in res.outputs], res.pos_enu_m))
        ctrl.reset()
    if solver == "osqp":
        assert max(rounds[0][0]) >= 200  # saturated: OSQP iterates long enough for its rho to move
    assert rounds[1][0] == rounds[0][0]
    assert rounds[1][1] == rounds[0][1]
    np.testing.assert_array_equal(rounds[1][2], rounds[0][2])


def test_hpipm_without_patchelf_or_a_compiler_says_what_to_install(monkeypatch, tmp_path, caplog) -> None:
    """On a machine where the shim cannot be built (a fresh cache, no patchelf or no C compiler): an asked-for
    HPIPM is refused naming what is missing; ``auto`` flies OSQP and says why."""
    monkeypatch.setenv("MPCFLIGHT_CACHE_DIR", str(tmp_path))  # nothing built yet
    real_which = hpipm_ocp.shutil.which
    for missing, message in (("patchelf", "pip install patchelf"), ("gcc", "no C compiler")):
        monkeypatch.setattr(hpipm_ocp.shutil, "which",
                            lambda name, *a, missing=missing, **k: None if name in (missing, "cc") and
                            (missing != "patchelf" or name == "patchelf") else real_which(name, *a, **k))
        with pytest.raises(BackendUnavailable, match=message):
            resolve_qp_solver("hpipm", "hpipm")
        assert resolve_qp_solver("auto", "hpipm") == "osqp"
        assert "using OSQP" in caplog.text
    monkeypatch.setattr(hpipm_ocp.shutil, "which", real_which)
    assert resolve_qp_solver("hpipm", "hpipm") == "hpipm"  # and with both, it builds in the fresh cache
    assert list(tmp_path.glob("hpipm_ocp_*/hpipm_ocp.so"))


def test_hpipm_refuses_a_qp_without_its_stage_layout() -> None:
    cap_p = sp.triu(sp.csc_matrix(np.eye(2)), format="csc")
    b = make_backend("hpipm")
    b.setup(cap_p, np.zeros(2), sp.csc_matrix(np.eye(2)), -np.ones(2), np.ones(2))
    with pytest.raises(ValueError, match="stages=OcpStages"):
        b.solve()


def _fly_nmpc(case: str, qp_solver: str, seconds: float):
    spec = CASES[case]
    model, truth = models()
    ref_fn, x0 = case_start(spec)
    ctrl = build_controller(spec, qp_solver)
    return ctrl, fly(ctrl, model, truth, ref_fn, x0, seconds, ext_force_enu_n=WIND_N, physics_dt_s=0.002)


def test_the_nmpc_flies_osqp_handing_over_to_hpipm_by_default() -> None:
    model, _ = models()
    assert NonlinearMpc(model).qp_solver == "osqp+hpipm"


@pytest.mark.parametrize("case", ["nmpc_liss2", "nmpc_liss5_t015"])
def test_the_switching_solver_keeps_osqp_nominally_and_hands_over_when_bounds_bind(case: str) -> None:
    """Nominal: OSQP solves every tick (as before, the same commands). Saturated: every tick solved, by HPIPM
    from the first tick OSQP cannot finish within its handover cap, back to OSQP when no bound is active."""
    ctrl, res = _fly_nmpc(case, "osqp+hpipm", 4.0)
    used = [o.info["qp_solver"] for o in res.outputs[1:]]
    assert all(o.status == "solved" for o in res.outputs)
    if case == "nmpc_liss2":
        assert set(used) == {"osqp"} and ctrl._qp.solver.handovers == 0  # type: ignore[union-attr]
        _, osqp = _fly_nmpc(case, "osqp", 4.0)
        for a, b in zip(res.outputs, osqp.outputs, strict=True):
            np.testing.assert_array_equal(a.att_cmd_rad, b.att_cmd_rad)
    else:
        assert used.count("hpipm") > len(used) // 2 and ctrl._qp.solver.handovers > 0  # type: ignore[union-attr]
        _, hp = _fly_nmpc(case, "hpipm", 4.0)
        assert res.rmse_m(2.0) <= 1.01 * hp.rmse_m(2.0)


@pytest.mark.parametrize("case", ["nmpc_liss2", "nmpc_liss5_t035", "nmpc_liss5_t015"])
def test_the_nmpc_on_hpipm_solves_every_tick_and_tracks_as_on_osqp(case: str) -> None:
    """Nominal and with the tilt bound active: every HPIPM tick solved within its 30 iterations (OSQP ran into
    its 1000-iteration cap on most saturated ticks), and the flight tracks as OSQP's does where OSQP solves
    (nominal: the same commands to 1e-3 rad and 1e-2 N) and no worse where it does not (saturated)."""
    seconds = 2.5 if case == "nmpc_liss2" else 8.0  # over the first 2.5 s HPIPM's RMSE was 2.6 % above OSQP's
    _, hp = _fly_nmpc(case, "hpipm", seconds)
    assert all(o.status == "solved" and o.info["qp_solver"] == "hpipm" for o in hp.outputs)
    assert all(o.solver_iterations < 30 * o.info["sqp_iterations"] for o in hp.outputs)  # below HPIPM's cap per QP
    _, osqp = _fly_nmpc(case, "osqp", seconds)
    if case == "nmpc_liss2":
        assert all(o.status == "solved" for o in osqp.outputs)
        for a, b in zip(hp.outputs, osqp.outputs, strict=True):
            np.testing.assert_allclose(a.att_cmd_rad, b.att_cmd_rad, atol=1e-3)
            assert abs(a.thrust_n - b.thrust_n) < 1e-2
    else:
        assert sum(o.status != "solved" for o in osqp.outputs) > 0  # the case is saturated for OSQP
        assert hp.rmse_m(2.0) <= osqp.rmse_m(2.0)


def test_the_sparse_lmpc_flies_osqp_handing_over_to_hpipm_by_default() -> None:
    """The sparse LMPC: OSQP nominally (every tick), HPIPM on the circle past its feasible set; the condensed
    form keeps OSQP (no stages)."""
    model, truth = models()
    assert LinearMpc(model).qp_solver == "osqp+hpipm"
    assert LinearMpc(model, formulation="condensed").qp_solver == "osqp"
    with pytest.raises(ValueError, match="needs the sparse LMPC"):
        LinearMpc(model, MpcConfig(qp_solver="hpipm"), "condensed")
    for case, expect in (("lmpc_liss2", {"osqp"}), ("lmpc_circle_t015", {"hpipm"})):
        spec = CASES[case]
        ref_fn, x0 = case_start(spec)
        ctrl = build_controller(spec, "auto")
        res = fly(ctrl, model, truth, ref_fn, x0, 3.0, ext_force_enu_n=WIND_N, physics_dt_s=0.002)
        assert all(o.status == "solved" for o in res.outputs)
        used = [o.info["qp_solver"] for o in res.outputs[1:]]
        assert set(used) == expect, case  # the circle: handed over on the first tick, held there


@pytest.mark.parametrize(("controller", "mission", "tilt"),
                         [("nmpc", "lissajous_5", 0.42), ("lmpc", "lissajous_4", 0.15)])
def test_the_switching_solver_goes_back_to_osqp_when_the_bounds_let_go(controller: str, mission: str,
                                                                       tilt: float) -> None:
    """A bound that binds now and then: both solvers fly, back and forth, every tick solved. The LMPC's slacks
    (s >= 0, at 0 whenever no limit is violated) do not hold it on HPIPM."""
    spec = Case(controller, mission, tilt)
    model, truth = models()
    ref_fn, x0 = case_start(spec)
    res = fly(build_controller(spec, "auto"), model, truth, ref_fn, x0, 12.0, ext_force_enu_n=WIND_N,
              physics_dt_s=0.002)
    used = [o.info["qp_solver"] for o in res.outputs[1:]]
    assert all(o.status == "solved" for o in res.outputs)
    assert used.count("osqp") > 20 and used.count("hpipm") > 20
    assert sum(a != b for a, b in itertools.pairwise(used)) >= 4
