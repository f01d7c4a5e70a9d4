"""What the plant writes to its run log: one method per kind of record, so the log layout lives in one place.

Time stamps are the plant clock (sim time in lockstep) in ns; ground truth is written only here, never on the
companion's link. The layout (topics, schemas, frames) is documented in docs/logs.md.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from flightcore import foxglove as fx
from flightcore.frames import ned_to_enu, quat_frd_ned_to_flu_enu, rotate_wxyz
from flightcore.runlog import RunLog, mavlink_payload, mavlink_schema, object_schema, software_versions
from plant.link.mavlink_endpoint import decode_thrust_body

TRUTH = "/plant/truth"
ATTITUDE_LOOP = "/plant/attitude_loop"
SETPOINT = "/plant/setpoint"
SETPOINT_REJECTED = "/plant/setpoint_rejected"
COMMANDS = "/plant/commands"
EVENTS = "/plant/events"
TF = "/plant/tf"
MAVLINK_RX = "/plant/mavlink_rx/"  # + message name: what the plant decoded from its peers (companion, GCS)

_SCHEMAS = {
    TRUTH: object_schema("mpcflight.plant.Truth", {
        "t_s": "number", "pos_ned_m": ("number", 3), "vel_ned_mps": ("number", 3), "q_frd_ned": ("number", 4),
        "omega_frd_radps": ("number", 3), "rotor_speed_radps": ("number", 0), "wind_ned_mps": ("number", 3),
        "aero_force_ned_n": ("number", 3), "thrust_n": "number", "on_ground": "boolean",
    }, "Ground truth of the vehicle (world NED, body FRD); aero force = body and rotor drag in NED.",
        units={"thrust_n": "total rotor thrust, N"}),
    ATTITUDE_LOOP: object_schema("mpcflight.plant.AttitudeLoop", {
        "t_s": "number", "source": "string", "q_sp_frd_ned": ("number", 4), "thrust_sp_norm": "number",
        "rate_sp_frd_radps": ("number", 3), "torque_norm_frd": ("number", 3), "motor_cmd": ("number", 0),
        "saturated": "boolean", "armed": "boolean", "custom_mode": "integer", "landed_state": "integer",
    }, "The emulated autopilot's 100 Hz attitude loop: setpoint in force, rate setpoint, mixer output, mode."),
    SETPOINT: object_schema("mpcflight.plant.Setpoint", {
        "t_s": "number", "stamp_ms": "integer", "type_mask": "integer", "q_frd_ned": ("number", 4),
        "thrust_norm": "number", "body_rates_frd_radps": ("number", 3), "thrust_body_norm_frd": ("number", 3),
        "source": ("integer", 2),
    }, "SET_ATTITUDE_TARGET the plant accepted, as received (stamp_ms echoes the lockstep tick; what the type_mask "
       "ignores is as sent, NaN as null; thrust_body is the extension field, zeros when absent)."),
    SETPOINT_REJECTED: object_schema("mpcflight.plant.SetpointRejected", {
        "t_s": "number", "stamp_ms": "integer", "type_mask": "integer", "q_frd_ned": ("number", 4),
        "thrust_norm": "number", "body_rates_frd_radps": ("number", 3), "thrust_body_norm_frd": ("number", 3),
        "source": ("integer", 2), "target": ("integer", 2), "link": "string", "reason": "string",
    }, "SET_ATTITUDE_TARGET the plant refused, as received, and why: not for this vehicle, a source the allow-list "
       "does not name, or unusable as its type_mask reads (non-finite, non-unit, thrust out of range, nothing to "
       "fly)."),
    COMMANDS: object_schema("mpcflight.plant.Command", {
        "t_s": "number", "command": "integer", "params": ("number", 0), "source": ("integer", 2),
        "result": "integer", "text": "string", "link": "string", "kind": "string", "confirmation": "integer",
        "retry": "boolean",
    }, "Every MAVLink command the plant answered (COMMAND_LONG, COMMAND_INT, legacy SET_MODE), with its MAV_RESULT; "
       "retry: a retry answered from the acknowledgement cache, not executed again."),
}


class PlantLog:
    def __init__(self, path: Path, metadata: dict[str, dict[str, str]]) -> None:
        software = {"plant_software": software_versions()}
        self.runlog = RunLog(path, profile="mpcflight-plant", metadata={**metadata, **software})
        for topic, schema in _SCHEMAS.items():
            self.runlog.register(topic, schema)
        self.runlog.register(TF, fx.FoxgloveCodec(fx.fm.FrameTransforms))
        self.runlog.register(EVENTS, fx.FoxgloveCodec(fx.fm.Log))
        self._mavlink_topics: set[str] = set()

    def close(self) -> None:
        self.runlog.close()

    def _log(self, topic: str, t_us: int, payload: Any) -> None:
        self.runlog.log(topic, t_us * 1000, payload)

    def config(self, name: str, data: bytes, media_type: str = "application/json") -> None:
        self.runlog.attach(name, data, media_type)

    def truth(self, t_us: int, vehicle: Any, stack: Any) -> None:
        st = vehicle.state
        internals = stack.internals
        t_s = t_us * 1e-6
        self._log(TRUTH, t_us, {
            "t_s": t_s, "pos_ned_m": st.pos_ned_m, "vel_ned_mps": st.vel_ned_mps, "q_frd_ned": st.q_frd_ned,
            "omega_frd_radps": st.omega_frd_radps, "rotor_speed_radps": st.rotor_speed_radps,
            "wind_ned_mps": vehicle.wind_ned_mps, "aero_force_ned_n": rotate_wxyz(st.q_frd_ned, vehicle.drag_frd_n),
            "thrust_n": sum(vehicle.rotor_thrust_n.tolist()), "on_ground": bool(vehicle.on_ground),
        })
        self._log(TF, t_us, fx.frame_transforms(t_us * 1000, ned_to_enu(st.pos_ned_m),
                                                quat_frd_ned_to_flu_enu(st.q_frd_ned), fx.BASE_FRAME))
        self._log(ATTITUDE_LOOP, t_us, {
            "t_s": t_s, "source": internals.source, "q_sp_frd_ned": internals.q_sp_frd_ned,
            "thrust_sp_norm": internals.thrust_sp_norm, "rate_sp_frd_radps": internals.rate_sp_frd_radps,
            "torque_norm_frd": internals.torque_norm_frd, "motor_cmd": internals.motor_cmd,
            "saturated": bool(internals.saturated), "armed": bool(stack.commander.armed),
            "custom_mode": int(stack.commander.custom_mode), "landed_state": int(stack.landed_state),
        })

    def command(self, t_us: int, cmd: int, params: tuple[float, ...], source: tuple[int, int], result: int,
                text: str, *, link: str = "", kind: str = "COMMAND_LONG", confirmation: int = 0,
                retry: bool = False) -> None:
        self._log(COMMANDS, t_us, {"t_s": t_us * 1e-6, "command": cmd, "params": list(params),
                                   "source": list(source), "result": result, "text": text, "link": link,
                                   "kind": kind, "confirmation": int(confirmation), "retry": bool(retry)})

    def setpoint(self, t_us: int, msg: Any, source: tuple[int, int] = (0, 0)) -> None:
        self._log(SETPOINT, t_us, _attitude_target_record(t_us, msg, source))

    def setpoint_rejected(self, t_us: int, link: str, msg: Any, source: tuple[int, int], reason: str) -> None:
        self._log(SETPOINT_REJECTED, t_us, _attitude_target_record(t_us, msg, source) | {
            "target": [int(msg.target_system), int(msg.target_component)], "link": link, "reason": reason,
        })

    def mavlink_rx(self, t_us: int, link: str, msg: Any) -> None:
        topic = MAVLINK_RX + msg.get_type()
        if topic not in self._mavlink_topics:
            schema = mavlink_schema(msg)
            schema["properties"]["link"] = {"type": "string", "description": "which of the plant's links"}
            self.runlog.register(topic, schema)
            self._mavlink_topics.add(topic)
        self._log(topic, t_us, mavlink_payload(msg) | {"link": link})

    def event(self, t_us: int, kind: str, message: str, level: int = logging.INFO) -> None:
        self._log(EVENTS, t_us, fx.log_line(t_us * 1000, f"plant.{kind}", message, level))


def _attitude_target_record(t_us: int, msg: Any, source: tuple[int, int]) -> dict[str, Any]:
    """A SET_ATTITUDE_TARGET's fields for the log (NaN stays NaN: written as null)."""
    return {
        "t_s": t_us * 1e-6, "stamp_ms": int(msg.time_boot_ms), "type_mask": int(msg.type_mask),
        "q_frd_ned": [float(c) for c in msg.q], "thrust_norm": float(msg.thrust),
        "body_rates_frd_radps": [float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate)],
        "thrust_body_norm_frd": list(decode_thrust_body(msg)),
        "source": [int(source[0]), int(source[1])],
    }
