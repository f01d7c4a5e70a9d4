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
from companion.control.config import lmpc_config
from companion.control.linear_model import NU, NX, HoverLinearModel, TrimWorkspace
from companion.control.mpc_common import (
    OSQP_INFTY,
    QpSolver,
    check_reference,
    check_vector,
    osqp_status,
    terminal_cost,
)
from companion.control.qp_backends import (
    BackendSolver,
    OcpStages,
    SwitchingSolver,
    hpipm_settings,
    make_backend,
    resolve_qp_solver,
)
from companion.control.registry import ControllerKind, register
from companion.control.types import ControlOutput, MpcConfig, PlanReplay, ReferenceWindow, ResolvedLimits
from companion.control.yaw import YawCommander, hf_from_world
from companion.model.state_layout import MODEL_STATE, MPC_INPUT, MPC_STATE
from companion.model.vehicle_model import VehicleModel

__all__ = ["DEFAULT_FORMULATION", "Formulation", "LinearMpc", "osqp_status"]

Formulation = Literal["condensed", "sparse"]
# OSQP stopped by its caps (max_iter, time limit), with or without its own "inaccurate" verdict on the iterate
_CAPPED_STATUSES = frozenset({"max_iter", "time_limit", "solved_inaccurate"})
DEFAULT_FORMULATION: Formulation = "sparse"
# rho from the tilt-command multipliers (``_QpBase``): RHO_PLATEAU times the square of the fraction of stages
# whose command rides the tilt bound (multiplier above ACTIVE_DUAL r_att), at least the largest multiplier over
# RHO_FAR_DUAL r_att, at most RHO_MAX; changed when it moves by RHO_STEP (a refactorisation)
RHO_PLATEAU = 10.0
RHO_FAR_DUAL = 10.0
RHO_MAX = 100.0
ACTIVE_DUAL = 1e-4
RHO_STEP = 1.5
RHO_CHUNK = 50  # ADMM iterations between two rho updates within a solve
# osqp+hpipm: OSQP hands a solve on to HPIPM after this many iterations (nominally 5-10, up to 65 along Lissajous (2))
LMPC_HANDOVER_ITERATIONS = 80
_CHUNK_GOES_ON = frozenset({"max_iter", "solved_inaccurate"})  # a chunk's end, not the solve's
ENVELOPE_FROM = 0.8  # the speed envelope is checked from this fraction of the limit on
ENVELOPE_BRAKE = 1.0  # the envelope's braking tilt, a fraction of the commands' bound
_OSQP_NO_TIME_LIMIT = 1e10  # OSQP's default time_limit: none
_NO_CERTIFICATE = 1e-30  # OSQP's infeasibility tolerances, for a QP that cannot be infeasible
_SLACK_TOL = 1e-4  # a violation below this fraction of its limit is within OSQP's tolerance (eps 1e-4)


def _polygon_rows(max_tilt_rad: float) -> tuple[np.ndarray, float]:
    """Octagon inscribed in the tilt disc: rows over (roll, pitch) at 0/45/90/135 deg and their bound."""
    c = 1.0 / np.sqrt(2.0)
    rows = np.array([[1.0, 0.0], [0.0, 1.0], [c, c], [c, -c]])
    return rows, max_tilt_rad * np.cos(np.pi / 8.0)


class _Constraints:
    """Per-step rows on absolute states (k = 1..N) and inputs (k = 0..N-1), shared by both forms.

    Inputs: the tilt octagon on the commands and the thrust range, hard (the vehicle's limits). States: the speed
    box and the tilt octagon, soft, so the QP is never infeasible (hard, it was at the speed limit with the tilt
    still accelerating: stage 1 cannot be brought back within the box). Each stage has one slack per group
    (speed, tilt) in units of the penalty paid, ``s = soft_l1 * v`` for a violation v (m/s, rad), costing
    ``s + soft_l2 / (2 soft_l1^2) s^2``: an exact L1 penalty below multipliers of ``soft_l1`` (the soft QP's
    solution is then the hard one), and beyond them a stiff quadratic that holds the violation to
    (multiplier - soft_l1) / soft_l2. In those units the slack's linear cost is 1, so OSQP's cost scaling and
    its relative tolerances (over the largest |q|, |A'y|) stay those of the tracking cost. OSQP sees the slack
    through a coefficient 1 / soft_l1; at 1e-5 it took a violated soft row for an infeasibility certificate
    (its eps_prim_inf is 1e-4), so the LMPC asks for none (``_QpBase``). The bounds are never tighter than what
    the measured state allows (``state_upper``), so the penalty pays only for what a plan could avoid, and an
    active slack stays the exception: ADMM has to build the violated row's multiplier up to the penalty's
    slope, thousands of iterations (MpcConfig's ``soft_l1``).

    The attitude follows its command with the model's gain k (steady state k * cmd), so the state's tilt
    octagon is the command's scaled by the larger of the roll/pitch gains: a command held at its bound
    reaches it, and with the state rows at the command's bound (k = 1.012 on default_quad) a tilt-saturated plan
    made every stage's state row active just inside its command row, a degenerate active set along which OSQP
    needed thousands of iterations (PX4 SIH Lissajous (2): 463 of 1391 ticks at 300 or more;
    bench/replay_lmpc_log.py). When roll and pitch share their discrete (a, b), the scaled state octagon is
    implied by the command's (each face: c.att' = a c.att + b c.u <= a k U + b U = k U, as b = k (1 - a)),
    also from a measured tilt beyond it (``state_upper`` relaxes the tilt rows to it): its rows are left out
    of the QP (``kept``), because a saturated plan still brings the attitude within OSQP's tolerance of k U
    after a few time constants, the
    same degeneracy (forced-LMPC circles past the set, bench/bench_lmpc_beyond.py: a p99 of 294-1000 ADMM
    iterations with them, 175-393 without).
    """

    def __init__(self, limits: ResolvedLimits, n: int, lin: HoverLinearModel, soft_l1: float, soft_l2: float) -> None:
        poly, bound = _polygon_rows(limits.max_tilt_rad)
        att, att_cmd = MPC_STATE.att, MPC_INPUT.att_cmd
        a_att, b_att = np.diag(lin.a[att, att]), np.diag(lin.b[att, att_cmd])
        att_gain = float(max(lin.model.roll.gain, lin.model.pitch.gain))
        # states: speed box on v, tilt octagon on (roll_hf, pitch_hf): the full description, 7 rows
        cx = np.zeros((3 + 4, NX))
        cx[0:3, MPC_STATE.vel] = np.eye(3)
        cx[3:7, MPC_STATE.att] = poly
        self.cx = cx
        state_bound = bound * max(att_gain, 1.0)
        self.ux = np.concatenate([np.full(3, limits.max_speed_mps), np.full(4, state_bound)])
        self.lx = -self.ux
        self.ux_tiled = np.tile(self.ux, (n, 1))
        # the rows the QP holds, and their slack groups (0: speed, 1: tilt)
        implied = bool(np.allclose(a_att, a_att[0], rtol=1e-12, atol=0.0)
                       and np.allclose(b_att, b_att[0], rtol=1e-12, atol=0.0))
        self.kept = np.arange(3) if implied else np.arange(7)
        group = (self.kept >= 3).astype(int)
        self.groups = int(group.max()) + 1
        self.cxq = np.ascontiguousarray(cx[self.kept])
        self.cxq_t = np.ascontiguousarray(self.cxq.T)
        # a row's slack column: -1 / soft_l1 in its upper row, +1 / soft_l1 in its lower row
        self.slack_coef = np.zeros((len(self.kept), self.groups))
        self.slack_coef[np.arange(len(self.kept)), group] = 1.0 / soft_l1
        self.slack_quad = soft_l2 / soft_l1**2
        self.soft_l1 = soft_l1
        self.group_limit = np.array([limits.max_speed_mps, state_bound][: self.groups])  # for violation fractions
        # the speed envelope: velocities under a constant input f from xi0, v_k = (A^k xi0 + sum_{j<k} A^j f)_v
        powers = [np.eye(NX)]
        for _ in range(n):
            powers.append(lin.a @ powers[-1])
        stack = np.array(powers)
        self._a_pow_v = np.ascontiguousarray(stack[1:, MPC_STATE.vel, :])
        self._g_sum_v = np.ascontiguousarray(np.cumsum(stack[:-1], axis=0)[:, MPC_STATE.vel, :])
        self._b, self._bd, self._gravity_n = lin.b, lin.bd, lin.gravity_force_n()
        self._brake_tilt = ENVELOPE_BRAKE * bound
        self._thrust_range = (limits.min_thrust_n, limits.max_thrust_n)
        # inputs: tilt octagon on the commands, thrust range
        cu = np.zeros((4 + 1, NU))
        cu[0:4, MPC_INPUT.att_cmd] = poly
        cu[4, MPC_INPUT.thrust] = 1.0
        self.cu = cu
        self.cu_t = np.ascontiguousarray(cu.T)
        self.uu = np.concatenate([np.full(4, bound), [limits.max_thrust_n]])
        self.lu = np.concatenate([np.full(4, -bound), [limits.min_thrust_n]])
        self.uu_tiled = np.tile(self.uu, (n, 1))
        self.lu_tiled = np.tile(self.lu, (n, 1))

    @property
    def rows_x(self) -> int:
        """OSQP rows per stage for the states: upper and lower of each kept row, then the slacks' s >= 0."""
        return 2 * len(self.kept) + self.groups

    def stage_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """One stage's state rows over (xi_k (NX), s_k (groups)): [upper; lower; s >= 0]."""
        g = self.groups
        on_x = np.vstack([self.cxq, self.cxq, np.zeros((g, NX))])
        on_s = np.vstack([-self.slack_coef, self.slack_coef, np.eye(g)])
        return on_x, on_s

    def state_upper(self, xi0: np.ndarray, dist_n: np.ndarray) -> np.ndarray:
        """(N, 7) upper bounds (lower = -upper): the limits, relaxed where the measured state leaves no choice.
        The tilt rows: at least the measured tilt (the attitude returns at its own rate). The speed rows: at
        least the speed of a braking plan where even that exceeds the limit (``speed_envelope``). The usual case
        returns the precomputed tiled limits (do not modify)."""
        tilt = np.abs(self.cx[3:] @ xi0)
        speed = self.speed_envelope(xi0, dist_n)
        if speed is None and (tilt <= self.ux[3:]).all():
            return self.ux_tiled
        upper = self.ux_tiled.copy()
        np.maximum(upper[:, 3:], tilt, out=upper[:, 3:])
        if speed is not None:
            np.maximum(upper[:, :3], speed, out=upper[:, :3])
        return upper

    def speed_envelope(self, xi0: np.ndarray, dist_n: np.ndarray) -> np.ndarray | None:
        """(N, 3) speeds of a braking plan where they exceed the limit before the axis stops (0 elsewhere), or
        None when they never do (checked only from ENVELOPE_FROM of the limit on).

        The braking plan holds the commands' full face tilt against each horizontal velocity and the thrust
        range against the vertical: per axis the strongest braking of the input rows, so the speed rows stay at
        their limit wherever any plan can meet it, and are relaxed to exactly what the strongest braking reaches
        where none can (at the limit with the tilt still accelerating; above it), where the penalty would
        otherwise be active. Relaxed further, the bounds let each plan push on as the next tick's covered it:
        relaxed to the measured speed (as while the rows were hard), the solver's tolerance let the speed creep
        1 cm/s a tick; to a braking plan's speeds from 0.8 of the limit on, or to a weaker braking (1/sqrt(2) of
        the tilt on both axes), it overshot a 2 m/s box to 2.3-2.6 m/s (tests/companion/test_lmpc.py).
        """
        v0 = xi0[MPC_STATE.vel]
        vmax = self.ux[0]
        if np.abs(v0).max() <= ENVELOPE_FROM * vmax:
            return None
        sign = np.sign(v0)
        tilt = self._brake_tilt
        u = np.array([sign[1] * tilt, -sign[0] * tilt,
                      self._thrust_range[0] if sign[2] > 0 else self._thrust_range[1]])
        forcing = self._b @ u + self._bd @ (dist_n + self._gravity_n)
        v = self._a_pow_v @ xi0 + self._g_sum_v @ forcing  # (N, 3): xi_k = A^k xi0 + sum_{j<k} A^j f
        moving = np.logical_and.accumulate(np.sign(v) == sign, axis=0)  # until each axis stops
        over = moving & (np.abs(v) > vmax)
        return np.where(over, np.abs(v), 0.0) if over.any() else None

    def fill_bounds(
        self,
        xi0: np.ndarray,
        dist_n: np.ndarray,
        xi_ref: np.ndarray,
        u_ref: np.ndarray,
        state_lo: np.ndarray,
        state_hi: np.ndarray,
        input_lo: np.ndarray,
        input_hi: np.ndarray,
        scratch_x: np.ndarray,
        scratch_u: np.ndarray,
    ) -> None:
        """Bounds of the deviation rows in place: limits minus the reference's row values. ``state_lo/hi`` are
        the (N, rows_x) state blocks: the upper rows' bounds are (-inf, u], the lower rows' [l, inf), the
        slacks' [0, inf) (set once at set-up, not written here)."""
        nq = len(self.kept)
        ref_x = np.matmul(xi_ref[1:], self.cxq_t, out=scratch_x)
        upper = self.state_upper(xi0, dist_n)[:, :nq]  # ``kept`` is a prefix of the 7 rows
        np.subtract(upper, ref_x, out=state_hi[:, :nq])
        np.negative(upper, out=state_lo[:, nq : 2 * nq])
        state_lo[:, nq : 2 * nq] -= ref_x
        ref_u = np.matmul(u_ref, self.cu_t, out=scratch_u)
        np.subtract(self.uu_tiled, ref_u, out=input_hi)
        np.subtract(self.lu_tiled, ref_u, out=input_lo)

    def init_state_bounds(self, state_lo: np.ndarray, state_hi: np.ndarray) -> None:
        """The bounds ``fill_bounds`` never writes: the open sides of the split rows and s >= 0."""
        nq = len(self.kept)
        state_lo[:, :nq] = -OSQP_INFTY
        state_hi[:, nq : 2 * nq] = OSQP_INFTY
        state_lo[:, 2 * nq :] = 0.0
        state_hi[:, 2 * nq :] = OSQP_INFTY


class _QpBase:
    """Common data: prediction matrices, weights, constraint rows, the OSQP problem, its rho.

    Warm start: OSQP's own, the last solution. (The last solution shifted by one stage was tried: one
    iteration fewer along a Lissajous, but hundreds more when the limits saturate, its shifted multipliers
    being far off there; bench/bench_lmpc.py.)

    rho (``MpcConfig.lmpc_rho``, "duals" for this sparse form by default): OSQP's own adaptation off, and rho set
    before each chunk of RHO_CHUNK iterations from the multipliers of the tilt-command rows (the warm start's,
    then the iterate's): RHO_PLATEAU f^2, f the fraction of the stages whose command rides the tilt bound, at
    least y / (RHO_FAR_DUAL r_att) for the largest multiplier y, between qp.rho and RHO_MAX; changed (one
    refactorisation, ~0.15 ms) when that moves it by RHO_STEP or more. An unsaturated QP converges fastest at
    rho ~0.2 (qp.rho), one whose plan rides the tilt bound over the whole horizon at ~10, and OSQP's
    adaptation, which estimates rho from the residuals' ratio, settled at 1-3 there: past the tilt bound the
    forced-LMPC circles needed a median 110-410 and a p99 of 1000 iterations (the cap) with it, 65-115 and
    170-390 like this; the Lissajous (2) 15 / 55, like this 15 / 60; the 1 m way-point steps 20 / 372, like
    this 20 / 110; bench_lmpc's 4 m step 5 / 120, like this 5 / 165 (bench/bench_lmpc_beyond.py,
    bench/bench_lmpc.py). A plan pinned by its far reference (the multiplier's branch: a cold start at 12 m/s)
    wants more. Multipliers over r_att are per unit of the tilt weight, so the rule does not depend on the
    weights' overall scale.
    """

    rho_auto_duals = True  # ``lmpc_rho == "auto"``: this form's rho from the duals (else OSQP's adaptive rho)

    def __init__(self, lin: HoverLinearModel, cfg: MpcConfig, cons: _Constraints, p_term: np.ndarray) -> None:
        self.n = cfg.horizon_steps
        self.a, self.b = lin.a, lin.b
        self.q = np.diag(cfg.weights.q_diag)
        self.r = np.diag(cfg.weights.r_diag)
        self.p_term = p_term
        self.cons = cons
        self.settings = cfg.osqp_kwargs()
        self._rho_from_duals = cfg.lmpc_rho == "duals" or (cfg.lmpc_rho == "auto" and self.rho_auto_duals)
        if self._rho_from_duals:
            self.settings["adaptive_rho"] = False
        # soft state rows: the QP is always feasible and bounded, so no infeasibility certificate can be right (a
        # violated soft row, seen through its 1 / soft_l1 slack coefficient, once passed OSQP's 1e-4 test)
        self.settings["eps_prim_inf"] = self.settings["eps_dual_inf"] = _NO_CERTIFICATE
        self._rho0 = self._rho = float(cfg.qp.rho)
        self._rho_max = max(RHO_MAX, self._rho0)
        self._inv_r_att = 1.0 / float(max(cfg.weights.r_att))
        self._y_tilt = 0.0  # the last solution's largest tilt-command multiplier
        self._riding = 0.0  # and the fraction of its stages whose command rides the tilt bound
        self._active_dual = ACTIVE_DUAL * float(max(cfg.weights.r_att))
        self.max_iter = int(self.settings["max_iter"])  # the cap over a solve's chunks
        self.time_limit_s = float(self.settings.get("time_limit", 0.0))  # 0: none
        self._chunk = self.max_iter
        self._time_set = self.time_limit_s
        self.solver = QpSolver()
        self.prob = self.solver.prob  # PlanReplay.update_qp_settings changes settings in place through it
        self.r_affine = np.zeros((self.n, NX))  # eq. 8's affine terms, written by the caller before ``solve``
        self.slack = np.zeros((self.n, cons.groups))  # the last solution's s (penalty units), per stage and group
        self.m_u0 = 0  # first input row (set by the forms)

    def solve(
        self, dxi0: np.ndarray, xi_ref: np.ndarray, u_ref: np.ndarray, xi0: np.ndarray, dist_n: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        """-> (du (N, 3), dxi (N + 1, 8), status, iterations), with eq. 8's r_k in ``self.r_affine`` (N, 8);
        ``dist_n`` the disturbance force of stage 0 (for the speed envelope)."""
        raise NotImplementedError

    def _solve(self) -> tuple[np.ndarray, np.ndarray, str, int]:
        """OSQP from the warm start; with ``lmpc_rho == "duals"`` in chunks of RHO_CHUNK iterations, rho
        re-tuned before each from the iterate's multipliers, so that a cold start or a tick that enters
        saturation does not run its whole cap at the unsaturated rho (within ``max_iter`` and the time limit)."""
        if not self._rho_from_duals:
            z, y, status, iters = self.solver.solve()
            self._note_duals(y)
            return z, y, status, iters
        total, t0 = 0, time.perf_counter()
        spared = self.solver.time_limit_pending  # the first solve runs without it (QpSolver.setup)
        while True:
            self._tune_rho()
            chunk = min(RHO_CHUNK, self.max_iter - total)
            if chunk != self._chunk:
                self.solver.update_settings(max_iter=chunk)
                self._chunk = chunk
            if self.time_limit_s:  # real time: what is left of it for this chunk
                left = self.time_limit_s - (time.perf_counter() - t0) if total else self.time_limit_s
                if spared:
                    left = _OSQP_NO_TIME_LIMIT
                elif left <= 0.0:
                    return z, y, "time_limit", total
                if left != self._time_set and not (spared and not total):
                    self.solver.update_settings(time_limit=left)
                    self._time_set = left
            z, y, status, iters = self.solver.solve()
            total += iters
            self._note_duals(y)
            if status not in _CHUNK_GOES_ON or total >= self.max_iter:
                return z, y, status, total

    def _tune_rho(self) -> None:
        """Before a solve: rho from the multipliers of the last solution (the warm start), see the class."""
        if not self._rho_from_duals:
            return
        x = self._y_tilt * self._inv_r_att  # the largest multiplier, per unit of R's tilt weight
        target = min(max(RHO_PLATEAU * self._riding**2, x / RHO_FAR_DUAL, self._rho0), self._rho_max)
        if max(target / self._rho, self._rho / target) >= RHO_STEP:
            self.solver.update_rho(target)
            self._rho = target

    def _note_duals(self, y: np.ndarray) -> None:
        nru = self.cons.cu.shape[0]
        tilt = np.abs(y[self.m_u0 : self.m_u0 + self.n * nru].reshape(self.n, nru)[:, :4]).max(axis=1)
        self._y_tilt = float(tilt.max())
        self._riding = float(np.count_nonzero(tilt > self._active_dual)) / self.n

    def use_backend(self, name: str, **settings: object) -> None:
        """Solve with another ``qp_backends`` solver from now on (one solve per tick: the rho from the duals is
        OSQP's). Set up on the set-up QP; the next tick pushes its bounds (and q) as every tick does."""
        p, q, a_mat = self._setup_qp
        if name == "osqp+hpipm":  # OSQP (its adaptive rho, no chunks) while it converges quickly, HPIPM else
            osqp_settings = {**self.settings, "adaptive_rho": True}
            # the limits' rows keep HPIPM while they hold; the slacks' s >= 0 rows sit at 0 whenever none is violated
            nrx, g, n_kept = self.cons.rows_x, self.cons.groups, len(self.cons.kept)
            slack_rows = (self.m_eq + nrx * np.arange(self.n)[:, None] + 2 * n_kept + np.arange(g)).ravel()
            limits = np.setdiff1d(np.arange(self.m_eq, a_mat.shape[0]), slack_rows)
            switching = SwitchingSolver(QpSolver(), make_backend("hpipm", stages=self.ocp_stages(), **settings),
                                        handover_iterations=LMPC_HANDOVER_ITERATIONS, watched_rows=limits)
            switching.setup(p, q, a_mat, -np.ones(a_mat.shape[0]), np.ones(a_mat.shape[0]), osqp_settings)
            self.solver = self.prob = switching
            self._rho_from_duals = False
            return
        if name == "osqp":  # as configured, ``settings`` on top, without the chunks
            settings = {**self.settings, **settings}
            settings.pop("time_limit", None)
        elif name == "hpipm":
            stages = getattr(self, "ocp_stages", None)
            if stages is None:
                raise ValueError("QP backend 'hpipm': the condensed LMPC has no stages (use the sparse form)")
            settings = {"stages": stages(), **settings}
        solver = BackendSolver(make_backend(name, **settings))
        solver.setup(p, q, a_mat, -np.ones(a_mat.shape[0]), np.ones(a_mat.shape[0]))
        self.solver = solver
        self.prob = solver.prob
        self._rho_from_duals = False

    def reset(self) -> None:
        self.solver.reset()  # zero warm start and the set-up rho (qp.rho), whichever rule moved it
        self._y_tilt = self._riding = 0.0
        self._rho = self._rho0


class _SparseQp(_QpBase):
    def __init__(self, lin: HoverLinearModel, cfg: MpcConfig, cons: _Constraints, p_term: np.ndarray) -> None:
        super().__init__(lin, cfg, cons, p_term)
        n, g = self.n, cons.groups
        nxs = NX * (n + 1)
        self.nxs = nxs
        self.nus = nxs + NU * n  # first slack variable
        p = sp.block_diag(
            [sp.kron(sp.eye(n), self.q), self.p_term, sp.kron(sp.eye(n), self.r), cons.slack_quad * sp.eye(n * g)],
            format="csc",
        )
        q = np.concatenate([np.zeros(self.nus), np.ones(n * g)])  # the slacks' L1 term
        # dynamics: -A dxi_k + dxi_{k+1} - B du_k = r_k ; dxi_0 = measured
        ax = sp.kron(sp.eye(n + 1), -sp.eye(NX)) + sp.kron(sp.eye(n + 1, k=-1), self.a)
        bu = sp.kron(sp.vstack([sp.csc_matrix((1, n)), sp.eye(n)]), self.b)
        # rows: dxi_0 ... ; sign so that row k+1 = dxi_{k+1} - A dxi_k - B du_k
        a_eq = sp.hstack([-ax, -bu, sp.csc_matrix((nxs, n * g))])
        on_x, on_s = cons.stage_rows()
        nrx, nru = cons.rows_x, cons.cu.shape[0]
        cx_blk = sp.hstack(
            [sp.csc_matrix((n * nrx, NX)), sp.kron(sp.eye(n), on_x), sp.csc_matrix((n * nrx, NU * n)),
             sp.kron(sp.eye(n), on_s)]
        )
        cu_blk = sp.hstack(
            [sp.csc_matrix((n * nru, nxs)), sp.kron(sp.eye(n), cons.cu), sp.csc_matrix((n * nru, n * g))]
        )
        a_mat = sp.vstack([a_eq, cx_blk, cu_blk], format="csc")
        self.m_eq = nxs
        self.m_x = n * nrx
        self.m_u0 = self.m_eq + self.m_x
        m = a_mat.shape[0]
        self._setup_qp = (p, q, a_mat)
        self.solver.setup(p, q, a_mat, -np.ones(m), np.ones(m), self.settings)
        # bounds, updated in place through views of the row blocks
        self._l = np.zeros(m)
        self._u = np.zeros(m)
        lo, hi, m_eq, m_x = self._l, self._u, self.m_eq, self.m_x
        self._lo_eq, self._hi_eq = lo[:m_eq], hi[:m_eq]
        self.r_affine = lo[NX:m_eq].reshape(n, NX)  # the dynamics rows' bounds are r itself: written there directly
        self._lo_x, self._hi_x = lo[m_eq : m_eq + m_x].reshape(n, nrx), hi[m_eq : m_eq + m_x].reshape(n, nrx)
        self._lo_u, self._hi_u = lo[m_eq + m_x :].reshape(n, nru), hi[m_eq + m_x :].reshape(n, nru)
        cons.init_state_bounds(self._lo_x, self._hi_x)
        nq = len(cons.kept)
        self._scratch_x, self._scratch_u = np.empty((n, nq)), np.empty((n, nru))

    def solve(
        self, dxi0: np.ndarray, xi_ref: np.ndarray, u_ref: np.ndarray, xi0: np.ndarray, dist_n: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        self._l[:NX] = dxi0
        self._hi_eq[:] = self._lo_eq
        self.cons.fill_bounds(
            xi0, dist_n, xi_ref, u_ref, self._lo_x, self._hi_x, self._lo_u, self._hi_u, self._scratch_x, self._scratch_u
        )
        self.solver.update_vectors(lo=self._l, hi=self._u)
        z, _, status, iters = self._solve()
        dxi = z[: self.nxs].reshape(self.n + 1, NX)
        du = z[self.nxs : self.nus].reshape(self.n, NU)
        self.slack = z[self.nus :].reshape(self.n, self.cons.groups)
        return du, dxi, status, iters


    def ocp_stages(self) -> OcpStages:
        """This QP as a stage-wise OCP (HPIPM's layout): stage k's inputs are du_k and the slacks of x_k's state
        rows (x_0 has none, x_N's are the last stage's only inputs); con_0 the first state's rows and u_0's,
        con_k x_k's state rows and u_k's, gap_k the dynamics rows that define x_{k+1}."""
        n, g, nxs, nus = self.n, self.cons.groups, self.nxs, self.nus
        nrx, nru = self.cons.rows_x, self.cons.cu.shape[0]
        var: list[np.ndarray] = []
        rows: list[np.ndarray] = []
        nu, ng = [], []
        for k in range(n + 1):
            du = np.arange(nxs + NU * k, nxs + NU * (k + 1)) if k < n else np.zeros(0, int)
            slack = np.arange(nus + g * (k - 1), nus + g * k) if k >= 1 else np.zeros(0, int)
            var += [np.arange(NX * k, NX * (k + 1)), du, slack]
            nu.append(du.size + slack.size)
            if k < n:
                rows.append(NX * (k + 1) + np.arange(NX))
            con = [np.arange(NX)] if k == 0 else [self.m_eq + nrx * (k - 1) + np.arange(nrx)]
            if k < n:
                con.append(self.m_u0 + nru * k + np.arange(nru))
            rows.append(np.concatenate(con))
            ng.append(rows[-1].size)
        return OcpStages(np.concatenate(var), np.concatenate(rows), (NX,) * (n + 1), tuple(nu), tuple(ng))


class _CondensedQp(_QpBase):
    # its QP is scaled otherwise: OSQP at a fixed rho 0.2 needed a median 395 iterations along the Lissajous (2)
    # (10 with its adaptive rho), and from the duals 1000 on the forced 4.4 m/s^2 circle (205 with it)
    rho_auto_duals = False

    def __init__(self, lin: HoverLinearModel, cfg: MpcConfig, cons: _Constraints, p_term: np.ndarray) -> None:
        super().__init__(lin, cfg, cons, p_term)
        n, g = self.n, cons.groups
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
        on_x, on_s = cons.stage_rows()
        cx_n = sp.kron(sp.eye(n), cons.cxq, format="csr")
        self.cx_n = cx_n  # the kept state rows of every stage, for the free response's share
        a_state = (sp.kron(sp.eye(n), on_x, format="csr") @ gamma_s).toarray()
        a_state[np.abs(a_state) < 1e-14] = 0.0
        a_mat = sp.vstack(
            [sp.hstack([sp.csc_matrix(a_state), sp.kron(sp.eye(n), on_s)]),
             sp.hstack([sp.kron(sp.eye(n), cons.cu), sp.csc_matrix((n * cons.cu.shape[0], n * g))])],
            format="csc",
        )
        nrx, nru = cons.rows_x, cons.cu.shape[0]
        self.m_x = a_state.shape[0]
        self.m_u0 = self.m_x
        m = a_mat.shape[0]
        p_upper = sp.triu(sp.block_diag([sp.csc_matrix(hess), cons.slack_quad * sp.eye(n * g)]), format="csc")
        self._q = np.concatenate([np.zeros(NU * n), np.ones(n * g)])  # the slacks' L1 term, then Gamma' Qbar w
        self._setup_qp = (p_upper, self._q.copy(), a_mat)
        self.solver.setup(p_upper, self._q, a_mat, -np.ones(m), np.ones(m), self.settings)
        self._l = np.zeros(m)
        self._u = np.zeros(m)
        lo, hi, m_x = self._l, self._u, self.m_x
        self._lo_x, self._hi_x = lo[:m_x].reshape(n, nrx), hi[:m_x].reshape(n, nrx)
        self._lo_u, self._hi_u = lo[m_x:].reshape(n, nru), hi[m_x:].reshape(n, nru)
        cons.init_state_bounds(self._lo_x, self._hi_x)
        nq = len(cons.kept)
        self._scratch_x, self._scratch_u = np.empty((n, nq)), np.empty((n, nru))

    def solve(
        self, dxi0: np.ndarray, xi_ref: np.ndarray, u_ref: np.ndarray, xi0: np.ndarray, dist_n: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str, int]:
        n, nq = self.n, len(self.cons.kept)
        w = self.phi @ dxi0 + self.lam @ self.r_affine.ravel()  # free response of the deviations
        self._q[: NU * n] = self.g_q @ w
        self.cons.fill_bounds(
            xi0, dist_n, xi_ref, u_ref, self._lo_x, self._hi_x, self._lo_u, self._hi_u, self._scratch_x, self._scratch_u
        )
        cw = (self.cx_n @ w).reshape(n, nq)  # the free response's share of the state rows (finite sides only)
        self._hi_x[:, :nq] -= cw
        self._lo_x[:, nq : 2 * nq] -= cw
        self.solver.update_vectors(q=self._q, lo=self._l, hi=self._u)
        z, _, status, iters = self._solve()
        du_flat = z[: NU * n]
        self.slack = z[NU * n :].reshape(n, self.cons.groups)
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
        self._cons = _Constraints(self.limits, n, self.lin, self.cfg.soft_l1, self.cfg.soft_l2)
        qp_cls = _SparseQp if formulation == "sparse" else _CondensedQp
        self._qp = qp_cls(self.lin, self.cfg, self._cons, self.p_term)
        # auto: OSQP while it converges quickly (nominal: as before), HPIPM once the tilt bound holds the plan,
        # where OSQP needed 130-250 iterations a tick (p99 8.7 ms against 3.0; docs/qp_backends.md)
        self.qp_solver = resolve_qp_solver(self.cfg.qp_solver, "osqp+hpipm" if formulation == "sparse" else "osqp")
        if self.qp_solver != "osqp":
            if formulation != "sparse":
                raise ValueError(f"qp_solver {self.qp_solver!r}: needs the sparse LMPC (its stages)")
            self._qp.use_backend(self.qp_solver, **hpipm_settings(self.cfg.qp.eps_abs))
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
        att, att_cmd = MPC_STATE.att, MPC_INPUT.att_cmd
        self._a_att = np.diag(lin.a[att, att]).copy()  # attitude_command_for's first-order step
        self._inv_b_att = 1.0 / np.diag(lin.b[att, att_cmd])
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
        m = MODEL_STATE
        x0 = check_vector("x0", x0, m.size)
        dist = check_vector("dist_enu_n", dist_enu_n, 3)
        check_reference(ref, self.horizon_steps, self.dt_s, self._grid_s)
        t_start = time.perf_counter()
        xi0 = self._xi0
        xi0[MPC_STATE.pos_vel] = x0[m.pos_vel]
        xi0[MPC_STATE.roll], xi0[MPC_STATE.pitch] = hf_from_world(x0[m.roll], x0[m.pitch], x0[m.yaw])
        self._reference_into(ref, dist, float(x0[m.yaw]))
        xi_ref, u_ref = self._xi_ref, self._u_ref
        self._affine_into(self._qp.r_affine)
        du, dxi, status, iters = self._qp.solve(
            np.subtract(xi0, xi_ref[0], out=self._dxi0), xi_ref, u_ref, xi0, self._d_eff[0]
        )
        solve_time = time.perf_counter() - t_start
        info: dict[str, float | int | str | bool] = {"qp_solver": getattr(self._qp.solver, "last_used",
                                                                           self.qp_solver)}
        if status in _CAPPED_STATUSES and self._capped_ok(iters):
            info["osqp_status"] = status
            status = "solved_capped"

        violation = self.state_violation()
        if violation > 0.0:
            info["state_violation"] = violation

        u_plan = du + u_ref
        if status in self.cfg.accepted_statuses:
            self._plan = u_plan
            self._plan_tick = self._tick
        yaw_ref = None if ref.yaw_rad is None else float(ref.yaw_rad[0])
        yaw_cmd = self._yaw.update(float(x0[m.yaw]), yaw_ref)
        att_cmd, thrust_n, thrust_norm = command_from_plan_input(self.model, self.limits, u_plan[0], x0[m.att], yaw_cmd)
        return ControlOutput(
            att_cmd_rad=att_cmd,
            thrust_n=thrust_n,
            thrust_norm=thrust_norm,
            predicted_pos_enu_m=dxi[:, MPC_STATE.pos] + xi_ref[:, MPC_STATE.pos],
            predicted_inputs=u_plan,
            status=status,
            solver_iterations=iters,
            solve_time_s=solve_time,
            controller=self.name,
            info=info,
        )

    def state_violation(self) -> float:
        """The last plan's largest violation of a soft state limit (speed box, tilt octagon), as a fraction of
        the limit; 0 when the limits could be met (the exact penalty then leaves every slack at 0)."""
        cons = self._cons
        worst = float((self._qp.slack / (cons.soft_l1 * cons.group_limit)).max())
        return worst if worst > _SLACK_TOL else 0.0

    def use_qp_backend(self, name: str, **settings: object) -> None:
        """This LMPC's QP on another solver (``qp_backends``: "piqp", "daqp" on the condensed form, ...); OSQP,
        as configured, stays the default. For the benchmark and the backends' comparison."""
        self._qp.use_backend(name, **settings)

    def update_qp_settings(self, **osqp_settings: float | int | bool) -> None:
        """Change OSQP settings in place (e.g. ``max_iter``, ``time_limit``) without rebuilding the QP; the
        chunked solve (``_QpBase._solve``) keeps the cap and the time limit over its chunks."""
        qp = self._qp
        if "max_iter" in osqp_settings:
            qp.max_iter = int(osqp_settings["max_iter"])
            qp._chunk = qp.max_iter
        if "time_limit" in osqp_settings:
            qp.time_limit_s = qp._time_set = float(osqp_settings["time_limit"])
        qp.solver.update_settings(**osqp_settings)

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
        xi_ref[:, MPC_STATE.pos] = ref.pos_enu_m[: n + 1]
        if self.cfg.reference_mode == "full":
            vel = ref.vel_enu_mps[: n + 1]
            acc = ref.acc_enu_mps2[: n + 1]
        else:
            vel = acc = self._hover_va
        xi_ref[:, MPC_STATE.vel] = vel
        if self.cfg.trim_correction:
            trim = self._trim
            trim.solve(vel, acc, dist_enu_n, yaw_rad)
            att_hf, thrust_z = trim.att_hf, trim.fz
            np.add(trim.residual, dist_enu_n, out=self._d_eff)
        else:
            att_hf, thrust_z = self.lin.trim(vel, acc, dist_enu_n)
            self._d_eff[:] = dist_enu_n
        att = MPC_STATE.att
        xi_ref[:, att] = att_hf
        # HoverLinearModel.attitude_command_for, in place: (next - a now) / b
        u_att = np.multiply(xi_ref[:-1, att], self._a_att, out=u_ref[:, MPC_INPUT.att_cmd])
        np.subtract(xi_ref[1:, att], u_att, out=u_att)
        u_att *= self._inv_b_att
        u_ref[:, MPC_INPUT.thrust] = thrust_z[:-1]

    def _affine_into(self, out: np.ndarray) -> np.ndarray:
        """Eq. 8 into ``out`` (N, 8): r_k = A xi_ref_k + B u_ref_k + Bd d_k - xi_ref_{k+1} (gravity in the Bd term)."""
        n = self.horizon_steps
        r = np.matmul(self._stack[:n], self._abd_t, out=out)
        r += self._gravity_r
        r -= self._xi_ref[1:]
        return r


register(ControllerKind(
    name="lmpc", factory=LinearMpc, config=lmpc_config, recipe=True,
    summary="the paper's linear MPC: hover linearisation, one sparse/condensed QP per tick on OSQP",
))
