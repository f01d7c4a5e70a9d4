"""Airframe files: the default quad's calibration, geometry conventions and loader error messages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.constants import g as G

from plant.dynamics.airframe import (
    AIRFRAMES_DIR,
    Airframe,
    AirframeError,
    available_airframes,
    load_airframe,
    parse_airframe,
)


def default_data() -> dict:
    return yaml.safe_load((AIRFRAMES_DIR / "default_quad.yaml").read_text())


def write(tmp_path: Path, data: dict | str, name: str = "x.yaml") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return path


def test_default_quad_is_the_papers_vehicle() -> None:
    af = load_airframe("default_quad")
    assert af.mass_kg == 1.55 and af.arm_length_m == 0.21
    assert af.n_rotors == 4
    radii = np.linalg.norm(af.rotor_positions_frd_m[:, :2], axis=1)
    assert radii == pytest.approx(np.full(4, 0.21), abs=1e-3)
    max_thrust = 4 * af.thrust_coeff_n_per_radps2 * af.rotor_speed_max_radps**2
    assert max_thrust / af.mass_kg - G == pytest.approx(6.4, abs=0.1)  # climb acceleration above hover
    assert af.hover_thrust_norm == pytest.approx(af.mass_kg * G / max_thrust)
    assert min(af.inertia_kgm2) >= 0.015 and max(af.inertia_kgm2) <= 0.03
    assert 0.02 <= af.motor_tau_s <= 0.03
    assert af.torque_coeff_nm_per_radps2 / af.thrust_coeff_n_per_radps2 == pytest.approx(0.016, abs=0.001)


def test_default_quad_follows_px4_quad_x_motor_order() -> None:
    """PX4 quad X mixer: roll (-1, +1, +1, -1), pitch (+1, -1, +1, -1), yaw (+1, +1, -1, -1)."""
    alloc = load_airframe("default_quad").allocation_matrix()
    assert np.sign(alloc[0]) == pytest.approx([1, 1, 1, 1])
    assert np.sign(alloc[1]) == pytest.approx([-1, 1, 1, -1])
    assert np.sign(alloc[2]) == pytest.approx([1, -1, 1, -1])
    assert np.sign(alloc[3]) == pytest.approx([1, 1, -1, -1])
    assert alloc[1:] @ np.ones(4) == pytest.approx(np.zeros(3), abs=1e-12)  # equal thrusts: no torque


def test_rotors_default_to_quad_x_from_arm_length() -> None:
    data = default_data()
    explicit = parse_airframe(data)
    del data["rotors"]
    generated = parse_airframe(data)
    assert generated.rotor_positions_frd_m == pytest.approx(explicit.rotor_positions_frd_m, abs=1e-4)
    assert generated.rotor_spins.tolist() == explicit.rotor_spins.tolist()


def test_every_packaged_airframe_loads_and_can_hover() -> None:
    names = available_airframes()
    assert {"default_quad", "heavy_quad", "hexa_x"} <= set(names)
    for name in names:
        af = load_airframe(name)
        assert af.name == name
        assert 0.3 < af.hover_thrust_norm < 0.9
        assert af.allocation_matrix()[1:] @ np.ones(af.n_rotors) == pytest.approx(np.zeros(3), abs=1e-3)


def test_load_by_path_and_bare_name_agree(tmp_path: Path) -> None:
    path = write(tmp_path, default_data(), "copy.yaml")
    assert load_airframe(path) == load_airframe("default_quad")
    assert load_airframe(str(path)) == load_airframe("default_quad")


def test_extra_rotor_count_is_supported() -> None:
    data = default_data()
    data["rotors"] = [
        {"position_frd_m": [0.2 * np.cos(a), 0.2 * np.sin(a), 0.0], "spin": (-1) ** i}
        for i, a in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False))
    ]
    af = parse_airframe(data)
    assert af.n_rotors == 8
    assert af.max_thrust_n == pytest.approx(8 * af.rotor_thrust_max_n)


def loader_error(tmp_path: Path, data: dict | str) -> str:
    path = write(tmp_path, data)
    with pytest.raises(AirframeError) as info:
        load_airframe(path)
    message = str(info.value)
    assert str(path) in message  # every error names the file
    return message


def test_bad_spin_names_the_rotor(tmp_path: Path) -> None:
    data = default_data()
    data["rotors"][2]["spin"] = 2
    assert "rotors[2].spin: must be +1 or -1" in loader_error(tmp_path, data)


def test_yaml_syntax_error_gives_the_line(tmp_path: Path) -> None:
    text = "name: broken\nmass_kg: 1.5\ninertia_kgm2: [0.01, 0.01\narm_length_m: 0.2\n"
    message = loader_error(tmp_path, text)
    assert "x.yaml:4:" in message and "YAML syntax error" in message and "(opened on line 3)" in message


def test_missing_and_unknown_fields_are_named(tmp_path: Path) -> None:
    data = default_data()
    del data["mass_kg"]
    data["masss_kg"] = 1.55
    message = loader_error(tmp_path, data)
    assert "mass_kg: required field missing" in message
    assert "masss_kg: unknown field 'masss_kg' (did you mean 'mass_kg'?)" in message
    data = default_data()
    data["rotors"][0]["tilt"] = 0.1
    assert "rotors[0].tilt: unknown field 'tilt'" in loader_error(tmp_path, data)


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("mass_kg", -1.0, "mass_kg: must be > 0, got -1.0"),
        ("mass_kg", "heavy", "mass_kg: must be a number, got 'heavy'"),
        ("mass_kg", float("nan"), "mass_kg: must be a finite number, got nan"),
        ("mass_kg", float("inf"), "mass_kg: must be a finite number, got inf"),
        ("inertia_kgm2", [0.01, 0.01], "inertia_kgm2[2]: required field missing"),
        ("inertia_kgm2", [0.01, 0.01, 0.05], "inertia_kgm2: violates the triangle inequality"),
        ("drag_quad_n_per_mps2", [0.1, -0.1, 0.1], "drag_quad_n_per_mps2: components must be >= 0"),
        ("motor_tau_s", 0.0, "motor_tau_s: must be > 0, got 0.0"),
        ("rotor_speed_min_radps", 2000.0, "rotor_speed_min_radps: must be below rotor_speed_max_radps"),
        ("rotor_speed_min_radps", 900.0, "rotor_speed_min_radps: idle thrust lifts the vehicle"),
        ("thrust_coeff_n_per_radps2", 3e-6, "thrust_coeff_n_per_radps2: max thrust"),
        ("rotors", [{"position_frd_m": [0.1, 0.1, 0.0], "spin": 1}] * 2, "rotors: must have at least 3 items, got 2"),
        ("rotors", [{"position_frd_m": [0.1, 0.1], "spin": 1}] * 3, "rotors[0].position_frd_m[2]: required field"),
    ],
)
def test_bad_values_name_the_field(tmp_path: Path, field: str, value: object, expected: str) -> None:
    data = default_data()
    data[field] = value
    assert expected in loader_error(tmp_path, data)


def test_not_a_mapping_and_missing_files(tmp_path: Path) -> None:
    assert "must be a YAML mapping" in loader_error(tmp_path, "- just\n- a list\n")
    with pytest.raises(AirframeError, match=r"no such airframe file.*default_quad"):
        load_airframe("no_such_frame")
    with pytest.raises(AirframeError, match="no such airframe file"):
        load_airframe(tmp_path / "absent.yaml")


def test_airframe_is_immutable() -> None:
    af = load_airframe("default_quad")
    with pytest.raises(ValueError, match="frozen"):
        af.mass_kg = 2.0  # type: ignore[misc]
    assert isinstance(af, Airframe)
