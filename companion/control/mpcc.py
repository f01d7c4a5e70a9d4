"""Model predictive contouring control (seed 000): a path in arc length, a progress state, one sparse QP a tick.

The prediction is the NMPC's (eq. 1 by RK4 at the held yaw, the EKF's disturbance held: ``nmpc_model``) with
the progress s added as a state and its speed v_s as a virtual input, s_{k+1} = s_k + dt v_s,k. State
x = [p(3), v(3), roll, pitch, s], input u = [roll_cmd, pitch_cmd, thrust_n, v_s] (world Euler angles at the
horizon's yaw, thrust along body z). The cost per stage k = 1..N, linearised about the guess's s_k (the last
solution shifted a step):

    q_lag e_l^2 + q_contour |e_c|^2 (q_contour_terminal at k = N) + q_vel |v|^2
      + r_input |u - u_hover|^2 + |u_k - u_{k-1}|^2_R - progress_reward v_s,k

with e = p - p(s) split along the tangent t(s) (lag) and across it (contour), and p(s) ~ p(s_k) + t(s_k)(s - s_k),
so each stage's cost is a quadratic in (p, s): W = q_c I + (q_l - q_c) t t' on e = p - t s - (p(s_k) - t s_k).
The dynamics are linearised about the same guess (the NMPC's Jacobians, one native call for the horizon), the
limits are the NMPC's on the inputs (the command disc as its 16-gon, the thrust range) and a speed box on the
states, with 0 <= v_s <= max_progress_mps and s <= the path's end. OSQP solves the QP warm-started from the
shifted primal and dual solution: one SQP step a tick (real-time iteration), several after a reset.

The progress of the measured state is the path point nearest the vehicle, searched near where the last plan said
it would be (so a figure-eight's crossing never jumps a lobe); the plan's own s carries it on over the horizon.
When it reaches the path's end (every lap of a closed path) and the vehicle has slowed, ``state.done`` ends
the track. ``predicted_inputs`` are the usual heading-free plan, so the fallback chain replays it as any other.
"""

from __future__ import annotations

import dataclasses
import math
import time

import casadi as ca
import numpy as np

from companion.control.commands import heading_free_plan, world_output
from companion.control.config import base_config
from companion.control.contouring import ContouringState, MpccConfig
from companion.control.mpc_common import OSQP_INFTY, QpSolver, check_reference, check_vector, shift_stages
from companion.control.nmpc import reheading
from companion.control.nmpc_model import NMPC_CFLAGS, NU, NX, PredictionModel
from companion.control.nmpc_qp import DISC_INSCRIBED, DISC_NORMALS, SparsePattern, ruiz_equilibration
from companion.control.registry import ControllerKind, register
from companion.control.types import ControlOutput, MpcConfig, ReferenceWindow
from companion.control.yaw import YawCommander
from companion.mission.paths import ArcLengthPath
from companion.mission.schema import Mission
from companion.model import symbolic
from companion.model.state_layout import MODEL_STATE, MPC_INPUT, MPC_STATE
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel
from flightcore import codegen

NXC, NUC = NX + 1, NU + 1  # the NMPC's state and input, plus the progress s and its speed v_s
S, VS = NX, NU  # where s sits in the state, v_s in the input
N_INPUT_ROWS = len(DISC_NORMALS) + 2  # the command 16-gon, the thrust range, the progress speed
N_STATE_ROWS = 3 + 1  # the speed box, the path's end
PROJECTION_WINDOW_M = 0.5  # the measured progress is searched this far either side of the predicted one
# the first progress is searched this close to the path's start: a figure-eight starting at its crossing passes the
# start point twice, and the nearest point there may be either (the other one is half a lap on)
START_WINDOW_M = 1.0
RESUME_WINDOW_M = 3.0  # ... and this far either side of the last one after a reset (a fault's hold, a resume)
DONE_DISTANCE_M = 0.02  # this close to the end (and slow) the path is flown
ARRIVED_M, DONE_RATE_MPS = 0.5, 0.05  # ... or this close, slow, with the plan at the end and its progress stopped
# The upper triangle of a stage's (p_x, p_y, p_z, s) cost block, row-major: where W's six entries, -q_l t and q_l sit
_PS_PAIRS = np.triu_indices(4)
_W_SLOTS = np.array([0, 1, 2, 4, 5, 7])
_W_I, _W_J = _PS_PAIRS[0][_W_SLOTS], _PS_PAIRS[1][_W_SLOTS]
_W_DIAG = (_W_I == _W_J).astype(float)
_T_SLOTS = np.array([3, 6, 8])
_V_PAIRS = np.triu_indices(3)  # a stage's velocity block, upper triangle, row-major
_V_DIAG_SLOTS = np.array([0, 3, 5])


def _add(pat: SparsePattern, rows: np.ndarray | int, cols: np.ndarray | int, vals: np.ndarray | float = 0.0) -> slice:
    """``pat.add`` with rows, columns and values broadcast together (stage-major: stage k's entries in row k)."""
    r, c, v = np.broadcast_arrays(np.asarray(rows), np.asarray(cols), np.asarray(vals, dtype=float))
    return pat.add(r.ravel(), c.ravel(), v.ravel())


def mpcc_config(mission: Mission, *, lockstep: bool = False, capped: bool = True) -> MpccConfig:
    """The MPCC's flight configuration: the shared one (rate, horizon, budget) with the mission's ``mpcc`` block."""
    del capped  # the MPCC's QP has no separate real-time cap: the budget's time limit stops it
    given = {k: v for k, v in mission.controller.mpcc.model_dump().items() if v is not None}
    fields = {f.name for f in dataclasses.fields(MpccConfig)}
    extra = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items() if k in fields}
    cfg = base_config(mission, "mpcc", lockstep=lockstep)
    return as_mpcc_config(cfg, **extra)


def as_mpcc_config(cfg: MpcConfig, **changes: object) -> MpccConfig:
    """``cfg`` as an MpccConfig (its own fields kept, the contouring ones at their defaults unless changed)."""
    base = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(MpcConfig)}
    if isinstance(cfg, MpccConfig):
        base |= {f.name: getattr(cfg, f.name) for f in dataclasses.fields(MpccConfig)}
    return MpccConfig(**(base | changes))


class ContouringMpc:
    """MPCC on eq. 1 (Controller and ContouringController protocols). ``x0`` ENU [p, v, roll, pitch, yaw]."""

    name = "mpcc"

    def __init__(self, model: VehicleModel, cfg: MpcConfig | None = None, *, cold_iterations: int = 5,
                 compiled: bool = True) -> None:
        if int(cold_iterations) != cold_iterations or cold_iterations < 1:
            raise ValueError(f"cold_iterations: must be an integer >= 1, got {cold_iterations!r}")
        self.model = model
        self.cfg = as_mpcc_config(cfg if cfg is not None else MpcConfig(rate_hz=20.0, horizon_steps=50))
        self.cold_iterations = int(cold_iterations)
        self.dt_s = self.cfg.dt_s
        self.horizon_steps = n = self.cfg.horizon_steps
        self.limits = self.cfg.planning_limits(model)  # inside the vehicle's: the plan rides them
        self.prediction = PredictionModel(model, self.dt_s, n, 1, compiled)
        self._linearise, (a_r, a_c), (b_r, b_c) = self._linearisation(compiled)
        self._a_pattern, self._b_pattern = (a_r, a_c), (b_r, b_c)
        self._yaw = YawCommander(self.cfg.yaw_rate_max_radps, self.dt_s)
        self._grid_s = self.dt_s * np.arange(n + 1)
        self.nxs = NXC * (n + 1)
        self.nz = self.nxs + NUC * n
        self.m_eq = NXC * (n + 1)
        self.m_u = N_INPUT_ROWS * n
        self.m = self.m_eq + self.m_u + N_STATE_ROWS * n
        self._build_constraints()
        self._build_cost()
        self._path: ArcLengthPath | None = None
        self._end_m = 0.0
        self._state: ContouringState | None = None
        self._u_prev: np.ndarray | None = None
        self._s_last: float | None = None  # the last measured progress (kept over a reset, not over follow)
        self._qp = QpSolver()
        self.prob = self._qp.prob
        self._setup_qp()
        self.reset()

    # --- the QP's structure, fixed at set-up ----------------------------------------------------------
    def _x(self, k: np.ndarray | int, i: np.ndarray | int) -> np.ndarray:
        return np.asarray(k) * NXC + np.asarray(i)

    def _u(self, k: np.ndarray | int, i: np.ndarray | int) -> np.ndarray:
        return self.nxs + np.asarray(k) * NUC + np.asarray(i)

    def _linearisation(self, compiled: bool) -> tuple[symbolic.NumericFunction, tuple, tuple]:
        """Eq. 12 linearised over the horizon in one native call: per stage the Jacobians' structural non-zeros
        and the affine part f(x_k, u_k) - A_k x_k - B_k u_k of the dynamics rows (the QP's variables are absolute,
        so the rows need it; computed with the Jacobians, it costs nothing more). -> (function, A's and B's
        patterns as (rows, columns))."""
        xi, u = ca.SX.sym("xi", NX), ca.SX.sym("u", NU)
        d, yaw = ca.SX.sym("d", 3), ca.SX.sym("yaw")
        f = self.prediction.stage_symbolic(xi, u, d, yaw)
        jac_a, jac_b = ca.jacobian(f, xi), ca.jacobian(f, u)
        nz = ca.vertcat(*jac_a.nonzeros(), *jac_b.nonzeros())
        affine = f - ca.mtimes(jac_a, xi) - ca.mtimes(jac_b, u)
        check = ca.sum1(ca.vertcat(nz, affine))  # NaN / inf if any is
        stage = ca.Function("mpcc_lin1", [xi, u, d, yaw], [nz, affine, check])
        n = self.horizon_steps
        horizon = stage.map(f"mpcc_lin_n{n}", "serial", n, [2, 3], [])
        native = codegen.compile_functions([horizon], f"mpcc_{n}", NMPC_CFLAGS) if compiled else None
        if native is not None:
            horizon = native[horizon.name()]
        patterns = tuple(tuple(np.array(v, dtype=int) for v in m.sparsity().get_triplet()) for m in (jac_a, jac_b))
        return symbolic.NumericFunction(horizon), patterns[0], patterns[1]

    def _build_constraints(self) -> None:
        """A: the first state, the linearised dynamics and progress, the input and state rows (their values
        fixed but for the Jacobians: ``_sl_a``/``_sl_b``)."""
        n, dt = self.horizon_steps, self.dt_s
        pat = SparsePattern((self.m, self.nz))
        k = np.arange(n)[:, None]
        _add(pat, np.arange(NXC), self._x(0, np.arange(NXC)), 1.0)  # x_0 = the measured state
        row = NXC + NXC * k  # the dynamics rows of stage k -> k + 1
        _add(pat, row + np.arange(NX), self._x(k + 1, np.arange(NX)), 1.0)
        (a_r, a_c), (b_r, b_c) = self._a_pattern, self._b_pattern
        self._sl_a = _add(pat, row + a_r, self._x(k, a_c))
        self._sl_b = _add(pat, row + b_r, self._u(k, b_c))
        _add(pat, row + S, self._x(k + 1, S), 1.0)  # s_{k+1} - s_k - dt v_s,k = 0
        _add(pat, row + S, self._x(k, S), -1.0)
        _add(pat, row + S, self._u(k, VS), -dt)
        row = self.m_eq + N_INPUT_ROWS * k
        nd = len(DISC_NORMALS)
        disc_rows = row + np.arange(nd)
        _add(pat, disc_rows, self._u(k, 0), DISC_NORMALS[:, 0])
        _add(pat, disc_rows, self._u(k, 1), DISC_NORMALS[:, 1])
        _add(pat, row + nd, self._u(k, MPC_INPUT.thrust), 1.0)
        _add(pat, row + nd + 1, self._u(k, VS), 1.0)
        row = self.m_eq + self.m_u + N_STATE_ROWS * k  # states 1..N
        _add(pat, row + np.arange(3), self._x(k + 1, np.arange(MPC_STATE.vel.start, MPC_STATE.vel.stop)), 1.0)
        _add(pat, row + 3, self._x(k + 1, S), 1.0)
        self.a_mat, perm = pat.build()
        self._a_idx = perm[np.r_[self._sl_a, self._sl_b]].astype(np.int64)  # the Jacobians' places in A's data
        self._n_a = len(a_r)
        self.lo, self.hi = np.zeros(self.m), np.zeros(self.m)
        lim, half = self.limits, self.limits.max_tilt_rad * DISC_INSCRIBED
        u_rows = self.lo[self.m_eq : self.m_eq + self.m_u].reshape(n, N_INPUT_ROWS)
        u_rows[:, :nd], u_rows[:, nd], u_rows[:, nd + 1] = -half, lim.min_thrust_n, 0.0
        u_rows = self.hi[self.m_eq : self.m_eq + self.m_u].reshape(n, N_INPUT_ROWS)
        u_rows[:, :nd], u_rows[:, nd], u_rows[:, nd + 1] = half, lim.max_thrust_n, self.cfg.max_progress_mps
        x_lo = self.lo[self.m_eq + self.m_u :].reshape(n, N_STATE_ROWS)
        x_hi = self.hi[self.m_eq + self.m_u :].reshape(n, N_STATE_ROWS)
        x_lo[:, :3], x_hi[:, :3], x_lo[:, 3], x_hi[:, 3] = -lim.max_speed_mps, lim.max_speed_mps, -OSQP_INFTY, 0.0
        self._x_hi, self._x_lo = x_hi, x_lo
        self._eq_lo, self._eq_hi = self.lo[: self.m_eq], self.hi[: self.m_eq]
        self._y_blocks = ((n + 1, NXC), (n, N_INPUT_ROWS), (n, N_STATE_ROWS))

    def _build_cost(self) -> None:
        """P's pattern (upper triangle): per state stage the (p, s) block (values per solve) and the speed; per
        input stage its diagonal and the rate coupling to the next (fixed values)."""
        cfg, n = self.cfg, self.horizon_steps
        pat = SparsePattern((self.nz, self.nz))
        ps = np.array([0, 1, 2, S])
        k = np.arange(1, n + 1)[:, None]
        self._sl_ps = _add(pat, self._x(k, ps[_PS_PAIRS[0]]), self._x(k, ps[_PS_PAIRS[1]]))  # (N, 10), per solve
        vel = np.arange(MPC_STATE.vel.start, MPC_STATE.vel.stop)
        k0 = np.arange(n + 1)[:, None]
        self._sl_vel = _add(pat, self._x(k0, vel[_V_PAIRS[0]]), self._x(k0, vel[_V_PAIRS[1]]))  # (N + 1, 6)
        ku = np.arange(n)[:, None]
        self._sl_match = _add(pat, self._x(ku, vel), self._u(ku, VS))  # (N, 3): v_s against t . v
        rate = np.array([*cfg.r_rate_att, cfg.r_rate_thrust, cfg.r_rate_progress])
        size = np.array([cfg.r_input_att, cfg.r_input_att, cfg.r_input_thrust, 0.0])
        self._rate, self._size = rate, size
        diag = 2.0 * (size + rate * np.where(ku < n - 1, 2.0, 1.0))  # u_k is in the change to it and from it
        diag[:, VS] += 2.0 * cfg.q_progress_match
        _add(pat, self._u(ku, np.arange(NUC)), self._u(ku, np.arange(NUC)), diag)
        kc = np.arange(n - 1)[:, None]
        _add(pat, self._u(kc, np.arange(NUC)), self._u(kc + 1, np.arange(NUC)), -2.0 * rate)
        self.p_mat, perm = pat.build()
        self._p_idx = perm[self._sl_ps].reshape(n, 10)
        self._block = np.zeros((n, 10))
        self._block[:, 9] = cfg.q_lag  # the (s, s) entry
        self._vel_idx = perm[self._sl_vel].reshape(n + 1, 6)
        self._match_idx = perm[self._sl_match].reshape(n, 3)
        self._vel_block = np.zeros((n + 1, 6))
        self.q = np.zeros(self.nz)
        # -beta v_s rewards progress whenever it is made: where the path ends the total is the same now or at the
        # horizon's end, and the plan defers it tick after tick (the vehicle stalls short of the end). Rewarding
        # each stage's s as well (-beta s_k / (N dt): progress made at step j earns beta (N - j) / N more)
        # makes sooner better than later.
        self._s_reward = cfg.progress_reward / (n * self.dt_s)
        self._q_stage_weights = np.full(n, cfg.q_contour)
        self._q_stage_weights[-1] = cfg.q_contour_terminal

    def _setup_qp(self) -> None:
        """OSQP on a hover problem along a straight line (every value of the patterns present), scaled here once.

        OSQP's own Ruiz equilibration (``qp.scaling`` passes) would rerun on every matrix update, i.e. every
        solve, as for the NMPC (``nmpc_qp.RtiQp.setup``); the same passes are computed once on this problem and
        OSQP gets the QP already scaled: P and A values, q and the bounds by fixed factors, x and y unscaled."""
        line = ArcLengthPath.from_waypoints([[0.0, 0.0, 1.0], [10.0, 0.0, 1.0]])
        self._path, self._end_m = line, line.length_m
        states, inputs = self._cold_guess(np.array([0, 0, 1.0, 0, 0, 0, 0, 0]), 0.0, np.zeros(3), 0.0)
        self._assemble(states, inputs, np.zeros(3), 0.0, self._hover_input(np.zeros(3)))
        settings = self.cfg.osqp_kwargs()
        d, e, c = ruiz_equilibration(self.p_mat, self.a_mat, self.q, int(settings.pop("scaling", 10)))
        a_cols = np.repeat(np.arange(self.nz), np.diff(self.a_mat.indptr))
        p_cols = np.repeat(np.arange(self.nz), np.diff(self.p_mat.indptr))
        self._fa = e[self.a_mat.indices] * d[a_cols]
        self._fp = c * d[self.p_mat.indices] * d[p_cols]
        self._fq, self._fe, self._d, self._y_scale = c * d, e, d, c / e
        self._s_p, self._s_a = self.p_mat.copy(), self.a_mat.copy()
        self._s_q, self._s_lo, self._s_hi = np.empty(self.nz), np.empty(self.m), np.empty(self.m)
        self._scale_data()
        settings["scaling"] = 0
        self._qp.setup(self._s_p, self._s_q, self._s_a, self._s_lo, self._s_hi, settings)
        self._path = None

    def _scale_data(self) -> None:
        np.multiply(self.p_mat.data, self._fp, out=self._s_p.data)
        np.multiply(self.a_mat.data, self._fa, out=self._s_a.data)
        np.multiply(self.q, self._fq, out=self._s_q)
        np.clip(np.multiply(self.lo, self._fe, out=self._s_lo), -OSQP_INFTY, OSQP_INFTY, out=self._s_lo)
        np.clip(np.multiply(self.hi, self._fe, out=self._s_hi), -OSQP_INFTY, OSQP_INFTY, out=self._s_hi)

    # --- ContouringController ----------------------------------------------------------------------------
    def follow(self, path: ArcLengthPath, end_m: float) -> None:
        if not isinstance(path, ArcLengthPath):
            raise TypeError(f"path: expected an ArcLengthPath, got {type(path).__name__}")
        if not (math.isfinite(end_m) and end_m > 0.0):
            raise ValueError(f"end_m: must be finite and > 0, got {end_m!r}")
        if not path.closed and end_m > path.length_m + 1e-9:
            raise ValueError(f"end_m: {end_m:.3f} m is past the open path's end ({path.length_m:.3f} m)")
        self._path, self._end_m = path, float(end_m)
        self._s_last = None  # progress restarts at the nearest point
        self.reset()

    @property
    def state(self) -> ContouringState | None:
        return self._state

    # --- Controller protocol -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan, its multipliers and the held yaw, not the progress: after a fault's hold the next
        solve searches for the vehicle near where it was along the path (the laps flown stay flown)."""
        self._yaw.reset()
        self._qp.reset()
        self._guess: tuple[np.ndarray, np.ndarray, float] | None = None  # states, inputs, t0_s of the last plan
        self._duals = np.zeros(self.m)
        self._u_prev: np.ndarray | None = None
        self._state = None

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        x0 = check_vector("x0", x0, MODEL_STATE.size)
        dist = check_vector("dist_enu_n", dist_enu_n, 3)
        check_reference(ref, self.horizon_steps, self.dt_s, self._grid_s)
        if self._path is None:
            raise ValueError("mpcc: no path to follow (call follow(path, end_m) first)")
        t_start = time.perf_counter()
        yaw_ref = None if ref.yaw_rad is None else float(ref.yaw_rad[0])
        m = MODEL_STATE
        yaw = self._yaw.update(float(x0[m.yaw]), yaw_ref)
        roll, pitch = reheading(float(x0[m.roll]), float(x0[m.pitch]), float(x0[m.yaw]), yaw)
        xi0 = np.array([*x0[m.pos_vel], float(roll), float(pitch)])
        t0_s = float(ref.t_s[0])
        hover = self._hover_input(dist)
        states, inputs, cold = self._prepare_guess(xi0, t0_s, dist, yaw)
        if self._u_prev is None:
            self._u_prev = np.array([xi0[MPC_STATE.roll], xi0[MPC_STATE.pitch], hover[MPC_INPUT.thrust], 0.0])
        y = self._duals
        status, iters, accepted = "error", 0, False
        iterations = self.cold_iterations if cold else 1
        for it_sqp in range(iterations):
            t_it = time.perf_counter()
            if not self._assemble(states, inputs, dist, yaw, hover):
                status = "error"
                break
            z, y_new, status, it = self._solve_qp(states, inputs, y)
            iters += it
            status = self._capped(status, it)
            if status not in self.cfg.accepted_statuses or not np.all(np.isfinite(z)):
                accepted = False
                break
            accepted, y = True, y_new
            states = z[: self.nxs].reshape(self.horizon_steps + 1, NXC).copy()
            inputs = z[self.nxs :].reshape(self.horizon_steps, NUC).copy()
            now = time.perf_counter()
            if it_sqp + 1 < iterations and (now - t_start) + (now - t_it) > self.cfg.solve_budget_s:
                break  # a cold start's next iteration would overrun the budget (real time; lockstep has none)
        plan = heading_free_plan(states, inputs, yaw)
        out, finite = world_output(self.model, self.limits, inputs[0], plan, states[:, MPC_STATE.pos].copy(), yaw,
                                   self.name)
        if accepted and finite:
            self._guess = (states, inputs, t0_s)
            self._duals = y
            self._u_prev = inputs[0].copy()
        elif cold:
            self._guess = None
        self._s_last = float(states[0, S])
        self._state = self._progress_state(xi0, states[0, S], float(inputs[0, VS]) if accepted else math.nan,
                                           float(states[-1, S]) if accepted else -math.inf)
        out.status = status
        out.solver_iterations = iters
        out.solve_time_s = time.perf_counter() - t_start
        out.info = {"guess": "cold" if cold else "shifted", "progress_m": float(states[0, S]),
                    "progress_rate_mps": float(inputs[0, VS])}
        return out

    # --- pieces ------------------------------------------------------------------------------------------
    def _hover_input(self, dist: np.ndarray) -> np.ndarray:
        """[0, 0, the thrust that holds the weight against the disturbance, 0]."""
        force = np.array([0.0, 0.0, self.model.mass_kg * GRAVITY_MPS2]) - dist
        return np.array([0.0, 0.0, float(np.linalg.norm(force)), 0.0])

    def _cold_guess(self, xi0: np.ndarray, s0: float, dist: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        n = self.horizon_steps
        inputs = np.tile(self._hover_input(dist), (n, 1))
        states = np.empty((n + 1, NXC))
        states[:, :NX] = self.prediction.rollout(xi0, inputs[:, :NU], dist, yaw)
        states[:, S] = s0
        return states, inputs

    def _measured_progress(self, pos: np.ndarray, s_pred: float | None) -> float:
        """The measured state's s: the nearest path point, near the plan's prediction once there is one."""
        path = self._path
        assert path is not None
        if s_pred is None and self._s_last is not None:  # a resume: near the progress before the reset
            found = path.nearest_s(pos, self._s_last, RESUME_WINDOW_M)
            if path.closed:  # nearest_s wraps: back to the unwrapped progress
                half = 0.5 * path.length_m
                found = self._s_last + (found - self._s_last + half) % path.length_m - half
            return min(found, self._end_m)
        if s_pred is None:  # the track's start: the path's start, unless the vehicle is elsewhere along it
            s = path.nearest_s(pos, 0.0, START_WINDOW_M)
            if float(np.linalg.norm(path.position(s) - pos)) > START_WINDOW_M:
                s = path.nearest_s(pos)
            if path.closed and s > 0.5 * path.length_m:
                s -= path.length_m  # at the start of a closed path: just before s = 0, not a lap done
            return s
        s = s_pred
        lo, hi = s_pred - PROJECTION_WINDOW_M, min(s_pred + PROJECTION_WINDOW_M, self._end_m)
        for _ in range(4):  # Newton on t . (p(s) - pos) = 0 from the prediction (unwrapped s)
            p, d, dd = path.local(s)
            e = p - pos
            h = float(d @ d + e @ dd)
            if h <= 1e-9:
                break
            step = float(e @ d) / h
            s = min(max(s - step, lo), hi)
            if abs(step) < 1e-7:
                break
        return s

    def _prepare_guess(self, xi0: np.ndarray, t0_s: float, dist: np.ndarray, yaw: float
                       ) -> tuple[np.ndarray, np.ndarray, bool]:
        """The linearisation point: the last plan shifted to now (first state measured), or a hover at the
        nearest path point after a reset or a failed start."""
        n, g = self.horizon_steps, self._guess
        shift = None if g is None else round((t0_s - g[2]) / self.dt_s)
        if g is None or shift is None or not 0 <= shift < n:
            self._duals = np.zeros(self.m)
            s0 = self._measured_progress(xi0[MPC_STATE.pos], None)
            states, inputs = self._cold_guess(xi0, s0, dist, yaw)
            return states, inputs, True
        states = np.empty_like(g[0])
        inputs = np.empty_like(g[1])
        shift_stages(g[0].reshape(-1), ((n + 1, NXC),), shift, states.reshape(-1))
        shift_stages(g[1].reshape(-1), ((n, NUC),), shift, inputs.reshape(-1))
        self._duals = shift_stages(self._duals, self._y_blocks, shift, np.empty(self.m)) if shift else self._duals
        states[0, :NX] = xi0
        states[0, S] = self._measured_progress(xi0[MPC_STATE.pos], float(states[0, S]))
        return states, inputs, False

    def _assemble(self, states: np.ndarray, inputs: np.ndarray, dist: np.ndarray, yaw: float,
                  hover: np.ndarray) -> bool:
        """The QP at the guess: the Jacobians and dynamics rows, the bounds, the (p, s) cost blocks and q."""
        n, path = self.horizon_steps, self._path
        assert path is not None
        jac, affine, check = self._linearise(states[:n, :NX].T, inputs[:, :NU].T, dist, yaw)
        if not math.isfinite(float(check.sum())):
            return False
        n_a = self._n_a
        self.a_mat.data[self._a_idx] = -np.concatenate([jac[:n_a].T.ravel(), jac[n_a:].T.ravel()])
        rhs = self._eq_lo[NXC:].reshape(n, NXC)
        rhs[:, :NX] = affine.T
        rhs[:, S] = 0.0
        self._eq_lo[:NXC] = states[0]
        self._eq_hi[:] = self._eq_lo
        vx, vy, vz = states[0, MPC_STATE.vel].tolist()
        speed = max(self.limits.max_speed_mps, abs(vx), abs(vy), abs(vz))
        self._x_lo[:, :3], self._x_hi[:, :3] = -speed, speed
        self._x_hi[:, 3] = max(self._end_m, float(states[0, S]))
        # contour and lag about the guess's progress: e = p - t s - (p(s_k) - t s_k) at stages 1..N
        point, d, _ = path.local(states[:, S])
        tangents = d / np.linalg.norm(d, axis=1, keepdims=True)
        s_k, point, tangent = states[1:, S], point[1:], tangents[1:]
        # q_vel |v|^2 and the progress speed matched to the speed along the path, q_m (v_s - t . v)^2 (stages 0..N-1)
        q_m, t_m = self.cfg.q_progress_match, tangents[:-1]
        vel_block = self._vel_block
        vel_block[:] = 0.0
        vel_block[:, _V_DIAG_SLOTS] = self.cfg.q_vel
        vel_block[:-1] += q_m * t_m[:, _V_PAIRS[0]] * t_m[:, _V_PAIRS[1]]
        self.p_mat.data[self._vel_idx] = 2.0 * vel_block
        self.p_mat.data[self._match_idx] = -2.0 * q_m * t_m
        q_c, q_l = self._q_stage_weights, self.cfg.q_lag
        c = point - tangent * s_k[:, None]
        # the (p, s) block's upper triangle in _PS_PAIRS' order: W = q_c I + (q_l - q_c) t t', -q_l t, q_l
        outer = (q_l - q_c)[:, None] * tangent[:, _W_I] * tangent[:, _W_J]
        block = self._block
        block[:, _W_SLOTS] = outer + q_c[:, None] * _W_DIAG
        block[:, _T_SLOTS] = -q_l * tangent
        self.p_mat.data[self._p_idx] = 2.0 * block
        tc = np.einsum("ki,ki->k", tangent, c)
        q_x = self.q[NXC : self.nxs].reshape(n, NXC)
        q_x[:, :3] = -2.0 * (q_c[:, None] * c + ((q_l - q_c) * tc)[:, None] * tangent)  # -2 W c
        q_x[:, S] = 2.0 * q_l * tc - self._s_reward
        q_u = self.q[self.nxs :].reshape(n, NUC)
        q_u[:] = -2.0 * self._size * hover
        q_u[:, VS] = -self.cfg.progress_reward
        q_u[0] -= 2.0 * self._rate * (self._u_prev if self._u_prev is not None else hover)
        return math.isfinite(float(self.q.sum()))

    def _solve_qp(self, states: np.ndarray, inputs: np.ndarray, y: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, str, int]:
        """The assembled QP, scaled, warm-started at the guess and ``y``: -> (z, y, status, iterations) unscaled."""
        self._scale_data()
        qp = self._qp
        qp.update_matrices(px=self._s_p.data, ax=self._s_a.data)
        qp.update_vectors(q=self._s_q, lo=self._s_lo, hi=self._s_hi)
        z_guess = np.concatenate([states.reshape(-1), inputs.reshape(-1)])
        qp.warm_start(z_guess / self._d, y * self._y_scale)
        z, y_s, status, iters = qp.solve()
        return z * self._d, y_s / self._y_scale, status, iters

    def _capped(self, status: str, iterations: int) -> str:
        """An iterate stopped by the iteration cap or the time limit that is feasible enough flies (the LMPC's
        rule, ``MpcConfig.capped_min_iter`` / ``capped_prim_res_max``)."""
        cfg = self.cfg
        if status in ("max_iter", "time_limit", "solved_inaccurate") and iterations >= cfg.capped_min_iter \
                and self._qp.prim_res <= cfg.capped_prim_res_max:
            return "solved_capped"
        return status

    def _progress_state(self, xi0: np.ndarray, s0: float, rate_mps: float, planned_m: float) -> ContouringState:
        """Where the vehicle is along the path; done once it is slow at the end, or slow, near the end (within
        ``ARRIVED_M``) with a plan that has arrived and stopped progressing: a steady offset along the path (PX4
        SIH held one of ~20 cm at the end) would otherwise keep the track going until its time limit."""
        path = self._path
        assert path is not None
        pos = xi0[MPC_STATE.pos]
        point, d, _ = path.local(s0)
        t = d / np.linalg.norm(d)
        e = pos - point
        lag = float(e @ t)
        speed = float(np.linalg.norm(xi0[MPC_STATE.vel]))
        end, slow = self._end_m - DONE_DISTANCE_M, speed <= self.cfg.done_speed_mps
        arrived = planned_m >= end and abs(rate_mps) <= DONE_RATE_MPS and s0 >= self._end_m - ARRIVED_M
        done = slow and (s0 >= end or arrived)
        rate_mps = 0.0 if math.isnan(rate_mps) else rate_mps
        return ContouringState(progress_m=float(s0), progress_rate_mps=rate_mps,
                               contour_m=float(np.linalg.norm(e - lag * t)), lag_m=lag, point_enu_m=point.copy(),
                               tangent_enu=t,
                               end_m=self._end_m, length_m=path.length_m, done=bool(done))


register(ControllerKind(
    name="mpcc", factory=ContouringMpc, config=mpcc_config, contouring=True,
    summary="model predictive contouring control (seed 000): a path in arc length, progress state, OSQP RTI",
))
