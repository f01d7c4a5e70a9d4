"""The one QP of an RTI-SQP iteration (Algorithm 2 steps 2-6) on OSQP, sparse, pattern fixed at start-up.

Variables are the deviations from the reference, z = w - w_ref with w = (xi_0..xi_N, u_0..u_{N-1}), laid out as
the LMPC's sparse form; the problem is linearised at the guess w_g. Deviations from the reference (rather than
the step w - w_g) keep OSQP's relative residuals meaningful when the step vanishes but the multipliers do not:
with the step as variable a warm start at the solution sends its adaptive rho to 1e5 and never terminates.
The Hessian is Gauss-Newton of eq. 13, i.e. the LMPC's block-diagonal (Q, terminal P, R) seen from world Euler
angles at the horizon's yaw, plus the curvature of the active true-tilt rows (see ``assemble``).

Rows, per stage, like the LMPC's:

* dynamics (eq. 14 linearised): xi_0 = xi_hat_0, xi_{k+1} = f(w_g,k) + A_k (xi_k - xi_g,k) + B_k (u_k - u_g,k);
* states k = 1..N: speed box; the true tilt cos(roll) cos(pitch) >= cos(max_tilt), linearised at the guess;
  an octagon of its supporting lines (fixed), because the smooth row has no gradient at a level guess;
* inputs k = 0..N-1: the command disc hypot(roll_cmd, pitch_cmd) <= max_tilt that ``commands.within_limits``
  checks on the wire, as its inscribed 16-gon (fixed, at most 1.9 % inside); the thrust range.

Only the values of A (Jacobians, tilt gradients), P (yaw, curvature), q, l and u change between solves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from companion.control.mpc_common import OSQP_INFTY, QpSolver, shift_stages
from companion.control.nmpc_model import IU_THRUST, IX_ATT, IX_VEL, NU, NX
from companion.control.types import ResolvedLimits

_C = 1.0 / math.sqrt(2.0)
OCTAGON_NORMALS = np.array([[1.0, 0.0], [0.0, 1.0], [_C, _C], [_C, -_C]])
# The command disc hypot(roll_cmd, pitch_cmd) <= T as the inscribed 16-gon: 8 slabs at k pi / 8, bound T cos(pi / 16).
DISC_NORMALS = np.column_stack([np.cos(np.arange(8) * np.pi / 8.0), np.sin(np.arange(8) * np.pi / 8.0)])
DISC_INSCRIBED = math.cos(math.pi / 16.0)
N_STATE_ROWS = 3 + 4 + 1  # speed, octagon, true tilt
N_INPUT_ROWS = 8 + 1  # 16-gon, thrust


def true_tilt_support(max_tilt_rad: float) -> np.ndarray:
    """Support values of {cos(roll) cos(pitch) >= cos(T)} along ``OCTAGON_NORMALS``.

    T along an axis; along a diagonal the boundary point has roll = pitch = acos(sqrt(cos T)) (by symmetry of
    the concave log cos), so the support is sqrt(2) times that.
    """
    diag = math.sqrt(2.0) * math.acos(math.sqrt(math.cos(max_tilt_rad)))
    return np.array([max_tilt_rad, max_tilt_rad, diag, diag])


def heading_rotation(yaw_rad: float) -> np.ndarray:
    """2x2 map of world Euler (roll, pitch) to heading-free ones (eq. 3 inverse, as ``yaw.hf_from_world``)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


class _Pattern:
    """A sparse matrix assembled from entry groups; remembers where each entry lands in the CSC data."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self._vals: list[np.ndarray] = []
        self._count = 0

    def add(self, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray | float = 0.0) -> slice:
        rows, cols = np.asarray(rows, dtype=int).ravel(), np.asarray(cols, dtype=int).ravel()
        self._rows.append(rows)
        self._cols.append(cols)
        self._vals.append(np.broadcast_to(np.asarray(vals, dtype=float), rows.shape).ravel())
        start = self._count
        self._count += rows.size
        return slice(start, self._count)

    def build(self) -> tuple[sp.csc_matrix, np.ndarray]:
        """(matrix with every entry stored, even zero-valued; perm with data[perm[i]] = entry i)."""
        rows, cols = np.concatenate(self._rows), np.concatenate(self._cols)
        order = sp.csc_matrix((np.arange(1.0, rows.size + 1.0), (rows, cols)), shape=self.shape)
        order.sort_indices()
        if order.nnz != rows.size:
            raise AssertionError("duplicate entries in a QP pattern")
        perm = np.empty(rows.size, dtype=int)
        perm[order.data.astype(int) - 1] = np.arange(rows.size)
        mat = order.copy()
        mat.data = np.concatenate(self._vals)[order.data.astype(int) - 1]
        return mat, perm


@dataclass
class QpBounds:
    """Per-solve bounds: the limits, relaxed to the measured state where it is already outside them."""

    speed_mps: np.ndarray  # (3,)
    state_support: np.ndarray  # (4,) octagon support of the state tilt set
    state_tilt_max: float  # bound on the scaled true-tilt function


class RtiQp:
    """OSQP instance, pattern and data assembly for the NMPC's per-iteration QP."""

    def __init__(
        self,
        horizon_steps: int,
        limits: ResolvedLimits,
        q_diag: np.ndarray,
        r_diag: np.ndarray,
        p_term_hf: np.ndarray,
        a_pattern: tuple[np.ndarray, np.ndarray],
        b_pattern: tuple[np.ndarray, np.ndarray],
    ) -> None:
        n = self.n = horizon_steps
        self.limits = limits
        self.tilt = limits.max_tilt_rad
        self._sin_tilt = math.sin(self.tilt)
        self._q_hf, self._r_hf, self._p_hf = np.diag(q_diag), np.diag(r_diag), p_term_hf
        self.nxs = NX * (n + 1)
        self.nz = self.nxs + NU * n
        self.m_eq = self.nxs
        self.m_x = N_STATE_ROWS * n
        self.m = self.m_eq + self.m_x + N_INPUT_ROWS * n
        self._build_a(a_pattern, b_pattern)
        self._build_p()
        self.yaw_rad = 0.0
        self._curved = False
        self._set_cost_matrices(0.0)
        self.q = np.zeros(self.nz)
        self.grad = np.zeros(self.nz)
        self.dev = np.zeros(self.nz)
        self.rows = np.zeros(self.m)
        self.lo = np.zeros(self.m)
        self.hi = np.zeros(self.m)
        self.y = np.zeros(self.m)
        self.solver = QpSolver()
        self.prob = self.solver.prob  # PlanReplay.update_qp_settings changes settings in place through it
        self._p_dirty = False
        self._y_blocks = ((n + 1, NX), (n, N_STATE_ROWS), (n, N_INPUT_ROWS))

    def setup(self, osqp_settings: dict) -> None:
        """Create the OSQP instance from the data assembled once (so its scaling sees realistic values)."""
        self.solver.setup(self.p_mat, self.q, self.a_mat, self.lo, self.hi, osqp_settings)
        self._p_dirty = False

    # --- pattern ----------------------------------------------------------------------------------------

    def _build_a(self, a_pat: tuple[np.ndarray, np.ndarray], b_pat: tuple[np.ndarray, np.ndarray]) -> None:
        n, nxs = self.n, self.nxs
        pat = _Pattern((self.m, self.nz))
        k = np.arange(n)[:, None]
        pat.add(np.arange(nxs), np.arange(nxs), 1.0)  # dxi_k
        self._sl_a = pat.add(NX * (k + 1) + a_pat[0], NX * k + a_pat[1])  # -A_k on dxi_k (stage-major)
        self._sl_b = pat.add(NX * (k + 1) + b_pat[0], nxs + NU * k + b_pat[1])  # -B_k on du_k
        # state rows, stage k + 1
        row0 = self.m_eq + N_STATE_ROWS * k
        col_x = NX * (k + 1)
        pat.add(row0 + np.arange(3), col_x + IX_VEL.start + np.arange(3), 1.0)
        for j, normal in enumerate(OCTAGON_NORMALS):
            for axis in (0, 1):
                if normal[axis] != 0.0:
                    pat.add(row0 + 3 + j, col_x + IX_ATT.start + axis, normal[axis])
        self._sl_ts = pat.add(row0 + 7 + 0 * np.arange(2), col_x + IX_ATT.start + np.arange(2))
        # input rows, stage k
        row0 = self.m_eq + self.m_x + N_INPUT_ROWS * k
        col_u = nxs + NU * k
        for j, normal in enumerate(DISC_NORMALS):
            for axis in (0, 1):
                if abs(normal[axis]) > 1e-12:
                    pat.add(row0 + j, col_u + axis, normal[axis])
        pat.add(row0 + 8, col_u + IU_THRUST, 1.0)
        self.a_mat, self._perm_a = pat.build()
        if np.any(np.diff(self.a_mat.indptr) == 0):  # kkt_residual's column sums need every column filled
            raise AssertionError("empty column in the NMPC's QP")

    def _build_p(self) -> None:
        n, nxs = self.n, self.nxs
        pat = _Pattern((self.nz, self.nz))
        base = NX * np.arange(n)[:, None]
        self._sl_q_diag = pat.add(base + np.arange(NX), base + np.arange(NX))
        self._sl_q_att = pat.add(base + 6, base + 7)
        iu, ju = np.triu_indices(NX)
        self._sl_p = pat.add(NX * n + iu, NX * n + ju)
        base = nxs + NU * np.arange(n)[:, None]
        self._sl_r_diag = pat.add(base + np.arange(NU), base + np.arange(NU))
        self._sl_r_att = pat.add(base + 0, base + 1)
        self.p_mat, self._perm_p = pat.build()
        self._triu = (iu, ju)
        # where the tilt rows' curvature goes: attitude blocks of states 1..N, command blocks of inputs 0..N-1
        perm = self._perm_p
        q_diag = perm[self._sl_q_diag].reshape(n, NX)
        term = perm[self._sl_p]
        at = {(int(i), int(j)): term[e] for e, (i, j) in enumerate(zip(iu, ju, strict=True))}
        self._curv_x = tuple(
            np.append(blk[1:], at[key]) for blk, key in (
                (q_diag[:, 6], (6, 6)), (q_diag[:, 7], (7, 7)), (perm[self._sl_q_att], (6, 7)),
            )
        )  # fmt: skip

    def _set_cost_matrices(self, yaw_rad: float) -> None:
        """The LMPC's heading-free weights seen from world Euler angles at ``yaw_rad`` (T' W T)."""
        rot = heading_rotation(yaw_rad)
        t_x = np.eye(NX)
        t_x[IX_ATT, IX_ATT] = rot
        t_u = np.eye(NU)
        t_u[:2, :2] = rot
        self.q_w = t_x.T @ self._q_hf @ t_x
        self.p_w = t_x.T @ self._p_hf @ t_x
        self.r_w = t_u.T @ self._r_hf @ t_u
        d, perm = np.empty_like(self.p_mat.data), self._perm_p
        d[perm[self._sl_q_diag]] = np.tile(np.diag(self.q_w), self.n)
        d[perm[self._sl_q_att]] = self.q_w[6, 7]
        d[perm[self._sl_p]] = self.p_w[self._triu]
        d[perm[self._sl_r_diag]] = np.tile(np.diag(self.r_w), self.n)
        d[perm[self._sl_r_att]] = self.r_w[0, 1]
        self._p_base = d
        self.p_mat.data[:] = d
        self.yaw_rad = yaw_rad

    # --- data -------------------------------------------------------------------------------------------

    def bounds(self, xi0: np.ndarray) -> QpBounds:
        """Limits never tighter than the measured state, so a state already past them keeps the QP feasible."""
        lim = self.limits
        speed = np.maximum(lim.max_speed_mps, np.abs(xi0[IX_VEL]))
        tilt = lim.max_tilt_rad
        now = math.acos(min(1.0, math.cos(xi0[6]) * math.cos(xi0[7])))
        if now > tilt:
            tilt = min(now, 0.5 * math.pi - 1e-3)
        return QpBounds(speed, true_tilt_support(tilt), (1.0 - math.cos(tilt)) / self._sin_tilt)

    def assemble(
        self,
        xi0: np.ndarray,
        states: np.ndarray,
        inputs: np.ndarray,
        xi_next: np.ndarray,
        a_nz: np.ndarray,
        b_nz: np.ndarray,
        xi_ref: np.ndarray,
        u_ref: np.ndarray,
        yaw_rad: float,
        bounds: QpBounds,
        duals: np.ndarray,
    ) -> None:
        """The QP at the guess (states (N+1, 8), inputs (N, 3)) with its linearisation, in numpy only.

        ``duals`` are the current multiplier estimates: their tilt-row parts weight the tilt constraints'
        curvature, added to the Gauss-Newton Hessian. Without it a full-step SQP cycles along an active tilt
        limit (it ignores that the limit is round); with it the Hessian stays convex (convex rows, mu >= 0).
        """
        n = self.n
        if yaw_rad != self.yaw_rad:
            self._set_cost_matrices(yaw_rad)
            self._p_dirty = True
        dev_x = np.subtract(states, xi_ref, out=self.dev[: self.nxs].reshape(n + 1, NX))
        np.subtract(inputs, u_ref, out=self.dev[self.nxs :].reshape(n, NU))
        q = self.q
        q[:] = 0.0
        self._add_curvature(states, dev_x, duals)
        d, perm = self.a_mat.data, self._perm_a
        d[perm[self._sl_a]] = -a_nz.ravel()
        d[perm[self._sl_b]] = -b_nz.ravel()
        att = states[1:, IX_ATT]
        cos_r, cos_p = np.cos(att[:, 0]), np.cos(att[:, 1])
        grad_s = np.column_stack([np.sin(att[:, 0]) * cos_p, cos_r * np.sin(att[:, 1])]) / self._sin_tilt
        d[perm[self._sl_ts]] = grad_s.ravel()

        lo, hi = self.lo, self.hi
        self.rows = rows = self.a_mat @ self.dev  # every row at the guess (dynamics: xi_{k+1} - A_k xi_k - B_k u_k)
        eq = lo[: self.m_eq]
        eq[:NX] = xi0 - xi_ref[0]
        eq[NX:] = (xi_next - states[1:]).ravel() + rows[NX : self.m_eq]
        hi[: self.m_eq] = eq
        lo_x = lo[self.m_eq : self.m_eq + self.m_x].reshape(n, N_STATE_ROWS)
        hi_x = hi[self.m_eq : self.m_eq + self.m_x].reshape(n, N_STATE_ROWS)
        vel_ref = xi_ref[1:, IX_VEL]
        lo_x[:, :3] = -bounds.speed_mps - vel_ref
        hi_x[:, :3] = bounds.speed_mps - vel_ref
        proj = xi_ref[1:, IX_ATT] @ OCTAGON_NORMALS.T
        lo_x[:, 3:7] = -bounds.state_support - proj
        hi_x[:, 3:7] = bounds.state_support - proj
        lo_x[:, 7] = -OSQP_INFTY  # one-sided: OSQP's infinity
        tilt_fn = (1.0 - cos_r * cos_p) / self._sin_tilt
        hi_x[:, 7] = bounds.state_tilt_max - tilt_fn + np.sum(grad_s * dev_x[1:, IX_ATT], axis=1)
        lo_u = lo[self.m_eq + self.m_x :].reshape(n, N_INPUT_ROWS)
        hi_u = hi[self.m_eq + self.m_x :].reshape(n, N_INPUT_ROWS)
        proj = u_ref[:, :2] @ DISC_NORMALS.T
        lo_u[:, :8] = -self.tilt * DISC_INSCRIBED - proj
        hi_u[:, :8] = self.tilt * DISC_INSCRIBED - proj
        thrust_ref = u_ref[:, IU_THRUST]
        lo_u[:, 8] = self.limits.min_thrust_n - thrust_ref
        hi_u[:, 8] = self.limits.max_thrust_n - thrust_ref

    def _add_curvature(self, states: np.ndarray, dev_x: np.ndarray, duals: np.ndarray) -> None:
        """The state tilt rows' curvature (weighted by their multipliers) into P, its linear term -H (guess - ref)."""
        mu_x = np.maximum(duals[self.m_eq + N_STATE_ROWS - 1 : self.m_eq + self.m_x : N_STATE_ROWS], 0.0)
        curved = bool(np.any(mu_x))
        if not (curved or self._curved):
            return
        d = self.p_mat.data
        d[:] = self._p_base
        self._curved = curved
        self._p_dirty = True
        if not curved:
            return
        att = states[1:, IX_ATT]
        cr, sr, cp, sp = np.cos(att[:, 0]), np.sin(att[:, 0]), np.cos(att[:, 1]), np.sin(att[:, 1])
        scale = mu_x / self._sin_tilt  # Hessian of (1 - cos r cos p) / sin T: [[cr cp, -sr sp], [-sr sp, cr cp]]
        h_diag, h_off = scale * cr * cp, -scale * sr * sp
        d[self._curv_x[0]] += h_diag
        d[self._curv_x[1]] += h_diag
        d[self._curv_x[2]] += h_off
        att_dev = dev_x[1:, IX_ATT]
        q_x = self.q[NX : self.nxs].reshape(self.n, NX)
        q_x[:, 6] = -(h_diag * att_dev[:, 0] + h_off * att_dev[:, 1])
        q_x[:, 7] = -(h_off * att_dev[:, 0] + h_diag * att_dev[:, 1])

    def solve(self, y_warm: np.ndarray) -> tuple[np.ndarray, np.ndarray, str, int]:
        """Push the assembled data, solve warm-started at the guess and ``y_warm``.

        -> (deviation from the reference (nz,), y, status, iterations).
        """
        solver = self.solver
        solver.update_vectors(q=self.q, lo=self.lo, hi=self.hi)
        solver.update_matrices(px=self.p_mat.data if self._p_dirty else None, ax=self.a_mat.data)
        self._p_dirty = False
        solver.warm_start(self.dev, y_warm)
        return solver.solve()

    def kkt_residual(self, y: np.ndarray) -> float:
        """Max-norm KKT residual of the NLP at the assembled guess with multipliers ``y``.

        Stationarity of the Lagrangian (the gradient plus the constraint Jacobians' transpose times y), the
        dynamics defects, the inequality violations and complementarity, in the QP's own units.
        """
        # gradient of eq. 13 at the assembled guess: the cost is quadratic in the deviation
        n, grad = self.n, self.grad
        dev_x, dev_u = self.dev[: self.nxs].reshape(n + 1, NX), self.dev[self.nxs :].reshape(n, NU)
        grad[: NX * n] = (dev_x[:n] @ self.q_w).ravel()
        grad[NX * n : self.nxs] = self.p_w @ dev_x[n]
        grad[self.nxs :] = (dev_u @ self.r_w).ravel()
        a = self.a_mat  # A' y as per-column sums of the CSC data (no transposed copy)
        stat = np.max(np.abs(self.grad + np.add.reduceat(a.data * y[a.indices], a.indptr[:-1])))
        lo, hi = self.lo - self.rows, self.hi - self.rows  # bounds on a step from the guess
        eq = np.max(np.abs(lo[: self.m_eq]))
        lo, hi, y_in = lo[self.m_eq :], hi[self.m_eq :], y[self.m_eq :]
        viol = max(0.0, float(np.max(lo)), float(np.max(-hi)))
        big = 0.5 * OSQP_INFTY  # a one-sided row's absent bound has no complementarity
        upper = np.where(y_in > 0.0, y_in * np.where(hi < big, hi, 0.0), 0.0)
        lower = np.where(y_in < 0.0, -y_in * np.where(lo > -big, -lo, 0.0), 0.0)
        comp = float(np.max(np.abs(upper) + np.abs(lower)))
        return float(max(stat, eq, viol, comp))

    def shift_duals(self, y: np.ndarray, steps: int) -> np.ndarray:
        """Multipliers of the shifted guess: every stage block moves ``steps`` forward, the last repeated."""
        if steps == 0:
            return y.copy()
        return shift_stages(y, self._y_blocks, steps, np.empty_like(y))

    def reset(self) -> None:
        self.y = np.zeros(self.m)
        self.solver.reset()
