"""A tiny sweep of real lockstep flights: killed and resumed, then again on a Dask LocalCluster.

2 x 2 grid (20 / 60 Hz x 20 / 60 steps), one trial, 2 s of the Table I Lissajous with the position-only
references of the paper. The sweep runs in a subprocess that is killed (SIGTERM) once its first run has
finished, while its second flight is in the air; the same sweep then finishes the three missing runs. The
same sweep on a Dask LocalCluster must give identical results (lockstep, same seeds).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
import yaml

from mpcflight.sweep import load_sweep, run_sweep
from mpcflight.sweep.store import ResultStore

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]
BASE = ROOT / "sweeps" / "missions" / "lissajous_table1.yaml"
TINY = {
    "name": "tiny",
    "mission": str(BASE),
    "trials": 1,
    "set": {"controller.type": "lmpc", "controller.reference_mode": "position", "trajectory.duration_s": 2.0,
            "start_hold_s": 0.3},
    "grid": {"controller.rate_hz": [20, 60], "controller.horizon_steps": [20, 60]},
}
DETERMINISTIC = ("rmse_m", "mean_m", "max_m", "track_samples", "control_ticks", "sim_duration_s", "fallback_ticks")


def _processes_using(path: Path) -> list[psutil.Process]:
    out = []
    for proc in psutil.process_iter(["cmdline"]):
        if any(str(path) in part for part in proc.info["cmdline"] or ()):
            out.append(proc)
    return out


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("sweep") / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY, sort_keys=False))
    return path


def _kill_in_the_second_flight(sweep_file: Path, out: Path, sig: signal.Signals) -> tuple[subprocess.Popen, set[str]]:
    """Start the sweep on one worker; send ``sig`` once its first run is recorded and its second is flying."""
    cmd = [sys.executable, "-m", "mpcflight", "sweep", str(sweep_file), "--out", str(out), "--workers", "1",
           "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    store = ResultStore(out)
    missions = out / "missions"
    deadline = time.monotonic() + 240.0
    # a worker writes a run's mission just before flying it: the second one there means the second flight has
    # just taken off, with about a second of flying left (a fixed sleep lost that race once flights got faster)
    while not (store.records() and len(list(missions.glob("*.yaml"))) >= 2):
        assert proc.poll() is None, f"the sweep ended before a second run started:\n{proc.stdout.read()}"
        assert time.monotonic() < deadline, "no second run started in 240 s"
        time.sleep(0.01)
    in_air = {p.stem for p in missions.glob("*.yaml")} - set(store.records())
    proc.send_signal(sig)
    return proc, in_air


@pytest.fixture(scope="module")
def resumed(sweep_file):
    out = sweep_file.parent / "local"
    store = ResultStore(out)
    proc, in_air = _kill_in_the_second_flight(sweep_file, out, signal.SIGTERM)
    text, _ = proc.communicate(timeout=60)
    first = store.records()
    time.sleep(2.0)
    left = _processes_using(out)
    lines: list[str] = []
    outcome = run_sweep(load_sweep(sweep_file), out, workers=2, progress=False, echo=lines.append)
    return {"rc": proc.returncode, "text": text, "first": first, "in_air": in_air, "left": left, "outcome": outcome,
            "lines": lines, "out": out}


def test_killed_sweep_resumes_with_only_the_missing_runs(resumed, sweep_file):
    assert resumed["rc"] == 130, resumed["text"]
    assert "interrupted" in resumed["text"]
    assert resumed["left"] == [], f"processes of the killed sweep still running: {resumed['left']}"
    first = resumed["first"]
    assert len(first) == 1
    assert len(resumed["in_air"]) == 1 and not resumed["in_air"] & set(first)  # killed in the air: no record
    outcome = resumed["outcome"]
    assert outcome.complete and outcome.already_done == 1 and outcome.flown == 3, outcome.report
    assert outcome.failed == 0, [c.errors for c in outcome.cells]
    assert "1 already finished" in resumed["lines"][0] and "3 to fly" in resumed["lines"][0]
    out = resumed["out"]
    lines = (out / "runs.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    assert sorted(r["run_id"] for r in recs) == sorted(r.run_id for r in load_sweep(sweep_file).runs())
    (run_id, rec), = first.items()
    assert next(r for r in recs if r["run_id"] == run_id) == rec  # flown once, never again
    for r in recs:
        assert (out / "missions" / f"{r['run_id']}.yaml").exists()
        assert Path(r["log"]).exists() and Path(r["log"]).parent == out / "logs"
    for name in ("runs.csv", "table.csv", "heatmap.png", "report.txt"):
        assert (out / name).exists(), name
    again = subprocess.run([sys.executable, "-m", "mpcflight", "sweep", str(sweep_file), "--out", str(out),
                            "--dry-run"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "4 runs, 4 finished, 0 to fly" in again.stdout, again.stdout + again.stderr


def test_short_horizon_at_high_frequency_is_the_worst_cell(resumed):
    cells = {(c.rate_hz, c.horizon_steps): c.rmse_cm_mean for c in resumed["outcome"].cells}
    assert set(cells) == {(20.0, 20), (20.0, 60), (60.0, 20), (60.0, 60)}
    # 60 Hz x 20 steps looks 0.33 s ahead: with position-only references it lags far behind the others
    assert cells[(60.0, 20)] == max(cells.values())
    assert cells[(60.0, 20)] > 1.5 * cells[(20.0, 60)]
    assert cells[(60.0, 20)] > 1.5 * cells[(60.0, 60)]


def test_dask_local_cluster_gives_identical_results(resumed, sweep_file):
    out = sweep_file.parent / "dask"
    outcome = run_sweep(load_sweep(sweep_file), out, cluster="local", workers=2, progress=False,
                        echo=lambda _: None)
    assert outcome.complete and outcome.flown == 4, outcome.report
    assert outcome.failed == 0, [c.errors for c in outcome.cells]
    assert outcome.backend.startswith("dask LocalCluster")
    local, dask = ResultStore(resumed["out"]).records(), ResultStore(out).records()
    assert set(local) == set(dask)
    for run_id, rec in local.items():
        assert dask[run_id]["fingerprint"] == rec["fingerprint"]
        got, want = ({k: r.get(k) for k in DETERMINISTIC} for r in (dask[run_id], rec))
        assert got == want, (run_id, got, want, dask[run_id].get("output"), rec.get("output"))
        assert dask[run_id]["worker"] != rec["worker"]


def _free_tcp_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def dask_cluster(tmp_path):
    """A scheduler and two workers as users start them (`dask scheduler`, `dask worker`), each its own process."""
    dask = [sys.executable, "-m", "dask"]
    address = f"tcp://127.0.0.1:{_free_tcp_port()}"
    log = (tmp_path / "dask.log").open("w")
    procs = [subprocess.Popen([*dask, "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1],
                               "--dashboard-address", ":0", "--no-show"], cwd=tmp_path, stdout=log,
                              stderr=subprocess.STDOUT)]
    for _ in range(2):
        procs.append(subprocess.Popen([*dask, "worker", address, "--nthreads", "1", "--no-nanny",
                                       "--local-directory", str(tmp_path)], cwd=ROOT, stdout=log,
                                      stderr=subprocess.STDOUT))
    try:
        yield address
    finally:
        for proc in reversed(procs):  # workers first: one that lost its scheduler waits to reconnect
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        log.close()


def test_sweep_on_a_dask_scheduler_address_gives_identical_results(resumed, sweep_file, dask_cluster):
    """`mpcflight sweep --cluster tcp://...` from the command line, on a scheduler with its own workers."""
    out = sweep_file.parent / "scheduler"
    cmd = [sys.executable, "-m", "mpcflight", "sweep", str(sweep_file), "--out", str(out), "--cluster", dask_cluster,
           "--no-progress"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"on dask {dask_cluster}" in proc.stdout, proc.stdout
    local, remote = ResultStore(resumed["out"]).records(), ResultStore(out).records()
    assert set(local) == set(remote)
    for run_id, rec in local.items():
        got, want = ({k: r.get(k) for k in DETERMINISTIC} for r in (remote[run_id], rec))
        assert got == want, (run_id, got, want)
    assert len({rec["worker"] for rec in remote.values()}) == 2  # both workers flew


def test_an_unreachable_scheduler_is_a_clear_error(sweep_file):
    address = f"tcp://127.0.0.1:{_free_tcp_port()}"
    out = sweep_file.parent / "nowhere"
    env = {**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "3s"}  # dask's setting, as a user's
    proc = subprocess.run([sys.executable, "-m", "mpcflight", "sweep", str(sweep_file), "--out", str(out),
                           "--cluster", address, "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, env=env)
    assert proc.returncode != 0
    assert f"--cluster {address}: cannot reach the Dask scheduler" in proc.stdout + proc.stderr
    assert not ResultStore(out).records()


def test_a_hard_killed_sweep_takes_its_flights_with_it_and_resumes(tmp_path):
    """SIGKILL leaves no handler to run: the workers go by the parent-death signal, the runs on record stay."""
    sweep_file = tmp_path / "pair.yaml"
    sweep_file.write_text(yaml.safe_dump({**TINY, "name": "pair", "grid": {"controller.rate_hz": [20, 60]}},
                                         sort_keys=False))
    out = tmp_path / "out"
    proc, in_air = _kill_in_the_second_flight(sweep_file, out, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 10.0
    while (left := _processes_using(out)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert left == [], f"processes of the killed sweep still running: {left}"
    first = ResultStore(out).records()
    assert len(first) == 1 and len(in_air) == 1 and not in_air & set(first)
    outcome = run_sweep(load_sweep(sweep_file), out, workers=1, progress=False, echo=lambda _: None)
    assert outcome.complete and outcome.already_done == 1 and outcome.flown == 1 and outcome.failed == 0
    records = ResultStore(out).records()
    assert set(records) == {r.run_id for r in load_sweep(sweep_file).runs()}
    assert all(records[run_id] == rec for run_id, rec in first.items())
