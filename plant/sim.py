"""The plant's world loop: physics, sensors, the 100 Hz autopilot and the MAVLink endpoint on one clock.

Time is integer microseconds of the plant clock. In real time the clock follows the wall; in lockstep it is the
master and waits at every control instant for the companion's setpoint (docs/architecture.md, "Lockstep").
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from flightcore.heap import frozen_heap
from plant.autopilot.ardupilot import ArduCopterSetup
from plant.autopilot.commander import PreflightStatus
from plant.autopilot.flight_stack import FlightStack
from plant.autopilot.params import ParamTable
from plant.config import PlantConfig
from plant.dynamics.multirotor import Multirotor, VehicleState
from plant.dynamics.wind import WindModel
from plant.faults.injector import SKIP, FaultInjector
from plant.faults.sensors import HEALTH_BITS
from plant.flight_log import PlantLog
from plant.link import telemetry
from plant.link.mavlink_endpoint import MavlinkEndpoint
from plant.link.telemetry import HomeLocation, TelemetrySnapshot
from plant.pacing import ClockPacer
from plant.preflight import build_airframe
from plant.sensors.sensors import SENSOR_NAMES, SensorSuite

log = logging.getLogger(__name__)

AUTOPILOT_PERIOD_US = 10_000  # the 100 Hz attitude loop
TRUTH_LOG_PERIOD_US = 10_000
WALL_HEARTBEAT_S = 1.0
FROZEN_PUBLISH_S = 0.02
FREE_RUN_YIELD_S = 0.001  # free-running: let the receive path run about once per wall millisecond
PREARM_REQUIRED_SENSORS = ("imu", "attitude")  # a dropout of one of these fails the pre-arm checks in every mode
_SYS_STATUS_ID = mavlink.MAVLINK_MSG_ID_SYS_STATUS
_FUSED_READS = telemetry.READS_POSITION | telemetry.READS_VELOCITY  # what local_position.source: estimator gives


@dataclass
class SimOptions:
    lockstep: bool = False
    lockstep_timeout_s: float = 2.0
    duration_s: float | None = None  # stop after this much plant time (None: until cancelled)
    host: str = "127.0.0.1"
    remote_host: str | None = None
    offboard_port: int = px4.OFFBOARD_PORT
    gcs_port: int = px4.GCS_PORT
    offboard_local_port: int = 14580
    gcs_local_port: int = 18570
    log_path: Path | None = None
    speed_factor: float = 1.0  # real time only: 2.0 runs twice as fast as the wall clock, inf free-runs
    lockstep_period_us: int | None = None  # overrides SIM_LKS_PER_US at start
    signing_key: bytes | None = None  # MAVLink 2 signing on every link (flightcore.signing)
    allowed_sources: tuple[tuple[int, int], ...] = ()  # (system, component) obeyed; empty: anyone, as PX4
    autopilot: str = "px4"  # or "ardupilot": the ArduCopter personality (plant.autopilot.ardupilot, TCP)
    tcp_port: int = 5760  # ardupilot: the TCP server port (ArduPilot SITL's 5760)
    origin_delay_s: float | None = None  # ardupilot: EKF origin this long after the first connection


class PlantSim:
    def __init__(self, cfg: PlantConfig, opts: SimOptions) -> None:
        self.cfg = cfg
        self.opts = opts
        self.airframe = build_airframe(cfg)
        self.copter = None  # the ArduCopter personality's setup (plant.autopilot.ardupilot), None for PX4
        if opts.autopilot == "ardupilot":
            self.copter = ArduCopterSetup(cfg.params, opts.tcp_port, opts.origin_delay_s)
            self.airframe = self.copter.airframe(self.airframe)
        self.params = ParamTable()
        self.params.set("MPC_THR_HOVER", round(self.airframe.hover_thrust_norm, 4))
        for name, value in cfg.params.items():
            if self.copter is None or not self.copter.takes_param(name):
                self.params.set(name, value)
        if opts.lockstep_period_us:
            self.params.set("SIM_LKS_PER_US", opts.lockstep_period_us)
        self.faults = FaultInjector(cfg.faults, n_rotors=len(self.airframe.rotors), seed=cfg.seed,
                                    sensors_cfg=cfg.sensors)
        self.wind = WindModel(cfg.wind, seed=cfg.seed)
        self.vehicle = Multirotor(
            self.airframe, self.faults.wrap_wind(self.wind), pos_ned_m=cfg.initial.pos_ned_m,
            yaw_rad=cfg.initial.yaw_rad,
        )
        self.vehicle.prepare()  # a first-time compile must not stall the running loop
        self.sensors = self.faults.wrap_sensors(SensorSuite(cfg.sensors, seed=cfg.seed))
        self._fused_position = cfg.sensors.local_position.source == "estimator"
        # the plant clock against the wall in real time (None: the wall itself, times --speed)
        self._pacer = ClockPacer.for_run(cfg.clock, cfg.seed, opts.speed_factor)
        if self.copter is None:
            self.stack = FlightStack(self.airframe, self.params, home_alt_amsl_m=cfg.home.alt_amsl_m)
        else:
            self.stack = self.copter.flight_stack(self.airframe, self.params, cfg.home.alt_amsl_m)
        self.snapshot = TelemetrySnapshot(home=HomeLocation(**cfg.home.model_dump()))
        # a sensor disabled in the conditions is one the vehicle does not have: not present in SYS_STATUS, and a
        # required one fails the pre-arm checks for good (as PX4 with no IMU, no attitude or no position source)
        missing = [name for name in SENSOR_NAMES if name not in self.sensors.names]
        self._missing_required = tuple(name for name in PREARM_REQUIRED_SENSORS if name in missing)
        self._has_mocap = "mocap" not in missing
        for name in missing:  # (the barometer, off by default, has no bit of its own here: PX4 SITL reports one)
            self.snapshot.sensors_present &= ~HEALTH_BITS.get(name, 0)
        self.snapshot.unix_epoch_us = int(time.time() * 1e6)
        self.t_us = 0
        self.endpoint = MavlinkEndpoint(
            self,
            _ParamAdapter(self.params) if self.copter is None else self.copter.param_store(self.params),
            host=opts.host,
            remote_host=opts.remote_host,
            offboard_port=opts.offboard_port,
            gcs_port=opts.gcs_port,
            offboard_local_port=opts.offboard_local_port,
            gcs_local_port=opts.gcs_local_port,
            on_message=self._on_message,
            signing_key=opts.signing_key,
            allowed_sources=opts.allowed_sources,
            **({} if self.copter is None else self.copter.endpoint_options()),
        )
        self.faults.attach(self.endpoint)
        if self.copter is not None:
            self.copter.attach(self)
        if opts.lockstep:  # the tick markers replace the periodic SYSTEM_TIME on the offboard link
            self.endpoint.links[0].streams.set_rate(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 0.0, 0)
        self.runlog: PlantLog | None = None
        self._setpoint_event = asyncio.Event()
        self._last_setpoint_ms = -1
        self._first_setpoint = False
        self._lockstep_engaged = opts.lockstep
        self.lockstep_waits = 0
        self.lockstep_timeouts = 0
        self.wall_overruns = 0
        self._next_yield_wall = 0.0
        self._stop = asyncio.Event()
        self._state: VehicleState = self.vehicle.state
        self._state_rev = self.vehicle.revision
        self._snapshot_fresh = 0  # telemetry.READS_* bits of the snapshot refreshed at the current plant time
        self._refresh_snapshot()

    # ---- VehicleServices for the endpoint -------------------------------------------------------------
    def now_us(self) -> int:
        return self.t_us

    def command(self, cmd: int, params: tuple[float, ...], source: tuple[int, int]) -> tuple[int, str]:
        result, text = self.stack.command(cmd, params, self.t_us, self._preflight())
        self._drain_events()
        self._refresh_snapshot()
        return result, text

    def attitude_target(self, msg: Any, source: tuple[int, int]) -> None:
        delay = int(self.params.get("SIM_LKS_DELAY_US")) if self.opts.lockstep else 0
        self.stack.attitude_target(msg, self.t_us, delay)
        self._last_setpoint_ms = max(self._last_setpoint_ms, int(msg.time_boot_ms))
        self._first_setpoint = True
        self._setpoint_event.set()
        if self.runlog is not None:
            self.runlog.setpoint(self.t_us, msg, source)

    def setpoint_rejected(self, link: str, msg: Any, source: tuple[int, int], reason: str) -> None:
        """A SET_ATTITUDE_TARGET the endpoint refused (not for us, a source not allowed, unusable): logged."""
        if self.runlog is not None:
            self.runlog.setpoint_rejected(self.t_us, link, msg, source, reason)

    def command_answered(self, link: str, kind: str, cmd: int, params: tuple[float, ...], source: tuple[int, int],
                         result: int, text: str, confirmation: int, retry: bool) -> None:
        """Every command the endpoint answered (``retry``: a retry answered from its cache, not executed)."""
        if self.runlog is not None:
            self.runlog.command(self.t_us, cmd, params, source, result, text, link=link, kind=kind,
                                confirmation=confirmation, retry=retry)

    def setpoint_withheld(self, stamp_ms: int) -> None:
        """A link fault dropped or delayed a setpoint: the lockstep instant it answers is released all the same
        (the companion did send it), its effect is not (docs/faults.md)."""
        self._last_setpoint_ms = max(self._last_setpoint_ms, int(stamp_ms))
        self._first_setpoint = True
        self._setpoint_event.set()

    def lockstep_answer(self, stamp_ms: int) -> None:
        """SYSTEM_TIME from the companion: the lockstep instant ``stamp_ms`` is answered, with no setpoint."""
        self._last_setpoint_ms = max(self._last_setpoint_ms, int(stamp_ms))
        self._setpoint_event.set()

    def position_target(self, msg: Any, source: tuple[int, int]) -> None:
        self.stack.position_target(msg, self.t_us, 0)
        self._first_setpoint = True
        self._last_setpoint_ms = max(self._last_setpoint_ms, int(msg.time_boot_ms))
        self._setpoint_event.set()

    def _on_message(self, link: str, msg: Any) -> None:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):  # a requested message is built from the whole snapshot
            if self._snapshot_fresh != telemetry.READS_ALL:
                self._refresh_snapshot()
            self._refresh_prearm()  # SYS_STATUS's pre-arm bit with it
        if self.runlog is not None and kind != "SET_ATTITUDE_TARGET":  # /plant/setpoint or /plant/setpoint_rejected
            self.runlog.mavlink_rx(self.t_us, link, msg)

    def gcs_heartbeat(self, source: tuple[int, int]) -> None:
        """A ground station's HEARTBEAT (MAV_TYPE_GCS) on either link: feeds the data-link-loss check."""
        self.stack.commander.gcs_heartbeat(self.t_us * 1e-6)

    def _preflight(self) -> PreflightStatus:
        """What the pre-arm checks see. A sensor in dropout, or one the vehicle does not have, fails them as on PX4:
        the IMU and the attitude estimate always, mocap (the local position) in the modes that fly on a position;
        flow is not required (position comes from mocap)."""
        failed: tuple[str, ...] = self._missing_required
        position_valid = self._has_mocap
        faulty = self.faults.sensors
        if faulty is not None:
            failed += tuple(name for name in PREARM_REQUIRED_SENSORS if faulty.dropped(name))
            position_valid = position_valid and not faulty.dropped("mocap")
        return PreflightStatus(q_frd_ned=self.vehicle.state.q_frd_ned,
                               battery_ok=self.snapshot.battery_remaining_pct > 10, position_valid=position_valid,
                               failed_sensors=failed)

    def _refresh_prearm(self) -> None:
        """SYS_STATUS's PREARM_CHECK health bit: the pre-arm checks' verdict now (always healthy when armed)."""
        c = self.stack.commander
        self.snapshot.prearm_ok = c.armed or not c.prearm_problem(self.t_us * 1e-6, self._preflight())

    # ---- the loop -------------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    async def run(self) -> None:
        await self.endpoint.open()
        if self.copter is not None:  # ArduPilot SITL: the simulation starts at the first TCP connection
            await self.copter.wait_for_client(self)
        if self.opts.log_path is not None:
            self.runlog = PlantLog(self.opts.log_path, {"plant": {
                "airframe": self.cfg.airframe, "seed": str(self.cfg.seed), "lockstep": str(self.opts.lockstep)}})
            self.runlog.config("plant_config.json", self.cfg.model_dump_json(indent=2).encode())
        try:
            with frozen_heap():
                await self._loop()
        finally:
            self.endpoint.close()
            if self.runlog is not None:
                self.runlog.close()

    async def _loop(self) -> None:
        wall0 = time.monotonic()
        sim_at_wall0 = 0
        next_hb_wall = 0.0
        next_hb_sim = 0
        next_autopilot = 0
        next_truth_log = 0
        next_sync = 0
        motor_cmd = np.zeros(len(self.airframe.rotors))
        frozen = self.opts.lockstep
        # Fixed for the run: read once, not per block.
        vehicle, stack, sensors, endpoint, faults = self.vehicle, self.stack, self.sensors, self.endpoint, self.faults
        end_us = math.inf if self.opts.duration_s is None else self.opts.duration_s * 1e6
        free_running = math.isinf(self.opts.speed_factor)
        lockstep = self.opts.lockstep
        stop = self._stop
        prepare = self._snapshot_for
        while not stop.is_set():
            wall = time.monotonic()
            if wall >= next_hb_wall or self.t_us >= next_hb_sim:
                self.endpoint.heartbeat()
                next_hb_wall = wall + WALL_HEARTBEAT_S
                next_hb_sim = self.t_us + 1_000_000
            if frozen:
                # Lockstep before the first setpoint: the clock stays at 0, telemetry flows on the wall clock.
                if self._first_setpoint:
                    frozen = False
                    wall0, sim_at_wall0 = time.monotonic(), self.t_us
                    for link in self.endpoint.links:
                        link.streams.next_due_us.clear()
                    next_sync = self.t_us + self._period_us()
                    continue
                self.endpoint.publish_due(int((wall - wall0) * 1e6))
                await asyncio.sleep(FROZEN_PUBLISH_S)
                continue
            if self.t_us >= end_us:
                break
            # One autopilot tick, then physics up to the next event (autopilot tick or lockstep instant).
            if self.t_us >= next_autopilot:
                # a stuck attitude loop skips every tick, a slow one all but 1 in k: the motor commands hold
                if not faults.enabled or faults.attitude_mode() != SKIP:
                    motor_cmd = stack.update(self.t_us, self._vehicle_state(), vehicle.on_ground,
                                             vehicle.state_floats())
                if stack.events:
                    self._drain_events()
                next_autopilot += AUTOPILOT_PERIOD_US
            t_next = next_autopilot
            if self._lockstep_engaged:
                t_next = min(t_next, next_sync)
            vehicle.step(faults.motors(motor_cmd) if faults.enabled else motor_cmd, (t_next - self.t_us) * 1e-6)
            self.t_us = t_next
            if faults.enabled:
                self._faults_step()
            sensors.update_floats(t_next * 1e-6, vehicle.state_floats(), vehicle.specific_force_floats())
            # The sensor values only the due messages read (the same values: read at the same time); sensor faults
            # count what is read, so under faults everything is read every block, as ever (``prepare`` then finds
            # the snapshot fresh).
            self._refresh_snapshot(telemetry.READS_ALL if faults.enabled else 0)
            endpoint.publish_due(t_next, prepare)
            if t_next >= next_truth_log:
                if self.runlog is not None:
                    self.runlog.truth(t_next, self.vehicle, self.stack)
                next_truth_log += TRUTH_LOG_PERIOD_US
            if lockstep and self.t_us >= next_sync:
                await self._lockstep_wait()
                next_sync = self.t_us + self._period_us()  # after the wait: a new period set meanwhile applies now
            if lockstep and self._lockstep_engaged:
                wall0, sim_at_wall0 = time.monotonic(), self.t_us  # if the peer goes quiet, pace from here
                await asyncio.sleep(0)  # let the receive path run
            elif free_running:  # _pace's first case inline: no coroutine per block
                now = time.monotonic()
                if now >= self._next_yield_wall:
                    self._next_yield_wall = now + FREE_RUN_YIELD_S
                    await asyncio.sleep(0)
            else:
                await self._pace(wall0, sim_at_wall0)

    def _vehicle_state(self) -> VehicleState:
        """The vehicle's state, copied once per change (sensors and the next autopilot tick read the same one;
        neither changes it)."""
        if self._state_rev != self.vehicle.revision:
            self._state, self._state_rev = self.vehicle.state, self.vehicle.revision
        return self._state

    def _period_us(self) -> int:
        return max(1000, int(self.params.get("SIM_LKS_PER_US")))

    async def _lockstep_wait(self) -> None:
        """Tick marker out, then wait for the setpoint that answers it (or fall back to the wall clock)."""
        self.endpoint.send_tick_marker(self.t_us)
        stamp_ms = self.t_us // 1000
        if not self._lockstep_engaged:
            if self._last_setpoint_ms >= 0 and self._setpoint_event.is_set():
                self._lockstep_engaged = True  # setpoints are back: lockstep again
                log.info("lockstep re-engaged at t=%.3f s", self.t_us * 1e-6)
            else:
                return
        self.lockstep_waits += 1
        deadline = time.monotonic() + self.opts.lockstep_timeout_s
        while self._last_setpoint_ms < stamp_ms:
            self._setpoint_event.clear()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.lockstep_timeouts += 1
                self._lockstep_engaged = False
                self._setpoint_event.clear()
                log.warning("lockstep: no setpoint for t=%d ms within %.1f s wall; pacing on the wall clock",
                            stamp_ms, self.opts.lockstep_timeout_s)
                self._event("lockstep", "no setpoint from the companion: plant runs on the wall clock")
                return
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(remaining):  # a timeout scope: no task per wait, as wait_for makes
                    await self._setpoint_event.wait()

    async def _pace(self, wall0: float, sim_at_wall0: int) -> None:
        if math.isinf(self.opts.speed_factor):  # free-running (benchmarks): as fast as the CPU allows
            now = time.monotonic()
            if now >= self._next_yield_wall:  # a yield costs several us, about a physics step: not per block
                self._next_yield_wall = now + FREE_RUN_YIELD_S
                await asyncio.sleep(0)
            return
        pacer = self._pacer
        if pacer is None:
            target = wall0 + (self.t_us - sim_at_wall0) * 1e-6 / self.opts.speed_factor
        else:  # the set clock rate (varying, seeded) and its per-step jitter
            target = wall0 + pacer.wall_between_s(sim_at_wall0, self.t_us)
        delay = target - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        else:
            if delay < -0.2:
                self.wall_overruns += 1
            await asyncio.sleep(0)

    # ---- state out ------------------------------------------------------------------------------------
    def _refresh_snapshot(self, reads: int = telemetry.READS_ALL) -> None:
        """The snapshot at the plant's time: its state fields always, the sensor-sourced ones in ``reads``
        (``telemetry.READS_*`` bits; the rest stay as they were until a message needs them, ``_snapshot_for``)."""
        s = self.snapshot
        s.time_us = self.t_us
        s.armed = self.stack.commander.armed
        s.custom_mode = self.stack.commander.custom_mode
        s.landed_state = self.stack.landed_state
        s.system_status = mavlink.MAV_STATE_ACTIVE if s.armed else mavlink.MAV_STATE_STANDBY
        s.q_sp_frd_ned = self.stack.internals.q_sp_frd_ned
        s.thrust_sp_norm = self.stack.internals.thrust_sp_norm
        self._snapshot_fresh = 0
        if reads:
            self._refresh_sensors(reads)

    def _snapshot_for(self, msg_ids: list[int]) -> None:
        """The sensor-sourced snapshot fields ``msg_ids`` read, unless already read at this plant time (and the
        pre-arm verdict for a SYS_STATUS: computed at its rate, not per block)."""
        if _SYS_STATUS_ID in msg_ids:
            self._refresh_prearm()
        need, reads = 0, telemetry.SENSOR_READS
        for msg_id in msg_ids:
            need |= reads.get(msg_id, telemetry.READS_ALL)
        need &= ~self._snapshot_fresh
        if need:
            self._refresh_sensors(need)

    def _refresh_sensors(self, reads: int) -> None:
        """The sensors' newest available samples into the snapshot, for the ``reads`` bits."""
        s = self.snapshot
        now_s = self.t_us * 1e-6
        # The samples' float lists, in each sensor's key order (plant.sensors.sensors._MEASURES): no arrays on
        # the way to the wire.
        latest = self.sensors.latest_values  # (t_sample_s, values): no Sample objects on this path
        fresh = reads
        if self._fused_position and reads & _FUSED_READS:  # position and velocity: the estimator's output
            fused = self.sensors.local_position()
            if fused is not None:
                s.pos_time_us, s.pos_ned_m, s.vel_ned_mps = round(fused[0] * 1e6), fused[1], fused[2]
            reads &= ~_FUSED_READS
        if reads & telemetry.READS_ATTITUDE:
            att = latest("attitude", now_s)
            if att is not None:
                s.q_frd_ned, s.omega_frd_radps = att[1]  # q_frd_ned, omega_frd_radps
                s.att_time_us = round(att[0] * 1e6)
        if reads & telemetry.READS_POSITION:
            pos = latest("mocap", now_s)
            if pos is not None:
                s.pos_ned_m = pos[1][0]  # pos_ned_m
                s.pos_time_us = round(pos[0] * 1e6)
        if reads & telemetry.READS_VELOCITY:
            vel = latest("flow", now_s)
            if vel is not None:
                s.vel_ned_mps = vel[1][1]  # vel_frd_mps, vel_ned_mps
        if reads & telemetry.READS_IMU:
            imu = latest("imu", now_s)
            if imu is not None:
                s.gyro_frd_radps, s.acc_frd_mps2 = imu[1]  # gyro_frd_radps, accel_frd_mps2
                s.imu_time_us = round(imu[0] * 1e6)
        self._snapshot_fresh |= fresh

    def _event(self, kind: str, message: str) -> None:
        if self.runlog is not None:
            self.runlog.event(self.t_us, kind, message)

    def _faults_step(self) -> None:
        """Fault edges up to now: each start and end is a log event and a STATUSTEXT."""
        c = self.stack.commander
        for text in self.faults.update(self.t_us, c.armed and c.custom_mode == px4.OFFBOARD_MODE):
            log.info("%s (t=%.3f s)", text, self.t_us * 1e-6)
            self._event("fault", text)
            self.endpoint.status_text(text, mavlink.MAV_SEVERITY_WARNING)

    def _drain_events(self) -> None:
        for ev in self.stack.events:
            self._event(ev.kind, ev.message)
            self.endpoint.status_text(ev.message)
        self.stack.events.clear()

    def stats(self) -> dict[str, Any]:
        return {
            "t_s": self.t_us * 1e-6,
            "lockstep_waits": self.lockstep_waits,
            "lockstep_timeouts": self.lockstep_timeouts,
            "wall_overruns": self.wall_overruns,
            "signing": self.opts.signing_key is not None,
            "links": {link.name: vars(link.stats) for link in self.endpoint.links},
            "faults": self.faults.stats(),
        }


class _ParamAdapter:
    """The endpoint's view of the parameter table (MAVLink types per name)."""

    def __init__(self, table: ParamTable) -> None:
        self.table = table

    def names(self) -> list[str]:
        return list(self.table.names())

    def get(self, name: str) -> float:
        return float(self.table.get(name))

    def set(self, name: str, value: float) -> float:
        return float(self.table.set(name, value))

    def param_type(self, name: str) -> int:
        return int(self.table.param_type(name))
