"""Synthetic LOCAL_POSITION_NED streams for the EKF's source models: motion capture (white, mm-level position
and flow-like velocity) or an autopilot's fused estimate (PX4 EKF2-like: smooth, its position not the integral
of its velocity at the 5-14 cm/s level), flown in closed loop on the filter's own estimate.

The estimate's errors, per axis (an independent implementation of what issue 13 measured on PX4 SITL): a
Gauss-Markov drift rate ``u`` (std ``drift_std_mps``, ``drift_tau_s``) integrated into a position wander pulled
back with ``wander_tau_s``, a Gauss-Markov velocity error, and now and then a short burst in the drift rate
(PX4's peaks of 0.7 m/s when an aiding source is fused after a gap).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from companion.control.closed_loop import rk4_step
from companion.estimation.ekf import DisturbanceEKF, UpdateResult
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel

PHYSICS_DT_S = 0.002
MEAS_EVERY = 10  # LOCAL_POSITION_NED and ATTITUDE at 50 Hz, as the companion asks for them
SIGMA_ATT_RAD = math.radians(0.5)

Ref = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]


def hover_ref(t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.array([0.0, 0.0, 1.0]), np.zeros(3), np.zeros(3)


def circle_ref(t_s: float, radius_m: float = 0.8, omega_radps: float = 1.2) -> tuple[np.ndarray, ...]:
    c, s = math.cos(omega_radps * t_s), math.sin(omega_radps * t_s)
    w = omega_radps
    return (np.array([radius_m * c, radius_m * s, 1.0]), np.array([-radius_m * w * s, radius_m * w * c, 0.0]),
            np.array([-radius_m * w * w * c, -radius_m * w * w * s, 0.0]))


@dataclass
class SourceErrors:
    """Error processes of one source, sampled on the physics grid: position and velocity, ENU."""

    pos_m: np.ndarray
    vel_mps: np.ndarray


def mocap_errors(n: int, rng: np.random.Generator, pos_std_m: float = 0.0015,
                 vel_std_mps: float = 0.04) -> SourceErrors:
    return SourceErrors(rng.normal(0.0, pos_std_m, (n, 3)), rng.normal(0.0, vel_std_mps, (n, 3)))


def estimate_errors(n: int, rng: np.random.Generator, drift_std_mps: float = 0.09, drift_tau_s: float = 0.3,
                    wander_tau_s: float = 3.0, vel_std_mps: float = 0.04, vel_tau_s: float = 1.0,
                    bursts_per_s: float = 0.2, burst_mps: float = 0.6,
                    burst_s: float = 0.08) -> SourceErrors:
    """PX4-like fused output errors on the physics grid (n steps of PHYSICS_DT_S)."""
    dt = PHYSICS_DT_S
    a_u, a_w, a_v = math.exp(-dt / drift_tau_s), math.exp(-dt / wander_tau_s), math.exp(-dt / vel_tau_s)
    u = rng.normal(0.0, drift_std_mps, 3)
    e_p = np.zeros(3)
    e_v = rng.normal(0.0, vel_std_mps, 3)
    pos, vel = np.empty((n, 3)), np.empty((n, 3))
    burst_left, burst_dir = 0, np.zeros(3)
    for k in range(n):
        u = a_u * u + math.sqrt(1 - a_u**2) * drift_std_mps * rng.standard_normal(3)
        if burst_left == 0 and rng.random() < bursts_per_s * dt:
            burst_left = round(burst_s / dt)
            burst_dir = rng.normal(0.0, 1.0, 3)
            burst_dir *= burst_mps / np.linalg.norm(burst_dir)
        extra = burst_dir if burst_left else 0.0
        burst_left = max(0, burst_left - 1)
        e_p = a_w * e_p + (u + extra) * dt
        e_v = a_v * e_v + math.sqrt(1 - a_v**2) * vel_std_mps * rng.standard_normal(3)
        pos[k], vel[k] = e_p, e_v
    return SourceErrors(pos, vel)


@dataclass
class SourceFlight:
    t_pos_s: list[float] = field(default_factory=list)
    pos_meas: list[np.ndarray] = field(default_factory=list)
    vel_meas: list[np.ndarray] = field(default_factory=list)
    pos_results: list[UpdateResult] = field(default_factory=list)
    vel_results: list[UpdateResult] = field(default_factory=list)
    truth_pos: list[np.ndarray] = field(default_factory=list)
    est_pos: list[np.ndarray] = field(default_factory=list)


def fly_source(ekf: DisturbanceEKF, model: VehicleModel, duration_s: float, errors: SourceErrors,
               ref: Ref = hover_ref, seed: int = 0,
               tamper: Callable[[float, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
               on_position: Callable[[float, np.ndarray, np.ndarray, UpdateResult, UpdateResult], None] | None = None,
               ) -> SourceFlight:
    """Closed loop at 50 Hz on the estimate; LOCAL_POSITION_NED (position and velocity, one stamp) and the
    attitude at 50 Hz. ``tamper(t, pos, vel)`` may change a measurement (a fault); ``on_position`` sees every
    update's result (the app's innovation monitor)."""
    rng = np.random.default_rng(seed)
    x = np.zeros(9)
    x[:3] = ref(0.0)[0]
    hover = model.mass_kg * GRAVITY_MPS2
    att_cmd, thrust = np.zeros(3), hover
    ekf.initialize(0.0, x[:3] + errors.pos_m[0], att_rad=x[6:9])
    out = SourceFlight()
    for k in range(1, round(duration_s / PHYSICS_DT_S)):
        t = k * PHYSICS_DT_S
        if k % MEAS_EVERY == 0:
            pos, vel = x[:3] + errors.pos_m[k], x[3:6] + errors.vel_mps[k]
            if tamper is not None:
                pos, vel = tamper(t, pos, vel)
            rp = ekf.update_position(t, pos)
            rv = ekf.update_velocity(t, vel)
            ekf.update_attitude(t, x[6:9] + rng.normal(0.0, SIGMA_ATT_RAD, 3))
            out.t_pos_s.append(t)
            out.pos_meas.append(pos)
            out.vel_meas.append(vel)
            out.pos_results.append(rp)
            out.vel_results.append(rv)
            out.truth_pos.append(x[:3].copy())
            out.est_pos.append(ekf.pos_enu_m)
            if on_position is not None:
                on_position(t, pos, vel, rp, rv)
            p_ref, v_ref, a_ref = ref(t)
            a_des = a_ref + 4.0 * (p_ref - ekf.pos_enu_m) + 3.0 * (v_ref - ekf.vel_enu_mps)
            force = model.mass_kg * (a_des + np.array([0.0, 0.0, GRAVITY_MPS2])) + model.drag * ekf.vel_enu_mps
            force = force - ekf.dist_enu_n
            thrust = float(np.linalg.norm(force))
            z = force / thrust
            att_cmd = np.array([math.asin(z[1] * -1.0), math.atan2(z[0], z[2]), 0.0])
            ekf.set_input(t, att_cmd, thrust)
        x = rk4_step(model, x, att_cmd, thrust, np.zeros(3), PHYSICS_DT_S)
    return out
