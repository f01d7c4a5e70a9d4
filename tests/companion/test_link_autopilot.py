"""Autopilot profiles picked from real HEARTBEATs, their mode commands obeyed by the autopilot peer."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.link.autopilot import (
    ArduCopterProfile,
    AutopilotConfigError,
    PX4Profile,
    UnsupportedAutopilotError,
    configure_autopilot,
    select_profile,
)
from companion.link.connection import AutopilotInfo
from tests.link_peer import ARDUPILOT, PX4, linked, run, wait_until

CUSTOM = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # 1


def _hb(autopilot: int, mav_type: int = mav2.MAV_TYPE_QUADROTOR, base_mode: int = 0, custom_mode: int = 0):
    return AutopilotInfo(1, 1, autopilot, mav_type, base_mode, custom_mode, 0, 3)


def test_px4_profile_over_the_wire() -> None:
    async def main() -> None:
        async with linked(autopilot=PX4) as (link, _peer):
            profile = select_profile(link.autopilot)
            assert isinstance(profile, PX4Profile) and profile.name == "PX4"
            assert profile.setpoint_stream_required_before_offboard
            assert profile.param_bytewise
            assert not profile.is_offboard(link.autopilot)
            # PX4: DO_SET_MODE base mode "custom", main mode 6 = OFFBOARD (px4_custom_mode.h)
            spec = profile.offboard_mode_command()
            assert spec.command == mav2.MAV_CMD_DO_SET_MODE and spec.params[:3] == (CUSTOM, 6.0, 0.0)
            assert await link.command_long(spec.command, spec.params) == mav2.MAV_RESULT_ACCEPTED
            await wait_until(lambda: profile.is_offboard(link.autopilot), what="OFFBOARD in heartbeat")
            assert profile.mode_name(link.autopilot) == "OFFBOARD"
            # Hold = AUTO (4) . LOITER (3); land = AUTO . LAND (6)
            for spec, name in (
                (profile.hold_mode_command(), "AUTO.LOITER"),
                (profile.land_command(), "AUTO.LAND"),
            ):
                await link.command_long(spec.command, spec.params)
                await wait_until(lambda n=name: profile.mode_name(link.autopilot) == n, what=name)
                assert not profile.is_offboard(link.autopilot)
            assert not profile.armed(link.autopilot)
            arm = profile.arm_command(True)
            assert arm.command == mav2.MAV_CMD_COMPONENT_ARM_DISARM and arm.params[0] == 1.0
            await link.command_long(arm.command, arm.params)
            await wait_until(lambda: profile.armed(link.autopilot), what="armed")
            assert profile.arm_command(False, force=True).params[:2] == (0.0, 21196.0)

    run(main())


def test_ardupilot_profile_over_the_wire() -> None:
    params = {"GUID_OPTIONS": (1.0, mav2.MAV_PARAM_TYPE_INT32),  # some other option already set
              "MAV_GCS_SYSID": (255.0, mav2.MAV_PARAM_TYPE_INT16), "FS_GCS_ENABLE": (0.0, mav2.MAV_PARAM_TYPE_INT8),
              "MOT_THST_HOVER": (0.39, mav2.MAV_PARAM_TYPE_REAL32),
              "MOT_SPOOL_TIME": (0.5, mav2.MAV_PARAM_TYPE_REAL32)}

    async def main() -> None:
        async with linked(autopilot=ARDUPILOT, params=params) as (link, peer):
            profile = select_profile(link.autopilot)
            assert isinstance(profile, ArduCopterProfile)
            assert not profile.setpoint_stream_required_before_offboard
            assert "climb" in profile.thrust_semantics
            # ArduCopter custom modes (ArduCopter/mode.h): GUIDED 4, BRAKE 17 (holds without a pilot), LAND 9
            for spec, number, name in (
                (profile.offboard_mode_command(), 4, "GUIDED"),
                (profile.hold_mode_command(), 17, "BRAKE"),
                (profile.land_command(), 9, "LAND"),
            ):
                assert spec.params[:2] == (CUSTOM, float(number))
                await link.command_long(spec.command, spec.params)
                await wait_until(lambda n=name: profile.mode_name(link.autopilot) == n, what=name)
                assert profile.is_offboard(link.autopilot) == (name == "GUIDED")
            report = await configure_autopilot(link, profile)
            assert report.params["GUID_OPTIONS"] == 9.0  # bit 3 added, bit 0 kept
            assert peer.params["GUID_OPTIONS"][0] == 9.0
            assert report.hover_thrust == pytest.approx(0.39)
            intervals = {s.msg_id: 1e6 / s.rate_hz if s.rate_hz else -1.0 for s in profile.stream_requests()}
            assert peer.message_intervals == pytest.approx(intervals)
            assert intervals[mav2.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(1e6 / 50.0)
            # unread high-rate streams are stopped (interval -1), not left at the autopilot's default
            unread = (mav2.MAVLINK_MSG_ID_HIGHRES_IMU, mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
            assert [intervals[i] for i in unread] == [-1.0, -1.0]

    run(main())


def test_ardupilot_guided_nogps() -> None:
    profile = ArduCopterProfile(guided_nogps=True)
    assert profile.offboard_mode_command().params[1] == 20.0
    hb = _hb(ARDUPILOT, base_mode=CUSTOM, custom_mode=20)
    assert profile.is_offboard(hb) and profile.mode_name(hb) == "GUIDED_NOGPS"


def test_ardupilot_refuses_to_fly_when_thrust_would_be_climb_rate() -> None:
    params = {"GUID_OPTIONS": (0.0, mav2.MAV_PARAM_TYPE_INT32)}

    async def main() -> None:
        read_only = frozenset({"GUID_OPTIONS"})  # an autopilot that will not take the write
        async with linked(autopilot=ARDUPILOT, params=params, read_only_params=read_only) as (link, peer):
            with pytest.raises(AutopilotConfigError, match=r"GUID_OPTIONS.*climb rate"):
                await configure_autopilot(link, select_profile(link.autopilot))
            assert peer.message_intervals == {}  # nothing requested from an autopilot we will not fly

    run(main())
    with pytest.raises(AutopilotConfigError, match="GUID_OPTIONS"):
        ArduCopterProfile().check_params({})


def test_px4_configure_requests_streams_only() -> None:
    async def main() -> None:
        async with linked(autopilot=PX4) as (link, peer):
            profile = PX4Profile(rates_hz={"HIGHRES_IMU": 200.0, "ATTITUDE": 0.0})
            report = await configure_autopilot(link, profile)
            assert report.params == {} and set(report.stream_results.values()) == {mav2.MAV_RESULT_ACCEPTED}
            assert peer.message_intervals[mav2.MAVLINK_MSG_ID_HIGHRES_IMU] == pytest.approx(5000.0)
            assert peer.message_intervals[mav2.MAVLINK_MSG_ID_ATTITUDE] == -1.0  # stopped
            assert not [m for m in peer.received if m.get_type() == "PARAM_SET"]

    run(main())


def test_stream_rate_overrides_validated() -> None:
    with pytest.raises(ValueError, match="NOT_A_MESSAGE"):
        PX4Profile(rates_hz={"NOT_A_MESSAGE": 10.0}).stream_requests()
    with pytest.raises(ValueError, match="HIGHRES_IMU"):
        PX4Profile(rates_hz={"HIGHRES_IMU": -1.0}).stream_requests()


@pytest.mark.parametrize(
    ("autopilot", "mav_type", "needle"),
    [
        (mav2.MAV_AUTOPILOT_GENERIC, mav2.MAV_TYPE_QUADROTOR, "MAV_AUTOPILOT_GENERIC"),
        (mav2.MAV_AUTOPILOT_PX4, mav2.MAV_TYPE_FIXED_WING, "MAV_TYPE_FIXED_WING"),
        (mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, mav2.MAV_TYPE_GROUND_ROVER, "MAV_TYPE_GROUND_ROVER"),
    ],
)
def test_unsupported_autopilots_named(autopilot: int, mav_type: int, needle: str) -> None:
    with pytest.raises(UnsupportedAutopilotError, match=needle):
        select_profile(_hb(autopilot, mav_type))


def test_hexacopter_supported_by_both() -> None:
    assert isinstance(select_profile(_hb(PX4, mav2.MAV_TYPE_HEXAROTOR)), PX4Profile)
    assert isinstance(select_profile(_hb(ARDUPILOT, mav2.MAV_TYPE_HEXAROTOR)), ArduCopterProfile)


def test_is_landing_recognises_each_autopilots_land_mode() -> None:
    """What a companion started mid-flight reads to decide whether it may take over (companion.flight)."""
    from flightcore import px4

    px4_profile = PX4Profile()
    assert px4_profile.is_landing(_hb(PX4, base_mode=CUSTOM, custom_mode=px4.LAND_MODE))
    for mode in (px4.HOLD_MODE, px4.OFFBOARD_MODE, px4.TAKEOFF_MODE):
        assert not px4_profile.is_landing(_hb(PX4, base_mode=CUSTOM, custom_mode=mode))
    assert not px4_profile.is_landing(_hb(PX4, base_mode=0, custom_mode=px4.LAND_MODE)), "custom mode not enabled"
    copter = ArduCopterProfile()
    assert copter.is_landing(_hb(ARDUPILOT, base_mode=CUSTOM, custom_mode=9))
    assert not copter.is_landing(_hb(ARDUPILOT, base_mode=CUSTOM, custom_mode=5))
