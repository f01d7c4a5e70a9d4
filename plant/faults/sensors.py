"""Sensor faults as a filter on the sensor suite's outputs (what ``PlantSim._refresh_snapshot`` reads).

* dropout: no new sample, ``latest`` keeps returning the last one from before the fault (flow: that sample
  with NaN velocity, "unknown", since its messages go on with mocap's position); the endpoint stops the
  messages built from that sensor and clears its SYS_STATUS health bits (``DROPOUT_MESSAGES``,
  ``HEALTH_BITS``).
* bias step: added to the sensor's configured bias through ``SensorSuite.set_bias`` (its own frame and unit,
  so it affects the samples taken during the fault, latency included), restored at the end.
* outliers: a share of the samples off by a fixed magnitude in a random direction, drawn per sample (the
  same sample read twice is the same outlier).
"""

from __future__ import annotations

import math
import random
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightcore.frames import wxyz_times_rotvec
from plant.sensors.sensors import Sample, SensorsConfig, SensorSuite

# What stops when a sensor drops out (the plant has no estimator: its messages carry the sensor's samples).
# flow: velocity rides in LOCAL_POSITION_NED with mocap's position, so it is NaN (unknown) there instead.
DROPOUT_MESSAGES: dict[str, frozenset[int]] = {
    "mocap": frozenset({mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                        mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_ALTITUDE}),
    "flow": frozenset(),
    "attitude": frozenset({mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}),
    "imu": frozenset({mavlink.MAVLINK_MSG_ID_HIGHRES_IMU}),
}
HEALTH_BITS: dict[str, int] = {
    "mocap": mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mavlink.MAV_SYS_STATUS_SENSOR_GPS,
    "flow": mavlink.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW,
    "attitude": mavlink.MAV_SYS_STATUS_AHRS,
    "imu": mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
}
# The value an outlier moves, per sensor and channel.
_OUTLIER_FIELD = {("mocap", "main"): "pos_ned_m", ("flow", "main"): "vel_ned_mps",
                  ("attitude", "main"): "q_frd_ned", ("imu", "gyro"): "gyro_frd_radps",
                  ("imu", "accel"): "accel_frd_mps2"}


def _unit3(rng: random.Random) -> list[float]:
    """A direction uniform on the sphere."""
    z = 2.0 * rng.random() - 1.0
    a = 2.0 * math.pi * rng.random()
    r = math.sqrt(max(0.0, 1.0 - z * z))
    return [r * math.cos(a), r * math.sin(a), z]


class FaultySensors:
    """A ``SensorSuite`` whose outputs the active sensor faults filter; everything else is the suite's."""

    def __init__(self, suite: SensorSuite, cfg: SensorsConfig, seed: int) -> None:
        self.suite = suite
        self.cfg = cfg
        self.seed = int(seed)
        self._bias_steps: dict[tuple[str, str], list[float]] = {}
        self._held: dict[str, Sample | None] = {}  # sensor in dropout -> its last sample before the fault
        self._outliers: dict[str, list[Any]] = {}  # sensor -> active outlier faults
        self._outlier_cache: dict[str, tuple[int, Sample]] = {}
        self.outliers_applied = 0

    def __getattr__(self, name: str) -> Any:  # update, since, counts, names ...: the suite's own
        return getattr(self.suite, name)

    # ---- fault edges (the injector calls these) ------------------------------------------------------------
    def start_dropout(self, sensor: str, t_s: float) -> None:
        self._require(sensor)
        if sensor not in self._held:
            sample = self.suite.latest(sensor, t_s)
            if sensor == "flow" and sample is not None:
                # Velocity unknown, not frozen: NaN in the float fields (LOCAL_POSITION_NED), the integer ones
                # get their documented "unknown" (plant/link/telemetry.py, docs/faults.md).
                sample = sample._replace(values={k: np.full(np.shape(v), np.nan) for k, v in sample.values.items()})
            self._held[sensor] = sample

    def end_dropout(self, sensor: str) -> None:
        self._held.pop(sensor, None)

    def dropped(self, sensor: str) -> bool:
        return sensor in self._held

    def add_bias(self, sensor: str, channel: str, step: tuple[float, float, float], sign: float = 1.0) -> None:
        """Move the sensor's bias by ``sign * step`` (its configured bias plus every active step)."""
        self._require(sensor)
        key = channel if sensor == "imu" else "main"
        total = self._bias_steps.setdefault((sensor, key), [0.0, 0.0, 0.0])
        for i in range(3):
            total[i] += sign * step[i]
        spec = getattr(self.cfg, sensor)
        base = getattr(spec, f"{key}_bias") if sensor == "imu" else spec.bias
        self.suite.set_bias(sensor, [base[i] + total[i] for i in range(3)], None if key == "main" else key)

    def set_outliers(self, sensor: str, faults: list[Any]) -> None:
        self._require(sensor)
        if faults:
            self._outliers[sensor] = list(faults)
        else:
            self._outliers.pop(sensor, None)
        self._outlier_cache.pop(sensor, None)

    def _require(self, sensor: str) -> None:
        if sensor not in self.suite.names:
            raise ValueError(f"sensor {sensor} is disabled in the conditions' sensors")

    # ---- the filtered output ------------------------------------------------------------------------------
    def latest(self, name: str, t_now_s: float) -> Sample | None:
        if name in self._held:
            return self._held[name]
        sample = self.suite.latest(name, t_now_s)
        if sample is None or name not in self._outliers:
            return sample
        cached = self._outlier_cache.get(name)
        if cached is not None and cached[0] == sample.seq:
            return cached[1]
        out = self._with_outliers(name, sample)
        self._outlier_cache[name] = (sample.seq, out)
        return out

    def latest_values(self, name: str, t_now_s: float) -> tuple[float, tuple[list[float], ...]] | None:
        """``SensorSuite.latest_values`` through the filter (never the suite's own: it would skip the faults)."""
        sample = self.latest(name, t_now_s)
        return None if sample is None else (sample.t_sample_s, sample.raw)

    def _with_outliers(self, name: str, sample: Sample) -> Sample:
        values = dict(sample.values)
        for f in self._outliers[name]:
            rng = random.Random(f"{self.seed}:{name}:{f.channel}:{sample.seq}")
            if rng.random() * 100.0 >= f.prob_pct:
                continue
            self.outliers_applied += 1
            field = _OUTLIER_FIELD[(name, f.channel)]
            offset = [f.magnitude * c for c in _unit3(rng)]
            if field == "q_frd_ned":  # an attitude outlier is a rotation of ``magnitude`` rad in the body frame
                values[field] = wxyz_times_rotvec(values[field], offset)
            else:
                values[field] = values[field] + np.array(offset)
        return sample._replace(values=values)

    # ---- what the endpoint needs ----------------------------------------------------------------------------
    def suppressed_messages(self) -> frozenset[int]:
        out: frozenset[int] = frozenset()
        for sensor in self._held:
            out |= DROPOUT_MESSAGES[sensor]
        return out

    def unhealthy_bits(self) -> int:
        bits = 0
        for sensor in self._held:
            bits |= HEALTH_BITS[sensor]
        return bits
