"""`mpcflight bench`: the peers solve our OCP, the timing statistics, the short CLI run with its ratios."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from companion.control.closed_loop import window
from mpcflight.bench.peers import PEERS, available_peers
from mpcflight.bench.problem import bench_problem, our_controllers, run_closed_loop
from mpcflight.bench.solvers import run_solver
from mpcflight.cli import main

ROOT = Path(__file__).resolve().parents[2]
# `make test` sets MPCFLIGHT_REQUIRE_PEERS: there a broken `[peers]` install fails these tests instead of skipping them
REQUIRE_PEERS = os.environ.get("MPCFLIGHT_REQUIRE_PEERS") == "1"
needs_dompc = pytest.mark.skipif(available_peers()["do-mpc"] is not None and not REQUIRE_PEERS,
                                 reason="do-mpc not installed")


@pytest.fixture(scope="module")
def problem():
    return bench_problem()


@pytest.fixture(scope="module")
def same_ocp_runs(problem):
    """Every controller, peers and ours, flying the bench problem's closed loop on one OCP (20 Hz, 12 steps)."""
    cfg = problem.config(20.0, 12)
    makers = {**{name: PEERS[name] for name in PEERS if available_peers()[name] is None}, **our_controllers()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # do-mpc and IPOPT talk about their options
        return {name: run_closed_loop(problem, make(problem.model, cfg), 12)[0] for name, make in makers.items()}


def _largest_gaps(runs, a: str, b: str) -> tuple[float, float, float]:
    """Largest attitude [rad], thrust [N] and predicted position [m] gaps between two runs, over every tick."""
    pairs = list(zip(runs[a].outputs, runs[b].outputs, strict=True))
    assert all(oa.status == "solved" and ob.status == "solved" for oa, ob in pairs)
    return (max(float(np.max(np.abs(oa.att_cmd_rad - ob.att_cmd_rad))) for oa, ob in pairs),
            max(abs(oa.thrust_n - ob.thrust_n) for oa, ob in pairs),
            max(float(np.max(np.abs(oa.predicted_pos_enu_m - ob.predicted_pos_enu_m))) for oa, ob in pairs),
            )


@needs_dompc
def test_both_peers_find_the_same_solution_of_the_same_ocp(same_ocp_runs, problem):
    """do-mpc and Opti share nothing but the OCP's data and IPOPT: the same commands, tick after tick."""
    att, thrust, pred = _largest_gaps(same_ocp_runs, "do-mpc", "casadi-opti")
    assert att < 2e-3 and thrust < 2e-2 and pred < 2e-3
    # and the closed loop they fly tracks like ours does on the same problem
    assert same_ocp_runs["casadi-opti"].rmse_m(0.3) < max(2.0 * same_ocp_runs["lmpc"].rmse_m(0.3), 0.005)


@needs_dompc
def test_our_controllers_solve_the_peers_ocp(same_ocp_runs):
    """The ratios compare like with like: IPOPT's converged solution of the peers' OCP is what ours command.

    The NMPC takes one SQP step per tick (RTI) from the shifted guess, so it sits within a hair of IPOPT's
    optimum (measured: 5e-5 rad, 1e-3 N on the cold first ticks, a fifth of that after); the LMPC solves the
    OCP linearised at hover, a few percent of the commands' range away (measured: 9e-4 rad, 8e-3 N).
    """
    commands = np.array([o.att_cmd_rad[:2] for o in same_ocp_runs["do-mpc"].outputs])
    assert np.ptp(commands, axis=0).max() > 5e-3  # the commands do move: the gaps below are not trivially small
    if "nmpc" in same_ocp_runs:
        att, thrust, pred = _largest_gaps(same_ocp_runs, "nmpc", "do-mpc")
        assert att < 2e-4 and thrust < 4e-3 and pred < 5e-5, (att, thrust, pred)
    att, thrust, pred = _largest_gaps(same_ocp_runs, "lmpc", "do-mpc")
    assert att < 3e-3 and thrust < 3e-2 and pred < 1e-3, (att, thrust, pred)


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


def test_bench_without_do_mpc_skips_it_with_a_message():
    """In a fresh interpreter whose `import do_mpc` fails, as if the peers extra were not installed."""
    script = (
        "import sys; sys.modules['do_mpc'] = None\n"
        "from mpcflight.bench.peers import available_peers\n"
        "assert available_peers()['do-mpc'] is not None\n"
        "from mpcflight.cli import main\n"
        "raise SystemExit(main(['bench', '--short', '--only', 'peers', '--peer-solves', '6', '--peer-horizon', '8']))\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "skipped: do-mpc: do-mpc is not installed" in out and "mpcflight[peers]" in out
    assert "casadi-opti" in out and "peer / ours" in out


@pytest.mark.skipif(not REQUIRE_PEERS, reason="only `make test` promises the peers extra")
def test_make_test_has_the_peers_installed():
    assert importlib.util.find_spec("do_mpc") is not None, "pip install -e '.[peers]' (the Makefile does)"
    assert available_peers() == {name: None for name in PEERS}


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_bench_short_end_to_end(tmp_path):
    """What CI runs: every part in its short mode, lockstep flights included."""
    proc = subprocess.run([sys.executable, "-m", "mpcflight", "bench", "--short", "--out", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "solver timing" in out and "real-time factor" in out and "peers on the same OCP" in out
    assert "peer / ours" in out
    assert "FAILED" not in out
    for name in our_controllers():  # each flight keeps its own output and log
        assert len(list((tmp_path / name / "output").glob("*.txt"))) == 1
        assert len(list((tmp_path / name / "logs").glob("*.mcap"))) == 1
    ratios = out[out.index("peer / ours"):]
    for name, problem in available_peers().items():
        assert (name in ratios) == (problem is None), ratios  # every installed peer is timed against ours
