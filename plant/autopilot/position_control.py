"""The emulated autopilot's position loop (Hold, Land, Takeoff, offboard position/velocity), after PX4's
mc_pos_control: P on position -> velocity setpoint (+ feed-forward), PID on velocity -> acceleration
setpoint -> thrust vector (tilt limit, vertical priority) -> attitude quaternion + collective thrust.

World NED, body FRD, quaternion ``[w, x, y, z]`` FRD -> NED. Normalised thrust is the linear map of
docs/architecture.md, so ``MPC_THR_HOVER`` converts accelerations to thrust. Setpoints follow PX4's
trajectory-setpoint semantics: a NaN position component means "velocity control on that axis".
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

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


class PositionOutput(NamedTuple):
    q_sp_frd_ned: np.ndarray
    thrust_norm: float


def _as_vec3(x: object, name: str) -> np.ndarray:
    v = np.asarray(x, dtype=float).reshape(-1)
    if v.shape != (3,):
        raise ValueError(f"{name}: must have 3 components, got shape {v.shape}")
    return v


def attitude_from_thrust(thrust_ned: np.ndarray, yaw_sp_rad: float) -> np.ndarray:
    """Attitude whose body -z points along ``thrust_ned`` with the nose towards ``yaw_sp_rad``.

    Body x is the desired heading projected into the plane normal to the thrust (y_c x z_b), as PX4's
    bodyzToAttitude; a zero thrust vector gives level.
    """
    body_z = -np.asarray(thrust_ned, dtype=float)
    norm = float(np.linalg.norm(body_z))
    body_z = np.array([0.0, 0.0, 1.0]) if norm < 1e-9 else body_z / norm
    y_c = np.array([-math.sin(yaw_sp_rad), math.cos(yaw_sp_rad), 0.0])
    body_x = quat.cross(y_c, body_z)
    if body_z[2] < 0.0:
        body_x = -body_x  # keep the nose forward when upside down
    if np.linalg.norm(body_x) < 1e-9:
        body_x = np.array([0.0, 0.0, 1.0])  # thrust horizontal: heading undefined
    body_x /= np.linalg.norm(body_x)
    body_y = quat.cross(body_z, body_x)
    return quat.from_matrix(np.column_stack([body_x, body_y, body_z]))


def limit_tilt(body_z: np.ndarray, max_tilt_rad: float) -> np.ndarray:
    """Rotate the unit vector ``body_z`` towards NED +z until it is within ``max_tilt_rad`` of it."""
    down = np.array([0.0, 0.0, 1.0])
    cos_t = float(np.clip(np.dot(body_z, down), -1.0, 1.0))
    if math.acos(cos_t) <= max_tilt_rad:
        return body_z
    horiz = body_z - cos_t * down
    h = float(np.linalg.norm(horiz))
    horiz = np.array([1.0, 0.0, 0.0]) if h < 1e-9 else horiz / h
    return math.cos(max_tilt_rad) * down + math.sin(max_tilt_rad) * horiz


class PositionController:
    """Position/velocity -> attitude + thrust; call ``update`` every dt_s (100 Hz)."""

    def __init__(self, params: Mapping[str, float]) -> None:
        self.nonfinite_count = 0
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

    def reset(self, yaw_rad: float = 0.0) -> None:
        """Forget integrators and filters (mode change); ``yaw_rad`` is held until a yaw setpoint comes."""
        self.vel_int = np.zeros(3)
        self._vel_prev: np.ndarray | None = None
        self._vel_dot = np.zeros(3)
        self._yaw_sp = float(yaw_rad) if math.isfinite(yaw_rad) else 0.0
        self.vel_sp_ned_mps = np.zeros(3)
        self.acc_sp_ned_mps2 = np.zeros(3)
        self.thrust_sp_ned = np.array([0.0, 0.0, -self.hover_thrust])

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
        pos_sp = _as_vec3(pos_sp_ned_m, "pos_sp_ned_m")
        vel_ff = _as_vec3(vel_sp_ned_mps, "vel_sp_ned_mps")
        pos = _as_vec3(pos_ned_m, "pos_ned_m")
        vel = _as_vec3(vel_ned_mps, "vel_ned_mps")
        if np.any(np.isinf(pos_sp)) or np.any(np.isinf(vel_ff)):
            raise ValueError("pos_sp_ned_m / vel_sp_ned_mps: infinite components (use NaN for 'not set')")
        if yaw_sp_rad is not None and math.isfinite(yaw_sp_rad):
            self._yaw_sp = float(yaw_sp_rad)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and math.isfinite(dt_s) and dt_s > 0.0):
            self.nonfinite_count += 1
            return PositionOutput(attitude_from_thrust(np.array([0.0, 0.0, -1.0]), self._yaw_sp), self.hover_thrust)

        up_max = self.params["MPC_Z_VEL_MAX_UP"] if vel_max_up_mps is None else float(vel_max_up_mps)
        vel_sp = self._velocity_setpoint(pos_sp, vel_ff, pos, up_max)
        self.vel_sp_ned_mps = vel_sp

        # Velocity derivative on the measurement, low-passed (PX4 MPC_VELD_LP).
        if self._vel_prev is not None:
            alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * self.params["MPC_VELD_LP"]))
            self._vel_dot += alpha * ((vel - self._vel_prev) / dt_s - self._vel_dot)
        self._vel_prev = vel.copy()

        vel_err = vel_sp - vel
        acc_sp = self.vel_p * vel_err + self.vel_int - self.vel_d * self._vel_dot
        self.acc_sp_ned_mps2 = acc_sp
        thr = self._thrust_from_acceleration(acc_sp)
        if not landed:
            self._integrate(vel_err, acc_sp, thr, dt_s)
        self.thrust_sp_ned = thr
        return PositionOutput(attitude_from_thrust(thr, self._yaw_sp), float(np.linalg.norm(thr)))

    def _velocity_setpoint(self, pos_sp: np.ndarray, vel_ff: np.ndarray, pos: np.ndarray, up_max: float) -> np.ndarray:
        vel_from_pos = np.where(np.isnan(pos_sp), 0.0, self.pos_p * (pos_sp - pos))
        ff = np.where(np.isnan(vel_ff), 0.0, vel_ff)
        # Horizontal limit favours the part that closes the position error over the feed-forward (PX4).
        xy_max = self.params["MPC_XY_VEL_MAX"]
        p_xy, ff_xy = vel_from_pos[:2], ff[:2]
        p_norm = float(np.linalg.norm(p_xy))
        if p_norm >= xy_max:
            vel_xy = p_xy / p_norm * xy_max
        else:
            # Largest s in [0, 1] with |p + s ff| <= xy_max.
            a = float(ff_xy @ ff_xy)
            s = 1.0
            if a > 0.0 and float(np.linalg.norm(p_xy + ff_xy)) > xy_max:
                b = float(p_xy @ ff_xy)
                c = p_norm**2 - xy_max**2
                s = (-b + math.sqrt(max(b * b - a * c, 0.0))) / a
            vel_xy = p_xy + s * ff_xy
        vel_z = float(np.clip(vel_from_pos[2] + ff[2], -up_max, self.params["MPC_Z_VEL_MAX_DN"]))
        return np.array([vel_xy[0], vel_xy[1], vel_z])

    def _thrust_from_acceleration(self, acc_sp: np.ndarray) -> np.ndarray:
        """Acceleration setpoint (NED) -> thrust vector (NED, normalised), tilt and thrust limited."""
        body_z = np.array([-acc_sp[0], -acc_sp[1], GRAVITY_MPS2 - acc_sp[2]])
        n = float(np.linalg.norm(body_z))
        body_z = np.array([0.0, 0.0, 1.0]) if n < 1e-9 else body_z / n
        body_z = limit_tilt(body_z, self.tilt_max_rad)
        # Vertical thrust that gives acc_sp[2] under the linear thrust map, projected on the tilted axis.
        thrust_z = acc_sp[2] * (self.hover_thrust / GRAVITY_MPS2) - self.hover_thrust
        collective = min(thrust_z / max(body_z[2], 1e-3), -self.thr_min)
        thr = body_z * collective
        # Vertical priority with a horizontal margin (MPC_THR_XY_MARG), then horizontal gets what is left.
        xy_norm = float(np.linalg.norm(thr[:2]))
        margin = min(xy_norm, self.params["MPC_THR_XY_MARG"])
        thr[2] = max(thr[2], -math.sqrt(max(self.thr_max**2 - margin**2, 0.0)))
        xy_max = math.sqrt(max(self.thr_max**2 - thr[2] ** 2, 0.0))
        if xy_norm > xy_max:
            thr[:2] *= xy_max / xy_norm
        return thr

    def _integrate(self, vel_err: np.ndarray, acc_sp: np.ndarray, thr: np.ndarray, dt_s: float) -> None:
        err = vel_err.copy()
        # Vertical: stop integrating into the thrust limit that is already hit.
        if (thr[2] >= -self.thr_min and err[2] >= 0.0) or (thr[2] <= -self.thr_max and err[2] <= 0.0):
            err[2] = 0.0
        # Horizontal: tracking anti-windup towards what the limited thrust actually produces (PX4, Rundqwist).
        acc_xy_produced = thr[:2] * (GRAVITY_MPS2 / self.hover_thrust)
        acc_xy = acc_sp[:2]
        limited = acc_xy_produced if acc_xy @ acc_xy > acc_xy_produced @ acc_xy_produced else acc_xy
        if self.vel_p[0] > 0.0:
            err[:2] -= (2.0 / self.vel_p[0]) * (acc_xy - limited)
        err = np.where(np.isfinite(err), err, 0.0)
        self.vel_int += self.vel_i * err * dt_s
        self.vel_int[2] = float(np.clip(self.vel_int[2], -GRAVITY_MPS2, GRAVITY_MPS2))


def hold_setpoint(hold_pos_ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hold: position control on all axes, no feed-forward."""
    return _as_vec3(hold_pos_ned_m, "hold_pos_ned_m"), np.full(3, np.nan)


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
    return target, np.full(3, np.nan), speed
