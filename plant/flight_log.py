"""What the plant writes to its run log: one method per kind of record, so the log layout lives in one place.

Time stamps are the plant clock (sim time in lockstep) in ns; ground truth is written only here, never on the
companion's link.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from flightcore.frames import rotate_wxyz
from flightcore.runlog import RunLog


class PlantLog:
    def __init__(self, path: Path, metadata: dict[str, dict[str, str]]) -> None:
        self.runlog = RunLog(path, profile="mpcflight-plant", metadata=metadata)

    def close(self) -> None:
        self.runlog.close()

    def _log(self, topic: str, t_us: int, payload: dict[str, Any]) -> None:
        self.runlog.log(topic, t_us * 1000, payload)

    def config(self, name: str, data: bytes, media_type: str = "application/json") -> None:
        self.runlog.attach(name, data, media_type)

    def truth(self, t_us: int, vehicle: Any, stack: Any) -> None:
        st = vehicle.state
        internals = stack.internals
        t_s = t_us * 1e-6
        self._log("/plant/truth", t_us, {
            "t_s": t_s, "pos_ned_m": st.pos_ned_m, "vel_ned_mps": st.vel_ned_mps, "q_frd_ned": st.q_frd_ned,
            "omega_frd_radps": st.omega_frd_radps, "rotor_speed_radps": st.rotor_speed_radps,
            "wind_ned_mps": vehicle.wind_ned_mps, "aero_force_ned_n": rotate_wxyz(st.q_frd_ned, vehicle.drag_frd_n),
            "on_ground": bool(vehicle.on_ground),
        })  # fmt: skip
        self._log("/plant/attitude_loop", t_us, {
            "t_s": t_s, "source": internals.source, "q_sp_frd_ned": internals.q_sp_frd_ned,
            "thrust_sp_norm": internals.thrust_sp_norm, "rate_sp_frd_radps": internals.rate_sp_frd_radps,
            "torque_norm_frd": internals.torque_norm_frd, "motor_cmd": internals.motor_cmd,
            "saturated": internals.saturated, "armed": stack.commander.armed,
            "custom_mode": stack.commander.custom_mode, "landed_state": stack.landed_state,
        })  # fmt: skip

    def command(self, t_us: int, cmd: int, params: tuple[float, ...], source: tuple[int, int], result: int,
                text: str) -> None:  # fmt: skip
        self._log("/plant/commands", t_us, {"t_s": t_us * 1e-6, "command": cmd, "params": list(params),
                                            "source": list(source), "result": result, "text": text})  # fmt: skip

    def setpoint(self, t_us: int, msg: Any) -> None:
        self._log("/plant/setpoint", t_us, {
            "t_s": t_us * 1e-6, "stamp_ms": int(msg.time_boot_ms), "type_mask": int(msg.type_mask),
            "q_frd_ned": list(msg.q), "thrust_norm": float(msg.thrust),
            "body_rates_frd_radps": [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate],
        })  # fmt: skip

    def mavlink_rx(self, t_us: int, link: str, msg: Any) -> None:
        self._log(f"/plant/mavlink_rx/{msg.get_type()}", t_us, mavlink_dict(msg) | {"link": link})

    def event(self, t_us: int, kind: str, message: str) -> None:
        self._log("/plant/events", t_us, {"t_s": t_us * 1e-6, "kind": kind, "message": message})


def mavlink_dict(msg: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in msg.get_fieldnames():
        value = getattr(msg, name)
        if isinstance(value, bytes):
            value = value.decode("ascii", "replace").rstrip("\x00")
        elif isinstance(value, float) and not math.isfinite(value):
            value = None
        out[name] = value
    return out
