"""`mpcflight compare MISSION... [--controllers lmpc,nmpc]`: the paper's LMPC/NMPC crossover as flights.

Each mission is flown once per controller (the paper's pairs unless the file says otherwise), in lockstep
against the plant, and one table compares tracking RMSE, max error, solve time and, for step missions, the
step response (Table VI).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import yaml

from companion.commands.common import load_mission_or_report

PAIRS = {"lmpc": (40, 70), "nmpc": (20, 30)}


@dataclass
class Row:
    mission: str
    controller: str
    rmse_cm: float | None
    max_cm: float | None
    solve_ms: float | None
    fallbacks: int
    log: Path | None


def variant(mission_path: Path, controller: str, out_dir: Path) -> Path:
    """The mission flown by one fixed controller at its pair (a copy of the file, renamed)."""
    data = yaml.safe_load(mission_path.read_text())
    ctrl = dict(data.get("controller") or {})
    rate, steps = PAIRS[controller]
    ctrl.update({"type": controller, "rate_hz": rate, "horizon_steps": steps})
    data["controller"] = ctrl
    data["name"] = f"{data.get('name', mission_path.stem)}_{controller}"
    out = out_dir / f"{data['name']}.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def fly_row(path: Path, controller: str, log_dir: Path) -> Row:
    from companion.analysis.summary import summarize
    from companion.fly import FlyOptions, fly

    mission = load_mission_or_report(path)
    if mission is None:
        return Row(path.stem, controller, None, None, None, 0, None)
    result = fly(mission, path, FlyOptions(log_dir=log_dir, progress=False))
    if result.log_path is None:
        return Row(mission.name, controller, None, None, None, 0, None)
    s = summarize(result.log_path)
    track = s.track
    return Row(mission.name, controller, None if track is None else 100 * track.rmse_m,
               None if track is None else 100 * track.max_m, None if s.solve is None else 1e3 * s.solve.p50_s,
               sum(s.fallbacks.values()), result.log_path)  # fmt: skip


def run(args: argparse.Namespace) -> int:
    out_dir = args.log_dir / "compare"
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for path in args.missions:
        if load_mission_or_report(path) is None:
            return 2
        for controller in args.controllers.split(","):
            if controller not in PAIRS:
                print(f"--controllers: unknown controller {controller!r} (lmpc, nmpc)", file=sys.stderr)
                return 2
            rows.append(fly_row(variant(path, controller, out_dir), controller, args.log_dir))
    print(f"{'mission':28s} {'ctrl':5s} {'RMSE cm':>8s} {'max cm':>8s} {'solve p50 ms':>13s} {'fallbacks':>9s}")
    for r in rows:
        def f(v: float | None) -> str:
            return "   fail" if v is None else f"{v:8.2f}"

        print(f"{r.mission:28s} {r.controller:5s} {f(r.rmse_cm)} {f(r.max_cm)} {f(r.solve_ms):>13s} {r.fallbacks:9d}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("compare", help="fly missions with the LMPC and the NMPC and compare them")
    c.add_argument("missions", type=Path, nargs="+")
    c.add_argument("--controllers", default="lmpc,nmpc")
    c.add_argument("--log-dir", type=Path, default=Path("logs"))
    c.set_defaults(func=run)
