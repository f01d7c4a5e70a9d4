"""Fuzzing the vehicle's configuration files: the plant's airframes, the companion's vehicle models and the
plant's conditions. Damaged as text or as structure, each is either accepted and usable (finite physics,
finite derived numbers) or refused with its own error type and a message naming the file; nothing else."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import event, given
from hypothesis import strategies as st

from companion.model.vehicle_model import VehicleModel, VehicleModelError, load_vehicle_model
from plant.config import PlantConfigError, load_plant_config, plant_config_from_mapping
from plant.dynamics.airframe import Airframe, AirframeError, load_airframe, parse_airframe
from plant.dynamics.multirotor import Multirotor
from plant.dynamics.wind import WindConfig, WindModel
from plant.preflight import build_airframe
from plant.sensors.sensors import SensorSuite
from tests.fuzz_support import fuzz_settings, mutated, mutated_text, mutated_tree
from tests.hostile_yaml import with_hostile_values

ROOT = Path(__file__).resolve().parents[2]
AIRFRAMES = sorted((ROOT / "plant" / "airframes").glob("*.yaml"))
VEHICLE_MODELS = sorted((ROOT / "companion" / "vehicle_models").glob("*.yaml"))
AIRFRAME_DOCS = {p: yaml.safe_load(p.read_text()) for p in AIRFRAMES}
SHIPPED_ROTOR_COUNTS = {load_airframe(p).n_rotors for p in AIRFRAMES}
# Conditions: every shipped mission's plant block, and one that sets every section.
FULL_CONDITIONS = {
    "airframe": "default_quad",
    "mismatch": {"mass_scale": 1.1, "drag_scale": 0.9, "thrust_scale": 1.05},
    "wind": {"mean_ned_mps": [1.0, -0.5, 0.0],
             "gusts": {"sigma_uvw_mps": [0.5, 0.5, 0.2], "length_uvw_m": [50.0, 50.0, 10.0], "airspeed_mps": 3.0}},
    "sensors": {"mocap": {"noise_std": 0.002, "latency_s": 0.01}, "imu": {"rate_hz": 200.0}, "noise_scale": 1.0},
    "seed": 7,
    "home": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_amsl_m": 400.0},
    "initial": {"pos_ned_m": [0.0, 0.0, 0.0], "yaw_rad": 0.3},
    "params": {"MPC_THR_HOVER": 0.6, "COM_OF_LOSS_T": 1.0},
}
SERIES_CONDITIONS = {"wind": {"series": [{"t_s": 0.0, "wind_ned_mps": [0, 0, 0]},
                                         {"t_s": 5.0, "wind_ned_mps": [2, 0, 0]}]}}
CONDITIONS = [FULL_CONDITIONS, SERIES_CONDITIONS] + [
    yaml.safe_load(p.read_text()).get("plant") or {} for p in sorted((ROOT / "missions").glob("*.yaml"))
]


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz_files")


def _message_names(exc: Exception, source: str) -> None:
    text = str(exc)
    assert text.strip() and source in text, text


# ------------------------------------------------------------------------------------------------ airframe
def _usable_airframe(airframe: Airframe) -> None:
    assert math.isfinite(airframe.hover_thrust_norm) and 0.0 < airframe.hover_thrust_norm < 1.0
    assert np.all(np.isfinite(airframe.allocation_matrix()))
    if airframe.n_rotors not in SHIPPED_ROTOR_COUNTS:
        return  # the physics compiles native code per rotor count, once per machine: not in a fuzz loop
    vehicle = Multirotor(airframe, WindModel(WindConfig(), seed=0))
    for _ in range(5):
        vehicle.step(np.full(airframe.n_rotors, airframe.hover_thrust_norm), 0.01)
    s = vehicle.state
    assert all(np.all(np.isfinite(v)) for v in (s.pos_ned_m, s.vel_ned_mps, s.q_frd_ned, s.omega_frd_radps))


@fuzz_settings(600)
@given(data=st.data(), path=st.sampled_from(AIRFRAMES))
def test_airframe_mapping_damage(data, path):
    doc = data.draw(mutated_tree(AIRFRAME_DOCS[path]))
    try:
        airframe = parse_airframe(doc, str(path))
    except AirframeError as exc:
        event("refused")
        _message_names(exc, str(path))
        return
    event("accepted")
    _usable_airframe(airframe)


@fuzz_settings(400)
@given(data=st.data(), path=st.sampled_from(AIRFRAMES))
def test_airframe_file_damage(data, path, scratch):
    text = path.read_text()
    raw = data.draw(st.one_of(mutated_text(text).map(str.encode), mutated(text.encode())))
    target = scratch / path.name
    target.write_bytes(raw)
    try:
        airframe = load_airframe(target)
    except AirframeError as exc:
        event("refused")
        _message_names(exc, str(target))
        return
    event("accepted")
    _usable_airframe(airframe)


# ------------------------------------------------------------------------------------------ vehicle model
def _usable_model(model: VehicleModel) -> None:
    numbers = [model.max_thrust_full_n, *model.tau_s, *model.gain, *model.drag, model.limits.max_thrust_n,
               model.limits.min_thrust_n, model.limits.max_speed_mps, model.limits.max_tilt_rad]
    assert all(math.isfinite(x) for x in numbers), model
    assert 0.0 <= model.thrust_n_to_norm(model.mass_kg * 9.81) <= 1.0


@fuzz_settings(600)
@given(data=st.data(), path=st.sampled_from(VEHICLE_MODELS))
def test_vehicle_model_file_damage(data, path, scratch):
    text = path.read_text()
    raw = data.draw(st.one_of(
        mutated_text(text).map(str.encode),
        mutated(text.encode()),
        mutated_tree(yaml.safe_load(text)).map(lambda d: yaml.safe_dump(d, allow_unicode=True).encode()),
    ))
    target = scratch / path.name
    target.write_bytes(raw)
    try:
        model = load_vehicle_model(target)
    except VehicleModelError as exc:
        event("refused")
        _message_names(exc, str(target))
        return
    event("accepted")
    _usable_model(model)


def test_vehicle_model_missing_file_is_a_vehicle_model_error(tmp_path):
    with pytest.raises(VehicleModelError, match="no such vehicle model file"):
        load_vehicle_model(tmp_path / "nope.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(VehicleModelError, match="must be a YAML mapping, got list"):
        load_vehicle_model(tmp_path / "list.yaml")
    (tmp_path / "bad.yaml").write_text("mass_kg: [1\n")
    with pytest.raises(VehicleModelError, match=r"bad.yaml:\d+:\d+: YAML syntax error"):
        load_vehicle_model(tmp_path / "bad.yaml")


# --------------------------------------------------------------------------------------- plant conditions
def _usable_conditions(cfg) -> None:
    """Accepted conditions build a world whose wind and sensors are finite (the airframe may still be
    refused, by name, with AirframeError: the plant checks it before any socket opens)."""
    try:
        build_airframe(cfg)
    except AirframeError:
        return
    wind = WindModel(cfg.wind, seed=cfg.seed)
    for t in (0.0, 0.37, 2.0, 1e4):
        assert np.all(np.isfinite(wind.velocity_ned_mps(t)))
    SensorSuite(cfg.sensors, seed=cfg.seed)


@fuzz_settings(400)
@given(data=st.data(), index=st.integers(0, len(CONDITIONS) - 1))
def test_plant_conditions_mapping_damage(data, index, scratch):
    doc = data.draw(mutated_tree(CONDITIONS[index]))
    try:
        cfg = plant_config_from_mapping(doc, "conditions.yaml", base_dir=scratch)
    except PlantConfigError as exc:
        event("refused")
        _message_names(exc, "conditions.yaml")
        return
    event("accepted")
    _usable_conditions(cfg)


@fuzz_settings(300)
@given(data=st.data(), index=st.integers(0, len(CONDITIONS) - 1))
def test_plant_conditions_file_damage(data, index, scratch):
    text = yaml.safe_dump(CONDITIONS[index], sort_keys=False)
    raw = data.draw(st.one_of(mutated_text(text).map(str.encode), mutated(text.encode())))
    target = scratch / "conditions.yaml"
    target.write_bytes(raw)
    try:
        cfg = load_plant_config(target)
    except PlantConfigError as exc:
        event("refused")
        _message_names(exc, str(target))
        return
    event("accepted")
    _usable_conditions(cfg)


# ------------------------------------------------------------------------------------------ hostile YAML
def _hostile_file(data, doc: dict, scratch: Path, name: str) -> Path:
    target = scratch / name
    target.write_text(data.draw(with_hostile_values(doc)), encoding="utf-8")
    return target


def _refused_quickly(exc: Exception, source: str) -> None:
    """Named, and a refusal of the YAML itself (depth, size, keys) is one short line with the line number."""
    _message_names(exc, source)
    text = str(exc)
    if any(words in text for words in ("deeper than", "more than 1,000,000 values", "a mapping key", "a cycle")):
        assert "\n" not in text and len(text) < 1000 and ("line " in text or f"{source}:" in text), text[:2000]


@fuzz_settings(40)
@given(data=st.data(), path=st.sampled_from(AIRFRAMES))
def test_hostile_yaml_in_an_airframe_file(data, path, scratch):
    target = _hostile_file(data, AIRFRAME_DOCS[path], scratch, "hostile_airframe.yaml")
    try:
        airframe = load_airframe(target)
    except AirframeError as exc:
        event("refused")
        _refused_quickly(exc, str(target))
        return
    event("accepted")
    _usable_airframe(airframe)


@fuzz_settings(40)
@given(data=st.data(), path=st.sampled_from(VEHICLE_MODELS))
def test_hostile_yaml_in_a_vehicle_model_file(data, path, scratch):
    target = _hostile_file(data, yaml.safe_load(path.read_text()), scratch, "hostile_model.yaml")
    try:
        model = load_vehicle_model(target)
    except VehicleModelError as exc:
        event("refused")
        _refused_quickly(exc, str(target))
        return
    event("accepted")
    _usable_model(model)


@fuzz_settings(40)
@given(data=st.data(), index=st.integers(0, len(CONDITIONS) - 1))
def test_hostile_yaml_in_a_conditions_file(data, index, scratch):
    doc = CONDITIONS[index] or {"seed": 0}
    target = _hostile_file(data, doc, scratch, "hostile_conditions.yaml")
    try:
        cfg = load_plant_config(target)
    except PlantConfigError as exc:
        event("refused")
        _refused_quickly(exc, str(target))
        return
    event("accepted")
    _usable_conditions(cfg)
