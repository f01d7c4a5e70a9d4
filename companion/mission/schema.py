"""Mission files: YAML validated by pydantic, every problem reported as ``file:line:col: field: message``.

Scalars are strict (a quoted ``"40"`` is not a number, ``yes`` is not an integer), NaN and infinity are
refused, unknown fields are refused everywhere (with the closest known name suggested). Line numbers come from
composing the YAML node tree alongside the data and walking it with pydantic's error locations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
import yaml
from pydantic import (
    AfterValidator,
    BeforeValidator,
    Field,
    PrivateAttr,
    Strict,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from companion.mission.document import (
    MAX_PROBLEMS,
    MissionDocument,
    MissionError,
    Problem,
    cut,
    load_document,
    load_nodes,
    read_document,
)
from companion.mission.identification import IdentificationTrajectory  # noqa: F401 -- registers `identify`
from companion.mission.paths import PathTrajectory  # noqa: F401 -- registers `path`
from companion.mission.trajectories import Repeated, Trajectory, TrajectoryError
from companion.model.vehicle_model import PACKAGED_MODELS_DIR
from flightcore.mavlink_streams import check_stream_rates
from flightcore.problems import FieldProblem, located, suggest
from flightcore.strict import FieldProblems, StrictModel, field_problems
from flightcore.yaml_safe import locate, short_repr

MAX_HORIZON_S = 5.0  # a prediction horizon longer than this is a typo, not a tuning
MAX_TRACK_S = 3600.0  # no battery lasts longer
MIN_ALTITUDE_M = 0.1  # references below this (ENU z above the take-off point) would fly into the ground
# {rate Hz, steps}; the MPCC's is seed 000's (N = 50 at 0.05 s: a 2.5 s look-ahead)
# the velocity MPC's is seed 003's best look-ahead (50 steps) at 20 Hz; the feedforward reads one sample of its window
PAPER_PAIRS: dict[str, tuple[float, int]] = {
    "lmpc": (40.0, 70), "nmpc": (20.0, 30), "mpcc": (20.0, 50), "velocity_mpc": (20.0, 50), "feedforward": (20.0, 50),
}

# Bounds keep every derived quantity finite (no NaN reaches a controller), far beyond any real flight.
_BIG = 1.0e4
Num = Annotated[float, Strict(), Field(ge=-_BIG, le=_BIG)]
Pos = Annotated[float, Strict(), Field(gt=0.0, le=_BIG)]
NonNeg = Annotated[float, Strict(), Field(ge=0.0, le=_BIG)]
Speed = Annotated[float, Strict(), Field(gt=0.0, le=30.0)]
Acc = Annotated[float, Strict(), Field(gt=0.0, le=100.0)]
Duration = Annotated[float, Strict(), Field(gt=0.0, le=MAX_TRACK_S)]
Omega = Annotated[float, Strict(), Field(ge=0.0, le=50.0)]
Int = Annotated[int, Strict()]
Bool = Annotated[bool, Strict()]
Str = Annotated[str, Strict()]


def _exactly(n: int, what: str) -> BeforeValidator:
    def check(value: Any) -> Any:
        if isinstance(value, list | tuple) and len(value) != n:
            raise ValueError(f"must be {n} numbers {what}, got {len(value)}")
        return value

    return BeforeValidator(check)


Vec3 = Annotated[list[Num], _exactly(3, "[x, y, z]")]
NonNegVec3 = Annotated[list[NonNeg], _exactly(3, "[x, y, z]")]
OmegaVec3 = Annotated[list[Omega], _exactly(3, "[x, y, z]")]
NonNegVec2 = Annotated[list[NonNeg], _exactly(2, "[roll, pitch]")]
PosVec2 = Annotated[list[Pos], _exactly(2, "[roll, pitch]")]
Points = Annotated[list[Vec3], Field(min_length=2)]


def _scalar_to_list(value: Any) -> Any:
    return value if isinstance(value, list | tuple) else [value]


SpeedList = Annotated[list[Speed], BeforeValidator(_scalar_to_list), Field(min_length=1)]


def _plain_name(name: str) -> str:
    """A mission's name names its log files: no directory in it."""
    if "/" in name or "\\" in name:
        raise ValueError(f"must not contain '/' or '\\', got {short_repr(name)}")
    return name


# ---------------------------------------------------------------------------------------------- controller
class Weights(StrictModel):
    """MPC cost weights; any left out take the controller's tuned defaults."""

    q_pos: NonNegVec3 | None = None
    q_vel: NonNegVec3 | None = None
    q_att: NonNegVec2 | None = None
    r_att: PosVec2 | None = None
    r_thrust: Pos | None = None


class MpccSettings(StrictModel):
    """Contouring control (``controller: {type: mpcc}``, seed 000; docs/controllers.md, "MPCC").

    The cost per stage is q_lag e_l^2 + q_contour |e_c|^2 - progress_reward v_s + the input-rate terms, the last
    stage's contour error weighted by q_contour_terminal instead. Seed 000's values (q_c 1, q_l 1000, beta 0.5,
    q_c,N 1000) are for a 60 m track in its units; the defaults here are tuned for a room-sized one on the
    packaged quadrotor (bench/bench_mpcc.py, the beta sweep in docs/controllers.md).
    """

    q_contour: NonNeg | None = None  # per m^2 of contour error
    q_lag: NonNeg | None = None  # per m^2 of lag error
    q_contour_terminal: NonNeg | None = None  # the last stage's contour weight
    progress_reward: NonNeg | None = None  # beta, per m/s of progress speed
    r_rate_att: NonNegVec2 | None = None  # per rad^2 of a command change between steps [roll, pitch]
    r_rate_thrust: NonNeg | None = None  # per N^2 of a thrust change between steps
    r_rate_progress: NonNeg | None = None  # per (m/s)^2 of a progress-speed change between steps
    q_progress_match: NonNeg | None = None  # per (m/s)^2 of progress speed off the vehicle's speed along the path
    max_progress_mps: Speed | None = None  # upper bound of the progress speed v_s
    max_speed_mps: Speed | None = None  # the vehicle's speed box (tightens the vehicle model's)
    # the plan keeps inside these fractions of the vehicle's tilt limit and of its thrust above the weight
    tilt_margin: Annotated[float, Strict(), Field(gt=0.0, le=1.0)] | None = None
    thrust_margin: Annotated[float, Strict(), Field(gt=0.0, le=1.0)] | None = None
    # flies what is not the path (take-off, start and end holds) on the time-based reference
    approach: Literal["nmpc", "lmpc"] = "nmpc"
    # the track ends at the path's end, or after this multiple of the trajectory's own duration
    time_limit_factor: Annotated[float, Strict(), Field(ge=1.0, le=100.0)] = 3.0


class VelocityMpcSettings(StrictModel):
    """Seed 003's velocity-command MPC (``controller: {type: velocity_mpc}``; docs/velocity_mpc.md): the kinematic
    model p+ = p + dt u, w_pos |p - p_ref|^2 + w_smooth |du|^2, a per-axis velocity box. The autopilot's own
    velocity loop flies the commands (SET_POSITION_TARGET_LOCAL_NED). Unset: the paper's best (0.75, 0.25, 2 m/s)."""

    w_pos: Pos | None = None
    w_smooth: NonNeg | None = None
    smooth: Literal["change", "size"] | None = None  # |u_k - u_{k-1}|^2 (default) or the printed eq. 1's |u_k|^2
    v_max_mps: Speed | None = None  # per axis
    a_max_mps2: Acc | None = None  # per axis, on the change between steps; unset: none
    qp_solver: Literal["osqp", "ipopt"] | None = None  # the same QP: OSQP (default, fast) or the paper's IPOPT
    # the autopilot's velocity loop as a first-order lag in the prediction (s, >= one step); unset: eq. 2
    vel_tau_s: Pos | None = None
    vel_tau_z_s: Pos | None = None  # the vertical axis' when it differs (s); unset: vel_tau_s
    vel_initial: Literal["estimate", "model"] | None = None  # the lag's v_0: the estimate's (default) or the model's
    # flies the take-off and the start and end holds on attitude targets ("none": the velocity kind flies them
    # too). ArduCopter's GUIDED does not leave the ground on velocity targets (it wants its own take-off command).
    approach: Literal["nmpc", "lmpc", "none"] = "nmpc"


class ControllerConfig(StrictModel):
    type: Literal["lmpc", "nmpc", "mpcc", "velocity_mpc", "feedforward", "auto"] = "auto"
    rate_hz: Annotated[float, Strict(), Field(gt=0.0, le=100.0)] | None = None
    horizon_steps: Annotated[int, Strict(), Field(ge=1, le=200)] | None = None
    weights: Weights = Field(default_factory=Weights)
    max_error_matters: Bool = False
    reference_mode: Literal["full", "position"] = "full"
    # the LMPC's and the NMPC's QP method (docs/qp_backends.md); auto: the NMPC on OSQP handing over to HPIPM
    # when its bounds are active (osqp+hpipm), the LMPC on OSQP
    qp_solver: Literal["auto", "osqp", "hpipm", "osqp+hpipm"] = "auto"
    mpcc: MpccSettings = Field(default_factory=MpccSettings)
    velocity_mpc: VelocityMpcSettings = Field(default_factory=VelocityMpcSettings)
    _given: dict[str, Any] = PrivateAttr(default_factory=dict)

    @model_validator(mode="after")
    def _resolve(self) -> ControllerConfig:
        self._given = {
            k: getattr(self, k) for k in ("rate_hz", "horizon_steps") if getattr(self, k) is not None
        }
        problems = []
        for kind in ("lmpc", "nmpc") if self.type == "auto" else (self.type,):
            rate, steps = self.pair(kind)
            if steps / rate > MAX_HORIZON_S:
                where = "horizon_steps" if "horizon_steps" in self._given else "rate_hz"
                problems.append(
                    (
                        (where,),
                        f"horizon too long for {kind}: {steps} steps at {rate:g} Hz = {steps / rate:.2f} s "
                        f"(at most {MAX_HORIZON_S:g} s)",
                    )
                )
                break
        if problems:
            raise FieldProblems(problems)
        if self.type != "auto":  # a fixed controller gets concrete values; `auto` waits for the recipe
            self.rate_hz, self.horizon_steps = self.pair(self.type)
        return self

    def pair(self, kind: str) -> tuple[float, int]:
        """(rate Hz, horizon steps) for ``kind``: the file's values if given, else the paper's tuned pair."""
        rate, steps = PAPER_PAIRS[kind]
        return float(self._given.get("rate_hz", rate)), int(self._given.get("horizon_steps", steps))


# ---------------------------------------------------------------------------------------------- trajectories
class _TrajBase(StrictModel):
    repeats: Annotated[int, Strict(), Field(ge=1, le=1000)] = 1
    # Constant heading of the reference (ENU, 0 = east); None: hold the vehicle's heading at take-off
    yaw_rad: Annotated[float, Strict(), Field(ge=-2.0 * math.pi, le=2.0 * math.pi)] | None = None


class HoverConfig(_TrajBase):
    type: Literal["hover"]
    position_enu_m: Vec3
    duration_s: Duration


class LissajousConfig(_TrajBase):
    type: Literal["lissajous"]
    centre_enu_m: Vec3
    amplitude_m: NonNegVec3
    omega_radps: OmegaVec3
    phase_rad: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    duration_s: Duration | None = None


class FigureEightConfig(_TrajBase):
    type: Literal["figure_eight"]
    centre_enu_m: Vec3
    size_m: Pos
    period_s: Duration
    vertical_m: NonNeg | None = None


class CircleConfig(_TrajBase):
    type: Literal["circle"]
    centre_enu_m: Vec3
    radius_m: Pos
    speed_mps: Speed | None = None
    period_s: Duration | None = None
    turns: Pos = 1.0
    start_angle_rad: Num = 0.0
    clockwise: Bool = False

    @model_validator(mode="after")
    def _one_speed(self) -> CircleConfig:
        if (self.speed_mps is None) == (self.period_s is None):
            raise FieldProblems([(("speed_mps",), "give exactly one of speed_mps or period_s")])
        return self


class HelixConfig(_TrajBase):
    type: Literal["helix", "screw"]
    centre_enu_m: Vec3
    radius_m: Pos
    climb_m: Num
    turns: Pos
    speed_mps: Speed
    start_angle_rad: Num = 0.0
    clockwise: Bool = False


class PolygonConfig(_TrajBase):
    type: Literal["polygon"]
    vertices: Points
    closed: Bool = True
    speed_mps: SpeedList
    acc_mps2: Acc = 2.0
    stop_s: Annotated[float, Strict(), Field(ge=0.0, le=600.0)] = 2.0
    profile: Literal["trapezoid", "smooth"] = "trapezoid"


class ZigZagConfig(_TrajBase):
    type: Literal["zigzag"]
    vertices: Points
    speed_mps: Speed
    corner_acc_mps2: Acc = 10.0
    profile: Literal["trapezoid", "smooth"] = "trapezoid"


# Minimum-snap sizes: the sparse solve is linear in the count; at these limits `mpcflight check` takes ~10 s and
# ~400 MB (mostly parsing the YAML for waypoints; gates couple the axes into one 3x larger system).
MAX_WAYPOINTS = 20_000
MAX_GATES = 5_000


def _too_many(field: str, n: int, limit: int, what: str) -> FieldProblems:
    return FieldProblems(
        [
            (
                (field,),
                f"{n} {what}: at most {limit:,} (time and memory of the minimum-snap solve grow with the "
                "count): split the path into several missions, or thin it out",
            )
        ]
    )


class WaypointsConfig(_TrajBase):
    type: Literal["waypoints"]
    waypoints_enu_m: Points
    durations_s: Annotated[list[Duration], Field(min_length=1)] | None = None
    max_speed_mps: Speed = 1.0
    max_acc_mps2: Acc = 1.0

    @model_validator(mode="after")
    def _durations_match(self) -> WaypointsConfig:
        if len(self.waypoints_enu_m) > MAX_WAYPOINTS:
            raise _too_many("waypoints_enu_m", len(self.waypoints_enu_m), MAX_WAYPOINTS, "waypoints")
        if self.durations_s is not None and len(self.durations_s) != len(self.waypoints_enu_m) - 1:
            raise FieldProblems(
                [
                    (
                        ("durations_s",),
                        f"needs {len(self.waypoints_enu_m) - 1} entries (one per segment between "
                        f"{len(self.waypoints_enu_m)} waypoints), got {len(self.durations_s)}",
                    )
                ]
            )
        return self


class PathConfig(_TrajBase):
    """Way-points joined by a cubic spline and re-parameterised by arc length (``companion.mission.paths``): what
    MPCC flies along, and what the time-based controllers fly in time at ``speed_mps`` (trapezoid in s at
    ``acc_mps2``). ``repeats`` laps round a closed path, flown without stopping between them."""

    type: Literal["path"]
    waypoints_enu_m: Points
    closed: Bool = False
    speed_mps: Speed = 1.0
    acc_mps2: Acc = 1.0

    @model_validator(mode="after")
    def _laps(self) -> PathConfig:
        if len(self.waypoints_enu_m) > MAX_WAYPOINTS:
            raise _too_many("waypoints_enu_m", len(self.waypoints_enu_m), MAX_WAYPOINTS, "waypoints")
        if self.repeats > 1 and not self.closed:
            raise FieldProblems([(("repeats",), "laps (repeats > 1) need a closed path: set closed: true")])
        return self


class GateConfig(StrictModel):
    centre_enu_m: Vec3
    yaw_rad: Num = 0.0
    # the side of the square opening (m), centred on centre_enu_m across the normal: what `analyze` judges
    opening_m: Annotated[float, Strict(), Field(gt=0.0, le=10.0)] = 0.6


class GatesConfig(_TrajBase):
    type: Literal["gates"]
    start_enu_m: Vec3
    gates: Annotated[list[GateConfig], Field(min_length=1)]
    end_enu_m: Vec3 | None = None
    max_speed_mps: Speed = 1.0
    max_acc_mps2: Acc = 1.0

    @model_validator(mode="after")
    def _not_too_many(self) -> GatesConfig:
        if len(self.gates) > MAX_GATES:
            raise _too_many("gates", len(self.gates), MAX_GATES, "gates")
        return self


class StepConfig(_TrajBase):
    type: Literal["step"]
    from_enu_m: Vec3
    to_enu_m: Vec3
    step_at_s: Annotated[float, Strict(), Field(ge=0.0, le=MAX_TRACK_S)] = 1.0
    back_at_s: Duration | None = None
    duration_s: Duration
    preview: Bool = False  # False: a goal change the controller sees when it happens (the paper's way-point)

    @model_validator(mode="after")
    def _order(self) -> StepConfig:
        last = self.step_at_s
        if self.back_at_s is not None:
            if self.back_at_s <= self.step_at_s:
                raise FieldProblems([(("back_at_s",), f"must be > step_at_s ({self.step_at_s} s)")])
            last = self.back_at_s
        if self.duration_s <= last:
            raise FieldProblems([(("duration_s",), f"must be > the last jump at {last} s")])
        return self


IdentifyAxis = Literal["roll", "pitch", "yaw", "thrust"]


class IdentifyAmplitudes(StrictModel):
    """Pulse heights: attitude in rad, thrust as a fraction of the hover thrust (a 0.3 rad yaw doublet of 0.6 s
    pulses saturates the plant's yaw rate: its fit said tau 0.42 s, gain 1.23 for a true 0.27 s, 1.02)."""

    roll: Annotated[float, Strict(), Field(gt=0.0, le=0.3)] = 0.1
    pitch: Annotated[float, Strict(), Field(gt=0.0, le=0.3)] = 0.1
    yaw: Annotated[float, Strict(), Field(gt=0.0, le=0.8)] = 0.2
    thrust: Annotated[float, Strict(), Field(gt=0.0, le=0.3)] = 0.1


class IdentifyPulses(StrictModel):
    """Length of one pulse unit per axis, s (a doublet is two units, a 3-2-1-1 seven)."""

    roll: Annotated[float, Strict(), Field(ge=0.05, le=2.0)] = 0.3
    pitch: Annotated[float, Strict(), Field(ge=0.05, le=2.0)] = 0.3
    yaw: Annotated[float, Strict(), Field(ge=0.05, le=3.0)] = 1.0
    thrust: Annotated[float, Strict(), Field(ge=0.05, le=2.0)] = 0.3


class IdentifyConfig(_TrajBase):
    """The identification mission (companion/mission/identification.py, docs/identify.md)."""

    type: Literal["identify"]
    position_enu_m: Vec3
    axes: Annotated[list[IdentifyAxis], Field(min_length=0, max_length=4)] = Field(
        default_factory=lambda: ["roll", "pitch", "yaw", "thrust"])
    signal: Literal["doublet", "3211"] = "doublet"
    amplitude: IdentifyAmplitudes = Field(default_factory=IdentifyAmplitudes)
    pulse_s: IdentifyPulses = Field(default_factory=IdentifyPulses)
    repeats_per_axis: Annotated[int, Strict(), Field(ge=1, le=20)] = 3  # 2 gave tau 5-10 % off on the plant
    settle_s: Annotated[float, Strict(), Field(ge=0.5, le=30.0)] = 2.0
    leg_m: Annotated[float, Strict(), Field(ge=0.0, le=50.0)] = 2.5  # centred on the hover point; 0: no drag fit
    climb_m: Annotated[float, Strict(), Field(ge=0.0, le=20.0)] = 1.0  # 0: no vertical leg
    leg_speed_mps: Annotated[float, Strict(), Field(gt=0.0, le=10.0)] = 1.0
    leg_acc_mps2: Annotated[float, Strict(), Field(gt=0.0, le=10.0)] = 2.0


TrajectoryConfig = Annotated[
    Union[  # noqa: UP007 - a discriminated union reads best spelled out
        HoverConfig,
        LissajousConfig,
        FigureEightConfig,
        CircleConfig,
        HelixConfig,
        PolygonConfig,
        ZigZagConfig,
        WaypointsConfig,
        GatesConfig,
        PathConfig,
        StepConfig,
        IdentifyConfig,
    ],
    Field(discriminator="type"),
]
_TRAJECTORY_ADAPTER: TypeAdapter[Any] = TypeAdapter(TrajectoryConfig)


def validate_trajectory_config(data: dict[str, Any]) -> Any:
    """A trajectory mapping -> its validated config model (pydantic ValidationError on bad input)."""
    return _TRAJECTORY_ADAPTER.validate_python(data)


# ---------------------------------------------------------------------------------------------- faults
class FaultsConfig(StrictModel):
    """What the companion does when its state cannot be trusted (docs/missions.md, `faults`)."""

    resume: Bool = False  # re-engage Offboard and continue the mission when the fault clears
    stale_after_s: Annotated[float, Strict(), Field(ge=0.05, le=5.0)] = 0.5  # no position/attitude this long
    hold_s: Annotated[float, Strict(), Field(ge=0.0, le=10.0)] = 1.0  # safe setpoint, then the autopilot's Hold


# ---------------------------------------------------------------------------------------------- estimation
NoiseM = Annotated[float, Strict(), Field(gt=0.0, le=10.0)]


class EstimationConfig(StrictModel):
    """Where the position and velocity come from, and the EKF's noise for them (docs/missions.md, `estimation`;
    companion/estimation/sources.py). Unset numbers keep the source's model."""

    # auto: decided from the autopilot and the first positions on the ground; mocap: motion capture through the
    # autopilot; autopilot_estimate: the autopilot's own fused estimate (PX4 EKF2, ArduPilot EKF3)
    source: Literal["auto", "mocap", "autopilot_estimate"] = "auto"
    position_noise_m: NoiseM | None = None  # 1 sigma of the measured position
    velocity_noise_mps: NoiseM | None = None  # 1 sigma of the measured velocity
    process_noise_m_per_sqrt_s: NoiseM | None = None  # position kinematics not explained by the velocity
    nis_window: Annotated[int, Strict(), Field(ge=1, le=1000)] | None = None  # position updates in the mean NIS
    mean_nis_bound: Annotated[float, Strict(), Field(gt=0.0, le=1000.0)] | None = None  # over nis_window
    max_departure_mps: NoiseM | None = None  # position vs integrated velocity over 2 s (autopilot_estimate)


# ---------------------------------------------------------------------------------------------- mission
def _duration_field(cfg: Any) -> str:
    """The field that makes a trajectory too long: its repeats, else a waypoint path's points (or durations), a
    gate path's gates."""
    if getattr(cfg, "repeats", 1) > 1:
        return "repeats"
    if cfg.type == "waypoints":
        return "waypoints_enu_m" if cfg.durations_s is None else "durations_s"
    return "gates" if cfg.type == "gates" else "repeats"


class Mission(StrictModel):
    name: Annotated[str, Strict(), Field(min_length=1, max_length=100), AfterValidator(_plain_name)]
    description: Str = ""
    vehicle_model: Annotated[str, Strict(), Field(min_length=1)] = "default_quad"
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    trajectory: TrajectoryConfig
    takeoff_altitude_m: Annotated[float, Strict(), Field(gt=0.0, le=100.0)] = 1.0
    start_hold_s: Annotated[float, Strict(), Field(ge=0.0, le=600.0)] = 2.0
    end_hold_s: Annotated[float, Strict(), Field(ge=0.0, le=600.0)] = 2.0
    land: Bool = True
    time_critical: Bool = False
    # Where positions are: "takeoff" relative to the take-off point (where the vehicle stands when the companion
    # prepares the flight), "local" in the autopilot's local frame as it is (docs/missions.md, "Placement")
    frame: Literal["takeoff", "local"] = "takeoff"
    faults: FaultsConfig = Field(default_factory=FaultsConfig)
    estimation: EstimationConfig = Field(default_factory=EstimationConfig)
    plant: dict[str, Any] = Field(default_factory=dict)
    seed: Annotated[int, Strict(), Field(ge=0)] = 0
    # MAVLink stream rates asked of the autopilot, over the companion's defaults (0 Hz stops a stream)
    stream_rates_hz: dict[Str, Annotated[float, Field(ge=0.0, allow_inf_nan=False)]] = Field(default_factory=dict)
    _trajectory: Trajectory | None = PrivateAttr(default=None)
    _source: Path | None = PrivateAttr(default=None)

    @field_validator("stream_rates_hz")
    @classmethod
    def _known_streams(cls, rates_hz: dict[str, float]) -> dict[str, float]:
        if rates_hz:
            check_stream_rates(rates_hz)
        return rates_hz

    @model_validator(mode="after")
    def _build(self) -> Mission:
        try:
            traj = Trajectory.from_config(self.trajectory)
        except TrajectoryError as exc:
            raise FieldProblems([(("trajectory", *exc.loc), str(exc))]) from exc
        if traj.duration_s > MAX_TRACK_S:
            raise FieldProblems(
                [
                    (
                        ("trajectory", _duration_field(self.trajectory)),
                        f"the trajectory lasts {traj.duration_s:.0f} s (max {MAX_TRACK_S:g})",
                    )
                ]
            )
        base = traj.base if isinstance(traj, Repeated) else traj
        times = base.dense_times_s(0.01)
        with np.errstate(all="ignore"):
            sampled = base.sample(times)
        arrays = (sampled.pos_enu_m, sampled.vel_enu_mps, sampled.acc_enu_mps2)
        if not all(np.all(np.isfinite(x)) for x in arrays):
            raise FieldProblems([(("trajectory",), "produces non-finite values: check its magnitudes")])
        z = sampled.pos_enu_m[:, 2]
        if np.min(z) < MIN_ALTITUDE_M:
            k = int(np.argmin(z))
            raise FieldProblems(
                [
                    (
                        ("trajectory",),
                        f"goes down to z = {z[k]:.2f} m at t = {times[k]:.2f} s: references must stay above "
                        f"{MIN_ALTITUDE_M} m (ENU z above the take-off point)",
                    )
                ]
            )
        self._trajectory = traj
        return self

    def trajectory_obj(self) -> Trajectory:
        """The trajectory, built once at validation (repeats included)."""
        if self._trajectory is None:  # only for a Mission made without validation (model_construct)
            self._trajectory = Trajectory.from_config(self.trajectory)
        return self._trajectory

    @property
    def source_path(self) -> Path | None:
        """The file this mission was loaded from (None when built in code)."""
        return self._source

    def vehicle_model_path(self) -> Path:
        """Packaged model by name (``default_quad``) or a path (relative to the mission's folder or cwd)."""
        return _vehicle_model_path(self.vehicle_model, self._source)


def _vehicle_model_path(value: str, source: Path | None) -> Path:
    path = Path(value)
    if not path.suffix and len(path.parts) == 1:
        return PACKAGED_MODELS_DIR / f"{value}.yaml"
    if path.is_absolute():
        return path
    if source is not None and (source.parent / path).exists():
        return source.parent / path
    return path


# ---------------------------------------------------------------------------------------------- errors
# The plant's judgement of a ``plant:`` block (mapping, the mission's folder) -> its problems at locations inside
# the block, in the words of flightcore.problems (the mission's own). The onboard companion never imports the
# plant: the tools that fly or check missions pass ``plant.config.check_plant_block``.
PlantCheck = Callable[[dict[str, Any], Path | None], list[FieldProblem]]


def _plant_problems(check: PlantCheck, block: dict[str, Any], base_dir: Path | None, root: yaml.Node | None,
                    source: str) -> list[Problem]:
    """The plant's judgement of the ``plant:`` block, each problem at its line (``plant.wind.mean_ned_mps[0]``)."""
    return located(check(block, base_dir)[:MAX_PROBLEMS], source, root, ("plant",))


def parse_mission(text: str, source: str = "<string>", check_vehicle_model: bool = True,
                  check_plant: PlantCheck | None = None) -> Mission:
    """Validate mission YAML text; raises MissionError naming ``source``, line, column and field.

    ``check_plant`` (``plant.config.check_plant_block``, for ``check`` and ``fly``) also judges the ``plant:``
    block as the plant will, so that its problems come with their lines and before anything is flown."""
    return mission_from_document(load_document(text, source), check_vehicle_model, check_plant)


def mission_from_document(doc: MissionDocument, check_vehicle_model: bool = True,
                          check_plant: PlantCheck | None = None) -> Mission:
    """The mission a document (``companion.mission.document``) describes, validated as ``parse_mission`` says."""
    root, data, source = doc.root, doc.data, doc.source
    problems: list[Problem] = []
    omitted = 0
    try:
        mission = Mission.model_validate(data)
    except ValidationError as exc:
        found, omitted = field_problems(exc, Mission)
        problems = located(found, source, root)
    if check_plant is not None and isinstance(data.get("plant"), dict):  # with the rest: every problem at once
        base_dir = Path(source).parent if source != "<string>" else None
        problems += _plant_problems(check_plant, data["plant"], base_dir, root, source)
    if problems or omitted:
        raise MissionError(problems, omitted)
    mission._source = Path(source) if source != "<string>" else None
    if check_vehicle_model:
        path = mission.vehicle_model_path()
        if not path.is_file():
            mark, shown = locate(root, ("vehicle_model",))
            known = sorted(p.stem for p in PACKAGED_MODELS_DIR.glob("*.yaml"))
            hint = suggest(mission.vehicle_model, known)
            raise MissionError(
                [
                    Problem(
                        source,
                        mark.line + 1,
                        mark.column + 1,
                        shown,
                        f"no vehicle model file {cut(str(path), 200)!r}{hint}; packaged models: "
                        + (", ".join(known) or "none"),
                    )
                ]
            )
    return mission


def plant_problems(mission: Mission, check: PlantCheck) -> list[Problem]:
    """``check``'s problems with the mission's ``plant`` block as it is now (``fly --fault`` adds to it), at
    their lines in the mission's file where the file spells them out."""
    block = mission.plant or {}
    source = mission.source_path
    root = None
    if source is not None:
        try:
            root = load_nodes(source.read_text(encoding="utf-8"), str(source))[0]
        except (OSError, UnicodeDecodeError, MissionError):
            root = None  # the file changed since it was loaded: the problems keep their fields, at line 1
    where = str(source) if source is not None else "<mission>"
    found = _plant_problems(check, block, source.parent if source is not None else None, root, where)
    return sorted(found, key=lambda p: (p.line or 0, p.column or 0, p.field))


def load_mission(path: str | Path, check_vehicle_model: bool = True, check_plant: PlantCheck | None = None
                 ) -> Mission:
    """Load and validate a mission file; every problem is reported in one MissionError."""
    return mission_from_document(read_document(path), check_vehicle_model, check_plant)


def build_trajectory(cfg: Any) -> Trajectory:
    """A trajectory from its mission block: a mapping is validated first (TrajectoryError or pydantic's
    ValidationError on bad input), a validated config is built as it is."""
    if isinstance(cfg, dict):
        cfg = validate_trajectory_config(dict(cfg))
    return Trajectory.from_config(cfg)


__all__ = [
    "Mission",
    "MissionError",
    "Problem",
    "build_trajectory",
    "load_mission",
    "mission_from_document",
    "parse_mission",
    "plant_problems",
    "validate_trajectory_config",
]
