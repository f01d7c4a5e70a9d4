"""Foxglove's own message types for what its panels draw: transforms, poses, scene line strips, log lines.

The types and their encoders come from ``foxglove-sdk`` (``foxglove.messages``: Foxglove's published protobuf
schemas, encoded by the SDK); the file is still written by :class:`flightcore.runlog.RunLog`, so one writer per
process keeps the chunking, the periodic flush and the signal handling that make a killed process's log
readable. :class:`FoxgloveCodec` is the runlog ChannelCodec for these types.

Frames follow REP-103/105: ``world`` is ENU, ``base_link`` is the vehicle's body FLU. The plant publishes the
true pose as world -> base_link; the companion's EKF estimate is world -> base_link_estimate, so both show in
one 3D panel. Every timestamp inside a message equals the record's log time (the run's clock).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np

from foxglove import messages as fm

__all__ = [
    "BASE_FRAME",
    "ESTIMATE_FRAME",
    "WORLD_FRAME",
    "FoxgloveCodec",
    "frame_transforms",
    "line_strip",
    "log_level",
    "log_line",
    "pose_in_frame",
    "quantize_m",
    "sphere_entity",
    "timestamp",
]

WORLD_FRAME = "world"
BASE_FRAME = "base_link"
ESTIMATE_FRAME = "base_link_estimate"
# Scene points are drawn, not analysed: on a 1/8192 m grid (0.12 mm) the doubles end in zero bits and the
# chunk compressor shrinks a predicted path about threefold.
QUANTUM_M = 1.0 / 8192.0


class FoxgloveCodec:
    """A runlog ChannelCodec for one Foxglove message type (protobuf, schema = the SDK's FileDescriptorSet)."""

    message_encoding = "protobuf"

    def __init__(self, message_type: Any) -> None:
        schema = message_type.get_schema()
        self.message_type = message_type
        self.schema_name: str = schema.name
        self.schema_encoding: str = schema.encoding
        self.schema_data: bytes = bytes(schema.data)

    def encode(self, msg: Any) -> bytes:
        if not isinstance(msg, self.message_type):
            expected, got = self.message_type.__name__, type(msg).__name__
            raise TypeError(f"{self.schema_name} channel: expected a {expected} message, got {got}")
        return msg.encode()


def timestamp(t_ns: int) -> fm.Timestamp:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return fm.Timestamp(sec=sec, nsec=nsec)


def _vec3(v: Sequence[float]) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _quat(q_wxyz: Sequence[float]) -> fm.Quaternion:
    w, x, y, z = (float(c) for c in q_wxyz)
    return fm.Quaternion(x=x, y=y, z=z, w=w)


def frame_transforms(
    t_ns: int, pos_enu_m: Sequence[float], q_flu_enu_wxyz: Sequence[float], child: str, parent: str = WORLD_FRAME
) -> fm.FrameTransforms:
    """parent -> child: the child's origin and orientation in the parent (ENU world, FLU body)."""
    x, y, z = _vec3(pos_enu_m)
    transform = fm.FrameTransform(
        timestamp=timestamp(t_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=fm.Vector3(x=x, y=y, z=z),
        rotation=_quat(q_flu_enu_wxyz),
    )
    return fm.FrameTransforms(transforms=[transform])


def pose_in_frame(
    t_ns: int, pos_enu_m: Sequence[float], q_flu_enu_wxyz: Sequence[float], frame: str = WORLD_FRAME
) -> fm.PoseInFrame:
    x, y, z = _vec3(pos_enu_m)
    pose = fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=_quat(q_flu_enu_wxyz))
    return fm.PoseInFrame(timestamp=timestamp(t_ns), frame_id=frame, pose=pose)


def quantize_m(points_m: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(points_m, dtype=float) * (1.0 / QUANTUM_M)) * QUANTUM_M


def line_strip(
    t_ns: int,
    entity_id: str,
    points_enu_m: np.ndarray,
    rgba: tuple[float, float, float, float],
    *,
    thickness_px: float = 2.0,
    frame: str = WORLD_FRAME,
    also: Sequence[fm.SceneEntity] = (),
) -> fm.SceneUpdate:
    """A SceneUpdate replacing entity ``entity_id`` with one line strip (kept until the next update); ``also``:
    other entities drawn with it in the same update (a controller's progress point beside its prediction)."""
    pts = quantize_m(np.asarray(points_enu_m, dtype=float).reshape(-1, 3))
    finite = pts[np.all(np.isfinite(pts), axis=1)]  # a NaN point would break the strip in the viewer
    r, g, b, a = (float(c) for c in rgba)
    line = fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineStrip,
        pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=fm.Quaternion(x=0, y=0, z=0, w=1)),
        thickness=float(thickness_px),
        scale_invariant=True,
        points=[fm.Point3(x=p[0], y=p[1], z=p[2]) for p in finite.tolist()],
        color=fm.Color(r=r, g=g, b=b, a=a),
    )
    entity = fm.SceneEntity(timestamp=timestamp(t_ns), frame_id=frame, id=entity_id, lines=[line],
                            lifetime=fm.Duration(sec=0, nsec=0), frame_locked=False)  # 0: until replaced
    return fm.SceneUpdate(entities=[entity, *also])


def sphere_entity(
    t_ns: int,
    entity_id: str,
    centre_enu_m: Sequence[float],
    diameter_m: float,
    rgba: tuple[float, float, float, float],
    *,
    lifetime_s: float = 0.0,
    frame: str = WORLD_FRAME,
) -> fm.SceneEntity:
    """A scene entity of one sphere (a point to see in the 3D panel); ``lifetime_s`` > 0: it disappears that long
    after its last update (0: until replaced)."""
    x, y, z = (float(c) for c in quantize_m(np.asarray(centre_enu_m, dtype=float).reshape(3)))
    r, g, b, a = (float(c) for c in rgba)
    sec, nsec = divmod(round(max(lifetime_s, 0.0) * 1e9), 1_000_000_000)
    ball = fm.SpherePrimitive(
        pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=0, y=0, z=0, w=1)),
        size=fm.Vector3(x=float(diameter_m), y=float(diameter_m), z=float(diameter_m)),
        color=fm.Color(r=r, g=g, b=b, a=a),
    )
    return fm.SceneEntity(timestamp=timestamp(t_ns), frame_id=frame, id=entity_id, spheres=[ball],
                          lifetime=fm.Duration(sec=int(sec), nsec=int(nsec)), frame_locked=False)


_LEVELS = {
    logging.DEBUG: fm.LogLevel.Debug,
    logging.INFO: fm.LogLevel.Info,
    logging.WARNING: fm.LogLevel.Warning,
    logging.ERROR: fm.LogLevel.Error,
    logging.CRITICAL: fm.LogLevel.Fatal,
}


def log_level(level: int) -> fm.LogLevel:
    """Python logging level -> Foxglove LogLevel (in between levels round down)."""
    best = fm.LogLevel.Unknown
    for threshold, value in sorted(_LEVELS.items()):
        if level >= threshold:
            best = value
    return best


def log_line(t_ns: int, name: str, message: str, level: int = logging.INFO) -> fm.Log:
    """One event as a Foxglove Log line; ``name`` is '<process>.<kind>' so the Log panel filters by kind."""
    return fm.Log(timestamp=timestamp(t_ns), level=log_level(level), message=str(message), name=str(name))
