"""The companion's flight: connect, stream, arm, Offboard, take off, track, hold, land, disarm.

One asyncio task owns the control tick. In real time it ticks on the wall clock at the controller rate; in
lockstep it ticks on the autopilot's tick markers (SYSTEM_TIME stamped with the control instant) and answers
each with the setpoint stamped with it (docs/architecture.md). Measurements reach the EKF as they arrive.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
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

from companion.control.lmpc import predict_forward
from companion.control.selection import ControllerSelection
from companion.control.types import MpcConfig, ReferenceWindow
from companion.estimation.ekf import DisturbanceEKF, EkfConfig
from companion.flight_log import CompanionLog
from companion.link.autopilot import CommandSpec, configure_autopilot, select_profile
from companion.link.connection import DEFAULT_URL, LinkEvent, LinkEventKind, MavlinkLink
from companion.link.measurements import (
    AttitudeMeasurement,
    MeasurementDecoder,
    PositionMeasurement,
    VelocityMeasurement,
    attitude_target_from_enu,
)
from companion.mission.reference import MissionReference, mission_reference
from companion.mission.schema import Mission
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel, load_vehicle_model
from companion.progress import MissionProgress

log = logging.getLogger("companion")

STREAM_BEFORE_OFFBOARD_S = 1.0  # PX4 wants the setpoint stream running before the switch
LANDING_TIMEOUT_S = 60.0
AIRBORNE_ALT_M = 0.15  # above this the ground no longer holds the vehicle up (EKF input model)
LOCKSTEP_TICK_TIMEOUT_S = 10.0
LINK_GIVE_UP_S = 30.0  # a lost link that has not come back by then ends the companion (the vehicle is the
# autopilot's: its failsafe holds and lands it)
# In flight the disturbance is not constant: quadratic drag in wind changes it with the speed along the path.
# A faster random walk than the estimator's default follows that (Lissajous (2) in 1.2 m/s wind: RMSE 0.8 cm
# with 0.07 N/sqrt(s), 0.4 cm with 0.3) at the price of a noisier estimate (~0.04 N rms in hover).
FLIGHT_EKF = EkfConfig(q_dist_n_per_sqrt_s=0.3)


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


@dataclass
class FlightOutcome:
    ok: bool
    reason: str
    ticks: int = 0
    deadline_misses: int = 0
    fallbacks: dict[int, int] = field(default_factory=dict)


class Companion:
    def __init__(self, mission: Mission, opts: CompanionOptions) -> None:
        self.mission = mission
        self.opts = opts
        self.model: VehicleModel = load_vehicle_model(mission.vehicle_model_path())
        self.selection = ControllerSelection(mission, self.model, opts.lockstep)
        self.ekf = DisturbanceEKF(self.model, FLIGHT_EKF)
        self.decoder = MeasurementDecoder()
        self.link = MavlinkLink(opts.url, opts.source_system, opts.source_component, signing_key=opts.signing_key)
        self.runlog: CompanionLog | None = None
        self.phase = Phase.CONNECT
        self.profile: Any = None
        self.reference: MissionReference | None = None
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
        self._last_tick_ms = -1
        self._armed = False
        self._offboard = False
        self._custom_mode = 0
        self._landed_state = mavlink.MAV_LANDED_STATE_UNDEFINED
        self._stop_requested = False
        self._link_lost = False
        self._link_lost_mono = 0.0
        self._last_cmd = (np.zeros(3), 0.0)  # att_cmd_rad, thrust_n actually sent
        self._t_stream_start_s: float | None = None
        self._t_land_s = 0.0
        self.progress: MissionProgress | None = None
        self._end_reason = ""

    # ---- events and measurements ----------------------------------------------------------------------
    def _event(self, kind: str, message: str, level: int = logging.INFO) -> None:
        log.log(level, "%s", message)
        if self.runlog is not None:
            self.runlog.event(self._now_s(), kind, message, level)

    def _now_s(self) -> float:
        """The autopilot's clock: sim time in lockstep; in real time its last stamp plus the wall since."""
        if self.opts.lockstep or self._latest_stamp_mono == 0.0:
            return self._latest_stamp_ms * 1e-3
        return self._latest_stamp_ms * 1e-3 + (time.monotonic() - self._latest_stamp_mono)

    def _on_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if msg.get_srcComponent() != getattr(self.link.autopilot, "component_id", 1):
            return
        stamp = getattr(msg, "time_boot_ms", None)
        if isinstance(stamp, int) and stamp >= self._latest_stamp_ms:
            self._latest_stamp_ms, self._latest_stamp_mono = stamp, time.monotonic()
        if self.runlog is not None and kind != "BAD_DATA":
            self.runlog.mavlink(self._now_s(), msg)
        if kind == "HEARTBEAT":
            self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.profile is not None:
                offboard = self.profile.is_offboard(msg)
                if msg.custom_mode != self._custom_mode:
                    self._event("mode", f"autopilot mode {self.profile.mode_name(msg)}")
                self._offboard = offboard
            self._custom_mode = msg.custom_mode
            return
        if kind == "EXTENDED_SYS_STATE":
            self._landed_state = msg.landed_state
            return
        if kind == "SYSTEM_TIME" and self.opts.lockstep:
            self._ticks_q.put_nowait(int(msg.time_boot_ms))
            return
        if kind not in ("LOCAL_POSITION_NED", "ATTITUDE"):
            return  # the EKF's measurements (eq. 2): position, velocity, attitude
        try:
            measurements = self.decoder.decode(msg)
        except ValueError as exc:
            self._event("measurement", f"rejected {kind}: {exc}", logging.WARNING)
            return
        for m in measurements:
            self._ingest(m)

    def _ingest(self, m: Any) -> None:
        if isinstance(m, PositionMeasurement):
            self._latest_pos = m
            if not self.ekf.initialized:
                if self._latest_att is None:
                    return
                self.ekf.initialize(m.t_s, m.pos_enu_m, att_rad=self._latest_att.att_rad)
                self._event("ekf", f"EKF initialised at {np.round(m.pos_enu_m, 3).tolist()} m (ENU)")
                return
            self.ekf.update_position(m.t_s, m.pos_enu_m)
        elif isinstance(m, VelocityMeasurement):
            if self.ekf.initialized:
                self.ekf.update_velocity(m.t_s, m.vel_enu_mps)
        elif isinstance(m, AttitudeMeasurement):
            self._latest_att = m
            if self.ekf.initialized:
                self.ekf.update_attitude(m.t_s, m.att_rad)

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
            self.ekf = DisturbanceEKF(self.model, FLIGHT_EKF)
            self.decoder.reset()
            if self.phase in (Phase.FLY, Phase.LAND):
                self._end("autopilot restarted mid-flight")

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
                return await self._fly()
        finally:
            if self.progress is not None:
                self.progress.close()
            if self.runlog is not None:
                self.runlog.close()

    async def _fly(self) -> FlightOutcome:
        info = await self.link.wait_heartbeat(self.opts.connect_timeout_s)
        self.profile = select_profile(info)
        self._event("connect", f"connected to {self.profile.name} (system {info.system_id}) at {self.opts.url}")
        self.link.subscribe("*", self._on_message)
        self.link.on_event(self._on_link_event)
        await configure_autopilot(self.link, self.profile)  # stream rates; ArduPilot's GUID_OPTIONS
        if self.opts.lockstep:
            await self.link.param_set("SIM_LKS_PER_US", round(1e6 / self.cfg.rate_hz),
                                      mavlink.MAV_PARAM_TYPE_INT32)  # fmt: skip
        self.phase = Phase.PREARM
        await self._wait_for_state(wall_timeout_s=10.0)
        await self._prepare_flight()
        if self.opts.lockstep:
            self._send_idle(0)  # the first setpoint starts the plant's clock
            await self._run_lockstep()
        else:
            await self._run_realtime()
        ok = self._end_reason in ("mission complete", "landed and disarmed")
        return FlightOutcome(ok, self._end_reason, self.ticks, self.deadline_misses, dict(self.fallbacks))

    async def _prepare_flight(self) -> None:
        """The reference from where the vehicle sits, and the recipe's plan: done before the setpoint stream
        starts, because the recipe measures solve times (seconds), in a worker thread so the link stays served."""
        self.reference = mission_reference(self.mission, home_enu_m=self.ekf.pos_enu_m.copy())
        plan = await asyncio.to_thread(self.selection.plan_segments, self.reference.track_start_s,
                                       self.reference.duration_s)  # fmt: skip
        for seg in plan:
            self._event("recipe", f"{seg.t0_s:6.1f}-{seg.t1_s:6.1f} s: {seg.controller} ({seg.reason})")
            if self.runlog is not None:
                self.runlog.recipe(self._now_s(), seg.details)

    async def _wait_for_state(self, wall_timeout_s: float) -> None:
        deadline = time.monotonic() + wall_timeout_s
        while not self.ekf.initialized:
            if time.monotonic() > deadline:
                raise TimeoutError("no position and attitude from the autopilot: cannot initialise the EKF")
            await asyncio.sleep(0.01)

    async def _run_lockstep(self) -> None:
        while self.phase != Phase.DONE:
            try:
                stamp_ms = await asyncio.wait_for(self._ticks_q.get(), LOCKSTEP_TICK_TIMEOUT_S)
            except TimeoutError:
                self._event("link", "no lockstep tick from the autopilot", logging.ERROR)
                self._end("autopilot stopped ticking")
                return
            if stamp_ms <= self._last_tick_ms:
                continue
            self._last_tick_ms = stamp_ms
            self._latest_stamp_ms = max(self._latest_stamp_ms, stamp_ms)
            await self._tick(stamp_ms * 1e-3, stamp_ms, late_s=0.0)

    async def _run_realtime(self) -> None:
        period = 1.0 / self.cfg.rate_hz
        next_tick = time.monotonic()
        while self.phase != Phase.DONE:
            now = time.monotonic()
            if now < next_tick:
                await asyncio.sleep(next_tick - now)
            late = time.monotonic() - next_tick
            next_tick += period
            if late > period:  # a whole period lost: count it, then catch up without bursting
                next_tick = time.monotonic() + period
            t_s = self._now_s()
            await self._tick(t_s, int(self._latest_stamp_ms), late_s=late)

    # ---- the tick -------------------------------------------------------------------------------------
    async def _tick(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        self.ticks += 1
        if self._link_lost:
            # The autopilot's failsafe flies now; nothing we send would arrive. Wait a while for the link to
            # come back, but a stop request, or a link gone for good, ends the companion.
            if self._stop_requested or time.monotonic() - self._link_lost_mono > LINK_GIVE_UP_S:
                self._end("link lost: the autopilot's failsafe has the vehicle")
            return
        if self.phase == Phase.PREARM:
            await self._prearm_step(t_s, stamp_ms)
            return
        if self.phase == Phase.FLY:
            if not self._offboard or not self._armed:
                self._event("mode", "the autopilot left Offboard: the companion stops flying", logging.WARNING)
                self._end("autopilot took over")
                self._send_idle(stamp_ms)
                return
            if self._stop_requested:
                await self._command(self.profile.hold_mode_command())
                await self._command(self.profile.land_command())
                self.phase = Phase.LAND
                self._t_land_s = t_s
                self._send_idle(stamp_ms)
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
            return
        if self.phase == Phase.LAND:
            self._send_idle(stamp_ms)  # keeps a lockstep plant ticking; ignored outside Offboard
            if not self._armed:
                self._event("land", "landed and disarmed")
                self._end("landed and disarmed" if not self._stop_requested else "stopped: landed and disarmed")
            elif t_s - self._t_land_s > LANDING_TIMEOUT_S:
                self._end("landing did not finish in time")

    async def _prearm_step(self, t_s: float, stamp_ms: int) -> None:
        """Commands go out before this tick's setpoint, so in lockstep they act at this very instant."""
        try:
            await self._prearm_commands(t_s)
        finally:
            self._send_idle(stamp_ms)

    async def _prearm_commands(self, t_s: float) -> None:
        if self._t_stream_start_s is None:
            self._t_stream_start_s = t_s
        if self._stop_requested:
            self._end("stopped before take-off")
            return
        if t_s - self._t_stream_start_s < STREAM_BEFORE_OFFBOARD_S:
            return
        if not self._armed:
            result = await self._command(self.profile.arm_command(True))
            if result != mavlink.MAV_RESULT_ACCEPTED:
                self._end(f"arming refused (MAV_RESULT {result})")
                return
            self._armed = True
        result = await self._command(self.profile.offboard_mode_command())
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self._end(f"offboard refused (MAV_RESULT {result})")
            return
        self._offboard = True
        assert self.reference is not None
        if self.runlog is not None:
            self.runlog.reference_path(t_s, self.reference)
        self.t_fly0_s = t_s
        await self._switch_to(self.selection.wanted_at(0.0), force=True)
        self.phase = Phase.FLY
        self.progress = MissionProgress(self.reference.duration_s, self.mission.name, self.opts.progress)
        self._event("offboard", f"Offboard: flying '{self.mission.name}' ({self.reference.duration_s:.1f} s)")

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
        self.ekf.predict_to(t_s)
        x0 = np.concatenate([self.ekf.pos_enu_m, self.ekf.vel_enu_mps, self.ekf.att_rad])
        dist = self.ekf.dist_enu_n
        delay_s = statistics.median(self.solve_times) if (self.solve_times and not self.opts.lockstep) else 0.0
        if delay_s > 0.0:
            x0 = predict_forward(self.model, x0, self._last_cmd[0], self._last_cmd[1], dist, delay_s)
        t_window = tau + dt * np.arange(self.cfg.horizon_steps + 1)
        ref = self.reference.sample(t_window)
        window = ReferenceWindow(t_s=t_window, pos_enu_m=ref.pos_enu_m, vel_enu_mps=ref.vel_enu_mps,
                                 acc_enu_mps2=ref.acc_enu_mps2, yaw_rad=ref.yaw_rad)  # fmt: skip
        out = self.selection.chain.solve(x0, dist, window)
        self.solve_times.append(out.solve_time_s)
        if self.selection.note_solve(self.selection.active, out.solve_time_s):
            self._event("controller", f"{self.selection.nmpc_disabled}: the LMPC takes over", logging.WARNING)
        # Missed: the setpoint for this instant left after the next instant was due.
        deadline_miss = max(late_s, 0.0) + out.solve_time_s > dt
        if deadline_miss:
            self.deadline_misses += 1
        if out.fallback_level:
            self.fallbacks[out.fallback_level] = self.fallbacks.get(out.fallback_level, 0) + 1
        self._send(stamp_ms, out.att_cmd_rad, out.thrust_norm, out.thrust_n, t_s)
        if self.runlog is not None:
            self.runlog.reference(t_s, tau, ref)
            self.runlog.control(t_s, out, deadline_miss, late_s)
            self.runlog.estimate(t_s, self.ekf)
        if self.progress is not None:
            err_cm = 100.0 * float(np.linalg.norm(self.ekf.pos_enu_m - ref.pos_enu_m[0]))
            self.progress.update(tau, f"{ref.phase[0]}  err {err_cm:4.1f} cm  solve {1e3 * out.solve_time_s:.2f} ms")

    # ---- setpoints out --------------------------------------------------------------------------------
    def _send(self, stamp_ms: int, att_cmd_rad: np.ndarray, thrust_norm: float, thrust_n: float, t_s: float) -> None:
        q, thrust = attitude_target_from_enu(att_cmd_rad, thrust_norm)
        try:
            self.link.send_attitude_target(stamp_ms, q, thrust)
        except ValueError as exc:  # never a NaN on the wire: send level hover instead, and say so
            self._event("setpoint", f"refused to send {exc}; level hover instead", logging.ERROR)
            yaw = float(self.ekf.att_rad[2]) if self.ekf.initialized else 0.0
            q, thrust = attitude_target_from_enu([0.0, 0.0, yaw], self.model.hover_thrust)
            self.link.send_attitude_target(stamp_ms, q, thrust)
            att_cmd_rad, thrust_n = np.array([0.0, 0.0, yaw]), self.model.thrust_norm_to_n(thrust)
        self._last_cmd = (np.asarray(att_cmd_rad, dtype=float), float(thrust_n))
        airborne = self.ekf.initialized and self.ekf.pos_enu_m[2] > AIRBORNE_ALT_M
        if self.ekf.initialized:
            # On the ground the ground carries the weight: feed eq. 1 a hover input so the disturbance
            # estimate does not swallow the ground reaction.
            if airborne or thrust_n > self.model.mass_kg * GRAVITY_MPS2:
                self.ekf.set_input(t_s, np.asarray(att_cmd_rad, dtype=float), float(thrust_n))
            else:
                self.ekf.set_input(t_s, np.array([0.0, 0.0, att_cmd_rad[2]]), self.model.mass_kg * GRAVITY_MPS2)

    def _send_idle(self, stamp_ms: int) -> None:
        yaw = float(self.ekf.att_rad[2]) if self.ekf.initialized else 0.0
        self._send(stamp_ms, np.array([0.0, 0.0, yaw]), 0.0, 0.0, stamp_ms * 1e-3)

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

