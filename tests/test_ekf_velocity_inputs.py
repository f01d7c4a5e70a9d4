"""eq. 1's input while the autopilot's own velocity loop flies our velocity targets (``feed_autopilot_flown``).

The autopilot chooses the attitude and the thrust then. Its ATTITUDE_TARGET (its own setpoint) is the input when it
is recent; without it a model of its vertical velocity loop on the velocity just sent; on the ground a hover. Before
this the input was the thrust that holds the height, wrong in every climb: each lockstep flight of the gates on
velocity targets (``approach: none``) reset the EKF right after take-off (mean position NIS 6.3 > 6).

The unit tests drive the companion's real parts (intake, estimate, input model, EKF) with wire-encoded messages;
the flights run the real plant in lockstep.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.flight.companion import Companion, CompanionOptions
from companion.flight.inputs import (
    ATTITUDE_TARGET_MAX_AGE_S,
    VELOCITY_LOOP_Z_ACC_LIMIT_MPS2,
    VELOCITY_LOOP_Z_GAIN_PER_S,
)
from companion.link.measurements import (
    AttitudeMeasurement,
    AttitudeTargetMeasurement,
    MeasurementDecoder,
    PositionMeasurement,
    VelocityMeasurement,
    from_attitude_target,
)
from companion.mission.schema import load_mission
from companion.model.vehicle_model import GRAVITY_MPS2
from flightcore.frames import wxyz_from_euler_zyx
from mpcflight.analysis.summary import summarize
from mpcflight.fly import FlyOptions, fly_in_process
from mpcflight.logread import read_messages

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "missions" / "gates_velocity_mpc.yaml"
DEG = math.pi / 180.0
IGNORE_RATES = 0b0000_0111


def wire(msg: Any) -> Any:
    """Through real MAVLink 2 bytes (float32 rounding, header ids), as the link hands a message over."""
    return mav2.MAVLink(None).parse_char(msg.pack(mav2.MAVLink(None, srcSystem=1, srcComponent=1)))


def attitude_target_msg(t_ms: int, roll_ned: float, pitch_ned: float, yaw_ned: float, thrust: float,
                        type_mask: int = IGNORE_RATES) -> Any:
    q = wxyz_from_euler_zyx(roll_ned, pitch_ned, yaw_ned)  # FRD -> NED, aeronautical Z-Y-X
    return wire(mav2.MAVLink_attitude_target_message(t_ms, type_mask, [float(c) for c in q], 0.0, 0.0, 0.0, thrust))


def hovering_companion(alt_m: float = 1.0, roll_rad: float = 0.1, seconds: float = 1.0) -> tuple[Companion, float]:
    """The real companion's estimate fed a steady hover at ``alt_m`` (rolled ``roll_rad``) through its intake."""
    comp = Companion(load_mission(MISSION), CompanionOptions(lockstep=True, progress=False))
    att, pos = np.array([roll_rad, 0.0, 0.3]), np.array([0.0, 0.0, alt_m])
    t = 0.0
    comp.intake.ingest(AttitudeMeasurement(t, att, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)))
    comp.intake.ingest(PositionMeasurement(t, pos))
    while t < seconds:
        t = round(t + 0.02, 6)
        comp.intake.ingest(AttitudeMeasurement(t, att, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)))
        comp.intake.ingest(PositionMeasurement(t, pos))
        comp.intake.ingest(VelocityMeasurement(t, np.zeros(3)))
    assert comp.estimate.ekf.initialized
    return comp, t


# ------------------------------------------------------------------------------------------ the message


def test_attitude_target_decodes_to_enu_with_ignored_parts_left_out() -> None:
    m = from_attitude_target(attitude_target_msg(1500, 10 * DEG, -5 * DEG, 30 * DEG, 0.72))
    assert m.t_s == pytest.approx(1.5)
    assert m.att_rad is not None and m.thrust_norm == pytest.approx(0.72, abs=1e-6)
    # ENU/FLU: roll stays, pitch flips sign, yaw_enu = 90 deg - yaw_ned
    assert m.att_rad == pytest.approx([10 * DEG, 5 * DEG, 60 * DEG], abs=1e-5)
    only_thrust = from_attitude_target(attitude_target_msg(
        1500, 0.0, 0.0, 0.0, 0.5, IGNORE_RATES | mav2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE))
    assert only_thrust.att_rad is None and only_thrust.thrust_norm == pytest.approx(0.5)
    only_att = from_attitude_target(attitude_target_msg(
        1500, 0.0, 0.0, 0.0, math.nan, IGNORE_RATES | mav2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE))
    assert only_att.thrust_norm is None and only_att.att_rad is not None


def test_a_corrupt_attitude_target_never_reaches_the_input_model() -> None:
    dec = MeasurementDecoder()
    assert dec.decode(attitude_target_msg(1000, 0.0, 0.0, 0.0, math.nan)) == []
    assert dec.decode(attitude_target_msg(1020, 0.0, 0.0, 0.0, 1.5)) == []
    (good,) = dec.decode(attitude_target_msg(1040, 0.0, 0.0, 0.0, 0.6))
    assert isinstance(good, AttitudeTargetMeasurement)
    assert (dec.stats.non_finite, dec.stats.invalid, dec.stats.accepted) == (1, 1, 1)


# ------------------------------------------------------------------------------------------ the input chosen


def test_eq1_takes_the_autopilots_own_setpoint_when_it_streams_one() -> None:
    comp, t = hovering_companion()
    model = comp.model
    t_target_ms = round(t * 1000) - 40  # sent a little before this tick
    comp.intake.on_message("ATTITUDE_TARGET", attitude_target_msg(t_target_ms, 4 * DEG, -2 * DEG, 20 * DEG, 0.75))
    chosen = comp.inputs.autopilot_flown_input(t, np.array([0.0, 0.0, 0.0]))
    assert chosen is not None
    assert (chosen.att_source, chosen.thrust_source) == ("attitude_target", "attitude_target")
    assert chosen.thrust_n == pytest.approx(model.thrust_norm_to_n(0.75), rel=1e-6)
    assert chosen.thrust_n > 1.2 * model.mass_kg * GRAVITY_MPS2, "a climb, not the thrust that holds the height"
    # the setpoint is the command itself (the model gain maps a command to the attitude it gives)
    assert chosen.att_cmd_rad == pytest.approx(np.array([4 * DEG, 2 * DEG, 70 * DEG]), abs=1e-5)
    assert chosen.t_att_s == pytest.approx(t_target_ms * 1e-3) == chosen.t_thrust_s  # when it was the setpoint


def test_without_a_recent_attitude_target_eq1_models_the_vertical_velocity_loop() -> None:
    comp, t = hovering_companion(roll_rad=0.1)
    model = comp.model
    for vz_cmd in (0.5, -0.3, 5.0, -5.0):
        chosen = comp.inputs.autopilot_flown_input(t, np.array([0.2, 0.0, vz_cmd]))
        assert chosen is not None
        assert (chosen.att_source, chosen.thrust_source) == ("measured", "velocity_loop")
        vz = float(comp.estimate.ekf.vel_enu_mps[2])
        acc = float(np.clip(VELOCITY_LOOP_Z_GAIN_PER_S * (vz_cmd - vz), -VELOCITY_LOOP_Z_ACC_LIMIT_MPS2,
                            VELOCITY_LOOP_Z_ACC_LIMIT_MPS2))
        assert chosen.thrust_n == pytest.approx(model.mass_kg * (GRAVITY_MPS2 + acc) / math.cos(0.1), rel=1e-9)
        assert chosen.att_cmd_rad == pytest.approx(np.array([0.1, 0.0, 0.3]) / model.gain)
        assert chosen.t_att_s == t
    # one too old is not what the autopilot commands now
    old_ms = round((t - ATTITUDE_TARGET_MAX_AGE_S) * 1000) - 20
    comp.intake.on_message("ATTITUDE_TARGET", attitude_target_msg(old_ms, 0.0, 0.0, 0.0, 0.9))
    stale = comp.inputs.autopilot_flown_input(t, np.array([0.0, 0.0, 0.5]))
    assert stale is not None and stale.thrust_source == "velocity_loop" and stale.target is None
    # a part the type_mask ignores comes from the model, the other from the autopilot
    no_thrust = IGNORE_RATES | mav2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    recent_ms = round(t * 1000) - 10
    comp.intake.on_message("ATTITUDE_TARGET", attitude_target_msg(recent_ms, 0.0, 0.0, 0.0, math.nan, no_thrust))
    partial = comp.inputs.autopilot_flown_input(t, np.array([0.0, 0.0, 0.5]))
    assert partial is not None and (partial.att_source, partial.thrust_source) == ("attitude_target", "velocity_loop")


def test_on_the_ground_eq1_gets_the_hover_input() -> None:
    comp, t = hovering_companion(alt_m=0.0, roll_rad=0.0)
    comp.intake.on_message("ATTITUDE_TARGET", attitude_target_msg(round(t * 1000), 0.0, 0.0, 0.0, 0.3))
    chosen = comp.inputs.autopilot_flown_input(t, np.array([0.0, 0.0, 1.0]))
    assert chosen is not None and (chosen.att_source, chosen.thrust_source) == ("hover", "hover")
    assert chosen.thrust_n == pytest.approx(comp.model.mass_kg * GRAVITY_MPS2)


def test_the_autopilots_climb_thrust_drives_the_ekf_once_per_setpoint() -> None:
    """Fed into the real EKF: the autopilot's climb thrust predicts a climb, a hover thrust none; each
    ATTITUDE_TARGET goes in once (one re-filter from its stamp), not at every tick until the next one."""
    comp, t = hovering_companion(roll_rad=0.0)
    ekf = comp.estimate.ekf
    t_target_s = round(t - 0.04, 3)  # the setpoint of 40 ms ago: behind the filter's clock
    comp.intake.on_message("ATTITUDE_TARGET", attitude_target_msg(round(t_target_s * 1000), 0.0, 0.0, 60 * DEG, 0.75))
    refiltered = ekf.counters.late_refiltered
    for _ in range(3):
        comp.inputs.feed_autopilot_flown(t, np.array([0.0, 0.0, 0.0]))  # the command says hover: not what flies
    assert ekf.counters.late_refiltered - refiltered == 1
    climb = ekf.predicted(t + 0.5).vel_enu_mps[2]
    expected = 0.5 * (comp.model.thrust_norm_to_n(0.75) / comp.model.mass_kg - GRAVITY_MPS2)
    assert climb > 0.5 * expected > 0.3, climb

    comp2, t2 = hovering_companion(roll_rad=0.0)
    comp2.inputs.feed_autopilot_flown(t2, np.array([0.0, 0.0, 0.0]))  # no ATTITUDE_TARGET: the model, at rest
    assert abs(comp2.estimate.ekf.predicted(t2 + 0.5).vel_enu_mps[2]) < 0.1


# ------------------------------------------------------------------------------------------ the flights


def _fly_gates_on_velocity(tmp_path: Path, attitude_target_hz: float | None) -> Path:
    data = yaml.safe_load(MISSION.read_text())
    data["controller"]["velocity_mpc"] = {"approach": "none"}  # the take-off too on velocity targets
    data["end_hold_s"] = 1.0
    if attitude_target_hz is not None:
        data["stream_rates_hz"] = {"ATTITUDE_TARGET": attitude_target_hz}
    path = tmp_path / "gates_velocity_none.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
    assert result.log_path is not None and result.companion_rc == 0
    return result.log_path


@pytest.mark.slow
@pytest.mark.parametrize("attitude_target_hz", [None, 0.0], ids=["attitude_target", "velocity_loop_model"])
def test_the_gates_on_velocity_targets_take_off_and_fly_without_an_ekf_reset(
    tmp_path: Path, attitude_target_hz: float | None
) -> None:
    """With the autopilot's ATTITUDE_TARGET (streamed by default) and without it (stopped: the velocity-loop model)."""
    log = _fly_gates_on_velocity(tmp_path, attitude_target_hz)
    s = summarize(log)
    events = [e.message for e in s.events]
    assert any("landed and disarmed" in e for e in events), events
    assert not [e for e in events if "EKF reset" in e or "diverged" in e], events
    assert set(s.controllers) == {"velocity_mpc"}, "all of it on velocity targets, the take-off included"
    targets = sum(1 for _ in read_messages(log, {"mavlink/ATTITUDE_TARGET"}))
    if attitude_target_hz is None:
        assert targets > 100, "the companion asks for the autopilot's ATTITUDE_TARGET"
    else:
        assert targets == 0, "stopped: the fallback model is what flew"
    # the thrust in eq. 1 is right: the disturbance no longer absorbs the climb (0.27 N rms vertically before)
    assert s.disturbance is not None and s.disturbance.error.axis_rmse_m[2] < 0.15
    assert s.track is not None and s.track.rmse_m < 0.10
