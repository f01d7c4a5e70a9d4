"""`mpcflight plan MISSION...`: the paper's recipe before flight: PFM, AF, solve-time budget, LMPC or NMPC.

Prints the sets' limits, then one table (one row per mission): PFM and AF of each controller (eq. 15-17),
each controller's measured solve time (median / p99) against its sample time and the budget share, and the
choice with its reason; missions with more than one segment list them; a contouring mission (``controller:
mpcc``) adds its path against the MPCC's set (``companion.recipe.contouring``: v_max(s) = sqrt(a_lat / kappa),
where ``max_progress_mps`` exceeds it, the lap time lower bound). ``--json`` prints the same as JSON,
``--figure`` writes a figure like the paper's Fig. 5, ``--compare-paper`` sets the values beside the paper's
Tables III and V and checks Table III's pattern.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from companion.model.vehicle_model import load_vehicle_model
from companion.recipe.contouring import ContouringPlan, contouring_plan
from companion.recipe.recipe import RecipeConfig, choose, measure_budget, segments
from flightcore.cli_args import count, finite_float, writable_file
from flightcore.strict import field_problems
from mpcflight.analysis.recipe_figure import write_figure
from mpcflight.commands import VERBS
from mpcflight.reporting import load_mission_or_report

# Tables III and V of the paper (PFM and AF in %, a_max m/s², v_max m/s), keyed by our mission names.
PAPER_TABLES: dict[str, dict[str, float]] = {
    "lissajous_1": {"a_max": 0.17, "v_max": 0.49, "pfm_lmpc": 84.7, "af_lmpc": 88.9, "pfm_nmpc": 97.0, "af_nmpc": 99.9},
    "lissajous_2": {"a_max": 0.37, "v_max": 0.74, "pfm_lmpc": 65.0, "af_lmpc": 75.2, "pfm_nmpc": 93.2, "af_nmpc": 99.5},
    "lissajous_3": {"a_max": 0.76, "v_max": 1.05, "pfm_lmpc": 28.9, "af_lmpc": 48.5, "pfm_nmpc": 84.6, "af_nmpc": 90.4},
    "lissajous_4": {"a_max": 1.48, "v_max": 1.47, "pfm_lmpc": -31.2, "af_lmpc": 8.6, "pfm_nmpc": 62.6, "af_nmpc": 77.5},
    "lissajous_5": {"a_max": 4.12, "v_max": 2.45, "pfm_lmpc": -121.1, "af_lmpc": -69.1, "pfm_nmpc": -0.1,
                    "af_nmpc": 34.8},
    "polygon_mild": {"a_max": 6.1, "v_max": 0.5, "pfm_lmpc": -504.3, "af_lmpc": 85.1, "pfm_nmpc": -40.6,
                     "af_nmpc": 95.6},
    "polygon_agile": {"a_max": 10.1, "v_max": 1.1, "pfm_lmpc": -748.0, "af_lmpc": 46.6, "pfm_nmpc": -102.2,
                      "af_nmpc": 89.2},
    "screw_mild": {"a_max": 0.35, "v_max": 0.73, "pfm_lmpc": 61.9, "af_lmpc": 62.2, "pfm_nmpc": 98.9, "af_nmpc": 99.0},
    "screw_agile": {"a_max": 0.73, "v_max": 1.05, "pfm_lmpc": 19.2, "af_lmpc": 21.9, "pfm_nmpc": 84.2,
                    "af_nmpc": 88.3},
    "zigzag": {"a_max": 10.11, "v_max": 0.47, "pfm_lmpc": -348.1, "af_lmpc": 91.4, "pfm_nmpc": -84.8,
               "af_nmpc": 96.5},
    "lissajous_wind": {"a_max": 0.37, "v_max": 0.74, "pfm_lmpc": 65.0, "af_lmpc": 75.2, "pfm_nmpc": 93.2,
                       "af_nmpc": 99.5},
}
TABLE_III = ("lissajous_1", "lissajous_2", "lissajous_3", "lissajous_4", "lissajous_5")
PAPER_CHOICE = {"lissajous_1": "lmpc", "lissajous_2": "lmpc", "lissajous_3": "lmpc", "lissajous_4": "nmpc",
                "lissajous_5": "nmpc"}


def _plan_one(path: Path, config: Any) -> dict[str, Any] | None:
    mission = load_mission_or_report(path)
    if mission is None:
        return None
    try:
        model = load_vehicle_model(mission.vehicle_model_path())
    except (OSError, ValueError) as exc:
        print(f"{path}: vehicle model {mission.vehicle_model!r}: {exc}", file=sys.stderr)
        return None
    timings = measure_budget(mission, model, config.solves, config.budget_percentile)
    decision = choose(mission, model, config, timings)
    segs = segments(mission, model, config, timings)
    out = {"path": path, "mission": mission, "model": model, "decision": decision, "segments": segs}
    if mission.controller.type == "mpcc":
        try:
            out["contouring"] = contouring_plan(mission, model)
        except (ImportError, LookupError, ValueError) as exc:  # the MPCC's configuration or path: said, not fatal
            out["contouring_note"] = f"{type(exc).__name__}: {exc}"
    return out


def _speed(x: float) -> str:
    return f"{x:.2f} m/s" if math.isfinite(x) else "unbounded"


def contouring_lines(name: str, c: ContouringPlan) -> list[str]:
    """The MPCC's path against its set, as ``plan`` prints it."""
    laps = f"{c.laps:g} laps, " if c.closed else ""
    lines = [
        f"{name}: MPCC path {c.length_m:.2f} m ({'closed' if c.closed else 'open'}, {laps}{c.end_m:.2f} m to the "
        f"end); its set: |a_xy| <= {c.a_lat_mps2:.2f} m/s² in level flight (tilt {c.max_tilt_rad:.3f} rad, "
        f"thrust {c.thrust_n[0]:.2f}..{c.thrust_n[1]:.2f} N), drag included",
        f"    curvature max {c.kappa_max_per_m:.3f} 1/m at s = {c.kappa_max_at_m:.2f} m; v_max(s) (sqrt(a_lat / "
        f"kappa), less the drag's share) lowest {_speed(c.v_max_min_mps)} at s = {c.v_max_min_at_m:.2f} m; "
        f"max_progress_mps {_speed(c.max_progress_mps)}, speed box {c.max_speed_mps:.2f} m/s per axis",
    ]
    if c.slow:
        spans = ", ".join(f"{s.s0_m:.2f}..{s.s1_m:.2f} m (v_max {s.min_v_max_mps:.2f})" for s in c.slow[:6])
        more = f" and {len(c.slow) - 6} more" if len(c.slow) > 6 else ""
        lines.append(f"    max_progress_mps exceeds v_max(s) on {100 * c.slow_fraction:.0f} % of the lap: s {spans}"
                     f"{more}: the MPCC must slow down there or cut the path")
    else:
        lines.append("    max_progress_mps stays within v_max(s) everywhere")
    lines.append(f"    lap time lower bound {c.lap_time_lower_bound_s:.2f} s (integral of ds / min(v_max, "
                 f"max_progress_mps, speed box)); the whole track {c.track_time_lower_bound_s:.2f} s")
    return lines


def _ms(x: float | None) -> str:
    return "   -  " if x is None or not math.isfinite(x) else f"{1e3 * x:6.2f}"


def _timing_cell(t: Any) -> str:
    if not t.available:
        return "unavailable".center(27)
    if not t.measured:
        return f"not measured @{t.rate_hz:g} Hz".center(27)
    return f"{_ms(t.median_s)}/{_ms(t.p99_s)} ms {100 * t.share_judged:5.1f} %{'' if t.fits else '!'}"


def _limits_text(sets: Any, model: Any, timings: dict[str, Any]) -> list[str]:
    d = sets.describe()
    lm, nm = d["lmpc"], d["nmpc"]
    drag = ", ".join(f"{c:.3f}" for c in d["drag_lin_n_per_mps"])
    return [
        f"vehicle model {model.name}: mass {d['mass_kg']:.3f} kg, linear drag D = [{drag}] N/(m/s)",
        f"  LMPC set: |a_xy| <= g * {lm['tilt_rad']:.4f} rad = {lm['horizontal_max_mps2']:.3f} m/s² "
        f"({lm['tilt_source']}; controller tilt limit {lm['controller_max_tilt_rad']:.3f} rad), "
        f"a_z in [{lm['vertical_mps2'][0]:+.2f}, {lm['vertical_mps2'][1]:+.2f}] m/s² "
        f"(thrust {lm['thrust_n'][0]:.2f}..{lm['thrust_n'][1]:.2f} N)",
        f"  NMPC set: R(roll, pitch) [0, 0, T] / m - g e_z, tilt <= {nm['max_tilt_rad']:.3f} rad, "
        f"T in {nm['thrust_n'][0]:.2f}..{nm['thrust_n'][1]:.2f} N (from hover: +{nm['hover_margin_up_mps2']:.2f} / "
        f"-{nm['hover_margin_down_mps2']:.2f} m/s² vertically)",
        f"  each sample's set shifted by the drag -D v_ref / m; budget: p{timings['lmpc'].percentile:g} solve time "
        f"<= {100 * timings['lmpc'].budget_fraction:.0f} % (LMPC) / {100 * timings['nmpc'].budget_fraction:.0f} % "
        "(NMPC) of the sample time",
    ]


def _print_text(plans: list[dict[str, Any]], compare: bool) -> None:
    seen: list[dict] = []
    for p in plans:
        d = p["decision"]
        desc = d.sets.describe()
        if desc not in seen:
            seen.append(desc)
            print("\n".join(_limits_text(d.sets, p["model"], d.timings)))
    print()
    stat = f"p{plans[0]['decision'].timings['lmpc'].percentile:g} share"
    head = (f"{'mission':16s} {'a_max':>6s} {'v_max':>6s} | {'PFM_L %':>8s} {'AF_L %':>7s} | {'PFM_N %':>8s} "
            f"{'AF_N %':>7s} | {'LMPC solve med/p99, ' + stat:^29s} | {'NMPC solve med/p99, ' + stat:^29s} "
            "| choice")
    print(head)
    print("-" * len(head))
    for p in plans:
        d = p["decision"]
        lm, nm, ref = d.metrics["lmpc"], d.metrics["nmpc"], d.reference
        tl, tn = d.timings["lmpc"], d.timings["nmpc"]
        print(f"{p['mission'].name:16s} {ref.max_acc_mps2:6.2f} {ref.max_speed_mps:6.2f} | {100 * lm.pfm:8.1f} "
              f"{100 * lm.af:7.1f} | {100 * nm.pfm:8.1f} {100 * nm.af:7.1f} | {tl.rate_hz:3g} Hz {_timing_cell(tl)} "
              f"| {tn.rate_hz:3g} Hz {_timing_cell(tn)} | {d.controller.upper()}")
    print("  (solve times measured in the in-process closed loop on this machine; '!' = over budget)")
    print()
    for p in plans:
        d = p["decision"]
        fixed = p["mission"].controller.type
        note = "" if fixed == "auto" else f" [the file fixes {fixed.upper()}]"
        print(f"{p['mission'].name}: {d.controller.upper()} ({d.rule}): {d.reason}{note}")
        if len(p["segments"]) > 1:
            for s in p["segments"]:
                sd = s.decision
                lm = sd.metrics["lmpc"]
                print(f"    track {s.t0_s:7.2f}..{s.t1_s:7.2f} s: {sd.controller.upper()} ({sd.rule}) "
                      f"PFM_L {100 * lm.pfm:.1f} % AF_L {100 * lm.af:.1f} %")
        for kind in ("lmpc", "nmpc"):
            t = d.timings[kind]
            if not t.available:
                print(f"    {kind.upper()}: {t.note}")
            elif t.not_solved:
                print(f"    {kind.upper()}: {t.not_solved} of {t.solves} solves ended with a status not accepted "
                      f"(max {1e3 * t.max_s:.1f} ms)")
        if "contouring" in p:
            print("\n".join(contouring_lines(p["mission"].name, p["contouring"])))
        elif "contouring_note" in p:
            print(f"    MPCC: no path plan ({p['contouring_note']})")
    if compare:
        _print_comparison(plans)


def _print_comparison(plans: list[dict[str, Any]]) -> None:
    rows = [p for p in plans if p["mission"].name in PAPER_TABLES]
    print()
    if not rows:
        print("--compare-paper: none of these missions is in the paper's Tables III/V (missions/lissajous_1..5.yaml)")
        return
    print("ours vs paper (Tables III and V)")
    keys = (("a_max", "a_max"), ("v_max", "v_max"), ("pfm_lmpc", "PFM_L"), ("af_lmpc", "AF_L"),
            ("pfm_nmpc", "PFM_N"), ("af_nmpc", "AF_N"))
    head = f"{'mission':16s} " + " ".join(f"{label + ' ours/paper':>19s}" for _, label in keys) + "  choice ours/paper"
    print(head)
    print("-" * len(head))
    for p in rows:
        ours = _row_values(p)
        paper = PAPER_TABLES[p["mission"].name]
        cells = " ".join(f"{ours[k]:9.2f}/{paper[k]:<9.2f}" if k in ("a_max", "v_max")
                         else f"{ours[k]:9.1f}/{paper[k]:<9.1f}" for k, _ in keys)
        paper_choice = PAPER_CHOICE.get(p["mission"].name, "-")
        print(f"{p['mission'].name:16s} {cells}  {p['decision'].feasibility_choice.upper()}/{paper_choice.upper()}")
    checks = table_iii_pattern({p["mission"].name: _row_values(p) | {"choice": p["decision"].feasibility_choice}
                                for p in rows})
    if checks:
        print()
        print("Table III pattern (recipe choice before the budget):")
        for text, ok in checks:
            print(f"  [{'ok' if ok else 'NO'}] {text}")


def _row_values(p: dict[str, Any]) -> dict[str, float]:
    d = p["decision"]
    return {"a_max": d.reference.max_acc_mps2, "v_max": d.reference.max_speed_mps,
            "pfm_lmpc": 100 * d.metrics["lmpc"].pfm, "af_lmpc": 100 * d.metrics["lmpc"].af,
            "pfm_nmpc": 100 * d.metrics["nmpc"].pfm, "af_nmpc": 100 * d.metrics["nmpc"].af}


def table_iii_pattern(values: dict[str, dict[str, Any]]) -> list[tuple[str, bool]]:
    """The paper's qualitative findings on Lissajous (1)-(5), checked on ``values`` (needs all five)."""
    if not all(n in values for n in TABLE_III):
        return []
    v = [values[n] for n in TABLE_III]

    def falling(key: str) -> bool:
        return all(a[key] > b[key] for a, b in itertools.pairwise(v))

    first_negative = next((i for i, r in enumerate(v) if r["pfm_lmpc"] < 0.0), None)
    return [
        ("PFM and AF fall as the trajectory gets more aggressive (both controllers)",
         all(falling(k) for k in ("pfm_lmpc", "af_lmpc", "pfm_nmpc", "af_nmpc"))),
        ("PFM_LMPC turns negative at Lissajous (4)", first_negative == 3),
        ("NMPC above LMPC on both metrics", all(r["pfm_nmpc"] > r["pfm_lmpc"] and r["af_nmpc"] > r["af_lmpc"]
                                                for r in v)),
        ("the recipe picks LMPC for (1)-(3) and NMPC for (4)-(5)",
         [r["choice"] for r in v] == [PAPER_CHOICE[n] for n in TABLE_III]),
    ]


def _as_json(plans: list[dict[str, Any]], compare: bool) -> dict[str, Any]:
    out: dict[str, Any] = {"missions": []}
    for p in plans:
        d = p["decision"]
        entry = {"mission": p["mission"].name, "file": str(p["path"]), "vehicle_model": p["model"].name,
                 "time_critical": p["mission"].time_critical,
                 "max_error_matters": p["mission"].controller.max_error_matters,
                 "mission_controller": p["mission"].controller.type, **d.as_dict(),
                 "segments": [s.as_dict() for s in p["segments"]]}
        if "contouring" in p:
            entry["contouring"] = p["contouring"].as_dict()
        if compare and p["mission"].name in PAPER_TABLES:
            entry["paper"] = PAPER_TABLES[p["mission"].name]
        out["missions"].append(entry)
    if compare:
        values = {p["mission"].name: _row_values(p) | {"choice": p["decision"].feasibility_choice} for p in plans}
        out["table_iii_pattern"] = [{"check": t, "ok": ok} for t, ok in table_iii_pattern(values)]
    return out


def run(args: argparse.Namespace) -> int:
    try:
        config = RecipeConfig(solves=args.solves, lmpc_small_angle_rad=args.lmpc_small_angle_rad,
                              budget_percentile=args.budget_percentile, drag_frame=args.drag_frame)
    except ValidationError as exc:
        first = field_problems(exc, RecipeConfig)[0][0]  # the options, checked as a file's fields are
        print(f"plan: --{str(first.loc[0]).replace('_', '-')}: {first.message}", file=sys.stderr)
        return 2
    plans, bad = [], 0
    for path in args.missions:
        plan = _plan_one(path, config)
        if plan is None:
            bad += 1
        else:
            plans.append(plan)
    if plans:
        if args.json:
            print(json.dumps(_as_json(plans, args.compare_paper), indent=2))
        else:
            _print_text(plans, args.compare_paper)
        if args.figure is not None:
            try:
                args.figure.parent.mkdir(parents=True, exist_ok=True)
                written = write_figure([(p["mission"].name, p["decision"], p["model"]) for p in plans], args.figure)
            except (OSError, ValueError) as exc:
                print(f"{args.figure}: cannot write the figure: {exc}", file=sys.stderr)
                return 2
            print(f"figure: {written}", file=sys.stderr if args.json else sys.stdout)
    return 2 if bad else 0


FIGURE_FORMATS = (".png", ".pdf", ".svg")


def _figure_path(text: str) -> Path:
    """A figure file the plan can write: checked before the solve-time measurement, which takes a while."""
    path = writable_file(text)
    if path.suffix.lower() not in FIGURE_FORMATS:
        raise argparse.ArgumentTypeError(f"{path}: the format comes from the suffix: {', '.join(FIGURE_FORMATS)}")
    return path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help=VERBS["plan"])
    p.add_argument("missions", type=Path, nargs="+")
    p.add_argument("--figure", type=_figure_path, help="write a figure like the paper's Fig. 5 (png, pdf, svg)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the table")
    p.add_argument("--compare-paper", action="store_true", help="set the values beside the paper's Tables III/V")
    p.add_argument("--solves", type=count, default=300,
                   help="closed-loop solves per controller for the budget (0: do not measure)")
    p.add_argument("--budget-percentile", type=finite_float, default=99.0,
                   help="solve-time percentile judged against the budget (default 99; 50 = median, for a "
                        "machine busy with other work)")
    p.add_argument("--lmpc-small-angle-rad", type=finite_float, default=None,
                   help="the LMPC set's small-angle tilt bound (default: 1 %% linearisation error, 0.1415 "
                        "rad)")
    p.add_argument("--drag-frame", choices=("demand", "shifted"), default="demand",
                   help="judge the demand a + D v / m against the set at rest (default), or a against the "
                        "drag-shifted set (docs/recipe.md)")
    p.set_defaults(func=run)
