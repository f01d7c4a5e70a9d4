"""Peer: do-mpc (IPOPT through CasADi) on the same OCP, written as its documentation writes an MPC.

A discrete do-mpc model whose right-hand side is our RK4 step; references, disturbance and yaw are
time-varying parameters refreshed by ``tvp_fun`` every tick; stage and terminal costs, box bounds and the tilt
octagon as nonlinear constraints; ``make_step(x0)`` per tick (do-mpc warm-starts from its last solution).

Our glue around do-mpc is kept out of its time: the parameters go into the template as one vector and the
predicted path comes out of the solution vector, both through flat indices looked up once at set-up. Filling
``tvp_template['_tvp', k, name]`` entry by entry as do-mpc's examples do, and reading the path back the same
way, costs about 200 CasADi struct accesses per solve: more than IPOPT itself on this OCP (20 Hz, 30 steps),
which would measure casadi.tools, not do-mpc. ``store_full_solution`` stays at do-mpc's default (off): the
history it keeps is not part of solving.
"""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np

from companion.control.types import MpcConfig
from companion.model.state_layout import MPC_STATE
from companion.model.vehicle_model import VehicleModel
from mpcflight.bench.peers.ocp import PeerMpc, cost_states, step_function
from mpcflight.bench.peers.opti import IPOPT_TOL

__all__ = ["DoMpc", "available"]

# Optional: the ``peers`` extra. It warns at import about its own optional features (ONNX, OPC UA, torch).
_MISSING: str | None = None
try:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        import do_mpc
except ImportError as _exc:
    do_mpc = None
    _MISSING = f"do-mpc is not installed ({_exc.name}); pip install 'mpcflight[peers]'"


def available() -> str | None:
    """None if do-mpc imports, else why not (the ``peers`` extra: pip install 'mpcflight[peers]')."""
    return _MISSING


class DoMpc(PeerMpc):
    name = "do-mpc"

    def __init__(self, model: VehicleModel, cfg: MpcConfig) -> None:
        if do_mpc is None:
            raise RuntimeError(_MISSING)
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
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0,
                                    "ipopt.tol": IPOPT_TOL, "ipopt.max_iter": 200}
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
        tilt = cost_states(x, yaw)[MPC_STATE.att]
        mpc.set_nl_cons("tilt_hi", rows @ tilt, ub=self.oct_bound)
        mpc.set_nl_cons("tilt_lo", -(rows @ tilt), ub=self.oct_bound)
        self._tvp = mpc.get_tvp_template()
        mpc.set_tvp_fun(lambda t_now: self._tvp)
        mpc.setup()
        self._mpc = mpc
        self._started = False
        # flat indices into the template and the solution vector: (N + 1, size) per parameter, (N + 1, 9), (N, 3)
        self._tvp_index = {name: np.array([self._tvp.f["_tvp", k, name] for k in range(n + 1)]).reshape(n + 1, -1)
                           for name in ("xi_ref", "u_ref", "d", "yaw", "yaw_cmd")}
        self._x_index = np.array([mpc.opt_x.f["_x", k, 0, -1] for k in range(n + 1)])
        self._u_index = np.array([mpc.opt_x.f["_u", k, 0] for k in range(n)])

    def reset(self) -> None:
        super().reset()
        self._started = False

    def _solve(self, x0: np.ndarray, dist: np.ndarray, yaw: float, yaw_cmd: float, xi_ref: np.ndarray,
               u_ref: np.ndarray, x_guess: np.ndarray, u_guess: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, str, int]:
        index = self._tvp_index
        values = np.zeros(self._tvp.size)
        values[index["xi_ref"]] = xi_ref
        values[index["u_ref"]] = np.vstack([u_ref, u_ref[-1:]])  # stage n has no input: its row repeats n - 1
        values[index["d"]] = dist
        values[index["yaw"]] = yaw
        values[index["yaw_cmd"]] = yaw_cmd
        self._tvp.master = ca.DM(values)
        mpc = self._mpc
        if not self._started:  # do-mpc's own initial guess; afterwards it warm-starts itself
            mpc.x0 = x0
            mpc.u0 = u_guess[0]
            mpc.set_initial_guess()
            self._started = True
        mpc.make_step(x0)
        stats = mpc.solver_stats
        status = "solved" if stats.get("success") else "failed"
        solution = np.asarray(mpc.opt_x_num_unscaled.cat).ravel()
        return solution[self._u_index], solution[self._x_index], status, int(stats.get("iter_count", 0))
