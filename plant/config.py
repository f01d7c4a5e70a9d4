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
    pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0


class Mismatch(_Strict):
    """Scales applied to the airframe's true parameters (model-mismatch studies)."""

    mass_scale: float = Field(default=1.0, gt=0.2, lt=5.0)
    drag_scale: float = Field(default=1.0, ge=0.0, lt=10.0)
    thrust_scale: float = Field(default=1.0, gt=0.2, lt=5.0)


class PlantConfig(_Strict):
    airframe: str = "default_quad"
    mismatch: Mismatch = Field(default_factory=Mismatch)
    wind: WindConfig = Field(default_factory=WindConfig)
    sensors: SensorsConfig = Field(default_factory=SensorsConfig)
    seed: int = Field(default=0, ge=0)
    home: HomeConfig = Field(default_factory=HomeConfig)
    initial: InitialState = Field(default_factory=InitialState)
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


def load_plant_config(path: str | Path) -> PlantConfig:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise PlantConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except ValueError as exc:  # not UTF-8 text, a NUL in the name
        raise PlantConfigError(f"{path}: cannot read: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark else ""
        raise PlantConfigError(f"{path}{where}: invalid YAML: {getattr(exc, 'problem', exc)}") from None
    return plant_config_from_mapping(data, str(path), base_dir=path.parent)
