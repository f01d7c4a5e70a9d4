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

Only the values of A (Jacobians, tilt gradients), P (yaw, curvature), q, l and u change between solves. One
compiled CasADi function (``_data_function``: the horizon's linearisation and a map over the stages) writes the
changing values of A, l, u and the deviation, unscaled and scaled, into fixed arrays; OSQP runs on the QP scaled
once at set-up by its own Ruiz algorithm (``ruiz_equilibration``, OSQP's scaling itself off), gets only the
changing entries of A (by index) and q and P only when they change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from companion.control.mpc_common import OSQP_INFTY, QpSolver, shift_stages
from companion.control.nmpc_model import NU, NX
from companion.control.qp_backends import BackendSolver, OcpStages, SwitchingSolver, make_backend
from companion.control.types import ResolvedLimits
from companion.model.state_layout import MPC_INPUT, MPC_STATE
from flightcore import codegen

_C = 1.0 / math.sqrt(2.0)
OCTAGON_NORMALS = np.array([[1.0, 0.0], [0.0, 1.0], [_C, _C], [_C, -_C]])
# The command disc hypot(roll_cmd, pitch_cmd) <= T as the inscribed 16-gon: 8 slabs at k pi / 8, bound T cos(pi / 16).
DISC_NORMALS = np.column_stack([np.cos(np.arange(8) * np.pi / 8.0), np.sin(np.arange(8) * np.pi / 8.0)])
DISC_INSCRIBED = math.cos(math.pi / 16.0)
N_STATE_ROWS = 3 + 4 + 1  # speed, octagon, true tilt
N_INPUT_ROWS = 8 + 1  # 16-gon, thrust
# OSQP's (initial) rho for this QP as scaled at set-up. Along bench_problem's Lissajous at 20 Hz, N = 30 (400
# solves, every 5th iteration checked): the LMPC's 0.2 took 5 iterations at a median KKT residual of 1.4e-4 (max
# 20), 0.1 5 at 4.0e-5 (max 10), 0.05 5 at 2.2e-5 but 5 % more RMSE, 0.4 10. Adaptive rho stays as configured:
# it never acts within these 5 iterations, but the saturated QPs of tests/companion/test_nmpc.py (~1000 iterations) need
# it (a fixed rho of 0.05-0.2 left them at max_iter).
NMPC_RHO = 0.1


def true_tilt_support(max_tilt_rad: float) -> np.ndarray:
    """Support values of {cos(roll) cos(pitch) >= cos(T)} along ``OCTAGON_NORMALS``.

    T along an axis; along a diagonal the boundary point has roll = pitch = acos(sqrt(cos T)) (by symmetry of
    the concave log cos), so the support is sqrt(2) times that.
    """
    diag = math.sqrt(2.0) * math.acos(math.sqrt(math.cos(max_tilt_rad)))
    return np.array([max_tilt_rad, max_tilt_rad, diag, diag])


def ruiz_equilibration(
    p_upper: sp.csc_matrix, a: sp.csc_matrix, q: np.ndarray, passes: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """OSQP's scaling (``osqp/src/scaling.c``): ``passes`` Ruiz steps on the KKT matrix [P A'; A 0], each followed
    by the cost normalisation. -> (D on the variables, E on the rows, c on the cost); OSQP solves
    min 1/2 x'(c D P D)x + (c D q)'x s.t. E l <= (E A D) x <= E u, with x = D^-1 x_orig and y = c E^-1 y_orig."""
    d, e, c = np.ones(a.shape[1]), np.ones(a.shape[0]), 1.0
    p_full = abs(p_upper + sp.triu(p_upper, 1).T).tocsc()  # |P|, both triangles: only norms are taken
    a_abs = abs(sp.csc_matrix(a)).tocsc()
    q = np.array(q, dtype=float)

    def limit(v: np.ndarray) -> np.ndarray:  # OSQP's limit_scaling: tiny norms count as 1, huge ones are capped
        return np.minimum(np.where(v < 1e-4, 1.0, v), 1e4)

    def col_max(m: sp.csc_matrix) -> np.ndarray:
        return np.asarray(m.max(axis=0).todense()).ravel()

    for _ in range(passes):
        d_t = 1.0 / np.sqrt(limit(np.maximum(col_max(p_full), col_max(a_abs))))
        e_t = 1.0 / np.sqrt(limit(np.asarray(a_abs.max(axis=1).todense()).ravel()))
        p_full = (sp.diags(d_t) @ p_full @ sp.diags(d_t)).tocsc()
        a_abs = (sp.diags(e_t) @ a_abs @ sp.diags(d_t)).tocsc()
        q *= d_t
        d *= d_t
        e *= e_t
        norm_q = float(limit(np.array([np.abs(q).max(initial=0.0)]))[0])
        c_t = float(limit(np.array([max(float(np.mean(col_max(p_full))), norm_q)]))[0])
        p_full = p_full / c_t
        q /= c_t
        c /= c_t
    return d, e, c


def heading_rotation(yaw_rad: float) -> np.ndarray:
    """2x2 map of world Euler (roll, pitch) to heading-free ones (eq. 3 inverse, as ``yaw.hf_from_world``)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


class SparsePattern:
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
class _Parameters:
    """The data function's inputs, each a C-order array whose memory the native call reads."""

    states: np.ndarray
    inputs: np.ndarray
    dist: np.ndarray
    yaw: np.ndarray
    xi_ref: np.ndarray
    u_ref: np.ndarray
    xi0: np.ndarray
    speed: np.ndarray
    support: np.ndarray
    tilt_max: np.ndarray
    row_scale: np.ndarray  # the fixed scaling (``RtiQp.setup``): E on the rows, E D on A's changing values, D^-1
    a_scale: np.ndarray
    dev_scale: np.ndarray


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
        horizon: ca.Function,
        compiled: bool = True,
    ) -> None:
        """``horizon``: ``PredictionModel.horizon_function`` (symbolic), compiled here into the QP's data function."""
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
        tilt = self.tilt
        self._nominal_bounds = QpBounds(np.broadcast_to(np.asarray(limits.max_speed_mps, dtype=float), 3).copy(),
                                        true_tilt_support(tilt), (1.0 - math.cos(tilt)) / self._sin_tilt)
        self._n_a = len(a_pattern[0])
        self._bounds_set: QpBounds | None = None  # the bounds in the data function's parameters
        self._a_pattern, self._b_pattern = a_pattern, b_pattern
        self._build_a(a_pattern, b_pattern)
        self._build_p()
        fn = self._data_function(horizon)
        # a loop over the stages (two maps), so -O3 compiles in a second or two; -O1 runs it at half the speed
        native = codegen.compile_functions([fn], f"nmpc_qp_{n}", codegen.DEFAULT_CFLAGS) if compiled else None
        self.compiled = native is not None
        self._bind(native[fn.name()] if native is not None else fn)
        self.yaw_rad = 0.0
        self._curved = False
        self._set_cost_matrices(0.0)
        self.q = np.zeros(self.nz)
        self.grad = np.zeros(self.nz)
        self.rows = np.zeros(self.m)
        self.y = np.zeros(self.m)
        self.solver = QpSolver()
        self.prob = self.solver.prob  # PlanReplay.update_qp_settings changes settings in place through it
        self._p_dirty = False
        self._y_blocks = ((n + 1, NX), (n, N_STATE_ROWS), (n, N_INPUT_ROWS))
        self._shift1 = shift_stages(np.arange(self.m, dtype=float), self._y_blocks, 1, np.empty(self.m)).astype(int)

    def _bind(self, fn: ca.Function) -> None:
        """Fixed arrays for the data function: numpy arrays in C order, each input and output a view of them."""
        n, nxs, m_eq, m_x = self.n, self.nxs, self.m_eq, self.m_x
        self._a_var = self._perm_a[np.r_[self._sl_a, self._sl_b, self._sl_ts]].astype(np.int64)  # changing values
        n_ab = self._sl_b.stop - self._sl_a.start
        shapes = {"states": (n + 1, NX), "inputs": (n, NU), "dist": (3,), "yaw": (1,), "xi_ref": (n + 1, NX),
                  "u_ref": (n, NU), "xi0": (NX,), "speed": (3,), "support": (4,), "tilt_max": (1,),
                  "row_scale": (self.m,), "a_scale": (self._a_var.size,), "dev_scale": (self.nz,)}
        par = self._par = _Parameters(**{name: np.zeros(shape) for name, shape in shapes.items()})
        for scale in (par.row_scale, par.a_scale, par.dev_scale):
            scale[:] = 1.0  # until ``setup`` has the scaling
        n_a = self._sl_a.stop - self._sl_a.start
        states, xi_ref = par.states.reshape(-1), par.xi_ref.reshape(-1)
        rows, a_sc, dev_sc = par.row_scale, par.a_scale, par.dev_scale
        views = {"x_0": states[:NX], "x_k": states[: NX * n], "x_k1": states[NX:], "inputs": par.inputs.reshape(-1),
                 "dist": par.dist, "yaw": par.yaw, "xr_0": xi_ref[:NX], "xr_k": xi_ref[: NX * n], "xr_k1": xi_ref[NX:],
                 "u_ref": par.u_ref.reshape(-1), "xi0": par.xi0, "s_eq0": rows[:NX], "s_eq": rows[NX:m_eq],
                 "s_x": rows[m_eq : m_eq + m_x], "s_u": rows[m_eq + m_x :], "s_a": a_sc[:n_a], "s_b": a_sc[n_a:n_ab],
                 "s_g": a_sc[n_ab:], "s_dx0": dev_sc[:NX], "s_dx": dev_sc[NX:nxs], "s_du": dev_sc[nxs:],
                 "speed": par.speed, "support": par.support, "tilt_max": par.tilt_max}
        outs = {}
        for suffix in ("", "_s"):
            lo, hi, a_vals, dev = np.zeros(self.m), np.zeros(self.m), np.zeros(self._a_var.size), np.zeros(self.nz)
            outs.update({f"{name}{suffix}": arr for name, arr in (
                ("eq0_lo", lo[:NX]), ("eq0_hi", hi[:NX]), ("dev0", dev[:NX]), ("eq_lo", lo[NX:m_eq]),
                ("eq_hi", hi[NX:m_eq]), ("lo_x", lo[m_eq : m_eq + m_x]), ("hi_x", hi[m_eq : m_eq + m_x]),
                ("lo_u", lo[m_eq + m_x :]), ("hi_u", hi[m_eq + m_x :]), ("a", a_vals[:n_a]), ("b", a_vals[n_a:n_ab]),
                ("grad", a_vals[n_ab:]), ("dev_x", dev[NX:nxs]), ("dev_u", dev[nxs:]))})
            if suffix:
                self._lo_s, self._hi_s, self._a_vals_s, self._dev_s = lo, hi, a_vals, dev
            else:
                self.lo, self.hi, self._a_vals, self.dev = lo, hi, a_vals, dev
        self._check = np.zeros(1)
        outs["check"] = self._check
        self._data = codegen.Bound(fn, [views[fn.name_in(i)] for i in range(fn.n_in())],
                                   [outs[fn.name_out(i)] for i in range(fn.n_out())])
        self._a_stale = True
        self._q_dirty = False
        if self._a_var.size != self._a_vals.size:
            raise AssertionError("the QP data function's A values do not match the pattern")

    @property
    def measurement_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The storage of the first state xi0 (8,), the disturbance (3,) and the yaw (1,): fill them in place."""
        return self._par.xi0, self._par.dist, self._par.yaw

    @property
    def guess_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The storage of the guess (states (N+1, 8), inputs (N, 3)) ``assemble`` linearises at: fill it in place
        and pass it, and nothing is copied."""
        return self._par.states, self._par.inputs

    @property
    def reference_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The storage of the reference parameters (xi_ref (N+1, 8), u_ref (N, 3)): fill them in place."""
        return self._par.xi_ref, self._par.u_ref

    def setup(self, osqp_settings: dict, rho: float | None = NMPC_RHO) -> None:
        """Create the OSQP instance from the data assembled once, scaled here once and for all.

        ``rho`` (default ``NMPC_RHO``) replaces the settings' rho; None keeps it.

        OSQP's own scaling (``scaling`` Ruiz passes) would rerun on every matrix update, i.e. every solve (~30 us
        a pass at N = 30, 10 passes by default: half the solve). The same passes are computed here once, on this
        hover problem, and the QP handed to OSQP is already scaled (OSQP's scaling off): the data function
        writes scaled A values and bounds, ``solve`` scales the warm start and unscales the solution. OSQP's
        termination test then runs on the scaled residuals (as with its ``scaled_termination``).
        """
        settings = dict(osqp_settings)
        passes = int(settings.pop("scaling", 10))
        self.a_mat.data[self._a_var] = self._a_vals  # the assembled problem's A, in full
        self._a_stale = False
        d, e, c = ruiz_equilibration(self.p_mat, self.a_mat, self.q, passes)
        self._sd, self._se_c, self._fq = d, c / e, c * d
        a_cols = np.repeat(np.arange(self.nz), np.diff(self.a_mat.indptr))
        p_cols = np.repeat(np.arange(self.nz), np.diff(self.p_mat.indptr))
        fa = e[self.a_mat.indices] * d[a_cols]
        self._fp = c * d[self.p_mat.indices] * d[p_cols]
        p = self._par
        p.row_scale[:] = e
        p.a_scale[:] = fa[self._a_var]
        p.dev_scale[:] = 1.0 / d
        self._data.eval()  # the set-up problem again, scaled
        self._s_p = self.p_mat.data * self._fp
        self._s_q = self.q * self._fq
        self._s_y = np.empty(self.m)
        p_s = sp.csc_matrix((self._s_p, self.p_mat.indices, self.p_mat.indptr), shape=self.p_mat.shape)
        a_s = sp.csc_matrix((self.a_mat.data * fa, self.a_mat.indices, self.a_mat.indptr), shape=self.a_mat.shape)
        settings["scaling"] = 0
        self._osqp_settings = settings
        if rho is not None:
            if not (math.isfinite(rho) and rho > 0.0):
                raise ValueError(f"rho: must be finite and > 0, got {rho!r}")
            settings["rho"] = float(rho)
        self.solver.setup(p_s, self._s_q, a_s, self._lo_s, self._hi_s, settings)
        self._setup_qp = (p_s, self._s_q.copy(), a_s, self._lo_s.copy(), self._hi_s.copy())
        self._p_dirty = self._q_dirty = False

    def ocp_stages(self) -> OcpStages:
        """This QP as a stage-wise OCP (HPIPM's layout): the first state's rows and stage k's input rows are
        con_k with x_k's state rows (x_k for k >= 1), and dynamics row block k + 1 is gap_k."""
        n, nxs, m_eq, m_x = self.n, self.nxs, self.m_eq, self.m_x
        var = [np.r_[NX * k : NX * (k + 1), nxs + NU * k : nxs + NU * (k + 1)] for k in range(n)]
        rows, ng = [], []
        for k in range(n + 1):
            con = [np.arange(NX)] if k == 0 else [m_eq + N_STATE_ROWS * (k - 1) + np.arange(N_STATE_ROWS)]
            if k < n:
                rows.append(NX * (k + 1) + np.arange(NX))  # gap_k: the rows that define x_{k+1}
                con.append(m_eq + m_x + N_INPUT_ROWS * k + np.arange(N_INPUT_ROWS))
            block = np.concatenate(con)
            rows.append(block)
            ng.append(block.size)
        return OcpStages(np.concatenate([*var, np.arange(NX * n, nxs)]), np.concatenate(rows),
                         (NX,) * (n + 1), (NU,) * n + (0,), tuple(ng))

    def use_backend(self, name: str, **settings: object) -> None:
        """Solve this QP with another solver from now on (``qp_backends``: "piqp", "daqp", ...), set up on the
        set-up QP: the scaled problem OSQP got, so warm starts and solutions keep their meaning. "osqp" goes back
        to OSQP as configured (``settings`` on top). For the benchmark and the backends' comparison; OSQP stays
        the default."""
        if name == "osqp+hpipm":  # OSQP (as configured) while it converges quickly, HPIPM (``settings``) else
            switching = SwitchingSolver(QpSolver(), make_backend("hpipm", stages=self.ocp_stages(), **settings))
            switching.setup(*self._setup_qp, self._osqp_settings)
            self.solver = self.prob = switching
            self._p_dirty = self._q_dirty = True
            return
        if name == "osqp":
            settings = {**self._osqp_settings, **settings}  # the QP is scaled for OSQP with its scaling off
        elif name == "hpipm":
            settings = {"stages": self.ocp_stages(), **settings}
        solver = BackendSolver(make_backend(name, **settings))
        solver.setup(*self._setup_qp)
        self.solver = solver
        self.prob = solver.prob
        self._p_dirty = self._q_dirty = True  # the next solve pushes P and q as they are now

    # --- pattern ----------------------------------------------------------------------------------------

    def _build_a(self, a_pat: tuple[np.ndarray, np.ndarray], b_pat: tuple[np.ndarray, np.ndarray]) -> None:
        n, nxs = self.n, self.nxs
        pat = SparsePattern((self.m, self.nz))
        k = np.arange(n)[:, None]
        pat.add(np.arange(nxs), np.arange(nxs), 1.0)  # dxi_k
        self._sl_a = pat.add(NX * (k + 1) + a_pat[0], NX * k + a_pat[1])  # -A_k on dxi_k (stage-major)
        self._sl_b = pat.add(NX * (k + 1) + b_pat[0], nxs + NU * k + b_pat[1])  # -B_k on du_k
        # state rows, stage k + 1
        row0 = self.m_eq + N_STATE_ROWS * k
        col_x = NX * (k + 1)
        pat.add(row0 + np.arange(3), col_x + MPC_STATE.vel.start + np.arange(3), 1.0)
        for j, normal in enumerate(OCTAGON_NORMALS):
            for axis in (0, 1):
                if normal[axis] != 0.0:
                    pat.add(row0 + 3 + j, col_x + MPC_STATE.att.start + axis, normal[axis])
        self._sl_ts = pat.add(row0 + 7 + 0 * np.arange(2), col_x + MPC_STATE.att.start + np.arange(2))
        # input rows, stage k
        row0 = self.m_eq + self.m_x + N_INPUT_ROWS * k
        col_u = nxs + NU * k
        for j, normal in enumerate(DISC_NORMALS):
            for axis in (0, 1):
                if abs(normal[axis]) > 1e-12:
                    pat.add(row0 + j, col_u + axis, normal[axis])
        pat.add(row0 + 8, col_u + MPC_INPUT.thrust, 1.0)
        self.a_mat, self._perm_a = pat.build()
        if np.any(np.diff(self.a_mat.indptr) == 0):  # kkt_residual's column sums need every column filled
            raise AssertionError("empty column in the NMPC's QP")

    def _build_p(self) -> None:
        n, nxs = self.n, self.nxs
        pat = SparsePattern((self.nz, self.nz))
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
        r, p = MPC_STATE.roll, MPC_STATE.pitch
        self._curv_x = tuple(
            np.append(blk[1:], at[key]) for blk, key in (
                (q_diag[:, r], (r, r)), (q_diag[:, p], (p, p)), (perm[self._sl_q_att], (r, p)),
            )
        )

    def _set_cost_matrices(self, yaw_rad: float) -> None:
        """The LMPC's heading-free weights seen from world Euler angles at ``yaw_rad`` (T' W T)."""
        rot = heading_rotation(yaw_rad)
        t_x = np.eye(NX)
        t_x[MPC_STATE.att, MPC_STATE.att] = rot
        t_u = np.eye(NU)
        t_u[MPC_INPUT.att_cmd, MPC_INPUT.att_cmd] = rot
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
        # plain floats: called every tick
        vx, vy, vz, roll, pitch = xi0[MPC_STATE.vel.start : MPC_STATE.att.stop].tolist()
        tilt = lim.max_tilt_rad
        now = math.acos(min(1.0, math.cos(roll) * math.cos(pitch)))
        if now <= tilt and max(abs(vx), abs(vy), abs(vz)) <= lim.max_speed_mps:
            return self._nominal_bounds
        speed = np.maximum(lim.max_speed_mps, np.abs(xi0[MPC_STATE.vel]))
        if now > tilt:
            tilt = min(now, 0.5 * math.pi - 1e-3)
        return QpBounds(speed, true_tilt_support(tilt), (1.0 - math.cos(tilt)) / self._sin_tilt)

    def set_parameters(
        self,
        xi0: np.ndarray,
        xi_ref: np.ndarray,
        u_ref: np.ndarray,
        dist_enu_n: np.ndarray,
        yaw_rad: float,
        bounds: QpBounds,
    ) -> None:
        """What stays fixed over one solve's SQP iterations: measured state, reference, disturbance, yaw, bounds."""
        if yaw_rad != self.yaw_rad:
            self._set_cost_matrices(yaw_rad)
            self._p_dirty = True
        p = self._par  # arrays passed in that are this storage already (``*_arrays``) are not copied
        if xi0 is not p.xi0:
            p.xi0[:] = xi0
        if xi_ref is not p.xi_ref:
            p.xi_ref[:] = xi_ref
        if u_ref is not p.u_ref:
            p.u_ref[:] = u_ref
        if dist_enu_n is not p.dist:
            p.dist[:] = dist_enu_n
        p.yaw[0] = yaw_rad
        if bounds is not self._bounds_set:  # mostly the nominal ones, tick after tick
            p.speed[:] = bounds.speed_mps
            p.support[:] = bounds.state_support
            p.tilt_max[0] = bounds.state_tilt_max
            self._bounds_set = bounds

    def assemble(self, states: np.ndarray, inputs: np.ndarray, duals: np.ndarray) -> bool:
        """The QP at the guess (states (N+1, 8), inputs (N, 3)) for the parameters set last: one native call
        linearises the horizon (``PredictionModel``'s Jacobians) and evaluates every row's bounds; False (and
        nothing usable) if that is not finite.

        ``duals`` are the current multiplier estimates: their tilt-row parts weight the tilt constraints'
        curvature, added to the Gauss-Newton Hessian. Without it a full-step SQP cycles along an active tilt
        limit (it ignores that the limit is round); with it the Hessian stays convex (convex rows, mu >= 0).
        """
        p = self._par
        if states is not p.states:
            p.states[:] = states
        if inputs is not p.inputs:
            p.inputs[:] = inputs
        self._data.eval()
        if not math.isfinite(self._check[0]):
            return False
        self._a_stale = True
        if self._q_dirty or self._curved:
            self.q[:] = 0.0
            self._q_dirty = True
        self._add_curvature(states, duals)
        return True

    def _data_function(self, horizon: ca.Function) -> ca.Function:
        """The per-iteration QP data as one CasADi function: ``horizon`` (the prediction model's linearisation,
        a map over the stages) and every stage's rows, values of A and deviation, unscaled and scaled by the
        fixed scaling (a map too, so the C code stays a loop over scalar code).

        Inputs and outputs are stage-major pieces (a column per stage) of the arrays ``_bind`` lays out: each
        is a contiguous view of one of them (states x_k and x_{k+1} overlap), so nothing is gathered or copied.
        """
        n, n_a, n_jac = self.n, self._n_a, horizon.size1_out(1)
        n_b = n_jac - n_a
        x_k, x_k1, xr_k, xr_k1 = (ca.SX.sym(name, NX) for name in ("x_k", "x_k1", "xr_k", "xr_k1"))
        u_k, ur_k, xn_k = ca.SX.sym("u_k", NU), ca.SX.sym("ur_k", NU), ca.SX.sym("xn_k", NX)
        jac_k = ca.SX.sym("jac_k", n_jac)
        speed, support, tilt_max = ca.SX.sym("speed", 3), ca.SX.sym("support", 4), ca.SX.sym("tilt_max")
        s_eq, s_x, s_u = ca.SX.sym("s_eq", NX), ca.SX.sym("s_x", N_STATE_ROWS), ca.SX.sym("s_u", N_INPUT_ROWS)
        s_a, s_b, s_g = ca.SX.sym("s_a", n_a), ca.SX.sym("s_b", n_b), ca.SX.sym("s_g", 2)
        s_dx, s_du = ca.SX.sym("s_dx", NX), ca.SX.sym("s_du", NU)
        a_k = ca.SX(ca.Sparsity.triplet(NX, NX, *[list(map(int, v)) for v in self._a_pattern]), jac_k[:n_a])
        b_k = ca.SX(ca.Sparsity.triplet(NX, NU, *[list(map(int, v)) for v in self._b_pattern]), jac_k[n_a:])
        dev_k1, dev_u = x_k1 - xr_k1, u_k - ur_k
        # dynamics row k + 1 at the guess: f(w_g) + A dxi_k + B du_k - xi_{k+1} in deviations
        eq = xn_k - x_k1 + dev_k1 - ca.mtimes(a_k, x_k - xr_k) - ca.mtimes(b_k, dev_u)
        roll, pitch = x_k1[MPC_STATE.roll], x_k1[MPC_STATE.pitch]
        cos_r, cos_p = ca.cos(roll), ca.cos(pitch)
        grad_s = ca.vertcat(ca.sin(roll) * cos_p, cos_r * ca.sin(pitch)) / self._sin_tilt
        proj = ca.DM(OCTAGON_NORMALS) @ xr_k1[MPC_STATE.att]
        tilt_fn = (1.0 - cos_r * cos_p) / self._sin_tilt
        vel_ref = xr_k1[MPC_STATE.vel]
        lo_x = ca.vertcat(-speed - vel_ref, -support - proj, -OSQP_INFTY)
        hi_x = ca.vertcat(speed - vel_ref, support - proj, tilt_max - tilt_fn + ca.dot(grad_s, dev_k1[MPC_STATE.att]))
        proj_u = ca.DM(DISC_NORMALS) @ ur_k[MPC_INPUT.att_cmd]
        half = self.tilt * DISC_INSCRIBED
        lo_u = ca.vertcat(-half - proj_u, self.limits.min_thrust_n - ur_k[MPC_INPUT.thrust])
        hi_u = ca.vertcat(half - proj_u, self.limits.max_thrust_n - ur_k[MPC_INPUT.thrust])
        a_v, b_v = -jac_k[:n_a], -jac_k[n_a:]
        unscaled = [eq, eq, lo_x, hi_x, lo_u, hi_u, a_v, b_v, grad_s, dev_k1, dev_u]
        scales = [s_eq, s_eq, s_x, s_x, s_u, s_u, s_a, s_b, s_g, s_dx, s_du]
        scaled = [v * sc for v, sc in zip(unscaled, scales, strict=True)]
        scaled[2], scaled[5] = ca.fmax(scaled[2], -OSQP_INFTY), ca.fmin(scaled[5], OSQP_INFTY)  # lo_x, hi_u
        scaled[3], scaled[4] = ca.fmin(scaled[3], OSQP_INFTY), ca.fmax(scaled[4], -OSQP_INFTY)  # hi_x, lo_u
        check = ca.sum1(ca.vertcat(eq, lo_x, hi_x, lo_u, hi_u, a_v, b_v, grad_s))  # NaN/inf if any is
        stage_in = [x_k, x_k1, u_k, xn_k, jac_k, xr_k, xr_k1, ur_k, s_eq, s_x, s_u, s_a, s_b, s_g, s_dx, s_du,
                    speed, support, tilt_max]
        stage = ca.Function("nmpc_qp_stage", stage_in, [*unscaled, *scaled, check])
        stages = stage.map(f"nmpc_qp_stages_n{n}", "serial", n, [16, 17, 18], [])

        ins = {name: ca.MX.sym(name, *shape) for name, shape in self._data_inputs(n_a, n_b).items()}
        xi_next, jac = horizon(ins["x_k"], ins["inputs"], ins["dist"], ins["yaw"])
        outs = stages(ins["x_k"], ins["x_k1"], ins["inputs"], xi_next, jac, ins["xr_k"], ins["xr_k1"], ins["u_ref"],
                      *(ins[name] for name in ("s_eq", "s_x", "s_u", "s_a", "s_b", "s_g", "s_dx", "s_du",
                                               "speed", "support", "tilt_max")))
        eq0 = ins["xi0"] - ins["xr_0"]  # the first state's rows: xi_0 = the measured state
        dev0 = ins["x_0"] - ins["xr_0"]
        eq0_s, dev0_s = eq0 * ins["s_eq0"], dev0 * ins["s_dx0"]
        out_exprs = [eq0, eq0, dev0, *outs[:11], eq0_s, eq0_s, dev0_s, *outs[11:22], ca.sum2(outs[22])]
        return ca.Function(f"nmpc_qp_n{n}", list(ins.values()), out_exprs, list(ins), list(self._data_outputs()))

    def _data_inputs(self, n_a: int, n_b: int) -> dict[str, tuple[int, int]]:
        """The data function's inputs (name: CasADi shape, a column per stage)."""
        n = self.n
        return {"x_0": (NX, 1), "x_k": (NX, n), "x_k1": (NX, n), "inputs": (NU, n), "dist": (3, 1), "yaw": (1, 1),
                "xr_0": (NX, 1), "xr_k": (NX, n), "xr_k1": (NX, n), "u_ref": (NU, n), "xi0": (NX, 1),
                "s_eq0": (NX, 1), "s_eq": (NX, n), "s_x": (N_STATE_ROWS, n), "s_u": (N_INPUT_ROWS, n),
                "s_a": (n_a, n), "s_b": (n_b, n), "s_g": (2, n), "s_dx0": (NX, 1), "s_dx": (NX, n), "s_du": (NU, n),
                "speed": (3, 1), "support": (4, 1), "tilt_max": (1, 1)}

    @staticmethod
    def _data_outputs() -> tuple[str, ...]:
        names = ("eq0_lo", "eq0_hi", "dev0", "eq_lo", "eq_hi", "lo_x", "hi_x", "lo_u", "hi_u", "a", "b", "grad",
                 "dev_x", "dev_u")
        return (*names, *(f"{name}_s" for name in names), "check")

    def _add_curvature(self, states: np.ndarray, duals: np.ndarray) -> None:
        """The state tilt rows' curvature (weighted by their multipliers) into P, its linear term -H (guess - ref)."""
        mu_tilt = duals[self.m_eq + N_STATE_ROWS - 1 : self.m_eq + self.m_x : N_STATE_ROWS]
        curved = max(mu_tilt.tolist()) > 0.0  # every tick, mostly False: a third of ndarray.max on a strided view
        if not (curved or self._curved):
            return
        mu_x = np.maximum(mu_tilt, 0.0)
        d = self.p_mat.data
        d[:] = self._p_base
        self._curved = curved
        self._p_dirty = True
        if not curved:
            return
        att = states[1:, MPC_STATE.att]
        cr, sr, cp, sp = np.cos(att[:, 0]), np.sin(att[:, 0]), np.cos(att[:, 1]), np.sin(att[:, 1])
        scale = mu_x / self._sin_tilt  # Hessian of (1 - cos r cos p) / sin T: [[cr cp, -sr sp], [-sr sp, cr cp]]
        h_diag, h_off = scale * cr * cp, -scale * sr * sp
        d[self._curv_x[0]] += h_diag
        d[self._curv_x[1]] += h_diag
        d[self._curv_x[2]] += h_off
        self._q_dirty = True
        att_dev = self.dev[NX : self.nxs].reshape(self.n, NX)[:, MPC_STATE.att]
        q_x = self.q[NX : self.nxs].reshape(self.n, NX)
        q_x[:, MPC_STATE.roll] = -(h_diag * att_dev[:, 0] + h_off * att_dev[:, 1])
        q_x[:, MPC_STATE.pitch] = -(h_off * att_dev[:, 0] + h_diag * att_dev[:, 1])

    def solve(self, y_warm: np.ndarray) -> tuple[np.ndarray, np.ndarray, str, int]:
        """Push the assembled (scaled) data, solve warm-started at the guess and ``y_warm``.

        -> (deviation from the reference (nz,), y, status, iterations), unscaled.
        """
        x, y, status, iters = self.solve_scaled(y_warm)
        x *= self._sd
        y /= self._se_c
        return x, y, status, iters

    def solve_scaled(self, y_warm: np.ndarray) -> tuple[np.ndarray, np.ndarray, str, int]:
        """``solve`` with OSQP's x and y as OSQP returns them, in the scaled QP's units (``unscaling`` undoes it:
        the NMPC does that in its native solution function, with the rest of its post-processing)."""
        solver = self.solver
        q_s = np.multiply(self.q, self._fq, out=self._s_q) if self._q_dirty else None
        solver.update_vectors(q=q_s, lo=self._lo_s, hi=self._hi_s)
        px = np.multiply(self.p_mat.data, self._fp, out=self._s_p) if self._p_dirty else None
        solver.update_matrices(px=px, ax=self._a_vals_s, ax_idx=self._a_var)
        self._p_dirty = self._q_dirty = False
        solver.warm_start(self._dev_s, np.multiply(y_warm, self._se_c, out=self._s_y))
        return solver.solve()

    @property
    def unscaling(self) -> tuple[np.ndarray, np.ndarray]:
        """(D, c / E) of the fixed scaling (``setup``): x = D x_scaled, y = y_scaled / (c / E)."""
        return self._sd, self._se_c

    def _refresh_a(self) -> None:
        if self._a_stale:  # A's unscaled values: OSQP gets the scaled ones, only diagnostics read these
            self.a_mat.data[self._a_var] = self._a_vals
            self._a_stale = False

    def problem(self) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """The assembled QP as it is, unscaled: copies of (P upper triangle, q, A, l, u), for tests and tools."""
        self._refresh_a()
        return self.p_mat.copy(), self.q.copy(), self.a_mat.copy(), self.lo.copy(), self.hi.copy()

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
        self._refresh_a()
        self.rows = rows = self.a_mat @ self.dev  # every row at the guess
        lo, hi = self.lo - rows, self.hi - rows  # bounds on a step from the guess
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
        if steps == 1:  # every tick: one gather through the indices of the same shift
            return y[self._shift1]
        return shift_stages(y, self._y_blocks, steps, np.empty_like(y))

    def reset(self) -> None:
        self.y = np.zeros(self.m)
        self.solver.reset()
