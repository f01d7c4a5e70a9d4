"""Fuzzing mission files: every shipped mission, damaged as text and as structure, is either a usable mission
or a MissionError whose problems each name the file, a line and a message; nothing else is ever raised.
Hostile YAML (anchor bombs, deep nesting, long lists, cycles, aliases as keys; tests/hostile_yaml.py) too,
through ``parse_mission`` and through ``mpcflight check``: short lines, exit 2, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import event, given
from hypothesis import strategies as st

from companion.mission.schema import Mission, MissionError, load_mission, parse_mission
from plant.config import check_plant_block
from tests.fuzz_support import fuzz_settings, mutated, mutated_text, mutated_tree
from tests.hostile_yaml import with_hostile_values

REPO = Path(__file__).resolve().parents[2]
LONGEST_LINE = 1000  # an error line: a file name, a field cut to 80 characters, a message cut to 600

MISSIONS = sorted((Path(__file__).resolve().parents[2] / "missions").glob("*.yaml"))
TEXTS = {p: p.read_text() for p in MISSIONS}
DOCS = {p: yaml.safe_load(t) for p, t in TEXTS.items()}


def _check(parse, source: str) -> None:
    """The contract: a Mission whose trajectory samples finite, or a MissionError that says where and why."""
    try:
        mission = parse()
    except MissionError as exc:
        event("refused")
        assert exc.problems and len(exc.problems) <= 101, "a MissionError without problems, or a flood of them"
        for problem in exc.problems:
            assert problem.file == source and problem.line >= 1 and problem.column >= 1, problem
            assert problem.message.strip() and len(str(problem)) < LONGEST_LINE, str(problem)[:2000]
        assert str(exc).startswith(source)
        return
    event("accepted")
    assert isinstance(mission, Mission)
    traj = mission.trajectory_obj()
    times = np.linspace(0.0, traj.duration_s, 50)
    with np.errstate(all="ignore"):
        sample = traj.sample(times)
    assert np.all(np.isfinite(sample.pos_enu_m)) and np.all(np.isfinite(sample.acc_enu_mps2))


@fuzz_settings(800)
@given(data=st.data(), path=st.sampled_from(MISSIONS))
def test_text_damage_is_a_mission_error(data, path):
    text = data.draw(mutated_text(TEXTS[path]))
    _check(lambda: parse_mission(text, str(path)), str(path))


@fuzz_settings(400)
@given(data=st.data(), path=st.sampled_from(MISSIONS))
def test_structural_damage_is_a_mission_error(data, path):
    doc = data.draw(mutated_tree(DOCS[path]))
    text = yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)
    _check(lambda: parse_mission(text, str(path)), str(path))


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz_mission")


@fuzz_settings(300)
@given(data=st.data(), path=st.sampled_from(MISSIONS))
def test_damaged_mission_files_load_or_fail_clearly(data, path, scratch):
    raw = data.draw(st.one_of(mutated(TEXTS[path].encode()), st.binary(max_size=200)))
    target = scratch / path.name  # beside nothing: a relative vehicle model path must not resolve by luck
    target.write_bytes(raw)
    _check(lambda: load_mission(target), str(target))


@fuzz_settings(60)
@given(data=st.data(), path=st.sampled_from(MISSIONS))
def test_hostile_yaml_is_a_short_mission_error(data, path):
    text = data.draw(with_hostile_values(DOCS[path]))
    _check(lambda: parse_mission(text, str(path), check_plant=check_plant_block), str(path))


@fuzz_settings(2)
@given(data=st.data())
def test_check_refuses_hostile_yaml_without_a_traceback(data, scratch):
    """A few examples, each one ``mpcflight check`` over five hostile files (an interpreter start is ~1 s)."""
    paths = []
    for i in range(5):
        source = data.draw(st.sampled_from(MISSIONS))
        paths.append(scratch / f"hostile_{i}.yaml")
        paths[-1].write_text(data.draw(with_hostile_values(DOCS[source])), encoding="utf-8")
    out = subprocess.run([sys.executable, "-m", "mpcflight", "check", *map(str, paths)], capture_output=True,
                         text=True, cwd=REPO, timeout=120)
    assert out.returncode in (0, 2) and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert (out.returncode == 2) == bool(out.stderr), out.stderr[-3000:]
    for line in out.stderr.splitlines():
        assert any(line.startswith(f"{p}:") for p in paths) and len(line) < LONGEST_LINE, line[:2000]
    for p in paths:  # every file answered: OK, or its problems
        assert f"{p}: OK" in out.stdout or f"{p}:" in out.stderr, (p, out.stdout, out.stderr[-3000:])
