"""A measurement model per position/velocity source (companion/estimation/sources.py) on synthetic streams.

PX4's LOCAL_POSITION_NED is its own estimator's output: smooth, but its position departs from the integral of
its velocity by 5-14 cm/s rms (tests/estimate_streams.py reproduces that). The motion-capture model (the only
one the companion had) calls it divergence every few seconds; the autopilot-estimate model must not, and must
still catch a position that steps and stays, a stuck sensor and a position running away from its velocity. And
``auto`` must tell the two sources apart from the positions of a vehicle at rest.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from companion.estimation.ekf import DisturbanceEKF
from companion.estimation.health import InnovationMonitor
from companion.estimation.sources import (
    MOCAP_EKF,
    SourceDetector,
    classify_still_positions,
    measurement_model,
    profile_source,
)
from companion.mission.schema import EstimationConfig
from companion.model.vehicle_model import VehicleModel
from tests.estimate_streams import PHYSICS_DT_S, circle_ref, estimate_errors, fly_source, hover_ref, mocap_errors

MODEL = VehicleModel.model_validate({
    "name": "test_quad", "mass_kg": 1.55, "hover_thrust": 0.6, "roll": {"tau_s": 0.12, "gain": 1.0},
    "pitch": {"tau_s": 0.12, "gain": 1.0}, "yaw": {"tau_s": 0.3, "gain": 1.0},
    "drag_lin_n_per_mps": (0.25, 0.25, 0.3), "limits": {"max_thrust_n": 25.0}})
FAULT_AT_S = 8.0
DURATION_S = 14.0


def _verdicts(source: str, errors, ref=circle_ref, tamper=None, seed: int = 0) -> list[tuple[float, str]]:
    """Fly ``source``'s model on the stream; each divergence verdict (time, reason), the monitor cleared after
    each as the app's reset does."""
    model = measurement_model(source)  # type: ignore[arg-type]
    monitor: InnovationMonitor = model.monitor.monitor()
    out: list[tuple[float, str]] = []

    def on(t, pos, vel, rp, rv) -> None:
        monitor.note(rp.nis, rp.reason, pos)
        monitor.note_pair(t, pos, vel)
        verdict = monitor.verdict()
        if not verdict.ok:
            out.append((t, verdict.reason))
            monitor.clear()

    fly_source(DisturbanceEKF(MODEL, model.ekf), MODEL, DURATION_S, errors, ref=ref, tamper=tamper,
               on_position=on, seed=seed)
    return out


def _px4_like(seed: int):
    return estimate_errors(round(DURATION_S / PHYSICS_DT_S) + 1, np.random.default_rng(seed))


def test_the_mocap_model_calls_a_healthy_autopilot_estimate_divergence() -> None:
    """What the issue measured on PX4 SITL: with mocap's noise the gates fire every few seconds (3 in 10 s end
    the mission)."""
    verdicts = _verdicts("mocap", _px4_like(1))
    assert len(verdicts) >= 3 and verdicts[2][0] < 10.0


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("ref", [hover_ref, circle_ref], ids=["hover", "circle"])
def test_the_autopilot_estimate_model_flies_a_healthy_estimate_without_a_verdict(seed: int, ref) -> None:
    assert _verdicts("autopilot_estimate", _px4_like(seed), ref=ref, seed=seed) == []


def test_the_mocap_model_is_unchanged_and_quiet_on_mocap() -> None:
    assert measurement_model("mocap").ekf == MOCAP_EKF
    assert MOCAP_EKF.r_pos_m == 0.002 and MOCAP_EKF.r_vel_mps == 0.05 and MOCAP_EKF.q_pos_m_per_sqrt_s == 0.002
    errors = mocap_errors(round(DURATION_S / PHYSICS_DT_S) + 1, np.random.default_rng(4))
    assert _verdicts("mocap", errors, seed=4) == []


def _step(t, pos, vel):
    return (pos + np.array([0.3, 0.0, 0.0]) if t >= FAULT_AT_S else pos), vel


def _vel_bias(t, pos, vel):
    """PX4 SIH's EKF2 (bench/interop.py, hover): its east velocity read +0.3 to +0.5 m/s for seconds while its
    position held still (a 2 s window departed by up to 0.87 m/s): healthy for PX4, not a divergence."""
    return pos, (vel + np.array([0.0, 0.45, 0.0]) if t >= FAULT_AT_S else vel)


def _pos_drift(t, pos, vel):
    return (pos + np.array([0.0, 0.0, 1.5 * (t - FAULT_AT_S)]) if t >= FAULT_AT_S else pos), vel


def test_a_velocity_biased_as_px4_sih_s_is_no_divergence() -> None:
    assert _verdicts("autopilot_estimate", _px4_like(2), ref=hover_ref, tamper=_vel_bias, seed=2) == []


def _stuck():
    held: dict[str, np.ndarray] = {}

    def tamper(t, pos, vel):
        if t < FAULT_AT_S:
            return pos, vel
        return held.setdefault("pos", pos.copy()), held.setdefault("vel", vel.copy())

    return tamper


@pytest.mark.parametrize(("name", "tamper", "ref", "within_s"), [
    ("a 0.3 m step that stays", _step, circle_ref, 0.5),
    ("a stuck sensor in a hover", _stuck(), hover_ref, 0.7),
    ("a stuck sensor on a circle", _stuck(), circle_ref, 0.7),
    ("a position running away at 1.5 m/s", _pos_drift, hover_ref, 3.0),
])
def test_the_autopilot_estimate_model_still_catches_a_real_divergence(name, tamper, ref, within_s) -> None:
    verdicts = _verdicts("autopilot_estimate", _px4_like(2), ref=ref, tamper=tamper, seed=2)
    assert verdicts, f"{name}: not caught"
    assert FAULT_AT_S <= verdicts[0][0] <= FAULT_AT_S + within_s, (name, verdicts[:2])
    # and it keeps firing (the app's third reset within 10 s is a fault: safe hover, then Hold)
    assert len([t for t, _ in verdicts if t < FAULT_AT_S + 10.0]) >= 3 or "step" in name, (name, verdicts)


def test_the_consistency_test_measures_the_departure_of_position_from_velocity() -> None:
    monitor = InnovationMonitor(consistency_window_s=1.0, max_departure_mps=0.2)
    for k in range(60):  # moving at 1 m/s east, the position agreeing, then the position stops
        t = 0.02 * k
        monitor.note_pair(t, np.array([min(t, 0.6), 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert monitor.departure_mps[0] == pytest.approx(-1.0 * (1.18 - 0.6) / 1.0, abs=0.03)
    assert not monitor.verdict().ok and "departs" in monitor.verdict().reason
    monitor.note_pair(0.5, np.zeros(3), np.zeros(3))  # a stamp that goes back restarts the window
    assert monitor.verdict().ok
    monitor.note_pair(0.52, np.zeros(3), np.full(3, math.nan))  # velocity unknown (a flow dropout): restart
    assert np.all(monitor.departure_mps == 0.0)


# ---------------------------------------------------------------------------------------------- detection
def test_detection_at_rest_tells_mocap_from_a_fused_estimate() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        assert classify_still_positions(rng.normal(0.0, 0.0015, (40, 3)) + np.array([1.0, 2.0, 0.0])).source == "mocap"
    for seed in range(1, 6):
        at_rest = estimate_errors(600, np.random.default_rng(seed)).pos_m[::10][:40]  # 0.8 s at 50 Hz
        assert classify_still_positions(at_rest).source == "autopilot_estimate"
        noisy = at_rest + rng.normal(0.0, 0.002, at_rest.shape)  # an estimate with some white noise on top
        assert classify_still_positions(noisy).source == "autopilot_estimate"
    assert classify_still_positions(np.zeros((40, 3))).source == "mocap"  # a noise-free sensor at rest
    assert classify_still_positions(rng.normal(0.0, 0.05, (40, 3))).source == "autopilot_estimate"  # GPS-like


def test_the_detector_waits_for_distinct_stamps_and_trusts_the_ardupilot_profile() -> None:
    detector = SourceDetector(SimpleNamespace(name="PX4"))
    rng = np.random.default_rng(3)
    for _ in range(100):  # a lockstep plant republishing its frozen t = 0 state: one sample
        detector.note(0.0, np.zeros(3))
    assert not detector.ready and detector.decide().source == "autopilot_estimate"  # too few: the safe side
    for k in range(1, 45):
        detector.note(0.02 * k, rng.normal(0.0, 0.0015, 3))
    assert detector.ready and detector.decide().source == "mocap"
    assert profile_source(SimpleNamespace(name="ArduCopter")) == "autopilot_estimate"
    assert SourceDetector(SimpleNamespace(name="ArduCopter")).ready
    assert profile_source(SimpleNamespace(name="PX4")) is None
    assert profile_source(SimpleNamespace(name="PX4", fused_local_position=True)) == "autopilot_estimate"


def test_mission_overrides_change_the_model() -> None:
    cfg = EstimationConfig.model_validate({"source": "autopilot_estimate", "velocity_noise_mps": 0.3,
                                           "nis_window": 40, "max_departure_mps": 0.4})
    model = measurement_model(cfg.source, cfg)
    assert model.ekf.r_vel_mps == 0.3 and model.ekf.r_pos_m == measurement_model("autopilot_estimate").ekf.r_pos_m
    assert model.monitor.window == 40 and model.monitor.max_departure_mps == 0.4
    with pytest.raises(ValueError):
        EstimationConfig.model_validate({"source": "gps"})
    with pytest.raises(ValueError):
        EstimationConfig.model_validate({"position_noise_m": 0.0})


def test_retune_keeps_the_state_and_changes_the_noise() -> None:
    ekf = DisturbanceEKF(MODEL, MOCAP_EKF)
    ekf.initialize(0.0, np.array([0.0, 0.0, 1.0]))
    ekf.update_position(0.02, np.array([0.0, 0.0, 1.0]))
    x, p = ekf.state_vector(), ekf.P
    ekf.retune(measurement_model("autopilot_estimate").ekf)
    np.testing.assert_array_equal(ekf.state_vector(), x)
    np.testing.assert_array_equal(ekf.P, p)
    r = ekf.update_position(0.04, np.array([0.02, 0.0, 1.0]))  # 2 cm off: within the estimate model's gate
    assert r.reason == "ok" and r.innovation is not None
