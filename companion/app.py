"""The companion's flight: connect, stream, arm, Offboard, take off, track, hold, land, disarm.

One asyncio task owns the control tick. In real time it ticks on the wall clock at the controller rate; in
lockstep it ticks on the autopilot's tick markers (SYSTEM_TIME stamped with the control instant) and answers
each with the setpoint stamped with it (docs/architecture.md), always: a safe or idle setpoint if nothing
else, so the plant's clock never falls back to its wall-clock timeout. Measurements reach the EKF as they
arrive.

Faults in flight (docs/missions.md, ``faults``), all timed on the autopilot's clock:

* Stale state (no position or attitude for ``stale_after_s``) or a lost link: the EKF is no longer trusted
  and no MPC setpoint goes out. For ``hold_s`` the companion holds the safe setpoint (level, held yaw, the
  thrust that hovered: ``control.fallback.SafeHover``), then commands the autopilot's Hold and stops flying
  the mission; if that command cannot get through the companion stops streaming (real time) and PX4's
  offboard-loss failsafe (COM_OF_LOSS_T) holds. The mission clock stops at the fault.
* EKF divergence (innovation tests, ``estimation.health.InnovationMonitor``): the EKF restarts at the
  latest measurements with the last sane disturbance estimate; counted and logged, the flight goes on.
* The fault clears (fresh measurements, link up, EKF restarted on them and healthy for
  ``RECOVER_CONFIRM_S``): with ``faults.resume`` the companion streams setpoints again, asks for Offboard and
  continues the mission from where its clock stopped. Without it the vehicle stays the autopilot's: Hold for
  ``HOLD_BEFORE_LAND_S`` (PX4's COM_FAIL_ACT_T default, what its own offboard-loss failsafe does), then Land
  (or, with ``land: false``, the companion ends and leaves it in Hold).
* The autopilot restarted (``TIME_RESET``): everything it said before is stale; the EKF is discarded, no
  setpoint goes out again and the companion ends (a rebooted autopilot is on the ground, disarmed: flying
  again is the operator's decision).

Started while the vehicle is already armed and airborne (a companion restarted after the previous one died),
the companion does not arm or take off: it streams a safe hover, switches to Offboard and flies the mission
from where the vehicle is. It does not take over a landing (autopilot in Land) below
``LAND_TAKEOVER_MIN_ALT_M``.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import signal
import statistics
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.control.fallback import SafeHover, bound_setpoint
from companion.control.selection import ControllerSelection
from companion.control.types import ControlOutput, MpcConfig, ReferenceWindow
from companion.estimation.clock import SYNC_PERIOD_S, PlantClock
from companion.estimation.ekf import DisturbanceEKF, EkfConfig
from companion.estimation.health import Freshness, HealthVerdict, RecentEvents
from companion.estimation.sources import MOCAP_EKF, Detection, SourceDetector, measurement_model
from companion.flight_log import CompanionLog
from companion.link.autopilot import (
    HOVER_THRUST_WARN_FRACTION,
    READY_TIMEOUT_S,
    CommandSpec,
    ConfigureReport,
    ParamWrite,
    Readiness,
    configure_autopilot,
    hover_thrust_disagreement,
    restore_params,
    select_profile,
)
from companion.link.connection import DEFAULT_URL, LinkEvent, LinkEventKind, MavlinkLink
from companion.link.measurements import (
    AttitudeMeasurement,
    MeasurementDecoder,
    PositionMeasurement,
    VelocityMeasurement,
    attitude_target_from_enu,
)
from companion.link.self_faults import SelfFault, SelfFaults
from companion.mission.identification import excitation_at, identification_of
from companion.mission.reference import MissionReference, mission_reference
from companion.mission.schema import Mission
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel, load_vehicle_model
from companion.progress import MissionProgress
from flightcore.heap import frozen_heap

log = logging.getLogger("companion")

STREAM_BEFORE_OFFBOARD_S = 1.0  # PX4 wants the setpoint stream running before the switch
LANDING_TIMEOUT_S = 60.0
AIRBORNE_ALT_M = 0.15  # above this the ground no longer holds the vehicle up (EKF input model)
LOCKSTEP_TICK_TIMEOUT_S = 10.0
LOCKSTEP_TICK_POLL_S = 0.25
LOCKSTEP_DEAD_AFTER_S = 2.0
LINK_GIVE_UP_S = 30.0  # a lost link that has not come back by then ends the companion (the vehicle is the
# autopilot's: its failsafe holds and lands it)
# The EKF's noise and divergence tests per position source: companion/estimation/sources.py (mission
# `estimation`); motion capture's is the one flown until `auto` has decided.
FLIGHT_EKF: EkfConfig = MOCAP_EKF
CLOCK_LOG_PERIOD_S = 1.0  # /companion/clock this often (companion's clock) in real time
RECOVER_CONFIRM_S = 0.5  # a cleared fault must stay cleared this long before the companion re-engages
RESUME_STREAM_S = 0.5  # setpoints streamed before asking for Offboard again (PX4 wants > 2 Hz for 1 s... of
# which the stream kept up during the fault already counts)
# A fault that keeps coming back (a failing sensor, a starved CPU) is not flown through again and again: after
# this many resumes within the window the vehicle stays the autopilot's (Hold, then Land, as without `resume`).
MAX_DIVERGENCES_PER_WINDOW = 3  # EKF divergence resets this often: the state is not trusted (a fault)
DIVERGENCE_WINDOW_S = 10.0
MAX_RESUMES_PER_WINDOW = 3
RESUME_WINDOW_S = 60.0
HOLD_BEFORE_LAND_S = 5.0  # without `resume`: Hold this long, then Land (PX4's COM_FAIL_ACT_T default)
COMMAND_RETRY_S = 1.0  # a Hold that did not take is asked again this often
# A landing is not taken over below this height: at PX4's 0.7 m/s landing speed the vehicle touches down in
# about 2 s, less than the setpoint stream + switch + settling a takeover needs, and the land detector may
# disarm mid-switch; ground effect is strongest there too. Let the landing finish.
LAND_TAKEOVER_MIN_ALT_M = 1.5
HOME_POSITION_WAIT_S = 1.5  # an airborne takeover asks where the vehicle took off; without an answer: the origin
PREARM_STATE_WAIT_S = 10.0  # a state that does not become fresh by then ends the companion before take-off
# Readiness (docs/architecture.md, "Autopilot profiles"): ArduCopter sends no position until its EKF origin is
# set (~42 s after the first connection) and refuses to arm for ~25 s after boot, so the wait is long and says
# what it waits for (READY_TIMEOUT_S, `run --ready-timeout`); arming refused while the pre-arm checks settle is
# asked again until the same deadline.
READY_PROGRESS_S = 5.0  # a progress line (and an event when what is missing changes) this often while waiting
ARM_RETRY_S = 1.0
# The input model on the ground: a vehicle held by the ground rises only once its thrust exceeds the weight;
# until the measured climb rate passes this (or the autopilot's land detector says in air) the EKF's input is
# the ground-held one (level, the weight), whatever was commanded.
LIFTOFF_VZ_MPS = 0.1
PARAM_RESTORE_TIMEOUT_S = 10.0
SANE_DIST_FRACTION = 0.5  # a disturbance estimate above this fraction of the weight is not "sane"


class FaultState(StrEnum):
    NONE = "none"
    SAFE_HOLD = "safe_hold"  # level, hover thrust, for hold_s: the EKF is not trusted
    HANDED_OVER = "handed_over"  # the autopilot flies (Hold commanded, or its failsafe)
    REENGAGE = "reengage"  # cleared and `resume`: streaming before asking for Offboard again


def takeover_refusal(armed: bool, alt_m: float, landing: bool) -> str:
    """Why a companion starting now must not take the vehicle over ("" if it may)."""
    if armed and landing and alt_m < LAND_TAKEOVER_MIN_ALT_M:
        return (f"the autopilot is landing at {alt_m:.2f} m (< {LAND_TAKEOVER_MIN_ALT_M} m): "
                "not taking over, the landing finishes")
    return ""


class Phase(StrEnum):
    CONNECT = "connect"
    PREARM = "prearm"
    FLY = "fly"
    LAND = "land"
    DONE = "done"


@dataclass
class CompanionOptions:
    url: str = DEFAULT_URL
    lockstep: bool = False
    log_path: Path | None = None
    source_system: int = 1
    source_component: int = 191
    connect_timeout_s: float = 30.0
    progress: bool = True
    signing_key: bytes | None = None  # MAVLink 2 signing secret (flightcore.signing.load_signing_key)
    ready_timeout_s: float = READY_TIMEOUT_S  # wall seconds to wait for the autopilot to be ready to fly
    self_faults: tuple[SelfFault, ...] = ()  # faults injected inside the companion (``run --inject-fault``)


@dataclass
class FlightOutcome:
    ok: bool
    reason: str
    ticks: int = 0
    deadline_misses: int = 0
    fallbacks: dict[int, int] = field(default_factory=dict)
    faults: int = 0  # stale-state / link faults in flight
    ekf_resets: int = 0  # divergence resets and restarts after a fault


class Companion:
    def __init__(self, mission: Mission, opts: CompanionOptions) -> None:
        self.mission = mission
        self.opts = opts
        self.model: VehicleModel = load_vehicle_model(mission.vehicle_model_path())
        self.selection = ControllerSelection(mission, self.model, opts.lockstep)
        estimation = mission.estimation
        # the position/velocity source's model; `auto` flies motion capture's until SourceDetector decides
        self.measurement = measurement_model("mocap" if estimation.source == "auto" else estimation.source,
                                             estimation, self.model.measurement_noise)
        self._detector: SourceDetector | None = None  # set at connect for `auto`, None once decided
        self.ekf = DisturbanceEKF(self.model, self.measurement.ekf)
        self.decoder = MeasurementDecoder()
        self.self_faults = SelfFaults(opts.self_faults)
        self.link = MavlinkLink(opts.url, opts.source_system, opts.source_component, signing_key=opts.signing_key)
        self.runlog: CompanionLog | None = None
        self.phase = Phase.CONNECT
        self.profile: Any = None
        self.reference: MissionReference | None = None
        self._identifying = identification_of(mission.trajectory_obj()) is not None  # pulses to add (_excite)
        self.t_fly0_s = 0.0
        self.ticks = 0
        self.deadline_misses = 0
        self.fallbacks: dict[int, int] = {}
        self.solve_times: deque[float] = deque(maxlen=200)
        self._ticks_q: asyncio.Queue[int] = asyncio.Queue()
        self._latest_att: AttitudeMeasurement | None = None
        self._latest_pos: PositionMeasurement | None = None
        self._latest_stamp_ms = 0
        self._latest_stamp_mono = 0.0
        self.clock = PlantClock()  # the autopilot's clock in real time (TIMESYNC, stamps)
        self._t_sync_mono = -math.inf
        self._last_tick_ms = -1
        self._armed = False
        self._offboard = False
        self._custom_mode = 0
        self._landed_state = mavlink.MAV_LANDED_STATE_UNDEFINED
        self._landing = False  # the autopilot is in its Land mode
        self._stop_requested = False
        self._link_lost = False
        self._link_lost_mono = 0.0
        self._last_cmd = (np.zeros(3), 0.0)  # att_cmd_rad, thrust_n actually sent
        self._t_stream_start_s: float | None = None
        self._t_land_s = 0.0
        self.progress: MissionProgress | None = None
        self._end_reason = ""
        self.freshness = Freshness(mission.faults.stale_after_s)
        self.innovations = self.measurement.monitor.monitor()
        self._t_clock_log_mono = -math.inf
        self._clock_rate_logged = False
        self._clock_reanchors_logged = 0
        self.safe = SafeHover(self.model, self.cfg.limits(self.model))
        self._latest_vel: VelocityMeasurement | None = None
        self._fault = FaultState.NONE
        self._fault_reason = ""
        self._fault_t0_s = 0.0
        self._tau_paused_s = 0.0
        self._t_handover_s = 0.0
        self._t_last_hold_cmd_s = -math.inf
        self._t_healthy_since_s: float | None = None
        self._t_reengage_s = 0.0
        self._hold_taken = False  # the autopilot acknowledged our Hold (or is seen out of Offboard)
        self._offboard_task: asyncio.Task[int] | None = None
        self._hold_task: asyncio.Task[int] | None = None
        self._bg_tasks: set[asyncio.Task[int]] = set()
        self._ekf_trusted = True
        self._sane_dist = np.zeros(3)
        self.fault_count = 0
        self.ekf_resets = 0
        self._autopilot_restarted = False
        self._answered = False
        self._fault_landing = False
        self._taken_over = False  # the autopilot left Offboard mid-mission (pilot or failsafe)
        self._resumes = RecentEvents(RESUME_WINDOW_S)
        self._divergences = RecentEvents(DIVERGENCE_WINDOW_S)
        self._resume_budget_logged = False
        self.setpoints_bounded = 0
        self._prearm_wait_logged = False
        self._t_bounded_logged_s = -math.inf
        # the autopilot profile's sequence: readiness, arming, motor start, parameters written and restored
        self.readiness = Readiness()
        self.config_report = ConfigureReport()
        self._ready_deadline_mono = math.inf
        self._t_next_arm_s = -math.inf
        self._t_armed_s: float | None = None  # when we armed it (None: not by us, or not yet)
        self._t_motors_ready_s = -math.inf  # from then on the motors give the commanded thrust
        self._ground_z_m: float | None = None  # the EKF's height of the ground under the disarmed vehicle
        self._in_control = False  # the companion flies the vehicle (what may be streamed depends on it)
        self._prearm_bit_logged = False

    # ---- events and measurements ----------------------------------------------------------------------
    def _event(self, kind: str, message: str, level: int = logging.INFO) -> None:
        log.log(level, "%s", message)
        if self.runlog is not None:
            self.runlog.event(self._now_s(), kind, message, level)

    def _now_s(self) -> float:
        """The autopilot's clock: sim time in lockstep; in real time ``PlantClock``'s estimate (TIMESYNC round
        trips, never behind the newest stamp plus the wall since: a delayed link does not delay the clock)."""
        if self.opts.lockstep or self._latest_stamp_mono == 0.0:
            return self._latest_stamp_ms * 1e-3
        return self.clock.now_s(time.monotonic())

    def _effect_times_s(self, t_s: float) -> tuple[float, float]:
        """``_effect_time_s`` of the attitude and of the thrust of one setpoint, from one reading of the clock
        (two readings would split one command into two inputs microseconds apart)."""
        t_att = self._effect_time_s(t_s)
        thrust_dead_s = self.model.thrust_delay_s
        if thrust_dead_s is None:
            return t_att, t_att
        return t_att, t_att - self.model.attitude_delay_s + thrust_dead_s

    def _effect_time_s(self, t_s: float) -> float:
        """When a setpoint sent now for instant ``t_s`` acts on the vehicle: in real time after the uplink's
        delay (and the computation since ``t_s``); in lockstep at ``t_s`` (the plant applies it at the tick);
        its attitude then after the autopilot's own dead time (the vehicle model's ``attitude_delay_s``), so the
        EKF queues the command until then and the MPC plans from the state it will act on (a Smith predictor).
        The thrust after the model's ``thrust_delay_s`` instead when it has one (``_effect_times_s``; identified:
        an attitude loop's own lag is not the thrust's), else the same dead time (a transport delay, as PX4
        SIH's)."""
        dead_s = self.model.attitude_delay_s
        if self.opts.lockstep or self._latest_stamp_mono == 0.0:
            return t_s + dead_s
        return max(t_s, self._now_s()) + self.clock.uplink_delay_s() + dead_s

    def _sync_clock(self) -> None:
        """Real time: a TIMESYNC request every SYNC_PERIOD_S (the answers feed ``self.clock``)."""
        mono = time.monotonic()
        if mono - self._t_sync_mono < SYNC_PERIOD_S or self.link.autopilot is None:
            return
        self._t_sync_mono = mono
        with contextlib.suppress(OSError):
            self.link.send_message(self.link.mav.timesync_encode(0, self.clock.request(mono)))
        self._log_clock(mono)

    def _log_clock(self, mono: float) -> None:
        """The clock model in the log: an event when the rate is first measured and at each restart of its
        window, ``/companion/clock`` once a second."""
        clock = self.clock
        if clock.rate_measured and not self._clock_rate_logged:
            self._clock_rate_logged = True
            st = clock.status(mono)
            self._event("clock", f"autopilot clock synced: rate {st.rate:.4f} of the companion's, offset "
                                 f"{st.offset_s:.3f} s, shortest round trip {1e3 * st.rtt_min_s:.1f} ms, uplink "
                                 f"{1e3 * st.uplink_delay_s:.1f} ms")
        if clock.reanchors > self._clock_reanchors_logged:
            self._clock_reanchors_logged = clock.reanchors
            self._event("clock", f"autopilot clock jumped or left the sane rate band: its model restarts "
                                 f"(#{clock.reanchors}, rate kept {clock.rate:.4f})", logging.WARNING)
        if self.runlog is not None and mono - self._t_clock_log_mono >= CLOCK_LOG_PERIOD_S and clock.synced:
            self._t_clock_log_mono = mono
            self.runlog.clock(self._now_s(), clock.status(mono))

    def _detect_source(self, m: PositionMeasurement) -> None:
        """``estimation.source: auto``: positions on the ground until the detector can decide; airborne, armed
        or flying it decides at once on what it has (too little: the autopilot-estimate model, the safe side)."""
        detector = self._detector
        if detector is None:
            return
        on_ground = not self._armed and self.phase in (Phase.CONNECT, Phase.PREARM)
        if on_ground:
            detector.note(m.t_s, m.pos_enu_m)
            if not detector.ready:
                return
        self._use_source(detector.decide())

    def _use_source(self, detection: Detection) -> None:
        self._detector = None
        self.measurement = measurement_model(detection.source, self.mission.estimation, self.model.measurement_noise)
        self.ekf.retune(self.measurement.ekf)
        self.innovations = self.measurement.monitor.monitor()
        self._event("estimation", f"position source: {detection.reason}; measurement model "
                                  f"{self.measurement.describe()}")

    @property
    def _airborne(self) -> bool:
        """Above the ground the disarmed vehicle stood on (PX4's local z at rest is not 0: -0.39 .. +0.39 m
        between runs), or, with no such ground seen (an airborne takeover), above the local frame's 0."""
        ground_z_m = self._ground_z_m if self._ground_z_m is not None else 0.0
        return self.ekf.initialized and float(self.ekf.pos_enu_m[2]) - ground_z_m > AIRBORNE_ALT_M

    def _note_ground(self) -> None:
        """Disarmed and not in the air: where the EKF is now is the ground (the input model's reference)."""
        if self.ekf.initialized and not self._armed and self._landed_state != mavlink.MAV_LANDED_STATE_IN_AIR:
            self._ground_z_m = float(self.ekf.pos_enu_m[2])

    def _lifting_off(self) -> bool:
        """The vehicle measurably leaves the ground: climbing, or the autopilot's land detector says in air."""
        if self._landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF):
            return True
        vz_mps = float(self._latest_vel.vel_enu_mps[2]) if self._latest_vel is not None else math.nan
        return math.isfinite(vz_mps) and vz_mps > LIFTOFF_VZ_MPS

    def _on_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if msg.get_srcComponent() != getattr(self.link.autopilot, "component_id", 1):
            return
        stamp = getattr(msg, "time_boot_ms", None)
        if isinstance(stamp, int) and stamp >= self._latest_stamp_ms:
            self._latest_stamp_ms, self._latest_stamp_mono = stamp, time.monotonic()
            self.clock.on_stamp(stamp * 1e-3, self._latest_stamp_mono)
        if kind == "TIMESYNC" and msg.tc1 != 0:  # an answer to our request (tc1 == 0: the autopilot asks)
            self.clock.on_answer(int(msg.tc1), int(msg.ts1), time.monotonic())
        if self.runlog is not None and kind != "BAD_DATA":
            self.runlog.mavlink(self._now_s(), msg)
        if kind == "HEARTBEAT":
            self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.profile is not None:
                offboard = self.profile.is_offboard(msg)
                if msg.custom_mode != self._custom_mode:
                    self._event("mode", f"autopilot mode {self.profile.mode_name(msg)}")
                self._offboard = offboard
                self._landing = self.profile.is_landing(msg)
            self._custom_mode = msg.custom_mode
            return
        if kind == "EXTENDED_SYS_STATE":
            self._landed_state = msg.landed_state
            self.readiness.on_message(msg)
            return
        if kind in ("SYS_STATUS", "EKF_STATUS_REPORT", "STATUSTEXT"):
            text = self.readiness.on_message(msg)
            if text:  # the autopilot's own words (pre-arm reasons, failsafes, mode changes): all in the log
                severity = int(getattr(msg, "severity", mavlink.MAV_SEVERITY_INFO))
                self._event("autopilot", f"{self.profile.name if self.profile else 'autopilot'}: {text}",
                            logging.WARNING if severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO)
            return
        if kind == "SYSTEM_TIME" and self.opts.lockstep:
            self._ticks_q.put_nowait(int(msg.time_boot_ms))
            return
        if kind not in ("LOCAL_POSITION_NED", "ATTITUDE"):
            return  # the EKF's measurements (eq. 2): position, velocity, attitude
        offset_up_m = 0.0
        if self.self_faults:  # an injected fault (``--inject-fault``); the clock is read only when there is one
            mission_t_s = self._mission_time_s()
            if self.self_faults.drops(kind, mission_t_s):
                return  # the measurement never reached us
            offset_up_m = self.self_faults.position_offset_up_m(mission_t_s)
        try:
            measurements = self.decoder.decode(msg)
        except ValueError as exc:
            self._event("measurement", f"rejected {kind}: {exc}", logging.WARNING)
            return
        for m in measurements:
            if offset_up_m and isinstance(m, PositionMeasurement):
                m = PositionMeasurement(m.t_s, m.pos_enu_m + np.array([0.0, 0.0, offset_up_m]))
            self._ingest(m)

    def _mission_time_s(self) -> float | None:
        """Seconds since the companion took control (None before): the clock of ``--inject-fault``."""
        return self._now_s() - self.t_fly0_s if self.phase in (Phase.FLY, Phase.LAND) else None

    def _ingest(self, m: Any) -> None:
        if isinstance(m, PositionMeasurement):
            self._latest_pos = m
            self.freshness.note_position(m.t_s)
            self._detect_source(m)
            if not self.ekf.initialized:
                if self._latest_att is None:
                    return
                self.ekf.initialize(m.t_s, m.pos_enu_m, att_rad=self._latest_att.att_rad)
                self.innovations.clear()
                self._event("ekf", f"EKF initialised at {np.round(m.pos_enu_m, 3).tolist()} m (ENU)")
                return
            result = self.ekf.update_position(m.t_s, m.pos_enu_m)
            if not (self.phase == Phase.FLY and self._airborne):
                # The ground's reaction is outside eq. 1: lift-off and touch-down are not divergence.
                self.innovations.clear()
                return
            self.innovations.note(result.nis, result.reason, m.pos_enu_m)
            verdict = self.innovations.verdict()
            if not verdict.ok and self._ekf_trusted and self._reset_ekf(f"EKF diverged ({verdict.reason})"):
                self._divergences.note(m.t_s)
        elif isinstance(m, VelocityMeasurement):
            self._latest_vel = m
            if self.ekf.initialized:
                self.ekf.update_velocity(m.t_s, m.vel_enu_mps)
                pos = self._latest_pos
                if self.phase == Phase.FLY and self._airborne and pos is not None and pos.t_s == m.t_s:
                    self.innovations.note_pair(m.t_s, pos.pos_enu_m, m.vel_enu_mps)  # one LOCAL_POSITION_NED
        elif isinstance(m, AttitudeMeasurement):
            self._latest_att = m
            self.freshness.note_attitude(m.t_s)
            if self.ekf.initialized:
                self.ekf.update_attitude(m.t_s, m.att_rad)

    def _reset_ekf(self, why: str) -> bool:
        """Restart the EKF at the latest measurements with the last sane disturbance; False if there are none.

        The disturbance restarts at the last value seen while the filter was healthy (not zero): it is the
        slowest state to re-converge (seconds) and what it models (wind, mass and thrust-map error) does not
        change when the filter goes wrong, while zero would drop the vehicle by the weight error at once. It
        restarts with its initial uncertainty, so a wrong value is corrected as fast as a fresh start would.
        """
        pos, att = self._latest_pos, self._latest_att
        if pos is None or att is None:
            return False
        vel = None
        if self._latest_vel is not None and abs(self._latest_vel.t_s - pos.t_s) < 0.1:
            vel = self._latest_vel.vel_enu_mps
        self.ekf.reset(pos.t_s, pos.pos_enu_m, vel, att.att_rad, dist_enu_n=self._sane_dist)
        self.innovations.clear()
        self.ekf_resets += 1
        self._event("ekf", f"{why}: EKF reset #{self.ekf_resets} at {np.round(pos.pos_enu_m, 3).tolist()} m, "
                           f"disturbance {np.round(self._sane_dist, 3).tolist()} N", logging.WARNING)
        return True

    def _on_link_event(self, ev: LinkEvent) -> None:
        if ev.kind == LinkEventKind.LINK_LOST:
            self._link_lost = True
            self._link_lost_mono = time.monotonic()
            self._event("link", f"link lost ({ev.detail}): the autopilot's failsafe takes over", logging.ERROR)
        elif ev.kind == LinkEventKind.LINK_REGAINED:
            self._link_lost = False
            self._event("link", "link regained")
        elif ev.kind == LinkEventKind.TIME_RESET:
            self._event("link", f"autopilot restarted ({ev.detail}): state is stale", logging.ERROR)
            self.ekf = DisturbanceEKF(self.model, self.measurement.ekf)
            self.decoder.reset()
            self.freshness.reset()
            self.innovations.clear()
            self._latest_pos = self._latest_att = self._latest_vel = None
            self._latest_stamp_ms, self._latest_stamp_mono, self._last_tick_ms = 0, 0.0, -1
            self.clock.reset()
            if self.phase in (Phase.FLY, Phase.LAND):
                self._autopilot_restarted = True  # nothing goes out again: no setpoint may rest on old state
                self._end("autopilot restarted mid-flight")
                self._ticks_q.put_nowait(-1)  # wake a lockstep loop waiting for a tick that will never come

    # ---- lifecycle ------------------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Ctrl-C / SIGTERM: finish in a safe hold and landing, never abandon the vehicle."""
        if not self._stop_requested:
            self._stop_requested = True
            self._event("stop", "stop requested: holding and landing")

    def _end(self, reason: str) -> None:
        if self.phase != Phase.DONE:
            self._end_reason = reason
            self.phase = Phase.DONE

    async def run(self) -> FlightOutcome:
        if self.opts.log_path is not None:
            self.runlog = CompanionLog(self.opts.log_path, {"run": {
                "mission": self.mission.name, "controller": self.mission.controller.type,
                "seed": str(self.mission.seed), "lockstep": str(self.opts.lockstep), "url": self.opts.url}})
            if self.mission.source_path is not None:
                self.runlog.attach("mission.yaml", Path(self.mission.source_path).read_bytes(), "application/yaml")
            configs = "\n".join(f"{k}: {cfg!r}" for k, cfg in self.selection.configs.items())
            self.runlog.attach("mpc_config.txt", configs.encode(), "text/plain")
        try:
            async with self.link:
                try:
                    return await self._fly()
                finally:
                    await self._restore_params()
        finally:
            if self.progress is not None:
                self.progress.close()
            if self.runlog is not None:
                self.runlog.close()

    async def _fly(self) -> FlightOutcome:
        info = await self.link.wait_heartbeat(self.opts.connect_timeout_s)
        self.profile = select_profile(info, rates_hz=self.mission.stream_rates_hz or None)
        if self.mission.estimation.source == "auto":
            self._detector = SourceDetector(self.profile)
        else:
            self._event("estimation", f"position source set by the mission: {self.measurement.describe()}")
        # What the vehicle is doing now (a companion restarted mid-flight finds it armed, airborne, in Hold):
        self._armed = self.profile.armed(info)
        self._offboard = self.profile.is_offboard(info)
        self._landing = self.profile.is_landing(info)
        self._custom_mode = info.custom_mode
        self._event("connect", f"connected to {self.profile.name} (system {info.system_id}) at {self.opts.url}")
        self.link.subscribe("*", self._on_message)
        self.link.on_event(self._on_link_event)
        self.readiness = self.profile.readiness()
        # stream rates, ArduPilot's GUID_OPTIONS and GCS failsafe, the hover thrust: every write an event, each
        # recorded in self.config_report as it is made so that the end restores it even if this raises
        await configure_autopilot(self.link, self.profile, companion_sysid=self.opts.source_system,
                                  report=self.config_report, on_write=self._on_param_write)
        for note in self.config_report.notes:
            self._event("params", note, logging.WARNING)
        self._adopt_hover_thrust(self.config_report.hover_thrust)
        if self.opts.lockstep:
            await self.link.param_set("SIM_LKS_PER_US", round(1e6 / self.cfg.rate_hz),
                                      mavlink.MAV_PARAM_TYPE_INT32)
        self.phase = Phase.PREARM
        await self._wait_for_state(wall_timeout_s=self.opts.ready_timeout_s)
        await self._prepare_flight()
        with frozen_heap():
            if self.opts.lockstep:
                self._send_default(0)  # the first setpoint starts the plant's clock (a safe hover if airborne)
                await self._run_lockstep()
            else:
                await self._run_realtime()
        for task in list(self._bg_tasks):
            task.cancel()
        ok = self._end_reason in ("mission complete", "landed and disarmed")
        return FlightOutcome(ok, self._end_reason, self.ticks, self.deadline_misses, dict(self.fallbacks),
                             self.fault_count, self.ekf_resets)

    async def _prepare_flight(self) -> None:
        """The reference from where the vehicle sits, and the recipe's plan: done before the setpoint stream
        starts, because the recipe measures solve times (seconds), in a worker thread so the link stays served."""
        takeoff_enu_m = await self._takeoff_point_enu_m()
        heading_rad = self.ekf.yaw_wrapped_rad  # no mission yaw: hold the heading it has (no turn on take-off)
        self.reference = mission_reference(self.mission, home_enu_m=self.ekf.pos_enu_m.copy(),
                                           takeoff_enu_m=takeoff_enu_m, heading_rad=heading_rad)
        frame = "the autopilot's local frame" if self.mission.frame == "local" else (
            f"the take-off point {np.round(takeoff_enu_m, 3).tolist()} m (local ENU)")
        yaw = self.mission.trajectory.yaw_rad
        self._event("mission", f"mission placed relative to {frame}, yaw " + (
            f"{yaw:.3f} rad (mission)" if yaw is not None else f"{heading_rad:.3f} rad (heading held)"))
        plan = await asyncio.to_thread(self.selection.plan_segments, self.reference.track_start_s,
                                       self.reference.duration_s)
        for seg in plan:
            self._event("recipe", f"{seg.t0_s:6.1f}-{seg.t1_s:6.1f} s: {seg.controller} ({seg.reason})")
            if self.runlog is not None:
                self.runlog.recipe(self._now_s(), seg.details)

    async def _takeoff_point_enu_m(self) -> np.ndarray:
        """The origin of the mission's positions (``frame: takeoff``; docs/missions.md, "Placement").

        On the ground (or armed, not yet airborne): where the vehicle stands. Taking over an airborne vehicle:
        where it took off, the autopilot's HOME_POSITION (PX4 sets it at arming, on the ground; asked for now,
        so that a mission flown by a previous companion keeps its place), else the local frame's origin (the
        ground level the autopilot's frame was started at; ArduPilot reports home at its origin)."""
        if not (self._armed and self._airborne) or self.mission.frame == "local":
            return self.ekf.pos_enu_m.copy()
        from flightcore.frames import ned_to_enu

        info = self.link.autopilot
        waiter = asyncio.ensure_future(self.link.recv_match(
            "HOME_POSITION", lambda m: info is None or m.get_srcSystem() == info.system_id,
            timeout_s=HOME_POSITION_WAIT_S))
        if info is not None:
            with contextlib.suppress(OSError):
                self.link.send_message(self.link.mav.command_long_encode(
                    info.system_id, info.component_id, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                    mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
        home = await waiter
        point = None if home is None else ned_to_enu(np.array([home.x, home.y, home.z], dtype=float))
        if point is None or not np.all(np.isfinite(point)):
            self._event("mission", "no HOME_POSITION from the autopilot: the mission is placed relative to the "
                                   "local frame's origin", logging.WARNING)
            return np.zeros(3)
        return point

    def _not_ready(self) -> list[str]:
        """What the autopilot still lacks before the companion may arm (an armed vehicle: only a state)."""
        have_pos = self.ekf.initialized or self._latest_pos is not None
        have_att = self.ekf.initialized or self._latest_att is not None
        if self._armed:
            return self.readiness.missing(have_pos, have_att)[: int(not have_pos) + int(not have_att)]
        missing = self.readiness.missing(have_pos, have_att, prearm=not self.profile.mode_before_arming)
        if have_pos and have_att and not self.ekf.initialized:
            missing.append("EKF not initialised")
        return missing

    async def _wait_for_state(self, wall_timeout_s: float) -> None:
        """Wait (wall clock, ``--ready-timeout``) until the EKF runs and the autopilot reports itself ready:
        position and attitude, its EKF's flags (ArduPilot), SYS_STATUS's pre-arm bit. A progress line every
        READY_PROGRESS_S says what is missing; each change of it, and the autopilot's STATUSTEXT, is an event.
        The same deadline bounds the arming retries (``_prearm_commands``)."""
        t0 = time.monotonic()
        self._ready_deadline_mono = t0 + wall_timeout_s
        last: list[str] | None = None
        next_line = t0 + READY_PROGRESS_S
        while True:
            self._note_ground()
            missing = self._not_ready()
            if not missing:
                break
            now = time.monotonic()
            if now > self._ready_deadline_mono:
                why = "; ".join(missing)
                what = ": cannot initialise the EKF" if not self.ekf.initialized else ""
                raise TimeoutError(f"the autopilot was not ready within {wall_timeout_s:g} s ({why}){what}")
            if missing != last:
                last = missing
                self._event("ready", f"waiting for the autopilot: {'; '.join(missing)}")
            if now >= next_line:
                next_line += READY_PROGRESS_S
                if self.opts.progress:
                    print(f"companion: waiting for {self.profile.name} ({now - t0:3.0f} s of {wall_timeout_s:g} s): "
                          f"{'; '.join(missing)}", file=sys.stderr, flush=True)
            await asyncio.sleep(0.05)
        if last is not None:
            self._event("ready", f"{self.profile.name} ready after {time.monotonic() - t0:.1f} s")

    def _adopt_hover_thrust(self, hover_thrust: float | None) -> None:
        """Calibrate the linear thrust map (``thrust_n = u m g / hover``) with the autopilot's hover thrust.

        The autopilot's value (PX4's MPC_THR_HOVER, ArduCopter's MOT_THST_HOVER, both learnt in flight by
        default) is what holds this vehicle up, battery, payload and motors included; the model's is what held
        the identified one. With the model's, a safe hover on ArduCopter (0.39) commanded 0.515 and climbed to
        6-8.5 m. The newtons stay the model's (mass, drag): an error there is the disturbance estimate's."""
        name = self.profile.hover_thrust_param
        model_hover = self.model.hover_thrust
        if hover_thrust is None:
            self._event("model", f"no {name} from the autopilot: the thrust map is the vehicle model's "
                                 f"(hover {model_hover:.3f})", logging.WARNING)
            return
        off = hover_thrust_disagreement(hover_thrust, model_hover)
        warn = off > HOVER_THRUST_WARN_FRACTION
        check = ": more than 10 %, check the model (mass, motors)" if warn else ""
        self._event("model", f"{name} = {hover_thrust:.3f}, the vehicle model's hover_thrust {model_hover:.3f} "
                             f"({100 * off:.0f} % apart{check}): thrust map and safe hover from the autopilot's",
                    logging.WARNING if warn else logging.INFO)
        if hover_thrust == model_hover:
            return
        self.model = self.model.with_hover_thrust(hover_thrust)
        self.selection = ControllerSelection(self.mission, self.model, self.opts.lockstep)
        self.safe = SafeHover(self.model, self.cfg.limits(self.model))
        self.ekf.model = self.model  # newtons in, newtons out: its dynamics do not change, the log's model does

    def _on_param_write(self, write: ParamWrite) -> None:
        self._event("params", f"parameter written: {write.describe()}; restored when the companion ends",
                    logging.WARNING)

    async def _restore_params(self) -> None:
        """Put back every parameter the companion wrote (normal end, fault end, Ctrl-C, a refusal), unless the
        vehicle is still armed: then it flies on them (GUIDED's thrust semantics, the GCS failsafe that lands it
        once the companion's heartbeat stops), and they stay, said in the log."""
        writes = self.config_report.writes
        if not writes or not self.link.is_open:
            return
        names = ", ".join(w.describe() for w in writes)
        if self._armed or self._link_lost:
            why = "the vehicle is still armed and flies on them" if self._armed else "the link is lost"
            self._event("params", f"parameters not restored ({why}): {names}", logging.WARNING)
            return

        def restored(write: ParamWrite, echoed: float | None) -> None:
            if echoed is not None and math.isclose(echoed, write.old_value, abs_tol=1e-6):
                self._event("params", f"parameter restored: {write.name} = {write.old_value:g}")
            else:
                self._event("params", f"parameter NOT restored: {write.name} (wanted {write.old_value:g}, "
                                      f"autopilot says {echoed})", logging.ERROR)

        try:
            await asyncio.wait_for(restore_params(self.link, self.profile, self.config_report, restored),
                                   PARAM_RESTORE_TIMEOUT_S)
        except (TimeoutError, OSError) as exc:
            self._event("params", f"parameters not restored ({type(exc).__name__}): {names}", logging.ERROR)

    async def _run_lockstep(self) -> None:
        while self.phase != Phase.DONE:
            try:
                stamp_ms = await self._next_tick_marker()
                if self.phase == Phase.DONE:
                    return
            except TimeoutError:
                self._event("link", "no lockstep tick from the autopilot", logging.ERROR)
                self._end("autopilot stopped ticking")
                return
            while not self._ticks_q.empty():  # markers that queued up meanwhile: only the newest is waited on
                stamp_ms = max(stamp_ms, self._ticks_q.get_nowait())
            if stamp_ms <= self._last_tick_ms:
                continue
            self._last_tick_ms = stamp_ms
            self._latest_stamp_ms = max(self._latest_stamp_ms, stamp_ms)
            await self._tick(stamp_ms * 1e-3, stamp_ms, late_s=0.0)

    async def _next_tick_marker(self) -> int:
        """The next lockstep marker; TimeoutError after LOCKSTEP_TICK_TIMEOUT_S of wall time, or sooner
        (LOCKSTEP_DEAD_AFTER_S) when the link is lost too: no heartbeat either, the plant and its clock are gone.
        (A link fault drops heartbeats but not markers: those keep coming.)"""
        waited_s = 0.0
        while True:
            try:
                return await asyncio.wait_for(self._ticks_q.get(), LOCKSTEP_TICK_POLL_S)
            except TimeoutError:
                waited_s += LOCKSTEP_TICK_POLL_S
                if waited_s >= LOCKSTEP_TICK_TIMEOUT_S or (self._link_lost and waited_s >= LOCKSTEP_DEAD_AFTER_S):
                    raise

    async def _run_realtime(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        next_tick = time.monotonic()
        while self.phase != Phase.DONE:
            now = time.monotonic()
            if now < next_tick:
                await asyncio.sleep(next_tick - now)
            else:  # behind schedule: still let the reader drain what arrived, or late ticks starve the EKF
                await asyncio.sleep(0)
            late = time.monotonic() - next_tick
            next_tick += period
            if late > period:  # a whole period lost: count it, then catch up without bursting
                next_tick = time.monotonic() + period
            self._sync_clock()
            t_s = self._now_s()
            await self._tick(t_s, int(t_s * 1e3), late_s=late)

    # ---- the tick -------------------------------------------------------------------------------------
    async def _tick(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        """One control instant. In lockstep it always ends with one setpoint answering the tick marker."""
        self.ticks += 1
        self._answered = False
        if self.opts.lockstep:
            self.link.beat_at(t_s)
        try:
            await self._tick_body(t_s, stamp_ms, late_s)
        finally:
            if self.opts.lockstep and not self._answered:
                self._send_default(stamp_ms)

    async def _tick_body(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        if self.phase == Phase.FLY:
            await self._fly_step(t_s, stamp_ms, late_s)
            return
        if self._link_lost:
            # Nothing we send would arrive. Wait a while for the link to come back, but a stop request, or a
            # link gone for good, ends the companion (the autopilot's failsafe has the vehicle).
            if self._stop_requested or time.monotonic() - self._link_lost_mono > LINK_GIVE_UP_S:
                self._end("link lost: the autopilot's failsafe has the vehicle")
            return
        if self.phase == Phase.PREARM:
            await self._prearm_step(t_s, stamp_ms)
            return
        if self.phase == Phase.LAND:
            if self._taken_over:
                # Not a setpoint: a stream would keep the autopilot's offboard signal alive and cancel the
                # failsafe's landing. In lockstep the tick is answered all the same (SYSTEM_TIME echo).
                if self.opts.lockstep:
                    self._answer_tick(stamp_ms)
            else:
                self._send_default(stamp_ms)  # keeps a lockstep plant ticking; ignored outside Offboard
            if not self._armed:
                self._event("land", "landed and disarmed")
                if self._stop_requested:
                    self._end("stopped: landed and disarmed")
                elif self._fault_landing:
                    self._end(f"fault ({self._fault_reason}): landed and disarmed, mission abandoned")
                elif self._taken_over:
                    self._end("autopilot took over: landed and disarmed")
                else:
                    self._end("landed and disarmed")
            elif t_s - self._t_land_s > LANDING_TIMEOUT_S:
                self._end("autopilot took over" if self._taken_over else "landing did not finish in time")

    async def _fly_step(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        if self._fault is not FaultState.NONE:
            await self._fault_step(t_s, stamp_ms)
            return
        if self._stop_requested:
            await self._hold_and_land(t_s, "stop requested")
            return
        verdict = self._state_verdict(t_s)
        if not verdict.ok:
            self._enter_fault(t_s, verdict.reason)
            await self._fault_step(t_s, stamp_ms)
            return
        if not self._offboard or not self._armed:
            # A pilot or a failsafe has the vehicle: stop flying, but watch it down (and keep a lockstep clock
            # ticking) rather than leave while it is in the air; never take it back.
            self._event("mode", "the autopilot left Offboard: the companion stops flying", logging.WARNING)
            self._taken_over = True
            self.phase, self._t_land_s = Phase.LAND, t_s
            if self.opts.lockstep:
                self._answer_tick(stamp_ms)
            return
        if t_s - self.t_fly0_s > self.reference.duration_s:
            if self.mission.land:
                self._event("land", "mission complete: landing")
                await self._command(self.profile.land_command())
                self.phase = Phase.LAND
                self._t_land_s = t_s
            else:
                self._end("mission complete")
            self._send_last(stamp_ms)
            return
        wanted = self.selection.wanted_at(t_s - self.t_fly0_s)
        if wanted != self.selection.active:
            await self._switch_to(wanted)
        self._control_step(t_s, stamp_ms, late_s)

    async def _hold_and_land(self, t_s: float, why: str) -> None:
        """Hold, then Land (commands first, so in lockstep they act at this instant); the LAND phase follows."""
        await self._command(self.profile.hold_mode_command())
        result = await self._command(self.profile.land_command())
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self._offboard = False
        self._event("land", f"{why}: landing")
        self.phase = Phase.LAND
        self._t_land_s = t_s

    # ---- faults ---------------------------------------------------------------------------------------
    def _state_verdict(self, t_s: float) -> HealthVerdict:
        """Can a setpoint be based on the estimate now? (link, measurement age, EKF running)"""
        if self._link_lost:
            return HealthVerdict(False, "link lost")
        if not self.ekf.initialized:
            return HealthVerdict(False, "EKF not running")
        divergences = self._divergences.count(t_s)
        if divergences >= MAX_DIVERGENCES_PER_WINDOW:
            # Resets that do not hold: a measurement the filter keeps trusting is wrong (a stuck sensor), and
            # every restart inherits it. Not a state to fly a mission on.
            return HealthVerdict(False, f"EKF diverged {divergences} times within "
                                        f"{DIVERGENCE_WINDOW_S:g} s")
        return self.freshness.verdict(t_s)

    def _enter_fault(self, t_s: float, reason: str) -> None:
        self.fault_count += 1
        self._fault_reason = reason
        self._fault_t0_s = t_s
        self._tau_paused_s = t_s - self.t_fly0_s
        self._ekf_trusted = False
        self._t_healthy_since_s = None
        self._hold_taken = False
        if self._link_lost and not self.opts.lockstep:
            # Nothing we send arrives: the autopilot's offboard-loss failsafe is already flying it.
            self._fault = FaultState.HANDED_OVER
            self._t_handover_s = t_s
            self._event("fault", f"fault: {reason}: the autopilot's failsafe has the vehicle; mission paused at "
                                 f"{self._tau_paused_s:.2f} s", logging.ERROR)
            return
        self._fault = FaultState.SAFE_HOLD
        yaw, thrust_n, _ = self.safe.command()
        self._event("fault", f"fault: {reason}: EKF not trusted; safe hover (level, yaw {yaw[2]:.2f} rad, "
                             f"{thrust_n:.2f} N) for {self.mission.faults.hold_s:g} s; mission paused at "
                             f"{self._tau_paused_s:.2f} s", logging.ERROR)

    def _command_in_background(self, spec: CommandSpec) -> asyncio.Task[int]:
        """A command whose answer must not hold up the ticks (in lockstep, the plant waits on our setpoint)."""
        task = asyncio.create_task(self._command(spec))
        self._bg_tasks.add(task)
        task.add_done_callback(self._bg_tasks.discard)
        return task

    async def _fault_step(self, t_s: float, stamp_ms: int) -> None:
        faults = self.mission.faults
        if self._stop_requested:
            await self._hold_and_land(t_s, f"stop requested during a fault ({self._fault_reason})")
            return
        if self._link_lost and not self.opts.lockstep:
            if time.monotonic() - self._link_lost_mono > LINK_GIVE_UP_S:
                self._end("link lost: the autopilot's failsafe has the vehicle")
            return  # nothing arrives; sending on would only keep a half-broken link's offboard alive
        if not self._armed:
            self._end(f"fault ({self._fault_reason}): the autopilot landed and disarmed the vehicle")
            return
        if self._fault is FaultState.SAFE_HOLD:
            self._send_safe(stamp_ms)
            if t_s - self._fault_t0_s >= faults.hold_s:
                self._fault = FaultState.HANDED_OVER
                self._t_handover_s = t_s
                self._event("fault", f"handing over to the autopilot: Hold ({self._fault_reason})", logging.ERROR)
                await self._ask_hold(t_s)
            return
        healthy = self._recovery_check(t_s)
        if self._fault is FaultState.HANDED_OVER:
            await self._handed_over_step(t_s, stamp_ms, healthy)
            return
        # REENGAGE: the stream runs; then Offboard; when it is granted the mission goes on
        self._send_safe(stamp_ms)
        if not healthy.ok:
            self._fault, self._offboard_task = FaultState.HANDED_OVER, None
            self._event("fault", f"re-engagement abandoned: {healthy.reason}", logging.WARNING)
            return
        if self._offboard_task is None and t_s - self._t_reengage_s >= RESUME_STREAM_S:
            self._offboard_task = self._command_in_background(self.profile.offboard_mode_command())
            await asyncio.sleep(0)  # the command leaves before this tick's setpoint
        elif self._offboard_task is not None and self._offboard_task.done():
            result = self._offboard_task.result()
            self._offboard_task = None
            if result == mavlink.MAV_RESULT_ACCEPTED:
                self._resume(t_s)
            else:
                self._t_reengage_s = t_s  # stream on and ask again

    async def _ask_hold(self, t_s: float) -> None:
        self._t_last_hold_cmd_s = t_s
        if self._hold_task is not None and not self._hold_task.done():
            return  # still retrying the last one
        task = self._hold_task = self._command_in_background(self.profile.hold_mode_command())

        def taken(done: asyncio.Task[int]) -> None:
            if not done.cancelled() and done.result() == mavlink.MAV_RESULT_ACCEPTED:
                self._hold_taken = True
                self._offboard = False

        task.add_done_callback(taken)
        await asyncio.sleep(0)  # the command leaves before this tick's setpoint

    async def _handed_over_step(self, t_s: float, stamp_ms: int, healthy: HealthVerdict) -> None:
        faults = self.mission.faults
        if self._offboard and not self._hold_taken:
            # Hold did not take (yet). Real time: stop streaming, PX4's offboard-loss failsafe holds within
            # COM_OF_LOSS_T. Lockstep: every tick must be answered; answer with the safe hover and ask again.
            if self.opts.lockstep:
                self._send_safe(stamp_ms)
            if t_s - self._t_last_hold_cmd_s >= COMMAND_RETRY_S:
                await self._ask_hold(t_s)
            return
        self._send_safe(stamp_ms)  # ignored in Hold; keeps the stream alive for a re-engagement
        if self._landing:
            alt = float(self._latest_pos.pos_enu_m[2]) if self._latest_pos is not None else 0.0
            if not faults.resume or takeover_refusal(True, alt, True):
                self._event("fault", "the autopilot is landing: the companion follows the landing")
                self._fault_landing = True
                self.phase, self._t_land_s = Phase.LAND, t_s
                return
        if faults.resume and self._resumes.count(t_s) >= MAX_RESUMES_PER_WINDOW:
            if not self._resume_budget_logged:
                self._resume_budget_logged = True
                self._event("fault", f"{MAX_RESUMES_PER_WINDOW} resumes within {RESUME_WINDOW_S:g} s: the faults "
                                     "keep coming back, no more resumes", logging.ERROR)
        elif faults.resume:
            since = self._t_healthy_since_s
            if healthy.ok and since is not None and t_s - since >= RECOVER_CONFIRM_S:
                self._fault = FaultState.REENGAGE
                self._t_reengage_s = t_s
                self._event("fault", f"fault cleared for {RECOVER_CONFIRM_S:g} s: re-engaging Offboard")
            return
        if t_s - self._t_handover_s >= HOLD_BEFORE_LAND_S:
            if not self.mission.land:
                self._end(f"fault ({self._fault_reason}): the vehicle is left to the autopilot in Hold")
                return
            self._event("fault", f"no resume: landing after {HOLD_BEFORE_LAND_S:g} s of Hold")
            self._command_in_background(self.profile.land_command())
            await asyncio.sleep(0)
            self._fault_landing = True
            self.phase, self._t_land_s = Phase.LAND, t_s

    def _recovery_check(self, t_s: float) -> HealthVerdict:
        """Fresh measurements and a link: restart the EKF on them once, then it must stay healthy."""
        verdict = self._state_verdict(t_s) if not self._link_lost else HealthVerdict(False, "link lost")
        if verdict.ok and not self._ekf_trusted and self._reset_ekf(f"fault cleared ({self._fault_reason})"):
            self._ekf_trusted = True
            self._t_healthy_since_s = t_s
        if verdict.ok and self._ekf_trusted:
            verdict = self.innovations.verdict()
        if not verdict.ok:
            self._t_healthy_since_s = None
            self._ekf_trusted = False
        elif self._t_healthy_since_s is None:
            self._t_healthy_since_s = t_s
        return verdict

    def _resume(self, t_s: float) -> None:
        self._resumes.note(t_s)
        self._offboard = True
        self._fault = FaultState.NONE
        self.t_fly0_s = t_s - self._tau_paused_s  # the mission clock continues from the fault
        self.selection.chain.reset()  # no plan from before the fault is replayed
        self._event("fault", f"Offboard again: mission resumed at {self._tau_paused_s:.2f} s after "
                             f"{t_s - self._fault_t0_s:.2f} s ({self._fault_reason})", logging.WARNING)

    async def _prearm_step(self, t_s: float, stamp_ms: int) -> None:
        """Commands go out before this tick's setpoint, so in lockstep they act at this very instant."""
        try:
            await self._prearm_commands(t_s, stamp_ms)
        finally:
            if not self._answered:  # an airborne takeover flew this tick already
                self._send_default(stamp_ms)

    async def _prearm_commands(self, t_s: float, stamp_ms: int) -> None:
        """The profile's sequence: PX4 streams, arms, switches to OFFBOARD; ArduCopter switches to GUIDED, then
        arms (asked again while its pre-arm checks settle, until the readiness deadline). The take-off starts
        once the motors give thrust (the profile's arming delay + spool-up), so its reference is not run
        away from a vehicle still sitting on the ground."""
        if self._t_stream_start_s is None:
            self._t_stream_start_s = t_s
        if self._stop_requested:
            if self._t_armed_s is not None and not self._airborne:
                await self._command(self.profile.arm_command(False))  # we armed it, it never left the ground
            self._end("stopped before take-off")
            return
        if self.profile.stream_before_control and t_s - self._t_stream_start_s < STREAM_BEFORE_OFFBOARD_S:
            return
        if self._t_armed_s is not None and self._offboard:  # armed by us: waiting for the motors
            if t_s >= self._t_motors_ready_s:
                await self._begin_flight(t_s, stamp_ms)
            return
        verdict = self._state_verdict(t_s)
        if not verdict.ok:  # never arm, take off or take over on a state that is not fresh
            if not self._prearm_wait_logged:
                self._prearm_wait_logged = True
                self._event("prearm", f"waiting for a fresh state before arming or taking over: {verdict.reason}",
                            logging.WARNING)
            if t_s - self._t_stream_start_s > STREAM_BEFORE_OFFBOARD_S + PREARM_STATE_WAIT_S:
                self._end(f"no fresh state: {verdict.reason}")
            return
        alt_m = float(self.ekf.pos_enu_m[2]) if self.ekf.initialized else 0.0
        refusal = takeover_refusal(self._armed, alt_m, self._landing)
        if refusal:
            self._event("takeover", refusal, logging.WARNING)
            self._end("not taking over a landing")
            return
        if self._armed and self._airborne and self._t_armed_s is None:
            where = np.round(self.ekf.pos_enu_m, 2).tolist()
            self._event("takeover", f"the vehicle is armed and airborne at {where} m "
                                    f"({self.profile.mode_name(self.link.autopilot)}): taking over without arming or "
                                    "taking off, the mission starts from here")
        if not self._armed:
            self._note_ground()
            if self.profile.mode_before_arming and not self._offboard:
                spec = self.profile.offboard_mode_command()
                result = await self._command(spec)
                if result != mavlink.MAV_RESULT_ACCEPTED:
                    self._end(f"offboard refused (MAV_RESULT {result}): {spec.description} before arming")
                    return
                self._offboard = True
            if not self.readiness.prearm_ok and time.monotonic() < self._ready_deadline_mono:
                if not self._prearm_bit_logged:  # in the mode it arms in, its pre-arm checks are what is left
                    self._prearm_bit_logged = True
                    why = f": {self.readiness.last_prearm_text}" if self.readiness.last_prearm_text else ""
                    self._event("prearm", f"waiting for the autopilot's pre-arm checks{why}", logging.WARNING)
                return
            if t_s < self._t_next_arm_s:
                return
            result = await self._command(self.profile.arm_command(True))
            if result != mavlink.MAV_RESULT_ACCEPTED:
                why = f": {self.readiness.last_prearm_text}" if self.readiness.last_prearm_text else ""
                settling = result in (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_DENIED,
                                      mavlink.MAV_RESULT_FAILED)
                if settling and time.monotonic() < self._ready_deadline_mono:
                    self._t_next_arm_s = t_s + ARM_RETRY_S
                    self._event("prearm", f"arming refused (MAV_RESULT {result}{why}): asking again in "
                                          f"{ARM_RETRY_S:g} s", logging.WARNING)
                    return
                self._end(f"arming refused (MAV_RESULT {result}{why})")
                return
            self._armed = True
            self._t_armed_s = t_s
            self._t_motors_ready_s = t_s + self.profile.motor_start_delay_s
            if self.profile.motor_start_delay_s > 0.0:
                self._event("arm", f"armed: the motors give thrust in {self.profile.motor_start_delay_s:.1f} s "
                                   "(arming delay + spool-up); the take-off starts then")
        if not self._offboard:
            result = await self._command(self.profile.offboard_mode_command())
            if result != mavlink.MAV_RESULT_ACCEPTED:
                self._end(f"offboard refused (MAV_RESULT {result})")
                return
            self._offboard = True
        self._in_control = True
        if t_s < self._t_motors_ready_s:
            return  # idle (level, no thrust) until the motors run: what the vehicle on the ground is doing
        await self._begin_flight(t_s, stamp_ms)

    async def _begin_flight(self, t_s: float, stamp_ms: int) -> None:
        """Armed, in the offboard mode, motors running (or airborne): the mission's clock starts now."""
        self._in_control = True
        assert self.reference is not None
        if self.runlog is not None:
            self.runlog.reference_path(t_s, self.reference)
        self.t_fly0_s = t_s
        await self._switch_to(self.selection.wanted_at(0.0), force=True)
        self.phase = Phase.FLY
        self.progress = MissionProgress(self.reference.duration_s, self.mission.name, self.opts.progress)
        self._event("offboard", f"Offboard: flying '{self.mission.name}' ({self.reference.duration_s:.1f} s)")
        if self._airborne:  # taken over in the air: fly this tick already, a level idle would drop it
            self._control_step(t_s, stamp_ms, 0.0)

    @property
    def cfg(self) -> MpcConfig:
        return self.selection.cfg

    async def _switch_to(self, kind: str, force: bool = False) -> None:
        """Change controller (and, in lockstep, the plant's tick period) before this tick's setpoint goes out."""
        if kind != self.selection.active or force:
            yaw_cmd = float(self._last_cmd[0][2])
            if kind != self.selection.active:
                self.selection.switch(kind, yaw_cmd)
                self._event("controller", f"switched to {kind}")
            else:
                self.selection.chain.reset()
        if self.opts.lockstep:
            await self.link.param_set("SIM_LKS_PER_US", round(1e6 / self.cfg.rate_hz), mavlink.MAV_PARAM_TYPE_INT32)

    async def _command(self, spec: CommandSpec) -> int:
        try:
            result = await self.link.command_long(spec.command, spec.params)
        except (TimeoutError, OSError) as exc:
            self._event("command", f"{spec.description}: no answer ({exc})", logging.ERROR)
            return mavlink.MAV_RESULT_FAILED
        self._event("command", f"{spec.description}: MAV_RESULT {result}")
        return result

    def _control_step(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        assert self.reference is not None
        dt = self.cfg.dt_s
        tau = t_s - self.t_fly0_s
        # The plan is for the instant this command acts on the vehicle: after the solve and, in real time, the
        # uplink's delay. It starts from the estimate carried to that instant through the commands still in
        # flight (the EKF's queued inputs) and tracks the reference of that instant; the filter's own clock
        # stays at its newest measurement, a downlink delay ago (``DisturbanceEKF.predicted``). Never moved on
        # here: measurements still queued in the socket (a starved process, a slow link) would all arrive late
        # and each re-filter the history, starving the loop further. The cost of predicting is bounded by the
        # stale-state bound (no control step past it).
        delay_s = statistics.median(self.solve_times) if (self.solve_times and not self.opts.lockstep) else 0.0
        t_act_s = self._effect_time_s(t_s + delay_s)
        tau_act = t_act_s - self.t_fly0_s
        est = self.ekf.predicted(t_act_s)
        x0, dist = est.x[:9], est.dist_enu_n
        t_window = tau_act + dt * np.arange(self.cfg.horizon_steps + 1)
        ref = self.reference.window(t_window)  # a goal change (way-point step) is not seen before it happens
        window = ReferenceWindow(t_s=t_window, pos_enu_m=ref.pos_enu_m, vel_enu_mps=ref.vel_enu_mps,
                                 acc_enu_mps2=ref.acc_enu_mps2, yaw_rad=ref.yaw_rad)
        out = self.selection.chain.solve(x0, dist, window)
        self.solve_times.append(out.solve_time_s)
        if self._airborne and self.innovations.verdict().ok:
            if float(np.linalg.norm(dist)) < SANE_DIST_FRACTION * self.safe.weight_n:
                self._sane_dist = dist
            self.safe.note_trusted(t_s, out.att_cmd_rad, out.thrust_n)
        if self.selection.note_solve(self.selection.active, out.solve_time_s):
            self._event("controller", f"{self.selection.nmpc_disabled}: the LMPC takes over", logging.WARNING)
        out = self._excite(t_s, tau, out)
        # Missed: the setpoint for this instant left after the next instant was due.
        deadline_miss = max(late_s, 0.0) + out.solve_time_s > dt
        if deadline_miss:
            self.deadline_misses += 1
        if out.fallback_level:
            self.fallbacks[out.fallback_level] = self.fallbacks.get(out.fallback_level, 0) + 1
        self._send(stamp_ms, out.att_cmd_rad, out.thrust_norm, out.thrust_n, t_s)
        if self.runlog is not None:
            self.runlog.reference(t_act_s, tau_act, ref)  # the instant planned for: reference and estimate
            self.runlog.control(t_s, out, deadline_miss, late_s)
            self.runlog.estimate(t_act_s, est)
        if self.progress is not None:
            err_cm = 100.0 * float(np.linalg.norm(est.pos_enu_m - ref.pos_enu_m[0]))
            self.progress.update(tau, f"{ref.phase[0]}  err {err_cm:4.1f} cm  solve {1e3 * out.solve_time_s:.2f} ms")

    def _excite(self, t_s: float, tau_s: float, out: ControlOutput) -> ControlOutput:
        """The identification mission's pulse added to the MPC's setpoint (nothing for any other mission): the
        MPC holds the vehicle between pulses, the pulse itself is the known input ``identify`` fits against."""
        assert self.reference is not None
        if not self._identifying:
            return out
        exc = excitation_at(self.mission.trajectory_obj(), tau_s - self.reference.track_start_s)
        if exc.name is None:
            return out
        thrust_norm = min(max(out.thrust_norm + exc.thrust_frac * self.model.hover_thrust, 0.0), 1.0)
        if self.runlog is not None:
            self.runlog.excitation(t_s, exc)
        return dataclasses.replace(out, att_cmd_rad=np.asarray(out.att_cmd_rad, dtype=float) + exc.att_rad,
                                   thrust_norm=thrust_norm, thrust_n=self.model.thrust_norm_to_n(thrust_norm))

    # ---- setpoints out --------------------------------------------------------------------------------
    def _send(self, stamp_ms: int, att_cmd_rad: np.ndarray, thrust_norm: float, thrust_n: float, t_s: float) -> None:
        """The one way out: bounded (finite, tilt and thrust within limits), never after the autopilot restarted."""
        if self._autopilot_restarted or self.link.autopilot is None:
            return
        yaw_hold = float(self.ekf.att_rad[2]) if self.ekf.initialized else 0.0
        bounded = bound_setpoint(att_cmd_rad, thrust_norm, self.model.limits.max_tilt_rad, yaw_hold,
                                 self.model.hover_thrust)
        if bounded.clipped:
            self.setpoints_bounded += 1
            if t_s - self._t_bounded_logged_s >= 1.0:  # counted always, logged at most once a second
                self._t_bounded_logged_s = t_s
                self._event("setpoint", f"setpoint bounded on the way out ({self.setpoints_bounded} so far): "
                                        f"{bounded.clipped}", logging.ERROR)
            att_cmd_rad, thrust_n = bounded.att_cmd_rad, self.model.thrust_norm_to_n(bounded.thrust_norm)
        q, thrust = attitude_target_from_enu(bounded.att_cmd_rad, bounded.thrust_norm)
        self.link.send_attitude_target(stamp_ms, q, thrust)
        self._answered = True
        self._last_cmd = (np.asarray(att_cmd_rad, dtype=float), float(thrust_n))
        if not self.ekf.initialized:
            return
        if self._airborne and not self._offboard and self._latest_att is not None:
            # The autopilot flies (Hold, Land, before a takeover): our setpoint is ignored, so eq. 1 is driven by
            # what the vehicle does, its measured attitude with the thrust that holds its height, so the
            # disturbance estimate does not absorb the difference.
            att = self._latest_att.att_rad
            tilt_cos = max(math.cos(att[0]) * math.cos(att[1]), 0.5)
            self.ekf.set_input(t_s, att / self.model.gain, self.model.mass_kg * GRAVITY_MPS2 / tilt_cos)
        elif self._airborne or (self._produced_thrust_n(self._effect_time_s(t_s), thrust_n)
                                > self.model.mass_kg * GRAVITY_MPS2 and self._lifting_off()):
            # eq. 1 gets the command when the vehicle does: a delayed uplink delays it (queued in the EKF)
            t_att_s, t_thrust_s = self._effect_times_s(t_s)
            self.ekf.set_input(t_att_s, np.asarray(att_cmd_rad, dtype=float), float(thrust_n), t_thrust_s)
        else:
            # On the ground the ground carries the weight: feed eq. 1 a hover input so the disturbance
            # estimate does not swallow the ground reaction. Also while more than the weight is commanded
            # but not produced (disarmed, ArduCopter's arming delay and spool-up: it ran the disturbance to
            # -9.9 N and reset the EKF) or not yet lifting the vehicle (measured climb, land detector).
            t_att_s, t_thrust_s = self._effect_times_s(t_s)
            self.ekf.set_input(t_att_s, np.array([0.0, 0.0, att_cmd_rad[2]]), self.model.mass_kg * GRAVITY_MPS2,
                               t_thrust_s)

    def _produced_thrust_n(self, t_s: float, thrust_n: float) -> float:
        """The thrust the vehicle gives at ``t_s`` for a command of ``thrust_n``: none while disarmed or
        before its motors run (the profile's arming delay + spool-up after our arming), else the command."""
        if not self._armed or t_s < self._t_motors_ready_s:
            return 0.0
        return float(thrust_n)

    def _send_idle(self, stamp_ms: int) -> None:
        yaw = float(self.ekf.att_rad[2]) if self.ekf.initialized else 0.0
        self._send(stamp_ms, np.array([0.0, 0.0, yaw]), 0.0, 0.0, stamp_ms * 1e-3)

    def _send_safe(self, stamp_ms: int) -> None:
        att, thrust_n, thrust_norm = self.safe.command()
        self._send(stamp_ms, att, thrust_norm, thrust_n, stamp_ms * 1e-3)

    def _send_default(self, stamp_ms: int) -> None:
        """What answers a tick when nothing else did: the safe hover if the vehicle may be flying on it
        (armed and airborne, in or possibly in Offboard), else idle (level, zero thrust).

        Not on an airborne vehicle the companion does not control yet, if the profile says setpoints are obeyed
        outside its offboard mode (ArduCopter's GUIDED: a safe hover streamed while preparing a takeover climbed
        0.99 -> 3.61 m in 1.1 s): nothing then, or in lockstep the tick's SYSTEM_TIME echo."""
        if (self.phase == Phase.PREARM and self._armed and self._airborne and not self._in_control
                and self.profile is not None and not self.profile.stream_before_control):
            if self.opts.lockstep:
                self._answer_tick(stamp_ms)
            return
        if self._armed and (self._airborne or self.phase == Phase.FLY):
            if self.phase == Phase.PREARM and self.ekf.initialized:
                self.safe.yaw_rad = float(self.ekf.att_rad[2])  # taking over: hold the yaw the vehicle has
            self._send_safe(stamp_ms)
        else:
            self._send_idle(stamp_ms)

    def _answer_tick(self, stamp_ms: int) -> None:
        """Release a lockstep instant without a setpoint (docs/architecture.md, "Lockstep")."""
        mav = self.link.mav
        self.link.send_message(mav.system_time_encode(int(time.time() * 1e6), int(stamp_ms)))
        self._answered = True

    def _send_last(self, stamp_ms: int) -> None:
        att, thrust_n = self._last_cmd
        self._send(stamp_ms, att, self.model.thrust_n_to_norm(thrust_n), thrust_n, stamp_ms * 1e-3)


def install_stop_handlers(companion: Companion) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, companion.request_stop)


async def run_companion(mission: Mission, opts: CompanionOptions) -> FlightOutcome:
    companion = Companion(mission, opts)
    install_stop_handlers(companion)
    try:
        return await companion.run()
    except TimeoutError as exc:
        print(f"companion: {exc}", file=sys.stderr)
        return FlightOutcome(False, str(exc))
