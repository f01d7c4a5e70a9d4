"""QP solvers behind one small interface, so a controller's per-tick QP can be handed to any of them.

Every controller here solves min 1/2 z'Pz + q'z s.t. l <= Az <= u (OSQP's form: P as its upper triangle, bounds
beyond +-``OSQP_INFTY`` absent) with the sparsity pattern fixed at start-up and new values every tick. ADMM
(OSQP) needs hundreds to thousands of iterations once bounds are active (issue 19), interior-point (PIQP,
Clarabel), proximal (ProxQP) and active-set (DAQP) methods far fewer, so the choice is measured
(bench/bench_qp_backends.py, docs/qp_backends.md), and this module lets the bench and the controllers switch.

A backend is set up once (``setup``: pattern and first values), gets new values per tick (``update_vectors``,
``update_matrices``: values in the set-up patterns), an optional warm start, and ``solve`` returns
``QpResult(x, y, status, iterations)`` with y in OSQP's sign convention (P z + q + A'y = 0; y > 0 where the
upper bound is active), so callers need not know which solver ran. The solver itself is built at the first
solve (our controllers set OSQP up with placeholder bounds): rows with l == u then are equalities, a side then
absent (beyond +-1e20) stays absent, and both must stay so. Status names are OSQP's short ones
(``mpc_common.osqp_status``): "solved", "max_iter", ...

Only OSQP is a hard dependency; ``make_backend`` names the pip package to install when another is missing.
"""

from __future__ import annotations

import importlib
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from companion.control.hpipm_ocp import HpipmOcp, HpipmUnavailable, shim_library
from companion.control.mpc_common import OSQP_INFTY, QpSolver

__all__ = [
    "BACKENDS",
    "BackendSolver",
    "BackendUnavailable",
    "HpipmBackend",
    "OcpStages",
    "QpBackend",
    "QpResult",
    "SwitchingSolver",
    "available_backends",
    "hpipm_settings",
    "make_backend",
    "require",
    "resolve_qp_solver",
]

_BIG = 1e20  # a bound at or beyond this is absent (OSQP's 1e30 included)
log = logging.getLogger(__name__)


class BackendUnavailable(ImportError):
    """A QP backend's package is not installed; the message names the pip package."""


def require(module: str, pip_name: str, backend: str) -> ModuleType:
    """Import ``module`` or raise :class:`BackendUnavailable` saying what to ``pip install``."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise BackendUnavailable(
            f"QP backend {backend!r} needs the Python package {pip_name!r}, which is not installed: "
            f"pip install {pip_name}"
        ) from exc


@dataclass
class QpResult:
    """One solve: primal x, multipliers y (OSQP's convention), status name, the solver's iteration count."""

    x: np.ndarray
    y: np.ndarray
    status: str
    iterations: int


def _index_matrix(m: sp.csc_matrix) -> sp.csc_matrix:
    """``m``'s pattern with data 1..nnz: after any reordering, ``data - 1`` are the positions in ``m.data``."""
    m = sp.csc_matrix(m)
    m.sort_indices()
    return sp.csc_matrix((np.arange(1.0, m.nnz + 1.0), m.indices, m.indptr), shape=m.shape)


def _gather(indexed: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
    """(positions into the source data, signs) of a matrix built from ``_index_matrix`` pieces."""
    idx = indexed.data
    return (np.abs(idx) - 1).astype(np.int64), np.sign(idx)


def _full_from_upper(p_upper: sp.csc_matrix) -> tuple[sp.csc_matrix, np.ndarray]:
    """The symmetric P from its upper triangle, and where each of its entries sits in the upper data."""
    up = _index_matrix(sp.triu(p_upper, format="csc"))
    full = (up + sp.triu(up, 1).T).tocsc()
    full.sort_indices()
    pos, _ = _gather(full)
    return full, pos


class QpBackend:
    """The per-tick QP path of one solver; subclasses translate to its own form."""

    name = "?"
    warm_starts = False  # whether ``warm_start`` is used at all (interior-point methods ignore it)

    def __init__(self, **settings: Any) -> None:
        self.settings = settings
        self.n = self.m = 0

    def setup(self, p: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, lo: np.ndarray, hi: np.ndarray) -> None:
        """Pattern and first values; P as its upper triangle (OSQP's form), every row l <= a z <= u."""
        p = sp.triu(sp.csc_matrix(p), format="csc")
        a = sp.csc_matrix(a)
        p.sort_indices()
        a.sort_indices()
        self.p_upper, self.a = p.copy(), a.copy()
        self.q = np.array(q, dtype=float)
        self.lo, self.hi = np.array(lo, dtype=float), np.array(hi, dtype=float)
        self.n, self.m = a.shape[1], a.shape[0]
        self.eq = self.lo == self.hi
        self.built = False
        self.reset()

    def _setup(self) -> None:
        raise NotImplementedError

    def update_vectors(self, q: np.ndarray | None = None, lo: np.ndarray | None = None,
                       hi: np.ndarray | None = None) -> None:
        """New q and/or bounds (equality rows must stay equalities)."""
        if q is not None:
            self.q[:] = q
        if lo is not None:
            self.lo[:] = lo
        if hi is not None:
            self.hi[:] = hi
        if self.built:
            self._vectors_changed(q is not None, lo is not None or hi is not None)

    def update_matrices(self, px: np.ndarray | None = None, ax: np.ndarray | None = None,
                        ax_idx: np.ndarray | None = None) -> None:
        """New values of P (upper data) and A in their set-up patterns; with ``ax_idx`` only those of A."""
        if px is not None:
            self.p_upper.data[:] = px
        if ax is not None:
            if ax_idx is None:
                self.a.data[:] = ax
            else:
                self.a.data[ax_idx] = ax
        if self.built:
            self._matrices_changed(px is not None, ax is not None)

    def warm_start(self, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None:
        """A primal/dual guess for the next solve, where the method can use one."""

    def reset(self) -> None:
        """Forget every state carried from one solve to the next (warm starts, adapted parameters)."""

    def _vectors_changed(self, q: bool, bounds: bool) -> None:
        raise NotImplementedError

    def _matrices_changed(self, p: bool, a: bool) -> None:
        raise NotImplementedError

    builds_early = False  # True: ``prepare`` may run before the first real bounds (set-up needs none of them)

    def prepare(self) -> None:
        """Build the solver now (otherwise the first solve does)."""
        if not self.built:
            self.eq = self.lo == self.hi
            self._setup()
            self.built = True

    def solve(self) -> QpResult:
        """Solve the current QP (building the solver on the first call)."""
        self.prepare()
        return self._solve()

    def _solve(self) -> QpResult:
        raise NotImplementedError

    def _split_rows(self) -> None:
        """The form of solvers that take equalities apart: the symmetric P (``_p``), the equality rows
        (``_aeq``) and the others (``_ain``), each with where its entries sit in our data (``_p_pos``,
        ``_aeq_pos``, ``_ain_pos``; refreshed by ``_refresh_split``), and the row indices of both."""
        eq, ineq = np.flatnonzero(self.eq), np.flatnonzero(~self.eq)
        self._eq_rows, self._in_rows = eq, ineq
        p_full, self._p_pos = _full_from_upper(self.p_upper)
        self._p = sp.csc_matrix((self.p_upper.data[self._p_pos], p_full.indices, p_full.indptr), shape=p_full.shape)
        idx = _index_matrix(self.a)
        parts = []
        for rows in (eq, ineq):
            part = idx[rows].tocsc()
            part.sort_indices()
            pos, _ = _gather(part)
            parts.append((sp.csc_matrix((self.a.data[pos], part.indices, part.indptr), shape=part.shape), pos))
        (self._aeq, self._aeq_pos), (self._ain, self._ain_pos) = parts

    def _refresh_split(self, p: bool, a: bool) -> None:
        """New values of P and/or A into ``_split_rows``' matrices (their patterns stay)."""
        if p:
            self._p.data[:] = self.p_upper.data[self._p_pos]
        if a:
            self._aeq.data[:] = self.a.data[self._aeq_pos]
            self._ain.data[:] = self.a.data[self._ain_pos]

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(l, u) with absent bounds as +-inf."""
        lo = np.where(self.lo <= -_BIG, -math.inf, self.lo)
        hi = np.where(self.hi >= _BIG, math.inf, self.hi)
        return lo, hi


class OsqpBackend(QpBackend):
    """OSQP through ``mpc_common.QpSolver`` (the controllers' own path); settings as ``osqp.OSQP.setup``."""

    name = "osqp"
    warm_starts = True

    def setup(self, p: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, lo: np.ndarray, hi: np.ndarray) -> None:
        """As the controllers do: OSQP set up at once (it has no row types to infer)."""
        super().setup(p, q, a, lo, hi)
        self._setup()
        self.built = True

    def _setup(self) -> None:
        self.solver = QpSolver()
        lo, hi = np.maximum(self.lo, -OSQP_INFTY), np.minimum(self.hi, OSQP_INFTY)
        settings = {"verbose": False, **self.settings}
        self.solver.setup(self.p_upper, self.q, self.a, lo, hi, settings)

    def _vectors_changed(self, q: bool, bounds: bool) -> None:
        self.solver.update_vectors(self.q if q else None, self.lo if bounds else None, self.hi if bounds else None)

    def _matrices_changed(self, p: bool, a: bool) -> None:
        self.solver.update_matrices(self.p_upper.data if p else None, self.a.data if a else None)

    def warm_start(self, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None:
        self.solver.warm_start(x, y)

    def reset(self) -> None:
        """Zero warm start and the set-up rho back (``QpSolver.reset``: adaptive rho otherwise carries over)."""
        if self.built:
            self.solver.reset()

    def _solve(self) -> QpResult:
        x, y, status, iters = self.solver.solve()
        return QpResult(x, y, status, iters)


_PIQP_STATUS = {"PIQP_SOLVED": "solved", "PIQP_MAX_ITER_REACHED": "max_iter", "PIQP_PRIMAL_INFEASIBLE": "infeasible",
                "PIQP_DUAL_INFEASIBLE": "infeasible", "PIQP_NUMERICS": "error", "PIQP_UNSOLVED": "error",
                "PIQP_INVALID_SETTINGS": "error"}


class PiqpBackend(QpBackend):
    """PIQP's sparse interior-point solver (proximal IPM): equality rows as A z = b, the rest as h_l <= G z <= h_u.

    Settings are ``piqp.Settings`` attributes; ``kkt_solver`` by name ("sparse_ldlt", "sparse_multistage", ...).
    PIQP has no warm start: every solve starts from its own initial point.
    """

    name = "piqp"

    def _setup(self) -> None:
        piqp = require("piqp", "piqp", self.name)
        self._piqp = piqp
        self._split_rows()
        eq, ineq = self._eq_rows, self._in_rows
        self.solver = piqp.SparseSolver()
        s = self.solver.settings
        s.verbose = False
        for key, value in self.settings.items():
            setattr(s, key, getattr(piqp, value) if key == "kkt_solver" else value)
        lo, hi = self._bounds()
        self.solver.setup(self._p, self.q, self._aeq, self.lo[eq], self._ain, lo[ineq], hi[ineq])
        self._status = {int(getattr(piqp, k)): v for k, v in _PIQP_STATUS.items()}
        self._dirty: dict[str, Any] = {}

    def _vectors_changed(self, q: bool, bounds: bool) -> None:
        if q:
            self._dirty["c"] = self.q
        if bounds:
            lo, hi = self._bounds()
            self._dirty.update(b=self.lo[self._eq_rows], h_l=lo[self._in_rows], h_u=hi[self._in_rows])

    def _matrices_changed(self, p: bool, a: bool) -> None:
        self._refresh_split(p, a)
        if p:
            self._dirty["P"] = self._p
        if a:
            self._dirty.update(A=self._aeq, G=self._ain)

    def _solve(self) -> QpResult:
        if self._dirty:
            self.solver.update(**self._dirty)
            self._dirty = {}
        status = self.solver.solve()
        res = self.solver.result
        y = np.empty(self.m)
        y[self._eq_rows] = res.y
        y[self._in_rows] = res.z_u - res.z_l
        return QpResult(np.array(res.x), y, self._status.get(int(status), "error"), int(res.info.iter))


class ClarabelBackend(QpBackend):
    """Clarabel's interior-point solver: equality rows in the zero cone, each finite side of the others as a row
    of the nonnegative cone (a side absent at set-up stays absent). Settings are ``DefaultSettings`` attributes;
    presolve is off so the data can be updated in place. No warm start."""

    name = "clarabel"

    def _setup(self) -> None:
        cl = require("clarabel", "clarabel", self.name)
        self._cl = cl
        eq = np.flatnonzero(self.eq)
        up = np.flatnonzero(~self.eq & (self.hi < _BIG))
        low = np.flatnonzero(~self.eq & (self.lo > -_BIG))
        self._rows = (eq, up, low)
        idx = _index_matrix(self.a)
        stacked = sp.vstack([idx[eq], idx[up], -idx[low]], format="csc")
        stacked.sort_indices()
        self._a_pos, self._a_sign = _gather(stacked)
        self._a_pat = stacked
        self._a_cl = sp.csc_matrix((self.a.data[self._a_pos] * self._a_sign, stacked.indices, stacked.indptr),
                                   shape=stacked.shape)
        cones = [cl.ZeroConeT(eq.size), cl.NonnegativeConeT(up.size + low.size)]
        settings = cl.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        for key, value in self.settings.items():
            setattr(settings, key, value)
        self.solver = cl.DefaultSolver(self.p_upper, self.q, self._a_cl, self._b(), cones, settings)
        self._status = {"Solved": "solved", "AlmostSolved": "solved_inaccurate", "MaxIterations": "max_iter",
                        "MaxTime": "time_limit", "PrimalInfeasible": "infeasible", "DualInfeasible": "infeasible",
                        "AlmostPrimalInfeasible": "infeasible", "AlmostDualInfeasible": "infeasible"}
        self._dirty: dict[str, Any] = {}

    def _b(self) -> np.ndarray:
        eq, up, low = self._rows
        return np.concatenate([self.lo[eq], np.minimum(self.hi[up], _BIG), -np.maximum(self.lo[low], -_BIG)])

    def _vectors_changed(self, q: bool, bounds: bool) -> None:
        if q:
            self._dirty["q"] = self.q
        if bounds:
            self._dirty["b"] = self._b()

    def _matrices_changed(self, p: bool, a: bool) -> None:
        if p:
            self._dirty["P"] = self.p_upper.data.copy()
        if a:
            self._dirty["A"] = self.a.data[self._a_pos] * self._a_sign

    def _solve(self) -> QpResult:
        if self._dirty:
            self.solver.update(**self._dirty)
            self._dirty = {}
        sol = self.solver.solve()
        eq, up, low = self._rows
        z = np.asarray(sol.z)
        y = np.zeros(self.m)
        y[eq] = z[: eq.size]
        y[up] += z[eq.size : eq.size + up.size]
        y[low] -= z[eq.size + up.size :]
        status = self._status.get(str(sol.status), "error")
        return QpResult(np.array(sol.x), y, status, int(sol.iterations))


class ProxqpBackend(QpBackend):
    """ProxSuite's ProxQP (proximal augmented Lagrangian), sparse or (``dense=True``) dense, warm-started from
    the given guess. Settings are ``proxqp.Settings`` attributes (``eps_abs``, ``max_iter``, ...)."""

    name = "proxqp"
    warm_starts = True

    def __init__(self, dense: bool = False, **settings: Any) -> None:
        super().__init__(**settings)
        self.dense = dense
        self._wx, self._wy = np.zeros(0), np.zeros(0)
        if dense:
            self.name = "proxqp_dense"

    def _setup(self) -> None:
        proxsuite = require("proxsuite", "proxsuite", self.name)
        pq = proxsuite.proxqp
        self._pq = pq
        self._split_rows()
        eq, ineq = self._eq_rows, self._in_rows
        module = pq.dense if self.dense else pq.sparse
        self.solver = module.QP(self.n, eq.size, ineq.size)
        s = self.solver.settings
        s.verbose = False
        s.initial_guess = pq.InitialGuess.WARM_START
        for key, value in self.settings.items():
            setattr(s, key, value)
        lo, hi = self._bounds()
        h, a_eq_m, c_m = self._mats()
        self.solver.init(h, self.q, a_eq_m, self.lo[eq].copy(), c_m, lo[ineq].copy(), hi[ineq].copy())
        self._status = {pq.PROXQP_SOLVED: "solved", pq.PROXQP_MAX_ITER_REACHED: "max_iter",
                        pq.PROXQP_PRIMAL_INFEASIBLE: "infeasible", pq.PROXQP_DUAL_INFEASIBLE: "infeasible",
                        pq.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: "solved_inaccurate"}
        self._dirty: dict[str, Any] = {}

    def _mats(self) -> tuple[Any, Any, Any]:
        if self.dense:
            return self._p.toarray(), self._aeq.toarray(), self._ain.toarray()
        return self._p, self._aeq, self._ain

    def _vectors_changed(self, q: bool, bounds: bool) -> None:
        if q:
            self._dirty["g"] = self.q
        if bounds:
            lo, hi = self._bounds()
            self._dirty.update(b=self.lo[self._eq_rows].copy(), l=lo[self._in_rows].copy(), u=hi[self._in_rows].copy())

    def _matrices_changed(self, p: bool, a: bool) -> None:
        self._refresh_split(p, a)
        if p or a:
            h, a_eq, c = self._mats()
            self._dirty.update(H=h, A=a_eq, C=c)
            if not self.dense:  # proxsuite 0.8's sparse update on the old preconditioner diverged (40000 its)
                self._dirty["update_preconditioner"] = True

    def warm_start(self, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None:
        if x is not None:
            self._wx = np.array(x, dtype=float)
        if y is not None:
            self._wy = np.array(y, dtype=float)

    def reset(self) -> None:
        self._wx, self._wy = np.zeros(self.n), np.zeros(self.m)

    def _solve(self) -> QpResult:
        if self._dirty:
            self.solver.update(**self._dirty)
            self._dirty = {}
        wy = self._wy
        self.solver.solve(self._wx, wy[self._eq_rows], wy[self._in_rows])
        res = self.solver.results
        y = np.empty(self.m)
        y[self._eq_rows] = res.y
        y[self._in_rows] = res.z
        x = np.array(res.x)
        self._wx, self._wy = x, y.copy()  # the solution is the next guess unless the caller warm-starts otherwise
        return QpResult(x, y, self._status.get(res.info.status, "error"), int(res.info.iter))


class DaqpBackend(QpBackend):
    """DAQP (dual active set, dense) on the QP with its equality rows eliminated.

    The equality rows (l == u at set-up) must determine the first ``len(eq rows)`` variables (the stage-major
    states of our sparse MPC forms: dynamics rows over the states): z = z_p + Z w with w the remaining variables
    (inputs, slacks), Z = [-A_xx^-1 A_xw; I]; DAQP then solves the dense QP in w (H = Z'PZ positive definite
    through R). The elimination is redone only when P or A change (every NMPC tick, never for the LMPC). With no
    equality rows (the condensed LMPC) the QP goes to DAQP as it is. DAQP warm-starts from its own last active set.
    Settings are DAQP's (``primal_tol``, ``iter_limit``, ...).
    """

    name = "daqp"
    warm_starts = True

    def _setup(self) -> None:
        daqp = require("daqp", "daqp", self.name)
        eq, ineq = np.flatnonzero(self.eq), np.flatnonzero(~self.eq)
        self._eq_rows, self._in_rows = eq, ineq
        self._ne = ne = eq.size
        self._nw = self.n - ne
        self._model = daqp.Model()
        self._condense()
        self._model.setup(self._h, self._f, self._g, *self._dense_bounds(), None)
        if self.settings:
            self._model.settings = dict(self.settings)
        self._pending: dict[str, Any] = {}

    def _condense(self) -> None:
        """Z, H = Z'PZ and G = A_in Z for the current matrices (the part that does not depend on q, l, u)."""
        ne, p_full = self._ne, self.p_upper + sp.triu(self.p_upper, 1).T
        a = self.a.tocsr()
        a_in = a[self._in_rows]
        if ne == 0:
            self._h, self._g = p_full.toarray(), a_in.toarray()
            self._lu = None
            self._p_full, self._a_in = p_full.tocsr(), a_in
            self._f = self.q.copy()
            return
        a_eq = a[self._eq_rows]
        a_xx, a_xw = a_eq[:, :ne].tocsc(), a_eq[:, ne:].toarray()
        self._lu = spla.splu(a_xx)
        z = np.vstack([-self._lu.solve(a_xw), np.eye(self._nw)])
        self._z = z
        self._p_full, self._a_in = p_full.tocsr(), a_in
        pz = self._p_full @ z
        h = z.T @ pz
        self._h = 0.5 * (h + h.T)
        self._g = np.ascontiguousarray(a_in @ z)
        self._f = self._linear()

    def _particular(self) -> np.ndarray:
        """z_p: the equality rows met with w = 0."""
        zp = np.zeros(self.n)
        if self._ne:
            zp[: self._ne] = self._lu.solve(self.lo[self._eq_rows])
        return zp

    def _linear(self) -> np.ndarray:
        if self._ne == 0:
            return self.q.copy()
        self._zp = zp = self._particular()
        return self._z.T @ (self._p_full @ zp + self.q)

    def _dense_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._bounds()
        lo, hi = lo[self._in_rows], hi[self._in_rows]
        if self._ne:
            shift = self._a_in @ self._zp
            lo, hi = lo - shift, hi - shift
        return np.minimum(hi, _BIG), np.maximum(lo, -_BIG)

    def _vectors_changed(self, q: bool, bounds: bool) -> None:
        self._pending["vectors"] = True

    def _matrices_changed(self, p: bool, a: bool) -> None:
        if p or a:
            self._pending["matrices"] = True

    def reset(self) -> None:
        """A fresh workspace: no active set carried over."""
        if self.built:
            self._setup()

    def _solve(self) -> QpResult:
        pend, self._pending = self._pending, {}
        if pend.get("matrices"):
            self._condense()
            hi, lo = self._dense_bounds()
            self._model.update(H=self._h, f=self._f, A=self._g, bupper=hi, blower=lo)
        elif pend.get("vectors"):
            self._f = self._linear()
            hi, lo = self._dense_bounds()
            self._model.update(f=self._f, bupper=hi, blower=lo)
        w, _, flag, info = self._model.solve()
        w = np.asarray(w)
        lam = np.asarray(info["lam"])
        x = self._zp + self._z @ w if self._ne else w.copy()
        y = np.zeros(self.m)
        y[self._in_rows] = lam
        if self._ne:  # stationarity over the eliminated variables gives the equality rows' multipliers
            grad = self._p_full @ x + self.q + self._a_in.T @ lam
            y[self._eq_rows] = -self._lu.solve(grad[: self._ne], trans="T")
        status = "solved" if flag >= 1 else ("max_iter" if flag == -4 else "error")
        return QpResult(x, y, status, int(info["iterations"]))


@dataclass(frozen=True)
class OcpStages:
    """Where a sparse MPC QP's variables and rows sit in a stage-wise optimal control problem (HPIPM's layout).

    ``var_order[i]`` is the QP variable at position i of [x_0 u_0 x_1 u_1 ... x_N]; ``row_order[i]`` the QP row
    at position i of [gap_0 con_0 gap_1 con_1 ... gap_{N-1} con_{N-1} con_N], a gap block being the dynamics
    rows that define x_{k+1} (a diagonal on x_{k+1}, anything on x_k and u_k) and con_k the other rows on x_k and
    u_k only; ``nx``, ``nu`` and ``ng`` have N + 1 entries each (the last stage may have inputs: the LMPC's
    slacks).
    """

    var_order: np.ndarray
    row_order: np.ndarray
    nx: tuple[int, ...]
    nu: tuple[int, ...]
    ng: tuple[int, ...]

    def __post_init__(self) -> None:
        n = len(self.nx) - 1
        if n < 1 or len(self.nu) != n + 1 or len(self.ng) != n + 1:
            raise ValueError(f"OcpStages: nx, nu, ng need N + 1 entries each, got {self.nu}, {self.ng}")
        if self.var_order.size != sum(self.nx) + sum(self.nu):
            raise ValueError("OcpStages: var_order does not cover the stages' states and inputs")
        if self.row_order.size != sum(self.nx[1:]) + sum(self.ng):
            raise ValueError("OcpStages: row_order does not cover the stages' gaps and constraints")


_HPIPM_STATUS = {0: "solved", 1: "max_iter", 2: "error", 3: "error"}  # success, max iter, min step, NaN


def hpipm_settings(eps_abs: float, iter_max: int = 30) -> dict[str, Any]:
    """HPIPM's settings for a controller whose OSQP tolerance is ``eps_abs``: speed_abs (acados' fastest), its
    exit on the residuals too (``comp_res_exit``: on complementarity alone the multipliers of the NMPC's
    saturated QPs were up to 5 off stationarity, with it 1e-2), stationarity and complementarity at eps / 10,
    the rows at eps / 100 (at eps 1e-4: 7-10 iterations on the saturated NMPC, 2 nominal), eps at least 1e-6."""
    # speed_abs' floor: asked for 1e-9 it stopped "solved" with multipliers 1e-2 off stationarity (at 1e-6: 2e-5)
    tol = max(eps_abs, 1e-6)
    return {"mode": "speed_abs", "iter_max": iter_max, "comp_res_exit": 1, "tol_stat": tol / 10.0,
            "tol_comp": tol / 10.0, "tol_eq": tol / 100.0, "tol_ineq": tol / 100.0}


class HpipmBackend(QpBackend):
    """HPIPM (interior point on the OCP structure: a Riccati recursion per iteration, what acados runs) through
    ``hpipm_ocp``'s shim over the HPIPM that CasADi's wheels ship: no package beyond CasADi itself.

    ``stages`` (an :class:`OcpStages`) says how the QP is a stage-wise OCP; the other settings go to
    ``hpipm_ocp.HpipmOcp`` (mode "speed_abs" as acados' fastest, iter_max, mu0, tolerances). HPIPM starts
    every solve from its own point: no warm start.
    """

    name = "hpipm"
    builds_early = True  # its set-up needs no bounds: built with the controller, never in the first solve

    def _setup(self) -> None:
        settings = dict(self.settings)
        stages = settings.pop("stages", None)
        if not isinstance(stages, OcpStages):
            raise ValueError("QP backend 'hpipm' needs stages=OcpStages(...): the QP's stage-wise layout")
        try:
            self._ocp = HpipmOcp(self.p_upper, self.a, stages, **settings)
        except HpipmUnavailable as exc:
            raise BackendUnavailable(f"QP backend 'hpipm': {exc}") from exc
        self._ocp.bind(self.p_upper.data, self.a.data, self.q, self.lo, self.hi)
        # an equality held as a box (the first state's rows, l == u at solve time): HPIPM's two bound multipliers
        # converge slowly to their difference (on a tight NMPC QP 4e-4 relative, 0.03 off stationarity), so its
        # multiplier is taken from the stationarity of its variable instead, which every other row's fixes.
        # Prepared for every box row (each bounds its own variable): which are equalities is read per solve
        boxes = self._ocp.box_rows
        rows = np.array([r for r, _ in boxes], dtype=np.int64)
        cols = [j for _, j in boxes]
        full, pos = _full_from_upper(self.p_upper)
        # per boxed variable j: P's column j (positions in the upper data, rows) and A's column j but the box row
        p_pos = [pos[full.indptr[j] : full.indptr[j + 1]] for j in cols]
        p_row = [full.indices[full.indptr[j] : full.indptr[j + 1]] for j in cols]
        a_all = [np.arange(self.a.indptr[j], self.a.indptr[j + 1]) for j in cols]
        a_pos = [k[self.a.indices[k] != r] for k, r in zip(a_all, rows, strict=True)]
        empty = np.zeros(0, np.int64)
        self._box_rows, self._box_vars = rows, np.array(cols, dtype=np.int64)
        self._box_coef_pos = np.array([k[self.a.indices[k] == r][0] for k, r in zip(a_all, rows, strict=True)],
                                      dtype=np.int64)
        self._box_p = (np.concatenate(p_pos) if cols else empty, np.concatenate(p_row) if cols else empty,
                       np.repeat(np.arange(len(cols)), [len(v) for v in p_pos]))
        a_cat = np.concatenate(a_pos) if cols else empty
        self._box_a = (a_cat, self.a.indices[a_cat], np.repeat(np.arange(len(cols)), [len(v) for v in a_pos]))

    def _vectors_changed(self, q: bool, bounds: bool) -> None:
        """Nothing to push: ``_solve`` reads the current data."""

    def _matrices_changed(self, p: bool, a: bool) -> None:
        """Nothing to push: ``_solve`` reads the current data."""

    def set_iteration_limit(self, iterations: int) -> None:
        """At most this many iterations per solve (up to the ``iter_max`` it was set up with)."""
        self.prepare()
        self._ocp.set_iter_max(min(int(iterations), self._ocp.iter_max_created))

    def _solve(self) -> QpResult:
        code, iters = self._ocp.solve()
        x, y = self._ocp.x.copy(), self._ocp.y.copy()
        eq = self.lo[self._box_rows] == self.hi[self._box_rows]
        if eq.any():  # y_r = -(P x + q + the other rows' A'y)_j / a_rj
            (pp, pr, pseg), (ap, ar, aseg) = self._box_p, self._box_a
            k = self._box_vars.size
            grad = self.q[self._box_vars].copy()
            grad += np.bincount(pseg, self.p_upper.data[pp] * x[pr], minlength=k)
            grad += np.bincount(aseg, self.a.data[ap] * y[ar], minlength=k)
            y[self._box_rows[eq]] = -grad[eq] / self.a.data[self._box_coef_pos[eq]]
        status = _HPIPM_STATUS.get(code, "error")
        if status == "solved" and not (np.isfinite(x).all() and np.isfinite(y).all()):
            status = "error"
        return QpResult(x, y, status, iters)


BACKENDS: dict[str, Callable[..., QpBackend]] = {
    "osqp": OsqpBackend,
    "piqp": PiqpBackend,
    "clarabel": ClarabelBackend,
    "proxqp": ProxqpBackend,
    "proxqp_dense": lambda **kw: ProxqpBackend(dense=True, **kw),
    "daqp": DaqpBackend,
    "hpipm": HpipmBackend,
}
_MODULES = {"osqp": ("osqp", "osqp"), "piqp": ("piqp", "piqp"), "clarabel": ("clarabel", "clarabel"),
            "proxqp": ("proxsuite", "proxsuite"), "proxqp_dense": ("proxsuite", "proxsuite"),
            "daqp": ("daqp", "daqp"), "hpipm": ("casadi", "casadi")}  # HPIPM ships with CasADi


def make_backend(name: str, **settings: Any) -> QpBackend:
    """A backend by name (``BACKENDS``); raises :class:`BackendUnavailable` naming the package if missing."""
    if name not in BACKENDS:
        raise ValueError(f"QP backend {name!r}: expected one of {sorted(BACKENDS)}")
    require(*_MODULES[name], name)
    return BACKENDS[name](**settings)


def resolve_qp_solver(asked: str, default: str) -> str:
    """The QP method a controller flies: ``asked`` ("osqp", "hpipm", ...), or for "auto" ``default`` when it
    can run here, else OSQP with a warning naming why. An asked-for method that cannot run raises
    :class:`BackendUnavailable` with the reason."""
    choice = default if asked == "auto" else asked
    if choice == "osqp":
        return choice
    try:
        if choice in ("hpipm", "osqp+hpipm"):
            shim_library()
        else:
            require(*_MODULES[choice], choice)
    except (BackendUnavailable, HpipmUnavailable) as exc:
        if asked != "auto":
            raise BackendUnavailable(f"qp_solver {choice!r} cannot run here: {exc}") from exc
        log.warning("qp_solver auto: %s cannot run here (%s); using OSQP", choice, exc)
        return "osqp"
    return choice


def available_backends() -> list[str]:
    """The backends whose packages import here."""
    out = []
    for name, (module, pip_name) in _MODULES.items():
        try:
            require(module, pip_name, name)
        except BackendUnavailable:
            continue
        out.append(name)
    return out



class BackendSolver:
    """A :class:`QpBackend` behind ``mpc_common.QpSolver``'s interface, the one the controllers call, so that a
    controller's QP can go to another solver without touching its per-tick code (``RtiQp.use_backend``,
    ``LinearMpc.use_qp_backend``). OSQP-only calls (rho, settings) are accepted and ignored: an interior-point
    or active-set method has no rho, and no time limit is applied (its iteration count is its bound)."""

    time_limit_pending = False

    def __init__(self, backend: QpBackend) -> None:
        self.backend = backend
        self.prob = self  # ``PlanReplay.update_qp_settings`` goes through ``prob``: OSQP's settings, ignored
        self.prim_res = math.inf  # 0 after a solve the backend calls solved, inf otherwise

    @property
    def n(self) -> int:
        return self.backend.n

    @property
    def m(self) -> int:
        return self.backend.m

    def setup(self, p: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, lo: np.ndarray, hi: np.ndarray,
              settings: dict | None = None) -> None:
        """As ``QpSolver.setup``; OSQP's ``settings`` do not apply (the backend has its own). A backend whose
        set-up needs no bounds is built here, so that a flight never builds it in a tick."""
        self.backend.setup(p, q, a, lo, hi)
        if self.backend.builds_early:
            self.backend.prepare()

    def update_vectors(self, q: np.ndarray | None = None, lo: np.ndarray | None = None,
                       hi: np.ndarray | None = None) -> None:
        self.backend.update_vectors(q, lo, hi)

    def update_matrices(self, px: np.ndarray | None = None, ax: np.ndarray | None = None,
                        ax_idx: np.ndarray | None = None) -> None:
        self.backend.update_matrices(px, ax, ax_idx)

    def warm_start(self, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None:
        if self.backend.warm_starts:
            self.backend.warm_start(x, y)

    def update_rho(self, rho: float) -> None:
        """OSQP's step size: nothing to do here."""

    def update_settings(self, **settings: float | int | bool) -> None:
        """OSQP's settings: only ``max_iter`` applies, where the backend has an iteration limit to set."""
        limit = getattr(self.backend, "set_iteration_limit", None)
        if "max_iter" in settings and limit is not None:
            limit(int(settings["max_iter"]))

    def reset(self) -> None:
        self.backend.reset()

    def solve(self) -> tuple[np.ndarray, np.ndarray, str, int]:
        res = self.backend.solve()
        self.prim_res = 0.0 if res.status == "solved" else math.inf
        return res.x, res.y, res.status, res.iterations


class SwitchingSolver:
    """OSQP while it converges quickly, HPIPM when it does not: ``mpc_common.QpSolver``'s interface over both.

    Nominally a warm-started OSQP converges in 5-10 iterations (0.3 ms on the NMPC against HPIPM's 0.5: two
    interior-point iterations cost more than five ADMM ones); with bounds active it runs into its cap (1000
    iterations, 13 ms) where HPIPM needs 7-13 (docs/qp_backends.md). So each solve goes to OSQP capped at
    ``handover_iterations``; if it stops unsolved, HPIPM solves the same QP. While the bounds stay active (a
    row within ``active_tol`` of a bound in HPIPM's solution) the next solves go straight to HPIPM; the first
    solve with none active goes back to OSQP. OSQP gets the data it missed when it next runs. ``last_used``
    names the solver of the last solve, ``handovers`` counts the solves OSQP handed on.
    """

    def __init__(self, osqp_solver: QpSolver, backend: QpBackend, handover_iterations: int = 25,
                 active_tol: float = 1e-6, watched_rows: np.ndarray | None = None) -> None:
        """``watched_rows`` (indices): the limits whose activity keeps HPIPM; default every inequality row. A
        soft-limit QP leaves out its slacks' s >= 0 rows: they sit at their bound whenever no limit is violated."""
        self.osqp = osqp_solver
        self.other = BackendSolver(backend)
        self.prob = self  # ``PlanReplay.update_qp_settings`` goes through ``prob``
        self.handover_iterations = int(handover_iterations)
        self.active_tol = float(active_tol)
        self.prim_res = math.inf
        self.last_used = "osqp"
        self.handovers = 0
        self._sticky = False
        self._max_iter = 1000
        self._pending: dict[str, Any] = {}
        self._warm: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
        self._watched = None if watched_rows is None else np.asarray(watched_rows, dtype=np.int64)

    @property
    def n(self) -> int:
        return self.osqp.n

    @property
    def m(self) -> int:
        return self.osqp.m

    @property
    def time_limit_pending(self) -> bool:
        return self.osqp.time_limit_pending

    def setup(self, p: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, lo: np.ndarray, hi: np.ndarray,
              settings: dict) -> None:
        """Both set up on the same QP; OSQP's ``max_iter`` is kept for ``update_settings`` and capped here."""
        settings = dict(settings)
        self._max_iter = int(settings.get("max_iter", self._max_iter))
        settings["max_iter"] = min(self._max_iter, self.handover_iterations)
        self.osqp.setup(p, q, a, lo, hi, settings)
        self.other.setup(p, q, a, lo, hi)
        self._ineq = np.flatnonzero(np.asarray(lo) != np.asarray(hi))

    # HPIPM's backend keeps the current q, l, u and A (``QpBackend``): OSQP is pushed from there when it next
    # runs; P goes as the caller gave it (OSQP's own upper pattern)
    def update_vectors(self, q: np.ndarray | None = None, lo: np.ndarray | None = None,
                       hi: np.ndarray | None = None) -> None:
        self.other.update_vectors(q, lo, hi)
        self._pending["q"] = self._pending.get("q", False) or q is not None
        self._pending["bounds"] = self._pending.get("bounds", False) or lo is not None or hi is not None

    def update_matrices(self, px: np.ndarray | None = None, ax: np.ndarray | None = None,
                        ax_idx: np.ndarray | None = None) -> None:
        self.other.update_matrices(px, ax, ax_idx)
        if px is not None:
            self._pending["px"] = px
        if ax is not None:
            self._pending["ax"] = True

    def warm_start(self, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None:
        self._warm = (x, y)

    def update_rho(self, rho: float) -> None:
        self.osqp.update_rho(rho)

    def update_settings(self, **settings: float | int | bool) -> None:
        """OSQP's settings; ``max_iter`` caps HPIPM too, and OSQP at the handover when that is lower."""
        if "max_iter" in settings:
            self._max_iter = int(settings["max_iter"])
            settings["max_iter"] = min(self._max_iter, self.handover_iterations)
            self.other.update_settings(max_iter=self._max_iter)
        self.osqp.update_settings(**settings)

    def reset(self) -> None:
        self.osqp.reset()
        self.other.reset()
        self._sticky = False
        self.last_used = "osqp"

    def _push_to_osqp(self) -> None:
        pend, self._pending = self._pending, {}
        b = self.other.backend
        if pend.get("q") or pend.get("bounds"):
            bounds = pend.get("bounds")
            self.osqp.update_vectors(b.q if pend.get("q") else None, b.lo if bounds else None, b.hi if bounds else None)
        if "px" in pend or pend.get("ax"):
            self.osqp.update_matrices(pend.get("px"), b.a.data if pend.get("ax") else None)
        x, y = self._warm
        if x is not None or y is not None:
            self.osqp.warm_start(x, y)

    def solve(self) -> tuple[np.ndarray, np.ndarray, str, int]:
        iterations = 0
        if not self._sticky:
            self._push_to_osqp()
            x, y, status, iterations = self.osqp.solve()
            if status == "solved":
                self.prim_res = self.osqp.prim_res
                self.last_used = "osqp"
                return x, y, status, iterations
            self.handovers += 1
        x, y, status, its = self.other.solve()
        self.prim_res = self.other.prim_res
        self.last_used = "hpipm"
        b = self.other.backend
        rows = b.a @ x
        watched = self._watched if self._watched is not None else self._ineq
        slack = np.minimum(b.hi - rows, rows - b.lo)[watched]
        self._sticky = status == "solved" and bool(slack.size) and float(slack.min()) <= self.active_tol
        return x, y, status, iterations + its
