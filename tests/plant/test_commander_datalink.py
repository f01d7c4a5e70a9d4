"""Commander: the GCS data link as PX4 treats it (pre-arm check with NAV_DLL_ACT set, no failsafe while landing)
and the side-effect-free pre-arm verdict that SYS_STATUS's PREARM_CHECK bit reports."""

from __future__ import annotations

import numpy as np

from flightcore import px4
from plant.autopilot.commander import PreflightStatus
from tests.plant.test_commander import ACCEPTED, IN_AIR, OK, REJECTED, Rig, flying_offboard

LOSS_T = 5.0


def test_default_nav_dll_act_arms_without_any_ground_station():
    rig = Rig()
    assert rig.cmd.prearm_problem(rig.t, OK) == ""
    assert rig.cmd.arm(rig.t, True, False, OK).result == ACCEPTED


def test_with_nav_dll_act_set_arming_needs_a_gcs_heard_within_com_dl_loss_t():
    rig = Rig(NAV_DLL_ACT=1, COM_DL_LOSS_T=LOSS_T)
    rig.run(0.5)
    out = rig.cmd.arm(rig.t, True, False, OK)  # never heard one: lost from boot, as on PX4
    assert out.result == REJECTED and "no connection to the ground station" in out.reason
    rig.gcs = True
    rig.run(0.1)
    rig.gcs = False
    assert rig.cmd.prearm_problem(rig.t, OK) == ""
    rig.run(LOSS_T + 0.1)
    assert "ground station" in rig.cmd.prearm_problem(rig.t, OK)  # heard, then silent for COM_DL_LOSS_T
    assert rig.cmd.arm(rig.t, True, True, OK).result == ACCEPTED  # forcing skips the checks


def test_prearm_problem_says_why_without_events_or_state_changes():
    rig = Rig()
    before = (rig.cmd.armed, rig.cmd.custom_mode)
    failed = PreflightStatus(failed_sensors=("imu",))
    assert rig.cmd.prearm_problem(rig.t, failed) == "sensors unhealthy (imu)"
    assert "needs a local position" in rig.cmd.prearm_problem(rig.t, PreflightStatus(position_valid=False))
    assert (rig.cmd.armed, rig.cmd.custom_mode) == before and rig.messages() == []
    out = rig.cmd.arm(rig.t, True, False, failed)
    assert out.result == REJECTED and out.reason == "Arming denied: sensors unhealthy (imu)"
    assert rig.messages("arming") == ["Arming denied: sensors unhealthy (imu)"]


def test_gcs_loss_does_not_interrupt_a_landing():
    rig = flying_offboard(gcs=True, NAV_DLL_ACT=1, COM_DL_LOSS_T=LOSS_T)
    assert rig.cmd.land(rig.t).result == ACCEPTED
    rig.landed = IN_AIR
    rig.gcs = False
    rig.run(LOSS_T + 1.0)
    assert rig.cmd.custom_mode == px4.LAND_MODE and not rig.cmd.failsafe_active
    assert not [m for m in rig.messages("failsafe") if "ground station" in m]


def test_gcs_loss_holds_with_nav_dll_act_1_right_after_com_dl_loss_t():
    rig = flying_offboard(gcs=True, NAV_DLL_ACT=1, COM_DL_LOSS_T=LOSS_T)
    rig.gcs = False
    t_quiet = rig.t
    t_hold = rig.run(LOSS_T + 1.0, until=lambda r: r.cmd.custom_mode == px4.HOLD_MODE)
    assert t_hold is not None and LOSS_T < t_hold - t_quiet <= LOSS_T + 0.02
    assert rig.cmd.failsafe_cause == "gcs" and rig.cmd.armed
    assert np.allclose(rig.cmd.hold_position_ned_m, rig.pos)
