"""Control allocation for the emulated autopilot, modelled on PX4's control_allocator (multicopter).

Inputs are normalised like PX4's ``vehicle_torque_setpoint`` / ``vehicle_thrust_setpoint``:

* ``thrust_norm`` in [0, 1]: collective thrust as a fraction of the airframe's ``max_thrust_n`` (the
  documented linear thrust map ``thrust_n = thrust_norm * max_thrust_n``). Collective alone gives every rotor
  the thrust fraction ``f_i = thrust_norm``.
* ``torque_norm_frd`` in about [-1, 1] per body FRD axis, scaled as PX4 scales its pseudo-inverse mix: roll
  and pitch share one scale (for a quad X, 1.0 moves each rotor's thrust fraction by +-1/sqrt(2)), yaw is
  scaled so the largest rotor entry is 1. ``Mixer.torque_scale_nm`` gives N m per unit.

Rotor thrust fractions ``f_i`` are turned into motor commands ``u_i = sqrt(f_i)`` because the rotor speed
setpoint is ``u * omega_max`` and thrust grows with speed squared (PX4 ``THR_MDL_FAC = 1``).

Saturation follows the priority of PX4's sequential desaturation with roll/pitch air-mode: roll and pitch keep
their authority first (scaled down only if the differential alone does not fit), the collective is shifted
to make room for them, and yaw gets what headroom is left. Outputs never leave [idle, 1].

The allocation is one CasADi expression (``mix_expression``) compiled to C by ``flightcore.codegen``; the attitude
cascade inlines the same expression into its own function, so both allocate identically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from flightcore import codegen
from plant.dynamics.airframe import Airframe

_ROLL, _PITCH, _YAW, _THRUST = 0, 1, 2, 3


@dataclass(frozen=True)
class MixerOutput:
    """One allocation: what goes to the motors and how far the request had to be cut."""

    motor_cmd: np.ndarray  # (n,) in [0, 1]: rotor speed setpoint / omega_max
    saturated: bool  # any axis could not be produced as requested
    rotor_thrust_frac: np.ndarray  # (n,) thrust of each rotor / its max thrust
    torque_achieved_norm_frd: np.ndarray  # (3,) normalised torque actually allocated
    thrust_achieved_norm: float
    # Per-axis direction of the shortfall, as PX4's control_allocator_status, for the rate loop's anti-windup:
    # sat_positive[i] means more positive torque on axis i was asked for than could be given.
    sat_positive_frd: np.ndarray  # (3,) bool
    sat_negative_frd: np.ndarray  # (3,) bool


def effectiveness_matrix(airframe: Airframe) -> np.ndarray:
    """Effectiveness (4 x n) per unit rotor thrust fraction f_i: [roll, pitch, yaw] torque in N m (FRD), then
    collective thrust as a fraction of the airframe's total max thrust.

    Built from ``Airframe.allocation_matrix`` (the one geometry the dynamics also use), only rescaled from
    rotor newtons to thrust fractions and reordered to PX4's [roll, pitch, yaw, thrust] axis order.
    """
    alloc_n = np.asarray(airframe.allocation_matrix(), dtype=float)  # [T, roll, pitch, yaw] per rotor newton
    rotor_max_n = float(airframe.rotor_thrust_max_n)
    eff = np.empty_like(alloc_n)
    eff[_ROLL] = alloc_n[1] * rotor_max_n
    eff[_PITCH] = alloc_n[2] * rotor_max_n
    eff[_YAW] = alloc_n[3] * rotor_max_n
    eff[_THRUST] = alloc_n[0] * rotor_max_n / float(airframe.max_thrust_n)
    if not np.all(np.isfinite(eff)):
        raise ValueError(f"airframe {airframe.name}: non-finite allocation matrix")
    return eff


SAT_TOL = 1e-4  # shortfall below this is rounding, not saturation


def n_mixer_params(n_rotors: int) -> int:
    """Mixer parameter vector: normalised mix matrix (n x 4, row-major), its pseudo-inverse (4 x n), idle."""
    return 8 * n_rotors + 1


def n_mixer_outputs(n_rotors: int) -> int:
    """[rotor thrust fractions (n), motor commands (n), achieved roll, pitch, yaw, thrust (4),
    saturated positive (3), saturated negative (3), saturated (1)]."""
    return 2 * n_rotors + 11


def n_rotors_of_outputs(n_outputs: int) -> int:
    return (n_outputs - 11) // 2


def _desaturation_gain(direction: ca.SX, frac: ca.SX, lo: ca.SX, hi: ca.SX) -> ca.SX:
    """Signed multiple of ``direction`` that brings the outputs back inside [lo, hi] as far as it can.

    The largest corrections needed in each sense are summed, so a vector saturated on one side only moves
    fully back inside, and one saturated on both sides settles between the two (as PX4's desaturation gain).
    """
    usable = ca.fabs(direction) > 1e-9
    safe = ca.if_else(usable, direction, 1.0)
    k = ca.if_else(ca.logic_and(usable, frac < lo), (lo - frac) / safe, 0.0) + ca.if_else(
        ca.logic_and(usable, frac > hi), (hi - frac) / safe, 0.0
    )
    return ca.fmin(ca.mmin(k), 0.0) + ca.fmax(ca.mmax(k), 0.0)


def mix_expression(thrust_norm: Any, torque_norm_frd: ca.SX, p: ca.SX, n_rotors: int) -> ca.SX:
    """The allocation as an SX column laid out as ``n_mixer_outputs``; ``p`` as ``n_mixer_params``."""
    n = n_rotors
    m = ca.reshape(p[0 : 4 * n], 4, n).T  # n x 4: roll, pitch, yaw, thrust columns
    eff_norm = ca.reshape(p[4 * n : 8 * n], n, 4).T  # 4 x n
    lo, hi = p[8 * n], 1.0
    thrust = ca.fmin(ca.fmax(thrust_norm, 0.0), 1.0)
    torque = torque_norm_frd

    # 1. Roll/pitch differential; shrink it only if its spread alone exceeds the output range.
    rp = m[:, _ROLL] * torque[_ROLL] + m[:, _PITCH] * torque[_PITCH]
    spread = ca.mmax(rp) - ca.mmin(rp)
    rp = ca.if_else(spread > hi - lo, rp * ((hi - lo) / ca.if_else(spread > 0.0, spread, 1.0)), rp)
    # 2. Collective, shifted (up or down) to make room for roll/pitch.
    frac = rp + m[:, _THRUST] * ca.fmax(thrust, lo)
    for factor in (1.0, 0.5):
        frac = frac + factor * _desaturation_gain(m[:, _THRUST], frac, lo, hi) * m[:, _THRUST]
    # 3. Yaw, cut to the headroom that remains (never reversed, never beyond the request).
    yaw = m[:, _YAW] * torque[_YAW]
    with_yaw = frac + yaw
    k = 1.0 + _desaturation_gain(yaw, with_yaw, lo, hi)
    with_yaw = ca.if_else(k < 1.0, frac + ca.fmax(k, 0.0) * yaw, with_yaw)
    frac = ca.fmin(ca.fmax(with_yaw, lo), hi)

    achieved = ca.mtimes(eff_norm, frac)
    shortfall = ca.vertcat(torque[_ROLL], torque[_PITCH], torque[_YAW], thrust) - achieved
    sat_pos = shortfall[0:3] > SAT_TOL
    sat_neg = shortfall[0:3] < -SAT_TOL
    saturated = ca.logic_or(ca.mmax(ca.vertcat(sat_pos, sat_neg)) > 0.5, ca.fabs(shortfall[_THRUST]) > SAT_TOL)
    return ca.vertcat(frac, ca.sqrt(frac), achieved, sat_pos, sat_neg, saturated)


def _mix_function_name(n_rotors: int) -> str:
    return f"ap_mix_n{n_rotors}"


def build_mix_function(n_rotors: int) -> ca.Function:
    """(u = [roll, pitch, yaw torque, thrust], p) -> allocation laid out as ``n_mixer_outputs``."""
    u = ca.SX.sym("u", 4)
    p = ca.SX.sym("p", n_mixer_params(n_rotors))
    out = mix_expression(u[3], u[0:3], p, n_rotors)
    return ca.Function(_mix_function_name(n_rotors), [u, p], [out], ["u", "p"], ["out"])


def output_from_vector(r: np.ndarray, n_rotors: int) -> MixerOutput:
    """A MixerOutput viewing ``r`` (a private copy laid out as ``n_mixer_outputs``)."""
    n = n_rotors
    flags = r[2 * n + 4 : 2 * n + 10] > 0.5
    return MixerOutput(
        motor_cmd=r[n : 2 * n],
        saturated=bool(r[2 * n + 10] > 0.5),
        rotor_thrust_frac=r[0:n],
        torque_achieved_norm_frd=r[2 * n : 2 * n + 3],
        thrust_achieved_norm=float(r[2 * n + 3]),
        sat_positive_frd=flags[0:3],
        sat_negative_frd=flags[3:6],
    )


class Mixer:
    """Normalised thrust + torque -> motor commands for the airframe's rotors."""

    def __init__(self, airframe: Airframe, idle_thrust_frac: float | None = None) -> None:
        """``idle_thrust_frac``: lowest rotor thrust fraction while armed; None = the airframe's idle speed
        ``(rotor_speed_min / rotor_speed_max)^2`` (the plant never spins a commanded motor slower)."""
        self.effectiveness = effectiveness_matrix(airframe)
        self.n_rotors = self.effectiveness.shape[1]
        mix = np.linalg.pinv(self.effectiveness)  # n x 4
        if np.linalg.matrix_rank(self.effectiveness) < 4:
            raise ValueError("airframe.rotors: geometry cannot produce independent roll, pitch, yaw and thrust")
        # PX4's normalisation: one scale for roll and pitch, yaw by its largest entry, thrust by its mean.
        scale = np.ones(4)
        rp = []
        for axis in (_ROLL, _PITCH):
            col = mix[:, axis]
            nnz = int(np.sum(np.abs(col) > 1e-3 * np.max(np.abs(col))))
            rp.append(np.sqrt(np.sum(col**2) / (nnz / 2.0)))
        scale[_ROLL] = scale[_PITCH] = max(rp)
        scale[_YAW] = np.max(mix[:, _YAW])
        scale[_THRUST] = np.mean(np.abs(mix[:, _THRUST]))
        self.mix_matrix = mix / scale  # n x 4, columns roll, pitch, yaw, thrust (normalised)
        # Maps rotor thrust fractions back to the normalised [roll, pitch, yaw, thrust] they produce.
        self._eff_norm = np.linalg.pinv(self.mix_matrix)
        self.torque_scale_nm = (self.effectiveness[:3] @ self.mix_matrix[:, :3]).diagonal().copy()
        # Parameters of the compiled allocation; the attitude cascade binds this same array.
        self.params_vector = np.zeros(n_mixer_params(self.n_rotors))
        self.params_vector[: 4 * self.n_rotors] = self.mix_matrix.ravel()
        self.params_vector[4 * self.n_rotors : 8 * self.n_rotors] = self._eff_norm.ravel()
        if idle_thrust_frac is None:
            idle_thrust_frac = (airframe.rotor_speed_min_radps / airframe.rotor_speed_max_radps) ** 2
        self.idle_thrust_frac = idle_thrust_frac
        self._fn = codegen.Bound(mix_function(self.n_rotors), [None, self.params_vector])
        self._u, self._out = self._fn.args[0], self._fn.res[0]

    @property
    def idle_thrust_frac(self) -> float:
        return self._idle

    @idle_thrust_frac.setter
    def idle_thrust_frac(self, value: float) -> None:
        value = float(value)
        if not np.isfinite(value) or not 0.0 <= value < 1.0:
            raise ValueError(f"idle_thrust_frac must be in [0, 1), got {value}")
        self._idle = value
        self.params_vector[8 * self.n_rotors] = value

    def torque_norm_to_nm(self, torque_norm_frd: np.ndarray) -> np.ndarray:
        """Newton-metres (FRD) that a normalised torque request produces when unsaturated."""
        return self.effectiveness[:3] @ self.mix_matrix[:, :3] @ np.asarray(torque_norm_frd, dtype=float)

    def mix(self, thrust_norm: float, torque_norm_frd: np.ndarray) -> MixerOutput:
        """Allocate; raises ValueError on non-finite input (the attitude controller sanitises it first)."""
        torque = np.asarray(torque_norm_frd, dtype=float).reshape(-1)
        if torque.shape != (3,) or not all(map(math.isfinite, torque.tolist())):
            raise ValueError(f"torque_norm_frd must be 3 finite numbers, got {torque_norm_frd!r}")
        thrust = float(thrust_norm)
        if not math.isfinite(thrust):
            raise ValueError(f"thrust_norm must be finite, got {thrust_norm!r}")
        u = self._u
        u[0:3] = torque
        u[3] = thrust
        self._fn.eval()
        return output_from_vector(self._out.copy(), self.n_rotors)


def mix_function(n_rotors: int) -> ca.Function:
    """The compiled allocation for ``n_rotors`` (CasADi VM without a compiler)."""
    return codegen.load_function(
        _mix_function_name(n_rotors), lambda: build_mix_function(n_rotors), sources=[__file__], extra=str(n_rotors)
    )
