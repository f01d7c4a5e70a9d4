"""Flying the mission: its clock starts, and each tick estimate -> reference -> solve -> send -> log.

The plan is for the instant the command acts on the vehicle (after the solve and, in real time, the uplink's
delay), from the estimate carried to that instant, against the reference of that instant. The identification
mission's pulses are added to the MPC's setpoint here.

The reference's time is the mission clock's (``mission_clock``): the flight's own, except that a contouring
controller (MPCC) holds it in the track until it is done. While it flies, its progress point p(s) is logged as
the reference (``/companion/reference``, so the usual tracking error is the error to it) beside its own record
(``/companion/contouring``), and its "done" (or the time limit) ends the track.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import deque

import numpy as np

from companion.control.contouring import ContouringState
from companion.control.fallback import LEVEL_NAMES
from companion.control.types import ControlOutput, ReferenceWindow
from companion.estimation.health import HealthVerdict
from companion.flight.context import Flight
from companion.flight.estimate import StateEstimate
from companion.flight.inputs import EkfInputModel
from companion.flight.mission_clock import TrackEnd
from companion.flight.outcome import Phase
from companion.flight.progress import MissionProgress, contouring_status
from companion.flight.setpoints import Setpoints
from companion.flight.status import VehicleStatus
from companion.flight.ticks import TickSource
from companion.mission.identification import excitation_at, identification_of
from companion.mission.reference import ReferenceSample
from companion.model.state_layout import EKF_STATE

SANE_DIST_FRACTION = 0.5  # a disturbance estimate above this fraction of the weight is not "sane"
# The controller has had no plan (the fallback chain flies its LQR or level hover) this long: a fault. Its plan
# replay covers a few failed solves; beyond that a controller that cannot solve is not flying the mission, and an
# LQR hover on a diverging estimate flew an MPCC test 320 m away (issue 17): the autopilot's Hold takes over.
NO_PLAN_LIMIT_S = 2.0
NO_PLAN_LEVEL = next(level for level, name in LEVEL_NAMES.items() if name == "lqr_hover")


class Tracker:
    def __init__(self, flight: Flight, status: VehicleStatus, estimate: StateEstimate, ticks: TickSource,
                 inputs: EkfInputModel, setpoints: Setpoints) -> None:
        self.flight = flight
        self.status = status
        self.estimate = estimate
        self.ticks = ticks
        self.inputs = inputs
        self.setpoints = setpoints
        self._identifying = identification_of(flight.mission.trajectory_obj()) is not None  # pulses to add
        self.solve_times: deque[float] = deque(maxlen=200)
        self.deadline_misses = 0
        self.fallbacks: dict[int, int] = {}
        self.progress: MissionProgress | None = None
        self._no_plan_since_s: float | None = None  # since when the fallback chain flies without a plan
        self._contour_m: list[float] = []  # a contouring track's contour errors, for the event at its end

    async def begin(self, t_s: float, stamp_ms: int) -> None:
        """Armed, in the offboard mode, motors running (or airborne): the mission's clock starts now."""
        flight = self.flight
        self.setpoints.in_control = True
        assert flight.reference is not None
        if flight.runlog is not None:
            flight.runlog.reference_path(t_s, flight.reference)
        flight.t_fly0_s = t_s
        await self.switch_to(flight.selection.wanted_at(flight.clock.at(0.0)), force=True)
        flight.phase = Phase.FLY
        self.progress = MissionProgress(flight.reference.duration_s, flight.mission.name, flight.opts.progress)
        flight.event("offboard", f"Offboard: flying '{flight.mission.name}' ({flight.reference.duration_s:.1f} s)")
        if self.status.airborne:  # taken over in the air: fly this tick already, a level idle would drop it
            self.control_step(t_s, stamp_ms, 0.0)

    async def step(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        """One tick of the mission: the controller the recipe wants now, then its setpoint."""
        selection = self.flight.selection
        wanted = selection.wanted_at(self.flight.clock.at(t_s - self.flight.t_fly0_s))
        if wanted != selection.active:
            await self.switch_to(wanted)
        self.control_step(t_s, stamp_ms, late_s)

    async def switch_to(self, kind: str, force: bool = False) -> None:
        """Change controller (and, in lockstep, the plant's tick period) before this tick's setpoint goes out."""
        selection = self.flight.selection
        if kind != selection.active or force:
            yaw_cmd = float(self.setpoints.last_cmd[0][2])
            if kind != selection.active:
                selection.switch(kind, yaw_cmd)
                self.flight.event("controller", f"switched to {kind}")
            else:
                selection.chain.reset()
        await self.ticks.tell_period()

    def control_step(self, t_s: float, stamp_ms: int, late_s: float) -> None:
        flight = self.flight
        assert flight.reference is not None
        cfg, selection = flight.cfg, flight.selection
        dt = cfg.dt_s
        tau = t_s - flight.t_fly0_s
        # The plan is for the instant this command acts on the vehicle: after the solve and, in real time, the
        # uplink's delay. It starts from the estimate carried to that instant through the commands still in
        # flight (the EKF's queued inputs) and tracks the reference of that instant; the filter's own clock
        # stays at its newest measurement, a downlink delay ago (``DisturbanceEKF.predicted``). Never moved on
        # here: measurements still queued in the socket (a starved process, a slow link) would all arrive late
        # and each re-filter the history, starving the loop further. The cost of predicting is bounded by the
        # stale-state bound (no control step past it).
        delay_s = self.ticks.planning_delay_s(self.solve_times)
        t_act_s = self.inputs.effect_time_s(t_s + delay_s)
        tau_act = t_act_s - flight.t_fly0_s
        est = self.estimate.ekf.predicted(t_act_s)
        x0, dist = est.x[EKF_STATE.model], est.dist_enu_n
        t_window = tau_act + dt * np.arange(cfg.horizon_steps + 1)
        # a goal change (way-point step) is not seen before it happens; the window's times stay the flight's (a
        # contouring controller shifts its warm start by them while the reference's time is held)
        ref = flight.reference.window(flight.clock.times(t_window))
        window = ReferenceWindow(t_s=t_window, pos_enu_m=ref.pos_enu_m, vel_enu_mps=ref.vel_enu_mps,
                                 acc_enu_mps2=ref.acc_enu_mps2, yaw_rad=ref.yaw_rad)
        out = selection.chain.solve(x0, dist, window)
        contouring = selection.contouring_state  # None unless the active kind follows a path
        if contouring is not None:
            ref = self._progress_reference(contouring, ref)
        self.solve_times.append(out.solve_time_s)
        if self.status.airborne and self.estimate.innovations.verdict().ok:
            if float(np.linalg.norm(dist)) < SANE_DIST_FRACTION * flight.safe.weight_n:
                self.estimate.sane_dist_enu_n = dist
            flight.safe.note_trusted(t_s, out.att_cmd_rad, out.thrust_n)
        if selection.note_solve(selection.active, out.solve_time_s):
            flight.event("controller", f"{selection.nmpc_disabled}: the LMPC takes over", logging.WARNING)
        out = self._excite(t_s, flight.clock.at(tau), out)
        # Missed: the setpoint for this instant left after the next instant was due.
        deadline_miss = max(late_s, 0.0) + out.solve_time_s > dt
        if deadline_miss:
            self.deadline_misses += 1
        if out.fallback_level:
            self.fallbacks[out.fallback_level] = self.fallbacks.get(out.fallback_level, 0) + 1
        if out.fallback_level >= NO_PLAN_LEVEL:
            if self._no_plan_since_s is None:
                self._no_plan_since_s = t_s
        else:
            self._no_plan_since_s = None
        if out.vel_cmd_enu_mps is not None:  # a velocity kind: the autopilot's velocity loop flies it
            self.setpoints.send_velocity(stamp_ms, out.vel_cmd_enu_mps, float(out.att_cmd_rad[2]), t_s)
        else:
            self.setpoints.send(stamp_ms, out.att_cmd_rad, out.thrust_norm, out.thrust_n, t_s)
        if flight.runlog is not None:
            # the instant planned for: reference and estimate
            flight.runlog.reference(t_act_s, flight.clock.at(tau_act), ref)
            flight.runlog.control(t_s, out, deadline_miss, late_s,
                                  None if contouring is None else contouring.point_enu_m)
            if contouring is not None:
                flight.runlog.contouring(t_act_s, contouring)
            flight.runlog.estimate(t_act_s, est)
        if selection.active == selection.contouring_kind:
            self._note_contouring(tau, contouring)
        if self.progress is not None:
            solve = f"solve {1e3 * out.solve_time_s:.2f} ms"
            if contouring is not None:
                self.progress.update(flight.clock.at(tau), f"{contouring_status(contouring)}  {solve}")
            else:
                err_cm = 100.0 * float(np.linalg.norm(est.pos_enu_m - ref.pos_enu_m[0]))
                self.progress.update(flight.clock.at(tau), f"{ref.phase[0]}  err {err_cm:4.1f} cm  {solve}")

    def controller_verdict(self, t_s: float) -> HealthVerdict:
        """Is the controller flying the mission? Not when its fallback chain has had no plan for
        ``NO_PLAN_LIMIT_S`` (it then starts over: a resumed mission gets the full time again)."""
        since = self._no_plan_since_s
        if since is None or t_s - since < NO_PLAN_LIMIT_S:
            return HealthVerdict(True)
        self._no_plan_since_s = None
        return HealthVerdict(False, f"{self.flight.selection.active} has had no plan for {t_s - since:.1f} s "
                                    "(the fallback chain's hover)")

    def _progress_reference(self, state: ContouringState, ref: ReferenceSample) -> ReferenceSample:
        """The progress point as this instant's reference: p(s), moving along the tangent at the planned
        progress rate, no acceleration, the window's yaw, the track phase."""
        vel = np.asarray(state.tangent_enu, dtype=float).reshape(3) * float(state.progress_rate_mps)
        return ReferenceSample(np.asarray(state.point_enu_m, dtype=float).reshape(1, 3), vel[None, :],
                               np.zeros((1, 3)), np.asarray(ref.yaw_rad[:1], dtype=float), np.array(["track"]))

    def _note_contouring(self, tau_s: float, state: ContouringState | None) -> None:
        """A contouring tick: its contour error kept for the end's event; the track ends when it is done or the
        time limit is past (the mission clock then runs the end hold)."""
        flight = self.flight
        if state is not None:
            self._contour_m.append(float(state.contour_m))
        end = flight.clock.note(tau_s, state is not None and bool(state.done))
        if end is not None:
            self._track_ended(end, state)

    def _track_ended(self, end: TrackEnd, state: ContouringState | None) -> None:
        flight = self.flight
        clock = flight.clock
        duration_s = clock.track_end_s - clock.track_start_s
        where = contouring_status(state) if state is not None else "no progress reported"
        errors = np.asarray(self._contour_m) if self._contour_m else np.zeros(1)
        stats = f"contour mean {100.0 * errors.mean():.1f} cm, max {100.0 * errors.max():.1f} cm"
        kind = flight.selection.contouring_kind
        if end.reason == "done":
            flight.event("contouring", f"{kind} done: {where} after {end.flown_s:.1f} s (the trajectory's "
                                       f"{duration_s:.1f} s), {stats}: end hold")
        else:
            factor = (clock.time_limit_s - clock.track_start_s) / duration_s
            flight.event("contouring", f"time limit: {kind} not done after {end.flown_s:.1f} s ({factor:g} x the "
                                       f"trajectory's {duration_s:.1f} s), {where}, {stats}: end hold",
                         logging.WARNING)

    def _excite(self, t_s: float, tau_s: float, out: ControlOutput) -> ControlOutput:
        """The identification mission's pulse added to the MPC's setpoint (nothing for any other mission): the
        MPC holds the vehicle between pulses, the pulse itself is the known input ``identify`` fits against."""
        flight = self.flight
        assert flight.reference is not None
        if not self._identifying:
            return out
        exc = excitation_at(flight.mission.trajectory_obj(), tau_s - flight.reference.track_start_s)
        if exc.name is None:
            return out
        model = flight.model
        thrust_norm = min(max(out.thrust_norm + exc.thrust_frac * model.hover_thrust, 0.0), 1.0)
        if flight.runlog is not None:
            flight.runlog.excitation(t_s, exc)
        return dataclasses.replace(out, att_cmd_rad=np.asarray(out.att_cmd_rad, dtype=float) + exc.att_rad,
                                   thrust_norm=thrust_norm, thrust_n=model.thrust_norm_to_n(thrust_norm))
