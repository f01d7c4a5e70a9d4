"""Mission file validation: every mistake a user can make is reported with file, line, column and field."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.mission.schema import Mission, MissionError, load_mission, parse_mission
from companion.mission.trajectories import Trajectory

VALID = textwrap.dedent(
    """\
    name: ok
    description: a valid mission
    controller:
      type: lmpc
      rate_hz: 40
      horizon_steps: 70
      weights:
        q_pos: [10, 10, 20]
        r_thrust: 0.5
    trajectory:
      type: lissajous
      centre_enu_m: [0.0, 0.0, 1.5]
      amplitude_m: [1.0, 1.0, 0.4]
      omega_radps: [0.3, 0.6, 0.3]
      phase_rad: [0.7, 1.5, 2.3]
      repeats: 2
    takeoff_altitude_m: 1.0
    start_hold_s: 2.0
    end_hold_s: 2.0
    land: true
    time_critical: false
    plant:
      airframe: default_quad
      wind: {mean_ned_mps: [1.2, 0.0, 0.0]}
      anything: {the: plant validates this}
    seed: 3
    """
)


def line_of(text: str, needle: str) -> int:
    """1-based line of the first occurrence of ``needle``: expected lines come from the text itself."""
    for i, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return i
    raise AssertionError(f"test setup: {needle!r} not in the text")


def problems_of(text: str, tmp_path: Path, name: str = "m.yaml") -> list:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    with pytest.raises(MissionError) as info:
        load_mission(path, check_vehicle_model=False)
    err = info.value
    assert str(path) in str(err)
    for p in err.problems:
        assert str(p).startswith(f"{path}:{p.line}:{p.column}: ")
    return err.problems


def the_problem(text: str, tmp_path: Path):
    found = problems_of(text, tmp_path)
    assert len(found) == 1, [str(p) for p in found]
    return found[0]


def replace(old: str, new: str, text: str = VALID) -> str:
    assert old in text, f"test setup: {old!r} not in the text"
    return text.replace(old, new, 1)


def test_valid_file_loads_with_everything(tmp_path: Path) -> None:
    path = tmp_path / "ok.yaml"
    path.write_text(VALID, encoding="utf-8")
    m = load_mission(path, check_vehicle_model=False)
    assert isinstance(m, Mission) and m.name == "ok" and m.seed == 3
    assert m.plant["anything"] == {"the": "plant validates this"}  # passed through untouched
    assert m.controller.weights.q_pos == [10, 10, 20] and m.controller.weights.q_vel is None
    traj = m.trajectory_obj()
    assert traj is m.trajectory_obj()  # built once
    assert traj.duration_s == pytest.approx(2 * 2 * 3.141592653589793 / 0.3)
    assert m.source_path == path


def test_controller_pairs_follow_the_paper_unless_given() -> None:
    base = "name: c\ntrajectory: {type: hover, position_enu_m: [0, 0, 1], duration_s: 2}\n"
    auto = parse_mission(base, check_vehicle_model=False).controller
    assert auto.type == "auto" and auto.pair("lmpc") == (40.0, 70) and auto.pair("nmpc") == (20.0, 30)
    assert auto.rate_hz is None and auto.horizon_steps is None  # the recipe decides, then asks pair()
    nmpc = parse_mission(base + "controller: {type: nmpc}\n", check_vehicle_model=False).controller
    assert (nmpc.rate_hz, nmpc.horizon_steps) == (20.0, 30)
    text = base + "controller: {type: auto, rate_hz: 25}\n"
    given = parse_mission(text, check_vehicle_model=False).controller
    assert given.pair("nmpc") == (25.0, 30) and given.pair("lmpc") == (25.0, 70)
    # A dump and reload means the same mission (defaults are not frozen into "given" values).
    reloaded = Mission.model_validate(parse_mission(text, check_vehicle_model=False).model_dump())
    assert reloaded.controller.pair("nmpc") == (25.0, 30)
    assert reloaded.trajectory_obj().duration_s == pytest.approx(2.0)


def test_yaml_syntax_error(tmp_path: Path) -> None:
    text = replace("  amplitude_m: [1.0, 1.0, 0.4]", "  amplitude_m: [1.0, 1.0, 0.4")
    p = the_problem(text, tmp_path)
    assert "YAML syntax error" in p.message
    assert p.line == line_of(text, "omega_radps")  # where the parser noticed the unclosed list
    assert f"opened on line {line_of(text, 'amplitude_m')}" in p.message


def test_unknown_field_suggests_the_closest_name(tmp_path: Path) -> None:
    text = replace("  rate_hz: 40", "  rate_hzz: 40")
    p = the_problem(text, tmp_path)
    assert (p.line, p.column) == (line_of(text, "rate_hzz"), 3)
    assert p.field == "controller.rate_hzz"
    assert "unknown field 'rate_hzz'" in p.message and "did you mean 'rate_hz'" in p.message


def test_unknown_top_level_and_trajectory_fields(tmp_path: Path) -> None:
    text = replace("seed: 3", "sed: 3", replace("  phase_rad:", "  phase:"))
    found = problems_of(text, tmp_path)
    assert [(p.line, p.field) for p in found] == [
        (line_of(text, "  phase:"), "trajectory.phase"),
        (line_of(text, "sed: 3"), "sed"),
    ]
    assert "did you mean 'phase_rad'" in found[0].message and "did you mean 'seed'" in found[1].message


def test_wrong_types(tmp_path: Path) -> None:
    text = replace("  horizon_steps: 70", '  horizon_steps: "70"')
    text = replace("land: true", "land: maybe", text)
    text = replace("  rate_hz: 40", "  rate_hz: fast", text)
    found = problems_of(text, tmp_path)
    by_field = {p.field: p for p in found}
    assert set(by_field) == {"controller.rate_hz", "controller.horizon_steps", "land"}
    assert by_field["controller.rate_hz"].line == line_of(text, "rate_hz: fast")
    assert by_field["controller.rate_hz"].message == "must be a number, got 'fast'"
    assert "must be an integer" in by_field["controller.horizon_steps"].message
    assert "true or false" in by_field["land"].message
    assert found == sorted(found, key=lambda p: p.line)  # reported in file order


def test_out_of_range_number(tmp_path: Path) -> None:
    text = replace("  rate_hz: 40", "  rate_hz: -5")
    p = the_problem(text, tmp_path)
    assert (p.line, p.field) == (line_of(text, "rate_hz: -5"), "controller.rate_hz")
    assert p.column == len("  rate_hz: ") + 1  # at the value
    assert p.message == "must be > 0, got -5"


def test_unknown_trajectory_type(tmp_path: Path) -> None:
    text = replace("  type: lissajous", "  type: lisajous")
    p = the_problem(text, tmp_path)
    assert (p.line, p.field) == (line_of(text, "lisajous"), "trajectory.type")
    assert "unknown trajectory type 'lisajous'" in p.message and "did you mean 'lissajous'" in p.message


def test_missing_required_fields(tmp_path: Path) -> None:
    text = replace("name: ok\n", "", replace("  amplitude_m: [1.0, 1.0, 0.4]\n", ""))
    found = problems_of(text, tmp_path)
    by_field = {p.field: p for p in found}
    assert set(by_field) == {"name", "trajectory.amplitude_m"}
    assert all(p.message == "required field missing" for p in found)
    assert by_field["trajectory.amplitude_m"].line == line_of(text, "trajectory:")
    missing_type = the_problem(replace("  type: lissajous\n", ""), tmp_path)
    assert missing_type.field == "trajectory" and "missing 'type'" in missing_type.message


def test_vector_of_wrong_length_and_nan(tmp_path: Path) -> None:
    text = replace("  centre_enu_m: [0.0, 0.0, 1.5]", "  centre_enu_m: [0.0, 1.5]")
    text = replace("    r_thrust: 0.5", "    r_thrust: .nan", text)
    found = problems_of(text, tmp_path)
    assert [(p.line, p.field) for p in found] == [
        (line_of(text, ".nan"), "controller.weights.r_thrust"),
        (line_of(text, "[0.0, 1.5]"), "trajectory.centre_enu_m"),
    ]
    assert "finite" in found[0].message and "must be 3 numbers [x, y, z], got 2" in found[1].message


def test_element_inside_a_list_is_named(tmp_path: Path) -> None:
    text = replace("    q_pos: [10, 10, 20]", "    q_pos: [10, -1, 20]")
    p = the_problem(text, tmp_path)
    assert p.field == "controller.weights.q_pos[1]" and p.line == line_of(text, "[10, -1, 20]")
    assert p.message == "must be >= 0, got -1"


def test_horizon_too_long(tmp_path: Path) -> None:
    text = replace("  horizon_steps: 70", "  horizon_steps: 150", replace("  rate_hz: 40", "  rate_hz: 20"))
    p = the_problem(text, tmp_path)
    assert (p.line, p.field) == (line_of(text, "horizon_steps: 150"), "controller.horizon_steps")
    assert "horizon too long" in p.message and f"{150 / 20:.2f} s" in p.message


def test_literal_choice_typo(tmp_path: Path) -> None:
    text = replace("  type: lmpc", "  type: lmcp")
    p = the_problem(text, tmp_path)
    assert p.field == "controller.type" and "did you mean 'lmpc'" in p.message


def test_repeats_below_one_and_on_a_non_periodic_path(tmp_path: Path) -> None:
    p = the_problem(replace("  repeats: 2", "  repeats: 0"), tmp_path)
    assert p.field == "trajectory.repeats" and p.message == "must be >= 1, got 0"
    open_polygon = textwrap.dedent(
        """\
        name: poly
        trajectory:
          type: polygon
          vertices: [[0, 0, 1], [1, 0, 1], [1, 1, 1]]
          closed: false
          speed_mps: 0.5
          repeats: 3
        """
    )
    p = the_problem(open_polygon, tmp_path)
    assert (p.line, p.field) == (line_of(open_polygon, "repeats"), "trajectory.repeats")
    assert "ends where and as it starts" in p.message


WAYPOINTS = textwrap.dedent(
    """\
    name: wp
    trajectory:
      type: waypoints
      waypoints_enu_m:
        - [0, 0, 1]
        - [1, 0, 1]
        - [1, 1, 1]
      durations_s: [2.0, 3.0]
    """
)


def test_waypoint_mistakes(tmp_path: Path) -> None:
    mission = parse_mission(WAYPOINTS, check_vehicle_model=False)
    assert mission.trajectory_obj().duration_s == pytest.approx(5.0)
    too_few = replace("    - [1, 0, 1]\n    - [1, 1, 1]\n", "", WAYPOINTS)
    p = the_problem(replace("  durations_s: [2.0, 3.0]\n", "", too_few), tmp_path)
    assert p.field == "trajectory.waypoints_enu_m" and "at least 2" in p.message
    negative = replace("[2.0, 3.0]", "[2.0, -3.0]", WAYPOINTS)
    p = the_problem(negative, tmp_path)
    assert (p.field, p.line) == ("trajectory.durations_s[1]", line_of(negative, "durations_s"))
    assert p.message == "must be > 0, got -3.0"
    count = replace("[2.0, 3.0]", "[2.0, 3.0, 1.0]", WAYPOINTS)
    p = the_problem(count, tmp_path)
    assert p.field == "trajectory.durations_s" and "needs 2 entries" in p.message
    repeated = replace("    - [1, 1, 1]", "    - [1, 0, 1]", WAYPOINTS)
    p = the_problem(repeated, tmp_path)
    assert p.field == "trajectory.waypoints_enu_m[2]" and p.line == line_of(repeated, "[1, 0, 1]") + 1


def test_inconsistent_step_and_geometry(tmp_path: Path) -> None:
    step = textwrap.dedent(
        """\
        name: step
        trajectory:
          type: step
          from_enu_m: [0, 0, 1]
          to_enu_m: [1, 0, 1]
          step_at_s: 3.0
          back_at_s: 2.0
          duration_s: 5.0
        """
    )
    p = the_problem(step, tmp_path)
    assert (p.line, p.field) == (line_of(step, "back_at_s"), "trajectory.back_at_s")
    fine = step.replace("step_at_s: 3.0", "step_at_s: 1.0")
    assert Trajectory.from_config(parse_mission(fine).trajectory).goal_changes_s().tolist() == [1.0, 2.0]
    previewed = fine.replace("  duration_s: 5.0", "  duration_s: 5.0\n  preview: true")
    assert parse_mission(previewed).trajectory.preview is True
    assert Trajectory.from_config(parse_mission(previewed).trajectory).goal_changes_s().size == 0
    typo = fine.replace("  duration_s: 5.0", "  duration_s: 5.0\n  preview: \"true\"")
    p = the_problem(typo, tmp_path)
    assert (p.line, p.field) == (line_of(typo, "preview"), "trajectory.preview") and "true or false" in p.message
    short = textwrap.dedent(
        """\
        name: short
        trajectory:
          type: polygon
          vertices: [[0, 0, 1], [0.05, 0, 1], [1, 1, 1]]
          speed_mps: 1.0
          acc_mps2: 1.0
        """
    )
    p = the_problem(short, tmp_path)
    assert p.field == "trajectory.speed_mps" and "too short" in p.message
    underground = textwrap.dedent(
        """\
        name: low
        trajectory:
          type: helix
          centre_enu_m: [0, 0, 1]
          radius_m: 1
          climb_m: -2
          turns: 1
          speed_mps: 1
        """
    )
    p = the_problem(underground, tmp_path)
    assert p.field == "trajectory" and p.line == line_of(underground, "trajectory:")
    assert "goes down to z = -1.00 m" in p.message


def test_gate_mistakes(tmp_path: Path) -> None:
    text = textwrap.dedent(
        """\
        name: g
        trajectory:
          type: gates
          start_enu_m: [0, 0, 1]
          end_enu_m: [3, 0, 1]
          gates:
            - {centre_enu_m: [1, 0, 1], yaw_rad: 0.0}
            - {centre_enu_m: [2, 0, 1], yaw_rad: 3.1416}
        """
    )
    p = the_problem(text, tmp_path)
    assert (p.line, p.field) == (line_of(text, "3.1416"), "trajectory.gates[1].yaw_rad")
    assert "crossed backwards" in p.message
    typo = replace("yaw_rad: 0.0}", "yaw: 0.0}", text)
    p = problems_of(typo, tmp_path)[0]
    assert p.field == "trajectory.gates[0].yaw" and "did you mean 'yaw_rad'" in p.message


def test_duplicate_keys_are_not_silently_overridden(tmp_path: Path) -> None:
    text = VALID + "seed: 4\n"
    p = the_problem(text, tmp_path)
    assert p.line == len(text.splitlines()) and "duplicate key 'seed'" in p.message
    assert f"line {line_of(VALID, 'seed: 3')}" in p.message


def test_not_a_mapping_empty_and_unreadable(tmp_path: Path) -> None:
    assert "must be a mapping" in the_problem("- a\n- b\n", tmp_path).message
    assert "empty" in the_problem("# nothing here\n", tmp_path).message
    with pytest.raises(MissionError, match="cannot read"):
        load_mission(tmp_path / "absent.yaml")
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00name")
    with pytest.raises(MissionError, match=r"bin\.yaml"):
        load_mission(binary)


def test_block_of_the_wrong_kind(tmp_path: Path) -> None:
    text = "name: x\ntrajectory: 5\nplant: [1, 2]\n"
    found = problems_of(text, tmp_path)
    assert [(p.line, p.field) for p in found] == [(2, "trajectory"), (3, "plant")]
    assert "mapping" in found[0].message and "mapping" in found[1].message


def test_vehicle_model_path_must_exist(tmp_path: Path) -> None:
    text = replace("name: ok\n", "name: ok\nvehicle_model: models/nope.yaml\n")
    path = tmp_path / "vm.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(MissionError) as info:
        load_mission(path)
    (p,) = info.value.problems
    assert (p.line, p.field) == (line_of(text, "nope.yaml"), "vehicle_model")
    assert "no vehicle model" in p.message
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "nope.yaml").write_text("name: x\n", encoding="utf-8")
    assert load_mission(path).vehicle_model_path() == tmp_path / "models" / "nope.yaml"


# Every scalar of the valid file, replaced by something a user might type: always a Mission or a MissionError.
_SCALAR_PATHS: list[tuple] = []


def _collect(node, path=()):
    if isinstance(node, dict):
        for k, v in node.items():
            _collect(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _collect(v, (*path, i))
    else:
        _SCALAR_PATHS.append(path)


_collect(yaml.safe_load(VALID))
_JUNK = st.one_of(
    st.sampled_from(["", "nan", ".inf", "-.inf", "~", "[]", "{}", "[1, 2]", "yes", "1e400", "-0", "'7'"]),
    st.sampled_from(["::", "1e300", "-1e300", "1e-300", "[1e300, 1e300, 1e300]", "[0, 0, -5]"]),
    st.integers(-(10**12), 10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(alphabet="abc:[]{}-#&*!|>'\" \t,0123456789.", max_size=12),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.sampled_from(_SCALAR_PATHS), junk=_JUNK)
def test_fuzzed_values_give_mission_or_mission_error(path: tuple, junk: str) -> None:
    data = yaml.safe_load(VALID)
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = "@@JUNK@@"
    text = yaml.safe_dump(data, sort_keys=False).replace("'@@JUNK@@'", junk)
    try:
        parse_mission(text, "fuzz.yaml", check_vehicle_model=False)
    except MissionError as exc:
        assert exc.problems and all(p.line >= 1 and p.column >= 1 for p in exc.problems)
        assert all(str(p).startswith("fuzz.yaml:") for p in exc.problems)
