"""The companion under faults: stale state, EKF divergence, resume or hand-over, bounded setpoints, lockstep.

The end-to-end flights run the real plant and the real companion processes in lockstep with a UDP relay
between them (``MavlinkRelay``) that drops the plant's LOCAL_POSITION_NED over a window of plant time: the
position stream stops while everything else (attitude, heartbeats, tick markers) flows, as when a mocap
system drops out. Outcomes come from the plant's ground truth and the companion's events.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import struct
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from companion.control.fallback import SafeHover, bound_setpoint
from companion.estimation.health import MAX_GATED, NIS_WINDOW, Freshness, InnovationMonitor
from companion.flight.companion import Companion, CompanionOptions, Phase
from companion.flight.status import LAND_TAKEOVER_MIN_ALT_M, takeover_refusal
from companion.link.measurements import AttitudeMeasurement, PositionMeasurement, VelocityMeasurement
from companion.mission.schema import parse_mission
from companion.model.vehicle_model import GRAVITY_MPS2
from flightcore import px4
from mpcflight.logread import read_messages
from tests.flights.test_companion_safety import _wait_for_track
from tests.plant_harness import REPO, free_udp_port, running_plant

MAX_TILT_RAD = math.radians(35.0)

HOVER_MISSION = {
    "name": "fault_hover",
    "controller": {"type": "lmpc"},
    "trajectory": {"type": "hover", "position_enu_m": [0.0, 0.0, 1.0], "duration_s": 6.0},
    "takeoff_altitude_m": 1.0,
    "start_hold_s": 0.5,
    "end_hold_s": 0.5,
}


# ------------------------------------------------------------------------------------------ bounded output
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=300, deadline=None)
@given(roll=floats, pitch=floats, yaw=floats, thrust=floats)
def test_bound_setpoint_always_finite_and_within_limits(roll, pitch, yaw, thrust):
    out = bound_setpoint([roll, pitch, yaw], thrust, MAX_TILT_RAD, yaw_fallback_rad=0.3, thrust_fallback_norm=0.6)
    assert np.all(np.isfinite(out.att_cmd_rad)) and math.isfinite(out.thrust_norm)
    assert math.hypot(out.att_cmd_rad[0], out.att_cmd_rad[1]) <= MAX_TILT_RAD * (1 + 1e-12)
    assert 0.0 <= out.thrust_norm <= 1.0
    fine = all(math.isfinite(v) for v in (roll, pitch, yaw, thrust))
    if fine and math.hypot(roll, pitch) <= MAX_TILT_RAD and 0.0 <= thrust <= 1.0:
        assert out.clipped == "" and np.array_equal(out.att_cmd_rad, [roll, pitch, yaw]) and out.thrust_norm == thrust


def test_bound_setpoint_repairs_each_kind_of_bad_value():
    level = bound_setpoint([math.nan, 0.1, 1.0], 0.5, MAX_TILT_RAD)
    assert level.att_cmd_rad.tolist() == [0.0, 0.0, 1.0] and "level" in level.clipped
    held = bound_setpoint([0.0, 0.0, math.inf], 0.5, MAX_TILT_RAD, yaw_fallback_rad=0.7)
    assert held.att_cmd_rad[2] == 0.7
    tilted = bound_setpoint([1.0, 1.0, 0.0], 0.5, MAX_TILT_RAD)
    assert math.isclose(math.hypot(*tilted.att_cmd_rad[:2]), MAX_TILT_RAD)
    assert math.isclose(tilted.att_cmd_rad[0], tilted.att_cmd_rad[1]), "scaled along its direction"
    assert bound_setpoint([0, 0, 0], 7.0, MAX_TILT_RAD).thrust_norm == 1.0
    assert bound_setpoint([0, 0, 0], -1.0, MAX_TILT_RAD).thrust_norm == 0.0
    assert bound_setpoint([0, 0, 0], math.nan, MAX_TILT_RAD, thrust_fallback_norm=0.6).thrust_norm == 0.6
    assert bound_setpoint("garbage", None, MAX_TILT_RAD).att_cmd_rad[:2].tolist() == [0.0, 0.0]


def _companion(mission: dict | None = None) -> Companion:
    text = yaml.safe_dump(mission or HOVER_MISSION)
    return Companion(parse_mission(text, "test.yaml"), CompanionOptions(lockstep=True, progress=False))


def test_safe_hover_holds_the_thrust_that_hovered_not_the_last_command():
    comp = _companion()
    safe = SafeHover(comp.model, comp.cfg.limits(comp.model))
    weight = comp.model.mass_kg * GRAVITY_MPS2
    t = 0.0
    for _ in range(400):  # 10 s of level hover at 1.05 m g (a heavier vehicle than the model)
        t += 0.025
        safe.note_trusted(t, np.array([0.0, 0.0, 0.4]), 1.05 * weight)
    for _ in range(8):  # then 0.2 s of an aggressive banked climb
        t += 0.025
        safe.note_trusted(t, np.array([0.5, -0.3, 0.5]), 1.6 * weight)
    att, thrust_n, thrust_norm = safe.command()
    assert att[:2].tolist() == [0.0, 0.0] and att[2] == 0.5
    assert abs(thrust_n - 1.05 * weight) < 0.05 * weight, "the average that held it up, not the climb"
    assert thrust_norm == comp.model.thrust_n_to_norm(thrust_n)
    for _ in range(2000):  # nonsense for a long time: still bounded near m g
        t += 0.025
        safe.note_trusted(t, np.array([0.0, 0.0, 0.0]), 100.0 * weight)
    assert safe.command()[1] <= 1.15 * weight + 1e-9
    safe.note_trusted(t + 1, np.array([math.nan, 0.0, 0.0]), weight)  # ignored
    assert math.isfinite(safe.command()[1])


# ------------------------------------------------------------------------------------------ health checks
def test_freshness_on_the_autopilot_clock():
    f = Freshness(0.5)
    assert not f.verdict(0.0).ok
    f.note_position(1.0)
    f.note_attitude(1.2)
    assert f.verdict(1.4).ok
    verdict = f.verdict(1.6)
    assert not verdict.ok and "position" in verdict.reason
    f.note_position(0.2)  # an older stamp does not make it fresher
    assert not f.verdict(1.6).ok
    f.reset()
    assert "no position" in f.verdict(1.6).reason
    with pytest.raises(ValueError):
        Freshness(0.0)


def test_innovation_monitor_passes_a_consistent_filter_and_flags_a_diverged_one():
    rng = np.random.default_rng(0)
    m = InnovationMonitor()
    for nis in rng.chisquare(3, 5000):  # a consistent 3-dof filter: never flagged (p < 1e-5 per window)
        m.note(float(nis), "gated" if nis > 16.27 else "ok")
        assert m.verdict().ok
    for _ in range(NIS_WINDOW):  # sustained inconsistency below the gate
        m.note(12.0, "ok")
    assert not m.verdict().ok and "mean position NIS" in m.verdict().reason
    m.clear()
    assert m.verdict().ok
    for _ in range(MAX_GATED):
        m.note(1e4, "gated")
    assert not m.verdict().ok and "in a row" in m.verdict().reason
    m.note(1e4, "reset")  # the EKF re-initialised the block itself: a fresh record
    assert m.verdict().ok
    m.note(-1.0, "late-dropped")
    assert m.mean_nis == 0.0


def test_a_diverged_ekf_is_reset_at_the_latest_measurements_with_the_last_sane_disturbance():
    """Real EKF, the companion's own measurement path: a mocap re-origin of 0.5 m mid-flight."""
    comp = _companion()
    comp.phase = Phase.FLY
    pos, att = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.3])
    comp.intake.ingest(AttitudeMeasurement(0.0, att, np.array([1.0, 0, 0, 0]), np.zeros(3)))
    comp.intake.ingest(PositionMeasurement(0.0, pos))
    rng = np.random.default_rng(1)
    t = 0.0
    for _ in range(100):
        t += 0.02
        comp.intake.ingest(AttitudeMeasurement(t, att, np.array([1.0, 0, 0, 0]), np.zeros(3)))
        comp.intake.ingest(PositionMeasurement(t, pos + rng.normal(0, 0.002, 3)))
        comp.intake.ingest(VelocityMeasurement(t, rng.normal(0, 0.05, 3)))
    assert comp.estimate.ekf_resets == 0, "no false alarm on a consistent hover"
    comp.estimate.sane_dist_enu_n = np.array([0.1, -0.05, 0.2])
    jumped = pos + np.array([0.5, 0.0, 0.0])
    for k in range(MAX_GATED):
        t += 0.02
        comp.intake.ingest(AttitudeMeasurement(t, att, np.array([1.0, 0, 0, 0]), np.zeros(3)))
        comp.intake.ingest(PositionMeasurement(t, jumped))
        if k < MAX_GATED - 1:
            assert comp.estimate.ekf_resets == 0
    assert comp.estimate.ekf_resets == 1
    assert np.allclose(comp.estimate.ekf.pos_enu_m, jumped, atol=1e-6)
    assert np.allclose(comp.estimate.ekf.dist_enu_n, [0.1, -0.05, 0.2])
    assert comp.estimate.ekf.counters.resets >= 1
    comp.phase = Phase.PREARM  # on the ground the same jump is not divergence (ground contact is unmodelled)
    comp2 = _companion()
    comp2.intake.ingest(AttitudeMeasurement(0.0, att, np.array([1.0, 0, 0, 0]), np.zeros(3)))
    comp2.intake.ingest(PositionMeasurement(0.0, np.zeros(3)))
    for k in range(3 * MAX_GATED):
        comp2.intake.ingest(PositionMeasurement(0.02 * (k + 1), np.array([0.5, 0.0, 0.0])))
    assert comp2.estimate.ekf_resets == 0


def test_takeover_refusal():
    assert takeover_refusal(armed=True, alt_m=0.8, landing=True)
    assert not takeover_refusal(armed=True, alt_m=LAND_TAKEOVER_MIN_ALT_M + 0.1, landing=True)
    assert not takeover_refusal(armed=True, alt_m=3.0, landing=False), "Hold at any height is taken over"
    assert not takeover_refusal(armed=False, alt_m=0.0, landing=True), "disarmed on the ground: a normal start"


def test_faults_options_in_the_mission():
    m = parse_mission(yaml.safe_dump(HOVER_MISSION | {"faults": {"resume": True, "stale_after_s": 0.3}}), "x.yaml")
    assert m.faults.resume and m.faults.stale_after_s == 0.3 and m.faults.hold_s == 1.0
    assert not parse_mission(yaml.safe_dump(HOVER_MISSION), "x.yaml").faults.resume
    for bad in ({"stale_after_s": 0.0}, {"hold_s": -1.0}, {"resume": "yes"}, {"resum": True}):
        with pytest.raises(ValueError, match="faults"):
            parse_mission(yaml.safe_dump(HOVER_MISSION | {"faults": bad}), "x.yaml")


# ------------------------------------------------------------------------------------------ the relay
_MSG_STAMP_OFFSET = {  # message id -> byte offset of time_boot_ms in the (untruncated) payload
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 8,
}


def frame_info(data: bytes) -> tuple[int, int | None]:
    """(message id, time_boot_ms or None) of a MAVLink 2 datagram holding one frame (the plant's way)."""
    if len(data) < 12 or data[0] != 0xFD:
        return -1, None
    msg_id = data[7] | data[8] << 8 | data[9] << 16
    offset = _MSG_STAMP_OFFSET.get(msg_id)
    if offset is None:
        return msg_id, None
    payload = data[10 : 10 + data[1]].ljust(offset + 4, b"\0")  # MAVLink 2 trims trailing zeros
    return msg_id, struct.unpack_from("<I", payload, offset)[0]


class MavlinkRelay:
    """companion <-> relay <-> plant on loopback UDP; ``drop(msg_id, time_boot_ms)`` decides per plant datagram.

    The plant sends to ``plant_side_port`` (its --offboard-port); the relay forwards to the companion's port and
    back. Tick markers and everything else pass unless ``drop`` says otherwise.
    """

    def __init__(self, companion_port: int, drop: Callable[[int, int | None], bool],
                 drop_up: Callable[[int, int], bool] | None = None) -> None:
        self.drop = drop
        self.drop_up = drop_up  # (message id, latest plant time_boot_ms seen) of companion -> plant datagrams
        self.dropped = 0
        self.dropped_up = 0
        self.latest_ms = 0
        self._plant_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._plant_side.bind(("127.0.0.1", 0))
        self._comp_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._comp_side.bind(("127.0.0.1", 0))
        self.plant_side_port = self._plant_side.getsockname()[1]
        self._companion = ("127.0.0.1", companion_port)
        self._plant: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        socks = [self._plant_side, self._comp_side]
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self._plant_side:
                    self._plant = addr
                    msg_id, stamp_ms = frame_info(data)
                    if stamp_ms is not None:
                        self.latest_ms = max(self.latest_ms, stamp_ms)
                    if self.drop(msg_id, stamp_ms):
                        self.dropped += 1
                        continue
                    self._comp_side.sendto(data, self._companion)
                elif self._plant is not None:
                    if self.drop_up is not None and self.drop_up(frame_info(data)[0], self.latest_ms):
                        self.dropped_up += 1
                        continue
                    self._plant_side.sendto(data, self._plant)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._plant_side.close()
        self._comp_side.close()


def _position_gap(t0_s: float, t1_s: float) -> Callable[[int, int | None], bool]:
    def drop(msg_id: int, stamp_ms: int | None) -> bool:
        return (msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED and stamp_ms is not None
                and t0_s * 1e3 <= stamp_ms < t1_s * 1e3)

    return drop


def _fly_with_gap(tmp_path: Path, faults: dict, gap_s: tuple[float, float], **mission) -> dict:
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(HOVER_MISSION | {"faults": faults} | mission))
    comp_port = free_udp_port()
    relay = MavlinkRelay(comp_port, _position_gap(*gap_s))
    try:
        with running_plant(tmp_path, "--lockstep", "--offboard-port", str(relay.plant_side_port)) as plant:
            cmd = [sys.executable, "-m", "mpcflight", "run", str(path), "--url", f"udpin:127.0.0.1:{comp_port}",
                   "--lockstep", "--log", str(tmp_path / "companion.mcap"), "--no-progress"]
            proc = subprocess.run(cmd, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True,
                                  text=True, timeout=240)
            plant.stop()
    finally:
        relay.close()
    assert relay.dropped > 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    events = [m.data["message"] for m in read_messages(tmp_path / "companion.mcap", {"/companion/events"})]
    truth = [m.data for m in read_messages(plant.log_path, {"/plant/truth"})]
    loop = [m.data for m in read_messages(plant.log_path, {"/plant/attitude_loop"})]
    plant_events = [(m.log_time_ns * 1e-9, m.data["message"]) for m in read_messages(plant.log_path, {"/plant/events"})]
    stats = json.loads(plant.stats_path.read_text())
    return {"proc": proc, "events": events, "truth": truth, "loop": loop, "stats": stats, "plant_events": plant_events}


def _modes(loop: list[dict]) -> list[int]:
    out: list[int] = []
    for d in loop:
        if not out or out[-1] != d["custom_mode"]:
            out.append(d["custom_mode"])
    return out


def _common_checks(run: dict) -> None:
    stats = run["stats"]
    t_disarmed = next(d["t_s"] for d in reversed(run["loop"]) if d["armed"])
    wall_paced = [t for t, e in run["plant_events"] if "runs on the wall clock" in e and t < t_disarmed]
    assert not wall_paced, "every tick marker in flight was answered: the plant never fell to its wall timeout"
    assert not stats["links"]["offboard"]["setpoints_rejected"], "no NaN or out-of-range setpoint on the wire"
    z = -np.array([d["pos_ned_m"][2] for d in run["truth"]])
    t = np.array([d["t_s"] for d in run["truth"]])
    airborne = t[z > 0.5]
    first_up, last_up = airborne[0], airborne[-1]
    during = (t > first_up) & (t < last_up)
    assert np.all(z[during] > 0.3), "never sagged towards the ground during the fault"
    xy = np.array([d["pos_ned_m"][:2] for d in run["truth"]])
    assert np.max(np.linalg.norm(xy, axis=1)) < 0.5, "stayed near the hover point"
    vz = np.array([d["vel_ned_mps"][2] for d in run["truth"]])
    on_ground = np.array([d["on_ground"] for d in run["truth"]])
    touch = np.flatnonzero(on_ground[1:] & ~on_ground[:-1])
    assert touch.size and vz[touch[-1]] < 1.0, "a gentle touchdown"
    assert not run["loop"][-1]["armed"]


@pytest.mark.slow
def test_stale_position_holds_hands_over_and_resumes_the_mission(tmp_path):
    run = _fly_with_gap(tmp_path, {"resume": True, "stale_after_s": 0.5, "hold_s": 1.0}, (5.5, 7.5))
    out = run["proc"].stdout + run["proc"].stderr
    assert run["proc"].returncode == 0, out
    assert "landed and disarmed" in out
    ev = run["events"]
    i_fault = next(i for i, e in enumerate(ev) if e.startswith("fault: no position measurement"))
    i_hold = next(i for i, e in enumerate(ev) if "handing over to the autopilot" in e)
    i_reset = next(i for i, e in enumerate(ev) if "fault cleared" in e and "EKF reset" in e)
    i_resume = next(i for i, e in enumerate(ev) if "mission resumed" in e)
    assert i_fault < i_hold < i_reset < i_resume
    modes = _modes(run["loop"])
    k = modes.index(px4.OFFBOARD_MODE)
    assert modes[k : k + 4] == [px4.OFFBOARD_MODE, px4.HOLD_MODE, px4.OFFBOARD_MODE, px4.LAND_MODE], modes
    _common_checks(run)


@pytest.mark.slow
def test_stale_position_without_resume_leaves_it_to_the_autopilot_which_lands(tmp_path):
    run = _fly_with_gap(tmp_path, {"resume": False, "stale_after_s": 0.5, "hold_s": 1.0}, (5.5, 60.0))
    out = run["proc"].stdout + run["proc"].stderr
    assert run["proc"].returncode == 1, out
    assert "mission abandoned" in out
    ev = run["events"]
    assert any("handing over" in e for e in ev) and any("no resume: landing" in e for e in ev)
    assert not any("resumed" in e for e in ev)
    modes = _modes(run["loop"])
    k = modes.index(px4.OFFBOARD_MODE)
    assert modes[k : k + 3] == [px4.OFFBOARD_MODE, px4.HOLD_MODE, px4.LAND_MODE], modes
    t = np.array([d["t_s"] for d in run["loop"]])
    mode = np.array([d["custom_mode"] for d in run["loop"]])
    t_offboard = t[np.argmax(mode == px4.OFFBOARD_MODE)]
    t_hold = t[np.argmax((mode == px4.HOLD_MODE) & (t > t_offboard))]
    t_land = t[np.argmax(mode == px4.LAND_MODE)]
    assert 5.5 + 0.5 + 1.0 <= t_hold < 5.5 + 0.5 + 1.0 + 0.2, "Hold after stale_after_s + hold_s"
    assert 4.9 < t_land - t_hold < 5.3, "Hold for HOLD_BEFORE_LAND_S, then Land"
    _common_checks(run)


@pytest.mark.slow
def test_real_time_hold_that_cannot_get_through_is_done_by_the_autopilot_failsafe_then_resumed(tmp_path):
    """Real time: position lost for 3.5 s and, meanwhile, every command the companion sends lost as well. The
    companion stops streaming after its safe hold, PX4's offboard-loss failsafe holds, and when both clear the
    companion re-engages Offboard and finishes the mission."""
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(HOVER_MISSION | {"faults": {"resume": True}}))
    comp_port = free_udp_port()
    window: dict[str, float] = {}

    def in_window(stamp_ms: int | None, until_s: float) -> bool:
        t0 = window.get("t0_s")
        return t0 is not None and stamp_ms is not None and t0 * 1e3 <= stamp_ms < (t0 + until_s) * 1e3

    def drop(msg_id: int, stamp_ms: int | None) -> bool:
        return msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED and in_window(stamp_ms, 3.5)

    def drop_up(msg_id: int, latest_ms: int) -> bool:
        return msg_id == mavlink.MAVLINK_MSG_ID_COMMAND_LONG and in_window(latest_ms, 3.5)

    relay = MavlinkRelay(comp_port, drop, drop_up)
    try:
        with running_plant(tmp_path, "--offboard-port", str(relay.plant_side_port)) as plant:
            cmd = [sys.executable, "-m", "mpcflight", "run", str(path), "--url", f"udpin:127.0.0.1:{comp_port}",
                   "--log", str(tmp_path / "companion.mcap"), "--no-progress"]
            proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            _wait_for_track(tmp_path / "companion.mcap", proc)
            window["t0_s"] = relay.latest_ms * 1e-3 + 0.5
            out, _ = proc.communicate(timeout=120)
            plant.stop()
    finally:
        relay.close()
    assert proc.returncode == 0, out
    assert relay.dropped > 0 and relay.dropped_up > 0
    events = [m.data["message"] for m in read_messages(tmp_path / "companion.mcap", {"/companion/events"})]
    assert any("mission resumed" in e for e in events)
    plant_events = [(m.log_time_ns * 1e-9, m.data["message"]) for m in read_messages(plant.log_path,
                                                                                      {"/plant/events"})]
    t_failsafe = next(t for t, e in plant_events if "Failsafe: no offboard" in e)
    t_hold = next(t for t, e in plant_events if e == "Flight mode: Hold")
    assert t_hold == t_failsafe, "the autopilot's failsafe held, not the (lost) command"
    t0 = window["t0_s"]
    # stale_after_s + hold_s + COM_OF_LOSS_T = 2.5 s; the margin is for a loaded machine's late ticks
    assert t0 + 2.0 < t_failsafe < t0 + 4.0, "the failsafe engaged after the safe hold, not before"
    truth = [m.data for m in read_messages(plant.log_path, {"/plant/truth"})]
    t = np.array([d["t_s"] for d in truth])
    z = -np.array([d["pos_ned_m"][2] for d in truth])
    assert np.all(z[(t > t0) & (t < t0 + 6.0)] > 0.5), "held in the air through the fault"
    loop = [m.data for m in read_messages(plant.log_path, {"/plant/attitude_loop"})]
    assert not loop[-1]["armed"] and truth[-1]["on_ground"]


def test_ekf_resets_that_do_not_hold_make_the_state_untrusted():
    """Three divergence resets within 10 s (a stuck sensor the filter keeps trusting): a fault, until they age."""
    comp = _companion()
    comp.estimate.ekf.initialize(0.0, np.array([0.0, 0.0, 1.0]))

    def fresh_at(t_s: float):
        comp.estimate.freshness.note_position(t_s)
        comp.estimate.freshness.note_attitude(t_s)
        return comp.faults.state_verdict(t_s)

    assert fresh_at(1.0).ok
    comp.faults.divergences.note(1.0)
    comp.faults.divergences.note(3.0)
    assert fresh_at(4.0).ok
    comp.faults.divergences.note(4.0)
    verdict = fresh_at(5.0)
    assert not verdict.ok and "diverged 3 times" in verdict.reason
    assert fresh_at(11.5).ok  # the first reset is more than 10 s old
