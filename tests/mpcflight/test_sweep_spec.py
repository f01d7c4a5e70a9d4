"""Sweep files and command-line grids: expansion into runs, seeds per trial, validation before anything flies."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
import yaml

from companion.mission.schema import parse_mission
from mpcflight.sweep.spec import SweepError, load_sweep, parse_grid_values

ROOT = Path(__file__).resolve().parents[2]
BASE = ROOT / "sweeps" / "missions" / "lissajous_table1.yaml"


def _sweep_file(tmp_path: Path, **fields) -> Path:
    data = {"name": "t", "mission": str(BASE), **fields}
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_grid_times_trials_expands_trial_major_with_seeds_and_overrides(tmp_path):
    rates, steps = [20, 40, 60], [20, 70]
    sets = {"controller.reference_mode": "full", "plant.wind.mean_ned_mps": [1, 0, 0]}
    path = _sweep_file(tmp_path, trials=3, set=sets, grid={"controller.rate_hz": rates, "horizon": steps})
    sweep = load_sweep(path)
    runs = sweep.runs()
    assert len(runs) == len(rates) * len(steps) * 3
    assert len({r.run_id for r in runs}) == len(runs)
    assert [r.trial for r in runs] == [t for t in range(3) for _ in range(len(rates) * len(steps))]
    base = yaml.safe_load(BASE.read_text())
    for run, (rate, n) in zip(runs, itertools.cycle(itertools.product(rates, steps)), strict=False):
        assert run.params == {"controller.rate_hz": rate, "controller.horizon_steps": n}
        mission = parse_mission(run.mission_yaml)  # the variant is a valid mission
        assert (mission.controller.rate_hz, mission.controller.horizon_steps) == (rate, n)
        assert (run.rate_hz, run.horizon_steps, run.controller) == (rate, n, "lmpc")
        assert mission.controller.reference_mode == "full"
        assert mission.plant["wind"]["mean_ned_mps"] == [1, 0, 0]
        assert mission.plant["mismatch"] == base["plant"]["mismatch"]  # untouched fields stay
        assert mission.plant["seed"] == base["plant"]["seed"] + run.trial
        assert mission.seed == base["seed"] + run.trial
        assert mission.name == run.run_id


def test_fingerprint_is_stable_and_follows_the_mission(tmp_path):
    path = _sweep_file(tmp_path, grid={"controller.rate_hz": [20, 40]})
    a = [r.fingerprint for r in load_sweep(path).runs()]
    assert a == [r.fingerprint for r in load_sweep(path).runs()]
    assert len(set(a)) == 2
    moved = tmp_path / "base.yaml"
    data = yaml.safe_load(BASE.read_text())
    data["start_hold_s"] = 0.7
    moved.write_text(yaml.safe_dump(data))
    b = [r.fingerprint for r in load_sweep(path, mission=moved).runs()]
    assert not set(a) & set(b)


def test_command_line_grid_set_and_trials_without_a_file():
    sweep = load_sweep(mission=BASE, grid=["rate_hz=20:60:20", "weights.q_pos=[[10,10,10],[40,40,60]]"],
                       sets=["start_hold_s=0.5", "controller.type=lmpc"], trials=2)
    runs = sweep.runs()
    assert sweep.name == BASE.stem
    assert sweep.axes == ["controller.rate_hz", "controller.weights.q_pos"]
    assert len(runs) == 3 * 2 * 2
    assert {r.params["controller.rate_hz"] for r in runs} == {20, 40, 60}
    first = parse_mission(runs[0].mission_yaml)
    assert first.start_hold_s == 0.5 and first.controller.weights.q_pos == [10, 10, 10]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("20,40,60", [20, 40, 60]),
        ("20:60:10", [20, 30, 40, 50, 60]),
        ("0.5:1.5:0.5", [0.5, 1.0, 1.5]),
        ("[[0, 0, 0], [1.2, 0, 0]]", [[0, 0, 0], [1.2, 0, 0]]),
        ("lmpc,nmpc", ["lmpc", "nmpc"]),
        ("40", [40]),
    ],
)
def test_grid_values(text, expected):
    assert parse_grid_values(text, "--grid x") == expected


def test_mission_axis_sweeps_over_mission_files(tmp_path):
    other = tmp_path / "other.yaml"
    data = yaml.safe_load((ROOT / "missions" / "lissajous_1.yaml").read_text())
    data["vehicle_model"] = "default_quad"
    other.write_text(yaml.safe_dump(data))
    sweep = load_sweep(_sweep_file(tmp_path, grid={"mission": [str(BASE), str(other)], "rate_hz": [20, 40]}))
    runs = sweep.runs()
    assert len(runs) == 4
    amps = {tuple(parse_mission(r.mission_yaml).trajectory.amplitude_m) for r in runs}
    assert amps == {tuple(yaml.safe_load(BASE.read_text())["trajectory"]["amplitude_m"]),
                    tuple(data["trajectory"]["amplitude_m"])}
    assert {r.cell_id.split("__")[0] for r in runs} == {"mission-lissajous_table1", "mission-other"}


def test_relative_vehicle_model_is_resolved_for_the_variant(tmp_path):
    models = tmp_path / "models"
    models.mkdir()
    (models / "quad.yaml").write_text((ROOT / "companion" / "vehicle_models" / "default_quad.yaml").read_text())
    data = yaml.safe_load(BASE.read_text())
    data["vehicle_model"] = "models/quad.yaml"
    base = tmp_path / "base.yaml"
    base.write_text(yaml.safe_dump(data))
    (run,) = load_sweep(mission=base).runs()
    assert Path(parse_mission(run.mission_yaml).vehicle_model) == (models / "quad.yaml").resolve()


@pytest.mark.parametrize(
    ("fields", "needles"),
    [
        ({"grid": {"controller.rate_hz": [20, -5]}}, ["rate_hz--5", "controller.rate_hz", "must be > 0"]),
        ({"grid": {"controller.rate_hz": [20], "controller.horizon_steps": [200]}},
         ["horizon_steps-200", "horizon too long"]),
        ({"set": {"controler.type": "lmpc"}}, ["controler", "unknown field"]),
        ({"grid": {"controller.rate_hz": []}}, ["grid.controller.rate_hz", "at least 1"]),
        ({"trails": 3}, ["trails: unknown field 'trails' (did you mean 'trials'?)"]),
        ({"trials": 0}, ["trials: must be >= 1, got 0"]),
        ({"table": {"rows": "controller.horizon_steps"}, "grid": {"rate_hz": [20, 40]}},
         ["table.rows", "not a grid axis"]),
        ({"trial_seeds": ["description"]}, ["trial_seeds", "not an integer seed"]),
        ({"set": {"trajectory.type.x": 1}}, ["trajectory.type", "not a mapping"]),
        # the plant's conditions, checked as the plant checks them (the mission schema does not look inside)
        ({"grid": {"plant.mismatch.mass_scale": [1.0, -1]}}, ["mass_scale--1", "plant: mismatch.mass_scale"]),
        ({"set": {"plant.wind.bogus": 1}}, ["every run", "plant: wind.bogus: unknown field 'bogus'"]),
        ({"set": {"plant.airframe": "nope"}}, ["plant: ", "no such airframe"]),
    ],
)
def test_bad_sweeps_fail_before_flying_naming_file_and_field(tmp_path, fields, needles):
    path = _sweep_file(tmp_path, **fields)
    with pytest.raises(SweepError) as err:
        load_sweep(path).runs()
    text = str(err.value)
    assert str(path) in text
    for needle in needles:
        assert needle in text, text


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"grid": ["rate_hz"]}, "expected KEY=VALUE"),
        ({"grid": ["rate_hz=60:20:10"]}, "start <= stop"),
        ({"mission": Path("/nonexistent/m.yaml")}, "cannot read"),
    ],
)
def test_bad_command_lines(kwargs, needle):
    with pytest.raises(SweepError, match=needle):
        load_sweep(**({"mission": BASE} | kwargs)).runs()


def test_missing_or_broken_sweep_file(tmp_path):
    with pytest.raises(SweepError, match="cannot read the sweep file"):
        load_sweep(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(SweepError, match=r"bad.yaml:2:1: YAML syntax error: .*\(opened on line 1\)"):
        load_sweep(bad)
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(SweepError, match="must be a mapping"):
        load_sweep(tmp_path / "list.yaml")
    (tmp_path / "nomission.yaml").write_text("name: x\ngrid: {rate_hz: [20]}\n")
    with pytest.raises(SweepError, match="no base mission"):
        load_sweep(tmp_path / "nomission.yaml").runs()


def test_shipped_sweep_files_expand():
    counts = {"table1": 5 * 6 * 10, "table2": 5 * 3 * 10, "wind": 3 * 2 * 3, "smoke": 4}
    for name, count in counts.items():
        sweep = load_sweep(ROOT / "sweeps" / f"{name}.yaml")
        assert len(sweep.runs()) == count, name


@pytest.mark.parametrize("path", sorted((ROOT / "sweeps").glob("*.yaml")), ids=lambda p: p.name)
def test_every_shipped_sweep_file_loads_and_expands_into_valid_missions(path: Path) -> None:
    sweep = load_sweep(path)
    runs = sweep.runs()
    assert runs and len({r.run_id for r in runs}) == len(runs)
    sweep.table_axes()
