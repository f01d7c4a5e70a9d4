"""PX4 conventions both processes must agree on: custom modes, ports, ids."""

from __future__ import annotations

from enum import IntEnum

OFFBOARD_PORT = 14540  # PX4 SITL: offboard API / MAVSDK / companion
GCS_PORT = 14550  # PX4 SITL: ground station
AUTOPILOT_SYSID = 1
AUTOPILOT_COMPID = 1
COMPANION_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
GCS_SYSID = 255


class MainMode(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class AutoSubMode(IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3  # "Hold"
    MISSION = 4
    RTL = 5
    LAND = 6


def encode_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 packs main mode in byte 2 and sub mode in byte 3 of HEARTBEAT.custom_mode."""
    return (int(main) << 16) | (int(sub) << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(custom_mode: int) -> str:
    main, sub = decode_custom_mode(custom_mode)
    if main == MainMode.AUTO:
        try:
            return f"AUTO.{AutoSubMode(sub).name}"
        except ValueError:
            return f"AUTO.{sub}"
    try:
        return MainMode(main).name
    except ValueError:
        return f"MODE_{main}.{sub}"


HOLD_MODE = encode_custom_mode(MainMode.AUTO, AutoSubMode.LOITER)
LAND_MODE = encode_custom_mode(MainMode.AUTO, AutoSubMode.LAND)
OFFBOARD_MODE = encode_custom_mode(MainMode.OFFBOARD)
POSCTL_MODE = encode_custom_mode(MainMode.POSCTL)
TAKEOFF_MODE = encode_custom_mode(MainMode.AUTO, AutoSubMode.TAKEOFF)
