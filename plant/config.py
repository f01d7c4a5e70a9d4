"""The plant's conditions file: which airframe, what world (wind), which sensors, which seed.

A mission's ``plant:`` block is exactly this document; errors name the file and the field.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from plant.dynamics.wind import WindConfig
from plant.faults.config import FaultConfig, validate_faults
from plant.sensors.sensors import SensorsConfig


class PlantConfigError(ValueError):
    pass


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class HomeConfig(_Strict):
    lat_deg: float = Field(default=47.397742, ge=-90.0, le=90.0)
    lon_deg: float = Field(default=8.545594, ge=-180.0, le=180.0)
    alt_amsl_m: float = Field(default=488.0, ge=-500.0, le=9000.0)


class InitialState(_Strict):
    """Where the vehicle stands at start. ``yaw_rad`` is the NED heading (0 = north, pi/2 = east): PX4 SITL
    starts facing north, so 0 is PX4's start."""

    pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = Field(default=0.0, allow_inf_nan=False)


class Mismatch(_Strict):
    """Scales applied to the airframe's true parameters (model-mismatch studies)."""

    mass_scale: float = Field(default=1.0, gt=0.2, lt=5.0)
    drag_scale: float = Field(default=1.0, ge=0.0, lt=10.0)
    thrust_scale: float = Field(default=1.0, gt=0.2, lt=5.0)


class ClockConfig(_Strict):
    """The plant clock against the wall in real time. PX4 lockstep SITL runs at 0.85-0.993 of wall time,
    depending on load (issue 13): a companion that assumes the autopilot's clock keeps up with its own must
    meet one that does not. The rate is drawn per ``period_s`` of plant time, ``rate * (1 + jitter * n)`` with
    n standard normal (cut at +-3, seeded), and each pacing step's wall target is moved by a normal of std
    ``step_jitter_ms`` (noise, not drift). Ignored in lockstep (until the wall-clock fallback paces) and when
    free-running; ``--speed`` multiplies the rate."""

    rate: float = Field(default=1.0, ge=0.05, le=20.0, allow_inf_nan=False, description="plant s per wall s")
    jitter: float = Field(default=0.0, ge=0.0, le=0.3, allow_inf_nan=False,
                          description="relative std of the rate, redrawn every period_s")
    period_s: float = Field(default=2.0, ge=0.05, le=3600.0, allow_inf_nan=False,
                            description="plant seconds between two draws of the rate")
    step_jitter_ms: float = Field(default=0.0, ge=0.0, le=50.0, allow_inf_nan=False,
                                  description="std of each pacing step's wall-time jitter")

    @property
    def is_wall(self) -> bool:
        """The default: the plant clock is the wall clock (times ``--speed``)."""
        return self.rate == 1.0 and self.jitter == 0.0 and self.step_jitter_ms == 0.0


class PlantConfig(_Strict):
    airframe: str = "default_quad"
    mismatch: Mismatch = Field(default_factory=Mismatch)
    wind: WindConfig = Field(default_factory=WindConfig)
    sensors: SensorsConfig = Field(default_factory=SensorsConfig)
    seed: int = Field(default=0, ge=0)
    home: HomeConfig = Field(default_factory=HomeConfig)
    initial: InitialState = Field(default_factory=InitialState)
    clock: ClockConfig = Field(default_factory=ClockConfig)
    params: dict[str, float] = Field(default_factory=dict, description="autopilot parameter overrides")
    faults: list[FaultConfig] = Field(default_factory=list, description="injected faults (docs/faults.md)")

    @field_validator("faults", mode="before")
    @classmethod
    def _faults(cls, v: Any) -> list[Any]:
        """Mappings or ``KIND@START+DURATION:k=v`` strings; errors name the fault and its field."""
        return validate_faults(v)


def plant_config_from_mapping(data: Any, source: str = "plant conditions", base_dir: Path | None = None) -> PlantConfig:
    """Validate a conditions mapping; relative files in it (a wind series) resolve against ``base_dir``."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise PlantConfigError(f"{source}: must be a mapping, got {type(data).__name__}")
    try:
        context = {"base_dir": base_dir} if base_dir is not None else None
        return PlantConfig.model_validate(data, context=context)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '<root>'}: {err['msg'].removeprefix('Value error, ')}"
            for err in exc.errors()
        )
        raise PlantConfigError(f"{source}: {problems}") from None


CONDITIONS_DIR = Path(__file__).resolve().parent / "conditions"  # packaged presets, e.g. px4_sih


def packaged_conditions() -> list[str]:
    """The names of the packaged conditions presets (``plant/conditions/<name>.yaml``)."""
    return sorted(p.stem for p in CONDITIONS_DIR.glob("*.yaml"))


def load_plant_config(path: str | Path) -> PlantConfig:
    """A conditions file, or a packaged preset by name (``px4_sih``) when no such file exists."""
    path = Path(path)
    packaged = CONDITIONS_DIR / f"{path.name}.yaml"
    if not path.exists() and path.name == str(path) and not path.suffix and packaged.is_file():
        path = packaged
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        names = ", ".join(packaged_conditions())
        raise PlantConfigError(f"{path}: cannot read: {exc.strerror} (packaged conditions: {names})") from None
    except ValueError as exc:  # not UTF-8 text, a NUL in the name
        raise PlantConfigError(f"{path}: cannot read: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark else ""
        raise PlantConfigError(f"{path}{where}: invalid YAML: {getattr(exc, 'problem', exc)}") from None
    return plant_config_from_mapping(data, str(path), base_dir=path.parent)
