"""From a heading-free plan input to the command sent: tilt clip, eq. 3 back-rotation, eq. 9, thrust map.

Every controller and every fallback level goes through :func:`command_from_plan_input`, so one place
guarantees that the commanded tilt and thrust respect the limits.
"""

from __future__ import annotations

import math

import numpy as np

from companion.control.types import ControlOutput, ResolvedLimits
from companion.control.yaw import hf_from_world, world_from_hf
from companion.model.state_layout import MPC_INPUT, MPC_STATE
from companion.model.vehicle_model import VehicleModel


def clip_tilt(roll_rad: float, pitch_rad: float, max_tilt_rad: float) -> tuple[float, float]:
    """Scale (roll, pitch) into the disc of radius max_tilt.

    For Z-Y-X Euler angles cos(tilt) = cos(roll) cos(pitch) and tilt <= hypot(roll, pitch) (spherical
    Pythagoras), so the disc bounds the true tilt; eq. 3 is a rotation, so it preserves the disc.
    """
    norm = math.hypot(roll_rad, pitch_rad)  # every tick, on floats: np.hypot costs ten times more
    if norm > max_tilt_rad:
        scale = max_tilt_rad / norm
        return roll_rad * scale, pitch_rad * scale
    return roll_rad, pitch_rad


def compensate_thrust(thrust_z_n: float, roll_rad: float, pitch_rad: float, max_tilt_rad: float) -> float:
    """Eq. 9: T / (cos(roll) cos(pitch)) with the current attitude, the factor capped at the tilt limit."""
    cos_product = max(float(np.cos(roll_rad) * np.cos(pitch_rad)), float(np.cos(max_tilt_rad)))
    return thrust_z_n / cos_product


def command_from_plan_input(
    model: VehicleModel,
    limits: ResolvedLimits,
    u_plan: np.ndarray,
    att_now_rad: np.ndarray,
    yaw_cmd_rad: float,
) -> tuple[np.ndarray, float, float]:
    """Plan input [roll_cmd_hf, pitch_cmd_hf, thrust_z_n] + current attitude -> (att_cmd, thrust_n, norm).

    The back-rotation of eq. 3 uses the current yaw, the heading in which the plan's frame was defined.
    Non-finite inputs give non-finite outputs (callers test ``np.isfinite`` and fall back).
    """
    roll_hf, pitch_hf = clip_tilt(float(u_plan[0]), float(u_plan[1]), limits.max_tilt_rad)
    roll_cmd, pitch_cmd = world_from_hf(roll_hf, pitch_hf, float(att_now_rad[2]))
    thrust = compensate_thrust(float(u_plan[2]), float(att_now_rad[0]), float(att_now_rad[1]), limits.max_tilt_rad)
    if np.isfinite(thrust):
        thrust = float(np.clip(thrust, limits.min_thrust_n, limits.max_thrust_n))
    att_cmd = np.array([roll_cmd, pitch_cmd, float(yaw_cmd_rad)])
    thrust_norm = model.thrust_n_to_norm(thrust) if np.isfinite(thrust) else float("nan")
    return att_cmd, thrust, thrust_norm


def within_limits(limits: ResolvedLimits, att_cmd_rad: np.ndarray, thrust_n: float, thrust_norm: float) -> bool:
    """The contract every output must meet before it goes on the wire."""
    if not (np.all(np.isfinite(att_cmd_rad)) and np.isfinite(thrust_n) and np.isfinite(thrust_norm)):
        return False
    tilt_ok = np.hypot(att_cmd_rad[0], att_cmd_rad[1]) <= limits.max_tilt_rad * (1.0 + 1e-9)
    thrust_ok = limits.min_thrust_n - 1e-9 <= thrust_n <= limits.max_thrust_n + 1e-9
    return bool(tilt_ok and thrust_ok and 0.0 <= thrust_norm <= 1.0)


def heading_free_plan(states: np.ndarray, inputs: np.ndarray, yaw_rad: float) -> np.ndarray:
    """A world-frame plan (states (N+1, >= 8) [p, v, roll, pitch, ...], inputs (N, >= 3) [roll_cmd, pitch_cmd,
    thrust along body z, ...] at ``yaw_rad``) in the form every controller hands the fallback chain:
    [roll_cmd_hf, pitch_cmd_hf, thrust_z_n] (eq. 3 inverse, eq. 9 inverse at the predicted attitude)."""
    plan = np.empty((inputs.shape[0], MPC_INPUT.size))
    plan[:, 0], plan[:, 1] = hf_from_world(inputs[:, 0], inputs[:, 1], yaw_rad)
    thrust = MPC_INPUT.thrust
    plan[:, thrust] = inputs[:, thrust] * np.cos(states[:-1, MPC_STATE.roll]) * np.cos(states[:-1, MPC_STATE.pitch])
    return plan


def world_output(model: VehicleModel, limits: ResolvedLimits, input0: np.ndarray, plan: np.ndarray,
                 pos_enu_m: np.ndarray, yaw_rad: float, name: str) -> tuple[ControlOutput, bool]:
    """A world-frame first input [roll_cmd, pitch_cmd, thrust along body z] at ``yaw_rad`` as the command on the
    wire (tilt clipped into the disc, thrust into its range, the thrust map), with ``plan`` and ``pos_enu_m``
    (N + 1, 3) kept as they are; status and timing are the caller's.

    -> (output, whether its command is finite: ``ControlOutput.is_finite`` from the floats at hand)."""
    roll_u0, pitch_u0, thrust = (float(v) for v in input0[:3])
    roll_cmd, pitch_cmd = clip_tilt(roll_u0, pitch_u0, limits.max_tilt_rad)
    if math.isfinite(thrust):
        thrust = min(max(thrust, limits.min_thrust_n), limits.max_thrust_n)
    thrust_norm = model.thrust_n_to_norm(thrust) if math.isfinite(thrust) else math.nan
    finite = math.isfinite(roll_cmd) and math.isfinite(pitch_cmd) and math.isfinite(yaw_rad) and math.isfinite(thrust)
    out = ControlOutput(
        att_cmd_rad=np.array([roll_cmd, pitch_cmd, yaw_rad]),
        thrust_n=thrust,
        thrust_norm=thrust_norm,
        predicted_pos_enu_m=pos_enu_m,
        predicted_inputs=plan,
        status="",
        solver_iterations=0,
        solve_time_s=0.0,
        controller=name,
    )
    return out, finite
