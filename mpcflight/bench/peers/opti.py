"""Peer: CasADi ``Opti`` + IPOPT, multiple shooting, as the CasADi MPC of seed paper 003 writes it.

States and inputs over the horizon are all decision variables, the RK4 step an equality per interval,
the references and the disturbance parameters; each tick sets the parameters, warm-starts from the last
solution shifted and calls ``opti.solve()``, the way a user of Opti would.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from companion.control.types import MpcConfig
from companion.model.state_layout import MODEL_STATE, MPC_STATE
from companion.model.vehicle_model import VehicleModel
from mpcflight.bench.peers.ocp import PeerMpc, cost_states, step_function

__all__ = ["OptiMpc"]

IPOPT_TOL = 1e-4  # the QP tolerance of our controllers (QpSettings.eps_abs), for a like-for-like stop


class OptiMpc(PeerMpc):
    name = "casadi-opti"

    def __init__(self, model: VehicleModel, cfg: MpcConfig) -> None:
        super().__init__(model, cfg)
        n = self.horizon_steps
        lim = self.limits
        opti = ca.Opti()
        self._x = opti.variable(9, n + 1)
        self._u = opti.variable(3, n)
        self._p_x0 = opti.parameter(9)
        self._p_d = opti.parameter(3)
        self._p_yaw = opti.parameter()
        self._p_yaw_cmd = opti.parameter()
        self._p_xi = opti.parameter(8, n + 1)
        self._p_u = opti.parameter(3, n)
        step = step_function(model, self.dt_s)
        q, r, p = ca.diag(self.q_diag), ca.diag(self.r_diag), ca.DM(self.p_term)
        rows = ca.DM(self.oct_rows)
        cost = 0
        opti.subject_to(self._x[:, 0] == self._p_x0)
        for k in range(n):
            e = cost_states(self._x[:, k], self._p_yaw) - self._p_xi[:, k]
            du = self._u[:, k] - self._p_u[:, k]
            cost += ca.bilin(q, e, e) + ca.bilin(r, du, du)
            opti.subject_to(self._x[:, k + 1] == step(self._x[:, k], self._u[:, k], self._p_yaw, self._p_yaw_cmd,
                                                      self._p_d))
            opti.subject_to(opti.bounded(-self.oct_bound, rows @ self._u[0:2, k], self.oct_bound))
            opti.subject_to(opti.bounded(lim.min_thrust_n, self._u[2, k], lim.max_thrust_n))
            xi_next = cost_states(self._x[:, k + 1], self._p_yaw)
            opti.subject_to(opti.bounded(-self.oct_bound, rows @ xi_next[MPC_STATE.att], self.oct_bound))
            opti.subject_to(opti.bounded(-lim.max_speed_mps, self._x[MODEL_STATE.vel, k + 1], lim.max_speed_mps))
        e_n = cost_states(self._x[:, n], self._p_yaw) - self._p_xi[:, n]
        cost += ca.bilin(p, e_n, e_n)
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False, "expand": True},
                    {"print_level": 0, "sb": "yes", "tol": IPOPT_TOL, "max_iter": 200})
        self._opti = opti

    def _solve(self, x0: np.ndarray, dist: np.ndarray, yaw: float, yaw_cmd: float, xi_ref: np.ndarray,
               u_ref: np.ndarray, x_guess: np.ndarray, u_guess: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, str, int]:
        opti = self._opti
        opti.set_value(self._p_x0, x0)
        opti.set_value(self._p_d, dist)
        opti.set_value(self._p_yaw, yaw)
        opti.set_value(self._p_yaw_cmd, yaw_cmd)
        opti.set_value(self._p_xi, xi_ref.T)
        opti.set_value(self._p_u, u_ref.T)
        opti.set_initial(self._x, x_guess.T)
        opti.set_initial(self._u, u_guess.T)
        try:
            sol = opti.solve()
            value, status = sol.value, "solved"
        except RuntimeError:  # IPOPT did not converge: its last iterate, flagged
            value, status = opti.debug.value, "failed"
        stats = opti.stats()
        u = np.asarray(value(self._u), dtype=float).reshape(3, -1).T
        x = np.asarray(value(self._x), dtype=float).reshape(9, -1).T
        return u, x, status, int(stats.get("iter_count", 0))
