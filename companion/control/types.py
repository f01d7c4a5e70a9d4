"""Controller-agnostic types shared by the LMPC, the NMPC and the fallback chain.

Frames: world ENU, body FLU, Euler Z-Y-X [roll, pitch, yaw] in rad. State vectors handed to a controller are
``x0 = [p_enu_m(3), v_enu_mps(3), roll, pitch, yaw]``.

Config types are pydantic dataclasses so that a YAML block or a typo'd value fails with the field's name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from pydantic import Field, ValidationInfo, field_validator
from pydantic.dataclasses import dataclass as pydantic_dataclass

from companion.model.vehicle_model import VehicleModel
from flightcore.strict import STRICT_CONFIG

PositiveTriple = tuple[float, float, float]


def _non_negative(name: str, values: tuple[float, ...]) -> tuple[float, ...]:
    if any(not np.isfinite(v) or v < 0.0 for v in values):
        raise ValueError(f"{name}: weights must be finite and >= 0, got {values}")
    return values


@pydantic_dataclass(frozen=True, config=STRICT_CONFIG)
class MpcWeights:
    """Diagonal tracking weights of eq. 7 (SI units: m, m/s, rad, N).

    ``terminal`` is ``"dare"`` (P solves the discrete Riccati equation of the same (A, B, Q, R), the
    infinite-horizon cost-to-go of the unconstrained problem) or a positive scale of Q.
    """

    q_pos: PositiveTriple = (40.0, 40.0, 60.0)
    q_vel: PositiveTriple = (4.0, 4.0, 6.0)
    q_att: tuple[float, float] = (1.0, 1.0)
    r_att: tuple[float, float] = (10.0, 10.0)
    r_thrust: float = Field(default=0.02, gt=0.0)
    terminal: Literal["dare"] | float = "dare"

    @field_validator("q_pos", "q_vel", "q_att")
    @classmethod
    def _q_ok(cls, v: tuple[float, ...], info: ValidationInfo) -> tuple[float, ...]:
        return _non_negative(info.field_name, v)

    @field_validator("r_att")
    @classmethod
    def _r_ok(cls, v: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
        if any(not np.isfinite(c) or c <= 0.0 for c in v):
            raise ValueError(f"{info.field_name}: input weights must be finite and > 0 (R must be positive)")
        return v

    @field_validator("terminal")
    @classmethod
    def _terminal_ok(cls, v: str | float) -> str | float:
        if not isinstance(v, str) and (not np.isfinite(v) or v < 0.0):
            raise ValueError(f"terminal: a scale of Q must be finite and >= 0, got {v}")
        return v

    @property
    def q_diag(self) -> np.ndarray:
        """Q over the 8 states [p(3), v(3), roll_hf, pitch_hf]."""
        return np.array([*self.q_pos, *self.q_vel, *self.q_att], dtype=float)

    @property
    def r_diag(self) -> np.ndarray:
        """R over the 3 inputs [roll_cmd_hf, pitch_cmd_hf, thrust_n]."""
        return np.array([*self.r_att, self.r_thrust], dtype=float)


@pydantic_dataclass(frozen=True, config=STRICT_CONFIG)
class QpSettings:
    """OSQP settings; the same object configures the LMPC and the NMPC's RTI QP so they compare fairly.

    Defaults were tuned on the warm-started LMPC along a Lissajous and a 4 m step (bench/bench_lmpc.py):
    with rho 0.2 and little over-relaxation (alpha 1.2) the warm-started QP converges in a median of 5
    iterations at eps 1e-4 (with OSQP's alpha 1.6, ~18). OSQP's termination test (residual and duality-gap
    norms over every vector) costs about twice an ADMM step of these QPs, so it runs only every
    ``check_termination``-th iteration, and a later check only ever iterates more (never a looser answer: the
    stopping test and eps are the same). The LMPC's warm-started QP needs 5 iterations, the NMPC's 6: every
    5th iteration suits the LMPC, the default controller (checking every 6th cost it ~6 %: N=70 median
    0.46-0.49 ms against 0.50-0.53 on a quiet machine, bench/bench_lmpc.py), while the NMPC then ran 10
    with OSQP's own scaling (~15 % longer than with 6, at the same RMSE to 1 %; see ``scaling``: now 5).

    ``scaling`` (Ruiz equilibration passes) stays OSQP's 10. OSQP would rerun them on every matrix update, i.e.
    every NMPC solve (half its solve time), so the NMPC computes the same passes once at set-up and hands OSQP the
    scaled QP (``nmpc_qp.RtiQp.setup``); its warm-started QP then converges at the first check (5 iterations).
    Fewer passes were measured with OSQP's own scaling (checking every 5th iteration) and depend on the problem.
    With 3-4 passes the NMPC's QP on the default airframe converged at the first check (5 ADMM iterations
    instead of 10), but the LMPC along bench/bench_lmpc.py's Lissajous needed a median of 10 instead of 5
    (4 passes) or a p99 of 61 instead of 15 (3 passes), and the saturated NMPC of tests/companion/test_nmpc.py solved
    31 of 40 QPs instead of 39 (4 passes).

    Worst case (an infeasible LMPC QP ran 4000 iterations, ~200 ms): ``max_iter`` is the deterministic cap,
    about twice the worst iteration count of feasible solves along the benchmarks' step with the tilt limit
    active (~450). In real time ``time_limit_s="budget"`` (what ``control.config`` flies with) also stops
    OSQP at the controller's solve budget (``MpcConfig.solve_budget_s``): a solve that long is rejected by
    the fallback chain anyway, iterating on only delays the fallback. Off by default, so that a controller
    built directly (tests, benchmarks, lockstep) computes the same whatever else loads the machine.
    """

    eps_abs: float = Field(default=1e-4, gt=0.0)
    eps_rel: float = Field(default=1e-4, gt=0.0)
    max_iter: int = Field(default=1000, ge=1)
    warm_start: bool = True
    polish: bool = False
    check_termination: int = Field(default=5, ge=1)
    check_dualgap: bool = Field(default=True, description="OSQP 1.x's duality-gap test on top of the residuals")
    adaptive_rho: bool = True
    # OSQP's default (0) picks the interval from the measured setup time: iteration counts, and the solution at
    # a cap, then depend on how loaded the machine is. A fixed interval keeps a lockstep flight deterministic.
    adaptive_rho_interval: int = Field(default=25, ge=1, description="ADMM iterations between rho updates")
    scaling: int = Field(default=10, ge=0, le=100, description="OSQP's Ruiz equilibration iterations (0 = none)")
    rho: float = Field(default=0.2, gt=0.0)
    alpha: float = Field(default=1.2, gt=0.0, lt=2.0, description="ADMM over-relaxation")
    time_limit_s: float | Literal["budget"] = Field(
        default=0.0, description='OSQP wall time limit (s); "budget" = the solve budget, 0 = none'
    )

    @field_validator("time_limit_s")
    @classmethod
    def _time_limit_ok(cls, v: float | str) -> float | str:
        if not isinstance(v, str) and (not np.isfinite(v) or v < 0.0):
            raise ValueError(f'time_limit_s: must be "budget" or a finite time >= 0 s, got {v}')
        return v

    def osqp_kwargs(self, budget_s: float = 0.0) -> dict:
        """OSQP's keyword settings; ``budget_s`` resolves a "budget" time limit (0 or inf = none)."""
        kw: dict = {
            "eps_abs": self.eps_abs,
            "eps_rel": self.eps_rel,
            "max_iter": self.max_iter,
            "warm_starting": self.warm_start,
            "polishing": self.polish,
            "check_termination": self.check_termination,
            "check_dualgap": self.check_dualgap,
            "adaptive_rho": self.adaptive_rho,
            "adaptive_rho_interval": self.adaptive_rho_interval,
            "scaling": self.scaling,
            "rho": self.rho,
            "alpha": self.alpha,
            "verbose": False,
        }
        limit = budget_s if self.time_limit_s == "budget" else float(self.time_limit_s)
        if 0.0 < limit < math.inf:  # lockstep's budget is infinite: max_iter bounds the solve there
            kw["time_limit"] = limit
        return kw


@pydantic_dataclass(frozen=True, config=STRICT_CONFIG)
class MpcConfig:
    """Meta-parameters of a trajectory MPC (paper defaults for the LMPC: 40 Hz, 70 steps).

    ``reference_mode``: ``"position"`` is the paper's implementation (only the position reference, every
    other reference at hover); ``"full"`` adds the reference velocity and the attitude/thrust feed-forward
    that produce the reference acceleration. Both compensate the disturbance estimate in the hover input,
    so both are offset-free in hover. ``"full"`` is the default: it tracks a moving reference without the
    lag of the position-only form (see tests/companion/test_lmpc.py and bench/bench_lmpc.py).

    ``trim_correction`` (LMPC only): hold in eq. 8's r the EKF disturbance plus the hover linearisation's
    residual at each reference trim. The paper leaves that residual to the EKF, but an EKF built on eq. 1
    cannot see it: without it, holding against a 1.2 N side and 0.5 N vertical disturbance leaves a 2.5 mm
    offset, and the Lissajous (2) RMSE is ~4 mm instead of ~0.1 mm (tests/companion/test_lmpc.py, bench/bench_lmpc.py).

    Limits left as ``None`` come from the vehicle model's ``limits``; values given here may only tighten them.

    ``capped_min_iter`` / ``capped_prim_res_max`` (LMPC): a solve that OSQP stopped at ``max_iter`` or its time
    limit (or called "solved_inaccurate" there) after at least ``capped_min_iter`` warm-started iterations, with
    a primal residual (dynamics and limit violation, m, m/s, rad, N) of at most ``capped_prim_res_max``, is a
    valid plan: status ``"solved_capped"``. On tilt-saturated QPs OSQP's last digits of eps 1e-4 take
    thousands of iterations while the first input has long settled: replaying PX4 SIH's Lissajous (2) capped
    at 200 iterations, every such iterate's first command was within 7 mrad (0.4 deg) of the exact optimum
    (OSQP's own "solved" at eps 1e-4: 1.5 mrad), far closer than the fallback's stale plan or LQR hover.
    The commands are clipped to the limits whatever the plan (``commands.command_from_plan_input``).

    ``soft_l1`` / ``soft_l2`` (LMPC): the state limits (speed box, tilt octagon) are soft, the inputs' hard. A
    violation v (m/s, rad) at a stage costs ``soft_l1 v + soft_l2 v^2 / 2``, so the QP is never infeasible (at
    the speed limit with the tilt still accelerating, the hard one was). The L1 term is exact below multipliers
    of ``soft_l1``: the solution is then the hard one. A speed row's multiplier grows with the distance to the
    reference (~2.6e4 for one 130 m away at a 2 m/s box), and there the quadratic term holds the violation to
    (multiplier - soft_l1) / soft_l2, 2.5 cm/s. A larger ``soft_l1`` with the usual small quadratic (1e5 and 1e4)
    would be exact there, but ADMM builds a violated row's multiplier up to the penalty's slope, so where a slack
    must be active (low drag, both horizontal axes at the limit and tilted on: a 2.5 % violation) OSQP did not
    converge in 3 x 200 000 iterations, and with 1e3 / 1e6 in 42 000 (then 5 a tick); the bounds are relaxed
    so that this stays rare (``lmpc._Constraints.state_upper``).
    ``lmpc_rho``: see ``lmpc._QpBase``.
    """

    rate_hz: float = Field(default=40.0, gt=0.0, le=1000.0)
    horizon_steps: int = Field(default=70, ge=1, le=500)
    weights: MpcWeights = field(default_factory=MpcWeights)
    qp: QpSettings = field(default_factory=QpSettings)
    reference_mode: Literal["position", "full"] = "full"
    max_tilt_rad: float | None = Field(default=None, gt=0.0, lt=1.5)
    min_thrust_n: float | None = Field(default=None, ge=0.0)
    max_thrust_n: float | None = Field(default=None, gt=0.0)
    max_speed_mps: float | None = Field(default=None, gt=0.0)
    trim_correction: bool = True
    yaw_rate_max_radps: float = Field(default=1.0, gt=0.0)
    # inf: no budget (lockstep, ``control.config``), the one infinite setting; NaN still fails ge=0
    solve_budget_fraction: float = Field(
        default=0.6, ge=0.0, allow_inf_nan=True,
        description="solve time allowed as a fraction of the sample time (paper: 60 %)",
    )
    accepted_statuses: tuple[str, ...] = ("solved", "solved_capped")
    capped_min_iter: int = Field(
        default=100, ge=1, description="ADMM iterations before a capped LMPC iterate may count as solved_capped"
    )
    capped_prim_res_max: float = Field(
        default=1e-2, ge=0.0, description="largest primal residual of an accepted capped LMPC iterate (0 = never)"
    )
    soft_l1: float = Field(
        default=1e3, gt=0.0, description="LMPC: L1 penalty per stage on a state-limit violation (m/s, rad)"
    )
    soft_l2: float = Field(
        default=1e6, ge=0.0, description="LMPC: quadratic penalty per stage on the same violation, (m/s, rad)^2"
    )
    qp_solver: Literal["auto", "osqp", "hpipm", "osqp+hpipm"] = Field(
        default="auto",
        description="QP method: OSQP (ADMM), HPIPM (interior point on the stages), OSQP handing over to HPIPM when"
        " it does not converge quickly, or auto (the NMPC: osqp+hpipm when HPIPM builds here; the LMPC: OSQP):"
        " docs/qp_backends.md",
    )
    lmpc_rho: Literal["auto", "duals", "osqp"] = Field(
        default="auto",
        description="LMPC: rho set per solve from the tilt multipliers, OSQP's adaptive rho, or auto (duals for the"
        " sparse form, OSQP's for the condensed)",
    )

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def solve_budget_s(self) -> float:
        return self.solve_budget_fraction * self.dt_s

    def osqp_kwargs(self) -> dict:
        """This controller's OSQP settings (``qp``, its "budget" time limit resolved to ``solve_budget_s``)."""
        return self.qp.osqp_kwargs(self.solve_budget_s)

    def limits(self, model: VehicleModel) -> ResolvedLimits:
        """Merge with the model's limits; a config limit looser than the vehicle's is an error."""
        lim = model.limits
        tilt = lim.max_tilt_rad if self.max_tilt_rad is None else self.max_tilt_rad
        if tilt > lim.max_tilt_rad:
            raise ValueError(f"max_tilt_rad: {tilt} exceeds the vehicle model's limit {lim.max_tilt_rad}")
        t_max_vehicle = min(lim.max_thrust_n, model.max_thrust_full_n)
        t_max = t_max_vehicle if self.max_thrust_n is None else self.max_thrust_n
        if t_max > t_max_vehicle + 1e-9:
            raise ValueError(f"max_thrust_n: {t_max} N exceeds the vehicle model's {t_max_vehicle:.3f} N")
        t_min = lim.min_thrust_n if self.min_thrust_n is None else max(self.min_thrust_n, lim.min_thrust_n)
        weight_n = model.mass_kg * 9.80665
        if not t_min < weight_n < t_max:
            raise ValueError(f"min_thrust_n/max_thrust_n: [{t_min}, {t_max}] N excludes the weight {weight_n:.3f} N")
        speed = lim.max_speed_mps if self.max_speed_mps is None else min(self.max_speed_mps, lim.max_speed_mps)
        return ResolvedLimits(max_tilt_rad=tilt, min_thrust_n=t_min, max_thrust_n=t_max, max_speed_mps=speed)


@dataclass(frozen=True)
class ResolvedLimits:
    max_tilt_rad: float
    min_thrust_n: float
    max_thrust_n: float
    max_speed_mps: float


def _as_array(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"ReferenceWindow.{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"ReferenceWindow.{name}: contains non-finite values")
    return arr


@dataclass
class ReferenceWindow:
    """The reference over the horizon, sampled at the controller's dt: N + 1 points starting at now.

    ``yaw_rad`` may be None: the yaw commander then holds the yaw it found at the first solve.
    """

    t_s: np.ndarray
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    acc_enu_mps2: np.ndarray
    yaw_rad: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"ReferenceWindow.t_s: expected a 1-D array of N + 1 >= 2 times, got shape {t.shape}")
        n1 = t.size
        self.t_s = _as_array("t_s", t, (n1,))
        if np.any(np.diff(self.t_s) <= 0.0):
            raise ValueError("ReferenceWindow.t_s: times must be strictly increasing")
        self.pos_enu_m = _as_array("pos_enu_m", self.pos_enu_m, (n1, 3))
        self.vel_enu_mps = _as_array("vel_enu_mps", self.vel_enu_mps, (n1, 3))
        self.acc_enu_mps2 = _as_array("acc_enu_mps2", self.acc_enu_mps2, (n1, 3))
        if self.yaw_rad is not None:
            self.yaw_rad = _as_array("yaw_rad", self.yaw_rad, (n1,))

    @property
    def steps(self) -> int:
        return self.t_s.size - 1

    @classmethod
    def hover(
        cls, pos_enu_m: np.ndarray, steps: int, dt_s: float, t0_s: float = 0.0, yaw_rad: float | None = None
    ) -> ReferenceWindow:
        """A constant-position window (hover at a point)."""
        t = t0_s + dt_s * np.arange(steps + 1)
        pos = np.tile(np.asarray(pos_enu_m, dtype=float).reshape(1, 3), (steps + 1, 1))
        zeros = np.zeros_like(pos)
        yaw = None if yaw_rad is None else np.full(steps + 1, float(yaw_rad))
        return cls(t_s=t, pos_enu_m=pos, vel_enu_mps=zeros, acc_enu_mps2=zeros.copy(), yaw_rad=yaw)


@dataclass
class ControlOutput:
    """One controller tick's result, ready for SET_ATTITUDE_TARGET after the link's ENU -> NED conversion.

    ``att_cmd_rad`` is [roll, pitch, yaw] in the world (ENU) Euler sense, i.e. after eq. 3's back-rotation;
    ``thrust_n`` is after eq. 9's tilt compensation and clipped to the limits; ``thrust_norm`` the autopilot's
    0..1 value from the model's thrust map. ``predicted_inputs`` (N, 3) is the plan in the heading-free,
    pre-compensation form [roll_cmd_hf, pitch_cmd_hf, thrust_z_n] that every controller fills the same way,
    so the fallback chain can replay it whatever produced it. ``solve_time_s`` is wall time around the
    solver including its data update. ``info`` holds controller-specific diagnostics (the NMPC's SQP
    iteration count and final KKT residual), empty when a controller has none. ``vel_cmd_enu_mps`` (3,) is
    the velocity command (ENU, m/s) of a kind registered with ``sends="velocity"`` (issue 18), None otherwise;
    such a kind still fills the attitude fields with a level hover, so they are never garbage.
    """

    att_cmd_rad: np.ndarray
    thrust_n: float
    thrust_norm: float
    predicted_pos_enu_m: np.ndarray
    predicted_inputs: np.ndarray
    status: str
    solver_iterations: int
    solve_time_s: float
    fallback_level: int = 0
    fallback_reason: str = ""
    controller: str = ""
    info: dict[str, float | int | str | bool] = field(default_factory=dict)
    vel_cmd_enu_mps: np.ndarray | None = None

    @property
    def is_finite(self) -> bool:
        return bool(
            np.all(np.isfinite(self.att_cmd_rad)) and np.isfinite(self.thrust_n) and np.isfinite(self.thrust_norm)
        )


class Controller(Protocol):
    """What the flight loop (through the fallback chain), the recipe's budget and the benchmarks need from a
    trajectory controller. A kind is registered in ``companion.control.registry``; docs/controllers.md and
    ``companion/control/template.py`` show one end to end.

    Set-up: the kind's factory, ``(model: VehicleModel, cfg: MpcConfig) -> Controller`` (the LMPC's and NMPC's
    ``__init__``), does everything that does not change per tick. ``name`` is the registered kind's name,
    ``dt_s`` (``cfg.dt_s``) the period the caller ticks at and samples the reference at, ``horizon_steps`` N.

    ``solve(x0, dist_enu_n, ref)``, once per tick:

    * in: ``x0`` the estimate [p_enu_m(3), v_enu_mps(3), roll, pitch, yaw] (the EKF's, predicted to the instant
      the command acts), ``dist_enu_n`` the EKF's external force (N), held over the horizon, and ``ref`` the
      ReferenceWindow: at least N + 1 points at ``t_s[0] + k dt_s``. Time enters only as ``ref.t_s`` (mission
      seconds, ``t_s[0]`` the instant planned for); the wall clock only times the solve. Input that breaks this
      (shape, non-finite, another grid) raises ValueError or TypeError (``mpc_common.check_vector``,
      ``check_reference``); the fallback chain catches any exception.
    * out: a ControlOutput with ``controller = name``: the command (world Euler attitude; thrust in N within
      ``cfg.limits(model)`` and its normalised value by the model's thrust map), the predicted positions
      (N + 1, 3), the plan ``predicted_inputs`` (N, 3) in the heading-free form [roll_cmd_hf, pitch_cmd_hf,
      thrust_z_n], ``status`` (in ``cfg.accepted_statuses``, "solved" or "solved_capped", when the command may
      fly), the solver's iterations, ``solve_time_s`` (wall time around the solver and its data update) and
      ``info`` (diagnostics; not logged).
    * every call is a tick, accepted or not, so that a ``PlanReplay`` shifted plan stays aligned with time.

    The fallback chain (``fallback.FallbackChain``, around every flown controller) rejects a tick on an exception,
    a status not in ``cfg.accepted_statuses``, a non-finite command or plan, ``solve_time_s`` over
    ``cfg.solve_budget_s`` or a command outside the limits, and then flies the last accepted plan shifted by the
    ticks since, an LQR hover from ``cfg.weights`` on the hover model (8 states, 3 inputs), or a level hover.
    Hence a controller's configuration is an MpcConfig and its plan has that form.

    ``reset()`` forgets what carries over between ticks (warm start, last plan, held yaw): it is called when the
    controller takes over (the flight's start, every ``auto`` switch) and when the mission resumes after a fault.
    Between ticks a controller warm-starts itself from its last solution. A kind registered with
    ``warm_start=True`` (the NMPC) also has ``warm_start(states, inputs, dt_s=, yaw_cmd_rad=)``, called after
    ``reset()`` at an ``auto`` switch with the other controller's ``PlanReplay.shifted_plan``.

    Statistics: per tick in the ControlOutput (status, iterations, solve time; the chain adds the fallback level
    and reason) to ``/companion/control``; the chain counts its levels (``FallbackChain.counts``), the flight loop
    deadline misses and fallbacks, the selection the NMPC's budget overruns in real time.
    """

    name: str
    dt_s: float
    horizon_steps: int

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        """x0 = [p(3), v(3), roll, pitch, yaw] ENU; dist_enu_n the EKF force (N), held over the horizon."""
        ...

    def reset(self) -> None:
        """Forget warm starts, the last plan and the held yaw (a new controller takes over, a resume)."""
        ...


class PlanReplay:
    """What the LMPC and the NMPC share: their last accepted plan (for the fallback's shifted-plan replay and
    for warm starts) and in-place OSQP settings. Needs ``_plan``, ``_tick``, ``_plan_tick`` and ``_qp``."""

    _plan: np.ndarray | None
    _tick: int
    _plan_tick: int
    _qp: object

    def update_qp_settings(self, **osqp_settings: float | int | bool) -> None:
        """Change OSQP settings in place (e.g. ``max_iter``, ``time_limit``) without rebuilding the QP."""
        self._qp.prob.update_settings(**osqp_settings)

    def shifted_plan(self, ticks_since: int | None = None) -> np.ndarray | None:
        """Remaining inputs [roll_cmd_hf, pitch_cmd_hf, thrust_z_n] of the last accepted plan, advanced by the
        ticks since it was computed (default: the solves since then); None once it has run out."""
        if self._plan is None:
            return None
        k = self._tick - self._plan_tick if ticks_since is None else int(ticks_since)
        if k < 0 or k >= self._plan.shape[0]:
            return None
        return self._plan[k:]
