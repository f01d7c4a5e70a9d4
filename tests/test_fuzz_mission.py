"""Fuzzing mission files: every shipped mission, damaged as text and as structure, is either a usable mission
or a MissionError whose problems each name the file, a line and a message; nothing else is ever raised."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import event, given
from hypothesis import strategies as st

from companion.mission.schema import Mission, MissionError, load_mission, parse_mission
from tests.fuzz_support import fuzz_settings, mutated, mutated_text, mutated_tree

MISSIONS = sorted((Path(__file__).resolve().parent.parent / "missions").glob("*.yaml"))
TEXTS = {p: p.read_text() for p in MISSIONS}
DOCS = {p: yaml.safe_load(t) for p, t in TEXTS.items()}


def _check(parse, source: str) -> None:
    """The contract: a Mission whose trajectory samples finite, or a MissionError that says where and why."""
    try:
        mission = parse()
    except MissionError as exc:
        event("refused")
        assert exc.problems, "a MissionError without problems"
        for problem in exc.problems:
            assert problem.file == source and problem.line >= 1 and problem.column >= 1, problem
            assert problem.message.strip(), problem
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
