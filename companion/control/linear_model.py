"""Eq. 1 linearised at hover in the heading-free frame (eq. 3-6) and discretised once by ZOH.

State xi_L = [p_enu(3), v_enu(3), roll_hf, pitch_hf], input u_L = [roll_cmd_hf, pitch_cmd_hf, thrust_z_n]
where thrust_z_n is the vertical thrust component (eq. 9 restores the tilted magnitude). Positions and
velocities stay in world ENU: with the tilt expressed in {hf} the small-angle acceleration is
a = [g pitch_hf, -g roll_hf, T/m - g] (minus drag, plus d/m), independent of yaw. The LMPC and the LQR
hover fallback share this model and its helpers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from companion.model.state_layout import MPC_INPUT, MPC_STATE
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel

NX, NU = MPC_STATE.size, MPC_INPUT.size  # xi_L = MPC_STATE (roll, pitch heading-free), u_L = MPC_INPUT
_MIN_LIFT_FRACTION = 0.05  # a demanded vertical force below 5 % of the weight is trimmed at that value


def continuous_hover_model(model: VehicleModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A_c, B_c, Bd_c) of the hover linearisation; Bd_c maps a world force (N) into the state rate."""
    m = model.mass_kg
    drag = model.drag
    a = np.zeros((NX, NX))
    b = np.zeros((NX, NU))
    bd = np.zeros((NX, 3))
    x, u = MPC_STATE, MPC_INPUT
    vx, vy, vz = range(x.vel.start, x.vel.stop)
    a[x.pos, x.vel] = np.eye(3)
    a[x.vel, x.vel] = -np.diag(drag) / m
    a[vx, x.pitch] = GRAVITY_MPS2  # pitch_hf tilts thrust towards +x
    a[vy, x.roll] = -GRAVITY_MPS2  # roll_hf tilts thrust towards -y
    for i, (axis, tilt) in enumerate(((model.roll, x.roll), (model.pitch, x.pitch))):
        a[tilt, tilt] = -1.0 / axis.tau_s
        b[tilt, u.att_cmd.start + i] = axis.gain / axis.tau_s
    b[vz, u.thrust] = 1.0 / m
    bd[x.vel, :] = np.eye(3) / m
    return a, b, bd


def zoh(a_c: np.ndarray, b_c: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation through the augmented matrix exponential."""
    n, m = b_c.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a_c
    aug[:n, n:] = b_c
    phi = scipy.linalg.expm(aug * dt_s)
    return phi[:n, :n], phi[:n, n:]


@dataclass(frozen=True)
class HoverLinearModel:
    """Discrete x[k+1] = A x[k] + B u[k] + Bd (d + gravity force), built once at start-up."""

    model: VehicleModel
    dt_s: float
    a_c: np.ndarray
    b_c: np.ndarray
    bd_c: np.ndarray
    a: np.ndarray
    b: np.ndarray
    bd: np.ndarray

    @classmethod
    def build(cls, model: VehicleModel, dt_s: float) -> HoverLinearModel:
        if not (np.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s: must be finite and > 0, got {dt_s}")
        a_c, b_c, bd_c = continuous_hover_model(model)
        a, b_both = zoh(a_c, np.hstack([b_c, bd_c]), dt_s)
        return cls(model, dt_s, a_c, b_c, bd_c, a, b_both[:, :NU], b_both[:, NU:])

    def gravity_force_n(self) -> np.ndarray:
        return np.array([0.0, 0.0, -self.model.mass_kg * GRAVITY_MPS2])

    def affine_term(self, dist_enu_n: np.ndarray) -> np.ndarray:
        """Bd (d + m g_vec): the constant forcing of the discrete model, disturbance held over the horizon."""
        return self.bd @ (np.asarray(dist_enu_n, dtype=float) + self.gravity_force_n())

    def trim(
        self, vel_enu_mps: np.ndarray, acc_enu_mps2: np.ndarray, dist_enu_n: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Heading-free attitude (..., 2) and vertical thrust (...) that give ``acc`` at ``vel`` under ``d``.

        Inverts the linear model's acceleration row by row: the feed-forward of the "full" reference mode,
        and the disturbance-compensating hover of both modes (vel = acc = 0).
        """
        m = self.model.mass_kg
        force = m * np.asarray(acc_enu_mps2, dtype=float) + self.model.drag * np.asarray(vel_enu_mps, dtype=float)
        force -= np.asarray(dist_enu_n, dtype=float)
        att_hf = np.empty((*force.shape[:-1], 2))
        att_hf[..., 0] = force[..., 1] * (-1.0 / (m * GRAVITY_MPS2))
        att_hf[..., 1] = force[..., 0] * (1.0 / (m * GRAVITY_MPS2))
        return att_hf, force[..., 2] + m * GRAVITY_MPS2

    def exact_trim(
        self, vel_enu_mps: np.ndarray, acc_enu_mps2: np.ndarray, dist_enu_n: np.ndarray, yaw_rad: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Trim of eq. 1 itself, with the command sent through eq. 3 at ``yaw_rad`` and eq. 9.

        Returns (att_hf (..., 2), thrust_z_n (...), residual_n (..., 3)) where the residual is the force
        eq. 1 produces at that trim minus what the hover linearisation predicts there. Adding it to the
        disturbance makes :meth:`trim` return exactly this attitude, so linear model and eq. 1 agree.
        """
        vel, acc = np.broadcast_arrays(np.asarray(vel_enu_mps, dtype=float), np.asarray(acc_enu_mps2, dtype=float))
        lead = vel.shape[:-1]
        ws = TrimWorkspace(self.model, int(np.prod(lead, dtype=int)))
        ws.solve(vel.reshape(-1, 3), acc.reshape(-1, 3), np.asarray(dist_enu_n, dtype=float), yaw_rad)
        return ws.att_hf.reshape(*lead, 2), ws.fz.reshape(lead), ws.residual.reshape(*lead, 3)

    def attitude_command_for(self, att_hf_now: np.ndarray, att_hf_next: np.ndarray) -> np.ndarray:
        """Command that moves the first-order attitude from ``now`` to ``next`` in one step (exact in ZOH)."""
        a_att = np.diag(self.a[MPC_STATE.att, MPC_STATE.att])
        b_att = np.diag(self.b[MPC_STATE.att, MPC_INPUT.att_cmd])
        return (np.asarray(att_hf_next) - a_att * np.asarray(att_hf_now)) * (1.0 / b_att)

    def hover_state_input(self, pos_enu_m: np.ndarray, dist_enu_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The equilibrium (xi, u) that holds ``pos`` against a constant disturbance."""
        att_hf, thrust_z = self.trim(np.zeros(3), np.zeros(3), dist_enu_n)
        xi = np.concatenate([np.asarray(pos_enu_m, dtype=float), np.zeros(3), att_hf])
        gains = np.array([self.model.roll.gain, self.model.pitch.gain])
        u = np.concatenate([att_hf / gains, [thrust_z]])
        return xi, u


class TrimWorkspace:
    """:meth:`HoverLinearModel.exact_trim` for a fixed number of points, into preallocated arrays.

    The controllers call it every tick over the whole horizon: every operation writes into storage made once
    here (numpy's per-call overhead, not the arithmetic, is what a 71-point trim costs), in the same order of
    operations as the formula, so the result does not depend on which path computed it.
    Outputs (overwritten by the next ``solve``): ``att_hf`` (k, 2), ``fz`` (k,) the vertical thrust, ``residual``
    (k, 3), ``force`` (k, 3) the demanded force before gravity.
    """

    def __init__(self, model: VehicleModel, points: int) -> None:
        self.mass_kg = float(model.mass_kg)
        self.m_g = self.mass_kg * GRAVITY_MPS2
        self.min_lift_n = _MIN_LIFT_FRACTION * self.m_g
        self.drag = np.array(model.drag, dtype=float)
        k = self.points = points
        self.force = np.empty((k, 3))
        self.att_hf = np.empty((k, 2))
        self.fz = np.empty(k)
        self.residual = np.empty((k, 3))
        self._fz_raw = np.empty(k)
        self._tmp3 = np.empty((k, 3))
        self._t = [np.empty(k) for _ in range(4)]

    def solve(self, vel_enu_mps: np.ndarray, acc_enu_mps2: np.ndarray, dist_enu_n: np.ndarray, yaw_rad: float) -> None:
        """``vel``, ``acc`` (k, 3) float arrays, ``dist`` (3,) or (k, 3); results in the output arrays."""
        m_g = self.m_g
        force = np.multiply(acc_enu_mps2, self.mass_kg, out=self.force)
        force += np.multiply(vel_enu_mps, self.drag, out=self._tmp3)
        force -= dist_enu_n
        fx, fy = force[:, 0], force[:, 1]
        fz_raw = np.add(force[:, 2], m_g, out=self._fz_raw)
        fz = np.maximum(fz_raw, self.min_lift_n, out=self.fz)  # no trim for free fall: keep some lift
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        t0, t1, t2, t3 = self._t
        # body z = [sin(pitch) cos(roll), -sin(roll), cos(pitch) cos(roll)] in the heading frame
        np.multiply(fx, fx, out=t0)
        t0 += np.multiply(fy, fy, out=t1)
        t0 += np.multiply(fz, fz, out=t1)
        np.sqrt(t0, out=t0)
        y_head = np.multiply(fy, c, out=t1)  # lateral demanded force in the heading frame
        y_head -= np.multiply(fx, s, out=t2)
        np.negative(y_head, out=t1)
        np.divide(t1, t0, out=t1)
        roll = np.arcsin(t1, out=t1)
        x_head = np.multiply(fx, c, out=t2)
        x_head += np.multiply(fy, s, out=t3)
        pitch = np.arctan2(x_head, fz, out=t2)
        att = self.att_hf  # hf_from_world, elementwise
        np.multiply(roll, c, out=att[:, 0])
        att[:, 0] -= np.multiply(pitch, s, out=t3)
        np.multiply(roll, s, out=att[:, 1])
        att[:, 1] += np.multiply(pitch, c, out=t3)
        res = self.residual
        np.subtract(fx, np.multiply(att[:, 1], m_g, out=t3), out=res[:, 0])
        np.add(fy, np.multiply(att[:, 0], m_g, out=t3), out=res[:, 1])
        np.subtract(fz_raw, fz, out=res[:, 2])  # so that the linear trim also returns the clipped thrust


def dare_terminal(a: np.ndarray, b: np.ndarray, q_diag: np.ndarray, r_diag: np.ndarray) -> np.ndarray:
    """P of the discrete algebraic Riccati equation of (A, B, Q, R)."""
    p = scipy.linalg.solve_discrete_are(a, b, np.diag(q_diag), np.diag(r_diag))
    return 0.5 * (p + p.T)


def lqr_gain(a: np.ndarray, b: np.ndarray, q_diag: np.ndarray, r_diag: np.ndarray) -> np.ndarray:
    """K of u = -K x for the infinite-horizon discrete LQR of the same weights as the MPC."""
    p = dare_terminal(a, b, q_diag, r_diag)
    r = np.diag(r_diag)
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
