"""The NMPC's prediction model (eq. 10-12): eq. 1 by RK4 on xi_N = [p(3), v(3), roll, pitch], yaw held.

The state is eq. 1's without yaw: the yaw is a parameter of the horizon (the commanded yaw, held), entered in
``symbolic.rk4_expr`` with the yaw command that keeps it still (yaw_cmd = yaw / k_yaw), so this is exactly
eq. 1's RK4 step restricted to constant yaw. Inputs u_N = [roll_cmd, pitch_cmd, thrust_n] (world Euler
angles, thrust along body z). The disturbance d (N, ENU) is held over the horizon, as the EKF hands it over.

One CasADi function linearises the whole horizon (Algorithm 2 step 2): for every stage it returns the next
state and the structural non-zeros of A = d xi+/d xi and B = d xi+/d u, in the order the QP's matrix needs.
It runs as native code compiled once into the cache (``flightcore.codegen.compile_functions``), or in CasADi's
virtual machine without a compiler; ``bench/bench_nmpc.py`` compares the two. In flight the NMPC evaluates it
inside the QP's data function (``horizon_function`` compiled into ``nmpc_qp``'s library), in the same call
that assembles the rows.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from companion.model import symbolic
from companion.model.state_layout import MPC_INPUT, MPC_STATE
from companion.model.vehicle_model import VehicleModel
from flightcore import codegen

# The horizon function unrolls N RK4 steps: -O1 compiles it in seconds where -O3 takes far longer, for little
# speed; no fused multiply-add keeps it the VM's arithmetic.
NMPC_CFLAGS = ("-O1", "-ffp-contract=off")

NX, NU = MPC_STATE.size, MPC_INPUT.size  # xi_N = MPC_STATE (roll, pitch at the held yaw), u_N = MPC_INPUT


def stage_expr(model: VehicleModel, xi: ca.SX, u: ca.SX, d: ca.SX, yaw: ca.SX, dt_s: float, substeps: int) -> ca.SX:
    """Eq. 12: xi_N[k+1] = f(xi_N[k], u_N[k], d) with yaw held (RK4 of eq. 1 from symbolic.py)."""
    x9 = ca.vertcat(xi, yaw)
    u4 = ca.vertcat(u[0], u[1], yaw / model.yaw.gain, u[2])
    return symbolic.rk4_expr(model, x9, u4, d, dt_s, substeps)[:NX]


class PredictionModel:
    """Numeric stage step and horizon linearisation of eq. 12 for one model, step length and horizon."""

    def __init__(
        self, model: VehicleModel, dt_s: float, horizon_steps: int, substeps: int = 1, compiled: bool = True
    ) -> None:
        if substeps < 1:
            raise ValueError(f"substeps: must be >= 1, got {substeps}")
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps: must be >= 1, got {horizon_steps}")
        xi, u = ca.SX.sym("xi", NX), ca.SX.sym("u", NU)
        d, yaw = ca.SX.sym("d", 3), ca.SX.sym("yaw")
        xi_next = stage_expr(model, xi, u, d, yaw, dt_s, substeps)
        jac_a, jac_b = ca.jacobian(xi_next, xi), ca.jacobian(xi_next, u)
        # structural non-zeros (row, col), column-major as CasADi stores them
        self.a_pattern = tuple(np.array(v, dtype=int) for v in jac_a.sparsity().get_triplet())
        self.b_pattern = tuple(np.array(v, dtype=int) for v in jac_b.sparsity().get_triplet())
        nz = ca.vertcat(*jac_a.nonzeros(), *jac_b.nonzeros())
        stage = ca.Function("nmpc_stage", [xi, u, d, yaw], [xi_next], ["xi", "u", "d", "yaw"], ["xi_next"])
        lin1 = ca.Function("nmpc_lin1", [xi, u, d, yaw], [xi_next, nz], ["xi", "u", "d", "yaw"], ["xi_next", "jac_nz"])
        horizon = lin1.map(f"nmpc_lin_n{horizon_steps}", "serial", horizon_steps, [2, 3], [])
        self.horizon_steps = horizon_steps
        self.horizon_function = horizon  # symbolic, for ``nmpc_qp``'s data function (which compiles it in)
        symbolic_stage = stage
        native = None
        if compiled:
            native = codegen.compile_functions([stage, horizon], f"nmpc_{horizon_steps}", NMPC_CFLAGS)
        self.compiled = native is not None
        if native is not None:
            stage, horizon = native[stage.name()], native[horizon.name()]
        self.stage_symbolic = symbolic_stage  # the same as an SX function, for callers building their own
        self._stage = codegen.Bound(stage)  # called per step of a rollout: no conversion per call
        self._stage_xi, self._stage_u, self._stage_d, self._stage_yaw = self._stage.args
        self._stage_next = self._stage.res[0]
        self._horizon = symbolic.NumericFunction(horizon)
        self.n_a = len(self.a_pattern[0])
        self.n_b = len(self.b_pattern[0])

    def _eval_stage(self, xi: np.ndarray, u: np.ndarray, dist_enu_n: np.ndarray, yaw_rad: float) -> np.ndarray:
        """One stage of eq. 12 in the bound result buffer (valid until the next call)."""
        self._stage_xi[:] = xi
        self._stage_u[:] = u
        self._stage_d[:] = dist_enu_n
        self._stage_yaw[0] = yaw_rad
        self._stage.eval()
        return self._stage_next

    def step(self, xi: np.ndarray, u: np.ndarray, dist_enu_n: np.ndarray, yaw_rad: float) -> np.ndarray:
        """One stage of eq. 12 (a copy)."""
        return self._eval_stage(xi, u, dist_enu_n, yaw_rad).copy()

    def step_into(
        self, out: np.ndarray, xi: np.ndarray, u: np.ndarray, dist_enu_n: np.ndarray, yaw_rad: float
    ) -> None:
        """``step`` written into ``out`` (8,) (no copy made)."""
        out[:] = self._eval_stage(xi, u, dist_enu_n, yaw_rad)

    def linearise(
        self, states: np.ndarray, inputs: np.ndarray, dist_enu_n: np.ndarray, yaw_rad: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At stages k = 0..N-1 of (states (>= N, 8), inputs (N, 3)): (xi_next (N, 8), A_nz (N, n_a), B_nz (N, n_b)).

        The arrays are views into reused storage, valid until the next call.
        """
        xi_next, nz = self.linearise_columns(states, inputs, dist_enu_n, yaw_rad)
        nz_t = nz.T
        return xi_next.T, nz_t[:, : self.n_a], nz_t[:, self.n_a :]

    def linearise_columns(
        self, states: np.ndarray, inputs: np.ndarray, dist_enu_n: np.ndarray, yaw_rad: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """``linearise`` in CasADi's layout, one column per stage: (xi_next (8, N), [A_nz; B_nz] (n_a + n_b, N))."""
        n = self.horizon_steps
        return self._horizon(states[:n].T, inputs.T, dist_enu_n, yaw_rad)

    def rollout(
        self, xi0: np.ndarray, inputs: np.ndarray, dist_enu_n: np.ndarray, yaw_rad: float
    ) -> np.ndarray:
        """States (len(inputs) + 1, 8) of eq. 12 driven by ``inputs`` from ``xi0``."""
        out = np.empty((inputs.shape[0] + 1, NX))
        out[0] = xi0
        self._stage_d[:] = dist_enu_n
        self._stage_yaw[0] = yaw_rad
        for k, u in enumerate(inputs):
            self._stage_xi[:] = out[k]
            self._stage_u[:] = u
            self._stage.eval()
            out[k + 1] = self._stage_next
        return out
