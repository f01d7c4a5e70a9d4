"""What a real vehicle gives its estimator, never the truth: noisy, biased, sampled, late, sometimes lost.

Sensors (names used by ``SensorSuite.latest``):

* ``mocap``: position, NED m (motion-capture-like: 100 Hz, ~1.5 mm, 10 ms late).
* ``flow``: velocity measured in body FRD (noise and bias live there, as for an optical-flow sensor) and
  reported in NED with the vehicle's attitude at the sample: values ``vel_ned_mps`` and ``vel_frd_mps``.
* ``imu``: ``gyro_frd_radps`` and ``accel_frd_mps2`` (specific force) with white noise and constant bias.
* ``attitude``: the autopilot's attitude estimate ``q_frd_ned`` [w, x, y, z], the truth rotated by a small
  body-frame error (bias + noise, rad per axis), and the body rates ``omega_frd_radps`` it reports with it.
* ``baro`` (off by default): ``alt_m`` height up from the NED origin.

``local_position`` is not a sensor but the choice of what LOCAL_POSITION_NED carries: ``mocap`` (mocap's
position, flow's velocity) or ``estimator``, a fused output as PX4's EKF2 (``SensorSuite.local_position``,
``plant/sensors/estimator.py``).

Sampling: sensor k samples at t0 + k / rate_hz (t0 = first update), whatever the caller's update period; a
sample due between two updates uses the truth interpolated between them (linear, quaternion nlerp), so a
250 Hz IMU fed by 10 ms physics blocks still has 250 Hz stamps. A sample becomes available at
t_sample + latency_s. Each sensor draws from its own numpy Generators, seeded by (seed, sensor index): one for
its noise, one for its dropout decisions, each drawn in blocks (a seed gives the same numbers whatever the block
length), and it draws the same numbers whether or not a sample is dropped, so a run is reproducible and changing
one sensor's dropout leaves every other draw alone.

Samples are lazy, and taking one costs nothing per sample: everything about slot k follows from k (its instant,
its dropout draw k and noise numbers k * n onwards of its sensor's two sequences, the update that took it: the
first whose time reached it). An update keeps its truth (and the one before) and, per sensor, counts the slots
it took and draws their dropout decisions only while a dropout probability is set. A sample's values are computed
on first read, as Python floats (a 3-vector numpy operation costs about as much as the whole sample), and become
arrays only if asked for (``Sample.values``). Most samples are never read: the plant's telemetry reads the newest
one per 10 ms block (``latest_values``). The numbers are those of an eager computation, sample by sample.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
from pydantic import ConfigDict, Field, field_validator

from flightcore.frames import wxyz_nlerp_floats
from flightcore.strict import StrictModel
from plant.sensors.estimator import FusedPositionOutput

Vec3 = tuple[float, float, float]
SENSOR_NAMES = ("mocap", "flow", "imu", "attitude", "baro")  # the index of a name seeds its generator
_BUFFER_S = 1.0  # samples kept (beyond the latency) for ``since``
_LET_GO_EVERY = 50  # updates between two clean-ups of what no read can reach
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


class _Timing(StrictModel):
    model_config = ConfigDict(frozen=True)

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


class LocalPositionSpec(StrictModel):
    """Where LOCAL_POSITION_NED's position and velocity come from (and the global position messages' with them).

    ``mocap``: mocap's position and flow's velocity, each a sensor of its own (consistent to the mm). ``estimator``:
    a fused estimator's output as PX4's EKF2 gives it, smooth but not the integral of its velocity, with a z
    origin offset per seed (``plant/sensors/estimator.py``, the model and what its parameters give). The
    estimator's parameters are read only with ``source: estimator``.
    """

    model_config = ConfigDict(frozen=True)

    source: Literal["mocap", "estimator"] = "mocap"
    pos_drift_std_mps: Vec3 = (0.07, 0.07, 0.05)  # std of the position's own drift rate, m/s per NED axis
    pos_drift_tau_s: float = Field(default=0.3, gt=0.0, le=600.0, allow_inf_nan=False)
    pos_wander_tau_s: float = Field(default=3.0, gt=0.0, le=600.0, allow_inf_nan=False,
                                    description="time the estimator takes to pull its position back")
    vel_error_std_mps: Vec3 = (0.035, 0.035, 0.03)  # Gauss-Markov velocity error, m/s per NED axis
    vel_error_tau_s: float = Field(default=1.0, gt=0.0, le=600.0, allow_inf_nan=False)
    vel_lag_s: float = Field(default=0.02, ge=0.0, le=1.0, allow_inf_nan=False, description="velocity lag")
    z_offset_max_m: float = Field(default=0.39, ge=0.0, le=10.0, allow_inf_nan=False,
                                  description="z origin offset drawn per seed, uniform in +-this")
    z_offset_m: float | None = Field(default=None, ge=-10.0, le=10.0, allow_inf_nan=False,
                                     description="a fixed z origin offset instead of the drawn one")

    @field_validator("pos_drift_std_mps", "vel_error_std_mps", mode="before")
    @classmethod
    def _std(cls, v: Any) -> Vec3:
        return _vec3(v, non_negative=True)


class SensorsConfig(StrictModel):
    model_config = ConfigDict(frozen=True)

    mocap: MocapSpec = Field(default_factory=MocapSpec)
    flow: FlowSpec = Field(default_factory=FlowSpec)
    imu: ImuSpec = Field(default_factory=ImuSpec)
    attitude: AttitudeSpec = Field(default_factory=AttitudeSpec)
    baro: BaroSpec = Field(default_factory=BaroSpec)
    local_position: LocalPositionSpec = Field(default_factory=LocalPositionSpec)
    noise_scale: float = Field(default=1.0, ge=0.0, le=100.0, description="multiplies every noise std")


class Sample:
    """One measurement: when it was taken, when it is available, its values (name -> array) and its slot.

    Built like the NamedTuple it replaces, ``Sample(t_sample_s, t_available_s, values, seq)`` (with
    ``_replace`` and unpacking). The suite makes its samples lazy instead: ``keys`` and ``lazy`` (the measure
    function and everything it reads: the truth on both sides, the interpolation weight, the sample's own noise
    numbers and the bias at the time), so a sample is computed only when read (``raw``: one float list per key;
    ``values``: arrays), with the numbers it would have had if computed at once. Most samples are never read.
    """

    __slots__ = ("_keys", "_lazy", "_raw", "_values", "seq", "t_available_s", "t_sample_s")
    _fields = ("t_sample_s", "t_available_s", "values", "seq")

    def __init__(self, t_sample_s: float, t_available_s: float, values: Any, seq: int,
                 keys: tuple[str, ...] | None = None, lazy: tuple[Any, ...] | None = None) -> None:
        self.t_sample_s = t_sample_s
        self.t_available_s = t_available_s
        self.seq = seq  # index of the sample slot (dropped samples leave gaps)
        self._lazy = lazy
        self._keys = keys or ()
        if keys is not None and (lazy is not None or not isinstance(values, Mapping)):
            self._raw, self._values = values, None  # float lists per key (None while lazy)
        else:
            self._raw, self._values = None, values  # a mapping name -> array

    @property
    def raw(self) -> tuple[list[float], ...]:
        """The values as float lists, one per key in the sensor's order (computed on first access)."""
        lazy = self._lazy
        if lazy is not None:
            self._raw = lazy[0](*lazy[1:])
            self._lazy = None
        elif self._raw is None:
            values = self._values
            self._raw = tuple(np.asarray(values[k], dtype=float).reshape(-1).tolist()
                              for k in (self._keys or tuple(values)))
        return self._raw

    @property
    def values(self) -> dict[str, np.ndarray]:
        """The values as arrays, built on first access (the same arrays afterwards)."""
        v = self._values
        if v is None:
            v = self._values = {k: np.array(x) for k, x in zip(self._keys, self.raw, strict=True)}
        return v

    def _replace(self, **changes: Any) -> Sample:
        fields = {name: getattr(self, name) for name in self._fields}
        unknown = set(changes) - set(fields)
        if unknown:
            raise ValueError(f"Sample has no field(s) {sorted(unknown)}")
        fields.update(changes)
        return Sample(fields["t_sample_s"], fields["t_available_s"], fields["values"], fields["seq"],
                      self._keys or None)

    def __iter__(self) -> Iterator[Any]:
        return iter((self.t_sample_s, self.t_available_s, self.values, self.seq))

    def __repr__(self) -> str:
        return (f"Sample(t_sample_s={self.t_sample_s!r}, t_available_s={self.t_available_s!r}, "
                f"values={self.values!r}, seq={self.seq!r})")


_F64 = np.dtype(np.float64)


def _truth_floats(raw: Any, n: int, name: str) -> list[float]:
    if type(raw) is np.ndarray and raw.dtype is _F64 and raw.shape == (n,):
        v = raw.tolist()
    else:
        arr = np.array(raw, dtype=float).reshape(-1)
        v = arr.tolist() if arr.shape == (n,) else []
    isf = math.isfinite
    if len(v) != n or not (isf(v[0]) and isf(v[1]) and isf(v[2]) and (n == 3 or isf(v[3]))):
        raise ValueError(f"sensors: truth {name} needs {n} finite values, got {np.ravel(raw).tolist()}")
    return v


class _Truth(NamedTuple):
    """The truth at one update as float lists (q normalised)."""

    pos_ned_m: list[float]
    vel_ned_mps: list[float]
    q_frd_ned: list[float]
    omega_frd_radps: list[float]
    specific_force_frd_mps2: list[float]

    @staticmethod
    def of(truth: Any, specific_force_frd_mps2: np.ndarray) -> _Truth:
        fast = _Truth._of_plain(truth, specific_force_frd_mps2)
        if fast is not None:
            return fast
        q = _truth_floats(truth.q_frd_ned, 4, "q_frd_ned")
        norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        if norm < 0.5:
            raise ValueError(f"sensors: truth q_frd_ned is not a rotation, got {q}")
        return _Truth(
            _truth_floats(truth.pos_ned_m, 3, "pos_ned_m"),
            _truth_floats(truth.vel_ned_mps, 3, "vel_ned_mps"),
            [q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm],
            _truth_floats(truth.omega_frd_radps, 3, "omega_frd_radps"),
            _truth_floats(specific_force_frd_mps2, 3, "specific_force_frd_mps2"),
        )

    @staticmethod
    def of_floats(state: list[float], sf: list[float]) -> _Truth | None:
        """The truth from the physics' state as floats (pos, vel, q, omega first) and the specific force (3);
        None unless all finite and q near unit (``_of_plain``'s numbers, without the arrays)."""
        x, f = state[0:13], list(sf)  # own lists: the truth is kept by the samples
        if len(x) != 13 or len(f) != 3:
            return None
        q0, q1, q2, q3 = x[6:10]
        try:  # one finiteness test for all 16 (an overflowing sum of finite numbers only means the checking path)
            finite = math.isfinite(sum(x) + sum(f))
            norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        except (TypeError, ValueError):  # not numbers
            return None
        if not (finite and norm >= 0.5):
            return None
        return _Truth(x[0:3], x[3:6], [q0 / norm, q1 / norm, q2 / norm, q3 / norm], x[10:13], f)

    @staticmethod
    def _of_plain(truth: Any, sf: Any) -> _Truth | None:
        """The per-block case (float64 vectors, all finite, q near unit) on floats; None: let ``of`` check."""
        pos, vel, q, omega = truth.pos_ned_m, truth.vel_ned_mps, truth.q_frd_ned, truth.omega_frd_radps
        nd = np.ndarray
        if not (type(pos) is nd and type(vel) is nd and type(q) is nd and type(omega) is nd and type(sf) is nd):
            return None
        if not (pos.dtype is _F64 and vel.dtype is _F64 and q.dtype is _F64 and omega.dtype is _F64
                and sf.dtype is _F64 and pos.shape == (3,) and vel.shape == (3,) and q.shape == (4,)
                and omega.shape == (3,) and sf.shape == (3,)):
            return None
        p, v, (q0, q1, q2, q3), w, f = pos.tolist(), vel.tolist(), q.tolist(), omega.tolist(), sf.tolist()
        # One finiteness test for all 16 numbers (NaN or inf anywhere makes the sum non-finite; a sum that
        # overflows only sends the block to the field-by-field checks).
        total = p[0] + p[1] + p[2] + v[0] + v[1] + v[2] + q0 + q1 + q2 + q3 + w[0] + w[1] + w[2] + f[0] + f[1] + f[2]
        norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        if not (math.isfinite(total) and norm >= 0.5):
            return None
        return _Truth(p, v, [q0 / norm, q1 / norm, q2 / norm, q3 / norm], w, f)


class _ArrayTruth(NamedTuple):
    """The four truth vectors ``_Truth.of`` reads from a VehicleState."""

    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    q_frd_ned: np.ndarray
    omega_frd_radps: np.ndarray


def _lerp3(b: list[float], p: list[float], w: float) -> list[float]:
    """``b`` moved the fraction ``w`` back towards ``p`` (the truth between two updates; w = 0 is ``b``)."""
    if w <= 0.0:
        return b
    return [b[0] + w * (p[0] - b[0]), b[1] + w * (p[1] - b[1]), b[2] + w * (p[2] - b[2])]


# (truth at the previous update, truth now, fraction back towards the previous, the noise numbers, the index of
# this sample's first one, noise std per channel, bias per channel) -> values as floats, one list per key of the
# sensor's ``keys`` (_MEASURES). A measure reads its normals from index i on, 3 per noise channel, in a fixed order.
Measure = Callable[..., tuple[list[float], ...]]


@dataclass(slots=True)  # slots: the per-block loop reads and writes a dozen attributes of every sensor
class _Sensor:
    """One sensor's sampling state. Slot k is sampled at t0 + k / rate_hz; everything about it (its dropout
    draw, its noise numbers, the update that took it) follows from k, so taking samples costs nothing per sample:
    an update only counts the slots it took and their dropouts, a sample is made when it is read."""

    name: str
    rate_hz: float
    latency_s: float
    dropout_prob: float
    rng: np.random.Generator  # noise
    rng_dropout: np.random.Generator
    measure: Measure
    keys: tuple[str, ...]  # names of the values ``measure`` returns, in order
    noise_std: dict[str, tuple[float, float, float]]  # per channel, already multiplied by noise_scale
    bias: dict[str, tuple[float, float, float]]  # per channel; replaced, never changed in place (lazy samples)
    n_normals: int  # normals one sample takes (3 per noise channel)
    draw_block: int  # dropout draws per Generator call (noise numbers: 3 x as many)
    t0_s: float | None = None
    k: int = 0  # slots taken so far: 0 .. k - 1
    taken: int = 0
    dropped: int = 0
    dropped_slots: set[int] = field(default_factory=set)  # dropped slots not yet let go
    cutoff_s: float = -math.inf  # samples that became available before this are let go (_BUFFER_S)
    # (index of the first update it applies to, bias): the bias each sample was taken with
    bias_history: list[tuple[int, dict[str, tuple[float, float, float]]]] = field(default_factory=list)
    # Random numbers come in blocks (one Generator call per block, not per sample), slot k using dropout draw k and
    # noise numbers k * n_normals onwards of its sensor's two sequences, drawn or not, dropped or not: the numbers
    # do not depend on the block length, and a block list is never changed once drawn (lazy samples keep it).
    _uniforms: list[float] = field(default_factory=list)  # dropout draws block _u_block
    _u_block: int = -1
    _normal_blocks: dict[int, list[float]] = field(default_factory=dict)  # by block index (old ones let go)
    _n_drawn: int = 0  # noise blocks drawn so far
    _samples: dict[int, Sample] = field(default_factory=dict)  # slot -> its Sample, made on first request
    _values: dict[int, tuple[list[float], ...]] = field(default_factory=dict)  # slot -> values, on first read
    # (first slot, update, bias) of the last two updates that took any slot: the newest samples' own, at hand
    last_take: tuple[Any, ...] = (math.inf, None, None)
    prev_take: tuple[Any, ...] = (math.inf, None, None)

    def uniform(self, k: int) -> float:
        """Slot ``k``'s dropout draw (the slots are visited in order)."""
        block, i = divmod(k, self.draw_block)
        while self._u_block < block:
            self._u_block += 1
            draws = self.rng_dropout.random(self.draw_block)
            if self._u_block == block:
                self._uniforms = draws.tolist()
        return self._uniforms[i]

    def normals_at(self, k: int) -> tuple[list[float], int]:
        """(a list, the index of slot ``k``'s first noise number in it): its n_normals numbers follow."""
        size, need = 3 * self.draw_block, self.n_normals
        block, i = divmod(k * need, size)
        last = block + (i + need - 1) // size  # the block of its last number
        blocks = self._normal_blocks
        while self._n_drawn <= last:
            blocks[self._n_drawn] = self.rng.standard_normal(size).tolist()
            self._n_drawn += 1
        if last == block:
            return blocks[block], i
        joined = blocks[block][i:]  # a slot across blocks (a block length need does not divide)
        for b in range(block + 1, last + 1):
            joined = joined + blocks[b]
        return joined, 0

    def bias_at(self, update_index: int) -> dict[str, tuple[float, float, float]]:
        history = self.bias_history
        if len(history) == 1 or update_index >= history[-1][0]:
            return history[-1][1]
        for start, bias in reversed(history):
            if update_index >= start:
                return bias
        return history[0][1]

    def newest(self, t_now_s: float) -> int | None:
        """The newest kept slot available by ``t_now_s`` and not let go, None if there is none."""
        k = self.k - 1
        if k < 0:
            return None
        t = t_now_s + 1e-9
        t0, rate, latency = self.t0_s, self.rate_hz, self.latency_s
        if t0 + k / rate + latency > t:  # type: ignore[operator]  # the newest slot taken is not available yet
            k -= 1
            if k >= 0 and t0 + k / rate + latency > t:  # type: ignore[operator]  # nor the one before: estimate
                k_last = k
                k = min(k_last, math.floor((t - latency - t0) * rate))  # type: ignore[operator]
                while k < k_last and t0 + (k + 1) / rate + latency <= t:  # type: ignore[operator]
                    k += 1
                while k >= 0 and t0 + k / rate + latency > t:  # type: ignore[operator]
                    k -= 1
        dropped = self.dropped_slots
        if dropped:
            while k >= 0 and k in dropped:
                k -= 1
        if k < 0 or t0 + k / rate + latency < self.cutoff_s:  # type: ignore[operator]
            return None
        return k

    def first_kept_slot(self) -> int:
        """A slot at or before the first one not let go (what the caches keep from)."""
        if self.cutoff_s == -math.inf or self.t0_s is None:
            return 0
        return max(0, math.floor((self.cutoff_s - self.latency_s - self.t0_s) * self.rate_hz) - 2)

    def let_go(self) -> None:
        """Forget what belongs to slots let go (memory only: none of them can be read again)."""
        k_cut = self.first_kept_slot()
        if self.dropped_slots:
            self.dropped_slots = {k for k in self.dropped_slots if k >= k_cut}
        for cache in (self._samples, self._values):
            for k in [k for k in cache if k < k_cut]:
                del cache[k]
        first_block = (k_cut * self.n_normals) // (3 * self.draw_block)
        for b in [b for b in self._normal_blocks if b < first_block]:
            del self._normal_blocks[b]


# The measures inline ``_lerp3`` and the quaternion pieces of ``flightcore.frames`` (wxyz_mul_floats,
# wxyz_from_rotvec_floats, matrix_rows_floats: the same operations in the same order, so the same numbers): on
# the per-block path a call costs about as much as the arithmetic it saves.
def _measure_mocap(prev: _Truth, now: _Truth, w: float, n: list[float], i: int, std: dict[str, Vec3],
                   bias: dict[str, Vec3]) -> tuple[list[float], ...]:
    (p0, p1, p2), b, (s0, s1, s2) = now.pos_ned_m, bias["main"], std["main"]
    if w > 0.0:  # _lerp3
        a0, a1, a2 = prev.pos_ned_m
        p0, p1, p2 = p0 + w * (a0 - p0), p1 + w * (a1 - p1), p2 + w * (a2 - p2)
    return ([p0 + b[0] + n[i] * s0, p1 + b[1] + n[i + 1] * s1, p2 + b[2] + n[i + 2] * s2],)


def _measure_flow(prev: _Truth, now: _Truth, w: float, n: list[float], i: int, std: dict[str, Vec3],
                  bias: dict[str, Vec3]) -> tuple[list[float], ...]:
    qw, qx, qy, qz = now.q_frd_ned
    (v0, v1, v2), b, (s0, s1, s2) = now.vel_ned_mps, bias["main"], std["main"]
    if w > 0.0:  # _lerp3 inline
        qw, qx, qy, qz = wxyz_nlerp_floats(now.q_frd_ned, prev.q_frd_ned, w)
        u0, u1, u2 = prev.vel_ned_mps
        v0, v1, v2 = v0 + w * (u0 - v0), v1 + w * (u1 - v1), v2 + w * (u2 - v2)
    # matrix_rows_floats: body -> world rotation matrix
    r00, r01, r02 = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy)
    r10, r11, r12 = 2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx)
    r20, r21, r22 = 2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    f0 = r00 * v0 + r10 * v1 + r20 * v2 + b[0] + n[i] * s0
    f1 = r01 * v0 + r11 * v1 + r21 * v2 + b[1] + n[i + 1] * s1
    f2 = r02 * v0 + r12 * v1 + r22 * v2 + b[2] + n[i + 2] * s2
    ned = [r00 * f0 + r01 * f1 + r02 * f2, r10 * f0 + r11 * f1 + r12 * f2, r20 * f0 + r21 * f1 + r22 * f2]
    return [f0, f1, f2], ned


def _measure_imu(prev: _Truth, now: _Truth, w: float, n: list[float], i: int, std: dict[str, Vec3],
                 bias: dict[str, Vec3]) -> tuple[list[float], ...]:
    (g0, g1, g2), bg, sg = now.omega_frd_radps, bias["gyro"], std["gyro"]
    (f0, f1, f2), ba, sa = now.specific_force_frd_mps2, bias["accel"], std["accel"]
    if w > 0.0:  # _lerp3, twice
        a0, a1, a2 = prev.omega_frd_radps
        g0, g1, g2 = g0 + w * (a0 - g0), g1 + w * (a1 - g1), g2 + w * (a2 - g2)
        a0, a1, a2 = prev.specific_force_frd_mps2
        f0, f1, f2 = f0 + w * (a0 - f0), f1 + w * (a1 - f1), f2 + w * (a2 - f2)
    return (
        [g0 + bg[0] + n[i] * sg[0], g1 + bg[1] + n[i + 1] * sg[1], g2 + bg[2] + n[i + 2] * sg[2]],
        [f0 + ba[0] + n[i + 3] * sa[0], f1 + ba[1] + n[i + 4] * sa[1], f2 + ba[2] + n[i + 5] * sa[2]],
    )


def _measure_attitude(prev: _Truth, now: _Truth, w: float, n: list[float], i: int, std: dict[str, Vec3],
                      bias: dict[str, Vec3]) -> tuple[list[float], ...]:
    b, (s0, s1, s2) = bias["main"], std["main"]
    e0, e1, e2 = b[0] + n[i] * s0, b[1] + n[i + 1] * s1, b[2] + n[i + 2] * s2  # a small body rotation, rotvec
    angle = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)  # wxyz_from_rotvec_floats
    if angle < 1e-12:
        ew, ex, ey, ez = 1.0, 0.5 * e0, 0.5 * e1, 0.5 * e2
    else:
        sc = math.sin(0.5 * angle) / angle
        ew, ex, ey, ez = math.cos(0.5 * angle), sc * e0, sc * e1, sc * e2
    pw, px, py, pz = now.q_frd_ned
    (r0, r1, r2), (t0, t1, t2) = now.omega_frd_radps, std["rate"]
    if w > 0.0:  # _lerp3 inline
        pw, px, py, pz = wxyz_nlerp_floats(now.q_frd_ned, prev.q_frd_ned, w)
        u0, u1, u2 = prev.omega_frd_radps
        r0, r1, r2 = r0 + w * (u0 - r0), r1 + w * (u1 - r1), r2 + w * (u2 - r2)
    qw = pw * ew - px * ex - py * ey - pz * ez  # wxyz_mul_floats: the truth, then the error in its body frame
    qx = pw * ex + px * ew + py * ez - pz * ey
    qy = pw * ey - px * ez + py * ew + pz * ex
    qz = pw * ez + px * ey - py * ex + pz * ew
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if qw < 0.0:
        norm = -norm
    return ([qw / norm, qx / norm, qy / norm, qz / norm],
            [r0 + n[i + 3] * t0, r1 + n[i + 4] * t1, r2 + n[i + 5] * t2])


def _measure_baro(prev: _Truth, now: _Truth, w: float, n: list[float], i: int, std: dict[str, Vec3],
                  bias: dict[str, Vec3]) -> tuple[list[float], ...]:
    alt = -_lerp3(now.pos_ned_m, prev.pos_ned_m, w)[2] + bias["main"][0] + n[i] * std["main"][0]
    return ([alt],)


_MEASURES: dict[str, tuple[Measure, tuple[str, ...]]] = {
    "mocap": (_measure_mocap, ("pos_ned_m",)),
    "flow": (_measure_flow, ("vel_frd_mps", "vel_ned_mps")),
    "imu": (_measure_imu, ("gyro_frd_radps", "accel_frd_mps2")),
    "attitude": (_measure_attitude, ("q_frd_ned", "omega_frd_radps")),
    "baro": (_measure_baro, ("alt_m",)),
}


class SensorSuite:
    def __init__(self, cfg: SensorsConfig, seed: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"sensors: seed must be a non-negative integer, got {seed!r}")
        self.cfg = cfg
        self.seed = int(seed)
        k = cfg.noise_scale
        specs: dict[str, tuple[_Timing, dict[str, Any], dict[str, Any]]] = {
            "mocap": (cfg.mocap, {"main": cfg.mocap.noise_std}, {"main": cfg.mocap.bias}),
            "flow": (cfg.flow, {"main": cfg.flow.noise_std}, {"main": cfg.flow.bias}),
            "imu": (
                cfg.imu,
                {"gyro": cfg.imu.gyro_noise_std, "accel": cfg.imu.accel_noise_std},
                {"gyro": cfg.imu.gyro_bias, "accel": cfg.imu.accel_bias},
            ),
            "attitude": (
                cfg.attitude,
                {"main": cfg.attitude.noise_std, "rate": cfg.attitude.rate_noise_std},
                {"main": cfg.attitude.bias},
            ),
            "baro": (cfg.baro, {"main": cfg.baro.noise_std_m}, {"main": cfg.baro.bias_m}),
        }
        self._sensors: dict[str, _Sensor] = {}
        for index, name in enumerate(SENSOR_NAMES):
            spec, stds, biases = specs[name]
            measure, keys = _MEASURES[name]
            if not spec.enabled:
                continue
            noise_seq, dropout_seq = np.random.SeedSequence([self.seed, index]).spawn(2)
            self._sensors[name] = _Sensor(
                name=name,
                rate_hz=spec.rate_hz,
                latency_s=spec.latency_s,
                dropout_prob=spec.dropout_prob,
                rng=np.random.default_rng(noise_seq),
                rng_dropout=np.random.default_rng(dropout_seq),
                measure=measure,
                keys=keys,
                noise_std={c: tuple(k * x for x in _vec3(v, non_negative=True)) for c, v in stds.items()},
                bias={c: _vec3(v, non_negative=False) for c, v in biases.items()},
                n_normals=3 * len(stds),
                draw_block=_DRAW_BLOCK,
            )
            sensor = self._sensors[name]
            sensor.bias_history.append((0, sensor.bias))
        # LOCAL_POSITION_NED as an estimator's output (None: mocap's position and flow's velocity, as ever)
        self.fused: FusedPositionOutput | None = None
        if cfg.local_position.source == "estimator":
            self.fused = FusedPositionOutput(cfg.local_position, self.seed, noise_scale=k)
        self._t_last_s: float | None = None
        self._truth_last: _Truth | None = None
        # The updates no read can do without yet, oldest first: (t_s, truth, previous t_s, previous truth, span,
        # index), what a sample's values are computed from.
        self._updates: deque[tuple[Any, ...]] = deque()
        self._n_updates = 0

    @property
    def names(self) -> tuple[str, ...]:
        """The enabled sensors."""
        return tuple(self._sensors)

    def update(self, t_s: float, truth: Any, specific_force_frd_mps2: np.ndarray) -> None:
        """Take every sample due up to ``t_s`` from the truth (a VehicleState) and the specific force."""
        t_s = self._check_time(t_s)
        self._take(t_s, _Truth.of(truth, specific_force_frd_mps2))

    def update_floats(self, t_s: float, state: list[float], specific_force_frd_mps2: list[float]) -> None:
        """``update`` from the physics' state as Python floats (pos, vel, q, omega, then anything: the plant's
        per-block call, no arrays); anything but finite numbers goes through ``update``'s checks and errors."""
        t_s = self._check_time(t_s)
        now = _Truth.of_floats(state, specific_force_frd_mps2)
        if now is None:
            arr = np.asarray(state[0:13], dtype=float)
            truth = _ArrayTruth(arr[0:3], arr[3:6], arr[6:10], arr[10:13])
            now = _Truth.of(truth, np.asarray(specific_force_frd_mps2, dtype=float))
        self._take(t_s, now)

    def _check_time(self, t_s: float) -> float:
        t_s = float(t_s)
        if not math.isfinite(t_s):
            raise ValueError(f"sensors: t_s must be finite, got {t_s!r}")
        if self._t_last_s is not None and t_s < self._t_last_s - 1e-12:
            raise ValueError(f"sensors: t_s went backwards: {t_s} s after {self._t_last_s} s")
        return t_s

    def _take(self, t_s: float, now: _Truth) -> None:
        """Count the slots due up to ``t_s`` and their dropouts, keep the truth for the samples' values."""
        prev_t, prev = self._t_last_s, self._truth_last
        if prev is None or prev_t is None:
            prev_t, prev = t_s, now
        index = self._n_updates
        update = (t_s, now, prev_t, prev, t_s - prev_t, index)
        self._updates.append(update)
        self._n_updates = index + 1
        horizon = t_s + 1e-9
        for s in self._sensors.values():
            if s.t0_s is None:
                s.t0_s = t_s
            t0, rate, k0 = s.t0_s, s.rate_hz, s.k
            if t0 + k0 / rate > horizon:
                continue
            k = k0 + 1  # this update takes the slots k0 .. k - 1
            while t0 + k / rate <= horizon:
                k += 1
            s.k = k
            s.prev_take, s.last_take = s.last_take, (k0, update, s.bias)
            p_drop = s.dropout_prob
            if p_drop <= 0.0:  # nothing is dropped (a draw is never < 0): the draws need not be looked at
                s.taken += k - k0
                s.cutoff_s = t0 + (k - 1) / rate - _BUFFER_S  # from the newest sample taken (``since``)
                continue
            newest = -1
            for j in range(k0, k):
                if s.uniform(j) < p_drop:
                    s.dropped_slots.add(j)
                    s.dropped += 1
                else:
                    s.taken += 1
                    newest = j
            if newest >= 0:
                s.cutoff_s = t0 + newest / rate - _BUFFER_S
        self._t_last_s, self._truth_last = t_s, now
        if self.fused is not None:
            self.fused.update(t_s, now.pos_ned_m, now.vel_ned_mps)
        if index % _LET_GO_EVERY == 0:
            self._let_go()

    def _let_go(self) -> None:
        """Forget the updates and samples no read can reach any more (memory only)."""
        keep_from = math.inf
        for s in self._sensors.values():
            s.let_go()
            keep_from = min(keep_from, s.cutoff_s - s.latency_s - 1e-6)
        updates = self._updates
        while len(updates) > 1 and updates[0][0] + 1e-9 < keep_from:
            updates.popleft()

    def _taking_update(self, t_k: float) -> tuple[Any, ...]:
        """The update that took a sample at ``t_k``: the first whose horizon reached it."""
        found = None
        for u in reversed(self._updates):
            if u[0] + 1e-9 >= t_k:
                found = u
            else:
                break
        assert found is not None, "sensors: a sample before the updates kept"
        return found

    def _measure_args(self, s: _Sensor, k: int, t_k: float) -> tuple[Any, ...]:
        """``measure``'s arguments for slot ``k`` sampled at ``t_k``: the truth on both sides, the fraction of the
        update back towards the earlier one, the noise numbers, std and the bias it was taken with."""
        t_s, now, prev_t, prev, span, index = self._taking_update(t_k)
        w = 0.0
        if span > 1e-12 and t_k < t_s:
            w = (t_k - prev_t) / span
            w = 1.0 if w <= 0.0 else (0.0 if w >= 1.0 else 1.0 - w)
        normals, i = s.normals_at(k)
        return prev, now, w, normals, i, s.noise_std, s.bias_at(index)

    def _values(self, s: _Sensor, k: int, t_k: float) -> tuple[list[float], ...]:
        """Slot ``k``'s values as float lists (computed once, shared with its Sample); ``_measure_args`` inlined
        for the common case, a slot of one of the last two updates (the sim reads each sensor's newest sample
        every block)."""
        raw = s._values.get(k)
        if raw is not None:
            return raw
        if s._samples and k in s._samples:
            return s._samples[k].raw
        take = s.last_take
        if k < take[0]:
            take = s.prev_take
            if k < take[0]:
                raw = s._values[k] = s.measure(*self._measure_args(s, k, t_k))
                return raw
        t_s, now, prev_t, prev, span, _ = take[1]
        w = 0.0
        if span > 1e-12 and t_k < t_s:
            w = (t_k - prev_t) / span
            w = 1.0 if w <= 0.0 else (0.0 if w >= 1.0 else 1.0 - w)
        need = s.n_normals
        block, i = divmod(k * need, 3 * s.draw_block)
        normals = s._normal_blocks.get(block) if i + need <= 3 * s.draw_block else None
        if normals is None:
            normals, i = s.normals_at(k)
        raw = s._values[k] = s.measure(prev, now, w, normals, i, s.noise_std, take[2])
        return raw

    def _sample(self, s: _Sensor, k: int) -> Sample:
        """Slot ``k``'s Sample (made once; the same object afterwards)."""
        sample = s._samples.get(k)
        if sample is None:
            t_k = s.t0_s + k / s.rate_hz  # type: ignore[operator]
            raw = s._values.get(k)
            lazy = None if raw is not None else (s.measure, *self._measure_args(s, k, t_k))
            sample = s._samples[k] = Sample(t_k, t_k + s.latency_s, raw, k, s.keys, lazy)
        return sample

    def _sensor(self, name: str) -> _Sensor | None:
        if name not in SENSOR_NAMES:
            raise ValueError(f"unknown sensor {name!r} (sensors: {', '.join(SENSOR_NAMES)})")
        return self._sensors.get(name)

    def latest(self, name: str, t_now_s: float) -> Sample | None:
        """Newest sample of ``name`` whose latency has elapsed by ``t_now_s`` (None: none yet or disabled)."""
        s = self._sensors.get(name)
        if s is None:
            self._sensor(name)  # an unknown name is an error, a disabled sensor has no samples
            return None
        k = s.newest(t_now_s)
        return None if k is None else self._sample(s, k)

    def latest_values(self, name: str, t_now_s: float) -> tuple[float, tuple[list[float], ...]] | None:
        """``latest`` as (t_sample_s, values as float lists in the sensor's key order), without a Sample object
        (the sim's per-block read: the newest or the slot before it, taken by one of the last two updates, is
        found and computed here; anything else by ``newest`` and ``_values``)."""
        s = self._sensors.get(name)
        if s is None:
            self._sensor(name)
            return None
        k = s.k - 1
        if k < 0:  # nothing taken yet
            return None
        t = t_now_s + 1e-9
        t0, rate, latency = s.t0_s, s.rate_hz, s.latency_s
        if t0 + k / rate + latency > t:  # type: ignore[operator]
            k -= 1
        t_k = t0 + k / rate  # type: ignore[operator]
        if k < 0 or t_k + latency > t or s.dropped_slots or t_k + latency < s.cutoff_s:  # the general case
            k = s.newest(t_now_s)  # type: ignore[assignment]
            if k is None:
                return None
            t_k = t0 + k / rate  # type: ignore[operator]
        return t_k, self._values(s, k, t_k)

    def local_position(self) -> tuple[float, list[float], list[float]] | None:
        """The estimator's newest output (t_s, pos_ned_m, vel_ned_mps) with ``local_position.source: estimator``
        (the output predictor's: at the newest update, no latency); None with mocap or before the first update."""
        fused = self.fused
        if fused is None or fused.t_s == -math.inf:
            return None
        return fused.t_s, fused.pos_ned_m, fused.vel_ned_mps

    def since(self, name: str, t_after_s: float, t_now_s: float) -> list[Sample]:
        """Samples that became available in (t_after_s, t_now_s], oldest first: polling with the previous
        poll time gives every sample once (the last ~1 s is kept)."""
        s = self._sensor(name)
        if s is None or s.k == 0:
            return []
        lo, hi = t_after_s + 1e-9, t_now_s + 1e-9
        t0, rate, latency, cutoff, dropped = s.t0_s, s.rate_hz, s.latency_s, s.cutoff_s, s.dropped_slots
        k_from = max(s.first_kept_slot(), math.floor((lo - latency - t0) * rate) - 1) if math.isfinite(lo) else 0
        k_to = min(s.k - 1, math.floor((hi - latency - t0) * rate) + 1) if math.isfinite(hi) else s.k - 1
        out = []
        for k in range(max(0, k_from), k_to + 1):
            available = t0 + k / rate + latency  # type: ignore[operator]
            if lo < available <= hi and available >= cutoff and k not in dropped:
                out.append(self._sample(s, k))
        return out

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
            value = _vec3(bias, non_negative=False)
        except ValueError as exc:
            raise ValueError(f"sensors: bias of {name}: {exc}") from None
        s.bias = {**s.bias, channel: value}  # a new dict: samples taken so far keep the bias of their time
        s.bias_history.append((self._n_updates, s.bias))  # from the next update on
