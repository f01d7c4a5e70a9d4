"""`mpcflight bench`: the peers solve our OCP, the timing statistics, the short CLI run with its ratios."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.bench.peers import PEERS, available_peers
from companion.bench.problem import bench_problem, our_controllers, run_closed_loop
from companion.bench.solvers import run_solver
from companion.cli import main
from companion.control.closed_loop import window

ROOT = Path(__file__).resolve().parent.parent
needs_dompc = pytest.mark.skipif(available_peers()["do-mpc"] is not None, reason="do-mpc not installed")


@pytest.fixture(scope="module")
def problem():
    return bench_problem()


@needs_dompc
@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::FutureWarning")
def test_both_peers_find_the_same_solution_of_the_same_ocp(problem):
    """do-mpc and Opti share nothing but the OCP's data and IPOPT: the same commands, tick after tick."""
    cfg = problem.config(20.0, 12)
    runs = {name: run_closed_loop(problem, PEERS[name](problem.model, cfg), 12)[0] for name in PEERS}
    a, b = runs["do-mpc"].outputs, runs["casadi-opti"].outputs
    assert all(o.status == "solved" for o in a + b)
    for oa, ob in zip(a, b, strict=True):
        assert np.max(np.abs(oa.att_cmd_rad - ob.att_cmd_rad)) < 2e-3
        assert abs(oa.thrust_n - ob.thrust_n) < 2e-2
        assert np.max(np.abs(oa.predicted_pos_enu_m - ob.predicted_pos_enu_m)) < 2e-3
    # and the closed loop they fly tracks like ours does on the same problem
    lmpc = run_closed_loop(problem, our_controllers()["lmpc"](problem.model, cfg), 12)[0]
    assert runs["casadi-opti"].rmse_m(0.3) < max(2.0 * lmpc.rmse_m(0.3), 0.005)


def test_peer_keeps_the_limits_on_a_far_step(problem):
    cfg = problem.config(20.0, 10)
    peer = PEERS["casadi-opti"](problem.model, cfg)
    x0 = problem.x0.copy()

    def far(t_s):
        shape = (*np.shape(t_s), 3)
        return np.broadcast_to(x0[:3] + np.array([6.0, -4.0, 1.0]), shape), np.zeros(shape), np.zeros(shape)

    lim = peer.limits
    for k in range(5):
        out = peer.solve(x0, np.zeros(3), window(far, k * cfg.dt_s, cfg.dt_s, cfg.horizon_steps))
        assert out.status == "solved"
        assert np.hypot(*out.att_cmd_rad[:2]) <= lim.max_tilt_rad + 1e-9
        assert lim.min_thrust_n - 1e-9 <= out.thrust_n <= lim.max_thrust_n + 1e-9
        assert 0.0 <= out.thrust_norm <= 1.0
        assert np.hypot(*out.att_cmd_rad[:2]) > 0.5 * lim.max_tilt_rad  # it does lean towards the target


def test_solver_statistics_cover_every_solve(problem):
    result = run_solver("lmpc", our_controllers()["lmpc"], problem, 40.0, 20, 60)
    assert result.solves == 60 and sum(result.statuses.values()) == 61  # + the excluded cold first solve
    assert 0.0 < result.median_ms <= result.p99_ms <= result.max_ms
    assert result.budget_fraction_p99 == pytest.approx(result.p99_ms * 1e-3 * 40.0)
    assert 0.0 < result.rmse_cm < 1.0


def test_our_controllers_pick_up_the_nmpc_when_it_is_there():
    try:
        import companion.control.nmpc  # noqa: F401
    except ImportError:
        assert set(our_controllers()) == {"lmpc"}
    else:
        assert set(our_controllers()) == {"lmpc", "nmpc"}


@needs_dompc
def test_bench_peers_prints_the_ratios(capsys):
    assert main(["bench", "--short", "--only", "peers", "--peer-solves", "8", "--peer-horizon", "10"]) == 0
    out = capsys.readouterr().out
    assert "peer / ours" in out
    for name in ("do-mpc", "casadi-opti", *our_controllers()):
        assert name in out
    assert "skipped: do-mpc" not in out


def test_bench_without_do_mpc_skips_it_with_a_message(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "do_mpc", None)  # as if the peers extra were not installed
    assert available_peers()["do-mpc"] is not None
    assert main(["bench", "--short", "--only", "peers", "--peer-solves", "6", "--peer-horizon", "8"]) == 0
    out = capsys.readouterr().out
    assert "skipped: do-mpc: do-mpc is not installed" in out and "mpcflight[peers]" in out
    assert "casadi-opti" in out and "peer / ours" in out


@pytest.mark.slow
def test_bench_short_end_to_end():
    """What CI runs: every part in its short mode, lockstep flights included."""
    proc = subprocess.run([sys.executable, "-m", "companion", "bench", "--short"], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "solver timing" in out and "real-time factor" in out and "peers on the same OCP" in out
    assert "peer / ours" in out
    assert "FAILED" not in out
