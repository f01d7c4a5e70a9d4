"""A minimal closed loop for tests and benchmarks: a controller flying eq. 1 of a (mismatched) model.

The "true" vehicle integrates ``dynamics_enu`` of its own VehicleModel by RK4 with the first-order
attitude response, plus a constant external force. The controller is given the exact state and the
disturbance a perfect extended-state EKF would estimate (the force that makes the controller's model
reproduce the true acceleration), so what remains is the controller's own error.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from companion.control.types import Controller, ControlOutput, ReferenceWindow
from companion.model.state_layout import MODEL_STATE
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel, dynamics_enu
from flightcore.frames import matrix_from_euler_zyx

ReferenceFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def lissajous(
    amp_m: tuple[float, float, float],
    omega_radps: tuple[float, float, float],
    center_m: tuple[float, float, float],
) -> ReferenceFn:
    """p_i(t) = c_i + A_i sin(w_i t) with its exact derivatives; t of any shape -> (..., 3) arrays."""
    amp, omega, center = (np.asarray(v, dtype=float) for v in (amp_m, omega_radps, center_m))

    def ref(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        phase = np.asarray(t_s, dtype=float)[..., None] * omega
        pos = center + amp * np.sin(phase)
        vel = amp * omega * np.cos(phase)
        acc = -amp * omega**2 * np.sin(phase)
        return pos, vel, acc

    return ref


def window(ref_fn: ReferenceFn, t0_s: float, dt_s: float, steps: int, yaw_rad: float | None = None) -> ReferenceWindow:
    t = t0_s + dt_s * np.arange(steps + 1)
    pos, vel, acc = ref_fn(t)
    yaw = None if yaw_rad is None else np.full(steps + 1, yaw_rad)
    return ReferenceWindow(t_s=t, pos_enu_m=pos, vel_enu_mps=vel, acc_enu_mps2=acc, yaw_rad=yaw)


def equivalent_disturbance(
    model: VehicleModel, truth: VehicleModel, x: np.ndarray, thrust_n: float, ext_force_enu_n: np.ndarray
) -> np.ndarray:
    """d such that ``model``'s eq. 1 gives the acceleration ``truth`` has at state x with this thrust."""
    body_z = matrix_from_euler_zyx(x[MODEL_STATE.roll], x[MODEL_STATE.pitch], x[MODEL_STATE.yaw])[:, 2]
    v = x[MODEL_STATE.vel]
    true_force = body_z * thrust_n - truth.drag * v + ext_force_enu_n
    return model.mass_kg / truth.mass_kg * true_force - body_z * thrust_n + model.drag * v


def rk4_step(
    truth: VehicleModel, x: np.ndarray, att_cmd: np.ndarray, thrust_n: float, force: np.ndarray, h: float
) -> np.ndarray:
    def f(s: np.ndarray) -> np.ndarray:
        return dynamics_enu(truth, s, att_cmd, thrust_n, force)

    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@dataclass
class ClosedLoopResult:
    t_s: np.ndarray
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    att_rad: np.ndarray
    ref_pos_enu_m: np.ndarray
    outputs: list[ControlOutput] = field(default_factory=list)

    def position_error_m(self) -> np.ndarray:
        return np.linalg.norm(self.pos_enu_m - self.ref_pos_enu_m, axis=1)

    def rmse_m(self, after_s: float = 0.0) -> float:
        err = self.position_error_m()[self.t_s >= after_s]
        return float(np.sqrt(np.mean(err**2)))


def fly(
    controller: Controller,
    model: VehicleModel,
    truth: VehicleModel,
    ref_fn: ReferenceFn,
    x0: np.ndarray,
    duration_s: float,
    ext_force_enu_n: np.ndarray | None = None,
    physics_dt_s: float = 0.001,
    yaw_ref_rad: float | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` at its own rate against ``truth``; the state is sampled at each tick."""
    force = np.zeros(3) if ext_force_enu_n is None else np.asarray(ext_force_enu_n, dtype=float)
    dt = controller.dt_s
    substeps = max(1, round(dt / physics_dt_s))
    h = dt / substeps
    x = np.asarray(x0, dtype=float).copy()
    thrust = model.mass_kg * GRAVITY_MPS2
    ticks = round(duration_s / dt)
    log_t, log_x, log_ref, outs = [], [], [], []
    for k in range(ticks):
        t = k * dt
        ref = window(ref_fn, t, dt, controller.horizon_steps, yaw_ref_rad)
        d = equivalent_disturbance(model, truth, x, thrust, force)
        out = controller.solve(x, d, ref)
        log_t.append(t)
        log_x.append(x.copy())
        log_ref.append(ref.pos_enu_m[0])
        outs.append(out)
        thrust = out.thrust_n
        for _ in range(substeps):
            x = rk4_step(truth, x, out.att_cmd_rad, thrust, force, h)
    xs = np.array(log_x)
    return ClosedLoopResult(
        t_s=np.array(log_t),
        pos_enu_m=xs[:, MODEL_STATE.pos],
        vel_enu_mps=xs[:, MODEL_STATE.vel],
        att_rad=xs[:, MODEL_STATE.att],
        ref_pos_enu_m=np.array(log_ref),
        outputs=outs,
    )
