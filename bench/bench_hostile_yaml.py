"""Hostile mission files: how fast and how small each refusal is (issue 15's bombs and deep nesting).

Two numbers per file: ``load_mission`` in this process (wall ms, tracemalloc peak MB, the error's length), and
the whole ``mpcflight check FILE`` command (wall s and the child's peak RSS, interpreter start included). The
tests check the refusals' wording and memory; the times are printed here, never asserted.

    .venv/bin/python bench/bench_hostile_yaml.py
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from companion.mission.schema import MissionError, load_mission  # noqa: E402
from plant.config import check_plant_block  # noqa: E402
from tests.hostile_yaml import HEAD, MISSION_BOMBS, MISSION_DEEP, list_bomb  # noqa: E402

MPCFLIGHT = REPO / ".venv" / "bin" / "mpcflight"


def _in_process(path: Path) -> tuple[float, float, str]:
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        load_mission(path, check_plant=check_plant_block)
        out = "ACCEPTED"
    except MissionError as exc:
        out = str(exc)
    elapsed_ms = (time.perf_counter() - t0) * 1e3
    peak_mb = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    return elapsed_ms, peak_mb, out


def _command(path: Path) -> tuple[float, float, int]:
    """Wall seconds, peak RSS (MB) and exit code of ``mpcflight check`` on ``path``, in a fresh child."""
    t0 = time.perf_counter()
    pid = os.fork()
    if pid == 0:  # the child: measured alone (RUSAGE_CHILDREN would sum every child so far)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        os.execv(str(MPCFLIGHT), [str(MPCFLIGHT), "check", str(path)])
    _, status, usage = os.wait4(pid, 0)
    return time.perf_counter() - t0, usage.ru_maxrss / 1024.0, os.waitstatus_to_exitcode(status)


def main() -> None:
    cases = {**MISSION_BOMBS, **MISSION_DEEP, "value bomb 8x9 in the description": HEAD + list_bomb(8, 9)}
    print(f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'file':40s} {'bytes':>6s} {'load ms':>8s} {'peak MB':>8s} {'err chars':>9s} {'check s':>8s} "
          f"{'check MB':>8s} {'rc':>3s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name, text in cases.items():
            path = Path(tmp) / "hostile.yaml"
            path.write_text(text, encoding="utf-8")
            ms, peak, out = _in_process(path)
            wall, rss, rc = _command(path)
            print(f"{name:40s} {len(text):6d} {ms:8.1f} {peak:8.2f} {len(out):9d} {wall:8.2f} {rss:8.0f} {rc:3d}")


if __name__ == "__main__":
    main()
