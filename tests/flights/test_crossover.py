"""The paper's LMPC/NMPC crossover, flown on the plant in lockstep with the paper's pairs LMPC {40 Hz, 70} and
NMPC {20 Hz, 30}: the LMPC at least as accurate on a mild Lissajous, the NMPC far better on an aggressive one,
and Table VI's way-point step (goal tracking: the horizon holds the current goal, no preview of the jump)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from mpcflight.commands.compare import PAPER_TABLE_VI, Row, fly_row, step_table, variant

pytestmark = pytest.mark.slow
MISSIONS = Path(__file__).resolve().parents[2] / "missions"


def _pair(tmp_path: Path, mission: str, track_s: float | None = None) -> dict:
    path = MISSIONS / f"{mission}.yaml"
    if track_s is not None:  # the first ``track_s`` of the track: the suite's time, the same comparison
        data = yaml.safe_load(path.read_text())
        data["trajectory"]["duration_s"] = track_s
        path = tmp_path / f"{mission}.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False))
    return {c: fly_row(variant(path, c, tmp_path), c, tmp_path / "logs") for c in ("lmpc", "nmpc")}


def test_lmpc_at_least_as_accurate_on_lissajous_2(tmp_path):
    rows = _pair(tmp_path, "lissajous_2", track_s=12.0)
    lmpc, nmpc = rows["lmpc"].rmse_cm, rows["nmpc"].rmse_cm
    assert lmpc is not None and nmpc is not None
    assert lmpc <= 1.2 * nmpc, (lmpc, nmpc)  # "at least as accurate", within run-to-run noise of a few mm
    assert lmpc < 3.0


def test_nmpc_far_better_on_lissajous_4(tmp_path):
    rows = _pair(tmp_path, "lissajous_4")
    lmpc, nmpc = rows["lmpc"].rmse_cm, rows["nmpc"].rmse_cm
    assert nmpc is not None and nmpc < 3.0
    assert lmpc is None or lmpc > 2.0 * nmpc, (lmpc, nmpc)


def _one_step(tmp_path: Path, mission: str) -> dict[str, Row]:
    """One 1 m goal step of a shipped step mission (at 1 s of track, 5 s to settle), flown by both controllers."""
    data = yaml.safe_load((MISSIONS / f"{mission}.yaml").read_text())
    traj = data["trajectory"]
    traj.pop("back_at_s")
    traj.update(repeats=1, step_at_s=1.0, duration_s=6.0)
    data["end_hold_s"] = 0.5
    path = tmp_path / f"{mission}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    rows = {c: fly_row(variant(path, c, tmp_path), c, tmp_path / "logs") for c in ("lmpc", "nmpc")}
    for r in rows.values():
        assert r.log is not None and len(r.steps.get("rise_s", [])) == 1, r
        assert all(r.steps[k][0] is not None for k in ("rise_s", "settling_s")), r.steps
    return rows


def _metric(rows: dict[str, Row], controller: str, key: str) -> float:
    value = rows[controller].steps[key][0]
    assert value is not None
    return value


def test_waypoint_step_on_the_nominal_plant_differs_by_the_tilt_limits(tmp_path):
    """The companion's model is the plant's identified one: the NMPC (0.785 rad of tilt) rises and settles
    faster than the LMPC (held to its 0.1415 rad small-angle bound); neither overshoots, unlike Table VI's
    LMPC (13 %): that gap needs a model mismatch (next test, docs/recipe.md)."""
    rows = _one_step(tmp_path, "waypoint_step")
    assert _metric(rows, "nmpc", "rise_s") < 0.85 * _metric(rows, "lmpc", "rise_s")
    assert _metric(rows, "nmpc", "settling_s") < 0.85 * _metric(rows, "lmpc", "settling_s")
    assert max(_metric(rows, c, "overshoot_pct") for c in ("lmpc", "nmpc")) < 2.0
    lines = step_table(list(rows.values()))
    assert lines[0].startswith("step response (Table VI)") and len(lines) == 3
    assert "13.0 ± 6.2" in lines[1] and "2.5 ± 0.7" in lines[2]  # the paper's overshoot beside ours


def test_waypoint_step_with_a_slow_attitude_loop_shows_table_vi(tmp_path):
    """The plant's attitude loop 1.6x slower than the model (waypoint_step_lag.yaml): the paper's direction,
    the NMPC with lower overshoot and settling time than the LMPC, and a clear LMPC overshoot."""
    rows = _one_step(tmp_path, "waypoint_step_lag")
    lmpc_os, nmpc_os = _metric(rows, "lmpc", "overshoot_pct"), _metric(rows, "nmpc", "overshoot_pct")
    assert lmpc_os > 3.0 and nmpc_os < 0.5 * lmpc_os, (lmpc_os, nmpc_os)
    assert _metric(rows, "nmpc", "settling_s") < _metric(rows, "lmpc", "settling_s")
    assert _metric(rows, "nmpc", "rise_s") < _metric(rows, "lmpc", "rise_s")


def test_step_table_marks_steps_that_never_settle() -> None:
    row = Row("m", "lmpc", 1.0, 2.0, 0.5, 0, None,
              {"rise_s": [1.0, 1.2], "overshoot_pct": [10.0, 14.0], "settling_s": [3.0, None]})
    assert row.step_stat("overshoot_pct") == pytest.approx((12.0, 2.0, 2))
    assert row.step_stat("settling_s") == (3.0, 0.0, 1)
    line = step_table([row])[1]
    assert "3.00 ± 0.00 (1/2)" in line and "12.00 ± 2.00" in line
    assert f"{PAPER_TABLE_VI['lmpc']['settling_s'][0]:.1f}" in line
    assert step_table([Row("m", "nmpc", 1.0, 2.0, 0.5, 0, None)]) == []  # no steps: no table
