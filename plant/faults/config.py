"""The ``faults:`` list of a plant conditions document (a mission's ``plant:`` block): what goes wrong, when.

Each fault has a ``kind``, a ``start_s`` and a ``duration_s`` on the plant clock, counted from the first
Offboard engagement (``after: offboard``, the default, so mission authors think in mission time) or from boot
(``after: boot``). A fault is either a mapping or the command-line string ``KIND@START+DURATION[:key=value,...]``
(vectors as ``1/0/0``), e.g. ``packet_loss@2+3:loss_pct=30,burst_len=4``. Errors name the fault and the field.
See docs/faults.md.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal

import yaml
from pydantic import ConfigDict, Field, TypeAdapter, ValidationError, field_validator, model_validator

from flightcore.problems import inline
from flightcore.strict import StrictModel, field_problems
from flightcore.yaml_safe import safe_load

SENSORS = ("mocap", "flow", "attitude", "imu")
Vec3 = tuple[float, float, float]
_MAX_DURATION_S = 24 * 3600.0


class FaultSpecError(ValueError):
    """A ``--fault`` string that cannot be read; the message names the spec and the field."""


class _Fault(StrictModel):
    model_config = ConfigDict(frozen=True)

    start_s: float = Field(ge=0.0, le=_MAX_DURATION_S, allow_inf_nan=False, description="s after the reference")
    duration_s: float = Field(gt=0.0, le=_MAX_DURATION_S, allow_inf_nan=False)
    after: Literal["offboard", "boot"] = "offboard"

    def label(self) -> str:
        """``kind@start+duration`` with the fault's own fields: what events and STATUSTEXT say."""
        extra = ",".join(f"{k}={_fmt(v)}" for k, v in self.model_dump(exclude={"kind", "start_s", "duration_s",
                                                                               "after"}).items())
        return f"{self.kind}@{_fmt(self.start_s)}+{_fmt(self.duration_s)}" + (f":{extra}" if extra else "")


def _fmt(v: Any) -> str:
    if isinstance(v, tuple | list):
        return "/".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


class _LinkFault(_Fault):
    link: Literal["both", "offboard", "gcs"] = Field(default="both", description="which of the plant's links")
    direction: Literal["both", "in", "out"] = Field(default="both", description="in: to the plant; out: from it")


class LinkLoss(_LinkFault):
    """Every datagram of the link(s) lost."""

    kind: Literal["link_loss"]


class PacketLoss(_LinkFault):
    """``loss_pct`` of the datagrams lost, in bursts of ``burst_len`` on average (1: independent losses)."""

    kind: Literal["packet_loss"]
    loss_pct: float = Field(gt=0.0, le=100.0, allow_inf_nan=False)
    burst_len: float = Field(default=1.0, ge=1.0, le=10_000.0, allow_inf_nan=False, description="datagrams")


class Latency(_LinkFault):
    """Each datagram delayed by ``delay_ms`` plus a uniform ``jitter_ms`` draw; order is kept."""

    kind: Literal["latency"]
    delay_ms: float = Field(default=0.0, ge=0.0, le=10_000.0, allow_inf_nan=False)
    jitter_ms: float = Field(default=0.0, ge=0.0, le=10_000.0, allow_inf_nan=False)


class Duplicate(_LinkFault):
    """``dup_pct`` of the datagrams delivered twice."""

    kind: Literal["duplicate"]
    dup_pct: float = Field(gt=0.0, le=100.0, allow_inf_nan=False)


class Reorder(_LinkFault):
    """``reorder_pct`` of the datagrams held back ``delay_ms`` so that later ones overtake them."""

    kind: Literal["reorder"]
    reorder_pct: float = Field(gt=0.0, le=100.0, allow_inf_nan=False)
    delay_ms: float = Field(default=30.0, gt=0.0, le=10_000.0, allow_inf_nan=False)


class SensorDropout(_Fault):
    """The sensor gives no new sample; its messages stop and its SYS_STATUS health bit goes unhealthy."""

    kind: Literal["sensor_dropout"]
    sensor: Literal["mocap", "flow", "attitude", "imu"]


class _SensorVecFault(_Fault):
    sensor: Literal["mocap", "flow", "attitude", "imu"]
    channel: Literal["main", "gyro", "accel"] = Field(default="main", description="imu: gyro or accel")

    @model_validator(mode="after")
    def _channel(self) -> _SensorVecFault:
        if self.sensor == "imu" and self.channel == "main":
            raise ValueError("channel: the imu has channels gyro and accel: say which")
        if self.sensor != "imu" and self.channel != "main":
            raise ValueError(f"channel: {self.sensor} has one channel (main), not {self.channel}")
        return self


class SensorBias(_SensorVecFault):
    """A bias step added to the sensor's configured bias, in its own frame and unit (mocap m NED, flow m/s
    body FRD, attitude rad body roll/pitch/yaw, imu rad/s or m/s^2 body FRD)."""

    kind: Literal["sensor_bias"]
    bias: Vec3

    @field_validator("bias", mode="before")
    @classmethod
    def _bias(cls, v: Any) -> Vec3:
        return _vec3(v)


class SensorOutliers(_SensorVecFault):
    """``prob_pct`` of the samples off by ``magnitude`` (sensor units) in a random direction."""

    kind: Literal["sensor_outliers"]
    prob_pct: float = Field(gt=0.0, le=100.0, allow_inf_nan=False)
    magnitude: float = Field(gt=0.0, le=1000.0, allow_inf_nan=False)


class WindGust(_Fault):
    """A gust pulse added to the modelled wind: ``peak_mps`` along ``direction_ned`` over ``duration_s``."""

    kind: Literal["wind_gust"]
    peak_mps: float = Field(gt=0.0, le=50.0, allow_inf_nan=False)
    direction_ned: Vec3 = (1.0, 0.0, 0.0)
    shape: Literal["one_minus_cosine", "step", "triangle"] = "one_minus_cosine"

    @field_validator("direction_ned", mode="before")
    @classmethod
    def _direction(cls, v: Any) -> Vec3:
        vec = _vec3(v)
        if math.hypot(*vec) < 1e-9:
            raise ValueError("must not be the zero vector")
        return vec


class WeakMotor(_Fault):
    """Rotor ``rotor`` (0-based, the airframe's order) gives ``thrust_loss_pct`` less thrust."""

    kind: Literal["weak_motor"]
    rotor: int = Field(ge=0, le=15)
    thrust_loss_pct: float = Field(gt=0.0, le=100.0, allow_inf_nan=False)


class AttitudeStuck(_Fault):
    """The 100 Hz attitude loop's outputs frozen (motor commands held)."""

    kind: Literal["attitude_stuck"]


class AttitudeSlow(_Fault):
    """The attitude loop runs at 1/``divisor`` of 100 Hz (motor commands held in between)."""

    kind: Literal["attitude_slow"]
    divisor: int = Field(ge=2, le=100)


FaultConfig = Annotated[
    LinkLoss | PacketLoss | Latency | Duplicate | Reorder | SensorDropout | SensorBias | SensorOutliers
    | WindGust | WeakMotor | AttitudeStuck | AttitudeSlow,
    Field(discriminator="kind"),
]
LINK_KINDS = ("link_loss", "packet_loss", "latency", "duplicate", "reorder")
KINDS = (*LINK_KINDS, "sensor_dropout", "sensor_bias", "sensor_outliers", "wind_gust", "weak_motor",
         "attitude_stuck", "attitude_slow")
_ADAPTER: TypeAdapter[Any] = TypeAdapter(FaultConfig)


def _vec3(v: Any) -> Vec3:
    if isinstance(v, str):
        v = [x for x in re.split(r"[/,\s]+", v.strip("[]() ")) if x]
    if isinstance(v, int | float) and not isinstance(v, bool):
        v = [v, v, v]
    if not isinstance(v, list | tuple) or len(v) != 3:
        raise ValueError(f"need three numbers (x, y, z), got {v!r}")
    try:
        out = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"need three numbers (x, y, z), got {v!r}") from None
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"must be finite, got {v!r}")
    return out  # type: ignore[return-value]


_SPEC = re.compile(r"^\s*(?P<kind>[a-z_]+)\s*@\s*(?P<start>[^+:]+)\+(?P<duration>[^:]+)(?::(?P<rest>.*))?$")


def _split_items(text: str) -> list[str]:
    """``a=1,b=[1, 2, 3]`` -> ["a=1", "b=[1, 2, 3]"]: commas inside brackets belong to the value."""
    items, depth, current = [], 0, []
    for ch in text:
        depth += (ch in "[(") - (ch in "])")
        if ch == "," and depth <= 0:
            items.append("".join(current))
            current = []
        else:
            current.append(ch)
    items.append("".join(current))
    return items


def parse_fault_spec(text: str) -> dict[str, Any]:
    """``KIND@START+DURATION[:key=value,...]`` -> the mapping a ``faults:`` entry holds (not yet validated)."""
    m = _SPEC.match(text)
    if m is None:
        raise FaultSpecError(f"{text!r}: expected KIND@START+DURATION[:key=value,...], "
                             f"e.g. packet_loss@2+3:loss_pct=30 (kinds: {', '.join(KINDS)})")
    out: dict[str, Any] = {"kind": m["kind"], "start_s": m["start"].strip(), "duration_s": m["duration"].strip()}
    for item in _split_items(m["rest"] or ""):
        if not item.strip():
            continue
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise FaultSpecError(f"{text!r}: {item!r} is not key=value")
        value = value.strip()
        try:
            parsed = safe_load(value) if "/" not in value else value  # a [[[[... value: text, not a crash
        except yaml.YAMLError:
            parsed = value
        out[key.strip()] = parsed
    return out


def validate_fault(value: Any, where: str = "fault") -> Any:
    """One ``faults:`` entry (a mapping or a spec string) -> its model; ValueError naming fault and field."""
    if isinstance(value, _Fault):
        return value
    name = value if isinstance(value, str) else (value.get("kind") if isinstance(value, dict) else None)
    try:
        data = parse_fault_spec(value) if isinstance(value, str) else value
    except FaultSpecError as exc:
        raise FaultSpecError(f"{where} {exc}") from None
    try:
        return _ADAPTER.validate_python(data)
    except ValidationError as exc:
        raise FaultSpecError(f"{where} {name or data!r}: {inline(field_problems(exc, FaultConfig)[0])}") from None


def validate_faults(values: Any) -> list[Any]:
    if values is None:
        return []
    if not isinstance(values, list | tuple):
        raise FaultSpecError(f"faults must be a list, got {type(values).__name__}")
    return [validate_fault(v, f"#{i}") for i, v in enumerate(values)]
