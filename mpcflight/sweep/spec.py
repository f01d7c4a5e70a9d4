"""Sweep files: a base mission, fixed overrides, a grid of parameters and trials, expanded into runs.

A sweep file (YAML) names a base mission and changes it by dotted paths into the mission document
(``controller.rate_hz``, ``plant.wind.mean_ned_mps``, ``trajectory``); every combination of the grid's values is
a cell, flown ``trials`` times with the seeds in ``trial_seeds`` advanced by the trial number. The special axis
``mission`` takes mission files instead (a sweep over trajectories), and ``variant`` named sets of overrides
(``{name: "No MPC", set: {controller.type: feedforward}}``: rows that differ in more than one field). Every
variant is validated as a mission, and each distinct ``plant:`` block as the plant validates its conditions
(schema, airframe, mismatch), before anything flies, so a typo fails at once with the sweep file, the run and
the field named.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import Field, ValidationError, field_validator

from companion.mission.schema import Mission, MissionError, parse_mission
from flightcore.problems import Problem, located, render, yaml_problem
from flightcore.strict import StrictModel, field_problems
from flightcore.yaml_safe import YamlLimitError, safe_load
from plant.config import PlantConfigError, plant_config_from_mapping
from plant.preflight import build_airframe

__all__ = [
    "ALIASES",
    "BudgetConfig",
    "RunSpec",
    "Sweep",
    "SweepError",
    "SweepFile",
    "TableConfig",
    "load_sweep",
    "parse_assignment",
    "parse_grid_values",
]

MISSION_AXIS = "mission"
VARIANT_AXIS = "variant"  # values {name, set}: several overrides under one name (a row of seed 003's Table I)
# Short names for the parameters a sweep varies most (command line and sweep files alike).
ALIASES: dict[str, str] = {
    "frequency": "controller.rate_hz",
    "rate_hz": "controller.rate_hz",
    "horizon": "controller.horizon_steps",
    "horizon_steps": "controller.horizon_steps",
    "controller": "controller.type",
    "reference_mode": "controller.reference_mode",
    "wind": "plant.wind.mean_ned_mps",
    "mismatch": "plant.mismatch",
    "plant_seed": "plant.seed",
    "beta": "controller.mpcc.progress_reward",  # seed 000's name for the progress reward
    "progress_reward": "controller.mpcc.progress_reward",
    "q_contour": "controller.mpcc.q_contour",
}
_WEIGHT_ALIAS = re.compile(r"^weights\.(\w+)$")
_MPCC_ALIAS = re.compile(r"^mpcc\.(\w+)$")  # mpcc.q_lag -> controller.mpcc.q_lag
# what a table cell can show: the tracking error (cm), or seed 000's path metrics (lap time s, contour error cm)
# and seed 003's (global / step error m, velocity error m/s and its sum, flight time s, gates passed)
TableMetric = Literal["rmse_cm", "mean_cm", "max_cm", "lap_time_s", "contour_mean_cm", "contour_std_cm",
                      "contour_max_cm", "global_error_m", "step_error_m", "velocity_error_mps",
                      "velocity_error_sum_mps", "flight_time_s", "gates_passed"]
_RANGE = re.compile(r"^\s*(-?\d+(?:\.\d+)?):(-?\d+(?:\.\d+)?):(\d+(?:\.\d+)?)\s*$")
_NAME_CHARS = re.compile(r"[^A-Za-z0-9_.+-]")
_DOTTED_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")  # controller.rate_hz
MAX_ID_CHARS = 80


class SweepError(ValueError):
    """A sweep that cannot run; the message names the file (or the command line) and the field."""


def canonical_key(key: str) -> str:
    """An alias or a dotted mission path -> the dotted mission path."""
    key = key.strip()
    if key in ALIASES:
        return ALIASES[key]
    m = _WEIGHT_ALIAS.match(key)
    if m:
        return f"controller.weights.{m.group(1)}"
    m = _MPCC_ALIAS.match(key)
    return f"controller.mpcc.{m.group(1)}" if m else key


class BudgetConfig(StrictModel):
    """The paper's budget filter: a pair counts only if its solve time stays under this share of the sample time."""

    fraction: Annotated[float, Field(gt=0.0, le=10.0)] = 0.6
    statistic: Literal["mean", "p50", "p99", "max"] = "mean"  # the paper filtered on CPU usage: the mean


class TableConfig(StrictModel):
    """Which grid axes make the rows and columns of the table and heat map (default: the first two), the
    metric of its cells, and the metrics of further tables printed after it (``also``)."""

    rows: str | None = None
    cols: str | None = None
    metric: TableMetric = "rmse_cm"
    also: list[TableMetric] = Field(default_factory=list)


class SweepFile(StrictModel):
    name: Annotated[str, Field(min_length=1, max_length=60, pattern=r"^[A-Za-z0-9_.+-]+$")]
    description: str = ""
    mission: str | None = None
    trials: Annotated[int, Field(ge=1, le=1000)] = 1
    trial_seeds: list[str] = Field(default_factory=lambda: ["plant.seed", "seed"])
    set: dict[str, Any] = Field(default_factory=dict)
    grid: dict[str, Annotated[list[Any], Field(min_length=1)]] = Field(default_factory=dict)
    budget: BudgetConfig = Field(default_factory=BudgetConfig)
    table: TableConfig = Field(default_factory=TableConfig)
    paper: Literal["table1", "table2", "003_table1", "003_table2", "003_table3", "none"] = "none"

    @field_validator("set", "grid")
    @classmethod
    def _keys(cls, value: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, v in value.items():
            canon = canonical_key(str(key))
            if not _DOTTED_PATH.fullmatch(canon):
                raise ValueError(f"'{key}' is not a dotted mission path (like controller.rate_hz)")
            if canon in out:
                raise ValueError(f"'{key}' given twice (as '{canon}')")
            out[canon] = v
        return out

    @field_validator("grid")
    @classmethod
    def _variants(cls, value: dict[str, Any]) -> dict[str, Any]:
        names: set[str] = set()
        for i, v in enumerate(value.get(VARIANT_AXIS, [])):
            if not (isinstance(v, dict) and set(v) == {"name", "set"} and isinstance(v["name"], str) and v["name"]
                    and isinstance(v["set"], dict)):
                raise ValueError(f"variant {i}: expected {{name: <text>, set: {{<dotted path>: <value>, ...}}}}, "
                                 f"got {v!r}")
            if v["name"] in names:
                raise ValueError(f"variant {i}: the name {v['name']!r} is given twice")
            names.add(v["name"])
            for key in v["set"]:
                if not _DOTTED_PATH.fullmatch(canonical_key(str(key))):
                    raise ValueError(f"variant {v['name']!r}: '{key}' is not a dotted mission path")
        return value


@dataclass(frozen=True)
class RunSpec:
    """One flight of the sweep: a cell's mission variant for one trial."""

    run_id: str
    cell_id: str
    params: dict[str, Any]  # this cell's grid values, dotted mission paths as keys
    trial: int
    mission_yaml: str
    fingerprint: str  # of the variant's text: a result counts for this run only if it matches
    controller: str
    rate_hz: float
    horizon_steps: int

    @property
    def sample_time_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass
class Sweep:
    """A validated sweep: the file's settings with paths resolved, expandable into runs."""

    spec: SweepFile
    source: str  # the sweep file, or "<command line>"
    base_dir: Path  # relative mission paths resolve here
    _runs: list[RunSpec] | None = field(default=None, repr=False)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def axes(self) -> list[str]:
        return list(self.spec.grid)

    def table_axes(self) -> tuple[str | None, str | None]:
        axes = [a for a in self.axes if len(self.spec.grid[a]) > 1] or self.axes
        rows = canonical_key(self.spec.table.rows) if self.spec.table.rows else (axes[0] if axes else None)
        rest = [a for a in axes if a != rows]
        cols = canonical_key(self.spec.table.cols) if self.spec.table.cols else (rest[0] if rest else None)
        for which, key in (("rows", rows), ("cols", cols)):
            if key is not None and key not in self.spec.grid:
                raise SweepError(f"{self.source}: table.{which}: '{key}' is not a grid axis ({', '.join(self.axes)})")
        return rows, cols

    def runs(self) -> list[RunSpec]:
        """Every run, trial-major (all cells of trial 0 first, so a partial sweep already fills the table)."""
        if self._runs is None:
            self._runs = self._expand()
        return self._runs

    def _base_mission(self, value: Any) -> tuple[dict[str, Any], Path]:
        path = Path(str(value))
        if not path.is_absolute():
            path = self.base_dir / path
        try:
            data = safe_load(path.read_text(encoding="utf-8"))  # within flightcore.yaml_safe's limits
        except OSError as exc:
            raise SweepError(f"{self.source}: mission: cannot read {path}: {exc.strerror}") from None
        except yaml.YAMLError as exc:  # a syntax error, or over a limit: at its line
            raise SweepError(f"{self.source}: mission: {yaml_problem(exc, str(path))}") from None
        if not isinstance(data, dict):
            raise SweepError(f"{self.source}: mission: {path} is not a mission (a YAML mapping)")
        return data, path

    def _expand(self) -> list[RunSpec]:
        spec = self.spec
        if spec.mission is None and MISSION_AXIS not in spec.grid:
            raise SweepError(f"{self.source}: mission: no base mission (give 'mission:' or a 'mission' grid axis)")
        axes = self.axes
        cells = list(itertools.product(*(spec.grid[a] for a in axes))) if axes else [()]
        ids = _cell_ids(axes, cells)
        bases: dict[str, tuple[dict[str, Any], Path]] = {}
        plants_ok: set[str] = set()  # plant blocks already validated (a grid has few distinct ones)
        runs: list[RunSpec] = []
        for trial in range(spec.trials):
            for index, values in enumerate(cells):
                params = dict(zip(axes, values, strict=True))
                mission_ref = params.get(MISSION_AXIS, spec.mission)
                key = str(mission_ref)
                if key not in bases:
                    bases[key] = self._base_mission(mission_ref)
                data, base_path = bases[key]
                runs.append(self._variant(copy.deepcopy(data), base_path, params, trial, ids[index], plants_ok))
        return runs

    def _variant(
        self, data: dict[str, Any], base_path: Path, params: dict[str, Any], trial: int, cell_id: str,
        plants_ok: set[str],
    ) -> RunSpec:
        spec = self.spec
        for key, value in {**spec.set, **params}.items():
            if key == VARIANT_AXIS:
                for vkey, vvalue in value["set"].items():
                    _set_path(data, canonical_key(str(vkey)), copy.deepcopy(vvalue), self.source)
            elif key != MISSION_AXIS:
                _set_path(data, key, copy.deepcopy(value), self.source)
        for key in spec.trial_seeds:
            base = _get_path(data, canonical_key(key))
            if base is None:
                base = 0
            if not isinstance(base, int) or isinstance(base, bool):
                raise SweepError(f"{self.source}: trial_seeds: {key} is {base!r} in the mission, not an integer seed")
            _set_path(data, canonical_key(key), base + trial, self.source)
        run_id = f"{cell_id}__t{trial}"
        data["name"] = run_id
        model = data.get("vehicle_model")
        if isinstance(model, str) and (Path(model).suffix or len(Path(model).parts) > 1):
            path = Path(model) if Path(model).is_absolute() else base_path.parent / model
            data["vehicle_model"] = str(path.resolve())  # the variant lives in the sweep's output folder
        text = f"# sweep {spec.name}, cell {cell_id}, trial {trial}; base mission {base_path}\n" + yaml.safe_dump(
            data, sort_keys=False
        )
        mission = _validate(text, self.source, run_id, params)
        plant_key = json.dumps(mission.plant or {}, sort_keys=True, default=str)
        if plant_key not in plants_ok:
            _validate_plant(mission.plant or {}, self.source, run_id, params)
            plants_ok.add(plant_key)
        kind = mission.controller.type
        rate, steps = mission.controller.pair("lmpc" if kind == "auto" else kind)
        fingerprint = hashlib.sha256(yaml.safe_dump(data, sort_keys=True).encode()).hexdigest()[:16]
        return RunSpec(run_id, cell_id, params, trial, text, fingerprint, kind, rate, steps)


def _validate(text: str, source: str, run_id: str, params: dict[str, Any]) -> Mission:
    try:
        return parse_mission(text, f"{source} [{run_id}]")
    except MissionError as exc:
        where = ", ".join(f"{k}={_short_value(v)}" for k, v in params.items()) or "every run"
        run = f"{source}: run {run_id} ({where})"
        raise SweepError(render(Problem(run, None, None, p.field, p.message) for p in exc.problems)) from None


def _validate_plant(plant: dict[str, Any], source: str, run_id: str, params: dict[str, Any]) -> None:
    """The plant's own check of a variant's conditions (``python -m plant --check``), once per distinct block."""
    try:
        build_airframe(plant_config_from_mapping(plant, "plant"))
    except (PlantConfigError, ValueError, OSError) as exc:
        where = ", ".join(f"{k}={_short_value(v)}" for k, v in params.items()) or "every run"
        lines = str(exc).splitlines() if isinstance(exc, PlantConfigError) else [f"plant: {exc}"]  # both name "plant"
        raise SweepError("\n".join(f"{source}: run {run_id} ({where}): {line}" for line in lines)) from None


def _get_path(data: dict[str, Any], key: str) -> Any:
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _set_path(data: dict[str, Any], key: str, value: Any, source: str) -> None:
    node: Any = data
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        if not isinstance(nxt, dict):
            where = ".".join(parts[: i + 1])
            raise SweepError(f"{source}: {key}: '{where}' is {nxt!r} in the mission, not a mapping")
        node = nxt
    node[parts[-1]] = value


def _short_value(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower()
    if isinstance(value, int | float | str):
        return str(value)
    if isinstance(value, list | tuple) and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return "x".join(f"{v:g}" for v in value)
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:6]


def _cell_ids(axes: list[str], cells: list[tuple[Any, ...]]) -> list[str]:
    """Readable, file-name safe, unique ids: ``rate_hz-20__horizon_steps-70``; long ones become ``cell007-<hash>``."""
    ids = []
    for index, values in enumerate(cells):
        parts = []
        for axis, value in zip(axes, values, strict=True):
            shown = (Path(str(value)).stem if axis == MISSION_AXIS else value["name"] if axis == VARIANT_AXIS
                     else _short_value(value))
            parts.append(f"{axis.split('.')[-1]}-{_NAME_CHARS.sub('', shown)}")
        text = "__".join(parts) or "all"
        if len(text) > MAX_ID_CHARS:
            digest = hashlib.sha256(text.encode()).hexdigest()[:8]
            text = f"cell{index:03d}-{digest}"
        ids.append(text)
    if len(set(ids)) != len(ids):  # two values that print alike (1 and 1.0): number the cells instead
        ids = [f"cell{i:03d}-{hashlib.sha256(t.encode()).hexdigest()[:8]}" for i, t in enumerate(ids)]
    return ids


# ------------------------------------------------------------------------------------------ loading, CLI input
def parse_grid_values(text: str, where: str) -> list[Any]:
    """``20,40,60`` / ``20:60:10`` (inclusive) / a YAML list ``[[0,0,0],[1.2,0,0]]`` -> values."""
    m = _RANGE.match(text)
    if m:
        start, stop, step = (float(g) for g in m.groups())
        if step <= 0.0 or stop < start:
            raise SweepError(f"{where}: range {text!r} needs start <= stop and a step > 0")
        count = math.floor((stop - start) / step + 1e-9) + 1
        values = [start + i * step for i in range(count)]
        as_int = all(g.lstrip("-").isdigit() for g in m.groups())
        return [round(v) for v in values] if as_int else [round(v, 12) for v in values]
    try:
        parsed = safe_load(text)
    except YamlLimitError as exc:
        raise SweepError(f"{where}: cannot parse {text[:60]!r}: {exc.problem}") from None
    except yaml.YAMLError as exc:
        raise SweepError(f"{where}: cannot parse {text!r} ({exc})") from None
    if isinstance(parsed, list):
        values = parsed
    elif isinstance(parsed, str) and "," in parsed:
        values = [_scalar(part.strip(), where) for part in parsed.split(",")]
    else:
        values = [parsed]
    if not values:
        raise SweepError(f"{where}: no values")
    return values


def _scalar(text: str, where: str) -> Any:
    try:
        return safe_load(text)
    except yaml.YAMLError as exc:
        raise SweepError(f"{where}: cannot parse {text!r} ({exc})") from None


def parse_assignment(text: str, option: str) -> tuple[str, str]:
    """``KEY=VALUE`` from the command line -> (canonical key, raw value text)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise SweepError(f"{option} {text!r}: expected KEY=VALUE (e.g. {option} controller.rate_hz=20,40)")
    return canonical_key(key), value


def load_sweep(
    path: Path | None = None,
    *,
    mission: Path | None = None,
    name: str | None = None,
    grid: list[str] | tuple[str, ...] = (),
    sets: list[str] | tuple[str, ...] = (),
    trials: int | None = None,
) -> Sweep:
    """A sweep file (or none) with command-line additions: ``--grid KEY=VALUES`` replaces or adds an axis,
    ``--set KEY=VALUE`` a fixed override, ``--trials`` and ``--mission`` replace the file's."""
    data: dict[str, Any] = {}
    source = "<command line>"
    base_dir = Path.cwd()
    if path is not None:
        source = str(path)
        base_dir = Path(path).resolve().parent
        try:
            loaded = safe_load(Path(path).read_text(encoding="utf-8"))  # within flightcore.yaml_safe's limits
        except OSError as exc:
            raise SweepError(f"{path}: cannot read the sweep file: {exc.strerror}") from None
        except yaml.YAMLError as exc:  # a syntax error, or over a limit: at its line
            raise SweepError(str(yaml_problem(exc, str(path)))) from None
        if not isinstance(loaded, dict):
            raise SweepError(f"{path}: a sweep file must be a mapping (name, mission, grid, ...)")
        data = loaded
    if mission is not None:
        data["mission"] = str(Path(mission).resolve())
    if name is not None:
        data["name"] = name
    data.setdefault("name", Path(str(data.get("mission", "sweep"))).stem if path is None else Path(path).stem)
    if trials is not None:
        data["trials"] = trials
    for option, items, target in (("--set", sets, "set"), ("--grid", grid, "grid")):
        for item in items:
            key, raw = parse_assignment(item, option)
            block = {canonical_key(k): v for k, v in dict(data.get(target) or {}).items()}
            if target == "grid":
                block[key] = parse_grid_values(raw, f"{option} {key}")
                if key == MISSION_AXIS:
                    block[key] = [str(Path(str(v)).resolve()) for v in block[key]]
            else:
                block[key] = _scalar(raw, f"{option} {key}")
            data[target] = block
    try:
        spec = SweepFile.model_validate(data)
    except ValidationError as exc:
        raise SweepError(render(located(field_problems(exc, SweepFile)[0], source))) from None
    sweep = Sweep(spec, source, base_dir)
    sweep.table_axes()  # fail now on a bad table axis
    return sweep
