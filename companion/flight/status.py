"""What the autopilot says about the vehicle: armed, mode, landed state, readiness, its clock's stamps, the link.

One object, written only from the autopilot's messages and link events (and by the companion's own arming),
read by every part of the loop; whether the vehicle is airborne or lifting off is judged here too, from the
landed state and the EKF's height above the ground it stood on.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.estimation.clock import PlantClock
from companion.flight.context import Flight
from companion.flight.estimate import StateEstimate
from companion.link.autopilot import HeartbeatLike, Readiness
from companion.link.connection import LinkEvent, LinkEventKind

AIRBORNE_ALT_M = 0.15  # above this the ground no longer holds the vehicle up (EKF input model)
# The input model on the ground: a vehicle held by the ground rises only once its thrust exceeds the weight;
# until the measured climb rate passes this (or the autopilot's land detector says in air) the EKF's input is
# the ground-held one (level, the weight), whatever was commanded.
LIFTOFF_VZ_MPS = 0.1
# A landing is not taken over below this height: at PX4's 0.7 m/s landing speed the vehicle touches down in
# about 2 s, less than the setpoint stream + switch + settling a takeover needs, and the land detector may
# disarm mid-switch; ground effect is strongest there too. Let the landing finish.
LAND_TAKEOVER_MIN_ALT_M = 1.5


def takeover_refusal(armed: bool, alt_m: float, landing: bool) -> str:
    """Why a companion starting now must not take the vehicle over ("" if it may)."""
    if armed and landing and alt_m < LAND_TAKEOVER_MIN_ALT_M:
        return (f"the autopilot is landing at {alt_m:.2f} m (< {LAND_TAKEOVER_MIN_ALT_M} m): "
                "not taking over, the landing finishes")
    return ""


class VehicleStatus:
    def __init__(self, flight: Flight, estimate: StateEstimate) -> None:
        self.flight = flight
        self.estimate = estimate
        self.armed = False
        self.offboard = False  # in the profile's offboard mode (PX4 OFFBOARD, ArduCopter GUIDED)
        self.custom_mode = 0
        self.landing = False  # the autopilot is in its Land mode
        self.landed_state = mavlink.MAV_LANDED_STATE_UNDEFINED  # EXTENDED_SYS_STATE: the land detector
        self.readiness = Readiness()  # the profile's, from connect on
        self.latest_stamp_ms = 0  # the newest time_boot_ms, and the companion's monotonic clock when it came
        self.latest_stamp_mono = 0.0
        self.clock = PlantClock()  # the autopilot's clock in real time (TIMESYNC, stamps)
        self.link_lost = False
        self.link_lost_mono = 0.0
        self.autopilot_restarted = False  # TIME_RESET mid-flight: nothing goes out again
        self.t_armed_s: float | None = None  # when we armed it (None: not by us, or not yet)
        self.t_motors_ready_s = -math.inf  # from then on the motors give the commanded thrust
        self.ground_z_m: float | None = None  # the EKF's height of the ground under the disarmed vehicle

    def adopt(self, heartbeat: HeartbeatLike) -> None:
        """What the vehicle is doing at connect (a companion restarted mid-flight finds it armed, in Hold)."""
        profile = self.flight.profile
        self.armed = profile.armed(heartbeat)
        self.offboard = profile.is_offboard(heartbeat)
        self.landing = profile.is_landing(heartbeat)
        self.custom_mode = heartbeat.custom_mode

    def on_stamp(self, kind: str, msg: Any) -> None:
        """Every message's ``time_boot_ms`` and the TIMESYNC answers: the autopilot's clock."""
        stamp = getattr(msg, "time_boot_ms", None)
        if isinstance(stamp, int) and stamp >= self.latest_stamp_ms:
            self.latest_stamp_ms, self.latest_stamp_mono = stamp, time.monotonic()
            self.clock.on_stamp(stamp * 1e-3, self.latest_stamp_mono)
        if kind == "TIMESYNC" and msg.tc1 != 0:  # an answer to our request (tc1 == 0: the autopilot asks)
            self.clock.on_answer(int(msg.tc1), int(msg.ts1), time.monotonic())

    def on_message(self, kind: str, msg: Any) -> bool:
        """HEARTBEAT, EXTENDED_SYS_STATE and the readiness reports; True if ``msg`` was one of them."""
        profile = self.flight.profile
        if kind == "HEARTBEAT":
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if profile is not None:
                offboard = profile.is_offboard(msg)
                if msg.custom_mode != self.custom_mode:
                    self.flight.event("mode", f"autopilot mode {profile.mode_name(msg)}")
                self.offboard = offboard
                self.landing = profile.is_landing(msg)
            self.custom_mode = msg.custom_mode
            return True
        if kind == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
            return True
        if kind in ("SYS_STATUS", "EKF_STATUS_REPORT", "STATUSTEXT"):
            text = self.readiness.on_message(msg)
            if text:  # the autopilot's own words (pre-arm reasons, failsafes, mode changes): all in the log
                severity = int(getattr(msg, "severity", mavlink.MAV_SEVERITY_INFO))
                self.flight.event("autopilot", f"{profile.name if profile else 'autopilot'}: {text}",
                                  logging.WARNING if severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO)
            return True
        return False

    def on_link_event(self, ev: LinkEvent) -> None:
        if ev.kind == LinkEventKind.LINK_LOST:
            self.link_lost = True
            self.link_lost_mono = time.monotonic()
            self.flight.event("link", f"link lost ({ev.detail}): the autopilot's failsafe takes over", logging.ERROR)
        elif ev.kind == LinkEventKind.LINK_REGAINED:
            self.link_lost = False
            self.flight.event("link", "link regained")

    def reset_stamps(self) -> None:
        """The autopilot restarted: its clock starts again from 0."""
        self.latest_stamp_ms, self.latest_stamp_mono = 0, 0.0
        self.clock.reset()

    @property
    def airborne(self) -> bool:
        """Above the ground the disarmed vehicle stood on (PX4's local z at rest is not 0: -0.39 .. +0.39 m
        between runs), or, with no such ground seen (an airborne takeover), above the local frame's 0."""
        ekf = self.estimate.ekf
        ground_z_m = self.ground_z_m if self.ground_z_m is not None else 0.0
        return ekf.initialized and float(ekf.pos_enu_m[2]) - ground_z_m > AIRBORNE_ALT_M

    def note_ground(self) -> None:
        """Disarmed and not in the air: where the EKF is now is the ground (the input model's reference)."""
        ekf = self.estimate.ekf
        if ekf.initialized and not self.armed and self.landed_state != mavlink.MAV_LANDED_STATE_IN_AIR:
            self.ground_z_m = float(ekf.pos_enu_m[2])

    def lifting_off(self) -> bool:
        """The vehicle measurably leaves the ground: climbing, or the autopilot's land detector says in air."""
        if self.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF):
            return True
        vel = self.estimate.latest_vel
        vz_mps = float(vel.vel_enu_mps[2]) if vel is not None else math.nan
        return math.isfinite(vz_mps) and vz_mps > LIFTOFF_VZ_MPS
