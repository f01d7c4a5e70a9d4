"""A signed lockstep flight end to end: `fly --signing-key` gives the key file to both processes, the plant
obeys the companion's signed stream, and refuses nothing (every frame it got was signed and fresh)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from companion.mission.schema import load_mission
from flightcore.signing import write_signing_key
from mpcflight.analysis.summary import summarize
from mpcflight.fly import FlyOptions, fly

pytestmark = pytest.mark.slow
MISSIONS = Path(__file__).resolve().parents[2] / "missions"


def _short_hover(tmp_path: Path) -> Path:
    data = yaml.safe_load((MISSIONS / "hover.yaml").read_text())
    data.update(name="hover_signed", start_hold_s=0.5, end_hold_s=0.5)
    data["trajectory"]["duration_s"] = 2.0
    path = tmp_path / "hover_signed.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_signed_lockstep_flight(tmp_path):
    key_file = tmp_path / "link.key"
    write_signing_key(key_file)
    mission_path = _short_hover(tmp_path)
    opts = FlyOptions(log_dir=tmp_path / "logs", progress=False, keep_parts=True, signing_key_file=key_file)
    result = fly(load_mission(mission_path), mission_path, opts)
    assert result.returncode == 0, f"signed flight failed (companion rc {result.companion_rc})"
    summary = summarize(result.log_path)
    assert summary.track is not None and summary.track.rmse_m < 0.05
    (stats_path,) = (tmp_path / "logs" / ".parts").glob("*/plant_stats.json")
    stats = json.loads(stats_path.read_text())
    link = stats["links"]["offboard"]
    assert stats["signing"] is True
    assert link["setpoints_accepted"] >= summary.control_ticks > 0
    assert (link["rx_unsigned"], link["rx_bad_signature"], link["rx_replayed"], link["rx_bad"]) == (0, 0, 0, 0)


def test_fly_refuses_a_bad_key_file_before_starting_anything(tmp_path, capsys):
    bad = tmp_path / "bad.key"
    bad.write_text("not a key")
    mission_path = _short_hover(tmp_path)
    opts = FlyOptions(log_dir=tmp_path / "logs", progress=False, signing_key_file=bad)
    result = fly(load_mission(mission_path), mission_path, opts)
    assert result.returncode == 2 and result.log_path is None
    assert f"fly: {bad}: a signing key file holds 32 raw bytes or 64 hex characters" in capsys.readouterr().err
