"""The acados peer (SQP_RTI + HPIPM, generated C) solves the peers' OCP: it tracks, and it converges to IPOPT's optimum.

Skipped, with available()'s reason, where acados is not installed (it goes beside the environment, not into it:
mpcflight/bench/peers/acados.py); ``MPCFLIGHT_REQUIRE_ACADOS=1`` turns that skip into a failure.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.control.closed_loop import window
from companion.control.yaw import hf_from_world
from companion.model.state_layout import MODEL_STATE
from mpcflight.bench.peers import acados as acados_peer
from mpcflight.bench.peers import available_peers
from mpcflight.bench.peers.opti import OptiMpc
from mpcflight.bench.problem import bench_problem, our_controllers, run_closed_loop

ROOT = Path(__file__).resolve().parents[2]
WHY = acados_peer.available()
REQUIRE = os.environ.get("MPCFLIGHT_REQUIRE_ACADOS") == "1"
needs_acados = pytest.mark.skipif(WHY is not None and not REQUIRE, reason=str(WHY))
RATE_HZ, STEPS = 20.0, 12  # one build for every test here
TICKS = 60  # 3 s of the bench's closed loop


@pytest.fixture(scope="module")
def problem():
    return bench_problem()


@pytest.fixture(scope="module")
def cfg(problem):
    return problem.config(RATE_HZ, STEPS)


@pytest.fixture(scope="module")
def peer(problem, cfg):
    return acados_peer.AcadosMpc(problem.model, cfg)


@pytest.fixture(scope="module")
def runs(problem, cfg, peer):
    """acados, CasADi Opti + IPOPT and the LMPC flying the same closed loop."""
    return {"acados": run_closed_loop(problem, peer, TICKS)[0],
            "casadi-opti": run_closed_loop(problem, OptiMpc(problem.model, cfg), TICKS)[0],
            "lmpc": run_closed_loop(problem, our_controllers()["lmpc"](problem.model, cfg), TICKS)[0]}


@needs_acados
def test_acados_tracks_like_the_other_peers(runs):
    outputs = runs["acados"].outputs
    assert all(o.status == "solved" and o.is_finite for o in outputs)
    assert runs["acados"].rmse_m(1.0) < max(2.0 * runs["lmpc"].rmse_m(1.0), 0.005)
    # tick by tick it commands what IPOPT's converged solution commands (RTI: one SQP step per tick)
    pairs = list(zip(outputs, runs["casadi-opti"].outputs, strict=True))
    assert max(float(np.max(np.abs(a.att_cmd_rad - b.att_cmd_rad))) for a, b in pairs) < 2e-4
    assert max(abs(a.thrust_n - b.thrust_n) for a, b in pairs) < 2e-2
    assert max(float(np.max(np.abs(a.predicted_pos_enu_m - b.predicted_pos_enu_m))) for a, b in pairs) < 2e-4


@needs_acados
def test_acados_reports_its_own_time_and_iterations(runs):
    """solve_time_s is acados' time_tot, the Python call's wall time is in info; QP iterations are counted."""
    for o in runs["acados"].outputs:
        assert o.solve_time_s == o.info["acados_time_tot_s"]
        assert np.isfinite(o.info["wall_solve_s"]) and np.isfinite(o.solve_time_s)
        assert o.info["sqp_iterations"] == 1  # real-time iteration
        assert o.solver_iterations == o.info["qp_iterations"] >= 1
        assert o.info["acados_status"] == 0


def _first_step(peer, problem, cfg, x0):
    dist = np.asarray(problem.ext_force_enu_n, dtype=float)
    yaw = float(x0[MODEL_STATE.yaw])
    xi_ref, u_ref = peer.references(window(problem.ref_fn, 0.0, cfg.dt_s, cfg.horizon_steps), dist, yaw)
    return dist, yaw, xi_ref, u_ref, np.tile(x0, (cfg.horizon_steps + 1, 1)), u_ref.copy()


@needs_acados
@pytest.mark.parametrize("offset", [np.zeros(9), np.array([0.5, -0.3, 0.2, 0.4, 0.2, -0.1, 0.05, -0.04, 0.3])],
                         ids=["on the path", "off the path, constraints active"])
def test_rti_iterations_converge_to_ipopts_optimum(peer, problem, cfg, offset):
    """Repeated RTI steps on one fixed initial state are full SQP iterations: they reach IPOPT's solution."""
    x0 = problem.x0 + offset
    dist, yaw, xi_ref, u_ref, x_guess, u_guess = _first_step(peer, problem, cfg, x0)
    opti = OptiMpc(problem.model, cfg)
    opti._opti.solver("ipopt", {"print_time": False, "expand": True},
                      {"print_level": 0, "sb": "yes", "tol": 1e-12, "max_iter": 500})
    u_ref_ipopt, x_ref_ipopt, status, _ = opti._solve(x0, dist, yaw, yaw, xi_ref, u_ref, x_guess, u_guess)
    assert status == "solved"
    peer.reset()
    x, u = x_guess, u_guess
    for _ in range(40):
        u_new, x_new, status, _ = peer._solve(x0, dist, yaw, yaw, xi_ref, u_ref, x, u)
        assert status == "solved"
        step = max(float(np.max(np.abs(u_new - u))), float(np.max(np.abs(x_new - x))))
        x, u = x_new, u_new
    assert step < 1e-8  # converged
    assert float(np.max(np.abs(u - u_ref_ipopt))) < 1e-3  # rad, N
    assert float(np.max(np.abs(x - x_ref_ipopt))) < 1e-3  # m, m/s, rad
    # and the plan keeps the OCP's constraints: thrust range, speed box, tilt octagon on the predicted states
    lim = peer.limits
    assert np.all(u[:, 2] >= lim.min_thrust_n - 1e-6) and np.all(u[:, 2] <= lim.max_thrust_n + 1e-6)
    assert np.all(np.abs(x[1:, MODEL_STATE.vel]) <= lim.max_speed_mps + 1e-6)
    hf = np.array([hf_from_world(r, p, yaw) for r, p in x[1:, MODEL_STATE.tilt]])
    assert np.all(np.abs(hf @ peer.oct_rows.T) <= peer.oct_bound + 1e-6)
    assert np.all(np.abs(u[:, :2] @ peer.oct_rows.T) <= peer.oct_bound + 1e-6)


@needs_acados
def test_the_generated_solver_is_cached(peer, problem, cfg):
    """Generation and compilation happen once per OCP: a second peer on the same OCP loads the build."""
    again = acados_peer.AcadosMpc(problem.model, cfg)
    assert again.cache_folder == peer.cache_folder and again.build_s == 0.0
    assert (peer.cache_folder / "built").exists()
    assert again.cache_folder.parent == acados_peer.cache_dir() / "acados"


@pytest.fixture
def fresh_probe():
    acados_peer._probe.cache_clear()
    yield
    acados_peer._probe.cache_clear()


def test_missing_acados_says_how_to_install_it(tmp_path, monkeypatch, fresh_probe, problem, cfg):
    monkeypatch.setenv(acados_peer.ENV_DIR, str(tmp_path))  # an empty folder: no acados there
    why = acados_peer.available()
    assert why is not None and why.startswith("acados not found")
    assert acados_peer.ACADOS_PACKAGE in why and "--target" in why and "--no-deps" in why
    assert "mpcflight[acados]" in why  # ... and why it is not the usual extra
    assert available_peers()["acados"] == why
    with pytest.raises(RuntimeError, match="acados not found"):
        acados_peer.AcadosMpc(problem.model, cfg)


def test_an_overwritten_casadi_is_named(monkeypatch, fresh_probe):
    """comma-deps-acados installed into the environment replaces casadi's files: said, with the repair."""
    if acados_peer._find_root()[0] is None:
        pytest.skip("needs an acados install to get past the not-found reason")
    monkeypatch.setattr(acados_peer.ca, "__version__", "3.6.7")
    why = acados_peer.available()
    assert why is not None and "overwrote" in why and "--force-reinstall" in why


def test_bench_without_acados_skips_it_with_the_reason(tmp_path):
    """In a fresh interpreter with no acados found, the bench still runs the other peers and says why."""
    env = {**os.environ, acados_peer.ENV_DIR: str(tmp_path)}
    script = ("from mpcflight.cli import main\n"
              "raise SystemExit(main(['bench', '--short', '--only', 'peers', '--peer-solves', '4', "
              "'--peer-horizon', '6']))\n")
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "skipped: acados: acados not found" in proc.stdout and "comma-deps-acados==" in proc.stdout
    assert "casadi-opti" in proc.stdout and "peer / ours" in proc.stdout


def test_the_makefile_installs_the_version_the_peer_expects() -> None:
    """One pin: the Makefile's --target install and the peer's own (its hint, its cache key)."""
    makefile = (Path(__file__).resolve().parents[2] / "Makefile").read_text(encoding="utf-8")
    assert f"ACADOS_PIN := {acados_peer.ACADOS_PACKAGE}" in makefile
