"""The velocity-command MPC of seed paper 003 (issue 18) and the paper's "No MPC" feed-forward.

The paper plans velocity commands u (ENU, m/s) on the kinematic model of its eq. 2, p_{k+1} = p_k + dt u_k,
minimising its eq. 1 over the look-ahead N with the velocity box of eq. 3. Here, over k = 1..N for the
positions and k = 0..N-1 for the commands:

    J = sum_k w_pos |p_k - p_ref,k|^2 + w_smooth S_k,   |u_k,i| <= v_max (per axis),
    S_k = |u_k - u_{k-1}|^2 (``smooth="change"``, default: issue 18) or |u_k|^2 (``"size"``: eq. 1 as printed),

with u_{-1} the last command this controller output (the velocity estimate, clipped to the box, at the first
tick after a reset) and optionally |u_k,i - u_{k-1,i}| <= a_max dt. Eq. 1 as printed penalises the commands'
size, which pulls the plan towards standing still and lags every moving reference; the paper's text ("ensuring
input smoothness ... to minimize significant changes over iterations") describes the change, which the issue
asks for. Both are offered.

Two backends solve the same QP: ``qp_solver="osqp"`` (a sparse QP in the positions alone, the commands
eliminated through eq. 2, on ``mpc_common.QpSolver``: set up once, per tick only q and the first bounds change,
warm-started with the previous primal and dual solution shifted by one step) and ``"ipopt"`` (CasADi Opti +
IPOPT in u and p with eq. 2 as constraints, as the paper solves it: built once with parameters, warm-started
with ``set_initial``). Both at tight tolerances, so they agree to 1e-4 (tests/companion/test_velocity_mpc.py,
bench/bench_velocity_mpc.py).

``vel_tau_s`` (off by default: eq. 2 stays the model) predicts the autopilot's velocity loop as a first-order
response instead, p_{k+1} = p_k + dt v_k, v_{k+1} = v_k + dt/tau (u_k - v_k), from v_0 (the estimate's
velocity, or the model's own: ``vel_initial``). PX4's loop on SIH answers a velocity setpoint ~0.5 s late
(docs/velocity_mpc.md): eq. 2 does not know it, and the closed loop rings. Same cost and box; the OSQP form
keeps positions as unknowns (``_OsqpLagBackend``), IPOPT adds V and the lag as constraints.

These kinds send velocity (``sends="velocity"``): the flight loop does not fly them yet (``fallback.build_chain``
refuses them) and they are not built-in kinds (no mission names them). The attitude fields of their output hold
a level hover at the commanded yaw, so nothing that reads them sees garbage. ``fly_kinematic`` flies either on
the model it plans with (a point moving at the commanded velocity): the loop of the paper's Tables I-III without
the autopilot below it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np
import scipy.sparse as sp
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from companion.control.closed_loop import ReferenceFn, window
from companion.control.config import base_config
from companion.control.mpc_common import QpSolver, check_reference, check_vector
from companion.control.registry import ControllerKind, register
from companion.control.types import ControlOutput, MpcConfig, QpSettings, ReferenceWindow
from companion.control.yaw import YawCommander
from companion.mission.schema import Mission
from companion.model.state_layout import MODEL_STATE
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel
from flightcore.strict import STRICT_CONFIG

__all__ = [
    "FeedforwardVelocity", "KinematicResult", "VelocityMpc", "VelocityMpcConfig", "fly_kinematic", "velocity_config",
]

# OSQP's stop at eps 1e-4 (the attitude MPCs') leaves this plan up to ~1e-3 m/s from the optimum. The relative part
# of its test scales with the multipliers, which grow with the distance to a reference the box keeps out of reach,
# so the stop here is absolute: 1e-6 held every plan of tests/companion/test_velocity_mpc.py within 2e-5 m/s of
# IPOPT's. Polishing (the active set solved exactly) is off: with the box and the change bound active on the same
# command the active set is degenerate and it fails, and OSQP prints a line on stdout at every solve without one.
TIGHT_QP = QpSettings(eps_abs=1e-6, eps_rel=1e-9, max_iter=20000)
_IPOPT_SOLVED = {"Solve_Succeeded": "solved", "Solved_To_Acceptable_Level": "solved_inaccurate"}


@pydantic_dataclass(frozen=True, config=STRICT_CONFIG)
class VelocityMpcConfig(MpcConfig):
    """An MpcConfig with the velocity MPC's settings (defaults: the paper's best, Tables I-III).

    ``rate_hz`` and ``horizon_steps`` (the look-ahead N) are the base's, here 20 Hz and 50 steps (2.5 s); ``qp``
    defaults to ``TIGHT_QP``. ``v_max_mps`` is a per-axis box (eq. 3); ``sqrt(3) v_max_mps`` must be within the
    vehicle's speed limit (``limits(model).max_speed_mps``). ``a_max_mps2`` None: no bound on the change.
    ``vel_tau_s`` (None: off, the paper's eq. 2) predicts the autopilot's velocity loop as a first-order lag,
    p_{k+1} = p_k + dt v_k, v_{k+1} = v_k + dt/tau (u_k - v_k), from v_0 (``vel_initial``); tau >= dt, per axis
    with ``vel_tau_z_s`` for the vertical one (None: ``vel_tau_s`` there too; set without ``vel_tau_s``: an error).
    The base's ``weights`` are not used (but by a fallback, once there is one for velocity).
    """

    rate_hz: float = Field(default=20.0, gt=0.0, le=1000.0)
    horizon_steps: int = Field(default=50, ge=1, le=500)
    qp: QpSettings = field(default_factory=lambda: TIGHT_QP)
    w_pos: float = Field(default=0.75, gt=0.0, description="weight of |p_k - p_ref,k|^2 (1/m^2)")
    w_smooth: float = Field(default=0.25, ge=0.0, description="weight of the smoothness term ((s/m)^2)")
    smooth: Literal["change", "size"] = Field(
        default="change", description="|u_k - u_{k-1}|^2 (issue 18) or |u_k|^2 (eq. 1 as printed)"
    )
    v_max_mps: float = Field(default=2.0, gt=0.0, description="per-axis velocity box |u_i| <= v_max (eq. 3)")
    a_max_mps2: float | None = Field(default=None, gt=0.0, description="per-axis |u_k - u_{k-1}| <= a_max dt")
    vel_tau_s: float | None = Field(
        default=None, gt=0.0,
        description="time constant (s) of a first-order velocity response in the prediction: p+ = p + dt v, "
                    "v+ = v + dt/tau (u - v); None: eq. 2 (the vehicle's velocity is the command); >= dt",
    )
    vel_tau_z_s: float | None = Field(
        default=None, gt=0.0,
        description="the vertical axis' time constant when it differs (autopilots' vertical loops are faster); "
                    "None: vel_tau_s on all three axes",
    )
    vel_initial: Literal["estimate", "model"] = Field(
        default="estimate",
        description="with vel_tau_s, the velocity the prediction starts from: the estimate's, or the model's own "
                    "(the last tick's v_1, the estimate's after a reset)",
    )
    qp_solver: Literal["osqp", "ipopt"] = "osqp"
    ipopt_tol: float = Field(
        default=1e-10, gt=0.0, description="IPOPT's tol (its default 1e-8 left plans 1e-4 m/s off at the box)"
    )
    ipopt_max_iter: int = Field(default=200, ge=1)


def velocity_config(cfg: MpcConfig | None) -> VelocityMpcConfig:
    """``cfg`` as a VelocityMpcConfig: itself, the defaults for None, or a plain MpcConfig's shared fields (the
    registry's factory signature takes any MpcConfig) with this kind's settings at their defaults."""
    if isinstance(cfg, VelocityMpcConfig):
        return cfg
    if cfg is None:
        return VelocityMpcConfig()
    if not isinstance(cfg, MpcConfig):
        raise TypeError(f"cfg: expected an MpcConfig, got {type(cfg).__name__}")
    # qp_solver is this kind's own (OSQP or IPOPT on its QP): the LMPC's and NMPC's choice does not carry over
    return VelocityMpcConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name != "qp_solver"})


def _checked_v_max(cfg: VelocityMpcConfig, model: VehicleModel) -> float:
    speed = cfg.limits(model).max_speed_mps
    if math.sqrt(3.0) * cfg.v_max_mps > speed + 1e-9:
        raise ValueError(
            f"v_max_mps: {cfg.v_max_mps} m/s per axis allows {math.sqrt(3.0) * cfg.v_max_mps:.3f} m/s along a "
            f"diagonal, over the speed limit {speed} m/s"
        )
    return float(cfg.v_max_mps)


def _checked_tau(cfg: VelocityMpcConfig) -> np.ndarray | None:
    """The per-axis time constants (ENU) of ``vel_tau_s`` / ``vel_tau_z_s``: None (eq. 2), else each at least one
    step (dt/tau <= 1, the Euler step stays a lag), with two stages at least (the first command moves the position
    from p_2 on)."""
    tau, tau_z = cfg.vel_tau_s, cfg.vel_tau_z_s
    if tau is None:
        if tau_z is not None:
            raise ValueError("vel_tau_z_s: set without vel_tau_s (the horizontal axes' time constant)")
        return None
    taus = np.array([tau, tau, tau if tau_z is None else tau_z], dtype=float)
    for name, value in (("vel_tau_s", tau), ("vel_tau_z_s", tau_z)):
        if value is not None and value < cfg.dt_s - 1e-12:
            raise ValueError(f"{name}: {value} s is shorter than a step ({cfg.dt_s} s): dt/tau must be <= 1")
    if cfg.horizon_steps < 2:
        raise ValueError("vel_tau_s: needs horizon_steps >= 2 (the first command moves the position from p_2 on)")
    return taus


def _checked(ctrl: VelocityMpc | FeedforwardVelocity, x0: np.ndarray, dist_enu_n: np.ndarray,
             ref: ReferenceWindow) -> np.ndarray:
    """The controllers' input contract (``mpc_common``): x0 as a float vector, a finite force (unused: eq. 2 has
    none), the reference on the controller's grid."""
    x0 = check_vector("x0", x0, MODEL_STATE.size)
    check_vector("dist_enu_n", dist_enu_n, 3)
    check_reference(ref, ctrl.horizon_steps, ctrl.dt_s, ctrl._grid_s)
    return x0


class _Hover:
    """The attitude fields of a velocity kind's output: level, the commanded yaw, the weight in thrust."""

    def __init__(self, model: VehicleModel, cfg: MpcConfig, dt_s: float) -> None:
        lim = cfg.limits(model)  # checks the weight is inside the thrust range
        self.thrust_n = float(min(max(model.mass_kg * GRAVITY_MPS2, lim.min_thrust_n), lim.max_thrust_n))
        self.thrust_norm = model.thrust_n_to_norm(self.thrust_n)
        self.yaw = YawCommander(cfg.yaw_rate_max_radps, dt_s)

    def attitude(self, x0: np.ndarray, ref: ReferenceWindow) -> np.ndarray:
        yaw_ref = None if ref.yaw_rad is None else float(ref.yaw_rad[0])
        return np.array([0.0, 0.0, self.yaw.update(float(x0[MODEL_STATE.yaw]), yaw_ref)])


# --- the QP, two ways ----------------------------------------------------------------------------------------


class _OsqpBackend:
    """The QP on OSQP in the positions z = [p_1..p_N] (stage-major, 3 per stage), the commands eliminated.

    Eq. 2 read the other way round, u_k = (p_{k+1} - p_k) / dt, makes the QP's unknowns the positions alone:
    u = G z + g with G the first difference over dt and g = -p_0 / dt on the first stage, so the position cost
    is diagonal, the smoothness a band (|u_k - u_{k-1}|^2 a second difference of z, |u_k|^2 a first), the box
    and the bound on the change are rows G z and D G z, and there are no equality rows: half the unknowns of the
    (u, p) form and a KKT system half the size, for the same optimum (the IPOPT backend keeps u, p and eq. 2 as
    constraints, as the paper does). Set up once; per tick q and the first rows' bounds (p_0 and u_{-1} enter
    only the first two stages), and the previous primal and dual solution shifted by a stage as the warm start.
    """

    def __init__(self, cfg: VelocityMpcConfig, v_max: float) -> None:
        n, dt = cfg.horizon_steps, cfg.dt_s
        self.n, self.dt, self.v_max = n, dt, v_max
        self.n3 = n3 = 3 * n
        diff = sp.kron(sp.diags([np.ones(n), -np.ones(n - 1)], [0, -1], shape=(n, n)), sp.identity(3), format="csc")
        g_mat = (diff / dt).tocsc()  # u = G z + g
        c_mat = (diff @ g_mat).tocsc()  # u_k - u_{k-1} = C z + c
        self.change = cfg.smooth == "change"
        s_mat = c_mat if self.change else g_mat
        hess = 2.0 * cfg.w_pos * sp.identity(n3) + 2.0 * cfg.w_smooth * (s_mat.T @ s_mat)
        self.rate = None if cfg.a_max_mps2 is None else float(cfg.a_max_mps2 * dt)
        a = sp.vstack([g_mat] if self.rate is None else [g_mat, c_mat], format="csc")
        self.m = a.shape[0]
        self.lo = np.full(self.m, -v_max)
        if self.rate is not None:
            self.lo[n3:] = -self.rate
        self.hi = -self.lo
        # the constants of the smoothness and change terms (s, c) are 0 after the second stage: q += S' s there
        self.k = k = min(6, n3)
        self.smooth_q = 2.0 * cfg.w_smooth * s_mat[:k, :k].toarray().T
        self.w_pos2 = 2.0 * cfg.w_pos
        self.q = np.zeros(n3)
        self.s = np.zeros(k)
        self.c = np.zeros(k)
        self.qp = QpSolver()
        self.qp.setup(sp.triu(hess, format="csc"), self.q, a, self.lo, self.hi, cfg.osqp_kwargs())
        self._x = np.zeros(n3)
        self._y = np.zeros(self.m)
        self._x_guess = np.empty(n3)
        self._y_guess = np.empty(self.m)
        self._have = False

    def reset(self) -> None:
        self._have = False

    def solve(self, p0: np.ndarray, v0: np.ndarray, u_prev: np.ndarray, r: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, str, int]:
        del v0  # eq. 2: the velocity is the command, p_1 = p_0 + dt u_0
        n, n3, k, dt = self.n, self.n3, self.k, self.dt
        q, s, c, lo, hi = self.q, self.s, self.c, self.lo, self.hi
        g0 = p0 / dt  # g = -g0 on the first stage
        c[:3] = -g0 - u_prev  # c = [-g0 - u_{-1}, g0, 0, ...]
        c[3:] = g0[: k - 3]
        if self.change:
            s[:] = c
        else:
            s[:3] = -g0
        np.multiply(r.reshape(-1), -self.w_pos2, out=q)
        q[:k] += self.smooth_q @ s
        lo[:3] = g0 - self.v_max  # the box on the first stage: -v <= G z - g0 <= v
        hi[:3] = g0 + self.v_max
        if self.rate is not None:  # the change on the first two stages: -a dt <= C z + c <= a dt
            lo[n3 : n3 + k] = -self.rate - c
            hi[n3 : n3 + k] = self.rate - c
        self.qp.update_vectors(q, lo, hi)
        xg, yg = self._x_guess, self._y_guess
        if self._have:  # the previous solution one stage on, its last stage repeated
            xg[:-3] = self._x[3:]
            xg[-3:] = self._x[-3:]
            yr, ygr = self._y.reshape(-1, n, 3), yg.reshape(-1, n, 3)
            ygr[:, :-1] = yr[:, 1:]
            ygr[:, -1] = yr[:, -1]
        else:  # hold u_{-1} from p_0
            xg[:] = (p0 + dt * np.outer(np.arange(1, n + 1), u_prev)).reshape(-1)
            yg[:] = 0.0
        self.qp.warm_start(xg, yg)
        x, y, status, iters = self.qp.solve()
        self._have = status == "solved"
        if self._have:
            self._x, self._y = x, y
        u = np.empty(n3)
        u[:3] = x[:3] - p0
        np.subtract(x[3:], x[:-3], out=u[3:])
        u /= dt
        return u.reshape(n, 3), x.reshape(n, 3), status, iters


class _OsqpLagBackend:
    """The QP with the first-order velocity response (``vel_tau_s``) on OSQP, in positions, as ``_OsqpBackend``.

    p_1 = p_0 + dt v_0 is given, so the unknowns are x = [p_2..p_N, u_{N-1}]: v_k = (p_{k+1} - p_k) / dt and
    the lag read backwards, u_k = (1 - c) v_k + c v_{k+1} with c = tau / dt, make u_0..u_{N-2} affine in the
    positions; u_{N-1} moves only p_{N+1} (past the horizon), so it is its own unknown, held by the smoothness
    term, the box and the change bound alone (as IPOPT's U[:, N-1]). Then u = G x + g(p_0, v_0), every term of
    the cost and every row is as in ``_OsqpBackend``, and per tick q and the bounds change (sparse products).
    """

    def __init__(self, cfg: VelocityMpcConfig, v_max: float, tau_s: np.ndarray) -> None:
        n, dt = cfg.horizon_steps, cfg.dt_s
        self.n, self.dt, self.v_max = n, dt, v_max
        m = n - 1  # free positions p_2..p_N, commands u_0..u_{N-2} from them
        c = sp.diags(np.asarray(tau_s, dtype=float) / dt, format="csc")  # per axis, tau / dt
        i3 = sp.identity(3, format="csc")
        diff_m = sp.diags([np.ones(m), -np.ones(m - 1)], [0, -1], shape=(m, m), format="csc")
        shift_m = sp.diags([np.ones(m - 1)], [-1], shape=(m, m), format="csc")
        # u_k = (1 - c) v_k + c v_{k+1}: [v_0..v_{m-1}] and [v_1..v_m] -> u_0..u_{m-1}
        mix = (sp.kron(shift_m, i3 - c) + sp.kron(sp.identity(m), c)).tocsc()
        a_mat = (mix @ sp.kron(diff_m / dt, i3)).tocsc()  # v_1..v_m = diff z / dt + cv, cv_0 = -p_1 / dt
        e0 = sp.csc_matrix((np.ones(3), (np.arange(3), np.arange(3))), shape=(3 * m, 3))
        mix_e0 = (mix @ e0).tocsc()
        # g = gp p_0 + gv v_0 on u_0..u_{N-2} (first two stages): cv_0 = -(p_0 / dt + v_0), and (1 - c) v_0 on u_0
        self.gp = (-mix_e0 / dt).tocsr()
        self.gv = (-mix_e0 + e0 @ (i3 - c)).tocsr()
        self.n3 = n3 = 3 * n
        g_mat = sp.block_diag([a_mat, i3], format="csc")  # u = G x + g, x = [z, u_{N-1}]
        diff_n = sp.kron(sp.diags([np.ones(n), -np.ones(n - 1)], [0, -1], shape=(n, n)), i3, format="csc")
        self.change = cfg.smooth == "change"
        c_mat = (diff_n @ g_mat).tocsc()  # u_k - u_{k-1} = C x + D g - u_{-1} on the first stage
        self.g_mat = g_mat.tocsr()
        self.diff_n = diff_n.tocsr()
        self.s_mat = (c_mat if self.change else g_mat).tocsr()
        self.s_mat_t = self.s_mat.T.tocsr()
        w_sel = sp.diags(np.r_[np.ones(3 * m), np.zeros(3)], format="csc")  # p_2..p_N weighed, u_{N-1} not
        hess = 2.0 * cfg.w_pos * w_sel + 2.0 * cfg.w_smooth * (self.s_mat.T @ self.s_mat)
        self.rate = None if cfg.a_max_mps2 is None else float(cfg.a_max_mps2 * dt)
        a = sp.vstack([g_mat] if self.rate is None else [g_mat, c_mat], format="csc")
        self.m = a.shape[0]
        self.w_pos2, self.w_smooth2 = 2.0 * cfg.w_pos, 2.0 * cfg.w_smooth
        self.g = np.zeros(n3)
        self.q = np.zeros(n3)
        self.lo = np.empty(self.m)
        self.hi = np.empty(self.m)
        self._set_bounds(np.zeros(n3), np.zeros(n3))
        self.qp = QpSolver()
        self.qp.setup(sp.triu(hess, format="csc"), self.q, a, self.lo, self.hi, cfg.osqp_kwargs())
        self._x = np.zeros(n3)
        self._y = np.zeros(self.m)
        self._have = False

    def _set_bounds(self, g: np.ndarray, s_change: np.ndarray) -> None:
        n3, v = self.n3, self.v_max
        np.subtract(-v, g, out=self.lo[:n3])
        np.subtract(v, g, out=self.hi[:n3])
        if self.rate is not None:
            np.subtract(-self.rate, s_change, out=self.lo[n3:])
            np.subtract(self.rate, s_change, out=self.hi[n3:])

    def reset(self) -> None:
        self._have = False

    def solve(self, p0: np.ndarray, v0: np.ndarray, u_prev: np.ndarray, r: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, str, int]:
        n, n3, dt = self.n, self.n3, self.dt
        g = self.g
        g[: n3 - 3] = self.gp @ p0 + self.gv @ v0
        s_change = self.diff_n @ g  # the constant of u_k - u_{k-1}, u_{-1} on the first stage
        s_change[:3] -= u_prev
        s = s_change if self.change else g
        q = self.q
        q[: n3 - 3] = -self.w_pos2 * r[1:].reshape(-1)  # r_2..r_N against p_2..p_N
        q[n3 - 3 :] = 0.0
        q += self.w_smooth2 * (self.s_mat_t @ s)
        self._set_bounds(g, s_change)
        self.qp.update_vectors(q, self.lo, self.hi)
        p1 = p0 + dt * v0
        if self._have:  # the previous solution one stage on, its last stage repeated
            xg = np.concatenate([self._x[3 : n3 - 3], self._x[n3 - 6 : n3 - 3], self._x[n3 - 3 :]])
            yg = np.concatenate([self._y[3:], self._y[-3:]]) if self.rate is None else np.concatenate(
                [self._y[3:n3], self._y[n3 - 3 : n3], self._y[n3 + 3 :], self._y[-3:]])
        else:  # hold v_0 from p_1, and u_{-1} past the horizon
            xg = np.concatenate([(p1 + dt * np.outer(np.arange(1, n), v0)).reshape(-1), u_prev])
            yg = np.zeros(self.m)
        self.qp.warm_start(xg, yg)
        x, y, status, iters = self.qp.solve()
        self._have = status == "solved"
        if self._have:
            self._x, self._y = x, y
        u = self.g_mat @ x + g
        p = np.vstack([p1, x[: n3 - 3].reshape(n - 1, 3)])
        return u.reshape(n, 3), p, status, iters


class _IpoptBackend:
    """The same QP as CasADi Opti + IPOPT, as the paper writes it: variables U, P (3 x N) with eq. 2 as equality
    constraints, parameters p_0, u_{-1} and the reference; the last solution shifted by a step as the guess.
    With ``tau_s`` (``vel_tau_s``) also V = v_1..v_N and the parameter v_0: p_{k+1} = p_k + dt v_k,
    v_{k+1} = v_k + dt/tau (u_k - v_k)."""

    def __init__(self, cfg: VelocityMpcConfig, v_max: float, tau_s: np.ndarray | None = None) -> None:
        n, dt = cfg.horizon_steps, cfg.dt_s
        self.n, self.dt, self.tau = n, dt, tau_s
        opti = ca.Opti()
        self.u, self.p = opti.variable(3, n), opti.variable(3, n)
        self.p0, self.u_prev, self.r = opti.parameter(3), opti.parameter(3), opti.parameter(3, n)
        if tau_s is None:
            opti.subject_to(self.p == ca.horzcat(self.p0, self.p[:, : n - 1]) + dt * self.u)  # eq. 2
        else:
            self.v0, self.v = opti.parameter(3), opti.variable(3, n)
            v_from = ca.horzcat(self.v0, self.v[:, : n - 1])  # v_0..v_{N-1}
            opti.subject_to(self.p == ca.horzcat(self.p0, self.p[:, : n - 1]) + dt * v_from)
            alpha = ca.DM(dt / np.asarray(tau_s, dtype=float)).reshape((3, 1))  # dt / tau per axis
            opti.subject_to(self.v == v_from + ca.repmat(alpha, 1, n) * (self.u - v_from))
        du = self.u - ca.horzcat(self.u_prev, self.u[:, : n - 1])
        smooth = ca.sumsqr(du) if cfg.smooth == "change" else ca.sumsqr(self.u)
        opti.minimize(cfg.w_pos * ca.sumsqr(self.p - self.r) + cfg.w_smooth * smooth)  # eq. 1
        opti.subject_to(opti.bounded(-v_max, self.u, v_max))  # eq. 3
        if cfg.a_max_mps2 is not None:
            rate = cfg.a_max_mps2 * dt
            opti.subject_to(opti.bounded(-rate, du, rate))
        opti.solver("ipopt", {"print_time": False, "record_time": True, "expand": True},
                    {"print_level": 0, "sb": "yes", "tol": cfg.ipopt_tol, "max_iter": cfg.ipopt_max_iter})
        self.opti = opti
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self.solver_wall_s = math.nan  # IPOPT's own wall time of the last solve (stats t_wall_total), without Opti's

    def reset(self) -> None:
        self._last = None

    def solve(self, p0: np.ndarray, v0: np.ndarray, u_prev: np.ndarray, r: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, str, int]:
        opti, n, dt = self.opti, self.n, self.dt
        if self._last is not None:
            u, p = self._last
            guess_u, guess_p = np.vstack([u[1:], u[-1:]]), np.vstack([p[1:], p[-1:] + dt * u[-1:]])
        else:
            guess_u = np.tile(u_prev, (n, 1))
            guess_p = p0 + dt * np.cumsum(guess_u, axis=0)
        if self.tau is not None:  # the guess's velocities v_1..v_N: its positions' differences, then its last command
            opti.set_initial(self.v, np.vstack([np.diff(guess_p, axis=0) / dt, guess_u[-1:]]).T)
            opti.set_value(self.v0, v0)
        opti.set_value(self.p0, p0)
        opti.set_value(self.u_prev, u_prev)
        opti.set_value(self.r, r.T)
        opti.set_initial(self.u, guess_u.T)
        opti.set_initial(self.p, guess_p.T)
        try:
            sol = opti.solve()
            value = sol.value
        except RuntimeError:  # IPOPT stopped short: its last iterate, under its status
            value = opti.debug.value
        stats = opti.stats()
        status = _IPOPT_SOLVED.get(str(stats.get("return_status", "")), "failed")
        u = np.asarray(value(self.u), dtype=float).reshape(3, -1).T
        p = np.asarray(value(self.p), dtype=float).reshape(3, -1).T
        self._last = (u, p) if status == "solved" else None
        self.solver_wall_s = float(stats.get("t_wall_total", math.nan))
        return u, p, status, int(stats.get("iter_count", 0))


# --- the controllers -----------------------------------------------------------------------------------------


class VelocityMpc:
    """The velocity MPC (Controller protocol; ``ControlOutput.vel_cmd_enu_mps`` is the command).

    ``x0`` ENU [p, v, roll, pitch, yaw]: it uses the position (and, after a reset, the velocity as u_{-1}; with
    ``vel_tau_s`` the velocity as v_0, at every tick or after a reset only, ``vel_initial``);
    ``dist_enu_n`` is checked and not used (the kinematic model has no forces).
    """

    name = "velocity_mpc"

    def __init__(self, model: VehicleModel, cfg: MpcConfig | None = None) -> None:
        self.model = model
        self.cfg = velocity_config(cfg)
        self.dt_s = self.cfg.dt_s
        self.horizon_steps = n = self.cfg.horizon_steps
        self.v_max = _checked_v_max(self.cfg, model)
        self.vel_tau_s = tau = _checked_tau(self.cfg)  # per axis (3,), None: eq. 2
        self._hover = _Hover(model, self.cfg, self.dt_s)
        self._backend: _OsqpBackend | _OsqpLagBackend | _IpoptBackend
        if self.cfg.qp_solver == "ipopt":
            self._backend = _IpoptBackend(self.cfg, self.v_max, tau)
        elif tau is None:
            self._backend = _OsqpBackend(self.cfg, self.v_max)
        else:
            self._backend = _OsqpLagBackend(self.cfg, self.v_max, tau)
        self._grid_s = self.dt_s * np.arange(n + 1)
        self._u_prev: np.ndarray | None = None  # the last command output, u_{-1} of the next tick
        self._v_model: np.ndarray | None = None  # vel_initial "model": v_1 of the last tick's prediction

    def reset(self) -> None:
        """Forget the last command, the warm start and the held yaw."""
        self._u_prev = None
        self._v_model = None
        self._backend.reset()
        self._hover.yaw.reset()

    @property
    def last_command(self) -> np.ndarray | None:
        """u_{-1} of the next tick (ENU, m/s): the last command output, None after a reset."""
        return None if self._u_prev is None else self._u_prev.copy()

    def set_last_command(self, vel_cmd_enu_mps: np.ndarray) -> None:
        """Tell the controller what was sent last when it was not its own command (a fallback's, another
        controller's before a switch): the smoothness term and the change bound start from it. Clipped to the box."""
        v = self.v_max
        self._u_prev = np.minimum(np.maximum(check_vector("vel_cmd_enu_mps", vel_cmd_enu_mps, 3), -v), v)

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        x0 = _checked(self, x0, dist_enu_n, ref)
        t_start = time.perf_counter()
        n, v = self.horizon_steps, self.v_max
        p0 = x0[MODEL_STATE.pos].copy()
        u_prev = np.clip(x0[MODEL_STATE.vel], -v, v) if self._u_prev is None else self._u_prev
        v0 = self._initial_velocity(x0)
        u, p, status, iters = self._backend.solve(p0, v0, u_prev, ref.pos_enu_m[1 : n + 1])
        solve_time = time.perf_counter() - t_start
        ok = status in self.cfg.accepted_statuses and bool(np.all(np.isfinite(u)) and np.all(np.isfinite(p)))
        cmd = np.minimum(np.maximum(u[0], -v), v) if ok else u_prev.copy()  # a failed tick holds the last command
        self._u_prev = cmd
        if self.vel_tau_s is not None:  # the model's velocity one step on, under the command that goes out
            self._v_model = v0 + (self.dt_s / self.vel_tau_s) * (cmd - v0)
        return ControlOutput(
            att_cmd_rad=self._hover.attitude(x0, ref),
            thrust_n=self._hover.thrust_n,
            thrust_norm=self._hover.thrust_norm,
            predicted_pos_enu_m=np.vstack([p0, p]),
            predicted_inputs=u,  # the velocity plan (N, 3), ENU m/s
            status=status,
            solver_iterations=iters,
            solve_time_s=solve_time,
            controller=self.name,
            info=self._info(),
            vel_cmd_enu_mps=cmd,
        )

    def _initial_velocity(self, x0: np.ndarray) -> np.ndarray:
        """v_0 of the first-order response (``vel_tau_s``): the estimate's velocity, or with ``vel_initial:
        "model"`` the model's own from the last tick (the estimate's after a reset). Unused by eq. 2."""
        if self.cfg.vel_initial == "model" and self._v_model is not None:
            return self._v_model.copy()
        return x0[MODEL_STATE.vel].copy()

    def _info(self) -> dict[str, float | int | str | bool]:
        info: dict[str, float | int | str | bool] = {"qp_solver": self.cfg.qp_solver}
        if isinstance(self._backend, _IpoptBackend):
            info["ipopt_wall_s"] = self._backend.solver_wall_s
        return info


class FeedforwardVelocity:
    """The paper's "No MPC": the reference velocity at the instant planned for, clipped to the box; no feedback.

    The plan (``predicted_inputs``) is the clipped reference velocity over the horizon, the prediction its
    integral from the measured position.
    """

    name = "feedforward"

    def __init__(self, model: VehicleModel, cfg: MpcConfig | None = None) -> None:
        self.model = model
        self.cfg = velocity_config(cfg)
        self.dt_s = self.cfg.dt_s
        self.horizon_steps = self.cfg.horizon_steps
        self.v_max = _checked_v_max(self.cfg, model)
        self._hover = _Hover(model, self.cfg, self.dt_s)
        self._grid_s = self.dt_s * np.arange(self.horizon_steps + 1)

    def reset(self) -> None:
        self._hover.yaw.reset()

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        x0 = _checked(self, x0, dist_enu_n, ref)
        t_start = time.perf_counter()
        n, v = self.horizon_steps, self.v_max
        u = np.clip(ref.vel_enu_mps[:n], -v, v)
        p0 = x0[MODEL_STATE.pos]
        pred = np.vstack([p0, p0 + self.dt_s * np.cumsum(u, axis=0)])
        return ControlOutput(
            att_cmd_rad=self._hover.attitude(x0, ref),
            thrust_n=self._hover.thrust_n,
            thrust_norm=self._hover.thrust_norm,
            predicted_pos_enu_m=pred,
            predicted_inputs=u,
            status="solved",
            solver_iterations=0,
            solve_time_s=time.perf_counter() - t_start,
            controller=self.name,
            vel_cmd_enu_mps=u[0].copy(),
        )


# --- the kinematic closed loop -------------------------------------------------------------------------------


@dataclass
class KinematicResult:
    """A kinematic flight: times, positions, the reference there and the commands (n ticks)."""

    t_s: np.ndarray
    pos_enu_m: np.ndarray
    ref_pos_enu_m: np.ndarray
    vel_cmd_enu_mps: np.ndarray
    outputs: list[ControlOutput] = field(default_factory=list)

    def errors_m(self, after_s: float = 0.0) -> np.ndarray:
        return np.linalg.norm(self.pos_enu_m - self.ref_pos_enu_m, axis=1)[self.t_s >= after_s]

    def rmse_m(self, after_s: float = 0.0) -> float:
        return float(np.sqrt(np.mean(self.errors_m(after_s) ** 2)))


def fly_kinematic(ctrl: VelocityMpc | FeedforwardVelocity, ref_fn: ReferenceFn, p0_enu_m: np.ndarray,
                  duration_s: float, yaw_rad: float | None = None,
                  vehicle_tau_s: float | np.ndarray | None = None) -> KinematicResult:
    """Fly ``ctrl`` on eq. 2 itself: each tick p += dt u with u the command (the vehicle's velocity is the last
    command). The error left is the controller's: its weights, look-ahead and box against the reference.

    ``vehicle_tau_s`` (s, one or per ENU axis): the vehicle's velocity answers the command as a first-order lag
    instead (p += dt v, then v += dt/tau (u - v), the ``vel_tau_s`` model; tau >= dt), a velocity loop below the
    commands."""
    dt, n = ctrl.dt_s, ctrl.horizon_steps
    alpha = None
    if vehicle_tau_s is not None:
        tau = np.broadcast_to(np.asarray(vehicle_tau_s, dtype=float), (3,))
        if not np.all(tau >= dt - 1e-12):
            raise ValueError(f"vehicle_tau_s: {vehicle_tau_s} s must be at least a step ({dt} s)")
        alpha = dt / tau
    ticks = round(duration_s / dt)
    p = np.asarray(p0_enu_m, dtype=float).copy()
    vel = np.zeros(3)
    ctrl.reset()
    t_out, pos, ref_pos, cmds, outs = [], [], [], [], []
    for k in range(ticks):
        t = k * dt
        win = window(ref_fn, t, dt, n, yaw_rad)
        out = ctrl.solve(np.concatenate([p, vel, np.zeros(3)]), np.zeros(3), win)
        t_out.append(t)
        pos.append(p.copy())
        ref_pos.append(win.pos_enu_m[0])
        cmd = np.asarray(out.vel_cmd_enu_mps, dtype=float)
        cmds.append(cmd)
        outs.append(out)
        if alpha is None:
            vel = cmd
            p = p + dt * vel
        else:
            p = p + dt * vel
            vel = vel + alpha * (cmd - vel)
    return KinematicResult(np.array(t_out), np.array(pos), np.array(ref_pos), np.array(cmds), outs)


def velocity_mpc_config(mission: Mission, *, lockstep: bool = False, capped: bool = True) -> VelocityMpcConfig:
    """The velocity kinds' flight configuration: the shared one (rate, look-ahead, budget) with the mission's
    ``velocity_mpc`` block (unset fields: the paper's best)."""
    del capped  # no real-time iteration cap of their own: the budget's time limit stops OSQP
    kind = mission.controller.type if mission.controller.type in ("velocity_mpc", "feedforward") else "velocity_mpc"
    fields = {f.name for f in dataclasses.fields(VelocityMpcConfig)}
    given = {k: v for k, v in mission.controller.velocity_mpc.model_dump().items() if v is not None and k in fields}
    return dataclasses.replace(velocity_config(base_config(mission, kind, lockstep=lockstep)), **given)


register(ControllerKind(
    name="velocity_mpc", factory=VelocityMpc, sends="velocity", config=velocity_mpc_config,
    summary="seed 003's velocity MPC: kinematic model, position + smoothness cost, velocity box; OSQP or IPOPT",
))
register(ControllerKind(
    name="feedforward", factory=FeedforwardVelocity, sends="velocity", config=velocity_mpc_config,
    summary="seed 003's 'No MPC': the reference velocity, clipped to the box",
))
