"""Hostile YAML (issue 15): anchor bombs, deep nesting, cycles, aliases as keys. Every user file (mission, plant
conditions, vehicle model, airframe, parameter and sweep files) is refused quickly, in little memory, with a
short error naming the file, the line and the field; the command lines exit 2 without a traceback and leave
nothing behind. Timings and memory are asserted loosely (a busy two-core machine must not fail them)."""

from __future__ import annotations

import re
import subprocess
import sys
import tracemalloc
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import yaml

from companion.mission.schema import MissionError, load_mission, parse_mission
from companion.model.vehicle_model import VehicleModelError, load_vehicle_model
from flightcore.yaml_safe import MAX_DEPTH, YamlLimitError, load_with_nodes, safe_load, short_repr
from mpcflight.sweep.spec import SweepError, load_sweep
from plant.autopilot.params import ParamError, ParamTable
from plant.config import PlantConfigError, check_plant_block, load_plant_config
from plant.dynamics.airframe import AirframeError, load_airframe
from plant.faults.config import parse_fault_spec
from tests.hostile_yaml import (
    HEAD,
    MISSION_BOMBS,
    MISSION_DEEP,
    deep,
    key_bomb,
    list_bomb,
    map_bomb,
)

REPO = Path(__file__).resolve().parents[2]
MPCFLIGHT = REPO / ".venv" / "bin" / "mpcflight"
BIG_MB = 100.0
LONG_LINE = 400  # no error line is longer (the report printed 312 MB)


@contextmanager
def bounded(limit_mb: float = BIG_MB) -> Iterator[None]:
    """The block allocates at most ``limit_mb`` at its peak: an expanded bomb or a deep recursion would not.
    (How long a refusal takes is bench/bench_hostile_yaml.py's to print; pytest-timeout catches a hang.)"""
    tracemalloc.start()
    try:
        yield
    finally:
        peak_mb = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
    assert peak_mb < limit_mb, f"{peak_mb:.0f} MB"


def refused_mission(text: str, tmp_path: Path, name: str = "m.yaml") -> MissionError:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    with bounded(), pytest.raises(MissionError) as info:
        load_mission(path, check_vehicle_model=False, check_plant=check_plant_block)
    err = info.value
    for problem in err.problems:
        assert problem.file == str(path) and problem.line >= 1 and problem.column >= 1, problem
        assert len(str(problem)) < LONG_LINE, str(problem)[:500]
    return err


# ---------------------------------------------------------------------------------------------- missions
@pytest.mark.parametrize("name", sorted(MISSION_BOMBS))
def test_mission_bombs_are_refused_fast_naming_the_line(name: str, tmp_path: Path) -> None:
    text = MISSION_BOMBS[name]
    (problem,) = refused_mission(text, tmp_path).problems
    assert problem.line >= 3 and problem.field, problem  # the line of the alias that crossed the limit
    assert "more than 1,000,000 values" in problem.message or "mapping key must be a plain name" in problem.message


@pytest.mark.parametrize("name", sorted(MISSION_DEEP))
def test_deeply_nested_missions_are_refused_naming_the_field(name: str, tmp_path: Path) -> None:
    (problem,) = refused_mission(MISSION_DEEP[name], tmp_path).problems
    assert f"deeper than {MAX_DEPTH} levels" in problem.message or "cycle" in problem.message, problem
    top = problem.field.split(".")[0].split("[")[0]
    assert top in {"trajectory", "controller", "description", "plant", "c63", "c62", "c64"}, problem


def test_a_value_under_the_limit_is_quoted_short_and_checked_once(tmp_path: Path) -> None:
    """78,125 strings (5**7) fit the limit: they reach the validator, whose message quotes ~80 characters."""
    err = refused_mission(HEAD + list_bomb(7, 5), tmp_path)
    problem = next(p for p in err.problems if p.field == "description")
    assert problem.message.startswith("must be a string, got [[[[") and len(problem.message) < 120, problem
    err = refused_mission(HEAD + map_bomb(7, 5), tmp_path)  # 5**7 mappings walked expanded; each node once here
    assert {p.field for p in err.problems} == {f"k{i}" for i in range(7)}


def test_keys_must_be_plain_names(tmp_path: Path) -> None:
    cases = {  # the text after HEAD (2 lines) -> the line, the field and the words
        "x: &m {a: 1}\ncontroller: {? *m : 1}\n": (4, "controller", "not an alias"),
        "x: &s type\ncontroller: {*s : lmpc}\n": (4, "controller", "not an alias"),
        "controller:\n  ? [1, 2]\n  : 3\n": (4, "controller", "not a list or mapping"),
        "? {a: 1}\n: 3\n": (3, "", "not a list or mapping"),
    }
    for body, (line, field, words) in cases.items():
        (problem,) = refused_mission(HEAD + body, tmp_path).problems
        assert (problem.line, problem.field) == (line, field) and words in problem.message, (body, problem)


def test_a_number_yaml_reads_as_text_says_how_to_write_it(tmp_path: Path) -> None:
    text = HEAD.replace("duration_s: 2", "duration_s: 2e1") + "takeoff_altitude_m: 1e-1\nseed: 1e3\n"
    found = {p.field: p.message for p in refused_mission(text, tmp_path).problems}
    assert found["trajectory.duration_s"] == ("must be a number, got '2e1': write 2.0e+1 or 20 (YAML 1.1 reads 2e1 "
                                              "as text: an exponent needs a dot and a sign)")
    assert "write 1.0e-1 or 0.1" in found["takeoff_altitude_m"]
    assert found["seed"] == "must be an integer, got '1e3': write 1000 (YAML 1.1 reads 1e3 as text)"
    assert safe_load("[2.0e+1, 1.0e-1]") == [20.0, 0.1]  # the spellings it suggests are numbers


def test_a_thousand_bad_items_are_a_hundred_lines_and_a_count(tmp_path: Path) -> None:
    items = ", ".join(["[a, b]"] * 1000)
    text = HEAD.replace("{type: hover, position_enu_m: [0, 0, 1], duration_s: 2}",
                        f"{{type: polygon, speed_mps: 1, vertices: [{items}]}}")
    err = refused_mission(text, tmp_path)
    assert len(err.problems) == 101 and err.problems[-1].message == "and 900 more problems not shown"


def test_a_five_thousand_waypoint_mission_is_well_within_the_limits() -> None:
    points = ", ".join(f"[{i * 0.01:.2f}, 0.0, 1.5]" for i in range(5000))
    text = HEAD + f"waypoints: [{points}]\n"
    root, data = load_with_nodes(text)
    assert root is not None and len(data["waypoints"]) == 5000


def test_shared_values_are_quoted_without_being_expanded() -> None:
    value: list = ["lol"] * 9
    for _ in range(9):
        value = [value] * 9  # 9**10 strings if walked
    with bounded(5.0):
        text = short_repr(value)
    assert len(text) <= 80 and text.startswith("[[[[")
    assert "..." in short_repr("x" * 10_000_000) and len(short_repr("x" * 10_000_000)) <= 80


# ---------------------------------------------------------------------------------------------- plant block
def _plant_mission(block: str) -> str:
    return HEAD + "plant:\n" + "".join(f"  {line}\n" for line in block.splitlines())


PLANT_CASES = {
    "seed: -1": ("plant.seed", "must be >= 0, got -1"),
    "seed: .nan": ("plant.seed", "must be a finite number, got nan"),
    "wind: {mean_ned_mps: [.nan, 0, 0]}": ("plant.wind.mean_ned_mps[0]", "must be a finite number, got nan"),
    "windd: {}": ("plant.windd", "unknown field 'windd' (did you mean 'wind'?)"),
    "airframe: nosuch": ("plant.airframe", "no airframe 'nosuch'; packaged airframes: default_quad"),
    "mismatch: {mass_scale: -1}": ("plant.mismatch.mass_scale", "must be > 0.2, got -1"),
    "faults: ['packet_loss@1+2']": ("plant.faults", "#0 'packet_loss@1+2': loss_pct: required field missing"),
    "faults: ['weak_motor@1+2:rotor=4,thrust_loss_pct=30']": ("plant.faults", "rotor 4: the airframe has 4 rotors"),
}


@pytest.mark.parametrize("block", sorted(PLANT_CASES))
def test_plant_block_problems_come_with_their_line(block: str, tmp_path: Path) -> None:
    field, words = PLANT_CASES[block]
    (problem,) = refused_mission(_plant_mission(block), tmp_path).problems
    assert problem.field == field and words in problem.message, problem
    assert problem.line == HEAD.count("\n") + 2, problem
    parse_mission(_plant_mission(block), "m.yaml", check_vehicle_model=False)  # the onboard parse ignores it


def test_plant_block_problems_are_reported_with_the_mission_s_own() -> None:
    text = _plant_mission("seed: -1\nairframe: nosuch\nbogus: 1") + "land: maybe\n"
    with pytest.raises(MissionError) as info:
        parse_mission(text, "m.yaml", check_vehicle_model=False, check_plant=check_plant_block)
    assert [p.field for p in info.value.problems] == ["plant.seed", "plant.airframe", "plant.bogus", "land"]


# ---------------------------------------------------------------------------------------------- other files
def _airframe_text() -> str:
    return (REPO / "plant" / "airframes" / "default_quad.yaml").read_text()


def _model_text() -> str:
    return (REPO / "companion" / "vehicle_models" / "default_quad.yaml").read_text()


OTHER_FILES: dict[str, tuple[Callable[[Path], object], type[Exception]]] = {
    "conditions": (load_plant_config, PlantConfigError),
    "vehicle model": (load_vehicle_model, VehicleModelError),
    "airframe": (load_airframe, AirframeError),
    "parameters": (lambda p: ParamTable().load_yaml(p), ParamError),
    "sweep": (lambda p: load_sweep(p), SweepError),
}
HOSTILE = {
    "bomb": lambda base: base + list_bomb(9, 9, key="zz", use="zzz"),
    "keys": lambda base: base + key_bomb(9, 5),
    "deep list": lambda base: base + "zz: " + deep("list") + "\n",
    "deep map": lambda base: base + "zz: " + deep("map") + "\n",
    "deep block": lambda base: base + "zz:" + deep("block") + "\n",
}


@pytest.mark.parametrize("kind", sorted(OTHER_FILES))
@pytest.mark.parametrize("hostile", sorted(HOSTILE))
def test_every_user_file_is_refused_fast_with_its_line(kind: str, hostile: str, tmp_path: Path) -> None:
    load, error = OTHER_FILES[kind]
    base = {"conditions": "seed: 1\n", "vehicle model": _model_text(), "airframe": _airframe_text(),
            "parameters": "MPC_THR_HOVER: 0.5\n", "sweep": "name: s\n"}[kind]
    path = tmp_path / "hostile.yaml"
    text = HOSTILE[hostile](base if base.endswith("\n") else base + "\n")
    path.write_text(text, encoding="utf-8")
    with bounded(), pytest.raises(error) as info:
        load(path)
    message = str(info.value)
    assert str(path) in message and len(message) < LONG_LINE and "\n" not in message, message[:500]
    found = re.search(r":(\d+):\d+: |: line (\d+) column \d+: ", message)
    assert found, message
    first = text.count("\n", 0, text.index("zz0" if "zz0" in text else ("k1" if "k1:" in text else "zz"))) + 1
    assert first <= int(found[1] or found[2]) <= text.count("\n") + 1, (first, message)  # a line of the hostile part


def test_a_deep_value_on_the_fault_command_line_is_text_not_a_crash() -> None:
    spec = parse_fault_spec("sensor_bias@1+1:sensor=mocap,bias=" + deep("list"))
    assert isinstance(spec["bias"], str)


def test_limits_are_a_yaml_error_with_a_mark() -> None:
    with pytest.raises(yaml.YAMLError) as info:
        safe_load("a: " + deep("list"))
    assert isinstance(info.value, YamlLimitError) and info.value.problem_mark.line == 0
    assert info.value.field.startswith("a[0][0]")


# ---------------------------------------------------------------------------------------------- command lines
def _run(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, cwd=cwd, timeout=120)


def test_check_refuses_every_hostile_mission_one_line_per_problem(tmp_path: Path) -> None:
    cases = {**MISSION_BOMBS, **MISSION_DEEP, **{f"plant {k}": _plant_mission(k) for k in PLANT_CASES}}
    paths = []
    for i, text in enumerate(cases.values()):
        paths.append(tmp_path / f"m{i}.yaml")
        paths[-1].write_text(text, encoding="utf-8")
    out = _run(str(MPCFLIGHT), "check", *map(str, paths))
    assert out.returncode == 2 and "Traceback" not in out.stderr and not out.stdout, out.stderr[-2000:]
    lines = out.stderr.splitlines()
    assert len(lines) == len(paths), lines  # one problem each
    for path, line in zip(paths, lines, strict=True):
        assert line.startswith(f"{path}:") and len(line) < LONG_LINE, line
        assert line.split(":")[1].isdigit() and line.split(":")[2].isdigit(), line


def test_plant_command_line_refuses_hostile_conditions_in_one_line(tmp_path: Path) -> None:
    for name, text in {"bomb": list_bomb(9, 9), "deep": "wind: " + deep("list") + "\n"}.items():
        path = tmp_path / f"{name}.yaml"
        path.write_text(text, encoding="utf-8")
        for check in (["--check"], []):  # without --check: refused before any socket opens
            out = _run(sys.executable, "-m", "plant", "--conditions", str(path), *check)
            assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
            (line,) = out.stderr.splitlines()
            assert line.startswith(f"plant: {path}:") and len(line) < LONG_LINE, line


def test_fly_with_a_bad_plant_block_says_where_and_leaves_nothing(tmp_path: Path) -> None:
    mission = tmp_path / "bad.yaml"
    mission.write_text(_plant_mission("airframe: default_quad\nseed: -1"), encoding="utf-8")
    logs = tmp_path / "logs"
    out = _run(str(MPCFLIGHT), "fly", str(mission), "--log-dir", str(logs), "--no-progress")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert out.stderr.splitlines() == [f"{mission}:{HEAD.count(chr(10)) + 3}:9: plant.seed: must be >= 0, got -1"]
    assert not logs.exists() or not any(logs.rglob("*")), list(logs.rglob("*"))


def test_a_duplicate_key_in_a_shared_mapping_is_reported_once(tmp_path: Path) -> None:
    text = HEAD + "x: &d {a: 1, a: 2}\ny: [*d, *d, *d]\n"
    (problem,) = refused_mission(text, tmp_path).problems
    assert (problem.line, problem.message) == (3, "duplicate key 'a' (first given on line 3)")
