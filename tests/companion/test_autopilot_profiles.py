"""The autopilot profiles' flight sequence, unit by unit (issue 13, items 6-11): readiness from the autopilot's
own messages, the parameters written at connect and restored at the end, per-profile streams and hold, the
hover thrust that calibrates the thrust map and the safe hover, and the EKF's input model on the ground.

Over the wire against ``tests/link_peer.AutopilotPeer`` where a parameter exchange is involved; the
companion's logic directly where it is a decision (no process, no plant)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.control.fallback import SafeHover
from companion.flight.companion import Companion, CompanionOptions
from companion.link.autopilot import (
    ARDUPILOT_EKF_READY_FLAGS,
    COPTER_BRAKE,
    COPTER_GUIDED,
    COPTER_LAND,
    FS_GCS_ALWAYS_LAND,
    ArduCopterProfile,
    ConfigureReport,
    PX4Profile,
    Readiness,
    configure_autopilot,
    hover_thrust_disagreement,
    restore_params,
)
from companion.link.measurements import AttitudeMeasurement, VelocityMeasurement
from companion.mission.schema import parse_mission
from companion.model.vehicle_model import GRAVITY_MPS2, load_vehicle_model
from tests.link_peer import ARDUPILOT, PX4, linked, run

INT8, INT16, INT32, REAL32 = (mav2.MAV_PARAM_TYPE_INT8, mav2.MAV_PARAM_TYPE_INT16, mav2.MAV_PARAM_TYPE_INT32,
                              mav2.MAV_PARAM_TYPE_REAL32)
PREARM = mav2.MAV_SYS_STATUS_PREARM_CHECK
COPTER_PARAMS = {
    "GUID_OPTIONS": (0.0, INT32),
    "MAV_GCS_SYSID": (255.0, INT16),
    "FS_GCS_ENABLE": (0.0, INT8),
    "MOT_THST_HOVER": (0.39, REAL32),
    "MOT_SPOOL_TIME": (0.8, REAL32),
    "MAV_OPTIONS": (0.0, INT16),
}
HOVER_MISSION = {
    "name": "profile_hover",
    "controller": {"type": "lmpc"},
    "trajectory": {"type": "hover", "position_enu_m": [0.0, 0.0, 1.0], "duration_s": 6.0},
    "takeoff_altitude_m": 1.0,
}


def _msg(kind: str, **fields):
    return SimpleNamespace(get_type=lambda: kind, **fields)


# ------------------------------------------------------------------------------------------ readiness
def test_readiness_names_what_is_missing_from_the_autopilots_own_messages():
    r = ArduCopterProfile().readiness()
    assert r.ekf_flags_required == ARDUPILOT_EKF_READY_FLAGS
    assert r.missing(False, False) == ["no position (LOCAL_POSITION_NED)", "no attitude (ATTITUDE)"]
    assert r.missing(True, True) == [], "a check the autopilot never reports is not waited for"
    r.on_message(_msg("EKF_STATUS_REPORT", flags=mav2.EKF_ATTITUDE | mav2.EKF_UNINITIALIZED))
    r.on_message(_msg("SYS_STATUS", onboard_control_sensors_present=PREARM, onboard_control_sensors_health=0))
    assert r.on_message(_msg("STATUSTEXT", severity=3, text=b"PreArm: EKF3 waiting for GPS config data", id=0,
                             chunk_seq=0)) == "PreArm: EKF3 waiting for GPS config data"
    missing = r.missing(True, True)
    assert len(missing) == 2
    assert "EKF not ready" in missing[0] and "lacking 0x2e" in missing[0]
    assert "pre-arm checks failing" in missing[1] and "EKF3 waiting for GPS" in missing[1]
    r.on_message(_msg("EKF_STATUS_REPORT", flags=ARDUPILOT_EKF_READY_FLAGS | mav2.EKF_POS_HORIZ_ABS))
    r.on_message(_msg("SYS_STATUS", onboard_control_sensors_present=PREARM, onboard_control_sensors_health=PREARM))
    assert r.missing(True, True) == []
    # PX4 sends no EKF_STATUS_REPORT: its readiness is the pre-arm bit and the state
    px4 = PX4Profile().readiness()
    px4.on_message(_msg("EKF_STATUS_REPORT", flags=0))
    assert px4.missing(True, True) == []


def test_statustext_chunks_are_joined():
    r = Readiness()
    first = "x" * 50
    assert r.on_message(_msg("STATUSTEXT", severity=4, text=first, id=7, chunk_seq=0)) is None
    assert r.on_message(_msg("STATUSTEXT", severity=4, text="tail", id=7, chunk_seq=1)) == first + "tail"
    assert r.last_text == first + "tail"


# ------------------------------------------------------------------------------------------ hold, streams
def test_arducopter_hold_is_brake_not_loiter_and_land_without_a_position():
    """LOITER takes its climb rate from the throttle stick: with no RC it descends at 2.5 m/s (issue 13, 9)."""
    assert ArduCopterProfile().hold_mode_command().params[1] == float(COPTER_BRAKE)
    assert ArduCopterProfile(guided_nogps=True).hold_mode_command().params[1] == float(COPTER_LAND)
    assert ArduCopterProfile().offboard_mode_command().params[1] == float(COPTER_GUIDED)


def test_arducopter_streams_only_what_it_can_send():
    names = {s.name for s in ArduCopterProfile().stream_requests()}
    assert "ALTITUDE" not in names, "ArduCopter: 'No ap_message for mavlink id (141)'"
    assert {"ATTITUDE", "LOCAL_POSITION_NED", "SYS_STATUS", "EXTENDED_SYS_STATE", "EKF_STATUS_REPORT"} <= names
    override = ArduCopterProfile(rates_hz={"ALTITUDE": 10.0, "HIGHRES_IMU": 100.0})
    assert "ALTITUDE" not in {s.name for s in override.stream_requests()}
    assert override.skipped_streams() == ("ALTITUDE",)
    assert "ALTITUDE" in {s.name for s in PX4Profile().stream_requests()}  # PX4 sends it: stopped there


def test_profiles_say_what_may_be_streamed_when_and_the_order_of_arming():
    px4, copter = PX4Profile(), ArduCopterProfile()
    assert px4.stream_before_control and not px4.mode_before_arming and px4.motor_start_delay_s == 0.0
    assert not copter.stream_before_control and copter.mode_before_arming
    assert copter.motor_start_delay_s == pytest.approx(2.5)  # ARMING_DELAY_SEC + MOT_SPOOL_TIME default
    copter.note_params({"MOT_SPOOL_TIME": 0.8})
    assert copter.motor_start_delay_s == pytest.approx(2.8)


# ------------------------------------------------------------------------------------------ parameters
def test_arducopter_connect_writes_failsafe_on_the_companion_and_restores_everything():
    async def main() -> None:
        async with linked(autopilot=ARDUPILOT, params=dict(COPTER_PARAMS)) as (link, peer):
            profile = ArduCopterProfile()
            report, seen = ConfigureReport(), []
            await configure_autopilot(link, profile, companion_sysid=42, report=report, on_write=seen.append)
            assert peer.params["GUID_OPTIONS"][0] == 8.0
            assert peer.params["MAV_GCS_SYSID"][0] == 42.0, "the GCS failsafe watches the companion"
            assert peer.params["FS_GCS_ENABLE"][0] == float(FS_GCS_ALWAYS_LAND)
            assert [(w.name, w.old_value, w.new_value) for w in report.writes] == [
                ("GUID_OPTIONS", 0.0, 8.0), ("MAV_GCS_SYSID", 255.0, 42.0), ("FS_GCS_ENABLE", 0.0, 5.0)]
            assert seen == report.writes, "every write reported as it is made (an event in the companion)"
            assert report.hover_thrust == pytest.approx(0.39)
            assert profile.motor_start_delay_s == pytest.approx(2.8), "MOT_SPOOL_TIME read"
            restored = []
            failed = await restore_params(link, profile, report, lambda w, v: restored.append((w.name, v)))
            assert failed == [] and report.writes == []
            assert [n for n, _ in restored] == ["FS_GCS_ENABLE", "MAV_GCS_SYSID", "GUID_OPTIONS"], "newest first"
            assert {k: peer.params[k][0] for k in ("GUID_OPTIONS", "MAV_GCS_SYSID", "FS_GCS_ENABLE")} == {
                "GUID_OPTIONS": 0.0, "MAV_GCS_SYSID": 255.0, "FS_GCS_ENABLE": 0.0}

    run(main())


def test_arducopter_older_names_and_the_operators_choices_are_respected():
    params = {k: v for k, v in COPTER_PARAMS.items() if k not in ("MAV_GCS_SYSID", "MAV_OPTIONS")}
    params |= {"SYSID_MYGCS": (255.0, INT16), "FS_GCS_ENABLE": (1.0, INT8), "GUID_OPTIONS": (8.0, INT32)}

    async def main() -> None:
        async with linked(autopilot=ARDUPILOT, params=params) as (link, peer):
            report = await configure_autopilot(link, ArduCopterProfile(), companion_sysid=7)
            assert peer.params["SYSID_MYGCS"][0] == 7.0, "before 4.7 the GCS id is SYSID_MYGCS"
            assert peer.params["FS_GCS_ENABLE"][0] == 1.0, "an operator's RTL is kept"
            assert [w.name for w in report.writes] == ["SYSID_MYGCS"]

    run(main())


def test_arducopter_gcs_only_option_keeps_the_gcs_id():
    params = dict(COPTER_PARAMS) | {"MAV_OPTIONS": (1.0, INT16)}

    async def main() -> None:
        async with linked(autopilot=ARDUPILOT, params=params) as (link, peer):
            report = await configure_autopilot(link, ArduCopterProfile(), companion_sysid=7)
            assert peer.params["MAV_GCS_SYSID"][0] == 255.0
            assert any("MAV_OPTIONS" in n for n in report.notes)

    run(main())


def test_px4_reads_its_hover_thrust_and_writes_nothing():
    async def main() -> None:
        async with linked(autopilot=PX4, params={"MPC_THR_HOVER": (0.5, REAL32)}) as (link, peer):
            report = await configure_autopilot(link, PX4Profile())
            assert report.hover_thrust == pytest.approx(0.5) and report.writes == []
            assert not [m for m in peer.received if m.get_type() == "PARAM_SET"]

    run(main())


# ------------------------------------------------------------------------------------------ hover thrust
def _companion(lockstep: bool = True) -> Companion:
    mission = parse_mission(yaml.safe_dump(HOVER_MISSION), "profile.yaml")
    return Companion(mission, CompanionOptions(lockstep=lockstep, progress=False))


def test_hover_thrust_from_the_autopilot_calibrates_the_thrust_map_and_the_safe_hover():
    """Safe hover from the model's weight asked ArduCopter (hover 0.39) for 0.515 and climbed 6-8.5 m."""
    model = load_vehicle_model("default_quad")
    assert hover_thrust_disagreement(0.39, model.hover_thrust) > 0.10
    assert hover_thrust_disagreement(0.58, model.hover_thrust) < 0.10
    calibrated = model.with_hover_thrust(0.39)
    assert calibrated.thrust_n_to_norm(model.mass_kg * GRAVITY_MPS2) == pytest.approx(0.39)
    assert calibrated.mass_kg == model.mass_kg and calibrated.drag == pytest.approx(model.drag)
    comp = _companion()
    comp.profile = ArduCopterProfile()
    comp.setup.adopt_hover_thrust(0.39)
    _, thrust_n, thrust_norm = comp.safe.command()
    assert thrust_n == pytest.approx(model.mass_kg * GRAVITY_MPS2)
    assert thrust_norm == pytest.approx(0.39, abs=1e-6), "the safe hover asks for the autopilot's hover"
    assert comp.selection.chain.model.hover_thrust == pytest.approx(0.39), "the controllers use the same map"
    low = SafeHover(calibrated, comp.cfg.limits(calibrated)).command()[2]
    assert low <= 0.39 * 1.15 + 1e-9


# ------------------------------------------------------------------------------------------ input model
class _Wire:
    """Stands in for the link: an autopilot is there, setpoints go nowhere."""

    autopilot = SimpleNamespace(system_id=1, component_id=1)

    def send_attitude_target(self, *args, **kwargs) -> None:
        pass


def _on_ground(comp: Companion) -> None:
    comp.link = _Wire()  # type: ignore[assignment]
    comp.profile = ArduCopterProfile()
    comp.estimate.ekf.initialize(0.0, np.zeros(3), att_rad=np.zeros(3))
    comp.estimate.latest_att = AttitudeMeasurement(0.0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
    comp.estimate.latest_vel = VelocityMeasurement(0.0, np.zeros(3))
    comp.status.landed_state = mav2.MAV_LANDED_STATE_ON_GROUND


def _sit(comp: Companion, t0_s: float, t1_s: float, thrust_n: float) -> None:
    """Command ``thrust_n`` every 25 ms while the vehicle measurably sits still on the ground."""
    for t in np.arange(t0_s, t1_s, 0.025):
        comp.setpoints.send(int(t * 1e3), np.zeros(3), comp.model.thrust_n_to_norm(thrust_n), thrust_n, float(t))
        comp.estimate.ekf.update_position(float(t), np.zeros(3))
        comp.estimate.ekf.update_velocity(float(t), np.zeros(3))
        comp.estimate.ekf.update_attitude(float(t), np.zeros(3))


def test_no_thrust_enters_the_ekf_during_the_arming_delay_and_spool_up():
    """ArduCopter: the motors idle 2 s after arming and spool up 0.5 s. The commanded take-off thrust fed to
    eq. 1 meanwhile ran the disturbance to -9.9 N (issue 13, 8)."""
    comp = _companion()
    _on_ground(comp)
    comp.status.armed, comp.status.offboard, comp.status.t_armed_s = True, True, 0.0
    comp.status.t_motors_ready_s = comp.profile.motor_start_delay_s
    assert comp.inputs.produced_thrust_n(1.0, 20.0) == 0.0 and comp.inputs.produced_thrust_n(2.6, 20.0) == 20.0
    _sit(comp, 0.0, 2.4, 20.0)  # a take-off command while the motors idle
    assert float(np.linalg.norm(comp.estimate.ekf.dist_enu_n)) < 0.5, comp.estimate.ekf.dist_enu_n


def test_commanded_thrust_enters_once_the_vehicle_lifts_off():
    comp = _companion()
    _on_ground(comp)
    comp.status.armed, comp.status.offboard = True, True
    _sit(comp, 0.0, 1.0, 20.0)  # motors run, but the ground holds it (a spool-up longer than known)
    assert float(np.linalg.norm(comp.estimate.ekf.dist_enu_n)) < 0.5, "not lifting: the ground's reaction, not a force"
    comp.estimate.latest_vel = VelocityMeasurement(1.0, np.array([0.0, 0.0, 0.3]))
    assert comp.status.lifting_off()
    comp.status.landed_state = mav2.MAV_LANDED_STATE_IN_AIR
    comp.estimate.latest_vel = VelocityMeasurement(1.0, np.zeros(3))
    assert comp.status.lifting_off(), "the land detector says in air"


def test_airborne_is_measured_from_the_ground_the_vehicle_stood_on():
    """PX4's local z at rest was -0.39 .. +0.39 m between runs: 0.39 m up is still on the ground."""
    comp = _companion()
    _on_ground(comp)
    comp.estimate.ekf.initialize(0.0, np.array([0.0, 0.0, 0.39]), att_rad=np.zeros(3))
    assert comp.status.airborne, "without a ground reference: the local frame's 0"
    comp.status.note_ground()
    assert comp.status.ground_z_m == pytest.approx(0.39) and not comp.status.airborne
