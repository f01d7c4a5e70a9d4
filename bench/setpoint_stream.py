"""Fingerprint the setpoints a lockstep flight sends, to show that a refactor left behaviour unchanged.

Flies each mission in lockstep (fixed seeds from the mission files), reads ``/companion/control`` back from the
run log and hashes every field that does not depend on the wall clock (``solve_time_s``, ``late_s`` and
``deadline_miss`` do), as the exact bytes of their JSON encoding. Two trees give the same fingerprint only if they
sent bit-identical setpoint streams.

    .venv/bin/python bench/setpoint_stream.py --out /tmp/after.json
    .venv/bin/python bench/setpoint_stream.py --src /tmp/before --fly-module companion --out /tmp/before.json
    .venv/bin/python bench/setpoint_stream.py --compare /tmp/before.json /tmp/after.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mpcflight.logread import read_messages

CONTROL_TOPIC = "/companion/control"
WALL_CLOCK_FIELDS = frozenset({"solve_time_s", "late_s", "deadline_miss"})
MISSIONS = ("missions/lissajous_2.yaml", "missions/polygon_agile.yaml", "missions/faults_demo.yaml")


def stream_fingerprint(log_path: Path) -> dict:
    """SHA-256 over the control records without their wall-clock fields, and the tick count."""
    digest = hashlib.sha256()
    ticks = 0
    for msg in read_messages(log_path, {CONTROL_TOPIC}):
        kept = {k: v for k, v in sorted(msg.data.items()) if k not in WALL_CLOCK_FIELDS}
        digest.update(json.dumps([msg.log_time_ns, kept], sort_keys=True).encode())
        ticks += 1
    return {"sha256": digest.hexdigest(), "ticks": ticks}


def fly_and_fingerprint(src: Path, fly_module: str, mission: str, log_dir: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src))
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", fly_module, "fly", str(src / mission), "--log-dir", str(log_dir), "--no-progress"],
        cwd=src, env=env, capture_output=True, text=True,
    )
    logs = sorted(log_dir.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    if not logs:
        raise SystemExit(f"{mission}: no log (rc {proc.returncode})\n{proc.stderr[-2000:]}")
    out = stream_fingerprint(logs[-1])
    out.update(rc=proc.returncode, wall_s=round(time.perf_counter() - t0, 1))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", type=Path, default=Path(__file__).resolve().parents[1], help="the tree to fly")
    ap.add_argument("--fly-module", default="mpcflight", help="the module whose CLI has `fly` (python -m ...)")
    ap.add_argument("--missions", default=",".join(MISSIONS))
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    args = ap.parse_args()
    if args.compare:
        before, after = (json.loads(p.read_text()) for p in args.compare)
        same = True
        for mission in before:
            b, a = before[mission], after.get(mission)
            shas = {r["sha256"] for r in b + (a or [])}  # every run of both trees: one stream
            verdict = "identical" if a and len(shas) == 1 else "DIFFERENT"
            same &= verdict == "identical"
            print(f"{mission:34s} {b[0]['ticks']:6d} ticks  {b[0]['sha256'][:16]}  {verdict}")
        return 0 if same else 1
    result: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mission in args.missions.split(","):
            for k in range(args.repeats):
                log_dir = Path(tmp) / f"{Path(mission).stem}-{k}"
                fp = fly_and_fingerprint(args.src.resolve(), args.fly_module, mission, log_dir)
                result.setdefault(mission, []).append(fp)
                print(f"{mission:34s} run {k}: {fp['ticks']:6d} ticks  {fp['sha256'][:16]}  rc {fp['rc']}  "
                      f"{fp['wall_s']} s", flush=True)
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
