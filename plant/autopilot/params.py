"""PX4-style parameter table of the emulated autopilot.

Clients (QGroundControl, MAVSDK, the companion) read and write these over the MAVLink parameter protocol, so
names, MAVLink types, units and defaults follow PX4 (v1.14-era semantics) unless a parameter says otherwise.
Values are stored exactly as they go on the wire: INT32 as Python ``int``, REAL32 rounded to float32, so a
value read back equals what was sent. Units are PX4's (deg, deg/s where PX4 uses them); the code reading a
parameter converts to SI.

Order: ``names()`` is sorted by name, as PX4 sorts its parameter list, so indices are stable whatever order
the parameters were defined in.
"""

from __future__ import annotations

import importlib
import math
import numbers
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import yaml
from pymavlink.dialects.v20 import common as mavlink

from flightcore.problems import yaml_problem
from flightcore.yaml_safe import safe_load

MAV_PARAM_TYPE_INT32 = mavlink.MAV_PARAM_TYPE_INT32
MAV_PARAM_TYPE_REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
PARAM_NAME_MAX_LEN = 16  # PARAM_VALUE.param_id is char[16]

ParamValue = int | float
ChangeCallback = Callable[[str, ParamValue], None]


class ParamError(ValueError):
    """A parameter operation was refused; the message names the parameter (and source file if any)."""


def _f32(x: float) -> float:
    """What a REAL32 parameter really holds after a trip over MAVLink."""
    return float(np.float32(x))


@dataclass(frozen=True)
class ParamSpec:
    name: str
    param_type: int  # MAV_PARAM_TYPE_INT32 or MAV_PARAM_TYPE_REAL32
    default: ParamValue
    min: ParamValue
    max: ParamValue
    unit: str = ""
    description: str = ""
    group: str = ""

    def __post_init__(self) -> None:
        if not self.name or len(self.name) > PARAM_NAME_MAX_LEN or not self.name.isascii():
            raise ParamError(f"parameter name {self.name!r} must be 1..{PARAM_NAME_MAX_LEN} ASCII characters")
        if self.param_type not in (MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32):
            raise ParamError(f"{self.name}: param_type must be MAV_PARAM_TYPE_INT32 or MAV_PARAM_TYPE_REAL32")
        for label, v in (("min", self.min), ("max", self.max), ("default", self.default)):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise ParamError(f"{self.name}: {label} must be a finite number, got {v!r}")
        if self.min > self.max:
            raise ParamError(f"{self.name}: min {self.min} > max {self.max}")
        # The default goes through the same coercion as any set(), so a bad table fails at import.
        object.__setattr__(self, "default", self.coerce(self.default))

    @property
    def is_int(self) -> bool:
        return self.param_type == MAV_PARAM_TYPE_INT32

    def coerce(self, value: Any, source: str = "") -> ParamValue:
        """Validate ``value`` for this parameter and return what would be stored."""
        where = f"{source}: " if source else ""
        if isinstance(value, bool):
            if not self.is_int:
                raise ParamError(f"{where}{self.name} is REAL32; got a boolean {value!r}")
            value = int(value)
        if not isinstance(value, numbers.Real):
            raise ParamError(f"{where}{self.name} must be a number, got {type(value).__name__} {value!r}")
        fval = float(value)
        if not math.isfinite(fval):
            raise ParamError(f"{where}{self.name} must be finite, got {value!r}")
        if self.is_int:
            if fval != round(fval):
                raise ParamError(f"{where}{self.name} is INT32; {value!r} is not an integer")
            stored: ParamValue = round(fval)
            lo, hi = int(self.min), int(self.max)
        else:
            stored = _f32(fval)
            lo, hi = _f32(self.min), _f32(self.max)
        if not lo <= stored <= hi:
            unit = f" {self.unit}" if self.unit else ""
            raise ParamError(f"{where}{self.name}={value!r} is outside [{self.min}, {self.max}]{unit}")
        return stored


def _r(name: str, default: float, lo: float, hi: float, unit: str, desc: str, group: str) -> ParamSpec:
    return ParamSpec(name, MAV_PARAM_TYPE_REAL32, float(default), float(lo), float(hi), unit, desc, group)


def _i(name: str, default: int, lo: int, hi: int, unit: str, desc: str, group: str) -> ParamSpec:
    return ParamSpec(name, MAV_PARAM_TYPE_INT32, int(default), int(lo), int(hi), unit, desc, group)


_ATT = "Multicopter Attitude Control"
_RATE = "Multicopter Rate Control"
_POS = "Multicopter Position Control"
_COM = "Commander"
_LND = "Land Detector"
_BAT = "Battery Calibration"
_SIM = "Simulation"
_SYS = "System"

# PX4's own defaults; used for a control-law parameter only until the control-law modules provide theirs.
_CONTROL_SPECS: tuple[ParamSpec, ...] = (
    _r("MC_ROLL_P", 6.5, 0.0, 12.0, "1/s", "Roll attitude P gain (angle error -> rate setpoint)", _ATT),
    _r("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "Pitch attitude P gain", _ATT),
    _r("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "Yaw attitude P gain", _ATT),
    _r("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "", "Yaw weight in the reduced/full attitude blend", _ATT),
    _r("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Max roll rate setpoint", _ATT),
    _r("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Max pitch rate setpoint", _ATT),
    _r("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "Max yaw rate setpoint", _ATT),
    _r("MC_ROLLRATE_P", 0.15, 0.0, 0.5, "", "Roll rate P gain (rad/s error -> normalised torque)", _RATE),
    _r("MC_ROLLRATE_I", 0.2, 0.0, 10.0, "", "Roll rate I gain", _RATE),
    _r("MC_ROLLRATE_D", 0.003, 0.0, 0.1, "", "Roll rate D gain", _RATE),
    _r("MC_ROLLRATE_K", 1.0, 0.01, 5.0, "", "Roll rate controller overall gain (ideal form)", _RATE),
    _r("MC_PITCHRATE_P", 0.15, 0.0, 0.6, "", "Pitch rate P gain", _RATE),
    _r("MC_PITCHRATE_I", 0.2, 0.0, 10.0, "", "Pitch rate I gain", _RATE),
    _r("MC_PITCHRATE_D", 0.003, 0.0, 0.1, "", "Pitch rate D gain", _RATE),
    _r("MC_PITCHRATE_K", 1.0, 0.01, 5.0, "", "Pitch rate controller overall gain", _RATE),
    _r("MC_YAWRATE_P", 0.2, 0.0, 0.6, "", "Yaw rate P gain", _RATE),
    _r("MC_YAWRATE_I", 0.1, 0.0, 10.0, "", "Yaw rate I gain", _RATE),
    _r("MC_YAWRATE_D", 0.0, 0.0, 0.1, "", "Yaw rate D gain", _RATE),
    _r("MC_YAWRATE_K", 1.0, 0.01, 5.0, "", "Yaw rate controller overall gain", _RATE),
    _r("MC_RR_INT_LIM", 0.3, 0.0, 1.0, "", "Roll rate integrator limit (normalised torque)", _RATE),
    _r("MC_PR_INT_LIM", 0.3, 0.0, 1.0, "", "Pitch rate integrator limit", _RATE),
    _r("MC_YR_INT_LIM", 0.3, 0.0, 1.0, "", "Yaw rate integrator limit", _RATE),
    _r(
        "IMU_DGYRO_CUTOFF",
        30.0,
        0.0,
        1000.0,
        "Hz",
        "Low-pass on the differentiated gyro (rate D term)",
        _RATE,
    ),
    _r("MPC_THR_XY_MARG", 0.3, 0.0, 0.5, "norm", "Horizontal thrust margin kept at full thrust", _POS),
    _r("MPC_VELD_LP", 5.0, 0.0, 10.0, "Hz", "Low-pass on the velocity derivative (velocity D term)", _POS),
    _r("MPC_THR_HOVER", 0.5, 0.1, 0.8, "norm", "Normalised collective thrust that hovers", _POS),
    _r(
        "MPC_THR_MIN", 0.12, 0.05, 1.0, "norm", "Minimum collective thrust in position-controlled modes", _POS
    ),
    _r("MPC_THR_MAX", 1.0, 0.0, 1.0, "norm", "Maximum collective thrust in position-controlled modes", _POS),
    _r("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "deg", "Maximum tilt in position-controlled modes", _POS),
    _r("MPC_XY_P", 0.95, 0.0, 2.0, "1/s", "Horizontal position P gain", _POS),
    _r("MPC_Z_P", 1.0, 0.0, 1.5, "1/s", "Vertical position P gain", _POS),
    _r("MPC_XY_VEL_P_ACC", 1.8, 0.0, 5.0, "1/s", "Horizontal velocity P gain (m/s error -> m/s^2)", _POS),
    _r("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0, "1/s^2", "Horizontal velocity I gain", _POS),
    _r("MPC_XY_VEL_D_ACC", 0.2, 0.0, 2.0, "", "Horizontal velocity D gain", _POS),
    _r("MPC_Z_VEL_P_ACC", 4.0, 0.0, 15.0, "1/s", "Vertical velocity P gain", _POS),
    _r("MPC_Z_VEL_I_ACC", 2.0, 0.0, 3.0, "1/s^2", "Vertical velocity I gain", _POS),
    _r("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0, "", "Vertical velocity D gain", _POS),
    _r("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "m/s", "Maximum horizontal speed", _POS),
    _r("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "m/s", "Maximum climb rate", _POS),
    _r("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "m/s", "Maximum descent rate", _POS),
    _r("MPC_LAND_SPEED", 0.7, 0.1, 3.0, "m/s", "Descent rate of Land mode", _POS),
    _r("MPC_TKO_SPEED", 1.5, 0.5, 5.0, "m/s", "Climb rate of Takeoff mode", _POS),
)

_OTHER_SPECS: tuple[ParamSpec, ...] = (
    _r(
        "MIS_TAKEOFF_ALT",
        2.5,
        0.0,
        80.0,
        "m",
        "Takeoff height above home when the command gives none",
        "Mission",
    ),
    _r(
        "NAV_MC_ALT_RAD",
        0.8,
        0.05,
        10.0,
        "m",
        "Altitude acceptance: takeoff done within this of the target",
        "Mission",
    ),
    # --- commander / failsafe -------------------------------------------------------------------------
    _r("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "s", "No offboard setpoint for this long = offboard lost", _COM),
    _i(
        "COM_OBL_RC_ACT",
        4,
        0,
        7,
        "",
        "Offboard loss action: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold, "
        "6 Terminate, 7 Disarm. Without manual control 0-2 fall back to Hold and Return to Land. "
        "PX4 default 0; ours 4 so a lost companion ends in Hold then Land",
        _COM,
    ),
    _r(
        "COM_FAIL_ACT_T",
        5.0,
        0.0,
        25.0,
        "s",
        "Hold this long after a failsafe triggers before its action",
        _COM,
    ),
    _r("COM_DISARM_LAND", 2.0, -1.0, 20.0, "s", "Auto-disarm this long after landing (<= 0 disables)", _COM),
    _r(
        "COM_DISARM_PRFLT",
        10.0,
        -1.0,
        20.0,
        "s",
        "Auto-disarm if no takeoff this long after arming (<= 0 off)",
        _COM,
    ),
    _i(
        "NAV_DLL_ACT",
        0,
        0,
        6,
        "",
        "GCS link loss action: 0 Disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm",
        _COM,
    ),
    _i("COM_DL_LOSS_T", 10, 5, 300, "s", "No GCS heartbeat for this long = data link lost", _COM),
    _i(
        "COM_ARM_WO_GPS",
        1,
        0,
        1,
        "",
        "1 allows arming without GNSS (this plant has none: 0 forbids arming)",
        _COM,
    ),
    _i(
        "COM_RC_IN_MODE",
        4,
        0,
        4,
        "",
        "Manual control source: 0 RC, 1 MAVLink, 2-3 both, 4 none (no manual control: Position mode off)",
        _COM,
    ),
    _i(
        "COM_LOW_BAT_ACT",
        0,
        0,
        3,
        "",
        "Low battery action: 0 Warning, 2 Land at critical, 3 Return at critical then Land at emergency",
        _COM,
    ),
    _r("BAT_LOW_THR", 0.15, 0.12, 0.5, "norm", "Low battery level (warning, arming refused)", _BAT),
    _r("BAT_CRIT_THR", 0.07, 0.05, 0.5, "norm", "Critical battery level (COM_LOW_BAT_ACT)", _BAT),
    _r("BAT_EMERGEN_THR", 0.05, 0.03, 0.5, "norm", "Emergency battery level (land)", _BAT),
    _i("BAT1_N_CELLS", 4, 1, 16, "", "Number of cells of battery 1", _BAT),
    # --- land detector --------------------------------------------------------------------------------
    _r("LNDMC_Z_VEL_MAX", 0.25, 0.05, 2.0, "m/s", "Faster vertically than this = not landed", _LND),
    _r("LNDMC_XY_VEL_MAX", 1.5, 0.1, 10.0, "m/s", "Faster horizontally than this = not landed", _LND),
    _r("LNDMC_TRIG_TIME", 1.0, 0.1, 10.0, "s", "Time through ground contact, maybe landed and landed", _LND),
    _r(
        "LNDMC_LOW_T_THR",
        0.3,
        0.1,
        0.9,
        "norm",
        "Low thrust threshold as a fraction from MPC_THR_MIN to MPC_THR_HOVER",
        _LND,
    ),
    # --- lockstep / sim (ours, not PX4's) ---------------------------------------------------------------
    _i("SIM_LKS_PER_US", 25000, 1000, 1000000, "us", "Lockstep control period", _SIM),
    _i("SIM_LKS_DELAY_US", 0, 0, 1000000, "us", "Modelled computation delay of a lockstep setpoint", _SIM),
    # --- identity -------------------------------------------------------------------------------------
    _i("MAV_SYS_ID", 1, 1, 250, "", "MAVLink system id", "MAVLink"),
    _i("MAV_COMP_ID", 1, 1, 250, "", "MAVLink component id of the autopilot", "MAVLink"),
    _i("SYS_AUTOSTART", 4001, 0, 9999999, "", "Airframe id (4001 = generic quadcopter)", _SYS),
)

# Modules whose default-gain dicts win over the PX4 defaults above (they tune the laws they implement).
_CONTROL_DEFAULT_SOURCES = (
    ("plant.autopilot.attitude_control", "ATTITUDE_DEFAULTS"),
    ("plant.autopilot.position_control", "POSITION_DEFAULTS"),
)
_UNKNOWN_BOUND = 1.0e9


def _control_defaults() -> dict[str, tuple[Any, str]]:
    """Control-law modules' defaults, if those modules exist yet; any other import failure raises."""
    out: dict[str, tuple[Any, str]] = {}
    for module_name, attr in _CONTROL_DEFAULT_SOURCES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        table = getattr(module, attr, None)
        if table is None:
            continue
        if not isinstance(table, Mapping):
            raise ParamError(f"{module_name}.{attr} must be a mapping of parameter name to default")
        for name, value in table.items():
            out[str(name)] = (value, f"{module_name}.{attr}")
    return out


def default_specs() -> list[ParamSpec]:
    """All parameter specs, with the control-law modules' defaults applied where they provide one."""
    specs = {s.name: s for s in (*_CONTROL_SPECS, *_OTHER_SPECS)}
    for name, (value, source) in _control_defaults().items():
        if name in specs:
            base = specs[name]
            specs[name] = ParamSpec(
                base.name,
                base.param_type,
                base.coerce(value, source),
                base.min,
                base.max,
                base.unit,
                base.description,
                base.group,
            )
        else:
            # A gain our table does not know yet: keep it visible over MAVLink rather than drop it.
            is_int = isinstance(value, numbers.Integral) and not isinstance(value, bool)
            specs[name] = ParamSpec(
                name,
                MAV_PARAM_TYPE_INT32 if is_int else MAV_PARAM_TYPE_REAL32,
                value,
                -_UNKNOWN_BOUND,
                _UNKNOWN_BOUND,
                "",
                f"default from {source}",
                "Control laws",
            )
    return list(specs.values())


class ParamTable:
    """Name -> value store with PX4 semantics for types, ranges and a stable index order."""

    def __init__(self, specs: Iterable[ParamSpec] | None = None) -> None:
        spec_list = list(default_specs() if specs is None else specs)
        self._specs: dict[str, ParamSpec] = {}
        for s in spec_list:
            if s.name in self._specs:
                raise ParamError(f"parameter {s.name} defined twice")
            self._specs[s.name] = s
        self._names: list[str] = sorted(self._specs)
        self._index = {n: i for i, n in enumerate(self._names)}
        self._values: dict[str, ParamValue] = {n: self._specs[n].default for n in self._names}
        self._callbacks: list[tuple[ChangeCallback, frozenset[str] | None]] = []

    # ---- lookup ---------------------------------------------------------------------------------------
    def spec(self, name: str) -> ParamSpec:
        try:
            return self._specs[name]
        except (KeyError, TypeError):
            raise ParamError(f"unknown parameter {name!r}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __len__(self) -> int:
        return len(self._names)

    def names(self) -> list[str]:
        return list(self._names)

    def index(self, name: str) -> int:
        self.spec(name)
        return self._index[name]

    def name_at(self, index: int) -> str:
        if not 0 <= index < len(self._names):
            raise ParamError(f"parameter index {index} outside 0..{len(self._names) - 1}")
        return self._names[index]

    def param_type(self, name: str) -> int:
        return self.spec(name).param_type

    def get(self, name: str) -> ParamValue:
        try:  # one lookup on the hot path (the autopilot reads ~10 values per 10 ms tick)
            return self._values[name]
        except (KeyError, TypeError):
            raise ParamError(f"unknown parameter {name!r}") from None

    def as_mapping(self) -> Mapping[str, ParamValue]:
        """Live read-only view (name -> value); writes go through ``set`` so they are checked."""
        return MappingProxyType(self._values)

    def items(self) -> Iterator[tuple[str, ParamValue]]:
        return ((n, self._values[n]) for n in self._names)

    # ---- change ---------------------------------------------------------------------------------------
    def set(self, name: str, value: Any) -> ParamValue:
        """Store ``value`` (checked, coerced to the wire type) and return what is stored."""
        stored = self.spec(name).coerce(value)
        self._store(name, stored)
        return stored

    def reset(self, name: str | None = None) -> None:
        for n in [name] if name is not None else self._names:
            self._store(n, self.spec(n).default)

    def load_overrides(
        self, overrides: Mapping[str, Any], source: str = "overrides"
    ) -> dict[str, ParamValue]:
        """Apply a name -> value mapping all-or-nothing; errors name the parameter and ``source``."""
        if not isinstance(overrides, Mapping):
            raise ParamError(f"{source}: parameter overrides must be a mapping of NAME: value")
        checked: dict[str, ParamValue] = {}
        for name, value in overrides.items():
            if name not in self._specs:
                raise ParamError(f"{source}: unknown parameter {name!r}")
            checked[name] = self._specs[name].coerce(value, source)
        for name, stored in checked.items():
            self._store(name, stored)
        return checked

    def load_yaml(self, path: str | Path) -> dict[str, ParamValue]:
        """Overrides from a YAML file holding a mapping NAME: value (or such a mapping under ``params:``)."""
        path = Path(path)
        try:
            with open(path, encoding="utf-8") as fh:
                data = safe_load(fh)  # within flightcore.yaml_safe's limits (nesting depth, expanded size)
        except OSError as exc:
            raise ParamError(f"{path}: cannot read parameter file ({exc.strerror})") from exc
        except yaml.YAMLError as exc:  # a syntax error, or over a limit: at its line
            raise ParamError(str(yaml_problem(exc, str(path)))) from None
        if data is None:
            return {}
        if isinstance(data, Mapping) and set(data) == {"params"}:
            data = data["params"]
        return self.load_overrides(data, source=str(path))

    def on_change(self, fn: ChangeCallback, names: Iterable[str] | None = None) -> Callable[[], None]:
        """Call ``fn(name, value)`` after a value changes (only ``names`` if given); returns unsubscribe."""
        watch = None if names is None else frozenset(names)
        if watch is not None:
            for n in watch:
                self.spec(n)
        entry = (fn, watch)
        self._callbacks.append(entry)

        def unsubscribe() -> None:
            if entry in self._callbacks:
                self._callbacks.remove(entry)

        return unsubscribe

    def _store(self, name: str, stored: ParamValue) -> None:
        if self._values[name] == stored:
            return
        self._values[name] = stored
        for fn, watch in list(self._callbacks):
            if watch is None or name in watch:
                fn(name, stored)
