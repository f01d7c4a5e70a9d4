"""Peer: do-mpc (IPOPT through CasADi) on the same OCP, written as its documentation writes an MPC.

A discrete do-mpc model whose right-hand side is our RK4 step; references, disturbance and yaw are
time-varying parameters refreshed by ``tvp_fun`` every tick; stage and terminal costs, box bounds and the tilt
octagon as nonlinear constraints; ``make_step(x0)`` per tick (do-mpc warm-starts from its last solution).
"""

from __future__ import annotations

import warnings

import numpy as np

from companion.bench.peers.ocp import PeerMpc, cost_states, step_function
from companion.bench.peers.opti import IPOPT_TOL
from companion.control.types import MpcConfig
from companion.model.vehicle_model import VehicleModel

__all__ = ["DoMpc", "available"]


def available() -> str | None:
    """None if do-mpc imports, else why not (the ``peers`` extra: pip install 'mpcflight[peers]')."""
    try:
        with warnings.catch_warnings():  # it warns at import about optional features (ONNX, OPC UA, torch)
            warnings.simplefilter("ignore", UserWarning)
            import do_mpc  # noqa: F401
    except ImportError as exc:
        return f"do-mpc is not installed ({exc.name}); pip install 'mpcflight[peers]'"
    return None


class DoMpc(PeerMpc):
    name = "do-mpc"

    def __init__(self, model: VehicleModel, cfg: MpcConfig) -> None:
        import casadi as ca
        import do_mpc

        super().__init__(model, cfg)
        n = self.horizon_steps
        lim = self.limits
        m = do_mpc.model.Model("discrete", "SX")
        x = m.set_variable("_x", "x", shape=(9, 1))
        u = m.set_variable("_u", "u", shape=(3, 1))
        xi_ref = m.set_variable("_tvp", "xi_ref", shape=(8, 1))
        u_ref = m.set_variable("_tvp", "u_ref", shape=(3, 1))
        d = m.set_variable("_tvp", "d", shape=(3, 1))
        yaw = m.set_variable("_tvp", "yaw")
        yaw_cmd = m.set_variable("_tvp", "yaw_cmd")
        m.set_rhs("x", step_function(model, self.dt_s)(x, u, yaw, yaw_cmd, d))
        m.setup()

        mpc = do_mpc.controller.MPC(m)
        mpc.settings.n_horizon = n
        mpc.settings.t_step = self.dt_s
        mpc.settings.n_robust = 0
        mpc.settings.store_full_solution = True  # the predicted path, as our controllers report it
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0,
                                    "ipopt.tol": IPOPT_TOL, "ipopt.max_iter": 200}  # fmt: skip
        e = cost_states(x, yaw) - xi_ref
        du = u - u_ref
        lterm = ca.bilin(ca.diag(self.q_diag), e, e) + ca.bilin(ca.diag(self.r_diag), du, du)
        mterm = ca.bilin(ca.DM(self.p_term), e, e)
        mpc.set_objective(mterm=mterm, lterm=lterm)
        mpc.set_rterm(u=np.zeros(3))  # no input-rate penalty: eq. 13 has none
        big = 1e3 * self.oct_bound
        mpc.bounds["lower", "_u", "u"] = np.array([-big, -big, lim.min_thrust_n])
        mpc.bounds["upper", "_u", "u"] = np.array([big, big, lim.max_thrust_n])
        v_max = lim.max_speed_mps
        mpc.bounds["lower", "_x", "x"] = np.array([-np.inf] * 3 + [-v_max] * 3 + [-np.inf] * 3)
        mpc.bounds["upper", "_x", "x"] = np.array([np.inf] * 3 + [v_max] * 3 + [np.inf] * 3)
        rows = ca.DM(self.oct_rows)
        mpc.set_nl_cons("tilt_cmd_hi", rows @ u[0:2], ub=self.oct_bound)
        mpc.set_nl_cons("tilt_cmd_lo", -(rows @ u[0:2]), ub=self.oct_bound)
        tilt = cost_states(x, yaw)[6:8]
        mpc.set_nl_cons("tilt_hi", rows @ tilt, ub=self.oct_bound)
        mpc.set_nl_cons("tilt_lo", -(rows @ tilt), ub=self.oct_bound)
        self._tvp = mpc.get_tvp_template()
        mpc.set_tvp_fun(lambda t_now: self._tvp)
        mpc.setup()
        self._mpc = mpc
        self._started = False

    def reset(self) -> None:
        super().reset()
        self._started = False

    def _solve(self, x0: np.ndarray, dist: np.ndarray, yaw: float, yaw_cmd: float, xi_ref: np.ndarray,
               u_ref: np.ndarray, x_guess: np.ndarray, u_guess: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, str, int]:  # fmt: skip
        n = self.horizon_steps
        tvp = self._tvp
        for k in range(n + 1):
            tvp["_tvp", k, "xi_ref"] = xi_ref[k]
            tvp["_tvp", k, "u_ref"] = u_ref[min(k, n - 1)]
            tvp["_tvp", k, "d"] = dist
            tvp["_tvp", k, "yaw"] = yaw
            tvp["_tvp", k, "yaw_cmd"] = yaw_cmd
        mpc = self._mpc
        if not self._started:  # do-mpc's own initial guess; afterwards it warm-starts itself
            mpc.x0 = x0
            mpc.u0 = u_guess[0]
            mpc.set_initial_guess()
            self._started = True
        mpc.make_step(x0)
        stats = mpc.solver_stats
        status = "solved" if stats.get("success") else "failed"
        opt = mpc.opt_x_num_unscaled
        x = np.array([np.asarray(opt["_x", k, 0, -1]).ravel() for k in range(n + 1)])
        u = np.array([np.asarray(opt["_u", k, 0]).ravel() for k in range(n)])
        return u, x, status, int(stats.get("iter_count", 0))
