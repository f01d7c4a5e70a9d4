"""What the companion writes to its run log: one method per kind of record, so the layout lives in one place.

Time stamps are the autopilot's clock (sim time in lockstep) in ns, so the plant's and the companion's parts
merge onto one time line. Foxglove's own types carry what its 3D panel draws (EKF pose, reference pose and
path, predicted path); JSON with titled schemas carries the numbers (docs/logs.md lists every topic).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from companion.control.types import ControlOutput
from companion.model.state_layout import EKF_STATE
from flightcore import foxglove as fx
from flightcore.frames import wxyz_from_euler_zyx, wxyz_from_yaw
from flightcore.runlog import MavlinkJsonCodec, RunLog, object_schema, software_versions

REFERENCE = "/companion/reference"
CONTROL = "/companion/control"
ESTIMATE = "/companion/estimate"
COVARIANCE = "/companion/covariance"
TRACKING_ERROR = "/companion/tracking_error"
RECIPE = "/companion/recipe"
CLOCK = "/companion/clock"
EVENTS = "/companion/events"
TF = "/companion/tf"
ESTIMATE_POSE = "/companion/estimate_pose"
REFERENCE_POSE = "/companion/reference_pose"
REFERENCE_PATH = "/companion/reference_path"
PREDICTION = "/companion/prediction"
EXCITATION = "/companion/excitation"
CONTOURING = "/companion/contouring"
MAVLINK = "mavlink/"  # + message name: every message the companion decoded from the autopilot

REFERENCE_PATH_PERIOD_S = 1.0  # republished so that a viewer that seeks anywhere finds it within a second
COVARIANCE_PERIOD_S = 1.0  # the full matrix is 144 numbers: once a second; its diagonal goes with every estimate
REFERENCE_PATH_MAX_POINTS = 2000
PATH_RGBA = (0.2, 0.6, 1.0, 0.8)
PREDICTION_RGBA = (1.0, 0.45, 0.0, 1.0)
PROGRESS_POINT_RGBA = (0.1, 0.9, 0.2, 1.0)
PROGRESS_POINT_DIAMETER_M = 0.06
PROGRESS_POINT_LIFETIME_S = 0.5  # gone from the scene this long after the contouring controller stopped

_SCHEMAS = {
    REFERENCE: object_schema("mpcflight.companion.Reference", {
        "t_s": "number", "pos_enu_m": ("number", 3), "vel_enu_mps": ("number", 3), "acc_enu_mps2": ("number", 3),
        "yaw_rad": "number", "phase": "string", "mission_t_s": "number",
    }, "The mission reference at this control instant (world ENU); phase: takeoff, start_hold, track, ..."),
    CONTROL: object_schema("mpcflight.companion.Control", {
        "t_s": "number", "controller": "string", "status": "string", "solve_time_s": "number",
        "iterations": "integer", "qp_solver": "string", "fallback_level": "integer", "fallback_reason": "string",
        "deadline_miss": "boolean", "late_s": "number", "thrust_n": "number", "thrust_norm": "number",
        "att_cmd_rad": ("number", 3),
    }, "One control tick: solver statistics and the setpoint sent (ENU Euler roll/pitch/yaw, thrust).",
        units={"solve_time_s": "wall time around the solver, s", "late_s": "tick start after its instant, s"}),
    ESTIMATE: object_schema("mpcflight.companion.Estimate", {
        "t_s": "number", "pos_enu_m": ("number", 3), "vel_enu_mps": ("number", 3), "att_rad": ("number", 3),
        "dist_enu_n": ("number", 3), "cov_diag": ("number", EKF_STATE.size), "counters": {"type": "object"},
    }, "EKF state [p, v, roll/pitch/yaw, disturbance force] (ENU) and the diagonal of its covariance."),
    COVARIANCE: object_schema("mpcflight.companion.Covariance", {
        "t_s": "number", "state": ("string", EKF_STATE.size), "P": ("number", EKF_STATE.size**2),
    }, "The EKF's full covariance, row-major over the states named in 'state'."),
    TRACKING_ERROR: object_schema("mpcflight.companion.TrackingError", {
        "t_s": "number", "error_enu_m": ("number", 3), "error_norm_m": "number",
    }, "EKF estimate minus reference: the error as the companion sees it (truth is the plant's)."),
    EXCITATION: object_schema("mpcflight.companion.Excitation", {
        "t_s": "number", "name": "string", "att_rad": ("number", 3), "thrust_frac": "number",
    }, "The identification mission's pulse added to this tick's setpoint (ENU Euler offsets; thrust as a "
       "fraction of the hover thrust); logged only while a pulse is on."),
    CONTOURING: object_schema("mpcflight.companion.Contouring", {
        "t_s": "number", "progress_m": "number", "progress_rate_mps": "number", "contour_m": "number",
        "lag_m": "number", "lap": "integer", "point_enu_m": ("number", 3), "end_m": "number", "length_m": "number",
        "done": "boolean",
    }, "A contouring controller (MPCC) after its solve: progress s along the path (unwrapped over laps), its "
       "planned rate, the contour and lag errors of the estimate against p(s), laps completed, p(s) (ENU), where "
       "the path ends, one lap's length, and whether the end is reached.",
        units={"progress_m": "m along the path", "progress_rate_mps": "m/s along the path",
               "lag_m": "m, + ahead of p(s)"}),
    CLOCK: object_schema("mpcflight.companion.Clock", {
        "t_s": "number", "synced": "boolean", "rate": "number", "rate_measured": "boolean", "offset_s": "number",
        "rtt_min_s": "number", "uplink_delay_s": "number", "samples": "integer", "answers": "integer",
        "rejected": "integer", "reanchors": "integer",
    }, "The companion's model of the autopilot's clock (real time): autopilot = offset + rate x companion.",
        units={"rate": "autopilot s per companion s", "offset_s": "autopilot - companion clock now, s",
               "uplink_delay_s": "a setpoint's travel, autopilot s"}),
    RECIPE: {"title": "mpcflight.companion.RecipeDecision", "type": "object",
             "description": "A recipe decision: feasibility (AF, PFM) per controller and the choice made",
             "properties": {"t_s": {"type": "number"}, "chosen": {"type": "string"}, "reason": {"type": "string"},
                            "af_lmpc": {"type": "number"}, "pfm_lmpc": {"type": "number"},
                            "af_nmpc": {"type": "number"}, "pfm_nmpc": {"type": "number"}},
             "required": ["t_s"]},
}


class CompanionLog:
    def __init__(self, path: Path, metadata: dict[str, dict[str, str]]) -> None:
        software = software_versions()
        metadata = {name: dict(values) for name, values in metadata.items()}
        metadata.setdefault("run", {})["version"] = software["mpcflight"]
        self.runlog = RunLog(path, profile="mpcflight-companion", metadata={**metadata, "companion_software": software})
        for topic, schema in _SCHEMAS.items():
            self.runlog.register(topic, schema)
        self.runlog.register(TF, fx.FoxgloveCodec(fx.fm.FrameTransforms))
        for topic in (ESTIMATE_POSE, REFERENCE_POSE):
            self.runlog.register(topic, fx.FoxgloveCodec(fx.fm.PoseInFrame))
        for topic in (REFERENCE_PATH, PREDICTION):
            self.runlog.register(topic, fx.FoxgloveCodec(fx.fm.SceneUpdate))
        self.runlog.register(EVENTS, fx.FoxgloveCodec(fx.fm.Log))
        self._mavlink_topics: set[str] = set()
        self._path_enu_m: np.ndarray | None = None
        self._t_path_s = -np.inf
        self._t_cov_s = -np.inf
        self._ref_pos_enu_m: np.ndarray | None = None
        self._model_logged = False

    def close(self) -> None:
        self.runlog.close()

    @staticmethod
    def _ns(t_s: float) -> int:
        return max(0, round(t_s * 1e9))

    def _log(self, topic: str, t_s: float, payload: Any) -> None:
        self.runlog.log(topic, self._ns(t_s), payload)

    def attach(self, name: str, data: bytes, media_type: str) -> None:
        self.runlog.attach(name, data, media_type)

    def mavlink(self, t_s: float, msg: Any) -> None:
        topic = MAVLINK + msg.get_type()
        if topic not in self._mavlink_topics:
            self.runlog.register(topic, MavlinkJsonCodec(topic, msg))
            self._mavlink_topics.add(topic)
        self._log(topic, t_s, msg)

    def event(self, t_s: float, kind: str, message: str, level: int = logging.INFO) -> None:
        self._log(EVENTS, t_s, fx.log_line(self._ns(t_s), f"companion.{kind}", message, level))

    def clock(self, t_s: float, status: Any) -> None:
        """The clock model (``estimation.clock.ClockStatus``); NaN (no round trip yet) is written as null."""
        fields = {name: getattr(status, name) for name in status.__slots__}
        self._log(CLOCK, t_s, {"t_s": t_s, **{k: (None if isinstance(v, float) and v != v else v)
                                              for k, v in fields.items()}})

    def recipe(self, t_s: float, decision: Mapping[str, Any]) -> None:
        """A recipe decision (before or during the flight): af_/pfm_<controller>, chosen, reason, anything else."""
        self._log(RECIPE, t_s, {"t_s": t_s, **decision})

    def reference_path(self, t_s: float, reference: Any) -> None:
        """The whole mission path (a MissionReference), drawn now and republished about once a second."""
        n = int(min(REFERENCE_PATH_MAX_POINTS, max(2, 20.0 * reference.duration_s)))
        self._path_enu_m = np.asarray(reference.sample(np.linspace(0.0, reference.duration_s, n)).pos_enu_m)
        self._publish_path(t_s)

    def _publish_path(self, t_s: float) -> None:
        assert self._path_enu_m is not None
        self._t_path_s = t_s
        self._log(REFERENCE_PATH, t_s, fx.line_strip(self._ns(t_s), "reference_path", self._path_enu_m, PATH_RGBA))

    def reference(self, t_s: float, mission_t_s: float, ref: Any) -> None:
        pos, yaw = ref.pos_enu_m[0], float(ref.yaw_rad[0])
        self._ref_pos_enu_m = np.asarray(pos, dtype=float)
        self._log(REFERENCE, t_s, {
            "t_s": t_s, "pos_enu_m": pos, "vel_enu_mps": ref.vel_enu_mps[0],
            "acc_enu_mps2": ref.acc_enu_mps2[0], "yaw_rad": yaw, "phase": str(ref.phase[0]),
            "mission_t_s": mission_t_s,
        })
        self._log(REFERENCE_POSE, t_s, fx.pose_in_frame(self._ns(t_s), pos, wxyz_from_yaw(yaw)))
        if self._path_enu_m is not None and t_s - self._t_path_s >= REFERENCE_PATH_PERIOD_S:
            self._publish_path(t_s)

    def control(self, t_s: float, out: ControlOutput, deadline_miss: bool, late_s: float,
                progress_point_enu_m: np.ndarray | None = None) -> None:
        """One tick's controller record and its prediction; ``progress_point_enu_m`` (a contouring controller's
        p(s)) is drawn with the prediction as a small sphere."""
        self._log(CONTROL, t_s, {
            "t_s": t_s, "controller": out.controller, "status": out.status, "solve_time_s": out.solve_time_s,
            "iterations": out.solver_iterations, "qp_solver": out.info.get("qp_solver", ""),
            "fallback_level": out.fallback_level,
            "fallback_reason": out.fallback_reason, "deadline_miss": deadline_miss, "late_s": late_s,
            "thrust_n": out.thrust_n, "thrust_norm": out.thrust_norm, "att_cmd_rad": out.att_cmd_rad,
        })
        point = () if progress_point_enu_m is None else (fx.sphere_entity(
            self._ns(t_s), "progress_point", progress_point_enu_m, PROGRESS_POINT_DIAMETER_M, PROGRESS_POINT_RGBA,
            lifetime_s=PROGRESS_POINT_LIFETIME_S),)
        if out.predicted_pos_enu_m is not None:
            self._log(PREDICTION, t_s, fx.line_strip(self._ns(t_s), "prediction", out.predicted_pos_enu_m,
                                                     PREDICTION_RGBA, thickness_px=3.0, also=point))
        elif point:
            self._log(PREDICTION, t_s, fx.fm.SceneUpdate(entities=list(point)))

    def contouring(self, t_s: float, state: Any) -> None:
        """A contouring controller's progress along its path (``control.contouring.ContouringState``)."""
        self._log(CONTOURING, t_s, {
            "t_s": t_s, "progress_m": float(state.progress_m), "progress_rate_mps": float(state.progress_rate_mps),
            "contour_m": float(state.contour_m), "lag_m": float(state.lag_m), "lap": int(state.lap),
            "point_enu_m": np.asarray(state.point_enu_m, dtype=float), "end_m": float(state.end_m),
            "length_m": float(state.length_m), "done": bool(state.done),
        })

    def excitation(self, t_s: float, exc: Any) -> None:
        self._log(EXCITATION, t_s, {"t_s": t_s, "name": exc.name, "att_rad": exc.att_rad,
                                    "thrust_frac": exc.thrust_frac})

    def estimate(self, t_s: float, ekf: Any) -> None:
        if not self._model_logged:
            self._log_model(ekf.model)
        pos, att = ekf.pos_enu_m, ekf.att_rad
        p_mat = ekf.P
        self._log(ESTIMATE, t_s, {
            "t_s": t_s, "pos_enu_m": pos, "vel_enu_mps": ekf.vel_enu_mps, "att_rad": att,
            "dist_enu_n": ekf.dist_enu_n, "cov_diag": np.diag(p_mat), "counters": vars(ekf.counters),
        })
        q = wxyz_from_euler_zyx(float(att[0]), float(att[1]), float(att[2]))
        self._log(TF, t_s, fx.frame_transforms(self._ns(t_s), pos, q, fx.ESTIMATE_FRAME))
        self._log(ESTIMATE_POSE, t_s, fx.pose_in_frame(self._ns(t_s), pos, q))
        if self._ref_pos_enu_m is not None:
            err = np.asarray(pos, dtype=float) - self._ref_pos_enu_m
            self._log(TRACKING_ERROR, t_s, {"t_s": t_s, "error_enu_m": err, "error_norm_m": float(np.linalg.norm(err))})
        if t_s - self._t_cov_s >= COVARIANCE_PERIOD_S:
            self._t_cov_s = t_s
            self._log(COVARIANCE, t_s, {"t_s": t_s, "state": list(EKF_STATE.names), "P": np.asarray(p_mat).ravel()})

    def _log_model(self, model: Any) -> None:
        """The identified model the EKF and MPC use, once: analysis needs its drag and mass."""
        self._model_logged = True
        self.runlog.add_metadata("vehicle_model", {
            "name": str(model.name), "mass_kg": repr(float(model.mass_kg)),
            "hover_thrust": repr(float(model.hover_thrust)),
            "drag_lin_n_per_mps": json.dumps([float(d) for d in model.drag_lin_n_per_mps]),
        })
        self.runlog.attach("vehicle_model.json", model.model_dump_json(indent=2).encode(), "application/json")
