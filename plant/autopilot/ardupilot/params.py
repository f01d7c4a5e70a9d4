"""ArduCopter's parameters, as far as the personality reads them (names, defaults and units of ArduCopter 4.7).

ArduPilot puts every parameter's value in PARAM_VALUE's float as a number (an INT8 ``FS_GCS_ENABLE`` of 5 goes as
5.0; no bytewise packing as PX4), and types them INT8 / INT16 / INT32 / REAL32. The values are kept in a
:class:`ParamTable` (INT32 or REAL32 internally); ``WIRE_TYPES`` says what goes on the wire.

The flight stack underneath reads PX4-named gains from its own table; a few ArduCopter values are copied into it
(``MOT_THST_HOVER`` -> ``MPC_THR_HOVER``) so that one number drives both. ``SIM_*`` names are the plant's own
(ArduPilot SITL has SIM_* parameters too): the EKF readiness delays, and the lockstep ones, forwarded.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from plant.autopilot.params import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, ParamSpec, ParamTable

INT8, INT16, INT32, REAL32 = (mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT32,
                              mavlink.MAV_PARAM_TYPE_REAL32)
ARMING_DELAY_S = 2.0  # ArduCopter/config.h ARMING_DELAY_SEC: a build constant, not a parameter
LAND_WITH_DELAY_S = 4.0  # config.h LAND_WITH_DELAY_MS: a failsafe landing holds altitude this long first
EKF_READY_DEFAULT_S = 25.0  # measured on ArduCopter SITL: arming refused for ~25 s after boot
ORIGIN_DEFAULT_S = 42.0  # measured: LOCAL_POSITION_NED ~42 s after the first connection
FORWARDED = ("SIM_LKS_PER_US", "SIM_LKS_DELAY_US")  # the plant's lockstep parameters, in the internal table

_WIRE: dict[str, int] = {}


def _p(name: str, wire: int, default: float, lo: float, hi: float, unit: str, desc: str) -> ParamSpec:
    _WIRE[name] = wire
    kind = MAV_PARAM_TYPE_REAL32 if wire == REAL32 else MAV_PARAM_TYPE_INT32
    value: float | int = float(default) if wire == REAL32 else int(default)
    return ParamSpec(name, kind, value, lo, hi, unit, desc, "ArduCopter")


SPECS: tuple[ParamSpec, ...] = (
    _p("GUID_OPTIONS", INT32, 0, 0, 2**16 - 1, "", "Guided options; bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust"),
    _p("GUID_TIMEOUT", REAL32, 3.0, 0.1, 5.0, "s", "Guided attitude/velocity target timeout"),
    _p("MOT_THST_HOVER", REAL32, 0.35, 0.125, 0.6875, "", "Motor thrust needed to hover (learnt)"),
    _p("MOT_HOVER_LEARN", INT8, 2, 0, 2, "", "Hover thrust learning: 0 off, 1 learn, 2 learn and save"),
    _p("MOT_SPOOL_TIME", REAL32, 0.5, 0.05, 2.0, "s", "Spool-up time: zero to minimum, minimum to full"),
    _p("MOT_SPIN_ARM", REAL32, 0.10, 0.0, 0.2, "", "Throttle while armed on the ground"),
    _p("MOT_SPIN_MIN", REAL32, 0.15, 0.0, 0.3, "", "Lowest throttle in flight"),
    _p("MOT_THST_EXPO", REAL32, 0.65, -1.0, 1.0, "", "Thrust curve exponent (SITL's motors share it: thrust linear)"),
    _p("FS_GCS_ENABLE", INT8, 0, 0, 7, "", "GCS failsafe: 0 off, 1 RTL, 3 SmartRTL/RTL, 4 SmartRTL/Land, 5 Land, "
                                           "6 Auto DO_LAND_START/RTL, 7 Brake/Land"),
    _p("FS_GCS_TIMEOUT", REAL32, 5.0, 2.0, 120.0, "s", "No heartbeat from SYSID_MYGCS this long = GCS lost"),
    _p("FS_OPTIONS", INT32, 16, 0, 2**16 - 1, "", "Failsafe options; bit 4 (16): continue if landing"),
    _p("SYSID_MYGCS", INT16, 255, 1, 255, "", "System id of the ground station (its heartbeats feed FS_GCS)"),
    _p("SYSID_THISMAV", INT16, 1, 1, 255, "", "MAVLink system id of this vehicle"),
    _p("PILOT_SPEED_UP", INT16, 250, 50, 500, "cm/s", "Pilot's maximum climb rate"),
    _p("PILOT_SPEED_DN", INT16, 0, 0, 500, "cm/s", "Pilot's maximum descent rate (0: PILOT_SPEED_UP)"),
    _p("WPNAV_SPEED", REAL32, 1000, 10, 2000, "cm/s", "Horizontal speed of auto modes (RTL)"),
    _p("WPNAV_SPEED_UP", REAL32, 250, 10, 1000, "cm/s", "Climb speed of auto modes; guided climb-rate scale"),
    _p("WPNAV_SPEED_DN", REAL32, 150, 10, 500, "cm/s", "Descent speed of auto modes; guided climb-rate scale"),
    _p("LAND_SPEED", INT16, 50, 30, 200, "cm/s", "Final descent speed of landing"),
    _p("LAND_SPEED_HIGH", INT16, 0, 0, 500, "cm/s", "Descent speed above LAND_ALT_LOW (0: WPNAV_SPEED_DN)"),
    _p("LAND_ALT_LOW", INT16, 1000, 100, 10000, "cm", "Altitude where landing slows to LAND_SPEED"),
    _p("RTL_ALT", INT32, 1500, 0, 300000, "cm", "Return altitude (0: current)"),
    _p("RTL_LOIT_TIME", INT32, 5000, 0, 60000, "ms", "Loiter above home before the final descent"),
    _p("DISARM_DELAY", INT8, 10, 0, 127, "s", "Auto-disarm this long after landing, idle"),
    _p("ARMING_CHECK", INT32, 1, 0, 2**20, "", "Arming checks (1: all)"),
    _p("ANGLE_MAX", INT16, 3000, 1000, 8000, "cdeg", "Maximum lean angle"),
    _p("FRAME_CLASS", INT8, 1, 0, 20, "", "Frame class (1: quad)"),
    _p("FRAME_TYPE", INT8, 1, 0, 20, "", "Frame type (1: X)"),
    _p("SIM_EKF_READY_S", REAL32, EKF_READY_DEFAULT_S, 0.0, 600.0, "s",
       "Plant: EKF (attitude) healthy this long after the first connection; arming refused before"),
    _p("SIM_ORIGIN_S", REAL32, ORIGIN_DEFAULT_S, 0.0, 600.0, "s",
       "Plant: EKF origin set this long after the first connection; no position before"),
)
WIRE_TYPES: dict[str, int] = dict(_WIRE)


def copter_param_table() -> ParamTable:
    return ParamTable(SPECS)


class ArduParamStore:
    """The endpoint's view: ArduCopter's names (plus the forwarded lockstep ones), wire types, no bytewise ints.

    ArduPilot casts a PARAM_SET float to the parameter's integer type; here it is rounded, then range-checked."""

    def __init__(self, table: ParamTable, internal: ParamTable) -> None:
        self.table = table
        self.internal = internal
        self._names = sorted([*table.names(), *FORWARDED])

    def names(self) -> list[str]:
        return list(self._names)

    def _owner(self, name: str) -> ParamTable:
        return self.internal if name in FORWARDED else self.table

    def get(self, name: str) -> float:
        return float(self._owner(name).get(name))

    def set(self, name: str, value: float) -> float:
        owner = self._owner(name)
        if owner.param_type(name) == MAV_PARAM_TYPE_INT32:
            value = round(value)
        return float(owner.set(name, value))

    def param_type(self, name: str) -> int:
        return WIRE_TYPES.get(name, int(self._owner(name).param_type(name)))
