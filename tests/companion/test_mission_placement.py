"""Missions are placed relative to the take-off point and hold the vehicle's heading unless they set a yaw.

PX4's local z at rest varied -0.39 ... +0.39 m between runs (so "1 m" meant 0.6-1.4 m above the ground) and it
starts facing north, which the old default yaw 0 (east) turned by 90 degrees during the take-off (issue 13,
item 4). The reference stays in the autopilot's local ENU frame (the EKF's and the log's); only the mission's
geometry moves with the take-off point, and its axes stay ENU (no rotation with the heading).
"""

from __future__ import annotations

import asyncio
import math
from types import SimpleNamespace

import numpy as np
import pytest

from companion.mission.reference import mission_reference
from companion.mission.schema import parse_mission

NORTH_RAD = 0.5 * math.pi  # PX4's heading at start, in ENU
LISSAJOUS = """
name: placed
controller: {type: lmpc}
takeoff_altitude_m: 1.0
start_hold_s: 1.0
end_hold_s: 1.0
trajectory:
  type: lissajous
  centre_enu_m: [0.2, -0.1, 1.5]
  amplitude_m: [0.5, 0.5, 0.2]
  omega_radps: [0.5, 1.0, 0.5]
"""


def _mission(extra: str = "", trajectory_extra: str = ""):
    text = LISSAJOUS + (f"  {trajectory_extra}\n" if trajectory_extra else "") + extra
    return parse_mission(text, check_vehicle_model=False)


def _dense(ref) -> np.ndarray:
    return np.linspace(-0.5, ref.duration_s + 0.5, 2001)


@pytest.mark.parametrize("z0", [0.39, -0.39])
def test_positions_are_relative_to_the_takeoff_point_and_the_heading_is_held(z0: float) -> None:
    mission = _mission()
    assert mission.trajectory.yaw_rad is None and mission.frame == "takeoff"
    origin = np.array([0.3, -0.2, z0])
    ref = mission_reference(mission, home_enu_m=origin, takeoff_enu_m=origin, heading_rad=NORTH_RAD)
    plain = mission_reference(mission)  # no vehicle known (plan, check): the local origin, facing east
    assert ref.duration_s == pytest.approx(plain.duration_s)
    t = _dense(ref)
    s, p = ref.sample(t), plain.sample(t)
    np.testing.assert_allclose(s.pos_enu_m, p.pos_enu_m + origin, atol=1e-9)  # the same shape, moved
    np.testing.assert_allclose(s.vel_enu_mps, p.vel_enu_mps, atol=1e-9)
    np.testing.assert_allclose(s.yaw_rad, NORTH_RAD)  # no turn on the take-off, none later
    np.testing.assert_allclose(plain.sample(t).yaw_rad, 0.0)
    np.testing.assert_allclose(s.pos_enu_m[0], origin, atol=1e-12)  # the climb starts where it stands
    hold = ref.sample(ref.phase_spans_s["start_hold"][0]).pos_enu_m[0]
    np.testing.assert_allclose(hold, mission.trajectory_obj().start_pos_enu_m + origin, atol=1e-9)
    # "1 m" is 1 m above the take-off point, wherever the autopilot's local z says the ground is
    np.testing.assert_allclose(ref.pieces[0].end_pos_enu_m, origin + np.array([0.0, 0.0, 1.0]), atol=1e-9)  # the climb
    track = s.pos_enu_m[s.phase == "track"]
    assert float(np.min(track[:, 2])) == pytest.approx(z0 + 1.3, abs=1e-3)


def test_a_mission_yaw_is_flown_whatever_the_heading() -> None:
    mission = _mission(trajectory_extra="yaw_rad: 1.0")
    origin = np.array([0.0, 0.0, 0.39])
    ref = mission_reference(mission, home_enu_m=origin, takeoff_enu_m=origin, heading_rad=NORTH_RAD)
    s = ref.sample(_dense(ref))
    np.testing.assert_allclose(s.yaw_rad, 1.0)
    np.testing.assert_allclose(ref.sample(ref.track_start_s).pos_enu_m[0],
                               mission.trajectory_obj().start_pos_enu_m + origin, atol=1e-9)


def test_frame_local_places_the_mission_in_the_autopilots_frame() -> None:
    mission = _mission(extra="frame: local\n")
    home = np.array([0.3, -0.2, 0.39])
    ref = mission_reference(mission, home_enu_m=home, takeoff_enu_m=home, heading_rad=NORTH_RAD)
    s = ref.sample(_dense(ref))
    np.testing.assert_allclose(s.pos_enu_m[0], home, atol=1e-12)  # the climb still starts where it stands
    track = mission.trajectory_obj()
    t = np.linspace(ref.track_start_s, ref.track_end_s, 50)
    np.testing.assert_allclose(ref.sample(t).pos_enu_m, track.sample(t - ref.track_start_s).pos_enu_m, atol=1e-9)
    np.testing.assert_allclose(s.yaw_rad, NORTH_RAD)  # the frame is about positions: no yaw still holds heading
    np.testing.assert_allclose(ref.pieces[0].end_pos_enu_m, [0.3, -0.2, 1.0], atol=1e-9)  # climb to local z 1 m


def test_schema_yaw_is_optional_and_the_frame_is_checked() -> None:
    from companion.mission.schema import MissionError

    assert _mission(trajectory_extra="yaw_rad: 0.0").trajectory.yaw_rad == 0.0
    with pytest.raises(MissionError, match=r"frame: must be one of takeoff, local"):
        _mission(extra="frame: global\n")


def _companion(mission, pos_enu_m, yaw_rad, *, armed=False):
    from companion.flight.companion import Companion, CompanionOptions

    comp = Companion(mission, CompanionOptions(url="udpin:127.0.0.1:0", progress=False))
    comp.estimate.ekf.initialize(0.0, np.asarray(pos_enu_m, dtype=float), att_rad=np.array([0.0, 0.0, yaw_rad]))
    comp.status.armed = armed
    return comp


def test_the_companion_places_the_mission_where_the_vehicle_stands_facing_its_heading() -> None:
    mission = _mission()
    stand = np.array([0.5, 0.25, -0.39])
    comp = _companion(mission, stand, NORTH_RAD)
    asyncio.run(comp.setup.prepare_flight())
    s = comp.reference.sample(_dense(comp.reference))
    np.testing.assert_allclose(s.yaw_rad, NORTH_RAD, atol=1e-12)
    hold = comp.reference.sample(comp.reference.phase_spans_s["start_hold"][0] + 0.1).pos_enu_m[0]
    np.testing.assert_allclose(hold, mission.trajectory_obj().start_pos_enu_m + stand, atol=1e-9)


def test_an_airborne_takeover_keeps_the_mission_where_the_vehicle_took_off() -> None:
    """Taking over in the air, the take-off point is the autopilot's HOME_POSITION (NED), not the point below."""
    mission = _mission()
    comp = _companion(mission, [1.0, 2.0, 1.4], NORTH_RAD, armed=True)
    home_ned = SimpleNamespace(x=0.1, y=-0.3, z=0.2)  # 0.2 m below the local origin

    async def recv_match(*_args, **_kwargs):
        return home_ned

    comp.link.recv_match = recv_match  # type: ignore[method-assign]
    asyncio.run(comp.setup.prepare_flight())
    ref = comp.reference
    s = ref.sample(_dense(ref))
    np.testing.assert_allclose(s.pos_enu_m[0], [1.0, 2.0, 1.4], atol=1e-12)  # flown from where it is
    hold = ref.sample(ref.phase_spans_s["start_hold"][0]).pos_enu_m[0]
    np.testing.assert_allclose(hold, mission.trajectory_obj().start_pos_enu_m + np.array([-0.3, 0.1, -0.2]), atol=1e-9)
    np.testing.assert_allclose(s.yaw_rad, NORTH_RAD, atol=1e-12)

    async def nothing(*_args, **_kwargs):
        return None

    comp.link.recv_match = nothing  # type: ignore[method-assign]
    asyncio.run(comp.setup.prepare_flight())  # no HOME_POSITION: the local frame's origin
    hold = comp.reference.sample(comp.reference.phase_spans_s["start_hold"][0] + 0.1).pos_enu_m[0]
    np.testing.assert_allclose(hold, mission.trajectory_obj().start_pos_enu_m, atol=1e-9)
