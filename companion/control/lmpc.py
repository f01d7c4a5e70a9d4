"""Linear MPC of the paper (section II-C, eq. 3-9, Algorithm 1) on OSQP.

Preparation (once, in ``__init__``): hover linearisation in the heading-free frame, ZOH discretisation,
terminal cost, and the QP itself, in one of two equivalent forms:

* ``"sparse"``: variables are every deviation state and input, the dynamics are equality constraints
  (eq. 8 with the affine term r carrying the reference, the disturbance and gravity); only l and u change.
* ``"condensed"``: the states are eliminated (Algorithm 1 step 3), leaving the 3N inputs and a dense
  Hessian; q, l and u change per solve, the matrices never do.

Feedback (``solve``): rotate the measured tilt into {hf}, build the reference and its feed-forward,
update the vectors, solve warm-started, apply eq. 3 back-rotation, eq. 9 compensation and the thrust map.
``bench/bench_lmpc.py`` compares the forms; the faster one is ``DEFAULT_FORMULATION``.
"""

from __future__ import annotations

import signal
import time
from typing import Literal

import numpy as np
import osqp
import scipy.sparse as sp

from companion.control.commands import command_from_plan_input
from companion.control.linear_model import (
    IU_ATT,
    IX_ATT,
    IX_POS,
    NU,
    NX,
    HoverLinearModel,
    dare_terminal,
)
from companion.control.types import ControlOutput, MpcConfig, PlanReplay, ReferenceWindow, ResolvedLimits
from companion.control.yaw import YawCommander, hf_from_world
from companion.model.vehicle_model import VehicleModel, dynamics_enu

Formulation = Literal["condensed", "sparse"]
DEFAULT_FORMULATION: Formulation = "sparse"

_STATUS = {
    osqp.SolverStatus.OSQP_SOLVED: "solved",
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE: "solved_inaccurate",
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE: "infeasible",
    osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE: "infeasible",
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE: "infeasible",
    osqp.SolverStatus.OSQP_DUAL_INFEASIBLE_INACCURATE: "infeasible",
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED: "max_iter",
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED: "time_limit",
    osqp.SolverStatus.OSQP_NON_CVX: "non_convex",
}


def osqp_status(status_val: int) -> str:
    """OSQP's status as one of our short names ("solved", "max_iter", "infeasible", ...).

    OSQP catches Ctrl-C itself while it solves, so the process's own SIGINT handler never sees a Ctrl-C
    that lands mid-solve; hand it on, so "interrupt" still means hold and land, not one failed tick.
    """
    try:
        status = osqp.SolverStatus(status_val)
    except ValueError:
        return "error"
    if status == osqp.SolverStatus.OSQP_SIGINT:
        signal.raise_signal(signal.SIGINT)
        return "interrupted"
    return _STATUS.get(status, "error")


def _check_vector(name: str, value: np.ndarray, size: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values {arr}")
    return arr


def predict_forward(
    model: VehicleModel,
    x0: np.ndarray,
    att_cmd_prev_rad: np.ndarray,
    thrust_prev_n: float,
    dist_enu_n: np.ndarray,
    delay_s: float,
    max_step_s: float = 0.002,
) -> np.ndarray:
    """State after ``delay_s`` of eq. 1 with the input already being applied (RK4), solved from there.

    Compensates the computation delay: the command computed now acts when the vehicle has moved on.
    """
    x = _check_vector("x0", x0, 9).copy()
    att_cmd = _check_vector("att_cmd_prev_rad", att_cmd_prev_rad, 3)
    dist = _check_vector("dist_enu_n", dist_enu_n, 3)
    if not np.isfinite(thrust_prev_n):
        raise ValueError(f"thrust_prev_n: must be finite, got {thrust_prev_n}")
    if not np.isfinite(delay_s) or delay_s < 0.0:
        raise ValueError(f"delay_s: must be finite and >= 0, got {delay_s}")
    if delay_s == 0.0:
        return x
    steps = max(1, int(np.ceil(delay_s / max_step_s)))
    h = delay_s / steps

    def f(s: np.ndarray) -> np.ndarray:
        return dynamics_enu(model, s, att_cmd, thrust_prev_n, dist)

    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def _polygon_rows(max_tilt_rad: float) -> tuple[np.ndarray, float]:
    """Octagon inscribed in the tilt disc: rows over (roll, pitch) at 0/45/90/135 deg and their bound."""
    c = 1.0 / np.sqrt(2.0)
    rows = np.array([[1.0, 0.0], [0.0, 1.0], [c, c], [c, -c]])
    return rows, max_tilt_rad * np.cos(np.pi / 8.0)


class _Constraints:
    """Per-step rows on absolute states (k = 1..N) and inputs (k = 0..N-1), shared by both forms."""

    def __init__(self, limits: ResolvedLimits) -> None:
        poly, bound = _polygon_rows(limits.max_tilt_rad)
        # states: speed box on v, tilt octagon on (roll_hf, pitch_hf)
        cx = np.zeros((3 + 4, NX))
        cx[0:3, 3:6] = np.eye(3)
        cx[3:7, IX_ATT] = poly
        self.cx = cx
        self.ux = np.concatenate([np.full(3, limits.max_speed_mps), np.full(4, bound)])
        self.lx = -self.ux
        # inputs: tilt octagon on the commands, thrust range
        cu = np.zeros((4 + 1, NU))
        cu[0:4, IU_ATT] = poly
        cu[4, 2] = 1.0
        self.cu = cu
        self.uu = np.concatenate([np.full(4, bound), [limits.max_thrust_n]])
        self.lu = np.concatenate([np.full(4, -bound), [limits.min_thrust_n]])
        self._tiled: np.ndarray | None = None

    def state_bounds(self, xi0: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(N, 7) bounds; never tighter than the measured state, so a gust above the limit stays feasible."""
        now = np.abs(self.cx @ xi0)
        if np.all(now <= self.ux):
            if self._tiled is None or self._tiled.shape[0] != n:
                self._tiled = np.tile(self.ux, (n, 1))
            return -self._tiled, self._tiled
        upper = np.tile(np.maximum(self.ux, now), (n, 1))
        return -upper, upper


class _QpBase:
    """Common data: prediction matrices, weights, constraint rows, the OSQP instance."""

    def __init__(self, lin: HoverLinearModel, cfg: MpcConfig, cons: _Constraints, p_term: np.ndarray) -> None:
        self.n = cfg.horizon_steps
        self.a, self.b = lin.a, lin.b
        self.q = np.diag(cfg.weights.q_diag)
        self.r = np.diag(cfg.weights.r_diag)
        self.p_term = p_term
        self.cons = cons
        self.settings = cfg.qp.osqp_kwargs()
        self.prob = osqp.OSQP()

    def solve(
        self, dxi0: np.ndarray, r: np.ndarray, xi_ref: np.ndarray, u_ref: np.ndarray, xi0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        """-> (du (N, 3), dxi (N + 1, 8), status, iterations)."""
        raise NotImplementedError

    def reset(self) -> None:
        self.prob.warm_start(x=np.zeros(self.prob.n), y=np.zeros(self.prob.m))


class _SparseQp(_QpBase):
    def __init__(self, lin: HoverLinearModel, cfg: MpcConfig, cons: _Constraints, p_term: np.ndarray) -> None:
        super().__init__(lin, cfg, cons, p_term)
        n = self.n
        nxs = NX * (n + 1)
        self.nxs = nxs
        p = sp.block_diag([sp.kron(sp.eye(n), self.q), self.p_term, sp.kron(sp.eye(n), self.r)], format="csc")
        # dynamics: -A dxi_k + dxi_{k+1} - B du_k = r_k ; dxi_0 = measured
        ax = sp.kron(sp.eye(n + 1), -sp.eye(NX)) + sp.kron(sp.eye(n + 1, k=-1), self.a)
        bu = sp.kron(sp.vstack([sp.csc_matrix((1, n)), sp.eye(n)]), self.b)
        a_eq = -sp.hstack([ax, bu])  # rows: dxi_0 ... ; sign so that row k+1 = dxi_{k+1} - A dxi_k - B du_k
        cx_blk = sp.hstack(
            [
                sp.csc_matrix((n * cons.cx.shape[0], NX)),
                sp.kron(sp.eye(n), cons.cx),
                sp.csc_matrix((n * cons.cx.shape[0], NU * n)),
            ]
        )
        cu_blk = sp.hstack([sp.csc_matrix((n * cons.cu.shape[0], nxs)), sp.kron(sp.eye(n), cons.cu)])
        a_mat = sp.vstack([a_eq, cx_blk, cu_blk], format="csc")
        self.m_eq = nxs
        self.m_x = n * cons.cx.shape[0]
        m = a_mat.shape[0]
        self.prob.setup(p, np.zeros(p.shape[0]), a_mat, -np.ones(m), np.ones(m), **self.settings)
        self._l = np.zeros(m)
        self._u = np.zeros(m)

    def solve(
        self, dxi0: np.ndarray, r: np.ndarray, xi_ref: np.ndarray, u_ref: np.ndarray, xi0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        n, cons = self.n, self.cons
        eq = np.concatenate([dxi0, r.ravel()])
        lx, ux = cons.state_bounds(xi0, n)
        cx_ref = xi_ref[1:] @ cons.cx.T
        cu_ref = u_ref @ cons.cu.T
        lo, hi = self._l, self._u
        lo[: self.m_eq] = eq
        hi[: self.m_eq] = eq
        s = slice(self.m_eq, self.m_eq + self.m_x)
        lo[s] = (lx - cx_ref).ravel()
        hi[s] = (ux - cx_ref).ravel()
        s = slice(self.m_eq + self.m_x, None)
        lo[s] = (cons.lu - cu_ref).ravel()
        hi[s] = (cons.uu - cu_ref).ravel()
        self.prob.update(l=lo, u=hi)
        res = self.prob.solve(raise_error=False)
        z = res.x
        dxi = z[: self.nxs].reshape(n + 1, NX)
        du = z[self.nxs :].reshape(n, NU)
        return du, dxi, osqp_status(res.info.status_val), int(res.info.iter)


class _CondensedQp(_QpBase):
    def __init__(self, lin: HoverLinearModel, cfg: MpcConfig, cons: _Constraints, p_term: np.ndarray) -> None:
        super().__init__(lin, cfg, cons, p_term)
        n = self.n
        # X = [dxi_1..dxi_N] = Phi dxi_0 + Gamma dU + Lam r
        powers = [np.eye(NX)]
        for _ in range(n):
            powers.append(self.a @ powers[-1])
        phi = np.vstack(powers[1:])
        gamma = np.zeros((NX * n, NU * n))
        lam = np.zeros((NX * n, NX * n))
        for i in range(n):
            for j in range(i + 1):
                gamma[NX * i : NX * (i + 1), NU * j : NU * (j + 1)] = powers[i - j] @ self.b
                lam[NX * i : NX * (i + 1), NX * j : NX * (j + 1)] = powers[i - j]
        gamma[np.abs(gamma) < 1e-14] = 0.0
        lam[np.abs(lam) < 1e-14] = 0.0
        qbar = sp.block_diag([self.q] * (n - 1) + [self.p_term], format="csr")
        gamma_s = sp.csr_matrix(gamma)
        self.phi = phi
        self.lam = sp.csr_matrix(lam)
        self.gamma = gamma_s
        self.g_q = (gamma_s.T @ qbar).tocsr()  # q = Gamma' Qbar w
        hess = (gamma_s.T @ qbar @ gamma_s + sp.kron(sp.eye(n), self.r)).toarray()
        hess = 0.5 * (hess + hess.T)
        hess[np.abs(hess) < 1e-12] = 0.0
        cx_n = sp.kron(sp.eye(n), cons.cx, format="csr")
        self.cx_n = cx_n
        a_state = (cx_n @ gamma_s).toarray()
        a_state[np.abs(a_state) < 1e-14] = 0.0
        a_mat = sp.vstack([sp.csc_matrix(a_state), sp.kron(sp.eye(n), cons.cu)], format="csc")
        self.m_x = a_state.shape[0]
        m = a_mat.shape[0]
        self.prob.setup(
            sp.triu(sp.csc_matrix(hess), format="csc"),
            np.zeros(NU * n),
            a_mat,
            -np.ones(m),
            np.ones(m),
            **self.settings,
        )
        self._l = np.zeros(m)
        self._u = np.zeros(m)

    def solve(
        self, dxi0: np.ndarray, r: np.ndarray, xi_ref: np.ndarray, u_ref: np.ndarray, xi0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        n, cons = self.n, self.cons
        w = self.phi @ dxi0 + self.lam @ r.ravel()  # free response of the deviations
        q = self.g_q @ w
        lx, ux = cons.state_bounds(xi0, n)
        cw = (self.cx_n @ w).reshape(n, -1) + xi_ref[1:] @ cons.cx.T
        cu_ref = u_ref @ cons.cu.T
        lo, hi = self._l, self._u
        lo[: self.m_x] = (lx - cw).ravel()
        hi[: self.m_x] = (ux - cw).ravel()
        lo[self.m_x :] = (cons.lu - cu_ref).ravel()
        hi[self.m_x :] = (cons.uu - cu_ref).ravel()
        self.prob.update(q=q, l=lo, u=hi)
        res = self.prob.solve(raise_error=False)
        du_flat = res.x
        dxi = np.vstack([dxi0, (w + self.gamma @ du_flat).reshape(n, NX)])
        return du_flat.reshape(n, NU), dxi, osqp_status(res.info.status_val), int(res.info.iter)


class LinearMpc(PlanReplay):
    """The paper's LMPC (Controller protocol). ``x0`` ENU [p, v, roll, pitch, yaw], ``dist_enu_n`` in N."""

    name = "lmpc"

    def __init__(
        self,
        model: VehicleModel,
        cfg: MpcConfig | None = None,
        formulation: Formulation = DEFAULT_FORMULATION,
    ) -> None:
        self.model = model
        self.cfg = cfg if cfg is not None else MpcConfig()
        if formulation not in ("condensed", "sparse"):
            raise ValueError(f"formulation: expected 'condensed' or 'sparse', got {formulation!r}")
        self.formulation = formulation
        self.dt_s = self.cfg.dt_s
        self.horizon_steps = self.cfg.horizon_steps
        self.limits = self.cfg.limits(model)
        self.lin = HoverLinearModel.build(model, self.dt_s)
        w = self.cfg.weights
        if w.terminal == "dare":
            try:
                self.p_term = dare_terminal(self.lin.a, self.lin.b, w.q_diag, w.r_diag)
            except (np.linalg.LinAlgError, ValueError) as exc:
                raise ValueError(f"weights.terminal: DARE has no stabilising solution ({exc})") from exc
        else:
            self.p_term = float(w.terminal) * np.diag(w.q_diag)
        self._cons = _Constraints(self.limits)
        qp_cls = _SparseQp if formulation == "sparse" else _CondensedQp
        self._qp = qp_cls(self.lin, self.cfg, self._cons, self.p_term)
        self._yaw = YawCommander(self.cfg.yaw_rate_max_radps, self.dt_s)
        self._grid_s = self.dt_s * np.arange(self.horizon_steps + 1)
        self._plan: np.ndarray | None = None
        self._plan_tick = 0
        self._tick = 0

    # --- Controller protocol -------------------------------------------------------------------------

    def reset(self) -> None:
        self._qp.reset()
        self._yaw.reset()
        self._plan = None

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        self._tick += 1  # a tick elapses even when the input is rejected, so shifted plans stay aligned
        x0 = _check_vector("x0", x0, 9)
        dist = _check_vector("dist_enu_n", dist_enu_n, 3)
        self._check_reference(ref)
        t_start = time.perf_counter()
        roll_hf, pitch_hf = hf_from_world(x0[6], x0[7], x0[8])
        xi0 = np.array([*x0[:6], roll_hf, pitch_hf])
        xi_ref, u_ref, d_eff = self.reference(ref, dist, float(x0[8]))
        r = self._affine_terms(xi_ref, u_ref, d_eff)
        du, dxi, status, iters = self._qp.solve(xi0 - xi_ref[0], r, xi_ref, u_ref, xi0)
        solve_time = time.perf_counter() - t_start

        u_plan = du + u_ref
        predicted = dxi + xi_ref
        if status in self.cfg.accepted_statuses:
            self._plan = u_plan
            self._plan_tick = self._tick
        yaw_ref = None if ref.yaw_rad is None else float(ref.yaw_rad[0])
        yaw_cmd = self._yaw.update(float(x0[8]), yaw_ref)
        att_cmd, thrust_n, thrust_norm = command_from_plan_input(self.model, self.limits, u_plan[0], x0[6:9], yaw_cmd)
        return ControlOutput(
            att_cmd_rad=att_cmd,
            thrust_n=thrust_n,
            thrust_norm=thrust_norm,
            predicted_pos_enu_m=predicted[:, IX_POS],
            predicted_inputs=u_plan,
            status=status,
            solver_iterations=iters,
            solve_time_s=solve_time,
            controller=self.name,
        )

    # --- pieces, public for tests, the fallback and the NMPC ---------------------------------------------

    def reference(
        self, ref: ReferenceWindow, dist_enu_n: np.ndarray, yaw_rad: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xi_ref (N+1, 8), u_ref (N, 3), d_eff (N+1, 3)) for the reference mode, compensating ``d``.

        The attitude command reference moves the first-order attitude exactly along the reference attitude.
        With ``cfg.trim_correction`` the reference attitude is eq. 1's exact trim and the disturbance held in
        r is the EKF's d plus the hover linearisation's residual at that trim, so that the linear model and
        eq. 1 agree along the reference: hover against a constant disturbance is offset-free.
        """
        n = self.horizon_steps
        lin = self.lin
        xi_ref = np.empty((n + 1, NX))
        xi_ref[:, IX_POS] = ref.pos_enu_m[: n + 1]
        if self.cfg.reference_mode == "full":
            vel = ref.vel_enu_mps[: n + 1]
            acc = ref.acc_enu_mps2[: n + 1]
        else:
            vel = acc = np.zeros((1, 3))
        xi_ref[:, 3:6] = vel
        if self.cfg.trim_correction:
            att_hf, thrust_z, residual = lin.exact_trim(vel, acc, dist_enu_n, yaw_rad)
            d_eff = dist_enu_n + residual
        else:
            att_hf, thrust_z = lin.trim(vel, acc, dist_enu_n)
            d_eff = np.broadcast_to(dist_enu_n, vel.shape)
        xi_ref[:, IX_ATT] = att_hf
        u_ref = np.empty((n, NU))
        u_ref[:, IU_ATT] = lin.attitude_command_for(xi_ref[:-1, IX_ATT], xi_ref[1:, IX_ATT])
        u_ref[:, 2] = thrust_z[:-1] if thrust_z.shape[0] > 1 else thrust_z[0]
        return xi_ref, u_ref, np.broadcast_to(d_eff, (n + 1, 3))

    def _affine_terms(self, xi_ref: np.ndarray, u_ref: np.ndarray, d_eff: np.ndarray) -> np.ndarray:
        """Eq. 8: r_k = A xi_ref_k + B u_ref_k + Bd d_k - xi_ref_{k+1} (gravity folded into the Bd term)."""
        forcing = (d_eff[:-1] + self.lin.gravity_force_n()) @ self.lin.bd.T
        return xi_ref[:-1] @ self.lin.a.T + u_ref @ self.lin.b.T + forcing - xi_ref[1:]


    def _check_reference(self, ref: ReferenceWindow) -> None:
        if not isinstance(ref, ReferenceWindow):
            raise TypeError(f"ref: expected a ReferenceWindow, got {type(ref).__name__}")
        if ref.steps < self.horizon_steps:
            raise ValueError(f"ReferenceWindow.t_s: {ref.steps + 1} points, the horizon needs {self.horizon_steps + 1}")
        offsets = ref.t_s[: self.horizon_steps + 1] - ref.t_s[0]
        if np.max(np.abs(offsets - self._grid_s)) > 1e-6 + 1e-3 * self.dt_s:
            raise ValueError(
                f"ReferenceWindow.t_s: not sampled at the controller's dt {self.dt_s:.6f} s "
                f"(first spacing {ref.t_s[1] - ref.t_s[0]:.6f} s)"
            )
