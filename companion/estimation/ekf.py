"""Extended-state EKF disturbance observer (eq. 2 of the LMPC/NMPC paper) in world ENU / body FLU.

State ``[p_enu_m(3), v_enu_mps(3), roll, pitch, yaw (rad), d_enu_n(3)]`` (12, ``state_layout.EKF_STATE``).
The process model is eq. 1 (``companion.model.symbolic``, RK4 with its exact CasADi Jacobians) driven by the
attitude and thrust the companion last commanded; the disturbance force is a random walk ("slowly varying"),
so whatever eq. 1 does not explain (wind, mass and drag mismatch, thrust-map error) ends up in ``d``, which the
MPCs hold constant.
Measurements: position (mocap), world-frame velocity (the link's), Euler angles (IMU). filterpy's
``ExtendedKalmanFilter`` holds x and P; its prediction (F P F^T + Q) and Joseph-form update run as compiled
CasADi kernels with the same arithmetic (to rounding; tests/companion/test_ekf.py compares them with filterpy's),
because a flight does ~10k substeps and ~5k updates, where filterpy's numpy calls cost ~20x their arithmetic.

Time handling, the choices a flight needs:

* Irregular samples: every event carries its own stamp; the filter integrates to it in substeps of at most
  ``max_substep_s``. Missing messages just mean longer predictions (covariance grows).
* Inputs stamped in the future (the setpoint takes effect after the computation delay) are queued and
  switched in when the filter's clock passes their stamp, so they never push the clock ahead of the sensors.
* Looking ahead without moving the clock: ``predicted(t_s)`` is the estimate carried to ``t_s`` through the
  queued commands on a copy. On a delayed link the controller reads "now" and "when my command acts" from it
  while the filter stays at its newest measurement, so the delayed ones still arrive in order.
* Late messages (stamp older than the filter's clock) within ``max_lateness_s`` are fused exactly: the filter
  keeps a short history of events with the state just before each, rolls back to the last one not later than
  the late stamp, and re-runs the events in time order with the late one inserted (re-filtering, cost grows
  with the lateness). Older ones, or ones before the history starts, are dropped and counted.
* Outliers: a measurement whose normalised innovation squared exceeds ``gate_nis`` is rejected and counted;
  ``max_consecutive_rejects`` in a row of the same sensor mean the filter, not the sensor, is wrong (e.g. a
  mocap re-origin), so that block of the state is re-initialised on the measurement and counted as a reset.
* Command steps: eq. 1 takes a command as acting at once, the vehicle follows it through its motor lag and,
  in agile flight, a rate-limited attitude loop. Each step's size enters the input's uncertainty and decays
  with ``input_lag_s``, mapped into the state through the input Jacobian (a coloured input error as its
  equivalent white density), so the filter is as unsure as the vehicle is late, instead of gating every sensor
  out after a bang-bang manoeuvre and calling it divergence.
* Yaw: the state's yaw is continuous (it may pass ±pi and keep going); measured yaw (wrapped) is compared
  through the wrapped residual, and the commanded yaw is unwrapped against the state's yaw.
* Non-finite inputs are rejected and counted; estimates are never NaN; P is kept symmetric positive definite.
* On the ground ``d`` would absorb the ground's support of whatever thrust is commanded, so the flight loop
  never feeds it a thrust the vehicle is not producing: until lift-off the input is the ground-held one (level,
  the weight; ``companion.flight.inputs``). ``reset_disturbance()`` forgets ``d`` for a caller that fed one
  anyway. Before the first ``set_input`` the filter assumes a level hover.
"""

from __future__ import annotations

import bisect
import copy
import functools
import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass
from scipy.linalg import lapack

from companion.model import state_layout, symbolic
from companion.model.state_layout import EKF_STATE, MODEL_INPUT, MODEL_STATE
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel
from flightcore import codegen
from flightcore.frames import wrap_pi
from flightcore.strict import STRICT_CONFIG

DIM_X = EKF_STATE.size

# Upper bound on RK4 substeps in one prediction: max_gap_s / max_substep_s is validated against it.
_MAX_SUBSTEPS = 20000
# Queued future commands kept at most (a flood from a misbehaving caller must not grow without bound).
_MAX_PENDING = 64


@pydantic_dataclass(frozen=True, config=STRICT_CONFIG)
class EkfConfig:
    """Noise, gating and timing of the observer; defaults tuned for mocap/flow/IMU rates of the paper's quad.

    Process noises are continuous-time white-noise densities (the discrete covariance grows with dt).
    ``q_dist`` against ``q_vel`` sets the disturbance bandwidth: with the defaults and 2 mm / 0.05 m/s /
    0.5 deg sensors at 100 / 50 / 100 Hz a step in d is followed (0.5 s mean within 10 %) in ~2.5 s, and the
    estimate's noise is ~0.02 N rms; a larger ``q_dist`` is faster and noisier.
    """

    q_pos_m_per_sqrt_s: float = Field(default=0.002, gt=0.0, description="unmodelled position kinematics")
    q_vel_mps_per_sqrt_s: float = Field(default=0.04, gt=0.0, description="unmodelled acceleration")
    q_att_rad_per_sqrt_s: float = Field(default=0.05, gt=0.0, description="attitude-loop mismatch")
    q_dist_n_per_sqrt_s: float = Field(default=0.07, gt=0.0, description="disturbance random walk")
    input_lag_s: float = Field(
        default=0.05, ge=0.0, le=1.0, description="decay of a command step's uncertainty (0: commands exact)"
    )
    r_pos_m: float = Field(default=0.002, gt=0.0, description="mocap position noise (1 sigma)")
    r_vel_mps: float = Field(default=0.05, gt=0.0, description="velocity noise (1 sigma)")
    r_att_rad: float = Field(default=math.radians(0.5), gt=0.0, description="Euler angle noise (1 sigma)")
    init_std_pos_m: float = Field(default=0.05, gt=0.0)
    init_std_vel_mps: float = Field(default=0.5, gt=0.0)
    init_std_att_rad: float = Field(default=0.2, gt=0.0)
    init_std_dist_n: float = Field(default=2.0, gt=0.0)
    gate_nis: float = Field(default=16.27, gt=0.0, description="chi-square bound, 3 dof (16.27: p = 0.999)")
    max_consecutive_rejects: int = Field(default=25, ge=1, description="then re-initialise that state block")
    max_substep_s: float = Field(default=0.005, gt=0.0, le=0.05, description="longest RK4 prediction step")
    max_lateness_s: float = Field(default=0.25, ge=0.0, le=2.0, description="older messages are dropped")
    max_gap_s: float = Field(default=5.0, gt=0.0, description="no measurement this long: needs re-init")

    def __post_init__(self) -> None:
        if self.max_gap_s / self.max_substep_s > _MAX_SUBSTEPS:
            raise ValueError(
                f"max_gap_s / max_substep_s must be <= {_MAX_SUBSTEPS} "
                f"(got {self.max_gap_s} / {self.max_substep_s})"
            )


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one measurement. ``nis`` is -1.0 when it was not computed (non-finite, dropped, no init)."""

    accepted: bool
    nis: float
    reason: str  # "ok", "gated", "reset", "initialized", "non-finite", "late-dropped", "not-initialized"
    innovation: np.ndarray | None = None  # measured - predicted (the block's units) when ``nis`` was computed


@dataclass
class EkfCounters:
    accepted: int = 0
    rejected: int = 0  # gated outliers
    late_refiltered: int = 0
    late_dropped: int = 0
    nonfinite: int = 0
    resets: int = 0  # divergence recoveries: re-initialised blocks, stale gaps, explicit reset()
    covariance_repairs: int = 0


@dataclass(frozen=True)
class Estimate:
    """The filter's state at ``t_s`` (``DisturbanceEKF.predicted``): what the log and the controller read."""

    t_s: float
    x: np.ndarray
    P: np.ndarray
    model: VehicleModel
    counters: EkfCounters

    @property
    def pos_enu_m(self) -> np.ndarray:
        return self.x[EKF_STATE.pos].copy()

    @property
    def vel_enu_mps(self) -> np.ndarray:
        return self.x[EKF_STATE.vel].copy()

    @property
    def att_rad(self) -> np.ndarray:
        return self.x[EKF_STATE.att].copy()

    @property
    def dist_enu_n(self) -> np.ndarray:
        return self.x[EKF_STATE.dist].copy()


@dataclass
class _Event:
    t_s: float
    kind: str  # "pos", "vel", "att", "input", "mark"
    value: np.ndarray


@dataclass
class _Checkpoint:
    t_s: float
    x: np.ndarray
    P: np.ndarray
    u: np.ndarray | None
    u_var: np.ndarray


@dataclass
class _Entry:
    checkpoint: _Checkpoint  # filter state at event.t_s just before the event was applied
    event: _Event


@dataclass
class _Pending:
    events: list[_Event] = field(default_factory=list)

    def push(self, event: _Event) -> None:
        self.events.insert(bisect.bisect_right(self.events, event.t_s, key=_event_time), event)
        if len(self.events) > _MAX_PENDING:
            del self.events[0]


# A new vehicle model compiles once per machine: -O1 takes seconds where -O3 takes far longer, for little speed;
# no fused multiply-add keeps the native arithmetic the VM's.
EKF_CFLAGS = ("-O1", "-ffp-contract=off")
_KINDS = ("pos", "vel", "att")
_SLICES = {"pos": EKF_STATE.pos, "vel": EKF_STATE.vel, "att": EKF_STATE.att}


def _predict_expr(model: VehicleModel) -> ca.Function:
    """One prediction substep, state and covariance together (what filterpy's ``predict`` did in numpy):
    ``(x, P, u, dt, q_density, input_density) -> (x_next, F P F^T + Q)``.

    F is eq. 1's exact RK4 Jacobian at the prior (d held: identity on the disturbance block), Q the process
    noise density times dt plus the input-lag term: B is dt * df/du, so the continuous G q G^T dt is
    B q B^T / dt. Structural zeros of F are skipped by CasADi, which is most of the saving.
    """
    x, u, dt = ca.SX.sym("x", DIM_X), ca.SX.sym("u", MODEL_INPUT.size), ca.SX.sym("dt")
    p_mat = ca.SX.sym("P", DIM_X, DIM_X)
    q_density, input_density = ca.SX.sym("q_density", DIM_X), ca.SX.sym("input_density", MODEL_INPUT.size)
    eq1, dist = EKF_STATE.model, EKF_STATE.dist
    x9, d = x[eq1], x[dist]
    x_next = symbolic.rk4_expr(model, x9, u, d, dt)
    f_mat = ca.SX.eye(DIM_X)
    f_mat[eq1, eq1] = ca.jacobian(x_next, x9)
    f_mat[eq1, dist] = ca.jacobian(x_next, d)
    b_mat = ca.jacobian(x_next, u)
    q_mat = ca.diag(q_density * dt)
    q_mat[eq1, eq1] += ca.mtimes(b_mat * ca.repmat(input_density.T, MODEL_STATE.size, 1), b_mat.T) / dt
    p_next = ca.mtimes(ca.mtimes(f_mat, p_mat), f_mat.T) + q_mat
    return ca.Function("ekf_predict", [x, p_mat, u, dt, q_density, input_density],
                       [ca.vertcat(x_next, d), ca.densify(p_next)],
                       ["x", "P", "u", "dt", "q_density", "input_density"], ["x_next", "P_next"])


def _update_expr(kind: str) -> ca.Function:
    """A Joseph-form measurement update of one 3-vector block, as filterpy's ``update`` computes it, with the
    NIS for the gate and P symmetrised: ``(x, P, innovation, r_var) -> (nis, x_post, P_post)``."""
    sl = _SLICES[kind]
    x, y, r_var = ca.SX.sym("x", DIM_X), ca.SX.sym("innovation", 3), ca.SX.sym("r_var", 3)
    p_mat = ca.SX.sym("P", DIM_X, DIM_X)
    h_mat = ca.DM(3, DIM_X)
    h_mat[:, sl] = ca.DM.eye(3)
    r_mat = ca.diag(r_var)
    pht = p_mat[:, sl]
    s_inv = ca.inv_minor(pht[sl, :] + r_mat)
    gain = ca.mtimes(pht, s_inv)
    i_kh = ca.SX.eye(DIM_X) - ca.mtimes(gain, h_mat)
    p_post = ca.mtimes(ca.mtimes(i_kh, p_mat), i_kh.T) + ca.mtimes(ca.mtimes(gain, r_mat), gain.T)
    nis = ca.mtimes(ca.mtimes(y.T, s_inv), y)
    return ca.Function(f"ekf_update_{kind}", [x, p_mat, y, r_var],
                       [nis, x + ca.mtimes(gain, y), ca.densify(0.5 * (p_post + p_post.T))],
                       ["x", "P", "innovation", "r_var"], ["nis", "x_post", "P_post"])


# what the kernels' code depends on (with the model: the cache key)
_SOURCES = (__file__, symbolic.__file__, state_layout.__file__)


@functools.lru_cache(maxsize=8)
def _kernels(model: VehicleModel) -> dict[str, ca.Function]:
    """The filter's prediction and update functions for ``model``: native code compiled once per machine and
    model (``flightcore.codegen``; found again without building anything), loaded once per process (a sweep's
    worker flies run after run), or CasADi's VM without a compiler."""
    key = model.model_dump_json()
    builds = {"ekf_predict": lambda: _predict_expr(model)}
    builds |= {f"ekf_update_{kind}": functools.partial(_update_expr, kind) for kind in _KINDS}
    return {name: codegen.load_function(name, build, _SOURCES, extra=key if name == "ekf_predict" else "",
                                        cflags=EKF_CFLAGS)
            for name, build in builds.items()}


class _Kernel:
    """One kernel bound to this filter's buffers: matrices go in and come out as column-major views."""

    def __init__(self, fn: ca.Function) -> None:
        self._bound = codegen.Bound(fn)
        self.args = [_view(a, fn.size_in(i)) for i, a in enumerate(self._bound.args)]
        self.res = [_view(r, fn.size_out(i)) for i, r in enumerate(self._bound.res)]
        self.eval = self._bound.eval


def _view(flat: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    rows, cols = shape
    if cols == 1:
        return flat
    return flat.reshape((rows, cols), order="F")


class _ExtendedStateKF(ExtendedKalmanFilter):
    """filterpy's EKF as the holder of x and P; eq. 1 (RK4) as the state propagation, and both the prediction
    and the (Joseph-form) update as compiled kernels (filterpy's numpy steps cost ~20x their arithmetic)."""

    def __init__(self, kernels: dict[str, ca.Function]) -> None:
        super().__init__(dim_x=DIM_X, dim_z=3)
        self.x = np.zeros(DIM_X)
        self._predict = _Kernel(kernels["ekf_predict"])
        self._updates = {kind: _Kernel(kernels[f"ekf_update_{kind}"]) for kind in _KINDS}

    def predict_step(self, u: np.ndarray, dt_s: float, q_density: np.ndarray, input_density: np.ndarray) -> None:
        """x and P over one substep of ``dt_s`` with input ``u`` held."""
        k = self._predict
        x_arg, p_arg, u_arg, dt_arg, q_arg, in_arg = k.args
        x_arg[:] = self.x
        p_arg[...] = self.P
        u_arg[:] = u
        dt_arg[0] = dt_s
        q_arg[:] = q_density
        in_arg[:] = input_density
        k.eval()
        self.x = k.res[0].copy()
        self.P = k.res[1].copy(order="C")

    def update_block(
        self, kind: str, innovation: np.ndarray, r_var: np.ndarray
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """NIS, posterior x and P of measuring block ``kind`` with this innovation; the filter is not changed."""
        k = self._updates[kind]
        x_arg, p_arg, y_arg, r_arg = k.args
        x_arg[:] = self.x
        p_arg[...] = self.P
        y_arg[:] = innovation
        r_arg[:] = r_var
        k.eval()
        return float(k.res[0][0]), k.res[1], k.res[2]


def _as_vector3(value: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have 3 elements, got shape {np.shape(value)}")
    return arr


class DisturbanceEKF:
    """The companion's state and disturbance observer; see the module docstring for the time handling."""

    def __init__(self, model: VehicleModel, cfg: EkfConfig | None = None) -> None:
        self.model = model
        self.cfg = cfg if cfg is not None else EkfConfig()
        self._kf = _ExtendedStateKF(_kernels(model))
        self._set_noise(self.cfg)
        self.counters = EkfCounters()
        self.initialized = False
        self._t_s = 0.0
        self._t_last_meas_s = 0.0
        self._u: np.ndarray | None = None  # None: hover, level, hold the estimated yaw
        # variance of (realised - commanded) input, from recent command steps
        self._u_var = np.zeros(MODEL_INPUT.size)
        self._pending = _Pending()
        self._history: list[_Entry] = []
        self._streak = dict.fromkeys(_KINDS, 0)

    def _set_noise(self, c: EkfConfig) -> None:
        q_std = [c.q_pos_m_per_sqrt_s, c.q_vel_mps_per_sqrt_s, c.q_att_rad_per_sqrt_s, c.q_dist_n_per_sqrt_s]
        self._q_density = np.repeat(np.square(q_std), 3)
        self._p0_diag = np.repeat(
            [c.init_std_pos_m**2, c.init_std_vel_mps**2, c.init_std_att_rad**2, c.init_std_dist_n**2], 3
        )
        self._r_var = {"pos": np.full(3, c.r_pos_m**2), "vel": np.full(3, c.r_vel_mps**2),
                       "att": np.full(3, c.r_att_rad**2)}

    def retune(self, cfg: EkfConfig) -> None:
        """Change the noise model (and gates) from now on, keeping the state and its covariance: the source of
        the position and velocity is known once the companion has watched it for a while (``sources``)."""
        self.cfg = cfg
        self._set_noise(cfg)

    # ----------------------------------------------------------------- estimates (copies, never views)
    @property
    def t_s(self) -> float:
        return self._t_s

    @property
    def pos_enu_m(self) -> np.ndarray:
        return self._kf.x[EKF_STATE.pos].copy()

    @property
    def vel_enu_mps(self) -> np.ndarray:
        return self._kf.x[EKF_STATE.vel].copy()

    @property
    def att_rad(self) -> np.ndarray:
        """[roll, pitch, yaw]; the yaw is continuous (not wrapped), see ``yaw_wrapped_rad``."""
        return self._kf.x[EKF_STATE.att].copy()

    @property
    def yaw_wrapped_rad(self) -> float:
        return float(wrap_pi(self._kf.x[EKF_STATE.yaw]))

    @property
    def dist_enu_n(self) -> np.ndarray:
        return self._kf.x[EKF_STATE.dist].copy()

    @property
    def P(self) -> np.ndarray:
        return self._kf.P.copy()

    @property
    def std(self) -> np.ndarray:
        """1-sigma of each state, same layout as ``state_vector()``."""
        return np.sqrt(np.diag(self._kf.P))

    def state_vector(self) -> np.ndarray:
        return self._kf.x.copy()

    # ----------------------------------------------------------------- set-up and recovery
    def initialize(
        self,
        t_s: float,
        pos_enu_m: np.ndarray,
        vel_enu_mps: np.ndarray | None = None,
        att_rad: np.ndarray | None = None,
        dist_enu_n: np.ndarray | None = None,
    ) -> None:
        """Start (or restart) at a known state; unknown parts start at zero with the initial uncertainty."""
        values = {
            "t_s": np.array([t_s], dtype=float),
            "pos_enu_m": _as_vector3(pos_enu_m, "pos_enu_m"),
            "vel_enu_mps": np.zeros(3) if vel_enu_mps is None else _as_vector3(vel_enu_mps, "vel_enu_mps"),
            "att_rad": np.zeros(3) if att_rad is None else _as_vector3(att_rad, "att_rad"),
            "dist_enu_n": np.zeros(3) if dist_enu_n is None else _as_vector3(dist_enu_n, "dist_enu_n"),
        }
        for name, val in values.items():
            if not np.all(np.isfinite(val)):
                raise ValueError(f"initialize: {name} must be finite, got {val}")
        self._kf.x = np.concatenate(
            [values["pos_enu_m"], values["vel_enu_mps"], values["att_rad"], values["dist_enu_n"]]
        )
        self._kf.P = np.diag(self._p0_diag)
        self._t_s = float(t_s)
        self._t_last_meas_s = self._t_s
        # Commands stamped up to now: the last is in effect; later ones stay queued.
        for event in (e for e in self._pending.events if e.t_s <= self._t_s):
            self._u = self._merged_input(self._u, event.value)
        self._pending = _Pending([e for e in self._pending.events if e.t_s > self._t_s])
        self._u_var = np.zeros(MODEL_INPUT.size)
        self._history = []
        self._record(_Event(self._t_s, "mark", np.zeros(0)))
        self._streak = dict.fromkeys(self._streak, 0)
        self.initialized = True

    def reset(
        self,
        t_s: float | None = None,
        pos_enu_m: np.ndarray | None = None,
        vel_enu_mps: np.ndarray | None = None,
        att_rad: np.ndarray | None = None,
        keep_disturbance: bool = False,
        dist_enu_n: np.ndarray | None = None,
    ) -> None:
        """Divergence recovery: restart from the given values, else from the current estimate, with P0.

        The disturbance restarts at ``dist_enu_n`` if given (a value remembered from a healthy moment), else
        the current one with ``keep_disturbance``, else zero.
        """
        x = self._kf.x
        if dist_enu_n is not None:
            dist = _as_vector3(dist_enu_n, "dist_enu_n")
        else:
            dist = x[EKF_STATE.dist].copy() if keep_disturbance else None
        self.initialize(
            self._t_s if t_s is None else t_s,
            x[EKF_STATE.pos] if pos_enu_m is None else pos_enu_m,
            x[EKF_STATE.vel] if vel_enu_mps is None else vel_enu_mps,
            x[EKF_STATE.att] if att_rad is None else att_rad,
            dist,
        )
        self.counters.resets += 1

    def reset_disturbance(self) -> None:
        """Forget the disturbance estimate (d = 0, initial uncertainty, correlations dropped).

        For the moments the force balance changes in a way eq. 1 cannot see, above all leaving the ground:
        while landed ``d`` absorbs the ground's reaction to whatever thrust is commanded, which is no wind.
        """
        if not self.initialized:
            return
        self._kf.x[EKF_STATE.dist] = 0.0
        p = self._kf.P
        dist = EKF_STATE.dist
        p[dist, :] = 0.0
        p[:, dist] = 0.0
        p[dist, dist] = np.diag(self._p0_diag[dist])
        self._history = []
        self._record(_Event(self._t_s, "mark", np.zeros(0)))

    # ----------------------------------------------------------------- inputs and measurements
    def set_input(self, t_s: float, att_cmd_rad: np.ndarray, thrust_n: float, thrust_t_s: float | None = None) -> bool:
        """The attitude [roll, pitch, yaw] rad and thrust N commanded from ``t_s`` on, held until changed; the
        thrust from ``thrust_t_s`` if given (an attitude loop's dead time does not delay the thrust).

        A stamp ahead of the filter's clock is queued (takes effect when the clock passes it); one behind it
        is re-filtered like a late measurement. Non-finite commands are rejected (False) and counted; the
        thrust is clipped to what the autopilot can produce (its 0..1 thrust map).
        """
        cmd = _as_vector3(att_cmd_rad, "att_cmd_rad")
        thrust = float(thrust_n)
        t_thrust = float(t_s) if thrust_t_s is None else float(thrust_t_s)
        if not (math.isfinite(float(t_s)) and math.isfinite(t_thrust) and np.isfinite(cmd).all()
                and math.isfinite(thrust)):
            self.counters.nonfinite += 1
            return False
        thrust = self.model.thrust_norm_to_n(self.model.thrust_n_to_norm(thrust))
        if t_thrust == float(t_s):
            events = [_Event(float(t_s), "input", np.append(cmd, thrust))]
        else:  # two partial inputs: NaN keeps the part in effect (``_merged_input``)
            events = sorted([_Event(float(t_s), "input", np.append(cmd, np.nan)),
                             _Event(t_thrust, "input", np.array([np.nan, np.nan, np.nan, thrust]))],
                            key=lambda e: e.t_s)
        accepted = True
        for event in events:
            if not self.initialized or event.t_s > self._t_s:
                self._pending.push(event)
            else:
                accepted = self._submit(event).accepted and accepted
        return accepted

    def _merged_input(self, held: np.ndarray | None, value: np.ndarray) -> np.ndarray:
        """An input event over the held command: its NaN parts keep what is in effect (the level hover at
        the state's yaw when nothing is)."""
        if not np.isnan(value).any():
            return value.copy()
        base = held if held is not None else self._input_for(None, float(self._kf.x[EKF_STATE.yaw]))
        return np.where(np.isnan(value), base, value)

    def predict_to(self, t_s: float) -> None:
        """Advance the estimate to ``t_s`` with no measurement; earlier or non-finite stamps are ignored."""
        if not math.isfinite(float(t_s)):
            self.counters.nonfinite += 1
            return
        if self.initialized and t_s > self._t_s:
            self._advance(float(t_s))

    def predicted(self, t_s: float) -> Estimate:
        """The estimate carried forward to ``t_s`` by eq. 1 (no measurement), the filter itself left unchanged.

        Commands already sent but not yet in effect (queued, stamped when they reach the vehicle) switch in at
        their stamps on the way. For the controller, on a delayed link: where the vehicle is now and where it
        will be when a command computed now acts, while the filter's own clock stays at its newest measurement,
        so the delayed measurements still to come arrive in order instead of each re-filtering the history.
        """
        if not (self.initialized and math.isfinite(float(t_s))) or t_s <= self._t_s:
            return Estimate(self._t_s, self._kf.x.copy(), self._kf.P.copy(), self.model, self.counters)
        checkpoint, pending, n_history = self._snapshot(), list(self._pending.events), len(self._history)
        # copy.copy: the counters' fields as dataclasses.replace would copy them, at a tenth of its cost
        saved = (self._t_last_meas_s, self.initialized, copy.copy(self.counters), dict(self._streak))
        try:
            self._advance(float(t_s))
            return Estimate(float(t_s), self._kf.x.copy(), self._kf.P.copy(), self.model, self.counters)
        finally:
            self._restore(checkpoint)
            self._pending = _Pending(pending)
            del self._history[n_history:]
            self._t_last_meas_s, self.initialized, self.counters, self._streak = saved

    def update_position(self, t_s: float, pos_enu_m: np.ndarray) -> UpdateResult:
        """Mocap position (ENU, m). On an uninitialised filter the first one initialises it."""
        return self._measure(t_s, "pos", _as_vector3(pos_enu_m, "pos_enu_m"))

    def update_velocity(self, t_s: float, vel_enu_mps: np.ndarray) -> UpdateResult:
        """World-frame velocity (ENU, m/s)."""
        return self._measure(t_s, "vel", _as_vector3(vel_enu_mps, "vel_enu_mps"))

    def update_attitude(self, t_s: float, att_rad: np.ndarray) -> UpdateResult:
        """Euler Z-Y-X [roll, pitch, yaw] rad, yaw in any 2 pi branch (compared against the state's yaw)."""
        return self._measure(t_s, "att", _as_vector3(att_rad, "att_rad"))

    # ----------------------------------------------------------------- internals
    def _measure(self, t_s: float, kind: str, z: np.ndarray) -> UpdateResult:
        t = float(t_s)
        if not (math.isfinite(t) and np.isfinite(z).all()):
            self.counters.nonfinite += 1
            return UpdateResult(False, -1.0, "non-finite")
        event = _Event(t, kind, z)
        if not self.initialized:
            return self._start_from(event)
        return self._submit(event)

    def _start_from(self, event: _Event) -> UpdateResult:
        """An uninitialised filter starts at the first position; it keeps its last attitude as a guess."""
        if event.kind != "pos":
            return UpdateResult(False, -1.0, "not-initialized")
        self.initialize(event.t_s, event.value, att_rad=self._kf.x[EKF_STATE.att])
        return UpdateResult(True, -1.0, "initialized")

    def _submit(self, event: _Event) -> UpdateResult:
        """Apply an event now if it is in order, by re-filtering if it is late, or drop it."""
        if event.t_s >= self._t_s:
            self._advance(event.t_s)
            if not self.initialized:  # the gap was too long: the filter needs a fresh start
                return self._start_from(event)
            result = self._apply(event, new=True, live=True)
            self._prune()
            return result
        if self._t_s - event.t_s > self.cfg.max_lateness_s:
            self.counters.late_dropped += 1
            return UpdateResult(False, -1.0, "late-dropped")
        start = bisect.bisect_right(self._history, event.t_s, key=_entry_time) - 1
        if start < 0:
            self.counters.late_dropped += 1
            return UpdateResult(False, -1.0, "late-dropped")
        return self._refilter(start, event)

    def _refilter(self, start: int, late: _Event) -> UpdateResult:
        t_end = self._t_s
        replay = self._history[start:]
        del self._history[start:]
        self._restore(replay[0].checkpoint)
        events = [entry.event for entry in replay]
        insert_at = bisect.bisect_right([e.t_s for e in events], late.t_s)
        events.insert(insert_at, late)
        result = UpdateResult(False, -1.0, "late-dropped")
        for event in events:
            self._propagate(event.t_s)
            r = self._apply(event, new=event is late, live=False)
            if event is late:
                result = r
        self._propagate(t_end)
        self.counters.late_refiltered += 1
        return result

    def _advance(self, t_s: float) -> None:
        """Move the clock to ``t_s``, switching in queued commands on the way."""
        if t_s - self._t_last_meas_s > self.cfg.max_gap_s:
            # No sensor for this long: dead reckoning is meaningless and the next position restarts the filter.
            self.initialized = False
            self.counters.resets += 1
            self._history = []
            self._pending = _Pending([e for e in self._pending.events if e.t_s > t_s])
            self._t_s = t_s
            return
        while self._pending.events and self._pending.events[0].t_s <= t_s:
            event = self._pending.events.pop(0)
            self._propagate(max(event.t_s, self._t_s))
            self._apply(event, new=True, live=True)
        self._propagate(t_s)

    def _propagate(self, t_s: float) -> None:
        """Eq. 1 with the held input, RK4 substeps of at most ``max_substep_s``, P along (one kernel call each)."""
        dt_total = t_s - self._t_s
        if dt_total <= 0.0:
            return
        n = max(1, math.ceil(dt_total / self.cfg.max_substep_s - 1e-9))
        h = dt_total / n
        kf = self._kf
        lag = self.cfg.input_lag_s
        decay = math.exp(-2.0 * h / lag) if lag > 0.0 else 0.0
        density_per_var = 2.0 * lag * math.sqrt(decay)  # at the substep's middle
        for _ in range(n):
            # A lag error e^(-t/lag) of variance v is, over this step, white noise of density 2 v lag.
            kf.predict_step(self._effective_input(), h, self._q_density, density_per_var * self._u_var)
            self._u_var *= decay
        self._kf.P = 0.5 * (self._kf.P + self._kf.P.T)
        self._t_s = t_s

    def _effective_input(self) -> np.ndarray:
        """The held command, its yaw moved to the 2 pi branch nearest the state's (continuous) yaw."""
        return self._input_for(self._u, float(self._kf.x[EKF_STATE.yaw]))

    def _input_for(self, u_held: np.ndarray | None, yaw: float) -> np.ndarray:
        """A command as eq. 1 takes it (None: level hover holding ``yaw``), yaw unwrapped against ``yaw``."""
        if u_held is None:
            return np.array([0.0, 0.0, yaw / self.model.yaw.gain, self.model.mass_kg * GRAVITY_MPS2])
        u = u_held.copy()
        target = yaw / self.model.yaw.gain
        i = MODEL_INPUT.yaw_cmd
        held = float(u[i])  # Python floats: the same IEEE doubles as numpy's scalars, without their overhead
        u[i] = held + 2.0 * math.pi * round((target - held) / (2.0 * math.pi))
        return u

    def _apply(self, event: _Event, new: bool, live: bool) -> UpdateResult:
        """Apply one event at the current clock (== its stamp), recording it for re-filtering.

        ``new``: first time this event is seen (counts it). ``live``: applied at the present, not inside a
        replay, so it may trigger a block re-initialisation.
        """
        checkpoint = self._snapshot()
        if event.kind == "input":
            yaw = float(self._kf.x[EKF_STATE.yaw])
            merged = self._merged_input(self._u, event.value)
            step = self._input_for(merged, yaw) - self._input_for(self._u, yaw)
            self._u_var = self._u_var + np.square(step)
            self._u = merged
            result = UpdateResult(True, -1.0, "ok")
        elif event.kind == "mark":
            result = UpdateResult(True, -1.0, "ok")
        else:
            self._t_last_meas_s = max(self._t_last_meas_s, event.t_s)
            result = self._update(event.kind, event.value, new, live)
        if not (np.isfinite(self._kf.x).all() and np.isfinite(self._kf.P).all()):
            self._restore(checkpoint)  # cannot happen with finite inputs; never let a NaN out if it does
            self._kf.P = np.diag(self._p0_diag)
            self.counters.resets += 1
            result = UpdateResult(False, -1.0, "diverged")
        if result.reason == "reset":
            # A replay must not undo the re-initialisation: history restarts after it.
            self._history = []
            self._record(_Event(self._t_s, "mark", np.zeros(0)))
        else:
            self._history.append(_Entry(checkpoint, event))
        return result

    def _update(self, kind: str, z: np.ndarray, new: bool, live: bool) -> UpdateResult:
        kf = self._kf
        sl = _SLICES[kind]
        innovation = _wrapped_residual(z, kf.x[sl]) if kind == "att" else z - kf.x[sl]
        nis, x_post, p_post = kf.update_block(kind, innovation, self._r_var[kind])
        if nis > self.cfg.gate_nis:
            if new:
                self.counters.rejected += 1
            if live:
                self._streak[kind] += 1
                if self._streak[kind] >= self.cfg.max_consecutive_rejects:
                    self._reinit_block(kind, kf.x[sl] + innovation)
                    return UpdateResult(True, nis, "reset", innovation)
            return UpdateResult(False, nis, "gated", innovation)
        if live:
            self._streak[kind] = 0
        kf.x = x_post.copy()
        self._condition(p_post)
        if new:
            self.counters.accepted += 1
        return UpdateResult(True, nis, "ok", innovation)

    def _reinit_block(self, kind: str, value: np.ndarray) -> None:
        """The sensor has disagreed too long: believe it, forget the block's correlations."""
        sl = _SLICES[kind]
        kf = self._kf
        x = kf.x.copy()
        x[sl] = value
        p = kf.P.copy()
        p[sl, :] = 0.0
        p[:, sl] = 0.0
        p[sl, sl] = np.diag(self._p0_diag[sl])
        kf.x, kf.P = x, p
        self._streak[kind] = 0
        self.counters.resets += 1

    def _condition(self, p_sym: np.ndarray) -> None:
        """Make the symmetrised posterior ``p_sym`` the filter's P, positive definite (Joseph form already keeps
        it so up to rounding; LAPACK's Cholesky says whether it is)."""
        p = p_sym.copy(order="C")
        if lapack.dpotrf(p, lower=True, clean=False)[1] != 0:
            w, v = np.linalg.eigh(p)
            p = (v * np.maximum(w, 1e-12)) @ v.T
            p = 0.5 * (p + p.T)
            self.counters.covariance_repairs += 1
        self._kf.P = p

    def _snapshot(self) -> _Checkpoint:
        return _Checkpoint(
            self._t_s,
            self._kf.x.copy(),
            self._kf.P.copy(),
            None if self._u is None else self._u.copy(),
            self._u_var.copy(),
        )

    def _restore(self, cp: _Checkpoint) -> None:
        self._t_s = cp.t_s
        self._kf.x = cp.x.copy()
        self._kf.P = cp.P.copy()
        self._u = None if cp.u is None else cp.u.copy()
        self._u_var = cp.u_var.copy()

    def _record(self, event: _Event) -> None:
        self._history.append(_Entry(self._snapshot(), event))

    def _prune(self) -> None:
        """Keep the last entry at or before now - max_lateness (the oldest state a late message can need)."""
        horizon = self._t_s - self.cfg.max_lateness_s
        keep_from = max(0, bisect.bisect_right(self._history, horizon, key=_entry_time) - 1)
        if keep_from:
            del self._history[:keep_from]


def _event_time(event: _Event) -> float:
    """The pending queue's sort key."""
    return event.t_s


def _entry_time(entry: _Entry) -> float:
    """The history's sort key (bisected in place: no list of times built per message)."""
    return entry.event.t_s


def _wrapped_residual(z: np.ndarray, hx: np.ndarray) -> np.ndarray:
    """Angle residual on the circle, so a wrapped measured yaw meets a continuous state yaw."""
    return np.asarray(wrap_pi(np.asarray(z) - np.asarray(hx)), dtype=float)
