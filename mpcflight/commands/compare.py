"""`mpcflight compare MISSION... [--controllers lmpc,nmpc]`: the paper's LMPC/NMPC crossover as flights.

Each mission is flown once per controller (the paper's pairs unless the file says otherwise), in lockstep
against the plant, and one table compares tracking RMSE, max error, solve time and, for step missions, the
step response (Table VI).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from flightcore.cli_args import writable_dir
from flightcore.yaml_safe import safe_load
from mpcflight.analysis.summary import summarize
from mpcflight.commands import VERBS
from mpcflight.fly import FlyOptions, fly
from mpcflight.reporting import load_mission_or_report

PAIRS = {"lmpc": (40, 70), "nmpc": (20, 30)}
# Table VI of the paper (way-point step, five trials in physical reality): mean, std.
PAPER_TABLE_VI: dict[str, dict[str, tuple[float, float]]] = {
    "nmpc": {"rise_s": (1.2, 0.1), "overshoot_pct": (2.5, 0.7), "settling_s": (4.1, 0.5)},
    "lmpc": {"rise_s": (1.3, 0.1), "overshoot_pct": (13.0, 6.2), "settling_s": (5.4, 0.5)},
}
STEP_KEYS = (("rise_s", "Rise time [s]"), ("overshoot_pct", "Overshoot [%]"), ("settling_s", "Settling time [s]"))


@dataclass
class Row:
    mission: str
    controller: str
    rmse_cm: float | None
    max_cm: float | None
    solve_ms: float | None
    fallbacks: int
    log: Path | None
    # step response over the flight's steps (Table VI): key -> one value per step (None: never rose / settled)
    steps: dict[str, list[float | None]] = field(default_factory=dict)

    def step_stat(self, key: str) -> tuple[float, float, int] | None:
        """(mean, std, count of steps that reached it) of one step metric; None without a value."""
        values = [v for v in self.steps.get(key, []) if v is not None]
        return (float(np.mean(values)), float(np.std(values)), len(values)) if values else None


def variant(mission_path: Path, controller: str, out_dir: Path) -> Path:
    """The mission flown by one fixed controller at its pair (a copy of the file, renamed)."""
    data = safe_load(mission_path.read_text())
    ctrl = dict(data.get("controller") or {})
    rate, steps = PAIRS[controller]
    ctrl.update({"type": controller, "rate_hz": rate, "horizon_steps": steps})
    data["controller"] = ctrl
    data["name"] = f"{data.get('name', mission_path.stem)}_{controller}"
    out = out_dir / f"{data['name']}.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def fly_row(path: Path, controller: str, log_dir: Path) -> Row:
    mission = load_mission_or_report(path)
    if mission is None:
        return Row(path.stem, controller, None, None, None, 0, None)
    result = fly(mission, path, FlyOptions(log_dir=log_dir, progress=False))
    if result.log_path is None:
        return Row(mission.name, controller, None, None, None, 0, None)
    s = summarize(result.log_path)
    track = s.track
    m = [st.metrics for st in s.steps]
    steps = {"rise_s": [x.rise_time_s for x in m], "overshoot_pct": [x.overshoot_pct for x in m],
             "settling_s": [x.settling_time_s for x in m]} if m else {}
    return Row(mission.name, controller, None if track is None else 100 * track.rmse_m,
               None if track is None else 100 * track.max_m, None if s.solve is None else 1e3 * s.solve.p50_s,
               sum(s.fallbacks.values()), result.log_path, steps)


def step_table(rows: list[Row]) -> list[str]:
    """Table VI beside the paper's: per mission with steps, each metric as mean ± std per controller."""
    lines: list[str] = []
    for r in rows:
        if not r.steps:
            continue
        n = len(r.steps["rise_s"])
        paper = PAPER_TABLE_VI.get(r.controller, {})
        cells = []
        for key, label in STEP_KEYS:
            stat = r.step_stat(key)
            ours = "never" if stat is None else f"{stat[0]:.2f} ± {stat[1]:.2f}"
            if stat is not None and stat[2] < n:
                ours += f" ({stat[2]}/{n})"  # some steps never rose / settled
            ref = f"{paper[key][0]:.1f} ± {paper[key][1]:.1f}" if key in paper else "-"
            cells.append(f"{label.split(' [')[0]:>9s} {ours:>16s} / {ref:<11s}")
        lines.append(f"{r.mission:28s} {r.controller:5s} {n:5d}  " + "  ".join(cells))
    if lines:
        lines.insert(0, "step response (Table VI), ours / paper, mean ± std over the steps:")
    return lines


def run(args: argparse.Namespace) -> int:
    out_dir = args.log_dir / "compare"
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for path in args.missions:
        if load_mission_or_report(path) is None:
            return 2
        for controller in args.controllers:
            rows.append(fly_row(variant(path, controller, out_dir), controller, args.log_dir))
    print(f"{'mission':28s} {'ctrl':5s} {'RMSE cm':>8s} {'max cm':>8s} {'solve p50 ms':>13s} {'fallbacks':>9s}")
    for r in rows:
        def f(v: float | None) -> str:
            return "   fail" if v is None else f"{v:8.2f}"

        print(f"{r.mission:28s} {r.controller:5s} {f(r.rmse_cm)} {f(r.max_cm)} {f(r.solve_ms):>13s} {r.fallbacks:9d}")
    for line in step_table(rows):
        print(line)
    return 0


def controllers(text: str) -> list[str]:
    """``lmpc,nmpc`` -> the controllers to fly, each known: refused before the first flight, not after it."""
    names = [name.strip() for name in text.split(",")]
    unknown = [name for name in names if name not in PAIRS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown controller {unknown[0]!r} (known: {', '.join(PAIRS)})")
    return names


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("compare", help=VERBS["compare"])
    c.add_argument("missions", type=Path, nargs="+")
    c.add_argument("--controllers", type=controllers, default="lmpc,nmpc", metavar="NAMES",
                   help="comma-separated, each flown at its paper pair: lmpc (40 Hz x 70), nmpc (20 Hz x 30)")
    c.add_argument("--log-dir", type=writable_dir, default="logs", metavar="DIR",
                   help="where the flights' logs go (the mission variants in DIR/compare/)")
    c.set_defaults(func=run)
