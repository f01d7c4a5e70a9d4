"""The emulated autopilot's position loop (Hold, Land, Takeoff, offboard position/velocity), after PX4's
mc_pos_control: P on position -> velocity setpoint (+ feed-forward), PID on velocity -> acceleration
setpoint -> thrust vector (tilt limit, vertical priority) -> attitude quaternion + collective thrust.

World NED, body FRD, quaternion ``[w, x, y, z]`` FRD -> NED. Normalised thrust is the linear map of
docs/architecture.md, so ``MPC_THR_HOVER`` converts accelerations to thrust. Setpoints follow PX4's
trajectory-setpoint semantics: a NaN position component means "velocity control on that axis".

The numeric law is one CasADi expression compiled to C by ``flightcore.codegen`` (state: velocity integrator,
previous velocity, filtered velocity derivative and the last setpoints, as explicit vectors in and out); the
sanitising of bad input happens there too. The helpers below are
written once with ``plant.autopilot.quat``'s number-or-symbol operations, so the public ``attitude_from_thrust``
and ``limit_tilt`` compute with numbers what the compiled loop computes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from flightcore import codegen
from plant.autopilot import quat
from plant.autopilot.param_values import merged_params
from plant.dynamics.airframe import GRAVITY_MPS2

# Tuned for plant/airframes/default_quad.yaml; PX4 names and units (tilt in degrees, speeds in m/s).
POSITION_DEFAULTS: dict[str, float] = {
    "MPC_THR_HOVER": 0.605,  # default_quad: m g / max_thrust_n
    "MPC_THR_MIN": 0.12,
    "MPC_THR_MAX": 1.0,
    "MPC_THR_XY_MARG": 0.3,
    "MPC_TILTMAX_AIR": 45.0,
    "MPC_XY_P": 1.0,
    "MPC_Z_P": 1.0,
    "MPC_XY_VEL_P_ACC": 3.0,
    "MPC_XY_VEL_I_ACC": 1.2,
    "MPC_XY_VEL_D_ACC": 0.2,
    "MPC_Z_VEL_P_ACC": 4.0,
    "MPC_Z_VEL_I_ACC": 2.0,
    "MPC_Z_VEL_D_ACC": 0.0,
    "MPC_XY_VEL_MAX": 10.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_LAND_SPEED": 0.7,
    "MPC_TKO_SPEED": 1.5,
    "MPC_VELD_LP": 5.0,  # Hz, low-pass on the differentiated velocity feeding the D term
}


_NAN3 = np.full(3, np.nan)  # "not set" on every axis (copied, never handed out)
# Layout of the compiled step's vectors.
_N_U = 17  # pos_sp (3, NaN = velocity control), vel feed-forward (3, NaN = none), pos (3), vel (3), yaw_sp
# (NaN = keep), held yaw, dt, landed, up_max
_N_STATE = 19  # velocity integrator (3), previous velocity (3), filtered velocity derivative (3), has previous,
# last velocity setpoint (3), acceleration setpoint (3), thrust vector (3)
_N_P = 20  # pos P (3), vel P, I, D (9), hover, thr min, thr max, tilt max (rad), xy vel max, z vel max down,
# xy thrust margin, velocity-derivative cutoff (Hz)
# out: q_sp (4), thrust (1), yaw used, flags: bad measurement, infinite setpoint


class PositionOutput(NamedTuple):
    q_sp_frd_ned: np.ndarray
    thrust_norm: float


def _as_vec3(x: object, name: str) -> np.ndarray:
    v = np.asarray(x, dtype=float).reshape(-1)
    if v.shape != (3,):
        raise ValueError(f"{name}: must have 3 components, got shape {v.shape}")
    return v


def _floats3(x: object, name: str) -> list[float]:
    v = quat.floats(x, 3)
    return _as_vec3(x, name).tolist() if v is None else v  # _as_vec3 raises, naming the field


def _plain3(v: object) -> bool:
    """A float array of 3: goes straight into the native call's buffer."""
    return type(v) is np.ndarray and v.shape == (3,) and v.dtype.kind == "f"


def _safe(den: Any, small: float) -> Any:
    """A denominator that is never zero where the branch using it is not taken (keeps both branches finite)."""
    return quat.select(den < small, 1.0, den)


def attitude_from_thrust(thrust_ned: Any, yaw_sp_rad: Any) -> quat.Vec:
    """Attitude whose body -z points along ``thrust_ned`` with the nose towards ``yaw_sp_rad``.

    Body x is the desired heading projected into the plane normal to the thrust (y_c x z_b), as PX4's
    bodyzToAttitude; a zero thrust vector gives level. Numbers or SX.
    """
    if not quat.is_symbolic(thrust_ned, yaw_sp_rad):
        thrust_ned = _as_vec3(thrust_ned, "thrust_ned")
    body_z = -thrust_ned
    norm = quat.norm3(body_z)
    body_z = quat.select(norm < 1e-9, quat.vec(0.0, 0.0, 1.0), body_z / _safe(norm, 1e-9))
    y_c = quat.vec(-quat.sin(yaw_sp_rad), quat.cos(yaw_sp_rad), 0.0)
    body_x = quat.cross(y_c, body_z)
    body_x = quat.select(body_z[2] < 0.0, -body_x, body_x)  # keep the nose forward when upside down
    nx = quat.norm3(body_x)
    body_x = quat.select(nx < 1e-9, quat.vec(0.0, 0.0, 1.0), body_x)  # thrust horizontal: heading undefined
    body_x = body_x / quat.norm3(body_x)
    body_y = quat.cross(body_z, body_x)
    return quat.from_matrix((body_x, body_y, body_z))


def limit_tilt(body_z: Any, max_tilt_rad: Any) -> quat.Vec:
    """Rotate the unit vector ``body_z`` towards NED +z until it is within ``max_tilt_rad`` of it."""
    if not quat.is_symbolic(body_z, max_tilt_rad):
        body_z = _as_vec3(body_z, "body_z")
    cos_t = quat.fmin(quat.fmax(body_z[2], -1.0), 1.0)  # body_z . down
    horiz = quat.vec(body_z[0], body_z[1], body_z[2] - cos_t)
    h = quat.norm3(horiz)
    horiz = quat.select(h < 1e-9, quat.vec(1.0, 0.0, 0.0), horiz / _safe(h, 1e-9))
    s, c = quat.sin(max_tilt_rad), quat.cos(max_tilt_rad)
    limited = quat.vec(s * horiz[0], s * horiz[1], c + s * horiz[2])
    return quat.select(quat.acos(cos_t) <= max_tilt_rad, body_z, limited)


def _thrust_from_acceleration(acc_sp: ca.SX, p: dict[str, ca.SX]) -> ca.SX:
    """Acceleration setpoint (NED) -> thrust vector (NED, normalised), tilt and thrust limited."""
    body_z = quat.vec(-acc_sp[0], -acc_sp[1], GRAVITY_MPS2 - acc_sp[2])
    n = quat.norm3(body_z)
    body_z = quat.select(n < 1e-9, quat.vec(0.0, 0.0, 1.0), body_z / _safe(n, 1e-9))
    body_z = limit_tilt(body_z, p["tilt_max"])
    # Vertical thrust that gives acc_sp[2] under the linear thrust map, projected on the tilted axis.
    hover = p["hover"]
    thrust_z = acc_sp[2] * (hover / GRAVITY_MPS2) - hover
    collective = ca.fmin(thrust_z / ca.fmax(body_z[2], 1e-3), -p["thr_min"])
    thr = body_z * collective
    # Vertical priority with a horizontal margin (MPC_THR_XY_MARG), then horizontal gets what is left.
    xy_norm = ca.sqrt(thr[0] * thr[0] + thr[1] * thr[1])
    margin = ca.fmin(xy_norm, p["xy_marg"])
    thr_max = p["thr_max"]
    thr_z = ca.fmax(thr[2], -ca.sqrt(ca.fmax(thr_max**2 - margin**2, 0.0)))
    xy_max = ca.sqrt(ca.fmax(thr_max**2 - thr_z**2, 0.0))
    scale = ca.if_else(xy_norm > xy_max, xy_max / _safe(xy_norm, 1e-300), 1.0)
    return ca.vertcat(thr[0] * scale, thr[1] * scale, thr_z)


def _step_function_name() -> str:
    return "ap_pos"


def build_step_function() -> ca.Function:
    """(u, state, p) -> (out, state_next): one step of position P -> velocity PID -> thrust -> attitude.

    A non-finite measurement (position, velocity, dt) gives level at hover thrust and leaves the state alone;
    an infinite setpoint component is flagged (the caller refuses it) and also leaves the state alone.
    """
    u = ca.SX.sym("u", _N_U)
    x = ca.SX.sym("state", _N_STATE)
    pv = ca.SX.sym("p", _N_P)
    pos_sp, ff, pos, vel = u[0:3], u[3:6], u[6:9], u[9:12]
    yaw_in, yaw_held, dt, landed, up_max = u[12], u[13], u[14], u[15], u[16]
    vel_int, vel_prev, vel_dot, has_prev = x[0:3], x[3:6], x[6:9], x[9]
    pos_p, vel_p, vel_i, vel_d = pv[0:3], pv[3:6], pv[6:9], pv[9:12]
    names = ("hover", "thr_min", "thr_max", "tilt_max", "xy_vel_max", "z_vel_max_dn", "xy_marg", "veld_lp")
    p = {name: pv[12 + i] for i, name in enumerate(names)}

    measured = ca.logic_and(quat.all_finite(ca.vertcat(pos, vel, dt)) > 0.5, dt > 0.0)
    infinite_sp = ca.mmax(ca.fabs(ca.vertcat(pos_sp, ff)) > quat.FLOAT_MAX) > 0.5
    yaw_sp = ca.if_else(ca.fabs(yaw_in) <= quat.FLOAT_MAX, yaw_in, yaw_held)
    # Velocity setpoint: a NaN position axis is velocity control there, a NaN feed-forward is none; the
    # horizontal limit favours the part that closes the position error over the feed-forward (PX4).
    vel_from_pos = ca.if_else(quat.is_nan(pos_sp), 0.0, pos_p * (pos_sp - pos))
    ff = ca.if_else(quat.is_nan(ff), 0.0, ff)
    xy_max = p["xy_vel_max"]
    p_xy, ff_xy = vel_from_pos[0:2], ff[0:2]
    p_norm = ca.sqrt(p_xy[0] * p_xy[0] + p_xy[1] * p_xy[1])
    # Largest s in [0, 1] with |p + s ff| <= xy_max.
    a = ff_xy[0] * ff_xy[0] + ff_xy[1] * ff_xy[1]
    sum_xy = p_xy + ff_xy
    needs_s = ca.logic_and(a > 0.0, ca.sqrt(sum_xy[0] * sum_xy[0] + sum_xy[1] * sum_xy[1]) > xy_max)
    b = p_xy[0] * ff_xy[0] + p_xy[1] * ff_xy[1]
    c = p_norm**2 - xy_max**2
    s = ca.if_else(needs_s, (-b + ca.sqrt(ca.fmax(b * b - a * c, 0.0))) / _safe(a, 1e-300), 1.0)
    vel_xy = ca.if_else(p_norm >= xy_max, p_xy / _safe(p_norm, 1e-300) * xy_max, p_xy + s * ff_xy)
    vel_z = ca.fmin(ca.fmax(vel_from_pos[2] + ff[2], -up_max), p["z_vel_max_dn"])
    vel_sp = ca.vertcat(vel_xy, vel_z)

    # Velocity derivative on the measurement, low-passed (PX4 MPC_VELD_LP).
    alpha = dt / (dt + 1.0 / (2.0 * math.pi * p["veld_lp"]))
    vel_dot = ca.if_else(has_prev > 0.5, vel_dot + alpha * ((vel - vel_prev) / dt - vel_dot), vel_dot)

    vel_err = vel_sp - vel
    acc_sp = vel_p * vel_err + vel_int - vel_d * vel_dot
    thr = _thrust_from_acceleration(acc_sp, p)

    # Integrator. Vertical: stop integrating into the thrust limit that is already hit.
    err_z = vel_err[2]
    at_limit = ca.logic_or(ca.logic_and(thr[2] >= -p["thr_min"], err_z >= 0.0),
                           ca.logic_and(thr[2] <= -p["thr_max"], err_z <= 0.0))
    err_z = ca.if_else(at_limit, 0.0, err_z)
    # Horizontal: tracking anti-windup towards what the limited thrust actually produces (PX4, Rundqwist).
    acc_xy_produced = thr[0:2] * (GRAVITY_MPS2 / p["hover"])
    acc_xy = acc_sp[0:2]
    produced_sq = acc_xy_produced[0] * acc_xy_produced[0] + acc_xy_produced[1] * acc_xy_produced[1]
    limited = ca.if_else(acc_xy[0] * acc_xy[0] + acc_xy[1] * acc_xy[1] > produced_sq, acc_xy_produced, acc_xy)
    err_xy = ca.if_else(vel_p[0] > 0.0, vel_err[0:2] - (2.0 / _safe(vel_p[0], 1e-300)) * (acc_xy - limited),
                        vel_err[0:2])
    err = ca.vertcat(err_xy, err_z)
    err = ca.if_else(ca.fabs(err) <= quat.FLOAT_MAX, err, 0.0)
    new_int = vel_int + vel_i * err * dt
    new_int = ca.vertcat(new_int[0:2], ca.fmin(ca.fmax(new_int[2], -GRAVITY_MPS2), GRAVITY_MPS2))
    vel_int_next = ca.if_else(landed > 0.5, vel_int, new_int)

    use = ca.logic_and(measured, ca.logic_not(infinite_sp))
    level = ca.vertcat(0.0, 0.0, -1.0)
    q_sp = attitude_from_thrust(ca.if_else(use, thr, level), yaw_sp)
    thrust = ca.if_else(use, ca.sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2]), p["hover"])
    out = ca.vertcat(q_sp, thrust, yaw_sp, ca.logic_not(measured), infinite_sp)
    x_next = ca.if_else(use, ca.vertcat(vel_int_next, vel, vel_dot, 1.0, vel_sp, acc_sp, thr), x)
    return ca.Function(_step_function_name(), [u, x, pv], [out, x_next], ["u", "state", "p"], ["out", "state_next"])


def step_function() -> ca.Function:
    """The compiled position step (CasADi VM without a compiler)."""
    return codegen.load_function(
        _step_function_name(), build_step_function, sources=[__file__, quat.__file__], extra=repr(GRAVITY_MPS2)
    )


class PositionController:
    """Position/velocity -> attitude + thrust; call ``update`` every dt_s (100 Hz)."""

    def __init__(self, params: Mapping[str, float]) -> None:
        self.nonfinite_count = 0
        self._fn = codegen.Bound(step_function())
        self._u, self._state, self._p = self._fn.args
        self._out, self._state_next = self._fn.res
        # memoryviews of the same buffers: copying one into the other costs a fifth of numpy's slice assignment
        self._state_mv, self._state_next_mv = memoryview(self._state), memoryview(self._state_next)
        self._out_mv = memoryview(self._out)
        self.set_params(params)
        self.reset()

    def set_params(self, params: Mapping[str, float]) -> None:
        """(Re)load gains and limits; raises ValueError naming the bad parameter."""
        p = merged_params(POSITION_DEFAULTS, params)
        for name in (
            "MPC_THR_HOVER",
            "MPC_THR_MAX",
            "MPC_XY_VEL_MAX",
            "MPC_Z_VEL_MAX_UP",
            "MPC_Z_VEL_MAX_DN",
            "MPC_VELD_LP",
        ):
            if p[name] <= 0.0:
                raise ValueError(f"parameter {name}: must be > 0, got {p[name]}")
        if not 0.0 <= p["MPC_THR_MIN"] < p["MPC_THR_HOVER"] < p["MPC_THR_MAX"] <= 1.0:
            raise ValueError(
                "parameters MPC_THR_MIN, MPC_THR_HOVER, MPC_THR_MAX: need 0 <= MIN < HOVER < MAX <= 1, got "
                f"{p['MPC_THR_MIN']}, {p['MPC_THR_HOVER']}, {p['MPC_THR_MAX']}"
            )
        if not 0.0 < p["MPC_TILTMAX_AIR"] < 90.0:
            raise ValueError(f"parameter MPC_TILTMAX_AIR: must be in (0, 90) deg, got {p['MPC_TILTMAX_AIR']}")
        for name in POSITION_DEFAULTS:
            if ("_P" in name or "_ACC" in name) and p[name] < 0.0:
                raise ValueError(f"parameter {name}: must be >= 0, got {p[name]}")
        self.params = p
        self.hover_thrust = p["MPC_THR_HOVER"]
        self.thr_min, self.thr_max = p["MPC_THR_MIN"], p["MPC_THR_MAX"]
        self.tilt_max_rad = math.radians(p["MPC_TILTMAX_AIR"])
        self.pos_p = np.array([p["MPC_XY_P"], p["MPC_XY_P"], p["MPC_Z_P"]])
        self.vel_p = np.array([p["MPC_XY_VEL_P_ACC"], p["MPC_XY_VEL_P_ACC"], p["MPC_Z_VEL_P_ACC"]])
        self.vel_i = np.array([p["MPC_XY_VEL_I_ACC"], p["MPC_XY_VEL_I_ACC"], p["MPC_Z_VEL_I_ACC"]])
        self.vel_d = np.array([p["MPC_XY_VEL_D_ACC"], p["MPC_XY_VEL_D_ACC"], p["MPC_Z_VEL_D_ACC"]])
        self._up_max_default = p["MPC_Z_VEL_MAX_UP"]
        self._p[:] = np.concatenate([
            self.pos_p, self.vel_p, self.vel_i, self.vel_d,
            [self.hover_thrust, self.thr_min, self.thr_max, self.tilt_max_rad, p["MPC_XY_VEL_MAX"],
             p["MPC_Z_VEL_MAX_DN"], p["MPC_THR_XY_MARG"], p["MPC_VELD_LP"]],
        ])

    def reset(self, yaw_rad: float = 0.0) -> None:
        """Forget integrators and filters (mode change); ``yaw_rad`` is held until a yaw setpoint comes."""
        self._state[:] = 0.0
        self._state[18] = -self.hover_thrust
        self._yaw_sp = float(yaw_rad) if math.isfinite(yaw_rad) else 0.0

    # Last step's internals (NED; thrust normalised), for logs and tests.
    @property
    def vel_int(self) -> np.ndarray:
        return self._state[0:3].copy()

    @property
    def vel_sp_ned_mps(self) -> np.ndarray:
        return self._state[10:13].copy()

    @property
    def acc_sp_ned_mps2(self) -> np.ndarray:
        return self._state[13:16].copy()

    @property
    def thrust_sp_ned(self) -> np.ndarray:
        return self._state[16:19].copy()

    def update(
        self,
        pos_sp_ned_m: np.ndarray,
        vel_sp_ned_mps: np.ndarray,
        yaw_sp_rad: float,
        pos_ned_m: np.ndarray,
        vel_ned_mps: np.ndarray,
        dt_s: float,
        landed: bool = False,
        vel_max_up_mps: float | None = None,
    ) -> PositionOutput:
        """One step. NaN in ``pos_sp_ned_m`` = velocity control on that axis (``vel_sp`` NaN there = 0), NaN
        in ``vel_sp_ned_mps`` = no feed-forward, NaN yaw = keep the last yaw setpoint. ``vel_max_up_mps``
        overrides MPC_Z_VEL_MAX_UP for this call (takeoff climbs at MPC_TKO_SPEED). ``landed`` freezes the
        integrators. A non-finite measurement gives level at hover thrust and is counted."""
        self.fill(pos_sp_ned_m, vel_sp_ned_mps, yaw_sp_rad, pos_ned_m, vel_ned_mps, dt_s, landed, vel_max_up_mps)
        self._fn.eval()
        return self.finish()

    def fill(self, pos_sp_ned_m: np.ndarray, vel_sp_ned_mps: np.ndarray, yaw_sp_rad: float, pos_ned_m: np.ndarray,
             vel_ned_mps: np.ndarray, dt_s: float, landed: bool = False,
             vel_max_up_mps: float | None = None) -> None:
        """``update``'s inputs into the native call's input buffer (``inputs``), nothing else changed."""
        tail = self.tail(yaw_sp_rad, dt_s, landed, vel_max_up_mps)
        u = self._u
        vectors = (pos_sp_ned_m, vel_sp_ned_mps, pos_ned_m, vel_ned_mps)
        if _plain3(pos_sp_ned_m) and _plain3(vel_sp_ned_mps) and _plain3(pos_ned_m) and _plain3(vel_ned_mps):
            np.concatenate((*vectors, tail), out=u)
        else:  # anything array-like with 3 numbers; the error names the field otherwise
            names = ("pos_sp_ned_m", "vel_sp_ned_mps", "pos_ned_m", "vel_ned_mps")
            u[:] = [c for v, name in zip(vectors, names, strict=True) for c in _floats3(v, name)] + list(tail)

    def tail(self, yaw_sp_rad: float, dt_s: float, landed: bool = False,
             vel_max_up_mps: float | None = None) -> tuple[float, float, float, float, float]:
        """The input's last five entries (yaw setpoint in and held, dt, landed, climb limit), after the vectors."""
        up_max = self._up_max_default if vel_max_up_mps is None else float(vel_max_up_mps)
        yaw_in = math.nan if yaw_sp_rad is None else quat.number(yaw_sp_rad)
        return (yaw_in, self._yaw_sp, quat.number(dt_s), 1.0 if landed else 0.0, up_max)

    def finish(self) -> PositionOutput:
        """After the native call wrote ``outputs``: checks, counters and the state moved on (``update``'s end)."""
        out = self._out
        thrust, yaw_sp, bad_measurement, infinite_sp = self._out_mv[4:8].tolist()
        if infinite_sp > 0.5:
            raise ValueError("pos_sp_ned_m / vel_sp_ned_mps: infinite components (use NaN for 'not set')")
        if bad_measurement > 0.5:
            self.nonfinite_count += 1
        self._yaw_sp = yaw_sp
        self._state_mv[:] = self._state_next_mv
        return PositionOutput(out[0:4].copy(), thrust)

    @property
    def buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(input, state, parameters, output, next state) arrays of the native call, for a fused caller
        (plant.autopilot.cascade) that writes ``output`` and ``next state`` itself before ``finish``."""
        return self._u, self._state, self._p, self._out, self._state_next


def hold_setpoint(hold_pos_ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hold: position control on all axes, no feed-forward."""
    return _as_vec3(hold_pos_ned_m, "hold_pos_ned_m"), _NAN3.copy()


def land_setpoint(hold_pos_ned_m: np.ndarray, params: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """Land: hold north/east, descend at MPC_LAND_SPEED (velocity control down)."""
    pos = _as_vec3(hold_pos_ned_m, "hold_pos_ned_m")
    speed = merged_params(POSITION_DEFAULTS, params)["MPC_LAND_SPEED"]
    return np.array([pos[0], pos[1], np.nan]), np.array([np.nan, np.nan, speed])


def takeoff_setpoint(target_pos_ned_m: np.ndarray, params: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray, float]:
    """Takeoff: position setpoint at the target, climb limited to MPC_TKO_SPEED.

    Returns (pos_sp, vel_sp, vel_max_up_mps) to pass to ``PositionController.update``; the climb speed limit
    is what makes the vehicle rise at MPC_TKO_SPEED and then settle onto the target altitude.
    """
    target = _as_vec3(target_pos_ned_m, "target_pos_ned_m")
    speed = merged_params(POSITION_DEFAULTS, params)["MPC_TKO_SPEED"]
    return target, _NAN3.copy(), speed
