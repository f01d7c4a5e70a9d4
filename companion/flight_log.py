"""What the companion writes to its run log: one method per kind of record, so the layout lives in one place.

Time stamps are the autopilot's clock (sim time in lockstep) in ns, so the plant's and the companion's parts
merge onto one time line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from companion.control.types import ControlOutput
from flightcore.runlog import RunLog


class CompanionLog:
    def __init__(self, path: Path, metadata: dict[str, dict[str, str]]) -> None:
        self.runlog = RunLog(path, profile="mpcflight-companion", metadata=metadata)

    def close(self) -> None:
        self.runlog.close()

    def _log(self, topic: str, t_s: float, payload: dict[str, Any]) -> None:
        self.runlog.log(topic, max(0, round(t_s * 1e9)), payload)

    def attach(self, name: str, data: bytes, media_type: str) -> None:
        self.runlog.attach(name, data, media_type)

    def mavlink(self, t_s: float, msg: Any) -> None:
        self._log(f"mavlink/{msg.get_type()}", t_s, msg.to_dict())

    def event(self, t_s: float, kind: str, message: str) -> None:
        self._log("/companion/events", t_s, {"t_s": t_s, "kind": kind, "message": message})

    def reference(self, t_s: float, mission_t_s: float, ref: Any) -> None:
        self._log("/companion/reference", t_s, {
            "t_s": t_s, "pos_enu_m": ref.pos_enu_m[0], "vel_enu_mps": ref.vel_enu_mps[0],
            "acc_enu_mps2": ref.acc_enu_mps2[0], "yaw_rad": float(ref.yaw_rad[0]), "phase": str(ref.phase[0]),
            "mission_t_s": mission_t_s,
        })  # fmt: skip

    def control(self, t_s: float, out: ControlOutput, deadline_miss: bool, late_s: float) -> None:
        self._log("/companion/control", t_s, {
            "t_s": t_s, "controller": out.controller, "status": out.status, "solve_time_s": out.solve_time_s,
            "iterations": out.solver_iterations, "fallback_level": out.fallback_level,
            "fallback_reason": out.fallback_reason, "deadline_miss": deadline_miss, "late_s": late_s,
            "thrust_n": out.thrust_n, "thrust_norm": out.thrust_norm, "att_cmd_rad": out.att_cmd_rad,
        })  # fmt: skip
        if out.predicted_pos_enu_m is not None:
            self._log("/companion/prediction", t_s, {"t_s": t_s, "pos_enu_m": out.predicted_pos_enu_m})

    def estimate(self, t_s: float, ekf: Any) -> None:
        self._log("/companion/estimate", t_s, {
            "t_s": t_s, "pos_enu_m": ekf.pos_enu_m, "vel_enu_mps": ekf.vel_enu_mps, "att_rad": ekf.att_rad,
            "dist_enu_n": ekf.dist_enu_n, "cov_diag": np.diag(ekf.P),
        })  # fmt: skip
