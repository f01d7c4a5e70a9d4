"""PX4-style parameter table: defaults, types, ranges, stable indices, overrides, change callbacks."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from plant.autopilot import params as params_mod
from plant.autopilot.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamError,
    ParamSpec,
    ParamTable,
)

REQUIRED = [
    "MC_ROLL_P",
    "MC_PITCH_P",
    "MC_YAW_P",
    "MC_YAW_WEIGHT",
    "MC_ROLLRATE_P",
    "MC_ROLLRATE_I",
    "MC_ROLLRATE_D",
    "MC_ROLLRATE_K",
    "MC_PITCHRATE_P",
    "MC_PITCHRATE_I",
    "MC_PITCHRATE_D",
    "MC_PITCHRATE_K",
    "MC_YAWRATE_P",
    "MC_YAWRATE_I",
    "MC_YAWRATE_D",
    "MC_YAWRATE_K",
    "MC_RR_INT_LIM",
    "MC_PR_INT_LIM",
    "MC_YR_INT_LIM",
    "MC_ROLLRATE_MAX",
    "MC_PITCHRATE_MAX",
    "MC_YAWRATE_MAX",
    "MPC_THR_HOVER",
    "MPC_THR_MIN",
    "MPC_THR_MAX",
    "MPC_TILTMAX_AIR",
    "MPC_XY_P",
    "MPC_Z_P",
    "MPC_XY_VEL_P_ACC",
    "MPC_XY_VEL_I_ACC",
    "MPC_XY_VEL_D_ACC",
    "MPC_Z_VEL_P_ACC",
    "MPC_Z_VEL_I_ACC",
    "MPC_Z_VEL_D_ACC",
    "MPC_XY_VEL_MAX",
    "MPC_Z_VEL_MAX_UP",
    "MPC_Z_VEL_MAX_DN",
    "MPC_LAND_SPEED",
    "MPC_TKO_SPEED",
    "MIS_TAKEOFF_ALT",
    "COM_OF_LOSS_T",
    "COM_OBL_RC_ACT",
    "COM_FAIL_ACT_T",
    "COM_DISARM_LAND",
    "COM_DISARM_PRFLT",
    "NAV_DLL_ACT",
    "COM_DL_LOSS_T",
    "COM_ARM_WO_GPS",
    "COM_RC_IN_MODE",
    "COM_LOW_BAT_ACT",
    "SIM_LKS_PER_US",
    "SIM_LKS_DELAY_US",
    "MAV_SYS_ID",
    "SYS_AUTOSTART",
    "BAT1_N_CELLS",
]


@pytest.fixture
def table() -> ParamTable:
    return ParamTable()


def test_required_parameters_exist_with_valid_names(table: ParamTable) -> None:
    missing = [n for n in REQUIRED if n not in table]
    assert not missing
    for name in table.names():
        assert 0 < len(name) <= 16 and name.isascii()
        assert table.param_type(name) in (MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32)


def test_defaults_match_the_brief_and_wire_types(table: ParamTable) -> None:
    assert table.get("COM_OF_LOSS_T") == pytest.approx(1.0)
    assert table.get("COM_FAIL_ACT_T") == pytest.approx(5.0)
    assert table.get("COM_DISARM_LAND") == pytest.approx(2.0)
    assert table.get("COM_DISARM_PRFLT") == pytest.approx(10.0)
    assert table.get("COM_RC_IN_MODE") == 4
    assert table.get("COM_OBL_RC_ACT") == 4  # Land: with the hold delay, loss -> Hold then Land
    assert table.get("SIM_LKS_PER_US") == 25000 and isinstance(table.get("SIM_LKS_PER_US"), int)
    assert table.get("SIM_LKS_DELAY_US") == 0
    assert table.get("MAV_SYS_ID") == 1
    for name in table.names():
        value = table.get(name)
        spec = table.spec(name)
        if spec.is_int:
            assert type(value) is int
        else:
            assert type(value) is float and value == float(np.float32(value))
        assert spec.min <= value <= spec.max or math.isclose(value, spec.max, rel_tol=1e-6)


def test_set_returns_what_is_stored(table: ParamTable) -> None:
    stored = table.set("MC_ROLLRATE_P", 0.1)
    assert stored == float(np.float32(0.1)) and table.get("MC_ROLLRATE_P") == stored
    # MAVLink carries INT32 values as floats (PARAM_FLOAT capability): integral floats are accepted.
    assert table.set("SIM_LKS_PER_US", 20000.0) == 20000
    assert type(table.get("SIM_LKS_PER_US")) is int
    assert table.set("COM_ARM_WO_GPS", False) == 0
    assert table.set("MPC_XY_P", np.float64(1.25)) == pytest.approx(1.25)


@pytest.mark.parametrize(
    ("name", "value", "fragment"),
    [
        ("SIM_LKS_PER_US", 2500.5, "not an integer"),
        ("MC_ROLL_P", "fast", "must be a number"),
        ("MC_ROLL_P", True, "boolean"),
        ("MC_ROLL_P", float("nan"), "finite"),
        ("COM_OF_LOSS_T", float("inf"), "finite"),
        ("MPC_THR_HOVER", 0.95, "outside"),
        ("COM_RC_IN_MODE", 5, "outside"),
        ("MAV_SYS_ID", 0, "outside"),
    ],
)
def test_bad_values_are_refused_and_leave_the_value(
    table: ParamTable, name: str, value, fragment: str
) -> None:
    before = table.get(name)
    with pytest.raises(ParamError, match=fragment) as err:
        table.set(name, value)
    assert name in str(err.value)
    assert table.get(name) == before


def test_unknown_name_is_a_clear_value_error(table: ParamTable) -> None:
    with pytest.raises(ValueError, match="NOT_A_PARAM"):
        table.get("NOT_A_PARAM")
    with pytest.raises(ParamError, match="NOT_A_PARAM"):
        table.set("NOT_A_PARAM", 1)
    with pytest.raises(ParamError):
        table.index("NOT_A_PARAM")


def test_index_order_is_sorted_and_stable(table: ParamTable) -> None:
    names = table.names()
    assert names == sorted(names)
    assert [table.index(n) for n in names] == list(range(len(names)))
    assert all(table.name_at(i) == n for i, n in enumerate(names))
    table.set("MC_ROLL_P", 5.0)
    assert table.names() == names
    # Same specs handed over in reverse give the same indices.
    reversed_table = ParamTable(reversed([table.spec(n) for n in names]))
    assert reversed_table.names() == names
    with pytest.raises(ParamError):
        table.name_at(len(names))


def test_mapping_and_items_follow_values(table: ParamTable) -> None:
    view = table.as_mapping()
    table.set("MPC_LAND_SPEED", 0.5)
    assert view["MPC_LAND_SPEED"] == pytest.approx(0.5)
    with pytest.raises(TypeError):
        view["MPC_LAND_SPEED"] = 1.0  # type: ignore[index]
    items = list(table.items())
    assert [n for n, _ in items] == table.names()
    assert dict(items)["MPC_LAND_SPEED"] == table.get("MPC_LAND_SPEED")


def test_change_callbacks_fire_once_per_real_change(table: ParamTable) -> None:
    seen: list[tuple[str, float]] = []
    only_z: list[str] = []
    unsubscribe = table.on_change(lambda n, v: seen.append((n, v)))
    table.on_change(lambda n, v: only_z.append(n), names=["MPC_Z_P"])
    table.set("MPC_XY_P", 0.5)
    table.set("MPC_XY_P", 0.5)  # unchanged: no second call
    table.set("MPC_Z_P", 0.8)
    assert seen == [("MPC_XY_P", pytest.approx(0.5)), ("MPC_Z_P", pytest.approx(0.8))]
    assert only_z == ["MPC_Z_P"]
    unsubscribe()
    table.set("MPC_XY_P", 0.6)
    assert len(seen) == 2
    with pytest.raises(ParamError):
        table.on_change(lambda n, v: None, names=["NOPE"])


def test_reset_restores_defaults(table: ParamTable) -> None:
    default = table.spec("MPC_Z_P").default
    table.set("MPC_Z_P", 0.3)
    table.reset("MPC_Z_P")
    assert table.get("MPC_Z_P") == default


def test_overrides_are_all_or_nothing_and_name_the_source(table: ParamTable) -> None:
    applied = table.load_overrides({"MPC_XY_P": 1.1, "SIM_LKS_PER_US": 10000})
    assert applied["SIM_LKS_PER_US"] == 10000 and table.get("MPC_XY_P") == pytest.approx(1.1)
    with pytest.raises(ParamError, match=r"conditions\.yaml.*MPC_THR_HOVER"):
        table.load_overrides({"MPC_XY_P": 0.2, "MPC_THR_HOVER": 2.0}, source="conditions.yaml")
    assert table.get("MPC_XY_P") == pytest.approx(1.1)  # the valid entry was not applied either
    with pytest.raises(ParamError, match="unknown parameter 'MC_FOO'"):
        table.load_overrides({"MC_FOO": 1.0})
    with pytest.raises(ParamError, match="mapping"):
        table.load_overrides([("MPC_XY_P", 1.0)])  # type: ignore[arg-type]


def test_yaml_overrides(table: ParamTable, tmp_path) -> None:
    good = tmp_path / "params.yaml"
    good.write_text("params:\n  COM_OF_LOSS_T: 0.5\n  COM_ARM_WO_GPS: true\n")
    table.load_yaml(good)
    assert table.get("COM_OF_LOSS_T") == pytest.approx(0.5) and table.get("COM_ARM_WO_GPS") == 1
    flat = tmp_path / "flat.yaml"
    flat.write_text("MPC_TKO_SPEED: 2.0\n")
    table.load_yaml(flat)
    assert table.get("MPC_TKO_SPEED") == pytest.approx(2.0)
    bad_value = tmp_path / "bad.yaml"
    bad_value.write_text("MPC_TKO_SPEED: fast\n")
    with pytest.raises(ParamError, match=r"bad\.yaml.*MPC_TKO_SPEED"):
        table.load_yaml(bad_value)
    broken = tmp_path / "broken.yaml"
    broken.write_text("MPC_TKO_SPEED: [1, \n")
    with pytest.raises(ParamError, match=r"broken\.yaml.*YAML"):
        table.load_yaml(broken)
    listing = tmp_path / "list.yaml"
    listing.write_text("- MPC_TKO_SPEED\n")
    with pytest.raises(ParamError, match=r"list\.yaml.*mapping"):
        table.load_yaml(listing)
    with pytest.raises(ParamError, match="cannot read"):
        table.load_yaml(tmp_path / "missing.yaml")


def test_spec_table_errors() -> None:
    with pytest.raises(ParamError, match="characters"):
        ParamSpec("THIS_NAME_IS_TOO_LONG", MAV_PARAM_TYPE_REAL32, 1.0, 0.0, 2.0)
    with pytest.raises(ParamError, match="outside"):
        ParamSpec("X_DEFAULT", MAV_PARAM_TYPE_REAL32, 3.0, 0.0, 2.0)
    with pytest.raises(ParamError, match="param_type"):
        ParamSpec("X_TYPE", 99, 1, 0, 2)
    spec = ParamSpec("X_OK", MAV_PARAM_TYPE_INT32, 1, 0, 2)
    with pytest.raises(ParamError, match="defined twice"):
        ParamTable([spec, spec])


def test_control_law_defaults_win_when_their_module_exists(tmp_path, monkeypatch) -> None:
    (tmp_path / "fake_gains_ok.py").write_text(
        "GAINS = {'MC_ROLL_P': 5.0, 'MC_NEW_GAIN': 0.5, 'MC_NEW_INT': 3}\n"
    )
    (tmp_path / "fake_gains_broken.py").write_text("import module_that_is_not_there\nGAINS = {}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for mod in ("fake_gains_ok", "fake_gains_broken"):
        sys.modules.pop(mod, None)
    monkeypatch.setattr(
        params_mod,
        "_CONTROL_DEFAULT_SOURCES",
        (("fake_gains_ok", "GAINS"), ("fake_gains_absent", "GAINS")),
    )
    table = ParamTable()
    assert table.get("MC_ROLL_P") == pytest.approx(5.0)
    assert table.get("MC_NEW_GAIN") == pytest.approx(0.5)
    assert table.param_type("MC_NEW_INT") == MAV_PARAM_TYPE_INT32
    assert table.get("MC_PITCH_P") == pytest.approx(6.5)  # untouched names keep PX4's default
    monkeypatch.setattr(params_mod, "_CONTROL_DEFAULT_SOURCES", (("fake_gains_broken", "GAINS"),))
    with pytest.raises(ModuleNotFoundError):
        ParamTable()


def test_real_control_law_defaults_are_in_the_table() -> None:
    """Once the control-law modules exist, every default they declare is what the table starts with."""
    table = ParamTable()
    found = False
    for module_name, attr in params_mod._CONTROL_DEFAULT_SOURCES:
        try:
            module = __import__(module_name, fromlist=[attr])
        except ModuleNotFoundError:
            continue
        for name, value in getattr(module, attr).items():
            found = True
            assert table.get(name) == table.spec(name).coerce(value)
    if not found:
        pytest.skip("control-law modules not written yet")
