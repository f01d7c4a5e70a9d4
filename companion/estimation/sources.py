"""A measurement model per position/velocity source, and how ``auto`` tells them apart.

The EKF's noise and the divergence tests must fit where LOCAL_POSITION_NED comes from:

* ``mocap``: motion capture through the autopilot, as our plant gives by default (mocap's position, a flow
  velocity): white noise at the millimetre level, position and velocity consistent to the mm. Today's tuning
  (position 2 mm, velocity 0.05 m/s, process 2 mm/sqrt(s)) and today's tests (mean NIS of 20 above 6, 10
  gated in a row).
* ``autopilot_estimate``: the autopilot's own fused estimate (PX4's EKF2, ArduPilot's EKF3). Smooth, but its
  position is not the integral of its velocity: on PX4 SITL they depart by 5-14 cm/s rms (peaks 0.7 m/s)
  sample to sample, and the position wanders by centimetres. The mocap model called that divergence every few
  seconds (3 resets in 10 s ended the mission at 4.5 s). Here the position's departure from the velocity is
  process noise on the position kinematics (a 0.08 m/s drift rate with a 0.3 s correlation time is a white
  density of about 0.04 m/sqrt(s)), the velocity is trusted at 0.2 m/s, and the position measures the state
  the autopilot flies on (4 mm). Its tests: mean NIS over 50 updates (1 s) above 6, 10 gated in a row, and a
  model-free consistency test (``InnovationMonitor``: the position's displacement less the velocity's integral
  over 2 s above 1.2 m/s), which a position running away from its velocity cannot hide from (PX4 SIH's healthy
  EKF2 departed by up to 0.87 m/s over 2 s, its velocity biased by up to 0.5 m/s for seconds).

Both catch a position that steps by tens of cm and stays (the gated streak), a stuck sensor (identical
values in a row; or the gate once the vehicle moves).

``auto`` decides on the first second or two of positions on the ground, before take-off (``SourceDetector``):
ArduPilot only ever sends its EKF's output; otherwise the data says. A vehicle at rest under motion capture
gives white noise around a fixed point; a fused estimate is smooth and wanders. The test is on the variance
of block means against what white noise of the samples' own increment variance (robustly, from the median)
predicts (an Allan-variance ratio, ~1 for white noise, far above for a drifting or smooth signal). Our plant
is PX4-flavoured but mocap-like, which is why the heartbeat alone cannot decide. Undecided (too few samples,
an airborne takeover whose vehicle moves) means ``autopilot_estimate``: its looser model is the safe side.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from companion.estimation.ekf import EkfConfig
from companion.estimation.health import InnovationMonitor

SourceName = Literal["mocap", "autopilot_estimate"]
SOURCES: tuple[SourceName, ...] = ("mocap", "autopilot_estimate")

# In flight the disturbance is not constant: quadratic drag in wind changes it with the speed along the path.
# A faster random walk than the estimator's default follows that (Lissajous (2) in 1.2 m/s wind: RMSE 0.8 cm
# with 0.07 N/sqrt(s), 0.4 cm with 0.3) at the price of a noisier estimate (~0.04 N rms in hover).
MOCAP_EKF = EkfConfig(q_dist_n_per_sqrt_s=0.3)
# On PX4 SIH the velocity is the less trustworthy half: it read +0.3..0.5 m/s for seconds while the position held
# (bench/interop.py): trusted at 0.5 m/s (hover there: RMSE 4.9 cm, no reset). The position kinematics keep 40
# mm/sqrt(s): at 5 the drift bursts of a fused position are gated as outliers (tests/companion/test_ekf_sources.py).
ESTIMATE_EKF = EkfConfig(q_dist_n_per_sqrt_s=0.3, r_pos_m=0.004, r_vel_mps=0.5, q_pos_m_per_sqrt_s=0.04)

DETECT_MIN_SAMPLES = 40  # positions on the ground before ``auto`` decides (0.8 s at 50 Hz)
DETECT_MIN_SPAN_S = 0.7
DETECT_MAX_SAMPLES = 150  # the window the decision uses (the most recent ones)
DETECT_BLOCK = 8  # samples per block mean
ALLAN_RATIO_BOUND = 6.0  # pooled block-mean variance / white prediction above this: not white (0 in 20000 white
# draws of 40 samples exceed it; 1.5e-4 exceed 4; the plant's estimator at rest: 800-30000)
MOCAP_MAX_NOISE_M = 0.01  # white noise above this is no motion capture (the mocap model assumes 2 mm)
_MEDIAN_CHI2_1 = 0.45494  # median of chi-square with 1 dof
STILL_M = 1e-6  # a position that does not move at all (a noise-free source) is mocap-like


@dataclass(frozen=True)
class MonitorConfig:
    """The divergence tests' bounds (``health.InnovationMonitor``'s arguments)."""

    window: int = 20
    mean_nis_bound: float = 6.0
    max_gated: int = 10
    max_frozen: int = 25
    consistency_window_s: float = 0.0
    max_departure_mps: float = math.inf

    def monitor(self) -> InnovationMonitor:
        return InnovationMonitor(self.window, self.mean_nis_bound, self.max_gated, self.max_frozen,
                                 self.consistency_window_s, self.max_departure_mps)


MOCAP_MONITOR = MonitorConfig()
# The position-vs-velocity test fires only past what a healthy PX4 EKF2 shows (up to 0.87 m/s over 2 s on SIH):
# a position running away from its velocity, not a biased velocity.
ESTIMATE_MONITOR = MonitorConfig(window=50, mean_nis_bound=6.0, max_gated=10, max_frozen=25,
                                 consistency_window_s=2.0, max_departure_mps=1.2)


@dataclass(frozen=True)
class MeasurementModel:
    """What the EKF and the divergence tests assume of one source."""

    source: SourceName
    ekf: EkfConfig
    monitor: MonitorConfig

    def describe(self) -> str:
        c, m = self.ekf, self.monitor
        text = (f"{self.source}: position {1e3 * c.r_pos_m:g} mm, velocity {c.r_vel_mps:g} m/s, process "
                f"{1e3 * c.q_pos_m_per_sqrt_s:g} mm/sqrt(s); divergence: mean NIS of {m.window} > "
                f"{m.mean_nis_bound:g}, {m.max_gated} gated in a row")
        if m.consistency_window_s > 0.0:
            text += f", position vs velocity > {m.max_departure_mps:g} m/s over {m.consistency_window_s:g} s"
        return text


def measurement_model(source: SourceName, overrides: Any = None, identified: Any = None) -> MeasurementModel:
    """The model of ``source`` with a mission's ``estimation`` overrides (fields left None keep the model's),
    over the vehicle model's identified noise (``VehicleModel.measurement_noise``)."""
    if source == "mocap":
        ekf, monitor = MOCAP_EKF, MOCAP_MONITOR
    elif source == "autopilot_estimate":
        ekf, monitor = ESTIMATE_EKF, ESTIMATE_MONITOR
    else:
        raise ValueError(f"unknown position source {source!r} (one of {', '.join(SOURCES)})")
    if identified is not None:
        noise = {name: getattr(identified, field) for field, name in (
            ("position_m", "r_pos_m"), ("velocity_mps", "r_vel_mps"), ("attitude_rad", "r_att_rad"))
            if getattr(identified, field, None) is not None}
        if noise and source == "autopilot_estimate":
            # an estimator's output wanders (correlated, not white); the identified number is its white part
            # only, so it may raise the source's noise but never lower it
            noise = {name: max(value, getattr(ekf, name)) for name, value in noise.items()}
        if noise:
            ekf = EkfConfig(**{**_fields(ekf), **noise})
    if overrides is not None:
        ekf_changes = {name: getattr(overrides, field) for field, name in (
            ("position_noise_m", "r_pos_m"), ("velocity_noise_mps", "r_vel_mps"),
            ("process_noise_m_per_sqrt_s", "q_pos_m_per_sqrt_s")) if getattr(overrides, field, None) is not None}
        mon_changes = {name: getattr(overrides, field) for field, name in (
            ("nis_window", "window"), ("mean_nis_bound", "mean_nis_bound"),
            ("max_departure_mps", "max_departure_mps")) if getattr(overrides, field, None) is not None}
        if ekf_changes:
            ekf = EkfConfig(**{**_fields(ekf), **ekf_changes})
        if mon_changes:
            monitor = replace(monitor, **mon_changes)
    return MeasurementModel(source, ekf, monitor)


def _fields(cfg: EkfConfig) -> dict[str, Any]:
    return {name: getattr(cfg, name) for name in EkfConfig.__dataclass_fields__}


@dataclass(frozen=True)
class Detection:
    """``auto``'s decision and why (for the event log)."""

    source: SourceName
    reason: str
    noise_m: float = math.nan  # the position's white-noise std (from its increments)
    allan_ratio: float = math.nan


def profile_source(profile: Any) -> SourceName | None:
    """What the autopilot family alone says: ArduPilot sends only its EKF's output; PX4 may pass motion
    capture through (or be our plant): the data decides. An explicit ``fused_local_position`` attribute on a
    profile overrides the name."""
    fused = getattr(profile, "fused_local_position", None)
    if fused is not None:
        return "autopilot_estimate" if fused else None
    name = str(getattr(profile, "name", ""))
    return "autopilot_estimate" if name.lower().startswith("ardu") else None


def classify_still_positions(pos_m: Sequence[np.ndarray] | np.ndarray, block: int = DETECT_BLOCK) -> Detection:
    """Positions of a vehicle at rest (N x 3, m): white noise around a point (mocap) or not (an estimate)."""
    p = np.asarray(pos_m, dtype=float)
    n_blocks = len(p) // block
    if n_blocks < 2:
        return Detection("autopilot_estimate", f"only {len(p)} positions: too few to tell")
    p = p[-n_blocks * block:]
    # per axis, from the increments' median (a step, e.g. the first estimate after the autopilot's zeros, is
    # not noise): the median of a squared normal is 0.4549 of its variance, an increment has twice the noise's
    white_var = np.median(np.square(np.diff(p, axis=0)), axis=0) / (2.0 * _MEDIAN_CHI2_1)
    means = p.reshape(n_blocks, block, 3).mean(axis=1)
    block_var = np.var(means, axis=0, ddof=1)
    noise_m = float(np.sqrt(np.mean(white_var)))
    if float(np.max(np.sqrt(block_var))) < STILL_M and noise_m < STILL_M:
        return Detection("mocap", "the position does not move at all: a noise-free source", noise_m, 1.0)
    predicted = np.sum(white_var) / block
    ratio = float(np.sum(block_var) / predicted) if predicted > 0.0 else math.inf
    if ratio > ALLAN_RATIO_BOUND:
        return Detection("autopilot_estimate", f"the position at rest wanders (block-mean variance {ratio:.1f}x "
                                               "white noise's): a fused estimate", noise_m, ratio)
    if noise_m > MOCAP_MAX_NOISE_M:
        return Detection("autopilot_estimate", f"white but {1e3 * noise_m:.1f} mm of noise: not motion capture",
                         noise_m, ratio)
    return Detection("mocap", f"white noise of {1e3 * noise_m:.1f} mm around a fixed point (block-mean ratio "
                              f"{ratio:.1f}): motion capture", noise_m, ratio)


class SourceDetector:
    """``auto``: positions on the ground (distinct stamps) until it can decide; ``decide`` gives the answer."""

    def __init__(self, profile: Any = None) -> None:
        self._by_profile = profile_source(profile)
        self._t_s: list[float] = []
        self._pos: list[np.ndarray] = []

    def note(self, t_s: float, pos_enu_m: np.ndarray) -> None:
        if not math.isfinite(t_s) or (self._t_s and t_s <= self._t_s[-1]):
            return  # a repeat (a lockstep plant republishing its frozen t = 0 state) says nothing new
        pos = np.asarray(pos_enu_m, dtype=float)
        if not np.isfinite(pos).all():
            return
        self._t_s.append(float(t_s))
        self._pos.append(pos)
        if len(self._pos) > DETECT_MAX_SAMPLES:
            del self._t_s[0], self._pos[0]

    @property
    def ready(self) -> bool:
        """Enough to decide (the profile alone, or enough positions)."""
        if self._by_profile is not None:
            return True
        return len(self._pos) >= DETECT_MIN_SAMPLES and self._t_s[-1] - self._t_s[0] >= DETECT_MIN_SPAN_S

    def decide(self) -> Detection:
        """The decision now; with too little data, the estimate's model (the safe side)."""
        if self._by_profile is not None:
            return Detection(self._by_profile, "the autopilot sends its own estimator's output")
        if not self.ready:
            return Detection("autopilot_estimate", f"only {len(self._pos)} positions on the ground: too few to "
                                                   "tell motion capture")
        return classify_still_positions(self._pos)
