"""What goes on the wire when the MPC cannot be trusted this tick.

Levels, tried in order until one gives a finite command within limits:

0. the primary controller's solution (accepted status, finite, within the solve-time budget);
1. the shifted previous plan: the last accepted plan's input for this tick, while it lasts;
2. an LQR hover at the position held when the chain first left level 0 (DARE gain of the same hover
   linearisation and weights as the LMPC, saturated);
3. level hover: roll = pitch = 0, thrust = m g (through the thrust map), yaw held.

Triggers: a status not in ``cfg.accepted_statuses`` (max_iter, infeasible, error, ...), a non-finite
output, a solve slower than ``cfg.solve_budget_fraction`` of the sample time, an exception in the solver.
Every output passes the same clip-and-check (``within_limits``); each level is counted. A fallback output
keeps the primary's status, iterations and (if finite) prediction for the log, else empty (0, 3) arrays.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from companion.control.commands import command_from_plan_input, within_limits
from companion.control.linear_model import HoverLinearModel, lqr_gain
from companion.control.registry import FLOWN_SETPOINTS, controller_kind
from companion.control.types import Controller, ControlOutput, MpcConfig, ReferenceWindow, ResolvedLimits
from companion.control.yaw import hf_from_world
from companion.model.state_layout import MODEL_STATE
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel

LEVEL_NAMES = {0: "primary", 1: "shifted_plan", 2: "lqr_hover", 3: "level_hover"}


def _as_floats(value: object, size: int) -> np.ndarray:
    """The input as a float vector of ``size``, or all NaN if it is not one (the levels then skip it)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return np.full(size, np.nan)
    return arr if arr.shape == (size,) else np.full(size, np.nan)


class _Chain:
    """What both fallback chains hold: the primary, its configuration, limits and budget, the level counts."""

    def __init__(self, primary: Controller, model: VehicleModel, cfg: MpcConfig) -> None:
        self.primary = primary
        self.model = model
        self.cfg = cfg
        self.name = f"{primary.name}+fallback"
        self.dt_s = primary.dt_s
        self.horizon_steps = primary.horizon_steps
        self.limits = cfg.limits(model)
        self.budget_s = cfg.solve_budget_s
        self.counts = dict.fromkeys(LEVEL_NAMES, 0)

    def _empty_output(self) -> ControlOutput:
        """The output a failed solve leaves: the fallback fills in the command."""
        return ControlOutput(att_cmd_rad=np.zeros(3), thrust_n=0.0, thrust_norm=0.0,
                             predicted_pos_enu_m=np.empty((0, 3)), predicted_inputs=np.empty((0, 3)),
                             status="error", solver_iterations=0, solve_time_s=float("nan"),
                             controller=self.primary.name)


class FallbackChain(_Chain):
    """Wraps a primary Controller; itself satisfies the Controller protocol so the app calls only this."""

    def __init__(self, primary: Controller, model: VehicleModel, cfg: MpcConfig) -> None:
        super().__init__(primary, model, cfg)
        self.lin = HoverLinearModel.build(model, primary.dt_s)
        w = cfg.weights
        self.k_lqr = lqr_gain(self.lin.a, self.lin.b, w.q_diag, w.r_diag)
        self._tick = 0
        self._plan: np.ndarray | None = None
        self._plan_tick = 0
        self._hold_pos: np.ndarray | None = None
        self._yaw_hold: float | None = None

    def reset(self) -> None:
        self.primary.reset()
        self._plan = None
        self._hold_pos = None
        self._yaw_hold = None

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        self._tick += 1
        out, reason = self._primary(x0, dist_enu_n, ref)
        x0, dist = _as_floats(x0, 9), _as_floats(dist_enu_n, 3)
        if not reason:
            self._plan = np.array(out.predicted_inputs, dtype=float, copy=True)
            self._plan_tick = self._tick
            self._hold_pos = None
            self._yaw_hold = float(out.att_cmd_rad[2])
            return self._finish(out, 0, "")
        base = out if out is not None else self._empty_output()
        if not (np.all(np.isfinite(base.predicted_pos_enu_m)) and np.all(np.isfinite(base.predicted_inputs))):
            base.predicted_pos_enu_m, base.predicted_inputs = np.empty((0, 3)), np.empty((0, 3))
        for level, attempt in ((1, self._shifted_plan), (2, self._lqr_hover), (3, self._level_hover)):
            cmd = attempt(x0, dist)
            if cmd is None:
                continue
            att_cmd, thrust_n, thrust_norm, note = cmd
            if within_limits(self.limits, att_cmd, thrust_n, thrust_norm):
                base.att_cmd_rad, base.thrust_n, base.thrust_norm = att_cmd, thrust_n, thrust_norm
                return self._finish(base, level, reason + note)
            reason += f"; {LEVEL_NAMES[level]} gave no valid command"
        raise AssertionError("level hover must always be valid")  # m g is inside the checked thrust range

    # --- levels ----------------------------------------------------------------------------------------

    def _primary(self, x0: object, dist: object, ref: ReferenceWindow) -> tuple[ControlOutput | None, str]:
        t0 = time.perf_counter()
        try:
            out = self.primary.solve(x0, dist, ref)
        except Exception as exc:  # the solver must never take the vehicle down with it
            return None, f"exception in {self.primary.name}: {type(exc).__name__}: {exc}"
        wall = time.perf_counter() - t0
        solve_time = out.solve_time_s if np.isfinite(out.solve_time_s) else wall
        if out.status not in self.cfg.accepted_statuses:
            return out, f"status {out.status}"
        if not out.is_finite or not np.all(np.isfinite(out.predicted_inputs)):
            return out, "non-finite output"
        if solve_time > self.budget_s:
            return out, f"solve time {solve_time * 1e3:.3f} ms over budget {self.budget_s * 1e3:.3f} ms"
        if not within_limits(self.limits, out.att_cmd_rad, out.thrust_n, out.thrust_norm):
            return out, "output outside limits"
        return out, ""

    def _yaw(self, x0: np.ndarray) -> float:
        if self._yaw_hold is None:
            yaw = x0[MODEL_STATE.yaw]
            self._yaw_hold = float(yaw) if np.isfinite(yaw) else 0.0
        return self._yaw_hold

    def _shifted_plan(self, x0: np.ndarray, dist: np.ndarray) -> tuple | None:
        if self._plan is None:
            return None
        k = self._tick - self._plan_tick
        if k >= self._plan.shape[0]:
            return None
        att_cmd, thrust_n, thrust_norm = command_from_plan_input(
            self.model, self.limits, self._plan[k], x0[MODEL_STATE.att], self._yaw(x0)
        )
        return att_cmd, thrust_n, thrust_norm, f"; plan step {k}/{self._plan.shape[0]}"

    def _lqr_hover(self, x0: np.ndarray, dist: np.ndarray) -> tuple | None:
        if not np.all(np.isfinite(x0)):
            return None
        note = ""
        if not np.all(np.isfinite(dist)):
            dist, note = np.zeros(3), "; disturbance ignored (non-finite)"
        if self._hold_pos is None:
            self._hold_pos = x0[MODEL_STATE.pos].copy()
        m = MODEL_STATE
        roll_hf, pitch_hf = hf_from_world(x0[m.roll], x0[m.pitch], x0[m.yaw])
        xi = np.array([*x0[m.pos_vel], roll_hf, pitch_hf])  # MPC_STATE
        xi_hover, u_hover = self.lin.hover_state_input(self._hold_pos, dist)
        u = u_hover - self.k_lqr @ (xi - xi_hover)
        att_cmd, thrust_n, thrust_norm = command_from_plan_input(self.model, self.limits, u, x0[m.att], self._yaw(x0))
        return att_cmd, thrust_n, thrust_norm, f"; holding {np.round(self._hold_pos, 3).tolist()}{note}"

    def _level_hover(self, x0: np.ndarray, dist: np.ndarray) -> tuple:
        thrust_n = float(np.clip(self.model.mass_kg * GRAVITY_MPS2, self.limits.min_thrust_n, self.limits.max_thrust_n))
        att_cmd = np.array([0.0, 0.0, self._yaw(x0)])
        return att_cmd, thrust_n, self.model.thrust_n_to_norm(thrust_n), ""

    # --- bookkeeping -----------------------------------------------------------------------------------

    def _finish(self, out: ControlOutput, level: int, reason: str) -> ControlOutput:
        if not within_limits(self.limits, out.att_cmd_rad, out.thrust_n, out.thrust_norm):
            raise AssertionError(f"fallback level {level} produced an invalid command")
        out.fallback_level = level
        out.fallback_reason = reason
        if level:
            out.controller = f"{self.primary.name}:{LEVEL_NAMES[level]}"
        self.counts[level] += 1
        return out


# --- the last gate before the wire, and the setpoint held when the state cannot be trusted ----------------

HOVER_THRUST_TAU_S = 5.0  # averaging time of the thrust that hovered (longer than a manoeuvre or a recovery)
_HOVER_THRUST_BAND = (0.85, 1.15)  # within this fraction of the model's m g: mass and thrust-map errors, not climbs


@dataclass(frozen=True)
class BoundedSetpoint:
    att_cmd_rad: np.ndarray  # [roll, pitch, yaw] FLU -> ENU, tilt within the limit, yaw finite
    thrust_norm: float  # in [0, 1]
    clipped: str  # "" if it went out as asked, else what was changed (for the event log)


def bound_setpoint(att_cmd_rad: object, thrust_norm: object, max_tilt_rad: float, yaw_fallback_rad: float = 0.0,
                   thrust_fallback_norm: float = 0.0) -> BoundedSetpoint:
    """What may go on the wire: finite, tilt (|roll, pitch|) within ``max_tilt_rad``, thrust in [0, 1].

    Whatever produced the command (an MPC, a fallback, the safe hold), this is applied on the way out, so a bug
    upstream can at worst send a bounded command: a non-finite roll/pitch becomes level, a non-finite yaw the
    fallback yaw, a non-finite thrust the fallback thrust; a tilt beyond the limit is scaled back along its
    direction, a thrust outside [0, 1] clipped.
    """
    notes: list[str] = []
    try:
        att = np.array(att_cmd_rad, dtype=float).reshape(3)
    except (TypeError, ValueError):
        att, notes = np.array([0.0, 0.0, np.nan]), ["attitude not 3 numbers"]
    if not np.all(np.isfinite(att[:2])):
        att[:2] = 0.0
        notes.append("non-finite roll/pitch -> level")
    if not math.isfinite(att[2]):
        att[2] = yaw_fallback_rad if math.isfinite(yaw_fallback_rad) else 0.0
        notes.append("non-finite yaw -> held yaw")
    with np.errstate(over="ignore"):
        tilt = float(np.hypot(att[0], att[1]))  # inf for absurd angles: scaled to level below
    if tilt > max_tilt_rad * (1.0 + 1e-9):  # the tolerance of within_limits: rounding is not clipping
        att[:2] *= max_tilt_rad / tilt
        notes.append(f"tilt {math.degrees(tilt):.1f} deg -> {math.degrees(max_tilt_rad):.1f} deg")
    try:
        thrust = float(thrust_norm)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        thrust = math.nan
    if not math.isfinite(thrust):
        thrust = float(np.clip(thrust_fallback_norm, 0.0, 1.0)) if math.isfinite(thrust_fallback_norm) else 0.0
        notes.append("non-finite thrust -> fallback thrust")
    elif not 0.0 <= thrust <= 1.0:
        notes.append(f"thrust {thrust:.3f} -> [0, 1]")
        thrust = float(np.clip(thrust, 0.0, 1.0))
    return BoundedSetpoint(att, thrust, "; ".join(notes))


class SafeHover:
    """The setpoint held while the state is not trusted: level, at the held yaw, with the thrust that hovered.

    "The thrust that hovered" is the vertical component of the commanded thrust (``T cos(roll) cos(pitch)``)
    averaged over the last ``HOVER_THRUST_TAU_S`` of trusted flight: what actually held the vehicle up, wind,
    mass and thrust-map errors included, without asking the (now untrusted) EKF. Never the last command, which
    may have been an aggressive manoeuvre. Bounded to a band around the model's m g.

    Newtons become the normalised thrust through ``model``'s thrust map, which the companion calibrates with the
    autopilot's own hover thrust at connect (``VehicleModel.with_hover_thrust``: MPC_THR_HOVER, MOT_THST_HOVER),
    so m g asks for the autopilot's hover. With the model file's map (0.605) it asked ArduCopter (0.39) for 0.515
    and every fault hold climbed to 6-8.5 m.
    """

    def __init__(self, model: VehicleModel, limits: ResolvedLimits) -> None:
        self.model = model
        self.limits = limits
        self.weight_n = model.mass_kg * GRAVITY_MPS2
        self.hover_thrust_n = self.weight_n
        self.yaw_rad = 0.0
        self._t_last_s: float | None = None

    def note_trusted(self, t_s: float, att_cmd_rad: np.ndarray, thrust_n: float) -> None:
        """A command sent while the state was trusted and the vehicle airborne."""
        att = np.asarray(att_cmd_rad, dtype=float)
        if not (math.isfinite(t_s) and np.all(np.isfinite(att)) and math.isfinite(thrust_n)):
            return
        vertical_n = float(thrust_n) * math.cos(att[0]) * math.cos(att[1])
        dt = 0.0 if self._t_last_s is None else max(0.0, t_s - self._t_last_s)
        alpha = 1.0 - math.exp(-dt / HOVER_THRUST_TAU_S)  # starts from m g: the first command may be a climb
        lo, hi = (f * self.weight_n for f in _HOVER_THRUST_BAND)
        self.hover_thrust_n = float(np.clip(self.hover_thrust_n + alpha * (vertical_n - self.hover_thrust_n), lo, hi))
        self.yaw_rad = float(att[2])
        self._t_last_s = t_s

    def command(self) -> tuple[np.ndarray, float, float]:
        """(att_cmd_rad, thrust_n, thrust_norm) of the safe hover, within the limits."""
        thrust_n = float(np.clip(self.hover_thrust_n, self.limits.min_thrust_n, self.limits.max_thrust_n))
        return np.array([0.0, 0.0, self.yaw_rad]), thrust_n, self.model.thrust_n_to_norm(thrust_n)


class VelocityChain(_Chain):
    """The fallback chain of a kind that sends velocities (``sends="velocity"``, issue 18): its solve, else the
    rest of its last accepted plan (``predicted_inputs``: one velocity a step), else a stop (zero velocity: the
    autopilot's velocity loop brakes and holds). The levels are the attitude chain's numbers (1 the plan, 2 the
    stop), so the flight's no-plan rule (``track.NO_PLAN_LIMIT_S``) treats both alike."""

    STOP_LEVEL = 2

    def __init__(self, primary: Controller, model: VehicleModel, cfg: MpcConfig) -> None:
        super().__init__(primary, model, cfg)
        self._tick = 0
        self._plan: np.ndarray | None = None
        self._plan_tick = 0

    def reset(self) -> None:
        self.primary.reset()
        self._plan = None

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        self._tick += 1
        t0 = time.perf_counter()
        reason = ""
        out: ControlOutput | None = None
        try:
            out = self.primary.solve(x0, dist_enu_n, ref)
        except Exception as exc:  # the solver must never take the vehicle down with it
            reason = f"exception in {self.primary.name}: {type(exc).__name__}: {exc}"
        if out is not None:
            vel = out.vel_cmd_enu_mps
            solve_time = out.solve_time_s if math.isfinite(out.solve_time_s) else time.perf_counter() - t0
            if out.status not in self.cfg.accepted_statuses:
                reason = f"status {out.status}"
            elif vel is None or np.shape(vel) != (3,) or not np.all(np.isfinite(vel)):
                reason = "no finite velocity command"
            elif float(np.max(np.abs(vel))) > self.limits.max_speed_mps * (1.0 + 1e-9):
                reason = "velocity outside the speed limit"
            elif solve_time > self.budget_s:
                reason = f"solve time {solve_time * 1e3:.3f} ms over budget {self.budget_s * 1e3:.3f} ms"
        yaw = float(out.att_cmd_rad[2]) if out is not None and np.isfinite(out.att_cmd_rad[2]) else \
            float(_as_floats(x0, 9)[MODEL_STATE.yaw])
        if out is not None and not reason:
            plan = np.asarray(out.predicted_inputs, dtype=float)
            ok = plan.ndim == 2 and plan.shape[1] == 3 and np.all(np.isfinite(plan))
            self._plan, self._plan_tick = (plan.copy(), self._tick) if ok else (None, self._tick)
            return self._finish(out, np.asarray(out.vel_cmd_enu_mps, dtype=float), yaw, 0, "")
        base = out if out is not None else self._empty_output()
        k = self._tick - self._plan_tick
        if self._plan is not None and 0 < k < self._plan.shape[0]:
            return self._finish(base, self._plan[k], yaw, 1, f"{reason}; plan step {k}/{self._plan.shape[0]}")
        return self._finish(base, np.zeros(3), yaw, self.STOP_LEVEL, f"{reason}; stop")

    def _finish(self, out: ControlOutput, vel_enu_mps: np.ndarray, yaw_rad: float, level: int,
                reason: str) -> ControlOutput:
        """The velocity that goes out, and level-hover attitude fields (never garbage: see ControlOutput)."""
        weight_n = self.model.mass_kg * GRAVITY_MPS2
        thrust_n = float(np.clip(weight_n, self.limits.min_thrust_n, self.limits.max_thrust_n))
        out.vel_cmd_enu_mps = np.clip(vel_enu_mps, -self.limits.max_speed_mps, self.limits.max_speed_mps)
        out.att_cmd_rad = np.array([0.0, 0.0, yaw_rad if math.isfinite(yaw_rad) else 0.0])
        out.thrust_n, out.thrust_norm = thrust_n, self.model.thrust_n_to_norm(thrust_n)
        out.fallback_level, out.fallback_reason = level, reason
        if level:
            out.controller = f"{self.primary.name}:{'shifted_plan' if level == 1 else 'stop'}"
        self.counts[level] += 1
        return out


def build_chain(kind: str, model: VehicleModel, cfg: MpcConfig) -> FallbackChain | VelocityChain:
    """What flies: the registered ``kind`` (``registry.build_controller``) inside its fallback chain: the
    attitude chain for attitude-and-thrust kinds, ``VelocityChain`` for velocity kinds. A kind that sends
    anything else is refused here, before the flight, not on the first tick.
    """
    entry = controller_kind(kind)
    if entry.sends not in FLOWN_SETPOINTS:
        raise ValueError(f"controller {kind!r} sends {entry.sends} setpoints; the flight loop sends {FLOWN_SETPOINTS}")
    if entry.sends == "velocity":
        return VelocityChain(entry.build(model, cfg), model, cfg)
    return FallbackChain(entry.build(model, cfg), model, cfg)
