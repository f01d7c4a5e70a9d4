"""What a real vehicle gives its estimator, never the truth: noisy, biased, sampled, late, sometimes lost.

Sensors (names used by ``SensorSuite.latest``):

* ``mocap``: position, NED m (motion-capture-like: 100 Hz, ~1.5 mm, 10 ms late).
* ``flow``: velocity measured in body FRD (noise and bias live there, as for an optical-flow sensor) and
  reported in NED with the vehicle's attitude at the sample: values ``vel_ned_mps`` and ``vel_frd_mps``.
* ``imu``: ``gyro_frd_radps`` and ``accel_frd_mps2`` (specific force) with white noise and constant bias.
* ``attitude``: the autopilot's attitude estimate ``q_frd_ned`` [w, x, y, z], the truth rotated by a small
  body-frame error (bias + noise, rad per axis), and the body rates ``omega_frd_radps`` it reports with it.
* ``baro`` (off by default): ``alt_m`` height up from the NED origin.

Sampling: sensor k samples at t0 + k / rate_hz (t0 = first update), whatever the caller's update period; a
sample due between two updates uses the truth interpolated between them (linear, quaternion nlerp), so a
250 Hz IMU fed by 10 ms physics blocks still has 250 Hz stamps. A sample becomes available at
t_sample + latency_s. Each sensor draws from its own numpy Generator seeded by (seed, sensor index), and draws
the same numbers whether or not a sample is dropped, so a run is reproducible and changing one sensor's
dropout leaves every other draw alone.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

Vec3 = tuple[float, float, float]
SENSOR_NAMES = ("mocap", "flow", "imu", "attitude", "baro")  # the index of a name seeds its generator
_BUFFER_S = 1.0  # samples kept (beyond the latency) for ``since``
_DRAW_BLOCK = 512


def _vec3(value: Any, *, non_negative: bool) -> Vec3:
    """A scalar (same on every axis) or three values, finite (and >= 0 for a standard deviation)."""
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.shape != (3,):
        raise ValueError(f"need one value or three (x, y, z), got {value!r}")
    if not np.isfinite(arr).all():
        raise ValueError(f"must be finite, got {value!r}")
    if non_negative and (arr < 0.0).any():
        raise ValueError(f"a standard deviation cannot be negative, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Timing(_Strict):
    enabled: bool = True
    rate_hz: float = Field(default=100.0, gt=0.0, le=2000.0)
    latency_s: float = Field(default=0.0, ge=0.0, le=1.0)
    dropout_prob: float = Field(default=0.0, ge=0.0, le=1.0, description="probability each sample is lost")


class NoiseSpec(_Timing):
    """One 3-axis channel: white noise (std per axis) plus a constant bias, in the sensor's own frame."""

    noise_std: Vec3 = (0.0, 0.0, 0.0)
    bias: Vec3 = (0.0, 0.0, 0.0)

    @field_validator("noise_std", mode="before")
    @classmethod
    def _std(cls, v: Any) -> Vec3:
        return _vec3(v, non_negative=True)

    @field_validator("bias", mode="before")
    @classmethod
    def _bias(cls, v: Any) -> Vec3:
        return _vec3(v, non_negative=False)


class MocapSpec(NoiseSpec):
    """Position, NED m."""

    noise_std: Vec3 = (0.0015, 0.0015, 0.0015)
    rate_hz: float = Field(default=100.0, gt=0.0, le=2000.0)
    latency_s: float = Field(default=0.010, ge=0.0, le=1.0)


class FlowSpec(NoiseSpec):
    """Velocity, m/s; noise and bias in body FRD."""

    noise_std: Vec3 = (0.04, 0.04, 0.04)
    rate_hz: float = Field(default=50.0, gt=0.0, le=2000.0)
    latency_s: float = Field(default=0.020, ge=0.0, le=1.0)


class AttitudeSpec(NoiseSpec):
    """Attitude estimate: noise and bias are a small body-frame rotation, rad per axis (roll, pitch, yaw)."""

    noise_std: Vec3 = (0.006, 0.006, 0.008)  # ~0.35, 0.35, 0.45 deg
    rate_hz: float = Field(default=250.0, gt=0.0, le=2000.0)
    latency_s: float = Field(default=0.004, ge=0.0, le=1.0)
    rate_noise_std: Vec3 = (0.002, 0.002, 0.002)  # rad/s on the reported body rates

    @field_validator("rate_noise_std", mode="before")
    @classmethod
    def _rate_std(cls, v: Any) -> Vec3:
        return _vec3(v, non_negative=True)


class ImuSpec(_Timing):
    """Gyro (rad/s) and accelerometer (m/s², specific force) in body FRD, sampled together."""

    rate_hz: float = Field(default=250.0, gt=0.0, le=2000.0)
    latency_s: float = Field(default=0.002, ge=0.0, le=1.0)
    gyro_noise_std: Vec3 = (0.003, 0.003, 0.003)
    gyro_bias: Vec3 = (0.0, 0.0, 0.0)
    accel_noise_std: Vec3 = (0.03, 0.03, 0.03)
    accel_bias: Vec3 = (0.0, 0.0, 0.0)

    @field_validator("gyro_noise_std", "accel_noise_std", mode="before")
    @classmethod
    def _std(cls, v: Any) -> Vec3:
        return _vec3(v, non_negative=True)

    @field_validator("gyro_bias", "accel_bias", mode="before")
    @classmethod
    def _bias(cls, v: Any) -> Vec3:
        return _vec3(v, non_negative=False)


class BaroSpec(_Timing):
    """Barometric height, m up from the NED origin."""

    enabled: bool = False
    rate_hz: float = Field(default=50.0, gt=0.0, le=2000.0)
    latency_s: float = Field(default=0.010, ge=0.0, le=1.0)
    noise_std_m: float = Field(default=0.1, ge=0.0, allow_inf_nan=False)
    bias_m: float = Field(default=0.0, allow_inf_nan=False)


class SensorsConfig(_Strict):
    mocap: MocapSpec = Field(default_factory=MocapSpec)
    flow: FlowSpec = Field(default_factory=FlowSpec)
    imu: ImuSpec = Field(default_factory=ImuSpec)
    attitude: AttitudeSpec = Field(default_factory=AttitudeSpec)
    baro: BaroSpec = Field(default_factory=BaroSpec)
    noise_scale: float = Field(default=1.0, ge=0.0, le=100.0, description="multiplies every noise std")


@dataclass(frozen=True)
class Sample:
    t_sample_s: float
    t_available_s: float
    values: dict[str, np.ndarray]
    seq: int  # index of the sample slot (dropped samples leave gaps)


@dataclass(frozen=True)
class _Truth:
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    q_frd_ned: np.ndarray
    omega_frd_radps: np.ndarray
    specific_force_frd_mps2: np.ndarray

    @staticmethod
    def of(truth: Any, specific_force_frd_mps2: np.ndarray) -> _Truth:
        fields = {
            "pos_ned_m": (truth.pos_ned_m, 3),
            "vel_ned_mps": (truth.vel_ned_mps, 3),
            "q_frd_ned": (truth.q_frd_ned, 4),
            "omega_frd_radps": (truth.omega_frd_radps, 3),
            "specific_force_frd_mps2": (specific_force_frd_mps2, 3),
        }
        out = {}
        for name, (raw, n) in fields.items():
            v = np.array(raw, dtype=float).reshape(-1)
            if v.shape != (n,) or not np.isfinite(v).all():
                raise ValueError(f"sensors: truth {name} needs {n} finite values, got {v.tolist()}")
            out[name] = v
        norm = np.linalg.norm(out["q_frd_ned"])
        if norm < 0.5:
            raise ValueError(f"sensors: truth q_frd_ned is not a rotation, got {out['q_frd_ned'].tolist()}")
        out["q_frd_ned"] /= norm
        return _Truth(**out)


class _At:
    """The truth at fraction ``a`` between two updates, each field interpolated only if a sensor asks."""

    __slots__ = ("_a", "_now", "_prev")

    def __init__(self, prev: _Truth, now: _Truth, a: float) -> None:
        self._prev, self._now, self._a = prev, now, a

    def _mix(self, name: str) -> np.ndarray:
        b = getattr(self._now, name)
        if self._a >= 1.0:
            return b
        return b + (1.0 - self._a) * (getattr(self._prev, name) - b)

    def pos_ned_m(self) -> np.ndarray:
        return self._mix("pos_ned_m")

    def vel_ned_mps(self) -> np.ndarray:
        return self._mix("vel_ned_mps")

    def omega_frd_radps(self) -> np.ndarray:
        return self._mix("omega_frd_radps")

    def specific_force_frd_mps2(self) -> np.ndarray:
        return self._mix("specific_force_frd_mps2")

    def q_frd_ned(self) -> np.ndarray:
        """nlerp: over one physics block the rotation is small, so this is slerp to far below the noise."""
        q1 = self._now.q_frd_ned
        if self._a >= 1.0:
            return q1
        q0 = self._prev.q_frd_ned
        if float(q0 @ q1) < 0.0:
            q0 = -q0
        q = q1 + (1.0 - self._a) * (q0 - q1)
        return q / math.sqrt(float(q @ q))


# Hand-written quaternion pieces for the per-sample hot path: a scipy Rotation round trip costs ~0.1-0.2 ms
# in scipy 1.17 and the suite takes ~6 samples per 10 ms physics block. Tests pin them to scipy.
def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of [w, x, y, z] quaternions (p then q applied in p's frame: body-frame q)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def _quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    angle = math.sqrt(float(rotvec @ rotvec))
    if angle < 1e-12:
        return np.array([1.0, 0.5 * rotvec[0], 0.5 * rotvec[1], 0.5 * rotvec[2]])
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * rotvec[0], s * rotvec[1], s * rotvec[2]])


def _rot_matrix(q: np.ndarray) -> np.ndarray:
    """Body -> world rotation matrix of a unit [w, x, y, z] quaternion."""
    w, x, y, z = q
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


Measure = Callable[["_Sensor", _At], dict[str, np.ndarray]]


@dataclass
class _Sensor:
    name: str
    rate_hz: float
    latency_s: float
    dropout_prob: float
    rng: np.random.Generator
    measure: Measure
    noise_std: dict[str, np.ndarray]  # per channel, already multiplied by noise_scale
    bias: dict[str, np.ndarray]  # per channel
    buffer: deque[Sample] = field(default_factory=deque)
    t0_s: float | None = None
    k: int = 0
    taken: int = 0
    dropped: int = 0
    # Random numbers are drawn in blocks (one Generator call per _DRAW_BLOCK samples, not per sample).
    _normals: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    _uniforms: np.ndarray = field(default_factory=lambda: np.empty(0))
    _ni: int = 0
    _ui: int = 0

    def noise(self, channel: str) -> np.ndarray:
        if self._ni >= len(self._normals):
            self._normals, self._ni = self.rng.standard_normal((_DRAW_BLOCK, 3)), 0
        self._ni += 1
        return self._normals[self._ni - 1] * self.noise_std[channel]

    def uniform(self) -> float:
        if self._ui >= len(self._uniforms):
            self._uniforms, self._ui = self.rng.random(_DRAW_BLOCK), 0
        self._ui += 1
        return float(self._uniforms[self._ui - 1])

    def next_due_s(self) -> float:
        assert self.t0_s is not None
        return self.t0_s + self.k / self.rate_hz


def _measure_mocap(s: _Sensor, x: _At) -> dict[str, np.ndarray]:
    return {"pos_ned_m": x.pos_ned_m() + s.bias["main"] + s.noise("main")}


def _measure_flow(s: _Sensor, x: _At) -> dict[str, np.ndarray]:
    r_frd_to_ned = _rot_matrix(x.q_frd_ned())
    vel_frd = r_frd_to_ned.T @ x.vel_ned_mps() + s.bias["main"] + s.noise("main")
    return {"vel_frd_mps": vel_frd, "vel_ned_mps": r_frd_to_ned @ vel_frd}


def _measure_imu(s: _Sensor, x: _At) -> dict[str, np.ndarray]:
    gyro = x.omega_frd_radps() + s.bias["gyro"] + s.noise("gyro")
    accel = x.specific_force_frd_mps2() + s.bias["accel"] + s.noise("accel")
    return {"gyro_frd_radps": gyro, "accel_frd_mps2": accel}


def _measure_attitude(s: _Sensor, x: _At) -> dict[str, np.ndarray]:
    q_err = _quat_from_rotvec(s.bias["main"] + s.noise("main"))  # small rotation in the body frame
    q = _quat_mul(x.q_frd_ned(), q_err)
    q /= math.sqrt(float(q @ q))
    if q[0] < 0.0:
        q = -q
    return {"q_frd_ned": q, "omega_frd_radps": x.omega_frd_radps() + s.noise("rate")}


def _measure_baro(s: _Sensor, x: _At) -> dict[str, np.ndarray]:
    alt = -x.pos_ned_m()[2] + s.bias["main"][0] + s.noise("main")[0]
    return {"alt_m": np.array([alt])}


class SensorSuite:
    def __init__(self, cfg: SensorsConfig, seed: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"sensors: seed must be a non-negative integer, got {seed!r}")
        self.cfg = cfg
        self.seed = int(seed)
        k = cfg.noise_scale
        specs: dict[str, tuple[_Timing, Measure, dict[str, Any], dict[str, Any]]] = {
            "mocap": (cfg.mocap, _measure_mocap, {"main": cfg.mocap.noise_std}, {"main": cfg.mocap.bias}),
            "flow": (cfg.flow, _measure_flow, {"main": cfg.flow.noise_std}, {"main": cfg.flow.bias}),
            "imu": (
                cfg.imu,
                _measure_imu,
                {"gyro": cfg.imu.gyro_noise_std, "accel": cfg.imu.accel_noise_std},
                {"gyro": cfg.imu.gyro_bias, "accel": cfg.imu.accel_bias},
            ),
            "attitude": (
                cfg.attitude,
                _measure_attitude,
                {"main": cfg.attitude.noise_std, "rate": cfg.attitude.rate_noise_std},
                {"main": cfg.attitude.bias},
            ),
            "baro": (cfg.baro, _measure_baro, {"main": cfg.baro.noise_std_m}, {"main": cfg.baro.bias_m}),
        }
        self._sensors: dict[str, _Sensor] = {}
        for index, name in enumerate(SENSOR_NAMES):
            spec, measure, stds, biases = specs[name]
            if not spec.enabled:
                continue
            self._sensors[name] = _Sensor(
                name=name,
                rate_hz=spec.rate_hz,
                latency_s=spec.latency_s,
                dropout_prob=spec.dropout_prob,
                rng=np.random.default_rng([self.seed, index]),
                measure=measure,
                noise_std={c: k * np.array(_vec3(v, non_negative=True)) for c, v in stds.items()},
                bias={c: np.array(_vec3(v, non_negative=False)) for c, v in biases.items()},
            )
        self._t_last_s: float | None = None
        self._truth_last: _Truth | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The enabled sensors."""
        return tuple(self._sensors)

    def update(self, t_s: float, truth: Any, specific_force_frd_mps2: np.ndarray) -> None:
        """Take every sample due up to ``t_s`` from the truth (a VehicleState) and the specific force."""
        t_s = float(t_s)
        if not math.isfinite(t_s):
            raise ValueError(f"sensors: t_s must be finite, got {t_s!r}")
        if self._t_last_s is not None and t_s < self._t_last_s - 1e-12:
            raise ValueError(f"sensors: t_s went backwards: {t_s} s after {self._t_last_s} s")
        now = _Truth.of(truth, specific_force_frd_mps2)
        prev_t, prev = self._t_last_s, self._truth_last
        for s in self._sensors.values():
            if s.t0_s is None:
                s.t0_s = t_s
            while s.next_due_s() <= t_s + 1e-9:
                t_k = s.next_due_s()
                if prev is None or prev_t is None or t_s - prev_t <= 1e-12 or t_k >= t_s:
                    x = _At(now, now, 1.0)
                else:
                    x = _At(prev, now, min(max((t_k - prev_t) / (t_s - prev_t), 0.0), 1.0))
                self._take(s, t_k, x)
        self._t_last_s, self._truth_last = t_s, now

    def _take(self, s: _Sensor, t_k: float, x: _At) -> None:
        lost = s.uniform() < s.dropout_prob  # drawn first, and the noise is drawn either way
        values = s.measure(s, x)
        seq = s.k
        s.k += 1
        if lost:
            s.dropped += 1
            return
        s.taken += 1
        s.buffer.append(Sample(t_k, t_k + s.latency_s, values, seq))
        while s.buffer and s.buffer[0].t_available_s < t_k - _BUFFER_S:
            s.buffer.popleft()

    def _sensor(self, name: str) -> _Sensor | None:
        if name not in SENSOR_NAMES:
            raise ValueError(f"unknown sensor {name!r} (sensors: {', '.join(SENSOR_NAMES)})")
        return self._sensors.get(name)

    def latest(self, name: str, t_now_s: float) -> Sample | None:
        """Newest sample of ``name`` whose latency has elapsed by ``t_now_s`` (None: none yet or disabled)."""
        s = self._sensor(name)
        if s is None:
            return None
        for sample in reversed(s.buffer):
            if sample.t_available_s <= t_now_s + 1e-9:
                return sample
        return None

    def since(self, name: str, t_after_s: float, t_now_s: float) -> list[Sample]:
        """Samples that became available in (t_after_s, t_now_s], oldest first: polling with the previous
        poll time gives every sample once (the last ~1 s is kept)."""
        s = self._sensor(name)
        if s is None:
            return []
        lo, hi = t_after_s + 1e-9, t_now_s + 1e-9
        return [x for x in s.buffer if lo < x.t_available_s <= hi]

    def counts(self, name: str) -> tuple[int, int]:
        """(samples delivered, samples dropped) so far."""
        s = self._sensor(name)
        return (0, 0) if s is None else (s.taken, s.dropped)

    # ---- fault injection hooks -----------------------------------------------------------------------
    def set_dropout(self, name: str, prob: float) -> None:
        prob = float(prob)
        if not (math.isfinite(prob) and 0.0 <= prob <= 1.0):
            raise ValueError(f"sensors: dropout probability for {name} must be in [0, 1], got {prob!r}")
        s = self._sensor(name)
        if s is None:
            raise ValueError(f"sensors: {name} is disabled")
        s.dropout_prob = prob

    def set_bias(self, name: str, bias: Any, channel: str | None = None) -> None:
        """Replace a constant bias (``channel``: 'gyro'/'accel' for imu; default the sensor's main one)."""
        s = self._sensor(name)
        if s is None:
            raise ValueError(f"sensors: {name} is disabled")
        channel = channel or ("main" if "main" in s.bias else None)
        if channel not in s.bias:
            raise ValueError(f"sensors: {name} has bias channels {sorted(s.bias)}, not {channel!r}")
        try:
            s.bias[channel] = np.array(_vec3(bias, non_negative=False))
        except ValueError as exc:
            raise ValueError(f"sensors: bias of {name}: {exc}") from None
