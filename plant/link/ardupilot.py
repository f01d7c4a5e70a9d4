"""What an ArduCopter SITL looks like on the wire (GCS_Common.cpp, GCS_MAVLink_Copter.cpp, 4.7.0-dev).

* HEARTBEAT: type QUADROTOR, autopilot ARDUPILOTMEGA, ``custom_mode`` the copter mode number; base_mode
  STABILIZE | MANUAL_INPUT | CUSTOM_MODE (+ GUIDED while the horizontal position controller runs, + SAFETY_ARMED).
* Nothing but HEARTBEAT until a client asks: no default streams. ``MAV_CMD_SET_MESSAGE_INTERVAL`` for a message
  ArduPilot has no ``ap_message`` for (ALTITUDE 141, TIMESYNC 111, ...) is answered DENIED with the STATUSTEXT
  "No ap_message for mavlink id (141)" (``GCS_MAVLINK::set_message_interval`` on SITL); an interval of 0 ("default")
  stops the message, as ArduPilot has no default interval for any of them on a SITL serial port.
  ``REQUEST_DATA_STREAM`` sets a group's rate (MAV_DATA_STREAM ids, GCS_MAVLink_Parameters.cpp).
* Parameters are sent as numbers in the float (no bytewise integers); AUTOPILOT_VERSION says ArduCopter 4.7.0-dev.
* TIMESYNC answers carry tc1 = the boot clock in ns at receipt, as PX4's (``timesync_receive_timestamp_ns``): the
  endpoint's common answer.
"""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from plant.link import telemetry

_M = mavlink
# The streamed messages this plant can build that ArduPilot has an ap_message for (mavlink_id_to_ap_message_id).
STREAMABLE = frozenset({
    _M.MAVLINK_MSG_ID_HEARTBEAT, _M.MAVLINK_MSG_ID_SYS_STATUS, _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    _M.MAVLINK_MSG_ID_ATTITUDE, _M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, _M.MAVLINK_MSG_ID_GPS_RAW_INT, _M.MAVLINK_MSG_ID_HIGHRES_IMU,
    _M.MAVLINK_MSG_ID_BATTERY_STATUS, _M.MAVLINK_MSG_ID_HOME_POSITION, _M.MAVLINK_MSG_ID_SYSTEM_TIME,
    _M.MAVLINK_MSG_ID_VFR_HUD, _M.MAVLINK_MSG_ID_ATTITUDE_TARGET,
})
# ArduPilot's ap_message ids that are not in pymavlink's common dialect or that this plant does not build: known
# to ArduPilot (no "No ap_message" text), never sent here.
KNOWN_NOT_BUILT = frozenset({
    _M.MAVLINK_MSG_ID_RAW_IMU, _M.MAVLINK_MSG_ID_SCALED_IMU, _M.MAVLINK_MSG_ID_SCALED_IMU2,
    _M.MAVLINK_MSG_ID_SCALED_PRESSURE, _M.MAVLINK_MSG_ID_RC_CHANNELS, _M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    _M.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT, _M.MAVLINK_MSG_ID_MISSION_CURRENT, _M.MAVLINK_MSG_ID_POWER_STATUS,
    _M.MAVLINK_MSG_ID_VIBRATION, _M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, _M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    _M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 193,  # EKF_STATUS_REPORT (ardupilotmega dialect)
})
# MAV_DATA_STREAM id -> the messages of its group this plant builds (STREAM_*_msgs in GCS_MAVLink_Parameters.cpp)
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    _M.MAV_DATA_STREAM_RAW_SENSORS: (),
    _M.MAV_DATA_STREAM_EXTENDED_STATUS: (_M.MAVLINK_MSG_ID_SYS_STATUS, _M.MAVLINK_MSG_ID_GPS_RAW_INT),
    _M.MAV_DATA_STREAM_RC_CHANNELS: (),
    _M.MAV_DATA_STREAM_POSITION: (_M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    _M.MAV_DATA_STREAM_EXTRA1: (_M.MAVLINK_MSG_ID_ATTITUDE,),
    _M.MAV_DATA_STREAM_EXTRA2: (_M.MAVLINK_MSG_ID_VFR_HUD,),
    _M.MAV_DATA_STREAM_EXTRA3: (_M.MAVLINK_MSG_ID_SYSTEM_TIME, _M.MAVLINK_MSG_ID_BATTERY_STATUS),
}
_POSITION_CONTROL_MODES = frozenset({4, 5, 6, 9, 17})  # GUIDED, LOITER, RTL, LAND, BRAKE: pos_control NE active
FIRMWARE_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | 0  # 4.7.0, FIRMWARE_VERSION_TYPE_DEV
CAPABILITIES = (
    _M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | _M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | _M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | _M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | _M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | _M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | _M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)


class ArduPilotLink:
    """The endpoint's per-autopilot choices for ArduCopter (the PX4 ones are the endpoint's defaults)."""

    name = "ardupilot"
    param_bytewise = False
    rates_hz: dict[int, float] = {}  # noqa: RUF012 - nothing is streamed until asked (copied per link)

    @staticmethod
    def heartbeat(mav: mavlink.MAVLink, s: telemetry.TelemetrySnapshot) -> mavlink.MAVLink_message:
        base = (_M.MAV_MODE_FLAG_STABILIZE_ENABLED | _M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                | _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if s.custom_mode in _POSITION_CONTROL_MODES:
            base |= _M.MAV_MODE_FLAG_GUIDED_ENABLED
        if s.armed:
            base |= _M.MAV_MODE_FLAG_SAFETY_ARMED
        return mav.heartbeat_encode(_M.MAV_TYPE_QUADROTOR, _M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, s.custom_mode,
                                    s.system_status, 3)

    @staticmethod
    def interval_refusal(msg_id: int) -> tuple[int, str] | None:
        """(result, STATUSTEXT) for a SET_MESSAGE_INTERVAL ArduPilot refuses, None if it accepts it."""
        if msg_id in STREAMABLE or msg_id in KNOWN_NOT_BUILT:
            return None
        return _M.MAV_RESULT_DENIED, f"No ap_message for mavlink id ({msg_id})"

    @staticmethod
    def streamable(msg_id: int) -> bool:
        return msg_id in STREAMABLE

    @staticmethod
    def set_mode_params(msg: Any) -> tuple[float, ...]:
        """SET_MODE as MAV_CMD_DO_SET_MODE's parameters: ArduPilot's custom_mode is the mode number itself."""
        return (float(msg.base_mode), float(msg.custom_mode), 0.0, 0.0, 0.0, 0.0, 0.0)

    @staticmethod
    def request_data_stream(link: Any, msg: Any, now_us: int) -> None:
        """REQUEST_DATA_STREAM: a group's rate (0 Hz or start_stop 0 stops it); MAV_DATA_STREAM_ALL sets all."""
        groups = DATA_STREAMS.values() if msg.req_stream_id == _M.MAV_DATA_STREAM_ALL else (
            DATA_STREAMS.get(msg.req_stream_id, ()),)
        rate = float(msg.req_message_rate) if msg.start_stop else 0.0
        for group in groups:
            for msg_id in group:
                link.streams.set_rate(msg_id, rate, now_us)

    @staticmethod
    def autopilot_version(mav: mavlink.MAVLink) -> mavlink.MAVLink_message:
        return mav.autopilot_version_encode(CAPABILITIES, FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                            0x1209, 0x5740, 0x4D50434631, [0] * 18)
