"""Commander: arming checks, mode switching, offboard-loss failsafe, auto-disarm, idempotence."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from flightcore.frames import wxyz_from_euler_zyx
from plant.autopilot.commander import (
    MAX_ARM_TILT_RAD,
    Commander,
    Event,
    PreflightStatus,
    VehicleSnapshot,
)
from plant.autopilot.params import ParamTable

ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DT = 0.01  # the autopilot's update period
OK = PreflightStatus()


def snap(pos=(0.0, 0.0, 0.0), landed: int = ON_GROUND, **kw) -> VehicleSnapshot:
    return VehicleSnapshot(pos_ned_m=np.array(pos, float), vel_ned_mps=np.zeros(3), landed_state=landed, **kw)


class Rig:
    """Drives a commander like the flight stack does: setpoints at ``sp_rate_hz``, updates every 10 ms."""

    def __init__(self, **overrides: float) -> None:
        self.params = ParamTable()
        self.params.load_overrides(overrides)
        self.cmd = Commander(self.params)
        self.t = 0.0
        self.events: list[Event] = []
        self.streaming = False
        self.sp_period = 1.0 / 50.0
        self._next_sp = 0.0
        self.landed = ON_GROUND
        self.pos = np.zeros(3)
        self.battery: float | None = None
        self.gcs = False
        self.cmd.update(0.0, snap())

    def run(self, duration_s: float, until: Callable[[Rig], bool] | None = None) -> float | None:
        """Advance; returns the first update time at which ``until`` holds (None if never)."""
        n = round(duration_s / DT)
        for _ in range(n):
            t_next = self.t + DT
            while self.streaming and self._next_sp <= t_next + 1e-12:
                self.cmd.offboard_setpoint(max(self._next_sp, self.t))
                self._next_sp += self.sp_period
            if self.gcs:
                self.cmd.gcs_heartbeat(t_next)
            self.t = t_next
            self.events += self.cmd.update(self.t, snap(self.pos, self.landed, battery_remaining_frac=self.battery))
            if until is not None and until(self):
                return self.t
        return None

    def start_stream(self) -> None:
        self.streaming = True
        self._next_sp = self.t

    def messages(self, kind: str | None = None) -> list[str]:
        return [e.message for e in self.events + self.cmd.pop_events() if kind is None or e.kind == kind]


def flying_offboard(*, gcs: bool = False, **overrides: float) -> Rig:
    """Armed in Offboard, in the air at 2 m, setpoints streaming (``gcs``: ground-station heartbeats too)."""
    rig = Rig(**overrides)
    rig.gcs = gcs
    rig.start_stream()
    rig.run(0.2)
    assert rig.cmd.set_mode(rig.t, px4.OFFBOARD_MODE).result == ACCEPTED
    assert rig.cmd.arm(rig.t, True, False, OK).result == ACCEPTED
    rig.landed, rig.pos = IN_AIR, np.array([1.0, -2.0, -2.0])
    rig.run(1.0)
    assert rig.cmd.custom_mode == px4.OFFBOARD_MODE and rig.cmd.active_setpoint == "offboard"
    return rig


# ---- arming ------------------------------------------------------------------------------------------
def test_arm_and_disarm_on_the_ground() -> None:
    rig = Rig()
    assert rig.cmd.active_setpoint == "idle"
    out = rig.cmd.arm(rig.t, True, False, OK)
    assert out.result == ACCEPTED and rig.cmd.armed
    assert rig.cmd.active_setpoint == "hold"
    out = rig.cmd.arm(rig.t, False, False, OK)
    assert out.result == ACCEPTED and not rig.cmd.armed
    assert rig.messages("arming") == ["Armed by external command", "Disarmed by external command"]


@pytest.mark.parametrize(
    ("preflight", "fragment"),
    [
        (PreflightStatus(sensors_healthy=False), "sensors unhealthy"),
        (PreflightStatus(failed_sensors=("gyro",)), "gyro"),
        (PreflightStatus(battery_ok=False), "low battery"),
        (PreflightStatus(battery_remaining_frac=0.10), "low battery"),  # below BAT_LOW_THR = 0.15
        (PreflightStatus(q_frd_ned=[np.nan, 0.0, 0.0, 0.0]), "attitude estimate invalid"),
        (PreflightStatus(position_valid=False), "local position"),
    ],
)
def test_prearm_checks_refuse_and_force_overrides(preflight: PreflightStatus, fragment: str) -> None:
    rig = Rig()
    out = rig.cmd.arm(rig.t, True, False, preflight)
    assert out.result == REJECTED and fragment in out.reason and not rig.cmd.armed
    assert any(fragment in m for m in rig.messages("arming"))
    assert rig.cmd.arm(rig.t, True, True, preflight).result == ACCEPTED and rig.cmd.armed


def test_attitude_must_be_near_level() -> None:
    rig = Rig()
    tilted = wxyz_from_euler_zyx(MAX_ARM_TILT_RAD + math.radians(10.0), 0.0, 1.0)
    level_enough = wxyz_from_euler_zyx(0.0, MAX_ARM_TILT_RAD - math.radians(10.0), -2.0)
    out = rig.cmd.arm(rig.t, True, False, PreflightStatus(q_frd_ned=tilted))
    assert out.result == REJECTED and "not level" in out.reason
    assert rig.cmd.arm(rig.t, True, False, PreflightStatus(q_frd_ned=level_enough)).result == ACCEPTED


def test_arming_refused_in_land_mode_and_without_gnss_permission() -> None:
    rig = Rig()
    rig.cmd.land(rig.t)
    out = rig.cmd.arm(rig.t, True, False, OK)
    assert out.result == REJECTED and "Land" in out.reason
    no_gps = Rig(COM_ARM_WO_GPS=0)
    assert no_gps.cmd.arm(no_gps.t, True, False, OK).result == REJECTED


def test_disarm_in_air_needs_force() -> None:
    rig = flying_offboard()
    out = rig.cmd.arm(rig.t, False, False, OK)
    assert out.result == REJECTED and "not landed" in out.reason and rig.cmd.armed
    assert rig.cmd.arm(rig.t, False, True, OK).result == ACCEPTED and not rig.cmd.armed


# ---- offboard entry ----------------------------------------------------------------------------------
def test_offboard_needs_a_stream() -> None:
    rig = Rig()
    out = rig.cmd.set_mode(rig.t, px4.OFFBOARD_MODE)
    assert out.result == REJECTED and rig.cmd.custom_mode == px4.HOLD_MODE
    assert rig.cmd.arm(rig.t, True, False, OK).result == ACCEPTED
    rig.run(0.1)  # armed, no setpoint yet: still refused
    assert rig.cmd.set_mode(rig.t, px4.OFFBOARD_MODE).result == REJECTED
    rig.start_stream()
    rig.run(0.1)
    assert rig.cmd.set_mode(rig.t, px4.OFFBOARD_MODE).result == ACCEPTED
    assert rig.cmd.custom_mode == px4.OFFBOARD_MODE and rig.cmd.active_setpoint == "offboard"


def test_stale_stream_is_not_accepted() -> None:
    rig = Rig()
    rig.start_stream()
    rig.run(0.5)
    rig.streaming = False
    loss_s = float(rig.params.get("COM_OF_LOSS_T"))
    rig.run(loss_s + 0.05)
    assert rig.cmd.set_mode(rig.t, px4.OFFBOARD_MODE).result == REJECTED


def test_arming_in_offboard_needs_the_stream() -> None:
    rig = Rig()
    rig.start_stream()
    rig.run(0.2)
    assert rig.cmd.set_mode(rig.t, px4.OFFBOARD_MODE).result == ACCEPTED  # allowed while disarmed
    rig.streaming = False
    rig.run(2.0)
    assert rig.cmd.custom_mode == px4.OFFBOARD_MODE  # no failsafe while disarmed
    out = rig.cmd.arm(rig.t, True, False, OK)
    assert out.result == REJECTED and "offboard" in out.reason


# ---- offboard loss -----------------------------------------------------------------------------------
@pytest.mark.parametrize(("loss_s", "delay_s"), [(1.0, 5.0), (0.5, 2.0)])
def test_offboard_loss_hold_then_land_then_disarm(loss_s: float, delay_s: float) -> None:
    rig = flying_offboard(COM_OF_LOSS_T=loss_s, COM_FAIL_ACT_T=delay_s)
    rig.streaming = False
    t_last_sp = rig._next_sp - rig.sp_period
    t_hold = rig.run(loss_s + 0.5, until=lambda r: r.cmd.custom_mode == px4.HOLD_MODE)
    assert t_hold is not None
    assert t_last_sp + loss_s < t_hold <= t_last_sp + loss_s + DT + 1e-9
    assert rig.cmd.failsafe_active and rig.cmd.failsafe_cause == "offboard"
    np.testing.assert_allclose(rig.cmd.hold_position_ned_m, rig.pos)
    assert rig.cmd.active_setpoint == "hold"

    t_land = rig.run(delay_s + 0.5, until=lambda r: r.cmd.custom_mode == px4.LAND_MODE)
    assert t_land is not None and t_land == pytest.approx(t_hold + delay_s, abs=DT + 1e-9)
    assert rig.cmd.active_setpoint == "land"

    rig.run(3.0)  # still descending: stays armed in Land
    assert rig.cmd.armed and rig.cmd.custom_mode == px4.LAND_MODE
    rig.landed = ON_GROUND
    t_touch = rig.t + DT
    t_disarm = rig.run(5.0, until=lambda r: not r.cmd.armed)
    disarm_s = float(rig.params.get("COM_DISARM_LAND"))
    assert t_disarm is not None and t_disarm == pytest.approx(t_touch + disarm_s, abs=DT + 1e-9)

    msgs = rig.messages()
    assert msgs.index("Disarmed by landing") > msgs.index("Landing at current position")
    failsafe = [m for m in msgs if m.startswith("Failsafe")]
    assert failsafe[0].startswith("Failsafe: no offboard, holding")
    assert failsafe[1] == "Failsafe: no offboard, landing"
    # After the disarm, Land (which forbids arming) gives way to the mode the user last chose.
    assert rig.cmd.custom_mode == px4.OFFBOARD_MODE and rig.cmd.active_setpoint == "idle"


def test_stream_back_during_the_hold_stays_in_hold() -> None:
    rig = flying_offboard()
    rig.streaming = False
    assert rig.run(2.0, until=lambda r: r.cmd.custom_mode == px4.HOLD_MODE) is not None
    rig.run(1.0)
    rig.start_stream()
    rig.run(float(rig.params.get("COM_FAIL_ACT_T")) + 2.0)
    assert rig.cmd.custom_mode == px4.HOLD_MODE and not rig.cmd.failsafe_active
    assert "Failsafe cleared: offboard setpoints back, staying in Hold" in rig.messages("failsafe")
    # ... and the client can ask for Offboard again.
    assert rig.cmd.set_mode(rig.t, px4.OFFBOARD_MODE).result == ACCEPTED


def test_user_can_take_over_during_the_hold() -> None:
    rig = flying_offboard()
    rig.streaming = False
    rig.run(2.0, until=lambda r: r.cmd.custom_mode == px4.HOLD_MODE)
    assert rig.cmd.set_mode(rig.t, px4.HOLD_MODE).result == ACCEPTED
    rig.run(float(rig.params.get("COM_FAIL_ACT_T")) + 1.0)
    assert rig.cmd.custom_mode == px4.HOLD_MODE and rig.cmd.armed
    assert "Failsafe cleared: user took over" in rig.messages("failsafe")


@pytest.mark.parametrize(
    ("overrides", "mode_after", "armed_after"),
    [
        ({"COM_OBL_RC_ACT": 5}, px4.HOLD_MODE, True),  # Hold, and nothing after
        ({"COM_OBL_RC_ACT": 0}, px4.HOLD_MODE, True),  # Position without manual control -> Hold
        ({"COM_OBL_RC_ACT": 0, "COM_RC_IN_MODE": 1}, px4.POSCTL_MODE, True),
        ({"COM_OBL_RC_ACT": 7}, px4.OFFBOARD_MODE, False),  # Disarm at once
        ({"COM_OBL_RC_ACT": 4, "COM_FAIL_ACT_T": 0.0}, px4.LAND_MODE, True),  # no hold delay
    ],
)
def test_offboard_loss_actions(overrides: dict, mode_after: int, armed_after: bool) -> None:
    rig = flying_offboard(**overrides)
    rig.streaming = False
    rig.run(float(rig.params.get("COM_OF_LOSS_T")) + 2 * DT)
    first_mode, first_armed = rig.cmd.custom_mode, rig.cmd.armed
    rig.run(float(rig.params.get("COM_FAIL_ACT_T")) + 1.0)
    assert (first_mode, first_armed) == (rig.cmd.custom_mode, rig.cmd.armed) == (mode_after, armed_after)


def test_offboard_loss_on_the_ground_lands_without_delay() -> None:
    rig = Rig()
    rig.start_stream()
    rig.run(0.2)
    rig.cmd.set_mode(rig.t, px4.OFFBOARD_MODE)
    rig.cmd.arm(rig.t, True, False, OK)
    rig.streaming = False
    rig.run(float(rig.params.get("COM_OF_LOSS_T")) + 2 * DT)
    assert rig.cmd.custom_mode == px4.LAND_MODE


# ---- idempotence -------------------------------------------------------------------------------------
def test_repeated_commands_give_the_same_answer_once() -> None:
    rig = Rig()
    rig.start_stream()
    rig.run(0.2)
    outcomes = [rig.cmd.arm(rig.t, True, False, OK).result for _ in range(2)]
    outcomes += [rig.cmd.set_mode(rig.t, px4.OFFBOARD_MODE).result for _ in range(2)]
    rig.landed = IN_AIR
    rig.run(0.5)
    outcomes += [rig.cmd.land(rig.t).result for _ in range(2)]
    outcomes += [rig.cmd.set_mode(rig.t, px4.LAND_MODE).result for _ in range(2)]
    assert outcomes == [ACCEPTED] * 8
    msgs = rig.messages()
    assert msgs.count("Armed by external command") == 1
    assert msgs.count("Flight mode: Offboard") == 1
    assert msgs.count("Landing at current position") == 1
    rejected = [rig.cmd.set_mode(rig.t, px4.POSCTL_MODE).result for _ in range(2)]
    assert rejected == [REJECTED, REJECTED] and rig.cmd.custom_mode == px4.LAND_MODE


def test_repeated_takeoff_is_one_transition() -> None:
    rig = Rig()
    assert [rig.cmd.takeoff(rig.t, 3.0).result for _ in range(2)] == [ACCEPTED, ACCEPTED]
    assert rig.messages("mode") == ["Takeoff to 3.0 m above home"]


# ---- auto-disarm -------------------------------------------------------------------------------------
def test_preflight_auto_disarm() -> None:
    rig = Rig()
    rig.run(0.5)
    t_arm = rig.t
    rig.cmd.arm(rig.t, True, False, OK)
    prflt_s = float(rig.params.get("COM_DISARM_PRFLT"))
    t_disarm = rig.run(prflt_s + 1.0, until=lambda r: not r.cmd.armed)
    assert t_disarm is not None and t_disarm == pytest.approx(t_arm + prflt_s, abs=DT + 1e-9)
    assert "Disarmed by auto preflight disarming" in rig.messages("arming")


def test_no_preflight_disarm_after_a_takeoff_and_none_when_disabled() -> None:
    rig = Rig()
    rig.cmd.arm(rig.t, True, False, OK)
    rig.landed = IN_AIR
    rig.run(float(rig.params.get("COM_DISARM_PRFLT")) + 1.0)
    assert rig.cmd.armed
    off = Rig(COM_DISARM_PRFLT=0.0)
    off.cmd.arm(off.t, True, False, OK)
    off.run(15.0)
    assert off.cmd.armed


# ---- takeoff / modes ---------------------------------------------------------------------------------
def test_takeoff_climbs_to_the_target_then_holds() -> None:
    rig = Rig()
    rig.pos = np.array([2.0, 3.0, 0.0])
    rig.run(0.1)
    rig.cmd.arm(rig.t, True, False, OK)
    assert rig.cmd.takeoff(rig.t, 4.0).result == ACCEPTED
    assert rig.cmd.active_setpoint == "takeoff"
    np.testing.assert_allclose(rig.cmd.takeoff_target_ned_m, [2.0, 3.0, -4.0])
    rig.landed = IN_AIR
    acc = float(rig.params.get("NAV_MC_ALT_RAD"))
    for z in np.arange(0.0, -4.0, -0.1):
        rig.pos = np.array([2.0, 3.0, z])
        rig.run(DT)
        if z > -4.0 + acc + 1e-6:
            assert rig.cmd.custom_mode == px4.TAKEOFF_MODE, z
    assert rig.cmd.custom_mode == px4.HOLD_MODE
    np.testing.assert_allclose(rig.cmd.hold_position_ned_m, [2.0, 3.0, -4.0])


def test_takeoff_default_and_bad_altitude() -> None:
    rig = Rig(MIS_TAKEOFF_ALT=6.0)
    assert rig.cmd.takeoff(rig.t, float("nan")).result == ACCEPTED
    assert rig.cmd.takeoff_target_ned_m[2] == pytest.approx(-6.0)
    assert rig.cmd.takeoff(rig.t, -1.0).result == mavlink.MAV_RESULT_DENIED
    assert rig.cmd.takeoff(rig.t, float("inf")).result == mavlink.MAV_RESULT_DENIED


@pytest.mark.parametrize(
    ("mode", "result"),
    [
        (px4.encode_custom_mode(px4.MainMode.MANUAL), mavlink.MAV_RESULT_UNSUPPORTED),
        (px4.encode_custom_mode(px4.MainMode.AUTO, px4.AutoSubMode.MISSION), mavlink.MAV_RESULT_UNSUPPORTED),
        (px4.encode_custom_mode(px4.MainMode.AUTO, px4.AutoSubMode.RTL), mavlink.MAV_RESULT_UNSUPPORTED),
        (px4.encode_custom_mode(42), mavlink.MAV_RESULT_UNSUPPORTED),
        (px4.POSCTL_MODE, REJECTED),  # no manual control with COM_RC_IN_MODE = 4
        (px4.LAND_MODE, ACCEPTED),
        (px4.TAKEOFF_MODE, ACCEPTED),
    ],
)
def test_mode_answers(mode: int, result: int) -> None:
    rig = Rig()
    assert rig.cmd.set_mode(rig.t, mode).result == result
    assert (rig.cmd.custom_mode == mode) == (result == ACCEPTED)


def test_position_mode_with_manual_control_holds() -> None:
    rig = Rig(COM_RC_IN_MODE=1)
    assert rig.cmd.set_mode(rig.t, px4.POSCTL_MODE).result == ACCEPTED
    rig.cmd.arm(rig.t, True, False, OK)
    assert rig.cmd.active_setpoint == "hold"


# ---- other failsafes ---------------------------------------------------------------------------------
def test_gcs_link_loss_lands_when_configured() -> None:
    rig = flying_offboard(gcs=True, NAV_DLL_ACT=3)  # with an action set, arming needs the GCS link
    rig.cmd.set_mode(rig.t, px4.HOLD_MODE)
    rig.run(1.0)
    rig.gcs = False
    loss_s = float(rig.params.get("COM_DL_LOSS_T"))
    t_hold_latch = rig.t
    t_land = rig.run(loss_s + 7.0, until=lambda r: r.cmd.custom_mode == px4.LAND_MODE)
    assert t_land is not None
    assert t_land == pytest.approx(t_hold_latch + loss_s + float(rig.params.get("COM_FAIL_ACT_T")), abs=2 * DT)


def test_critical_battery_lands_when_configured() -> None:
    rig = flying_offboard(COM_LOW_BAT_ACT=2)
    rig.battery = 0.5
    rig.run(0.1)
    rig.battery = 0.06  # below BAT_CRIT_THR 0.07
    rig.run(0.1)
    assert rig.cmd.custom_mode == px4.HOLD_MODE and rig.cmd.failsafe_cause == "battery"
    rig.run(float(rig.params.get("COM_FAIL_ACT_T")) + 0.1)
    assert rig.cmd.custom_mode == px4.LAND_MODE
    assert any("Battery level critical" in m for m in rig.messages("battery"))


# ---- bad input ---------------------------------------------------------------------------------------
def test_bad_inputs_are_clear_errors() -> None:
    rig = Rig()
    rig.run(1.0)
    with pytest.raises(ValueError, match="backwards"):
        rig.cmd.update(0.5, snap())
    with pytest.raises(ValueError, match="t_s must be finite"):
        rig.cmd.offboard_setpoint(float("nan"))
    with pytest.raises(ValueError, match="pos_ned_m"):
        snap((0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match="landed_state"):
        snap(landed=9)
    assert rig.cmd.set_mode(rig.t, "OFFBOARD").result == mavlink.MAV_RESULT_DENIED  # type: ignore[arg-type]


def test_one_late_setpoint_does_not_cancel_the_failsafe() -> None:
    rig = flying_offboard()
    rig.streaming = False
    rig.run(2.0, until=lambda r: r.cmd.custom_mode == px4.HOLD_MODE)
    rig.cmd.offboard_setpoint(rig.t)  # a straggler, not a stream
    t_land = rig.run(float(rig.params.get("COM_FAIL_ACT_T")) + 0.5, until=lambda r: r.cmd.custom_mode == px4.LAND_MODE)
    assert t_land is not None
