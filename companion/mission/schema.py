"""Mission files: YAML validated by pydantic, every problem reported as ``file:line:col: field: message``.

Scalars are strict (a quoted ``"40"`` is not a number, ``yes`` is not an integer), NaN and infinity are
refused, unknown fields are refused everywhere (with the closest known name suggested). Line numbers come from
composing the YAML node tree alongside the data and walking it with pydantic's error locations.
"""

from __future__ import annotations

import difflib
import math
import re
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol, Union

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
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
from companion.mission.trajectories import TRAJECTORY_TYPES, Repeated, Trajectory, TrajectoryError
from companion.model.vehicle_model import _PACKAGED as _PACKAGED_VEHICLE_MODELS
from flightcore.yaml_safe import dotted, locate, short_repr

MAX_HORIZON_S = 5.0  # a prediction horizon longer than this is a typo, not a tuning
MAX_TRACK_S = 3600.0  # no battery lasts longer
MIN_ALTITUDE_M = 0.1  # references below this (ENU z above the take-off point) would fly into the ground
PAPER_PAIRS: dict[str, tuple[float, int]] = {"lmpc": (40.0, 70), "nmpc": (20.0, 30)}  # {rate Hz, steps}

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


class _FieldProblems(ValueError):
    """Raised from model validators: problems at locations relative to the model being validated."""

    def __init__(self, problems: list[tuple[tuple[str | int, ...], str]]):
        super().__init__("; ".join(f"{_dotted(loc)}: {msg}" if loc else msg for loc, msg in problems))
        self.problems = problems


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# ---------------------------------------------------------------------------------------------- controller
class Weights(_Strict):
    """MPC cost weights; any left out take the controller's tuned defaults."""

    q_pos: NonNegVec3 | None = None
    q_vel: NonNegVec3 | None = None
    q_att: NonNegVec2 | None = None
    r_att: PosVec2 | None = None
    r_thrust: Pos | None = None


class ControllerConfig(_Strict):
    type: Literal["lmpc", "nmpc", "auto"] = "auto"
    rate_hz: Annotated[float, Strict(), Field(gt=0.0, le=100.0)] | None = None
    horizon_steps: Annotated[int, Strict(), Field(ge=1, le=200)] | None = None
    weights: Weights = Field(default_factory=Weights)
    max_error_matters: Bool = False
    reference_mode: Literal["full", "position"] = "full"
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
            raise _FieldProblems(problems)
        if self.type != "auto":  # a fixed controller gets concrete values; `auto` waits for the recipe
            self.rate_hz, self.horizon_steps = self.pair(self.type)
        return self

    def pair(self, kind: str) -> tuple[float, int]:
        """(rate Hz, horizon steps) for ``kind``: the file's values if given, else the paper's tuned pair."""
        rate, steps = PAPER_PAIRS[kind]
        return float(self._given.get("rate_hz", rate)), int(self._given.get("horizon_steps", steps))


# ---------------------------------------------------------------------------------------------- trajectories
class _TrajBase(_Strict):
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
            raise _FieldProblems([(("speed_mps",), "give exactly one of speed_mps or period_s")])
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


def _too_many(field: str, n: int, limit: int, what: str) -> _FieldProblems:
    return _FieldProblems(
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
            raise _FieldProblems(
                [
                    (
                        ("durations_s",),
                        f"needs {len(self.waypoints_enu_m) - 1} entries (one per segment between "
                        f"{len(self.waypoints_enu_m)} waypoints), got {len(self.durations_s)}",
                    )
                ]
            )
        return self


class GateConfig(_Strict):
    centre_enu_m: Vec3
    yaw_rad: Num = 0.0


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
                raise _FieldProblems([(("back_at_s",), f"must be > step_at_s ({self.step_at_s} s)")])
            last = self.back_at_s
        if self.duration_s <= last:
            raise _FieldProblems([(("duration_s",), f"must be > the last jump at {last} s")])
        return self


IdentifyAxis = Literal["roll", "pitch", "yaw", "thrust"]


class IdentifyAmplitudes(_Strict):
    """Pulse heights: attitude in rad, thrust as a fraction of the hover thrust (a 0.3 rad yaw doublet of 0.6 s
    pulses saturates the plant's yaw rate: its fit said tau 0.42 s, gain 1.23 for a true 0.27 s, 1.02)."""

    roll: Annotated[float, Strict(), Field(gt=0.0, le=0.3)] = 0.1
    pitch: Annotated[float, Strict(), Field(gt=0.0, le=0.3)] = 0.1
    yaw: Annotated[float, Strict(), Field(gt=0.0, le=0.8)] = 0.2
    thrust: Annotated[float, Strict(), Field(gt=0.0, le=0.3)] = 0.1


class IdentifyPulses(_Strict):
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
class FaultsConfig(_Strict):
    """What the companion does when its state cannot be trusted (docs/missions.md, `faults`)."""

    resume: Bool = False  # re-engage Offboard and continue the mission when the fault clears
    stale_after_s: Annotated[float, Strict(), Field(ge=0.05, le=5.0)] = 0.5  # no position/attitude this long
    hold_s: Annotated[float, Strict(), Field(ge=0.0, le=10.0)] = 1.0  # safe setpoint, then the autopilot's Hold


# ---------------------------------------------------------------------------------------------- estimation
NoiseM = Annotated[float, Strict(), Field(gt=0.0, le=10.0)]


class EstimationConfig(_Strict):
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


class Mission(_Strict):
    name: Annotated[str, Strict(), Field(min_length=1, max_length=100, pattern=r"^[^/\\]+$")]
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
        from companion.link.autopilot import check_stream_rates  # pymavlink only when a mission sets rates

        if rates_hz:
            check_stream_rates(rates_hz)
        return rates_hz

    @model_validator(mode="after")
    def _build(self) -> Mission:
        try:
            traj = Trajectory.from_config(self.trajectory)
        except TrajectoryError as exc:
            raise _FieldProblems([(("trajectory", *exc.loc), str(exc))]) from exc
        if traj.duration_s > MAX_TRACK_S:
            raise _FieldProblems(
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
            raise _FieldProblems([(("trajectory",), "produces non-finite values: check its magnitudes")])
        z = sampled.pos_enu_m[:, 2]
        if np.min(z) < MIN_ALTITUDE_M:
            k = int(np.argmin(z))
            raise _FieldProblems(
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
        return _PACKAGED_VEHICLE_MODELS / f"{value}.yaml"
    if path.is_absolute():
        return path
    if source is not None and (source.parent / path).exists():
        return source.parent / path
    return path


# ---------------------------------------------------------------------------------------------- errors
class PlantProblem(Protocol):
    """One problem of a ``plant:`` block as the plant's check reports it (``plant.config.PlantProblem``)."""

    @property
    def loc(self) -> tuple[str | int, ...]: ...  # inside the block
    @property
    def message(self) -> str: ...  # the plant's own wording
    @property
    def error(self) -> dict[str, Any] | None: ...  # the pydantic error behind it, for the mission's wording
    @property
    def known(self) -> tuple[str, ...]: ...  # an unknown field's known siblings


# The plant's judgement of a ``plant:`` block (mapping, the mission's folder) -> its problems. The onboard
# companion never imports the plant: the tools that fly or check missions pass ``plant.config.check_plant_block``.
PlantCheck = Callable[[dict[str, Any], Path | None], list[PlantProblem]]


def _dotted(loc: tuple[str | int, ...]) -> str:
    return dotted(loc)


def _locate(root: yaml.Node, loc: tuple[str | int, ...], at_key: bool) -> tuple[yaml.Mark, str]:
    """Walk the YAML nodes along a pydantic location; returns the best mark and the displayed field path."""
    return locate(root, loc, at_key)


def _type_at(loc: tuple[str | int, ...]) -> Any:
    """The schema type at a pydantic location (following discriminator tags), for suggesting field names."""
    tp: Any = Mission
    for elem in loc:
        tp = _unwrap(tp)
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            if elem not in tp.model_fields:
                return None
            tp = tp.model_fields[elem].annotation
            continue
        if typing.get_origin(tp) in (Union, types.UnionType):
            members = [m for m in typing.get_args(tp) if isinstance(m, type) and issubclass(m, BaseModel)]
            tagged = [m for m in members if "type" in m.model_fields and elem in _literal_values(m, "type")]
            if tagged:
                tp = tagged[0]
                continue
            return None
        if typing.get_origin(tp) in (list, tuple) and isinstance(elem, int):
            tp = typing.get_args(tp)[0]
            continue
        return None
    return _unwrap(tp)


def _unwrap(tp: Any) -> Any:
    while True:
        origin = typing.get_origin(tp)
        if origin is Annotated:
            tp = typing.get_args(tp)[0]
        elif origin in (Union, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(args) != 1:
                return tp
            tp = args[0]
        else:
            return tp


def _literal_values(model: type[BaseModel], field: str) -> tuple[Any, ...]:
    return typing.get_args(_unwrap(model.model_fields[field].annotation))


def _suggest(word: Any, choices: list[str]) -> str:
    if not isinstance(word, str) or len(word) > 100:  # a list, or a page of text: no name is close to it
        return ""
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


# What YAML 1.1 reads as text though it looks like a number: an exponent without a dot or without a sign
_EXPONENT_TEXT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def _number_hint(value: Any, integer: bool = False) -> str:
    """How to write ``1e9`` so that YAML reads a number (PyYAML follows YAML 1.1: ``1.0e+9``, not ``1e9``)."""
    if not isinstance(value, str) or not _EXPONENT_TEXT.fullmatch(value.strip()):
        return ""
    text = value.strip()
    number = float(text)
    plain = str(int(number)) if number.is_integer() and abs(number) < 1e16 else repr(number)
    if integer:
        return f": write {plain} (YAML 1.1 reads {text} as text)" if number.is_integer() else ""
    mantissa, _, exponent = text.lower().partition("e")
    mantissa += "0" if mantissa.endswith(".") else ("" if "." in mantissa else ".0")
    spelled = f"{mantissa}e{exponent if exponent[0] in '+-' else '+' + exponent}"
    also = f" or {plain}" if "e" not in plain and len(plain) <= 20 else ""
    return f": write {spelled}{also} (YAML 1.1 reads {text} as text: an exponent needs a dot and a sign)"


def _describe(err: dict[str, Any], known_fields: tuple[str, ...] | None = None) -> str:
    """A pydantic error in the file's terms; values are quoted at most ~80 characters (a YAML bomb's value,
    a page of text) and numbers YAML read as text say how to write them."""
    kind, ctx, value = err["type"], err.get("ctx", {}), err.get("input")
    got = short_repr(value)
    if kind == "missing":
        return "required field missing"
    if kind == "extra_forbidden":
        field = cut(str(err["loc"][-1]), 40)
        if known_fields is None:
            parent = _type_at(tuple(err["loc"][:-1]))
            known = (
                list(parent.model_fields) if isinstance(parent, type) and issubclass(parent, BaseModel) else []
            )
        else:
            known = list(known_fields)
        hint = _suggest(field, known)
        listed = f"; known fields: {', '.join(known)}" if known and not hint else ""
        return f"unknown field '{field}'{hint}{listed}"
    if kind == "union_tag_invalid":
        tag = ctx.get("tag")
        return (
            f"unknown trajectory type {short_repr(tag)}{_suggest(tag, list(TRAJECTORY_TYPES))}; known types: "
            + ", ".join(TRAJECTORY_TYPES)
        )
    if kind == "union_tag_not_found":
        return "missing 'type' (one of: " + ", ".join(TRAJECTORY_TYPES) + ")"
    if kind == "literal_error":
        options = re.findall(r"'([^']*)'", str(ctx.get("expected", "")))
        return f"must be one of {', '.join(options)}, got {got}{_suggest(value, options)}"
    simple = {
        "greater_than": lambda: f"must be > {ctx['gt']:g}, got {got}",
        "greater_than_equal": lambda: f"must be >= {ctx['ge']:g}, got {got}",
        "less_than": lambda: f"must be < {ctx['lt']:g}, got {got}",
        "less_than_equal": lambda: f"must be <= {ctx['le']:g}, got {got}",
        "finite_number": lambda: f"must be a finite number, got {got}",
        "float_type": lambda: f"must be a number, got {got}{_number_hint(value)}",
        "float_parsing": lambda: f"must be a number, got {got}{_number_hint(value)}",
        "int_type": lambda: f"must be an integer, got {got}{_number_hint(value, integer=True)}",
        "int_parsing": lambda: f"must be an integer, got {got}{_number_hint(value, integer=True)}",
        "int_from_float": lambda: f"must be a whole number, got {got}",
        "bool_type": lambda: f"must be true or false, got {got}",
        "bool_parsing": lambda: f"must be true or false, got {got}",
        "string_type": lambda: f"must be a string, got {got}",
        "list_type": lambda: f"must be a list, got {got}",
        "tuple_type": lambda: f"must be a list, got {got}",
        "dict_type": lambda: f"must be a mapping, got {got}",
        "model_type": lambda: f"must be a mapping of fields, got {got}",
        "model_attributes_type": lambda: f"must be a mapping of fields, got {got}",
        "string_pattern_mismatch": lambda: f"must not contain '/' or '\\', got {got}",
        "string_too_short": lambda: "must not be empty",
        "too_short": lambda: _length_message(ctx, value),
        "too_long": lambda: _length_message(ctx, value),
    }
    if kind in simple:
        return simple[kind]()
    if kind == "value_error" and isinstance(ctx.get("error"), ValueError):
        return cut(str(ctx["error"]))
    return cut(str(err["msg"]))


def _length_message(ctx: dict[str, Any], value: Any) -> str:
    lo, hi = ctx.get("min_length"), ctx.get("max_length")
    n = ctx.get("actual_length", len(value) if hasattr(value, "__len__") else "?")
    if lo is not None and lo == hi:
        return f"must have exactly {lo} items, got {n}"
    if lo is not None:
        return f"must have at least {lo} items, got {n}"
    return f"must have at most {hi} items, got {n}"


def _strip_tag(loc: tuple[str | int, ...]) -> tuple[str | int, ...]:
    """Drop the discriminator tag pydantic puts after "trajectory" (it is not a key of the file)."""
    if len(loc) >= 2 and loc[0] == "trajectory" and loc[1] in TRAJECTORY_TYPES:
        return (loc[0], *loc[2:])
    return loc


def _problems_from(exc: ValidationError, root: yaml.Node, source: str) -> tuple[list[Problem], int]:
    """The located problems (the first MAX_PROBLEMS errors) and how many errors were left out."""
    out: list[Problem] = []
    errors = exc.errors()
    for err in errors[:MAX_PROBLEMS]:
        loc = _strip_tag(tuple(err["loc"]))
        error = err.get("ctx", {}).get("error")
        if err["type"] == "value_error" and isinstance(error, _FieldProblems):
            items = [(loc + rel, msg, False) for rel, msg in error.problems]
        elif err["type"] == "union_tag_invalid":
            items = [((*loc, "type"), _describe(err), False)]
        else:
            items = [(loc, _describe(err), err["type"] == "extra_forbidden")]
        for item_loc, msg, at_key in items:
            mark, shown = _locate(root, item_loc, at_key)
            out.append(Problem(source, mark.line + 1, mark.column + 1, shown, msg))
    return out, max(0, len(errors) - MAX_PROBLEMS)


def _plant_problems(check: PlantCheck, block: dict[str, Any], base_dir: Path | None, root: yaml.Node | None,
                    source: str) -> list[Problem]:
    """The plant's judgement of the ``plant:`` block, each problem at its line (``plant.wind.mean_ned_mps[0]``)
    and in the mission's wording where the plant reports a pydantic error."""
    out: list[Problem] = []
    for item in check(block, base_dir)[:MAX_PROBLEMS]:
        err = item.error
        own = err is None or err["type"] in ("union_tag_invalid", "union_tag_not_found")
        message = cut(item.message) if own else _describe(err, item.known)
        loc = ("plant", *item.loc)
        if root is None:
            out.append(Problem(source, 1, 1, _dotted(loc), message))
            continue
        mark, shown = _locate(root, loc, err is not None and err["type"] == "extra_forbidden")
        out.append(Problem(source, mark.line + 1, mark.column + 1, shown, message))
    return out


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
        problems, omitted = _problems_from(exc, root, source)
    if check_plant is not None and isinstance(data.get("plant"), dict):  # with the rest: every problem at once
        base_dir = Path(source).parent if source != "<string>" else None
        problems += _plant_problems(check_plant, data["plant"], base_dir, root, source)
    if problems or omitted:
        raise MissionError(problems, omitted)
    mission._source = Path(source) if source != "<string>" else None
    if check_vehicle_model:
        path = mission.vehicle_model_path()
        if not path.is_file():
            mark, shown = _locate(root, ("vehicle_model",), False)
            known = sorted(p.stem for p in _PACKAGED_VEHICLE_MODELS.glob("*.yaml"))
            hint = _suggest(mission.vehicle_model, known)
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
    return sorted(found, key=lambda p: (p.line, p.column, p.field))


def load_mission(path: str | Path, check_vehicle_model: bool = True, check_plant: PlantCheck | None = None
                 ) -> Mission:
    """Load and validate a mission file; every problem is reported in one MissionError."""
    return mission_from_document(read_document(path), check_vehicle_model, check_plant)


from companion.mission.reference import MissionReference, ReferenceSample, mission_reference  # noqa: E402

__all__ = [
    "Mission",
    "MissionError",
    "MissionReference",
    "Problem",
    "ReferenceSample",
    "load_mission",
    "mission_from_document",
    "mission_reference",
    "parse_mission",
    "plant_problems",
    "validate_trajectory_config",
]
