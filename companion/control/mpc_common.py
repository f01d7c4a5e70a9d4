"""What the LMPC and the NMPC share below the controller level: input checks, the terminal cost, OSQP's
status names, a lean per-tick OSQP call and the shift of a stage-major vector by whole steps.

Both controllers solve one QP per tick with the same solver and settings (the paper's fair comparison), so
the per-tick OSQP path lives here once: :class:`QpSolver` pushes preallocated vectors and reads the result
without the generic wrapper's per-call work (see its docstring).
"""

from __future__ import annotations

import math
import signal
from collections.abc import Sequence

import numpy as np
import osqp
import scipy.sparse as sp

from companion.control.linear_model import HoverLinearModel, dare_terminal
from companion.control.types import MpcWeights, ReferenceWindow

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
_STATUS_BY_VALUE = {int(k): v for k, v in _STATUS.items()}
_SIGINT_VALUE = int(osqp.SolverStatus.OSQP_SIGINT)
OSQP_INFTY = 1e30  # OSQP's infinity: bounds beyond it are treated as absent (its Python wrapper clips to it)


def osqp_status(status_val: int) -> str:
    """OSQP's status as one of our short names ("solved", "max_iter", "infeasible", ...).

    OSQP catches Ctrl-C itself while it solves, so the process's own SIGINT handler never sees a Ctrl-C
    that lands mid-solve; hand it on, so "interrupt" still means hold and land, not one failed tick.
    """
    status_val = int(status_val)
    name = _STATUS_BY_VALUE.get(status_val)
    if name is not None:
        return name
    if status_val == _SIGINT_VALUE:
        signal.raise_signal(signal.SIGINT)
        return "interrupted"
    return "error"


def check_vector(name: str, value: np.ndarray, size: int) -> np.ndarray:
    """``value`` as a finite float vector of ``size`` entries, or a ValueError naming it."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected shape ({size},), got {arr.shape}")
    if not all(map(math.isfinite, arr.tolist())):  # every tick: a third of np.isfinite(arr).all() on 9 floats
        raise ValueError(f"{name}: contains non-finite values {arr}")
    return arr


def check_reference(ref: ReferenceWindow, horizon_steps: int, dt_s: float, grid_s: np.ndarray) -> None:
    """The grid contract of every controller: N + 1 or more points, sampled at its dt from now."""
    if not isinstance(ref, ReferenceWindow):
        raise TypeError(f"ref: expected a ReferenceWindow, got {type(ref).__name__}")
    if ref.steps < horizon_steps:
        raise ValueError(f"ReferenceWindow.t_s: {ref.steps + 1} points, the horizon needs {horizon_steps + 1}")
    t = ref.t_s
    lag = (t[: horizon_steps + 1] - grid_s).tolist()  # t_k - k dt; every tick: max/min on floats, not ndarrays
    if max(max(lag) - lag[0], lag[0] - min(lag)) > 1e-6 + 1e-3 * dt_s:  # ReferenceWindow has checked t_s is finite
        raise ValueError(
            f"ReferenceWindow.t_s: not sampled at the controller's dt {dt_s:.6f} s (first spacing {t[1] - t[0]:.6f} s)"
        )


def terminal_cost(lin: HoverLinearModel, weights: MpcWeights) -> np.ndarray:
    """Terminal P of eq. 7 for the hover model: the DARE solution or a scale of Q (``weights.terminal``)."""
    if weights.terminal == "dare":
        try:
            return dare_terminal(lin.a, lin.b, weights.q_diag, weights.r_diag)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(f"weights.terminal: DARE has no stabilising solution ({exc})") from exc
    return float(weights.terminal) * np.diag(weights.q_diag)


def shift_stages(vec: np.ndarray, blocks: Sequence[tuple[int, int]], steps: int, out: np.ndarray) -> np.ndarray:
    """``vec`` made of consecutive stage-major blocks (stages, width), each advanced by ``steps`` stages with
    its last stage repeated: the previous solution (or its multipliers) as the guess one tick later."""
    start = 0
    for stages, width in blocks:
        size = stages * width
        src = vec[start : start + size].reshape(stages, width)
        dst = out[start : start + size].reshape(stages, width)
        s = min(steps, stages - 1)
        dst[: stages - s] = src[s:]
        dst[stages - s :] = src[stages - 1]
        start += size
    return out


class QpSolver:
    """One OSQP problem with a short per-tick path: vectors in, (x, y, status, iterations) out.

    The generic ``osqp.OSQP.update``/``solve`` re-clip every bound to OSQP's infinity, look constants up and
    build a results namespace from every info field on each call (~20 us a tick, several % of a solve).
    Here the caller keeps its bounds within +-``OSQP_INFTY`` and the compiled solver object the wrapper
    itself uses is called directly when present; any other ``osqp`` build goes through the public API.
    """

    def __init__(self) -> None:
        self.prob = osqp.OSQP()
        self._solver: object | None = None
        self._pending_time_limit: float | None = None
        self._rho0 = 0.1  # OSQP's default, until ``setup``
        self.prim_res = math.inf  # the last solve's primal residual (unscaled; inf before the first)

    def setup(
        self, p: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, lo: np.ndarray, hi: np.ndarray, settings: dict
    ) -> None:
        """``settings`` as ``osqp.OSQP.setup`` takes them. A ``time_limit`` applies from the second solve on:
        OSQP counts the set-up time into the first solve's, which would cut the first solve of every flight."""
        settings = dict(settings)
        self._pending_time_limit = settings.pop("time_limit", None)
        self.prob.setup(p, q, a, lo, hi, **settings)
        self._rho0 = float(self.prob.settings.rho)  # what ``reset`` returns to (adaptive rho moves it)
        solver = getattr(self.prob, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "warm_start", "solve", "info", "solution")
        self._solver = solver if all(hasattr(solver, name) for name in needed) else None

    @property
    def time_limit_pending(self) -> bool:
        """True until the first solve, which runs without the time limit (see ``setup``)."""
        return self._pending_time_limit is not None

    @property
    def n(self) -> int:
        return int(self.prob.n)

    @property
    def m(self) -> int:
        return int(self.prob.m)

    def update_vectors(self, q: np.ndarray | None = None, lo: np.ndarray | None = None, hi: np.ndarray | None = None):
        """New q and/or bounds (float arrays of the problem's sizes, bounds within +-OSQP_INFTY)."""
        if self._solver is None:
            kw = {k: v for k, v in (("q", q), ("l", lo), ("u", hi)) if v is not None}
            self.prob.update(**kw)
        else:
            self._solver.update_data_vec(q, lo, hi)  # positional: pybind11 matches keywords by name per call

    def update_matrices(
        self, px: np.ndarray | None = None, ax: np.ndarray | None = None, ax_idx: np.ndarray | None = None
    ) -> None:
        """New values of P (upper triangle) and A in their set-up sparsity patterns (triggers a refactorisation);
        with ``ax_idx`` (int64 positions in A's CSC data) ``ax`` holds only those entries."""
        if self._solver is None:
            kw = {k: v for k, v in (("Px", px), ("Ax", ax), ("Ax_idx", ax_idx)) if v is not None}
            self.prob.update(**kw)
        else:
            self._solver.update_data_mat(px, None, ax, ax_idx)  # (P_x, P_i, A_x, A_i)

    def update_rho(self, rho: float) -> None:
        """A new ADMM step size for every constraint row (OSQP refactorises its KKT matrix once)."""
        if self._solver is None:
            self.prob.update_settings(rho=float(rho))
        else:
            self._solver.update_rho(float(rho))

    def warm_start(self, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None:
        if self._solver is None:
            self.prob.warm_start(x=x, y=y)
        else:
            self._solver.warm_start(x, y)

    def solve(self) -> tuple[np.ndarray, np.ndarray, str, int]:
        """-> (x, y, status name, ADMM iterations); x and y are fresh arrays."""
        if self._solver is None:
            res = self.prob.solve(raise_error=False)
            out = res.x, res.y, osqp_status(res.info.status_val), int(res.info.iter)
            self.prim_res = float(res.info.prim_res)
        else:
            s = self._solver
            s.solve()
            info = s.info
            sol = s.solution
            out = sol.x, sol.y, osqp_status(info.status_val), int(info.iter)
            self.prim_res = float(info.prim_res)
        if self._pending_time_limit is not None:
            self.prob.update_settings(time_limit=self._pending_time_limit)
            self._pending_time_limit = None
        return out

    def update_settings(self, **settings: float | int | bool) -> None:
        """Change OSQP settings in place (a ``time_limit`` before the first solve waits for it, see ``setup``)."""
        if self._pending_time_limit is not None and "time_limit" in settings:
            self._pending_time_limit = float(settings.pop("time_limit"))
        if settings:
            self.prob.update_settings(**settings)

    def reset(self) -> None:
        """Forget every state one solve hands the next: the warm start (zero primal and dual) and rho, back to
        its set-up value (one refactorisation). OSQP's adaptive rho carries its last value into the next solve,
        so without it two flights from a reset ran different iteration counts (issue 19, item 4)."""
        self.warm_start(np.zeros(self.n), np.zeros(self.m))
        self.update_rho(self._rho0)
