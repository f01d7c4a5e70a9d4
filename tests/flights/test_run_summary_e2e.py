"""`mpcflight run` against the real plant process prints the flight summary `fly` prints, from its own log,
which it writes under logs/ by default (issue 13, item 5). Without the plant's ground truth (another process's
file; a real vehicle has none) the errors are against the EKF estimate, as `analyze` reports such a log."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mpcflight.analysis.summary import summarize
from tests.plant_harness import REPO, running_plant

pytestmark = pytest.mark.slow


def test_run_prints_the_flight_summary_of_its_default_log(tmp_path: Path) -> None:
    with running_plant(tmp_path, "--lockstep") as plant:
        cmd = [sys.executable, "-m", "mpcflight", "run", str(REPO / "missions" / "hover.yaml"), "--url",
               f"udpin:127.0.0.1:{plant.client_port}", "--lockstep", "--no-progress"]
        out = subprocess.run(cmd, cwd=tmp_path, env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True,
                             text=True, timeout=240)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "landed and disarmed" in out.stderr
    logs = sorted((tmp_path / "logs").glob("hover-*.mcap"))  # logged by default, named as fly names its logs
    assert len(logs) == 1, out.stdout
    text = out.stdout
    assert f"Flight summary: {logs[0].name}" in text and f"log: logs/{logs[0].name}" in text
    rows = "\n" + "\n".join(line.strip() for line in text.splitlines()) + "\n"
    for row in ("duration", "tracking", "hover", "solve time", "deadline misses", "fallbacks", "modes", "events"):
        assert f"\n{row} " in rows, (row, text)
    # The companion's own log has no ground truth (the plant's is its own file): errors are the EKF's view
    assert "tracking errors are against the EKF estimate" in text
    s = summarize(logs[0])
    assert s.control_ticks > 0 and s.solve is not None
    assert f"mean {s.solve.mean_s * 1e3:.2f} ms" in text  # the same numbers as analyze/fly compute
    assert s.duration_s < 60.0
