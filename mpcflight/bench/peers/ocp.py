"""The optimal control problem every peer solves: the NMPC's (paper eq. 12-14) on eq. 1 of our model.

States x = [p_enu(3), v_enu(3), roll, pitch, yaw] (companion/model/symbolic.py), decision inputs
u = [roll_cmd_hf, pitch_cmd_hf, thrust_n] with the tilt in the heading-free frame of eq. 3 at the current yaw
and the yaw command held (as our controllers do); RK4 over the sample time, disturbance held. Cost: eq. 13 with
the same diagonal Q, R and terminal P (the DARE of the hover model) as the LMPC, on xi = [p, v, roll_hf,
pitch_hf]; the references xi_ref, u_ref are the LMPC's own (``LinearMpc.reference``: position, velocity and the
exact eq. 1 trim), with the trim's vertical thrust turned into the thrust magnitude. Constraints: the LMPC's
tilt octagon on commands and predicted tilt, the thrust range, the speed box.

A peer subclasses :class:`PeerMpc` and implements ``_solve``; everything around the solver is shared here so
that the comparison measures the solver and its modelling layer, not our glue.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from companion.control.commands import clip_tilt
from companion.control.lmpc import LinearMpc
from companion.control.types import ControlOutput, MpcConfig, ReferenceWindow
from companion.control.yaw import YawCommander, hf_from_world, world_from_hf
from companion.model.state_layout import MODEL_STATE, MPC_INPUT, MPC_STATE
from companion.model.symbolic import rk4_expr
from companion.model.vehicle_model import VehicleModel

__all__ = ["PeerMpc", "cost_states", "octagon", "step_function"]

NXI = MPC_STATE.size  # cost states [p, v, roll_hf, pitch_hf]
NU = MPC_INPUT.size  # [roll_cmd_hf, pitch_cmd_hf, thrust_n]


def octagon(max_tilt_rad: float) -> tuple[np.ndarray, float]:
    """The LMPC's tilt polygon: rows over (roll, pitch) at 0/45/90/135 deg and their common bound."""
    c = 1.0 / np.sqrt(2.0)
    return np.array([[1.0, 0.0], [0.0, 1.0], [c, c], [c, -c]]), max_tilt_rad * np.cos(np.pi / 8.0)



def step_function(model: VehicleModel, dt_s: float) -> ca.Function:
    """``F(x[9], u[3], yaw, yaw_cmd, d[3]) -> x_next``: eq. 3 back-rotation of the hf tilt, then RK4 of eq. 1."""
    x, u, d = ca.SX.sym("x", MODEL_STATE.size), ca.SX.sym("u", NU), ca.SX.sym("d", 3)
    yaw, yaw_cmd = ca.SX.sym("yaw"), ca.SX.sym("yaw_cmd")
    c, s = ca.cos(yaw), ca.sin(yaw)
    u4 = ca.vertcat(c * u[0] + s * u[1], -s * u[0] + c * u[1], yaw_cmd, u[2])
    return ca.Function("F", [x, u, yaw, yaw_cmd, d], [rk4_expr(model, x, u4, d, dt_s)],
                       ["x", "u", "yaw", "yaw_cmd", "d"], ["x_next"])


def cost_states(x: ca.SX | ca.MX, yaw: ca.SX | ca.MX) -> ca.SX | ca.MX:
    """xi = [p, v, roll_hf, pitch_hf] of a state (inverse eq. 3 at the heading ``yaw``)."""
    c, s = ca.cos(yaw), ca.sin(yaw)
    m = MODEL_STATE
    return ca.vertcat(x[m.pos_vel], c * x[m.roll] - s * x[m.pitch], s * x[m.roll] + c * x[m.pitch])


class PeerMpc:
    """Controller protocol around a peer's NLP solver; the OCP's data are prepared here, the same for all."""

    name = "peer"

    def __init__(self, model: VehicleModel, cfg: MpcConfig) -> None:
        self.model = model
        self.cfg = cfg
        self.dt_s = cfg.dt_s
        self.horizon_steps = cfg.horizon_steps
        self._lmpc = LinearMpc(model, cfg)  # its references, terminal cost and limits: the same OCP data
        self.limits = self._lmpc.limits
        self.q_diag = cfg.weights.q_diag
        self.r_diag = cfg.weights.r_diag
        self.p_term = self._lmpc.p_term
        self.oct_rows, self.oct_bound = octagon(self.limits.max_tilt_rad)
        self._yaw = YawCommander(cfg.yaw_rate_max_radps, self.dt_s)
        self._x_guess: np.ndarray | None = None  # (N + 1, 9) warm start: the last solution shifted
        self._u_guess: np.ndarray | None = None  # (N, 3)

    def reset(self) -> None:
        self._yaw.reset()
        self._x_guess = self._u_guess = None

    def references(self, ref: ReferenceWindow, dist_enu_n: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(xi_ref (N+1, 8), u_ref (N, 3) = [roll_cmd_hf, pitch_cmd_hf, thrust magnitude])."""
        xi_ref, u_ref, _ = self._lmpc.reference(ref, dist_enu_n, yaw_rad)
        u_ref = u_ref.copy()
        tilt_cos = np.cos(xi_ref[:-1, MPC_STATE.roll]) * np.cos(xi_ref[:-1, MPC_STATE.pitch])  # the same in {hf}
        u_ref[:, 2] = u_ref[:, 2] / np.maximum(tilt_cos, np.cos(self.limits.max_tilt_rad))
        return xi_ref, u_ref

    def _guess(self, x0: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.horizon_steps
        if self._x_guess is None or self._u_guess is None:
            return np.tile(x0, (n + 1, 1)), u_ref.copy()
        xg = np.vstack([self._x_guess[1:], self._x_guess[-1:]])
        ug = np.vstack([self._u_guess[1:], self._u_guess[-1:]])
        xg[0] = x0
        return xg, ug

    def _solve(self, x0: np.ndarray, dist: np.ndarray, yaw: float, yaw_cmd: float, xi_ref: np.ndarray,
               u_ref: np.ndarray, x_guess: np.ndarray, u_guess: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, str, int]:
        """-> (inputs (N, 3), states (N + 1, 9), status, iterations). Implemented by each peer."""
        raise NotImplementedError

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        x0 = np.asarray(x0, dtype=float)
        dist = np.asarray(dist_enu_n, dtype=float)
        yaw = float(x0[MODEL_STATE.yaw])
        yaw_cmd = self._yaw.update(yaw, None if ref.yaw_rad is None else float(ref.yaw_rad[0]))
        xi_ref, u_ref = self.references(ref, dist, yaw)
        x_guess, u_guess = self._guess(x0, u_ref)
        u_plan, x_plan, status, iters = self._solve(x0, dist, yaw, yaw_cmd, xi_ref, u_ref, x_guess, u_guess)
        if status == "solved":
            self._x_guess, self._u_guess = x_plan, u_plan
        roll_hf, pitch_hf = clip_tilt(float(u_plan[0, 0]), float(u_plan[0, 1]), self.limits.max_tilt_rad)
        roll_cmd, pitch_cmd = world_from_hf(roll_hf, pitch_hf, yaw)
        thrust = float(np.clip(u_plan[0, 2], self.limits.min_thrust_n, self.limits.max_thrust_n))
        hf = np.array([hf_from_world(r, p, yaw) for r, p in x_plan[:-1, MODEL_STATE.tilt]])
        thrust_z = u_plan[:, 2] * np.cos(hf[:, 0]) * np.cos(hf[:, 1])
        return ControlOutput(
            att_cmd_rad=np.array([roll_cmd, pitch_cmd, yaw_cmd]),
            thrust_n=thrust,
            thrust_norm=self.model.thrust_n_to_norm(thrust),
            predicted_pos_enu_m=x_plan[:, MODEL_STATE.pos].copy(),
            predicted_inputs=np.column_stack([u_plan[:, 0:2], thrust_z]),
            status=status,
            solver_iterations=iters,
            solve_time_s=0.0,  # the benchmark times every controller from outside
            controller=self.name,
        )
