"""Identification on the plant, where the truth is known: one identification flight per airframe, the fitted
parameters against the plant's own, then missions flown with the packaged, the identified and the true model.

Truth per airframe (with the conditions' mismatch applied, ``plant.preflight.build_airframe``): the hover thrust and
first-order-plus-dead-time attitude response that ``mpcflight.identify.step_response`` measures inside the plant
(no MAVLink), the drag secant at 1 m/s, the true mass. The identification flight is ``missions/identify.yaml``
flown with the packaged model (what a user has before identifying); ``identify`` is given the true mass (a user
weighs the vehicle). Lockstep flights, deterministic per seed.

    .venv/bin/python bench/bench_identify.py                       # 4 airframes x 3 missions x 3 models
    .venv/bin/python bench/bench_identify.py --cases hexa_x --missions lissajous_2 --jobs 1
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

REPO = Path(__file__).resolve().parent.parent
CASES: dict[str, dict[str, Any]] = {
    "default_quad": {"airframe": "default_quad"},
    "hexa_x": {"airframe": "hexa_x"},
    "heavy_quad": {"airframe": "heavy_quad"},
    "mismatched": {"airframe": "default_quad",
                   "mismatch": {"mass_scale": 1.25, "drag_scale": 1.6, "thrust_scale": 1.15}},
    # an attitude loop unlike the packaged model's (missions/waypoint_step_lag.yaml: tau 0.25 s, not 0.15 s)
    "slow_attitude": {"airframe": "default_quad", "params": {"MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0}},
}
MISSIONS = ("lissajous_2", "polygon_agile", "circle_fast")
# identified: what `identify` writes (a first-order lag of tau + dead time); true: step_response's first-order
# fit, as the packaged default_quad; *_dt: with the dead times (`identify --dead-time`; the plant's own FOPDT)
MODELS = ("packaged", "identified", "true", "identified_dt", "true_dt")


def _quiet(fn: Any, *args: Any) -> Any:
    sink = io.StringIO()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        return fn(*args)


def true_model(plant_block: dict[str, Any], dead_time: bool = True) -> dict[str, Any]:
    """The plant's own values, in the model's structure (first order plus dead time, or without)."""
    from mpcflight.identify.step_response import AXES, fit_first_order_delay, identify, vehicle_model_dict
    from plant.autopilot.attitude_control import ATTITUDE_DEFAULTS
    from plant.autopilot.position_control import POSITION_DEFAULTS
    from plant.config import plant_config_from_mapping
    from plant.preflight import build_airframe

    airframe = build_airframe(plant_config_from_mapping(plant_block))
    params = dict(ATTITUDE_DEFAULTS) | dict(POSITION_DEFAULTS) | dict(plant_block.get("params", {}))
    result = identify(airframe, params)
    model = vehicle_model_dict(airframe, params, result, name=f"{plant_block['airframe']}_true")
    if not dead_time:
        return model
    delays = []
    for axis in AXES:
        fopdt = fit_first_order_delay(result["records"][axis])
        model[axis] = {"tau_s": round(fopdt.tau_s, 6), "gain": round(fopdt.gain, 6)}
        if axis != "yaw":
            delays.append(fopdt.delay_s)
    model["attitude_delay_s"] = round(sum(delays) / len(delays), 6)
    return model


def _mission_file(name: str, plant_block: dict[str, Any], model_path: str, out: Path, tag: str) -> Path:
    data = yaml.safe_load((REPO / "missions" / f"{name}.yaml").read_text())
    data["name"] = f"{name}_{tag}"
    data["vehicle_model"] = model_path
    data["plant"] = {**plant_block, "seed": data.get("plant", {}).get("seed", 1)}
    path = out / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def fly(path: Path, log_dir: Path) -> dict[str, Any]:
    from companion.mission.schema import load_mission
    from mpcflight.fly import FlyOptions, fly_in_process

    t0 = time.perf_counter()
    result = _quiet(fly_in_process, load_mission(path), path, FlyOptions(log_dir=log_dir, progress=False))
    s = result.summary
    ends = [e.message for e in s.events if e.source == "/companion/events" and e.kind == "land"] if s else []
    return {"mission": path.stem, "log": str(result.log_path), "wall_s": time.perf_counter() - t0,
            "complete": "mission complete: landing" in ends,
            "rmse_cm": 100 * s.track.rmse_m if s is not None and s.track else math.nan}


def identify_case(case: str, out: Path) -> dict[str, Any]:
    """Truth, identification flight, fit, model files for one airframe."""
    from companion.model.vehicle_model import load_vehicle_model
    from mpcflight.identify.model_fit import identify, model_yaml
    from mpcflight.identify.readers import read_flight

    plant_block = CASES[case]
    case_dir = out / case
    case_dir.mkdir(parents=True, exist_ok=True)
    truth = true_model(plant_block)
    fo = true_model(plant_block, False)
    (case_dir / "true_dt.yaml").write_text(yaml.safe_dump(truth, sort_keys=False))
    (case_dir / "true.yaml").write_text(yaml.safe_dump(fo, sort_keys=False))
    flight = fly(_mission_file("identify", plant_block, "default_quad", case_dir, case), case_dir / "logs")
    series = [read_flight(flight["log"])]
    packaged = load_vehicle_model("default_quad")
    ident = identify(series, packaged, truth["mass_kg"], name=f"{case}_identified")
    (case_dir / "identified.yaml").write_text(model_yaml(ident))
    ident_dt = identify(series, packaged, truth["mass_kg"], True, f"{case}_identified_dt")
    (case_dir / "identified_dt.yaml").write_text(model_yaml(ident_dt))
    m = ident_dt.model  # the fitted parameters as fitted, against the plant's own in the same structure
    rows = []
    for label, got, want in (
        ("hover_thrust", m.hover_thrust, truth["hover_thrust"]),
        *((f"{a}.tau_s", getattr(m, a).tau_s, truth[a]["tau_s"]) for a in ("roll", "pitch", "yaw")),
        *((f"{a}.gain", getattr(m, a).gain, truth[a]["gain"]) for a in ("roll", "pitch", "yaw")),
        ("attitude_delay_s", m.attitude_delay_s, truth["attitude_delay_s"]),
        *((f"{a}.tau_s + delay (written)", getattr(ident.model, a).tau_s, fo[a]["tau_s"]) for a in ("roll", "pitch")),
        *((f"drag_{'xyz'[i]}", m.drag_lin_n_per_mps[i], truth["drag_lin_n_per_mps"][i]) for i in range(3)),
    ):
        rows.append((label, got, want, 100.0 * (got - want) / want if want else math.nan))
    return {"case": case, "rows": rows, "refused": [r.parameter for r in ident.refused],
            "flight_complete": flight["complete"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--missions", default=",".join(MISSIONS))
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", type=Path, help="keep the models and logs here (default: a temporary folder)")
    args = p.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    missions = [m for m in args.missions.split(",") if m]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        p.error(f"unknown case {unknown[0]} (one of {', '.join(CASES)})")
    with tempfile.TemporaryDirectory(prefix="bench_identify_") as tmp:
        out = args.out or Path(tmp)
        t0 = time.perf_counter()
        with ProcessPoolExecutor(args.jobs) as pool:
            fitted = list(pool.map(identify_case, cases, [out] * len(cases)))
        print("## Identified vs the plant's values (one identification flight each)\n")
        print("| airframe | parameter | identified | plant | error % |\n|---|---|---|---|---|")
        for res in fitted:
            for label, got, want, err in res["rows"]:
                print(f"| {res['case']} | {label} | {got:.4g} | {want:.4g} | {err:+.1f} |")
            if res["refused"]:
                print(f"| {res['case']} | refused | {', '.join(res['refused'])} | | |")
        jobs = []
        for case in cases:
            case_dir = out / case
            for name in missions:
                for model in MODELS:
                    model_path = "default_quad" if model == "packaged" else str(case_dir / f"{model}.yaml")
                    path = _mission_file(name, CASES[case], model_path, case_dir, f"{case}_{model}")
                    jobs.append((case, name, model, path))
        with ProcessPoolExecutor(args.jobs) as pool:
            flown = list(pool.map(fly, [j[3] for j in jobs], [out / j[0] / "logs" for j in jobs]))
        table: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
        for (case, name, model, _), row in zip(jobs, flown, strict=True):
            table.setdefault((case, name), {})[model] = row
        print("\n## Tracking RMSE (cm, truth) with each model\n")
        print(f"| airframe | mission | {' | '.join(MODELS)} | identified / true | identified_dt / true_dt |")
        print("|---|---|" + "---|" * (len(MODELS) + 2))
        for (case, name), rows in table.items():
            cells = [f"{rows[m]['rmse_cm']:.2f}" + ("" if rows[m]["complete"] else " (incomplete)") for m in MODELS]
            ratio = rows["identified"]["rmse_cm"] / rows["true"]["rmse_cm"]
            ratio_dt = rows["identified_dt"]["rmse_cm"] / rows["true_dt"]["rmse_cm"]
            print(f"| {case} | {name} | {' | '.join(cells)} | {ratio:.2f} | {ratio_dt:.2f} |")
        print(f"\n{len(flown) + len(fitted)} flights, {time.perf_counter() - t0:.0f} s wall")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
