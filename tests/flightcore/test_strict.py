"""One strict base for every configuration and one way to word and place its problems (issue 16, "one way each"):
unknown fields, NaN and infinity are refused everywhere, and a problem reads ``file:line:col: field: message`` in
the same words whichever reader found it."""

from __future__ import annotations

import importlib
import math
from typing import Annotated, Literal, Union

import pytest
import yaml
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator
from pydantic.dataclasses import dataclass as pydantic_dataclass

from companion.control.types import MpcConfig
from companion.mission.schema import MissionError, parse_mission
from flightcore.problems import FieldProblem, Problem, describe, inline, located, render, yaml_problem
from flightcore.strict import STRICT_CONFIG, FieldProblems, StrictModel, field_problems
from flightcore.yaml_safe import load_with_nodes, safe_load
from plant.config import PlantConfigError, check_plant_block, plant_config_from_mapping

CONFIG_MODULES = [
    "companion.mission.schema", "companion.model.vehicle_model", "companion.recipe.recipe", "companion.control.types",
    "companion.estimation.ekf", "plant.config", "plant.faults.config", "plant.dynamics.airframe",
    "plant.dynamics.wind", "plant.sensors.sensors", "mpcflight.sweep.spec",
]


class Inner(StrictModel):
    low_m: float = Field(default=0.0, ge=0.0)
    high_m: float = 1.0

    @model_validator(mode="after")
    def _ordered(self) -> Inner:
        if self.high_m <= self.low_m:
            raise ValueError(f"high_m: must be above low_m ({self.low_m} m)")
        return self


class Frozen(StrictModel):
    model_config = ConfigDict(frozen=True)

    x: float = 0.0


class Circle(StrictModel):
    type: Literal["circle"]
    radius_m: float = Field(gt=0.0)


class Square(StrictModel):
    type: Literal["square", "box"]
    side_m: float = Field(gt=0.0)

    @model_validator(mode="after")
    def _not_huge(self) -> Square:
        if self.side_m > 100.0:
            raise FieldProblems([(("side_m",), "at most 100 m")])
        return self


class Doc(StrictModel):
    name: str
    inner: Inner = Field(default_factory=Inner)
    points: list[tuple[float, float]] = Field(default_factory=list)
    shape: Annotated[Union[Circle, Square], Field(discriminator="type")] | None = None  # noqa: UP007


@pydantic_dataclass(frozen=True, config=STRICT_CONFIG)
class Settings:
    gain: float = 1.0


# ---------------------------------------------------------------------------------------------- the base
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_numbers_are_refused_by_models_and_dataclasses(bad: float) -> None:
    with pytest.raises(ValidationError, match="finite number"):
        Inner(high_m=bad)
    with pytest.raises(ValidationError, match="finite number"):
        Frozen(x=bad)
    with pytest.raises(ValidationError, match="finite number"):
        Settings(gain=bad)


def test_unknown_fields_are_refused_and_a_frozen_model_stays_strict() -> None:
    with pytest.raises(ValidationError, match="extra"):
        Inner(lowm=1.0)
    with pytest.raises(ValidationError, match="extra"):
        Frozen.model_validate({"y": 1.0})
    with pytest.raises(ValidationError, match="Unexpected keyword argument"):  # not silently ignored
        Settings(gian=2.0)  # type: ignore[call-arg]
    frozen = Frozen(x=1.0)
    with pytest.raises(ValidationError, match="frozen"):
        frozen.x = 2.0  # type: ignore[misc]
    assert Frozen.model_config == {**STRICT_CONFIG, "frozen": True}


def test_every_configuration_of_the_project_is_strict() -> None:
    """Each model and pydantic dataclass of the configuration modules refuses unknown fields and NaN/inf."""
    seen = 0
    for name in CONFIG_MODULES:
        module = importlib.import_module(name)
        for obj in vars(module).values():
            if not isinstance(obj, type) or obj.__module__ != name:
                continue
            if issubclass(obj, BaseModel):
                config = obj.model_config
            elif hasattr(obj, "__pydantic_config__"):
                config = obj.__pydantic_config__
            else:
                continue
            seen += 1
            assert config.get("extra") == "forbid" and config.get("allow_inf_nan") is False, (name, obj, config)
    assert seen >= 40, seen


def test_the_one_infinite_setting_takes_inf_but_not_nan() -> None:
    """``MpcConfig.solve_budget_fraction`` is inf in lockstep (no budget): allowed on that field alone."""
    assert MpcConfig(solve_budget_fraction=math.inf).solve_budget_s == math.inf
    with pytest.raises(ValidationError):
        MpcConfig(solve_budget_fraction=math.nan)
    with pytest.raises(ValidationError, match="finite number"):
        MpcConfig(max_speed_mps=math.inf)


# ---------------------------------------------------------------------------------------------- the formatter
def test_a_problem_reads_file_line_column_field_message() -> None:
    assert str(Problem("m.yaml", 3, 7, "seed", "must be >= 0, got -1")) == "m.yaml:3:7: seed: must be >= 0, got -1"
    assert str(Problem("m.yaml", 3, None, "seed", "bad")) == "m.yaml:3: seed: bad"
    assert str(Problem("m.yaml", None, None, "a.b[2]", "bad")) == "m.yaml: a.b[2]: bad"
    assert str(Problem("m.yaml", 1, 1, "", "the file is empty")) == "m.yaml:1:1: the file is empty"
    assert render([Problem("a", 1, 2, "x", "m"), Problem("a", None, None, "", "n")]) == "a:1:2: x: m\na: n"
    assert inline([FieldProblem(("a", 0), "m"), FieldProblem((), "n")]) == "a[0]: m; n"


def _problems(text: str) -> list[str]:
    root, data = load_with_nodes(text)
    with pytest.raises(ValidationError) as info:
        Doc.model_validate(data)
    found, omitted = field_problems(info.value, Doc)
    assert omitted == 0
    return [str(p) for p in located(found, "d.yaml", root)]


def test_validation_errors_are_placed_and_worded_as_in_the_file() -> None:
    text = "name: d\ninner:\n  low_m: -1\n  hihg_m: 2\npoints: [[0, 1], [1, .nan]]\n"
    assert _problems(text) == [
        "d.yaml:3:10: inner.low_m: must be >= 0, got -1",
        "d.yaml:4:3: inner.hihg_m: unknown field 'hihg_m' (did you mean 'high_m'?)",
        "d.yaml:5:22: points[1][1]: must be a finite number, got nan",
    ]
    assert _problems("inner: {low_m: 3}\n") == [
        "d.yaml:1:1: name: required field missing",
        "d.yaml:1:1: inner.high_m: must be above low_m (3.0 m)",  # a model check that names its field (absent
        # from the file: at the block's key)
    ]


def test_a_discriminated_union_is_placed_without_its_tag() -> None:
    assert _problems("name: d\nshape: {type: box, side_m: -1}\n") == ["d.yaml:2:28: shape.side_m: must be > 0, got -1"]
    assert _problems("name: d\nshape: {type: square, side_m: 200}\n") == ["d.yaml:2:31: shape.side_m: at most 100 m"]
    assert _problems("name: d\nshape: {type: circel}\n") == [
        "d.yaml:2:15: shape.type: unknown shape type 'circel' (did you mean 'circle'?); known types: box, circle, "
        "square"
    ]
    assert _problems("name: d\nshape: {radius_m: 1}\n") == [
        "d.yaml:2:1: shape: missing 'type' (one of: box, circle, square)"
    ]


def test_a_union_on_its_own_and_a_dataclass_are_worded_the_same() -> None:
    adapter: TypeAdapter = TypeAdapter(Annotated[Union[Circle, Square], Field(discriminator="type")])  # noqa: UP007
    with pytest.raises(ValidationError) as info:
        adapter.validate_python({"type": "circle", "radius_m": 0, "colour": "red"})
    found, _ = field_problems(info.value, Annotated[Union[Circle, Square], Field(discriminator="type")])  # noqa: UP007
    assert inline(found) == "radius_m: must be > 0, got 0; colour: unknown field 'colour'; known fields: type, radius_m"
    with pytest.raises(ValidationError) as info:
        Settings(gain="high")  # type: ignore[arg-type]
    assert inline(field_problems(info.value, Settings)[0]) == "gain: must be a number, got 'high'"


def test_describe_quotes_values_short_and_says_how_to_write_yaml_numbers() -> None:
    err = {"type": "float_parsing", "loc": ("x",), "msg": "", "input": "1e3"}
    assert describe(err) == ("must be a number, got '1e3': write 1.0e+3 or 1000 (YAML 1.1 reads 1e3 as text: "
                             "an exponent needs a dot and a sign)")
    long = {"type": "string_type", "loc": ("x",), "msg": "", "input": list(range(10_000))}
    assert describe(long).startswith("must be a string, got [0, 1, 2, 3, ...]") and len(describe(long)) < 100
    assert describe({"type": "too_short", "loc": (), "msg": "", "input": [], "ctx": {"min_length": 1,
                                                                                       "actual_length": 0}}) == (
        "must have at least 1 item, got 0")


def test_yaml_problems_have_their_line_and_column() -> None:
    with pytest.raises(yaml.YAMLError) as info:
        safe_load("a: 1\nb: [1, 2\nc: 3\n")
    problem = yaml_problem(info.value, "f.yaml")
    assert str(problem).startswith("f.yaml:3:2: YAML syntax error: ") and "(opened on line 2)" in str(problem)
    with pytest.raises(yaml.YAMLError) as info:
        safe_load("a: " + "[" * 100 + "]" * 100 + "\n")
    problem = yaml_problem(info.value, "f.yaml")
    assert (problem.line, problem.column) == (1, 67) and "nested deeper than 64 levels" in problem.message


def test_the_plant_and_the_mission_word_a_plant_problem_alike() -> None:
    with pytest.raises(PlantConfigError) as plant:
        plant_config_from_mapping({"seed": -1, "windd": {}}, "c.yaml")
    text = ("name: t\ntrajectory: {type: hover, position_enu_m: [0, 0, 1], duration_s: 2}\n"
            "plant: {seed: -1, windd: {}}\n")
    with pytest.raises(MissionError) as mission:
        parse_mission(text, "m.yaml", check_vehicle_model=False, check_plant=check_plant_block)
    assert str(plant.value) == ("c.yaml: seed: must be >= 0, got -1\n"
                                "c.yaml: windd: unknown field 'windd' (did you mean 'wind'?)")
    assert [p.message for p in mission.value.problems] == [p.message for p in plant.value.problems]
    assert str(mission.value).splitlines()[0] == "m.yaml:3:15: plant.seed: must be >= 0, got -1"
