"""The emulated autopilot's attitude cascade: quaternion attitude P -> body-rate PID -> mixer.

Structure after PX4's mc_att_control (reduced attitude with a de-prioritised yaw, MC_YAW_WEIGHT) and
mc_rate_control (PID on body rates with the derivative on the measured angular acceleration, integrator
anti-windup from the allocator's per-axis saturation, an I term that fades for large errors). Everything runs
in one call at the autopilot rate (100 Hz here). Frames: world NED, body FRD, quaternions ``[w, x, y, z]``
rotating FRD vectors into NED (``q_frd_ned``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from flightcore.frames import euler_zyx_from_wxyz, wxyz_from_euler_zyx
from plant.autopilot import quat
from plant.autopilot.mixer import Mixer, MixerOutput
from plant.autopilot.param_values import merged_params
from plant.dynamics.airframe import Airframe

# Tuned for plant/airframes/default_quad.yaml (1.55 kg quad X, 0.21 m arms) at a 100 Hz loop; PX4 names and
# units (rates in deg/s, rate gains on PX4's normalised torque).
ATTITUDE_DEFAULTS: dict[str, float] = {
    "MC_ROLL_P": 6.5,
    "MC_PITCH_P": 6.5,
    "MC_YAW_P": 2.8,
    "MC_YAW_WEIGHT": 0.4,
    "MC_ROLLRATE_P": 0.18,
    "MC_ROLLRATE_I": 0.2,
    "MC_ROLLRATE_D": 0.003,
    "MC_ROLLRATE_K": 1.0,
    "MC_PITCHRATE_P": 0.18,
    "MC_PITCHRATE_I": 0.2,
    "MC_PITCHRATE_D": 0.003,
    "MC_PITCHRATE_K": 1.0,
    "MC_YAWRATE_P": 0.5,
    "MC_YAWRATE_I": 0.1,
    "MC_YAWRATE_D": 0.0,
    "MC_YAWRATE_K": 1.0,
    "MC_RR_INT_LIM": 0.3,
    "MC_PR_INT_LIM": 0.3,
    "MC_YR_INT_LIM": 0.3,
    "MC_ROLLRATE_MAX": 220.0,
    "MC_PITCHRATE_MAX": 220.0,
    "MC_YAWRATE_MAX": 200.0,
    "IMU_DGYRO_CUTOFF": 30.0,  # Hz, low-pass on the differentiated gyro that feeds the D term
}

# PX4 fades the rate integrator's gain to zero at this rate error (mc_rate_control).
_I_FADE_RADPS = math.radians(400.0)
_AXES = ("ROLL", "PITCH", "YAW")
_INT_LIM = ("MC_RR_INT_LIM", "MC_PR_INT_LIM", "MC_YR_INT_LIM")
_ATT_P = ("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P")


@dataclass(frozen=True)
class AttitudeOutput:
    """One step of the cascade (rates in rad/s FRD, torque normalised as the mixer's input)."""

    rate_sp_frd_radps: np.ndarray
    torque_norm_frd: np.ndarray
    motor_cmd: np.ndarray
    saturated: bool
    thrust_norm: float
    mixer: MixerOutput


def _finite(x: np.ndarray | float) -> bool:
    return bool(np.all(np.isfinite(x)))


class AttitudeController:
    """Attitude + rate loops and mixer of one vehicle; call ``update`` (or ``update_rates``) every dt_s."""

    def __init__(self, params: Mapping[str, float], airframe: Airframe, idle_thrust_frac: float | None = None) -> None:
        self.mixer = Mixer(airframe, idle_thrust_frac=idle_thrust_frac)
        self._hover_thrust = float(airframe.hover_thrust_norm)  # held if a setpoint's thrust is not finite
        self.nonfinite_count = 0  # inputs replaced by a safe command since construction
        self.set_params(params)
        self.reset()

    def set_params(self, params: Mapping[str, float]) -> None:
        """(Re)load gains, e.g. after a PARAM_SET; raises ValueError naming the bad parameter."""
        p = merged_params(ATTITUDE_DEFAULTS, params)
        for name in ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX", "IMU_DGYRO_CUTOFF"):
            if p[name] <= 0.0:
                raise ValueError(f"parameter {name}: must be > 0, got {p[name]}")
        for name in (*_ATT_P, *_INT_LIM):
            if p[name] < 0.0:
                raise ValueError(f"parameter {name}: must be >= 0, got {p[name]}")
        if not 0.0 <= p["MC_YAW_WEIGHT"] <= 1.0:
            raise ValueError(f"parameter MC_YAW_WEIGHT: must be in [0, 1], got {p['MC_YAW_WEIGHT']}")
        self.params = p
        self.yaw_weight = p["MC_YAW_WEIGHT"]
        att_p = np.array([p[n] for n in _ATT_P])
        # The yaw weight scales the yaw error down; dividing the gain keeps MC_YAW_P the small-error yaw gain.
        if self.yaw_weight > 1e-4:
            att_p[2] /= self.yaw_weight
        self.att_p = att_p
        k = np.array([p[f"MC_{a}RATE_K"] for a in _AXES])
        self.rate_p = k * np.array([p[f"MC_{a}RATE_P"] for a in _AXES])
        self.rate_i = k * np.array([p[f"MC_{a}RATE_I"] for a in _AXES])
        self.rate_d = k * np.array([p[f"MC_{a}RATE_D"] for a in _AXES])
        self.int_lim = np.array([p[n] for n in _INT_LIM])
        self.rate_max_radps = np.radians([p[f"MC_{a}RATE_MAX"] for a in _AXES])
        self.dgyro_cutoff_hz = p["IMU_DGYRO_CUTOFF"]

    def reset(self) -> None:
        """Forget integrators and filters (on arming, as PX4 does on takeoff)."""
        self.rate_int = np.zeros(3)
        self._omega_prev: np.ndarray | None = None
        self._ang_acc_frd = np.zeros(3)
        self._sat_pos = np.zeros(3, dtype=bool)
        self._sat_neg = np.zeros(3, dtype=bool)
        self._thrust_last = self._hover_thrust

    # -- attitude loop -------------------------------------------------------------------------------------

    def attitude_rate_setpoint(self, q_sp_frd_ned: np.ndarray, q_frd_ned: np.ndarray) -> np.ndarray:
        """Body-rate setpoint (rad/s FRD, rate-limited) from the attitude error.

        The desired attitude is first split into the tilt that aligns the thrust axis (full priority) and a
        rotation about that axis (the yaw error), which is scaled by MC_YAW_WEIGHT; the error of the remixed
        target is then used as 2 * imag(q_err), i.e. 2 sin(angle/2) times the axis.
        """
        q = quat.normalized(np.asarray(q_frd_ned, dtype=float))
        q_sp = quat.normalized(np.asarray(q_sp_frd_ned, dtype=float))
        # World-frame tilt taking the current thrust axis onto the desired one; if they are opposite the
        # reduced attitude is undefined and the full desired attitude is used.
        tilt = quat.from_two_vectors(quat.body_z(q), quat.body_z(q_sp))
        q_red = q_sp if tilt is None else quat.mul(tilt, q)
        q_mix = quat.mul(quat.conj(q_red), q_sp)  # rotation about body z only: the heading error
        if q_mix[0] < 0.0:
            q_mix = -q_mix
        yaw_err_rad = 2.0 * math.atan2(q_mix[3], q_mix[0])
        q_target = quat.mul(q_red, quat.about_z(self.yaw_weight * yaw_err_rad))
        q_err = quat.mul(quat.conj(q), q_target)
        err = 2.0 * q_err[1:] * (1.0 if q_err[0] >= 0.0 else -1.0)
        return np.clip(self.att_p * err, -self.rate_max_radps, self.rate_max_radps)

    def update(
        self,
        q_sp_frd_ned: np.ndarray,
        thrust_norm: float,
        q_frd_ned: np.ndarray,
        omega_frd_radps: np.ndarray,
        dt_s: float,
        landed: bool = False,
    ) -> AttitudeOutput:
        """One 100 Hz step of the whole cascade. Non-finite input never reaches the motors: a bad setpoint
        becomes level at the current heading, a bad thrust holds the last good one, a bad measurement gives a
        zero-torque command; each such step is counted in ``nonfinite_count``."""
        q = np.asarray(q_frd_ned, dtype=float).reshape(-1)
        omega = np.asarray(omega_frd_radps, dtype=float).reshape(-1)
        if not self._measurement_ok(q, omega, dt_s):
            return self._zero_torque(thrust_norm)
        q_sp = np.asarray(q_sp_frd_ned, dtype=float).reshape(-1)
        if q_sp.shape != (4,) or not _finite(q_sp) or np.linalg.norm(q_sp) < 1e-6:
            self.nonfinite_count += 1
            q_sp = wxyz_from_euler_zyx(0.0, 0.0, float(euler_zyx_from_wxyz(q)[2]))
        rate_sp = self.attitude_rate_setpoint(q_sp, q)
        return self._rate_step(rate_sp, thrust_norm, omega, dt_s, landed)

    def _measurement_ok(self, q: np.ndarray, omega: np.ndarray, dt_s: float) -> bool:
        ok = (
            q.shape == (4,)
            and omega.shape == (3,)
            and _finite(q)
            and _finite(omega)
            and np.linalg.norm(q) > 1e-6
            and math.isfinite(dt_s)
            and dt_s > 0.0
        )
        if not ok:
            self.nonfinite_count += 1
        return ok

    # -- rate loop ---------------------------------------------------------------------------------------

    def update_rates(
        self,
        rate_sp_frd_radps: np.ndarray,
        thrust_norm: float,
        omega_frd_radps: np.ndarray,
        dt_s: float,
        landed: bool = False,
    ) -> AttitudeOutput:
        """Rate loop + mixer only (PX4 ACRO / offboard body rates); rates are clipped to MC_*RATE_MAX."""
        omega = np.asarray(omega_frd_radps, dtype=float).reshape(-1)
        if omega.shape != (3,) or not _finite(omega) or not (math.isfinite(dt_s) and dt_s > 0.0):
            self.nonfinite_count += 1
            return self._zero_torque(thrust_norm)
        rate_sp = np.asarray(rate_sp_frd_radps, dtype=float).reshape(-1)
        if rate_sp.shape != (3,) or not _finite(rate_sp):
            self.nonfinite_count += 1
            rate_sp = np.zeros(3)
        rate_sp = np.clip(rate_sp, -self.rate_max_radps, self.rate_max_radps)
        return self._rate_step(rate_sp, thrust_norm, omega, dt_s, landed)

    def _thrust(self, thrust_norm: float) -> float:
        try:
            thrust = float(thrust_norm)
        except (TypeError, ValueError):
            thrust = math.nan
        if not math.isfinite(thrust):
            self.nonfinite_count += 1
            return self._thrust_last
        self._thrust_last = min(max(thrust, 0.0), 1.0)
        return self._thrust_last

    def _rate_step(
        self, rate_sp: np.ndarray, thrust_norm: float, omega: np.ndarray, dt_s: float, landed: bool
    ) -> AttitudeOutput:
        thrust = self._thrust(thrust_norm)
        # Angular acceleration: differentiated gyro through a first-order low-pass (PX4 IMU_DGYRO_CUTOFF).
        if self._omega_prev is not None:
            raw = (omega - self._omega_prev) / dt_s
            alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * self.dgyro_cutoff_hz))
            self._ang_acc_frd = self._ang_acc_frd + alpha * (raw - self._ang_acc_frd)
        self._omega_prev = omega.copy()

        rate_err = rate_sp - omega
        torque = self.rate_p * rate_err + self.rate_int - self.rate_d * self._ang_acc_frd
        if not landed:
            self._integrate(rate_err, dt_s)
        out = self.mixer.mix(thrust, torque)
        self._sat_pos = out.sat_positive_frd
        self._sat_neg = out.sat_negative_frd
        return AttitudeOutput(
            rate_sp_frd_radps=rate_sp,
            torque_norm_frd=torque,
            motor_cmd=out.motor_cmd,
            saturated=out.saturated,
            thrust_norm=thrust,
            mixer=out,
        )

    def _integrate(self, rate_err: np.ndarray, dt_s: float) -> None:
        """Integrator that never winds further into a saturation the mixer reported on the last step."""
        err = rate_err.copy()
        err[self._sat_pos] = np.minimum(err[self._sat_pos], 0.0)
        err[self._sat_neg] = np.maximum(err[self._sat_neg], 0.0)
        fade = np.maximum(0.0, 1.0 - (err / _I_FADE_RADPS) ** 2)
        new_int = self.rate_int + fade * self.rate_i * err * dt_s
        if _finite(new_int):
            self.rate_int = np.clip(new_int, -self.int_lim, self.int_lim)

    def _zero_torque(self, thrust_norm: float) -> AttitudeOutput:
        thrust = self._thrust(thrust_norm)
        out = self.mixer.mix(thrust, np.zeros(3))
        return AttitudeOutput(
            rate_sp_frd_radps=np.zeros(3),
            torque_norm_frd=np.zeros(3),
            motor_cmd=out.motor_cmd,
            saturated=out.saturated,
            thrust_norm=thrust,
            mixer=out,
        )
