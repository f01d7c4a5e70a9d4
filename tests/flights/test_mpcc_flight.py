"""An MPCC mission flown end to end in lockstep on the plant: the NMPC takes off and holds, the MPCC flies the
path at its own pace until it is done, the mission clock then runs the end hold and the landing (docs/missions.md,
"controller: mpcc"; companion/flight/mission_clock.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.control.mpcc import DONE_DISTANCE_M
from companion.mission.schema import load_mission
from mpcflight.fly import FlyOptions, fly_in_process
from mpcflight.logread import read_messages

pytestmark = pytest.mark.slow

# One lap of a 1 m square (its corners rounded by the periodic spline: 4.4 m). The progress speed is capped
# below the MPCC's default (3 m/s; 5 m/s cut these corners by ~5 cm on average): a contour error of a few cm.
SQUARE = """\
name: square_mpcc
vehicle_model: default_quad
controller:
  type: mpcc
  mpcc:
    approach: nmpc
    max_progress_mps: 0.6
trajectory:
  type: path
  waypoints_enu_m: [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0], [0.0, 1.0, 1.0]]
  closed: true
  speed_mps: 0.5
  acc_mps2: 0.5
takeoff_altitude_m: 1.0
start_hold_s: 1.0
end_hold_s: 1.0
plant:
  airframe: default_quad
  seed: 1
"""


def test_an_mpcc_square_flies_to_its_end_and_lands(tmp_path: Path) -> None:
    path = tmp_path / "square_mpcc.yaml"
    path.write_text(SQUARE)
    result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
    s = result.summary
    assert s is not None and s.log_complete
    messages = [f"{e.kind}: {e.message}" for e in s.events if e.source == "/companion/events"]
    assert result.returncode == 0, messages
    assert "land: mission complete: landing" in messages and "land: landed and disarmed" in messages
    # the track ended because the MPCC was done, not at the time limit
    ends = [m for m in messages if m.startswith("contouring: ")]
    assert len(ends) == 1 and ends[0].startswith("contouring: mpcc done: lap 1/1"), ends
    assert not [m for m in messages if "time limit" in m or m.startswith("fault")], messages

    con = [m.data for m in read_messages(s.path, {"/companion/contouring"})]
    progress = np.array([c["progress_m"] for c in con])
    end_m = con[-1]["end_m"]
    assert end_m == pytest.approx(con[-1]["length_m"])  # one lap
    assert np.all(np.diff(progress) >= 0.0), float(np.diff(progress).min())
    assert progress[-1] >= end_m - DONE_DISTANCE_M and con[-1]["done"] and not any(c["done"] for c in con[:-1])
    contour = np.array([c["contour_m"] for c in con])
    assert contour.mean() < 0.03, f"contour error mean {100 * contour.mean():.1f} cm"

    # while the MPCC flies, the reference is its progress point: the track's tracking error is the error to it
    refs = {m.data["t_s"]: m.data for m in read_messages(s.path, {"/companion/reference"})}
    for c in con:
        r = refs[c["t_s"]]
        assert r["phase"] == "track" and r["pos_enu_m"] == pytest.approx(c["point_enu_m"])
    assert s.track is not None and s.track.rmse_m < 0.05
    flown = [m.data["controller"] for m in read_messages(s.path, {"/companion/control"})]
    assert set(flown) == {"nmpc", "mpcc"} and flown[-1] == "nmpc" and flown.count("mpcc") == len(con)
    truth = [m.data for m in read_messages(s.path, {"/plant/truth"})]
    assert truth[-1]["on_ground"] and max(t["pos_ned_m"][2] for t in truth) <= 1e-6
