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

import time
from typing import Literal

import numpy as np
import scipy.sparse as sp

from companion.control.commands import command_from_plan_input
from companion.control.linear_model import (
    IU_ATT,
    IX_ATT,
    IX_POS,
    NU,
    NX,
    HoverLinearModel,
    TrimWorkspace,
)
from companion.control.mpc_common import (
    QpSolver,
    check_reference,
    check_vector,
    osqp_status,
    terminal_cost,
)
from companion.control.types import ControlOutput, MpcConfig, PlanReplay, ReferenceWindow, ResolvedLimits
from companion.control.yaw import YawCommander, hf_from_world
from companion.model.vehicle_model import VehicleModel

__all__ = ["DEFAULT_FORMULATION", "Formulation", "LinearMpc", "osqp_status"]

Formulation = Literal["condensed", "sparse"]
# OSQP stopped by its caps (max_iter, time limit), with or without its own "inaccurate" verdict on the iterate
_CAPPED_STATUSES = frozenset({"max_iter", "time_limit", "solved_inaccurate"})
DEFAULT_FORMULATION: Formulation = "sparse"


def _polygon_rows(max_tilt_rad: float) -> tuple[np.ndarray, float]:
    """Octagon inscribed in the tilt disc: rows over (roll, pitch) at 0/45/90/135 deg and their bound."""
    c = 1.0 / np.sqrt(2.0)
    rows = np.array([[1.0, 0.0], [0.0, 1.0], [c, c], [c, -c]])
    return rows, max_tilt_rad * np.cos(np.pi / 8.0)


class _Constraints:
    """Per-step rows on absolute states (k = 1..N) and inputs (k = 0..N-1), shared by both forms.

    The attitude follows its command with the model's gain k (steady state k * cmd), so the state's tilt
    octagon is the command's scaled by the larger of the roll/pitch gains: a command held at its bound
    reaches it, and the state rows never bind together with the command rows. With both at the same bound
    (k = 1.012 on default_quad) a tilt-saturated plan makes every stage's state row active just inside its
    command row, a degenerate active set along which OSQP needed thousands of iterations (PX4 SIH Lissajous
    (2): 463 of 1391 ticks at 300 or more; bench/replay_lmpc_log.py).
    """

    def __init__(self, limits: ResolvedLimits, n: int, att_gain: float = 1.0) -> None:
        poly, bound = _polygon_rows(limits.max_tilt_rad)
        # states: speed box on v, tilt octagon on (roll_hf, pitch_hf)
        cx = np.zeros((3 + 4, NX))
        cx[0:3, 3:6] = np.eye(3)
        cx[3:7, IX_ATT] = poly
        self.cx = cx
        self.cx_t = np.ascontiguousarray(cx.T)
        state_bound = bound * max(float(att_gain), 1.0)
        self.ux = np.concatenate([np.full(3, limits.max_speed_mps), np.full(4, state_bound)])
        self.lx = -self.ux
        # inputs: tilt octagon on the commands, thrust range
        cu = np.zeros((4 + 1, NU))
        cu[0:4, IU_ATT] = poly
        cu[4, 2] = 1.0
        self.cu = cu
        self.cu_t = np.ascontiguousarray(cu.T)
        self.uu = np.concatenate([np.full(4, bound), [limits.max_thrust_n]])
        self.lu = np.concatenate([np.full(4, -bound), [limits.min_thrust_n]])
        self.ux_tiled = np.tile(self.ux, (n, 1))
        self.uu_tiled = np.tile(self.uu, (n, 1))
        self.lu_tiled = np.tile(self.lu, (n, 1))

    def state_upper(self, xi0: np.ndarray) -> np.ndarray:
        """(N, 7) upper bounds (lower = -upper); never tighter than the measured state, so a gust above the
        limit stays feasible. The usual case returns the precomputed tiled limits (do not modify)."""
        now = np.abs(self.cx @ xi0)
        if (now <= self.ux).all():
            return self.ux_tiled
        return np.tile(np.maximum(self.ux, now), (self.ux_tiled.shape[0], 1))

    def fill_bounds(
        self,
        xi0: np.ndarray,
        xi_ref: np.ndarray,
        u_ref: np.ndarray,
        state_lo: np.ndarray,
        state_hi: np.ndarray,
        input_lo: np.ndarray,
        input_hi: np.ndarray,
        scratch_x: np.ndarray,
        scratch_u: np.ndarray,
    ) -> None:
        """Bounds of the deviation rows in place: limits minus the reference's row values."""
        ref_x = np.matmul(xi_ref[1:], self.cx_t, out=scratch_x)
        upper = self.state_upper(xi0)
        np.subtract(upper, ref_x, out=state_hi)
        np.negative(upper, out=state_lo)
        state_lo -= ref_x
        ref_u = np.matmul(u_ref, self.cu_t, out=scratch_u)
        np.subtract(self.uu_tiled, ref_u, out=input_hi)
        np.subtract(self.lu_tiled, ref_u, out=input_lo)


class _QpBase:
    """Common data: prediction matrices, weights, constraint rows, the OSQP problem.

    Warm start: OSQP's own, the last solution. (The last solution shifted by one stage was tried: one
    iteration fewer along a Lissajous, but hundreds more when the limits saturate, its shifted multipliers
    being far off there; bench/bench_lmpc.py.)
    """

    def __init__(self, lin: HoverLinearModel, cfg: MpcConfig, cons: _Constraints, p_term: np.ndarray) -> None:
        self.n = cfg.horizon_steps
        self.a, self.b = lin.a, lin.b
        self.q = np.diag(cfg.weights.q_diag)
        self.r = np.diag(cfg.weights.r_diag)
        self.p_term = p_term
        self.cons = cons
        self.settings = cfg.osqp_kwargs()
        self.solver = QpSolver()
        self.prob = self.solver.prob  # PlanReplay.update_qp_settings changes settings in place through it
        self.r_affine = np.zeros((self.n, NX))  # eq. 8's affine terms, written by the caller before ``solve``

    def solve(
        self, dxi0: np.ndarray, xi_ref: np.ndarray, u_ref: np.ndarray, xi0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        """-> (du (N, 3), dxi (N + 1, 8), status, iterations), with eq. 8's r_k in ``self.r_affine`` (N, 8)."""
        raise NotImplementedError

    def reset(self) -> None:
        self.solver.reset()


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
        nrx, nru = cons.cx.shape[0], cons.cu.shape[0]
        cx_blk = sp.hstack(
            [sp.csc_matrix((n * nrx, NX)), sp.kron(sp.eye(n), cons.cx), sp.csc_matrix((n * nrx, NU * n))]
        )
        cu_blk = sp.hstack([sp.csc_matrix((n * nru, nxs)), sp.kron(sp.eye(n), cons.cu)])
        a_mat = sp.vstack([a_eq, cx_blk, cu_blk], format="csc")
        self.m_eq = nxs
        self.m_x = n * nrx
        m = a_mat.shape[0]
        self.solver.setup(p, np.zeros(p.shape[0]), a_mat, -np.ones(m), np.ones(m), self.settings)
        # bounds, updated in place through views of the row blocks
        self._l = np.zeros(m)
        self._u = np.zeros(m)
        lo, hi, m_eq, m_x = self._l, self._u, self.m_eq, self.m_x
        self._lo_eq, self._hi_eq = lo[:m_eq], hi[:m_eq]
        self.r_affine = lo[NX:m_eq].reshape(n, NX)  # the dynamics rows' bounds are r itself: written there directly
        self._lo_x, self._hi_x = lo[m_eq : m_eq + m_x].reshape(n, nrx), hi[m_eq : m_eq + m_x].reshape(n, nrx)
        self._lo_u, self._hi_u = lo[m_eq + m_x :].reshape(n, nru), hi[m_eq + m_x :].reshape(n, nru)
        self._scratch_x, self._scratch_u = np.empty((n, nrx)), np.empty((n, nru))

    def solve(
        self, dxi0: np.ndarray, xi_ref: np.ndarray, u_ref: np.ndarray, xi0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        self._l[:NX] = dxi0
        self._hi_eq[:] = self._lo_eq
        self.cons.fill_bounds(
            xi0, xi_ref, u_ref, self._lo_x, self._hi_x, self._lo_u, self._hi_u, self._scratch_x, self._scratch_u
        )
        self.solver.update_vectors(lo=self._l, hi=self._u)
        z, _, status, iters = self.solver.solve()
        dxi = z[: self.nxs].reshape(self.n + 1, NX)
        du = z[self.nxs :].reshape(self.n, NU)
        return du, dxi, status, iters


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
        nrx, nru = cons.cx.shape[0], cons.cu.shape[0]
        self.m_x = a_state.shape[0]
        m = a_mat.shape[0]
        p_upper = sp.triu(sp.csc_matrix(hess), format="csc")
        self.solver.setup(p_upper, np.zeros(NU * n), a_mat, -np.ones(m), np.ones(m), self.settings)
        self._l = np.zeros(m)
        self._u = np.zeros(m)
        lo, hi, m_x = self._l, self._u, self.m_x
        self._lo_x, self._hi_x = lo[:m_x].reshape(n, nrx), hi[:m_x].reshape(n, nrx)
        self._lo_u, self._hi_u = lo[m_x:].reshape(n, nru), hi[m_x:].reshape(n, nru)
        self._scratch_x, self._scratch_u = np.empty((n, nrx)), np.empty((n, nru))

    def solve(
        self, dxi0: np.ndarray, xi_ref: np.ndarray, u_ref: np.ndarray, xi0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        n = self.n
        w = self.phi @ dxi0 + self.lam @ self.r_affine.ravel()  # free response of the deviations
        q = self.g_q @ w
        self.cons.fill_bounds(
            xi0, xi_ref, u_ref, self._lo_x, self._hi_x, self._lo_u, self._hi_u, self._scratch_x, self._scratch_u
        )
        cw = (self.cx_n @ w).reshape(n, -1)  # the free response's share of the state rows
        self._lo_x -= cw
        self._hi_x -= cw
        self.solver.update_vectors(q=q, lo=self._l, hi=self._u)
        du_flat, _, status, iters = self.solver.solve()
        dxi = np.vstack([dxi0, (w + self.gamma @ du_flat).reshape(n, NX)])
        return du_flat.reshape(n, NU), dxi, status, iters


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
        self.horizon_steps = n = self.cfg.horizon_steps
        self.limits = self.cfg.limits(model)
        self.lin = HoverLinearModel.build(model, self.dt_s)
        self.p_term = terminal_cost(self.lin, self.cfg.weights)
        self._cons = _Constraints(self.limits, n, float(max(model.roll.gain, model.pitch.gain)))
        qp_cls = _SparseQp if formulation == "sparse" else _CondensedQp
        self._qp = qp_cls(self.lin, self.cfg, self._cons, self.p_term)
        self._yaw = YawCommander(self.cfg.yaw_rate_max_radps, self.dt_s)
        self._grid_s = self.dt_s * np.arange(n + 1)
        # eq. 8's r_k = [A B Bd] [xi_ref_k; u_ref_k; d_k] + Bd m g - xi_ref_{k+1}, as one product per tick
        lin = self.lin
        self._abd_t = np.ascontiguousarray(np.vstack([lin.a.T, lin.b.T, lin.bd.T]))
        self._gravity_r = lin.bd @ lin.gravity_force_n()
        # per-tick storage: one row per stage [xi_ref | u_ref | d_eff] (u_ref's row N unused), so that eq. 8's
        # r is a single product of its first N rows; the trim and the attitude commands are written in place
        self._stack = np.zeros((n + 1, NX + NU + 3))
        self._xi_ref = self._stack[:, :NX]
        self._u_ref = self._stack[:n, NX : NX + NU]
        self._d_eff = self._stack[:, NX + NU :]
        self._trim = TrimWorkspace(model, n + 1)
        self._hover_va = np.zeros((n + 1, 3))  # "position" mode: the velocity and acceleration of hover
        self._a_att = np.diag(lin.a[IX_ATT, IX_ATT]).copy()  # attitude_command_for's first-order step
        self._inv_b_att = 1.0 / np.diag(lin.b[IX_ATT, IU_ATT])
        self._xi0 = np.empty(NX)
        self._dxi0 = np.empty(NX)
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
        x0 = check_vector("x0", x0, 9)
        dist = check_vector("dist_enu_n", dist_enu_n, 3)
        check_reference(ref, self.horizon_steps, self.dt_s, self._grid_s)
        t_start = time.perf_counter()
        xi0 = self._xi0
        xi0[:6] = x0[:6]
        xi0[6], xi0[7] = hf_from_world(x0[6], x0[7], x0[8])
        self._reference_into(ref, dist, float(x0[8]))
        xi_ref, u_ref = self._xi_ref, self._u_ref
        self._affine_into(self._qp.r_affine)
        du, dxi, status, iters = self._qp.solve(np.subtract(xi0, xi_ref[0], out=self._dxi0), xi_ref, u_ref, xi0)
        solve_time = time.perf_counter() - t_start
        info: dict[str, float | int | str | bool] = {}
        if status in _CAPPED_STATUSES and self._capped_ok(iters):
            info["osqp_status"] = status
            status = "solved_capped"

        u_plan = du + u_ref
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
            predicted_pos_enu_m=dxi[:, IX_POS] + xi_ref[:, IX_POS],
            predicted_inputs=u_plan,
            status=status,
            solver_iterations=iters,
            solve_time_s=solve_time,
            controller=self.name,
            info=info,
        )

    def _capped_ok(self, iters: int) -> bool:
        """A solve stopped by the iteration or time cap is a valid plan when it ran long enough from its warm
        start and its primal residual (dynamics, limits) is small (``MpcConfig.capped_prim_res_max``)."""
        cfg = self.cfg
        return iters >= cfg.capped_min_iter and self._qp.solver.prim_res <= cfg.capped_prim_res_max

    # --- pieces, public for tests, the fallback and the NMPC ---------------------------------------------

    def reference(
        self, ref: ReferenceWindow, dist_enu_n: np.ndarray, yaw_rad: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xi_ref (N+1, 8), u_ref (N, 3), d_eff (N+1, 3)) for the reference mode, compensating ``d``.

        The attitude command reference moves the first-order attitude exactly along the reference attitude.
        With ``cfg.trim_correction`` the reference attitude is eq. 1's exact trim and the disturbance held in
        r is the EKF's d plus the hover linearisation's residual at that trim, so that the linear model and
        eq. 1 agree along the reference: hover against a constant disturbance is offset-free.
        Returns copies; ``solve`` uses the same computation in place.
        """
        self._reference_into(ref, np.asarray(dist_enu_n, dtype=float), yaw_rad)
        return self._xi_ref.copy(), self._u_ref.copy(), self._d_eff.copy()

    def _reference_into(self, ref: ReferenceWindow, dist_enu_n: np.ndarray, yaw_rad: float) -> None:
        """:meth:`reference` into ``_xi_ref``, ``_u_ref``, ``_d_eff`` (views of ``_stack``)."""
        n = self.horizon_steps
        xi_ref, u_ref = self._xi_ref, self._u_ref
        xi_ref[:, IX_POS] = ref.pos_enu_m[: n + 1]
        if self.cfg.reference_mode == "full":
            vel = ref.vel_enu_mps[: n + 1]
            acc = ref.acc_enu_mps2[: n + 1]
        else:
            vel = acc = self._hover_va
        xi_ref[:, 3:6] = vel
        if self.cfg.trim_correction:
            trim = self._trim
            trim.solve(vel, acc, dist_enu_n, yaw_rad)
            att_hf, thrust_z = trim.att_hf, trim.fz
            np.add(trim.residual, dist_enu_n, out=self._d_eff)
        else:
            att_hf, thrust_z = self.lin.trim(vel, acc, dist_enu_n)
            self._d_eff[:] = dist_enu_n
        xi_ref[:, IX_ATT] = att_hf
        # HoverLinearModel.attitude_command_for, in place: (next - a now) / b
        u_att = np.multiply(xi_ref[:-1, IX_ATT], self._a_att, out=u_ref[:, IU_ATT])
        np.subtract(xi_ref[1:, IX_ATT], u_att, out=u_att)
        u_att *= self._inv_b_att
        u_ref[:, 2] = thrust_z[:-1]

    def _affine_into(self, out: np.ndarray) -> np.ndarray:
        """Eq. 8 into ``out`` (N, 8): r_k = A xi_ref_k + B u_ref_k + Bd d_k - xi_ref_{k+1} (gravity in the Bd term)."""
        n = self.horizon_steps
        r = np.matmul(self._stack[:n], self._abd_t, out=out)
        r += self._gravity_r
        r -= self._xi_ref[1:]
        return r
