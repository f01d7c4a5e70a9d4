"""The plant's conditions file: which airframe, what world (wind), which sensors, which seed.

A mission's ``plant:`` block is exactly this document; errors name the file, the line and the field
(``check_plant_block`` gives them to ``mpcflight check`` and ``fly``, which place them in the mission's file).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import Field, ValidationError, field_validator

from flightcore.problems import FieldProblem, located, render, suggest, yaml_problem
from flightcore.strict import StrictModel, field_problems
from flightcore.yaml_safe import load_with_nodes
from plant.dynamics.airframe import AIRFRAMES_DIR, available_airframes, resolve_airframe_path
from plant.dynamics.wind import WindConfig
from plant.faults.config import FaultConfig, validate_faults
from plant.preflight import build_airframe, check_faults
from plant.sensors.sensors import SensorsConfig

# One problem of a conditions mapping, at its location in it (for a caller that knows the lines), worded as
# every file's problems are (flightcore.problems.describe)
PlantProblem = FieldProblem


class PlantConfigError(ValueError):
    """Conditions the plant cannot run; ``problems`` has each schema problem with its location."""

    def __init__(self, message: str, problems: list[PlantProblem] | None = None) -> None:
        super().__init__(message)
        self.problems = problems or []


class HomeConfig(StrictModel):
    lat_deg: float = Field(default=47.397742, ge=-90.0, le=90.0)
    lon_deg: float = Field(default=8.545594, ge=-180.0, le=180.0)
    alt_amsl_m: float = Field(default=488.0, ge=-500.0, le=9000.0)


class InitialState(StrictModel):
    """Where the vehicle stands at start. ``yaw_rad`` is the NED heading (0 = north, pi/2 = east): PX4 SITL
    starts facing north, so 0 is PX4's start."""

    pos_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = Field(default=0.0, allow_inf_nan=False)


class Mismatch(StrictModel):
    """Scales applied to the airframe's true parameters (model-mismatch studies)."""

    mass_scale: float = Field(default=1.0, gt=0.2, lt=5.0)
    drag_scale: float = Field(default=1.0, ge=0.0, lt=10.0)
    thrust_scale: float = Field(default=1.0, gt=0.2, lt=5.0)


class ClockConfig(StrictModel):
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


class PlantConfig(StrictModel):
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
        message = f"must be a mapping, got {type(data).__name__}"
        raise PlantConfigError(f"{source}: {message}", [PlantProblem((), message)])
    try:
        context = {"base_dir": base_dir} if base_dir is not None else None
        return PlantConfig.model_validate(data, context=context)
    except ValidationError as exc:
        found = field_problems(exc, PlantConfig)[0]  # as many as anyone reads: a million bad items is one mistake
        raise PlantConfigError(render(located(found, source)), found) from None


def check_plant_block(data: dict[str, Any], base_dir: Path | None = None) -> list[PlantProblem]:
    """Everything ``python -m plant --check`` judges of a conditions mapping (the schema, the airframe with its
    mismatch, the faults against the airframe and the sensors), as problems at their locations; [] if it runs.
    ``mpcflight check`` and ``fly`` call this on a mission's ``plant:`` block to report them at their lines."""
    # an unknown airframe is reported with the schema's problems: every problem of the block at once
    unknown = _unknown_airframe(data.get("airframe") if isinstance(data, dict) else None)
    try:
        cfg = plant_config_from_mapping(data, "plant", base_dir)
    except PlantConfigError as exc:
        found = exc.problems or [PlantProblem((), str(exc).removeprefix("plant: "))]
        return found + ([unknown] if unknown and not any(p.loc[:1] == ("airframe",) for p in found) else [])
    if unknown:
        return [unknown]
    try:
        airframe = build_airframe(cfg)
    except (ValueError, OSError) as exc:
        return [PlantProblem(("airframe",), str(exc))]
    try:
        check_faults(cfg, airframe)
    except (ValueError, OSError) as exc:
        return [PlantProblem(("faults",), str(exc).removeprefix("faults: "))]
    return []


def _unknown_airframe(name: Any) -> PlantProblem | None:
    """A packaged airframe's name that names none (a path is judged when it is loaded)."""
    if not isinstance(name, str):
        return None
    path = resolve_airframe_path(name)
    if path.parent != AIRFRAMES_DIR or path.is_file():
        return None
    known = available_airframes()
    hint = suggest(name, known)
    return PlantProblem(("airframe",), f"no airframe {name[:60]!r}{hint}; packaged airframes: " + ", ".join(known))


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
        root, data = load_with_nodes(text)  # within flightcore.yaml_safe's limits (depth, expanded size)
    except yaml.YAMLError as exc:  # a syntax error, or over a limit: at its line
        raise PlantConfigError(str(yaml_problem(exc, str(path)))) from None
    try:
        return plant_config_from_mapping(data, str(path), base_dir=path.parent)
    except PlantConfigError as exc:
        if root is None or not exc.problems:
            raise
        in_file = located(exc.problems, str(path), root)  # one line per problem, in the file's order
        in_order = sorted(in_file, key=lambda p: (p.line or 0, p.column or 0))
        raise PlantConfigError(render(in_order), exc.problems) from None
