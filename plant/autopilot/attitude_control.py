"""The emulated autopilot's attitude cascade: quaternion attitude P -> body-rate PID -> mixer.

Structure after PX4's mc_att_control (reduced attitude with a de-prioritised yaw, MC_YAW_WEIGHT) and
mc_rate_control (PID on body rates with the derivative on the measured angular acceleration, integrator
anti-windup from the allocator's per-axis saturation, an I term that fades for large errors). Everything runs
in one call at the autopilot rate (100 Hz here). Frames: world NED, body FRD, quaternions ``[w, x, y, z]``
rotating FRD vectors into NED (``q_frd_ned``).

The numeric core of one step (attitude P, rate PID with its filter and integrator state, the mixer) is one
CasADi expression compiled to C by ``flightcore.codegen``, with the loop's state as an explicit vector in and out;
this class keeps the state, sanitises the inputs and wraps the result, so one step costs a few microseconds.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from typing import NamedTuple

import casadi as ca
import numpy as np

from flightcore import codegen
from plant.autopilot import mixer as mixer_mod
from plant.autopilot import quat
from plant.autopilot.mixer import Mixer, MixerOutput, output_from_vector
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

# Layout of the compiled step's vectors.
_N_U = 18  # q_sp (4), q (4), omega (3), rate_sp for rate mode (3), thrust, dt, landed, rate mode
_N_STATE = 17  # rate integrator (3), previous omega (3), filtered angular acceleration (3), mixer sat +/- (3 + 3),
# has a previous omega, last good thrust
_N_P = 20  # attitude P (3, yaw already divided by the weight), rate max (3), yaw weight, rate P, I, D (9),
# integrator limits (3), D-term cutoff (Hz)
_IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)
_F64 = np.dtype(np.float64)
_NAN4 = [math.nan] * 4


class AttitudeOutput(NamedTuple):
    """One step of the cascade (rates in rad/s FRD, torque normalised as the mixer's input)."""

    rate_sp_frd_radps: np.ndarray
    torque_norm_frd: np.ndarray
    motor_cmd: np.ndarray
    saturated: bool
    thrust_norm: float
    mixer_outputs: np.ndarray  # the allocation, laid out as ``mixer.n_mixer_outputs``

    @property
    def mixer(self) -> MixerOutput:
        return output_from_vector(self.mixer_outputs, mixer_mod.n_rotors_of_outputs(len(self.mixer_outputs)))


def rate_setpoint_expression(q_sp: ca.SX, q: ca.SX, att_p: ca.SX, rate_max: ca.SX, yaw_weight: ca.SX) -> ca.SX:
    """Body-rate setpoint (rad/s FRD, rate-limited) from the attitude error, as SX.

    The desired attitude is first split into the tilt that aligns the thrust axis (full priority) and a
    rotation about that axis (the yaw error), which is scaled by MC_YAW_WEIGHT; the error of the remixed
    target is then used as 2 * imag(q_err), i.e. 2 sin(angle/2) times the axis.
    """
    q = quat.normalized(q)
    q_sp = quat.normalized(q_sp)
    # World-frame tilt taking the current thrust axis onto the desired one; if they are opposite the
    # reduced attitude is undefined and the full desired attitude is used.
    tilt, opposite = quat.tilt_between(quat.body_z(q), quat.body_z(q_sp))
    q_red = quat.select(opposite, q_sp, quat.mul(tilt, q))
    q_mix = quat.mul(quat.conj(q_red), q_sp)  # rotation about body z only: the heading error
    q_mix = quat.select(q_mix[0] < 0.0, -q_mix, q_mix)
    yaw_err_rad = 2.0 * ca.atan2(q_mix[3], q_mix[0])
    q_target = quat.mul(q_red, quat.about_z(yaw_weight * yaw_err_rad))
    q_err = quat.mul(quat.conj(q), q_target)
    err = 2.0 * q_err[1:4] * quat.select(q_err[0] >= 0.0, 1.0, -1.0)
    return ca.fmin(ca.fmax(att_p * err, -rate_max), rate_max)


def _step_function_name(n_rotors: int) -> str:
    return f"ap_att_n{n_rotors}"


def build_step_function(n_rotors: int) -> ca.Function:
    """(u, state, p, mixer p) -> (out, state_next): one 100 Hz step of attitude P -> rate PID -> mixer.

    out = [rate setpoint (3), torque (3), the mixer's outputs (``mixer.n_mixer_outputs``), thrust used,
    flags (3)]. Non-finite input never reaches the motors: a bad measurement (attitude, gyro, dt) gives a
    zero-torque command and leaves the state alone, a bad attitude setpoint becomes level at the current
    heading, a bad rate setpoint zero, a bad thrust the last good one; each raises its flag.
    """
    u = ca.SX.sym("u", _N_U)
    x = ca.SX.sym("state", _N_STATE)
    p = ca.SX.sym("p", _N_P)
    pm = ca.SX.sym("pm", mixer_mod.n_mixer_params(n_rotors))
    q_sp, q, omega, rate_sp_in = u[0:4], u[4:8], u[8:11], u[11:14]
    thrust_in, dt, landed, rate_mode = u[14], u[15], u[16], u[17] > 0.5
    rate_int, omega_prev, ang_acc, sat_pos, sat_neg = x[0:3], x[3:6], x[6:9], x[9:12], x[12:15]
    has_prev, thrust_last = x[15], x[16]
    att_p, rate_max, yaw_weight = p[0:3], p[3:6], p[6]
    rate_p, rate_i, rate_d, int_lim, cutoff_hz = p[7:10], p[10:13], p[13:16], p[16:19], p[19]

    measured = ca.logic_and(ca.logic_and(quat.all_finite(ca.vertcat(q, omega, dt)), ca.norm_2(q) > 1e-6), dt > 0.0)
    setpoint_q_ok = ca.logic_and(quat.all_finite(q_sp), ca.norm_2(q_sp) >= 1e-6)
    rates_ok = quat.all_finite(rate_sp_in)
    thrust_ok = quat.all_finite(thrust_in)
    thrust = ca.if_else(thrust_ok, ca.fmin(ca.fmax(thrust_in, 0.0), 1.0), thrust_last)

    q_level = quat.about_z(quat.yaw_rad(q))  # a bad setpoint: level at the current heading
    from_attitude = rate_setpoint_expression(ca.if_else(setpoint_q_ok, q_sp, q_level), q, att_p, rate_max, yaw_weight)
    from_rates = ca.if_else(rates_ok, ca.fmin(ca.fmax(rate_sp_in, -rate_max), rate_max), 0.0)
    rate_sp = ca.if_else(rate_mode, from_rates, from_attitude)
    # Angular acceleration: differentiated gyro through a first-order low-pass (PX4 IMU_DGYRO_CUTOFF).
    alpha = dt / (dt + 1.0 / (2.0 * math.pi * cutoff_hz))
    ang_acc_next = ca.if_else(has_prev > 0.5, ang_acc + alpha * ((omega - omega_prev) / dt - ang_acc), ang_acc)
    rate_err = rate_sp - omega
    torque = rate_p * rate_err + rate_int - rate_d * ang_acc_next
    # Integrator that never winds further into a saturation the mixer reported on the last step.
    err = ca.if_else(sat_pos > 0.5, ca.fmin(rate_err, 0.0), rate_err)
    err = ca.if_else(sat_neg > 0.5, ca.fmax(err, 0.0), err)
    fade = ca.fmax(0.0, 1.0 - (err / _I_FADE_RADPS) ** 2)
    new_int = rate_int + fade * rate_i * err * dt
    keep = ca.logic_or(landed > 0.5, ca.logic_not(quat.all_finite(new_int)))
    rate_int_next = ca.if_else(keep, rate_int, ca.fmin(ca.fmax(new_int, -int_lim), int_lim))

    torque = ca.if_else(measured, torque, 0.0)
    rate_sp = ca.if_else(measured, rate_sp, 0.0)
    mixed = mixer_mod.mix_expression(thrust, torque, pm, n_rotors)
    n = n_rotors
    loop_next = ca.vertcat(rate_int_next, omega, ang_acc_next, mixed[2 * n + 4 : 2 * n + 10], 1.0)
    x_next = ca.vertcat(ca.if_else(measured, loop_next, x[0:16]), thrust)
    bad_setpoint = ca.logic_and(measured, ca.logic_not(ca.if_else(rate_mode, rates_ok, setpoint_q_ok)))
    flags = ca.vertcat(ca.logic_not(measured), bad_setpoint, ca.logic_not(thrust_ok))
    out = ca.vertcat(rate_sp, torque, mixed, thrust, flags)
    return ca.Function(_step_function_name(n), [u, x, p, pm], [out, x_next], ["u", "state", "p", "pm"],
                       ["out", "state_next"])


def step_function(n_rotors: int) -> ca.Function:
    """The compiled step for ``n_rotors`` (CasADi VM without a compiler)."""
    return codegen.load_function(
        _step_function_name(n_rotors),
        lambda: build_step_function(n_rotors),
        sources=[__file__, mixer_mod.__file__, quat.__file__],
        extra=str(n_rotors),
    )


class AttitudeController:
    """Attitude + rate loops and mixer of one vehicle; call ``update`` (or ``update_rates``) every dt_s."""

    def __init__(self, params: Mapping[str, float], airframe: Airframe, idle_thrust_frac: float | None = None) -> None:
        self.mixer = Mixer(airframe, idle_thrust_frac=idle_thrust_frac)
        self._n = self.mixer.n_rotors
        self._mix_end = 6 + mixer_mod.n_mixer_outputs(self._n)
        self._hover_thrust = float(airframe.hover_thrust_norm)  # held if a setpoint's thrust is not finite
        self.nonfinite_count = 0  # inputs replaced by a safe command since construction
        self._p = np.zeros(_N_P)
        self._state = np.zeros(_N_STATE)
        fun = step_function(self._n)
        self._fn = codegen.Bound(fun, [None, self._state, self._p, self.mixer.params_vector])
        self._u, self._out, self._state_next = self._fn.args[0], self._fn.res[0], self._fn.res[1]
        # memoryviews of the same buffers: copying one into the other costs a fifth of numpy's slice assignment
        self._state_mv, self._state_next_mv = memoryview(self._state), memoryview(self._state_next)
        self._u_mv, self._u_pack = memoryview(self._u), struct.Struct(f"={self._u.size}d").pack_into
        # A second binding for ``attitude_rate_setpoint``: same parameters, its own state, no side effects.
        self._probe = codegen.Bound(fun, [None, None, self._p, self.mixer.params_vector])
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
        self._p[:] = np.concatenate([
            att_p, self.rate_max_radps, [self.yaw_weight], self.rate_p, self.rate_i, self.rate_d, self.int_lim,
            [self.dgyro_cutoff_hz],
        ])

    def reset(self) -> None:
        """Forget integrators and filters (on arming, as PX4 does on takeoff)."""
        self._state[:] = 0.0
        self._state[16] = self._hover_thrust  # held if the first setpoint's thrust is not finite

    @property
    def rate_int(self) -> np.ndarray:
        """The rate integrator (normalised torque per axis)."""
        return self._state[0:3].copy()

    # -- attitude loop -------------------------------------------------------------------------------------

    def attitude_rate_setpoint(self, q_sp_frd_ned: np.ndarray, q_frd_ned: np.ndarray) -> np.ndarray:
        """Body-rate setpoint (rad/s FRD, rate-limited) from the attitude error (see rate_setpoint_expression);
        no state changes."""
        q_sp, q = quat.floats(q_sp_frd_ned, 4), quat.floats(q_frd_ned, 4)
        if q_sp is None or q is None:
            raise ValueError("q_sp_frd_ned, q_frd_ned: need 4 components each")
        u = self._probe.args[0]
        u[:] = [*q_sp, *q, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.01, 0.0, 0.0]
        self._probe.eval()
        return self._probe.res[0][0:3].copy()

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
        self.fill(q_sp_frd_ned, thrust_norm, q_frd_ned, omega_frd_radps, dt_s, landed)
        return self._step()

    def fill(self, q_sp_frd_ned: np.ndarray, thrust_norm: float, q_frd_ned: np.ndarray, omega_frd_radps: np.ndarray,
             dt_s: float, landed: bool = False) -> None:
        """``update``'s inputs into the native call's input buffer, nothing else changed."""
        tail = self.tail(thrust_norm, dt_s, landed)
        if not self._fill(q_sp_frd_ned, q_frd_ned, omega_frd_radps, tail):
            q_sp, q, omega = quat.floats(q_sp_frd_ned, 4), quat.floats(q_frd_ned, 4), quat.floats(omega_frd_radps, 3)
            self._u[:] = [*(q_sp or _NAN4), *(q or _NAN4), *(omega or _NAN4[:3]), *tail]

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
        omega, rate_sp = quat.floats(omega_frd_radps, 3), quat.floats(rate_sp_frd_radps, 3)
        self._u[:] = [*_IDENTITY_Q, *_IDENTITY_Q, *(omega or _NAN4[:3]), *(rate_sp or _NAN4[:3]),
                      quat.number(thrust_norm), quat.number(dt_s), 1.0 if landed else 0.0, 1.0]
        return self._step()

    @staticmethod
    def tail(thrust_norm: float, dt_s: float, landed: bool = False) -> tuple[float, ...]:
        """The input's entries after q_sp, q and omega in attitude mode: rate setpoint (unused), thrust, dt,
        landed, mode."""
        return (0.0, 0.0, 0.0, quat.number(thrust_norm), quat.number(dt_s), 1.0 if landed else 0.0, 0.0)

    def _fill(self, q_sp: object, q: object, omega: object, tail: tuple[float, ...]) -> bool:
        """Inputs straight into the native call's buffer when they are plain arrays (the 100 Hz case)."""
        if not (type(q_sp) is np.ndarray and type(q) is np.ndarray and type(omega) is np.ndarray
                and q_sp.shape == (4,) and q.shape == (4,) and omega.shape == (3,)):
            return False
        if q_sp.dtype is _F64 and q.dtype is _F64 and omega.dtype is _F64:  # Python floats straight into memory
            self._u_pack(self._u_mv, 0, *q_sp.tolist(), *q.tolist(), *omega.tolist(), *tail)
            return True
        try:
            np.concatenate((q_sp, q, omega, tail), out=self._u)
        except (TypeError, ValueError):  # e.g. complex or object arrays: the general path decides
            return False
        return True

    def _step(self) -> AttitudeOutput:
        self._fn.eval()
        return self.finish()

    @property
    def buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(input, state, parameters, mixer parameters, output, next state) arrays of the native call, for a
        fused caller (plant.autopilot.cascade) that writes ``output`` and ``next state`` itself before ``finish``."""
        return self._u, self._state, self._p, self.mixer.params_vector, self._out, self._state_next

    def finish(self) -> AttitudeOutput:
        """After the native call wrote the outputs: the state moved on, the step's result."""
        self._state_mv[:] = self._state_next_mv
        r = self._out.copy()
        n, end = self._n, self._mix_end  # out: rate_sp, torque, mixer outputs (6 .. end), thrust used, 3 flags
        saturated, thrust, f0, f1, f2 = r[end - 1 :].tolist()  # Python floats: numpy scalars are slow to test
        flags = f0 + f1 + f2
        if flags:
            self.nonfinite_count += round(flags)
        return AttitudeOutput(r[0:3], r[3:6], r[6 + n : 6 + 2 * n], saturated > 0.5, thrust, r[6:end])
