"""The extended-state EKF against a simulated vehicle: eq. 1 (dynamics_enu) with a known disturbance or model
mismatch, sensors with the noise and rates of mocap / flow velocity / IMU attitude, and a simple position
controller flying on the filter's own estimate (as the MPC will). Expected values come from the simulation's
truth or from physics (hover equilibrium), never from the filter.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from pydantic import ValidationError

from companion.control.closed_loop import rk4_step
from companion.estimation.ekf import DisturbanceEKF, EkfConfig, UpdateResult
from companion.estimation.health import MAX_GATED, InnovationMonitor
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel, dynamics_enu
from flightcore.frames import wrap_pi

SIGMA_POS_M = 0.002
SIGMA_VEL_MPS = 0.05
SIGMA_ATT_RAD = math.radians(0.5)
PHYSICS_DT_S = 0.002


def _quad(**overrides: object) -> VehicleModel:
    data: dict = {
        "name": "test_quad",
        "mass_kg": 1.55,
        "hover_thrust": 0.6,
        "roll": {"tau_s": 0.12, "gain": 1.0},
        "pitch": {"tau_s": 0.12, "gain": 1.0},
        "yaw": {"tau_s": 0.3, "gain": 1.0},
        "drag_lin_n_per_mps": (0.25, 0.25, 0.3),
        "limits": {"max_thrust_n": 25.0},
    }
    data.update(overrides)
    return VehicleModel.model_validate(data)


MODEL = _quad()

Ref = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray, float]]


def _hover_ref(t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    return np.array([0.0, 0.0, 1.0]), np.zeros(3), np.zeros(3), 0.3


def _command_from_force(force_enu_n: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, float]:
    """Attitude whose body z (``frames.matrix_from_euler_zyx`` column 3) points along the force, at the given yaw."""
    thrust = float(np.linalg.norm(force_enu_n))
    z = force_enu_n / thrust
    zx = math.cos(yaw_rad) * z[0] + math.sin(yaw_rad) * z[1]  # = sin(pitch) cos(roll)
    zy = -math.sin(yaw_rad) * z[0] + math.cos(yaw_rad) * z[1]  # = -sin(roll)
    return np.array([math.asin(-zy), math.atan2(zx, z[2]), yaw_rad]), thrust


@dataclass
class Flight:
    t_s: list[float] = field(default_factory=list)
    truth: list[np.ndarray] = field(default_factory=list)  # [p, v, att] with continuous yaw
    estimate: list[np.ndarray] = field(default_factory=list)
    dist_true_n: list[np.ndarray] = field(default_factory=list)
    results: list[tuple[float, str, UpdateResult]] = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.t_s), np.array(self.truth), np.array(self.estimate), np.array(self.dist_true_n)


def fly(
    ekf: DisturbanceEKF,
    truth_model: VehicleModel,
    duration_s: float,
    dist_true: Callable[[float], np.ndarray] = lambda t: np.zeros(3),
    ref: Ref = _hover_ref,
    seed: int = 0,
    tamper: Callable[[float, str, np.ndarray], np.ndarray | None] | None = None,
    stamp_jitter_s: float = 0.0,
) -> Flight:
    """Closed loop: truth integrated by RK4 at 500 Hz, position 100 Hz, attitude 100 Hz, velocity 50 Hz,
    control 50 Hz on the estimate. ``tamper`` may replace a measurement or drop it (return None)."""
    rng = np.random.default_rng(seed)
    x = np.zeros(9)
    x[:3], x[8] = ref(0.0)[0], ref(0.0)[3]
    hover_thrust_n = MODEL.mass_kg * GRAVITY_MPS2
    att_cmd, thrust = np.array([0.0, 0.0, x[8]]), hover_thrust_n
    ekf.initialize(0.0, x[:3] + rng.normal(0, SIGMA_POS_M, 3), att_rad=x[6:9])
    out = Flight()
    n_steps = round(duration_s / PHYSICS_DT_S)
    for k in range(n_steps + 1):
        t = k * PHYSICS_DT_S
        measured = []
        if k % 5 == 0 and k > 0:
            measured.append(("pos", x[:3] + rng.normal(0, SIGMA_POS_M, 3)))
            att = x[6:9] + rng.normal(0, SIGMA_ATT_RAD, 3)
            att[2] = wrap_pi(att[2])  # an IMU reports yaw in [-pi, pi)
            measured.append(("att", att))
        if k % 10 == 0 and k > 0:
            measured.append(("vel", x[3:6] + rng.normal(0, SIGMA_VEL_MPS, 3)))
        for kind, z in measured:
            if tamper is not None:
                z = tamper(t, kind, z)
                if z is None:
                    continue
            stamp = t + (rng.uniform(-stamp_jitter_s, stamp_jitter_s) if stamp_jitter_s else 0.0)
            update = {"pos": ekf.update_position, "vel": ekf.update_velocity, "att": ekf.update_attitude}[kind]
            out.results.append((t, kind, update(max(stamp, 0.0), z)))
        if k % 10 == 0:
            ekf.predict_to(t)
            p_ref, v_ref, a_ref, yaw_ref = ref(t)
            a_des = a_ref + 4.0 * (p_ref - ekf.pos_enu_m) + 3.0 * (v_ref - ekf.vel_enu_mps)
            force = MODEL.mass_kg * (a_des + np.array([0.0, 0.0, GRAVITY_MPS2])) + MODEL.drag * ekf.vel_enu_mps
            att_cmd, thrust = _command_from_force(force - ekf.dist_enu_n, float(wrap_pi(yaw_ref)))
            ekf.set_input(t, att_cmd, thrust)
            out.t_s.append(t)
            out.truth.append(x.copy())
            out.estimate.append(ekf.state_vector())
            out.dist_true_n.append(np.asarray(dist_true(t), dtype=float))
        # The autopilot turns the short way to a wrapped yaw setpoint, as PX4 does.
        cmd = att_cmd.copy()
        cmd[2] = x[8] + wrap_pi(cmd[2] - x[8])
        d = np.asarray(dist_true(t), dtype=float)

        x = rk4_step(truth_model, x, cmd, thrust, d, PHYSICS_DT_S)
    return out


def _assert_spd(p: np.ndarray) -> None:
    assert np.all(np.isfinite(p))
    np.testing.assert_allclose(p, p.T, rtol=0, atol=1e-15)
    np.linalg.cholesky(p)


def _moving_mean(a: np.ndarray, n: int) -> np.ndarray:
    """Mean over the last n rows (a 0.5 s window at the 50 Hz log), as a controller sees it over a horizon."""
    c = np.cumsum(np.vstack([np.zeros((1, a.shape[1])), a]), axis=0)
    return (c[n:] - c[:-n]) / n


# ------------------------------------------------------------------------------------------- disturbance
def test_constant_disturbance_force_converges_within_ten_percent() -> None:
    d_true = np.array([0.4, -0.3, 0.0])
    ekf = DisturbanceEKF(MODEL)
    flight = fly(ekf, MODEL, 5.0, dist_true=lambda t: d_true, seed=1)
    t, _, est, _ = flight.arrays()
    err = np.linalg.norm(est[:, 9:12] - d_true, axis=1) / np.linalg.norm(d_true)
    assert err[t >= 0.5].max() > 0.1 or err[t < 0.5].max() > 0.1  # it had to converge from zero
    settled = t >= 3.0
    assert err[settled].max() < 0.2  # every sample
    smoothed = np.linalg.norm(_moving_mean(est[:, 9:12], 25) - d_true, axis=1) / np.linalg.norm(d_true)
    assert smoothed[t[24:] >= 3.0].max() < 0.1
    _assert_spd(ekf.P)


def test_mass_mismatch_appears_as_vertical_disturbance_of_the_right_size() -> None:
    """True vehicle 10 % heavier than the model: hovering needs m_true g, so d_z -> -(m_true - m) g."""
    truth = _quad(mass_kg=MODEL.mass_kg * 1.1)
    expected = np.array([0.0, 0.0, -(truth.mass_kg - MODEL.mass_kg) * GRAVITY_MPS2])
    ekf = DisturbanceEKF(MODEL)
    flight = fly(ekf, truth, 5.0, seed=2)
    t, x, est, _ = flight.arrays()
    mean_d = est[t >= 3.0, 9:12].mean(axis=0)
    assert mean_d[2] < 0.0
    assert abs(mean_d[2] - expected[2]) < 0.1 * abs(expected[2])
    assert np.linalg.norm(mean_d[:2]) < 0.1 * abs(expected[2])
    assert np.abs(x[t >= 3.0, 2] - 1.0).max() < 0.02  # the loop, fed the estimate, holds altitude


def test_disturbance_step_is_followed_within_a_few_seconds() -> None:
    step = np.array([0.3, -0.2, 0.1])
    ekf = DisturbanceEKF(MODEL)
    flight = fly(ekf, MODEL, 7.0, dist_true=lambda t: step if t >= 2.0 else np.zeros(3), seed=3)
    t, _, est, _ = flight.arrays()
    smoothed = np.linalg.norm(_moving_mean(est[:, 9:12], 25) - step, axis=1) / np.linalg.norm(step)
    t_s = t[24:]
    assert smoothed[(t_s > 2.0) & (t_s < 2.5)].min() > 0.3  # not instantaneous: it is a filter
    assert smoothed[t_s >= 5.5].max() < 0.1  # within 3.5 s


# ------------------------------------------------------------------------------------------- tracking
def _circle(t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    w, r = 1.2, 1.0
    p = np.array([r * math.cos(w * t_s), r * math.sin(w * t_s), 1.0 + 0.3 * math.sin(0.8 * t_s)])
    v = np.array([-r * w * math.sin(w * t_s), r * w * math.cos(w * t_s), 0.24 * math.cos(0.8 * t_s)])
    a = np.array([-r * w * w * math.cos(w * t_s), -r * w * w * math.sin(w * t_s), -0.192 * math.sin(0.8 * t_s)])
    return p, v, a, 0.5 * t_s


@pytest.mark.parametrize(
    "truth",
    [MODEL, _quad(mass_kg=1.6, roll={"tau_s": 0.09, "gain": 1.0}, pitch={"tau_s": 0.09, "gain": 1.0})],
    ids=["exact_model", "mismatched_model"],
)
def test_tracks_a_moving_trajectory_better_than_the_sensors(truth: VehicleModel) -> None:
    ekf = DisturbanceEKF(MODEL)
    flight = fly(ekf, truth, 6.0, dist_true=lambda t: np.array([0.2, 0.1, 0.0]), ref=_circle, seed=4)
    t, x, est, _ = flight.arrays()
    after = t >= 2.0
    assert np.ptp(x[after, 0]) > 1.5  # it really flew the circle
    pos_rms = np.sqrt(np.mean((est[after, 0:3] - x[after, 0:3]) ** 2, axis=0))
    vel_rms = np.sqrt(np.mean((est[after, 3:6] - x[after, 3:6]) ** 2, axis=0))
    att_rms = np.sqrt(np.mean((est[after, 6:9] - x[after, 6:9]) ** 2, axis=0))
    assert np.all(pos_rms < 0.6 * SIGMA_POS_M)
    assert np.all(vel_rms < 0.5 * SIGMA_VEL_MPS)
    assert np.all(att_rms < SIGMA_ATT_RAD)
    assert ekf.counters.resets == 0
    assert ekf.counters.rejected <= 0.01 * ekf.counters.accepted


# ------------------------------------------------------------------------------------------- robustness
def test_position_outlier_is_gated_and_counted() -> None:
    ekf = DisturbanceEKF(MODEL)
    jump_t = 2.0

    def tamper(t: float, kind: str, z: np.ndarray) -> np.ndarray:
        return z + np.array([1.0, 0.0, 0.0]) if kind == "pos" and abs(t - jump_t) < 1e-9 else z

    flight = fly(ekf, MODEL, 3.0, tamper=tamper, seed=5)
    hits = [r for (t, kind, r) in flight.results if kind == "pos" and abs(t - jump_t) < 1e-9]
    assert len(hits) == 1
    assert not hits[0].accepted and hits[0].reason == "gated" and hits[0].nis > ekf.cfg.gate_nis
    others = [r for (t, kind, r) in flight.results if not (kind == "pos" and abs(t - jump_t) < 1e-9)]
    assert ekf.counters.rejected == 1 + sum(not r.accepted for r in others)
    _, x, est, _ = flight.arrays()
    assert np.abs(est[:, 0] - x[:, 0]).max() < 0.005  # the estimate never followed the jump


def test_persistent_position_offset_resets_the_position_block() -> None:
    """A mocap re-origin is not an outlier: after max_consecutive_rejects the filter believes it."""
    ekf = DisturbanceEKF(MODEL)
    offset = np.array([0.0, 0.5, 0.0])

    def tamper(t: float, kind: str, z: np.ndarray) -> np.ndarray:
        return z + offset if kind == "pos" and t >= 1.5 else z

    flight = fly(ekf, MODEL, 3.0, tamper=tamper, seed=6)
    reasons = [r.reason for (t, kind, r) in flight.results if kind == "pos" and t >= 1.5]
    n = ekf.cfg.max_consecutive_rejects
    assert reasons[: n - 1] == ["gated"] * (n - 1) and reasons[n - 1] == "reset"
    assert ekf.counters.resets == 1
    _, x, est, _ = flight.arrays()
    np.testing.assert_allclose(est[-1, 0:3], x[-1, 0:3] + offset, atol=0.01)
    assert np.all(np.isfinite(est))


def test_yaw_crossing_pi_does_not_jump_the_state() -> None:
    def spin(t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        return np.array([0.0, 0.0, 1.0]), np.zeros(3), np.zeros(3), 2.6 + 0.4 * t_s  # crosses pi at t ~ 1.35 s

    ekf = DisturbanceEKF(MODEL)
    flight = fly(ekf, MODEL, 3.0, ref=spin, seed=7)
    _, x, est, _ = flight.arrays()
    assert x[-1, 8] > math.pi + 0.2  # the truth went past pi (measured yaw wrapped to about -pi)
    att_results = [r for (_, kind, r) in flight.results if kind == "att"]
    assert all(r.accepted for r in att_results)
    assert np.abs(np.diff(est[:, 8])).max() < 0.05  # continuous: no 2 pi jump
    assert np.abs(est[:, 8] - x[:, 8]).max() < 0.02
    assert est[-1, 8] > math.pi  # the state is not wrapped
    assert ekf.yaw_wrapped_rad == pytest.approx(float(wrap_pi(est[-1, 8])))


def test_irregular_stamps_and_an_outage_keep_it_stable() -> None:
    ekf = DisturbanceEKF(MODEL)
    out_from, out_to = 2.0, 2.6
    std_log: list[tuple[float, float]] = []

    def tamper(t: float, kind: str, z: np.ndarray) -> np.ndarray | None:
        if out_from <= t < out_to:
            std_log.append((t, float(ekf.std[0])))
            return None  # every sensor silent
        return z

    d_true = np.array([0.2, 0.2, -0.1])
    flight = fly(ekf, MODEL, 4.0, dist_true=lambda t: d_true, tamper=tamper, stamp_jitter_s=0.0015, seed=8)
    t, x, est, _ = flight.arrays()
    assert np.all(np.isfinite(est))
    # Covariance grows while nothing arrives, and shrinks back once measurements return.
    assert std_log[-1][1] > 5 * std_log[0][1]
    assert ekf.std[0] < 0.5 * std_log[-1][1]
    err = np.linalg.norm(est[:, 0:3] - x[:, 0:3], axis=1)
    assert err[(t > 1.0) & (t < out_from)].max() < 0.004
    assert err[t > out_to + 0.5].max() < 0.004
    assert np.linalg.norm(est[-1, 9:12] - d_true) < 0.2 * np.linalg.norm(d_true)
    _assert_spd(ekf.P)
    assert ekf.counters.late_refiltered > 0  # the jittered stamps arrive out of order
    assert ekf.counters.late_dropped == 0


# ------------------------------------------------------------------------------------------- late messages
def _open_loop_stream(seed: int, duration_s: float = 1.5) -> tuple[list, list]:
    """Truth from a fixed command schedule; returns the inputs and the measurements, each time-stamped."""
    rng = np.random.default_rng(seed)
    x = np.zeros(9)
    x[2] = 1.0
    d = np.array([0.1, -0.1, 0.05])
    inputs, meas = [], []
    for k in range(round(duration_s / PHYSICS_DT_S) + 1):
        t = k * PHYSICS_DT_S
        if k % 10 == 0:
            cmd = np.array([0.05 * math.sin(3 * t), 0.05 * math.cos(2 * t), 0.2 * t])
            thrust = MODEL.mass_kg * GRAVITY_MPS2 * (1.0 + 0.05 * math.sin(t))
            inputs.append((t, cmd, thrust))
        if k % 5 == 0 and k > 0:
            meas.append((t, "pos", x[:3] + rng.normal(0, SIGMA_POS_M, 3)))
            meas.append((t, "att", x[6:9] + rng.normal(0, SIGMA_ATT_RAD, 3)))
        if k % 10 == 0 and k > 0:
            meas.append((t, "vel", x[3:6] + rng.normal(0, SIGMA_VEL_MPS, 3)))
        x = x + PHYSICS_DT_S * dynamics_enu(MODEL, x, cmd, thrust, d)
    return inputs, meas


def _feed(ekf: DisturbanceEKF, events: list[tuple[float, str, object]]) -> list[UpdateResult]:
    results = []
    for t, kind, value in events:
        if kind == "input":
            cmd, thrust = value  # type: ignore[misc]
            ekf.set_input(t, cmd, thrust)
        else:
            update = {"pos": ekf.update_position, "vel": ekf.update_velocity, "att": ekf.update_attitude}[kind]
            results.append(update(t, value))
    return results


def test_late_messages_are_refiltered_exactly() -> None:
    """Positions delivered 30 ms late (after newer attitudes and commands) give the same estimate as in order."""
    inputs, meas = _open_loop_stream(seed=9)
    timeline = sorted(
        [(t, "input", (c, th)) for t, c, th in inputs] + list(meas), key=lambda e: (e[0], e[1] != "input")
    )
    in_order = DisturbanceEKF(MODEL)
    in_order.initialize(0.0, np.array([0.0, 0.0, 1.0]))
    _feed(in_order, timeline)

    delay_s = 0.03
    arrivals = [(t + (delay_s if kind == "pos" else 0.0), i, (t, kind, v)) for i, (t, kind, v) in enumerate(timeline)]
    delivered = [e for _, _, e in sorted(arrivals, key=lambda a: (a[0], a[1]))]
    late = DisturbanceEKF(MODEL)
    late.initialize(0.0, np.array([0.0, 0.0, 1.0]))
    _feed(late, delivered)
    late.predict_to(in_order.t_s)

    assert late.counters.late_refiltered > 50 and late.counters.late_dropped == 0
    assert late.t_s == pytest.approx(in_order.t_s)
    np.testing.assert_allclose(late.state_vector(), in_order.state_vector(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(late.P, in_order.P, rtol=0, atol=1e-12)
    assert late.counters.accepted == in_order.counters.accepted


def test_too_late_messages_are_dropped_and_counted() -> None:
    inputs, meas = _open_loop_stream(seed=10, duration_s=1.0)
    ekf = DisturbanceEKF(MODEL)
    ekf.initialize(0.0, np.array([0.0, 0.0, 1.0]))
    for t, cmd, thrust in inputs:
        ekf.predict_to(t)
        ekf.set_input(t, cmd, thrust)
    assert ekf.t_s == pytest.approx(inputs[-1][0])
    before = ekf.state_vector()
    stale_t, _, stale_z = meas[0]  # 10 ms stamp, now ~1 s old
    result = ekf.update_position(stale_t, stale_z)
    assert result == UpdateResult(False, -1.0, "late-dropped")
    assert ekf.counters.late_dropped == 1
    np.testing.assert_array_equal(ekf.state_vector(), before)


def test_future_input_is_queued_and_a_late_one_refiltered() -> None:
    """A setpoint that takes effect after the computation delay must not move the filter clock ahead; one
    reported after newer measurements is re-filtered. Both must equal applying it exactly on time."""
    z = np.array([0.0, 0.0, 1.0])
    cmd, thrust = np.array([0.1, 0.0, 0.0]), 16.0
    filters = {name: DisturbanceEKF(MODEL) for name in ("on_time", "queued", "late")}
    for f in filters.values():
        f.initialize(0.0, z)
        f.update_position(0.01, z)

    on_time = filters["on_time"]
    on_time.update_position(0.02, z)
    on_time.predict_to(0.025)
    on_time.set_input(0.025, cmd, thrust)
    on_time.update_position(0.03, z)

    queued = filters["queued"]
    queued.set_input(0.025, cmd, thrust)  # stamped in the future
    assert queued.t_s == pytest.approx(0.01)
    queued.update_position(0.02, z)
    queued.update_position(0.03, z)

    late = filters["late"]
    late.update_position(0.02, z)
    late.update_position(0.03, z)
    assert late.set_input(0.025, cmd, thrust)
    assert late.counters.late_refiltered == 1

    for f in filters.values():
        f.predict_to(0.2)
    for name in ("queued", "late"):
        np.testing.assert_allclose(filters[name].state_vector(), on_time.state_vector(), rtol=0, atol=1e-12)
    assert on_time.att_rad[0] > 0.05  # the roll command did take effect


# ------------------------------------------------------------------------------------------- bad input
def test_non_finite_inputs_are_rejected_and_counted() -> None:
    ekf = DisturbanceEKF(MODEL)
    ekf.initialize(0.0, np.array([0.0, 0.0, 1.0]))
    ekf.update_position(0.01, np.array([0.0, 0.0, 1.0]))
    before, p_before = ekf.state_vector(), ekf.P
    nan, inf = float("nan"), float("inf")
    results = [
        ekf.update_position(0.02, np.array([nan, 0.0, 1.0])),
        ekf.update_velocity(0.02, np.array([0.0, inf, 0.0])),
        ekf.update_attitude(0.02, np.array([0.0, 0.0, nan])),
        ekf.update_position(nan, np.array([0.0, 0.0, 1.0])),
    ]
    assert all(r == UpdateResult(False, -1.0, "non-finite") for r in results)
    assert ekf.set_input(0.02, np.array([0.0, nan, 0.0]), 15.0) is False
    assert ekf.set_input(0.02, np.zeros(3), inf) is False
    ekf.predict_to(nan)
    assert ekf.counters.nonfinite == 7
    np.testing.assert_array_equal(ekf.state_vector(), before)
    np.testing.assert_array_equal(ekf.P, p_before)
    ekf.predict_to(0.5)
    assert np.all(np.isfinite(ekf.state_vector())) and np.all(np.isfinite(ekf.P))


def test_bad_shapes_and_config_are_clear_errors() -> None:
    ekf = DisturbanceEKF(MODEL)
    with pytest.raises(ValueError, match="pos_enu_m"):
        ekf.update_position(0.0, np.zeros(2))
    with pytest.raises(ValueError, match="att_cmd_rad"):
        ekf.set_input(0.0, np.zeros(4), 10.0)
    with pytest.raises(ValueError, match="vel_enu_mps"):
        ekf.initialize(0.0, np.zeros(3), vel_enu_mps=np.array([0.0, math.nan, 0.0]))
    with pytest.raises(ValidationError, match="r_pos_m"):
        EkfConfig(r_pos_m=-0.001)
    with pytest.raises(ValidationError, match="q_dist_n_per_sqrt_s"):
        EkfConfig(q_dist_n_per_sqrt_s=math.nan)
    with pytest.raises(ValidationError, match="gate_nis"):
        EkfConfig(gate_nis=math.inf)
    with pytest.raises(ValidationError, match="not_a_field"):
        EkfConfig(not_a_field=1.0)  # type: ignore[call-arg]


# ------------------------------------------------------------------------------------------- lifecycle
def test_first_position_initialises_and_reset_recovers() -> None:
    ekf = DisturbanceEKF(MODEL)
    assert not ekf.initialized
    assert ekf.update_attitude(0.0, np.zeros(3)).reason == "not-initialized"
    assert ekf.update_position(0.0, np.array([1.0, 2.0, 3.0])).reason == "initialized"
    assert ekf.initialized
    np.testing.assert_array_equal(ekf.pos_enu_m, [1.0, 2.0, 3.0])
    for k in range(1, 100):
        ekf.update_position(0.01 * k, np.array([1.0, 2.0, 3.0]))
    p0_pos_var = ekf.cfg.init_std_pos_m**2
    assert ekf.P[0, 0] < p0_pos_var
    ekf.reset(pos_enu_m=np.array([5.0, 5.0, 5.0]))
    assert ekf.counters.resets == 1
    np.testing.assert_array_equal(ekf.pos_enu_m, [5.0, 5.0, 5.0])
    np.testing.assert_array_equal(ekf.dist_enu_n, np.zeros(3))
    assert ekf.P[0, 0] == pytest.approx(p0_pos_var)
    assert ekf.t_s == pytest.approx(0.99)


def test_long_silence_needs_a_fresh_start() -> None:
    ekf = DisturbanceEKF(MODEL)
    ekf.initialize(0.0, np.array([0.0, 0.0, 1.0]))
    result = ekf.update_position(ekf.cfg.max_gap_s + 1.0, np.array([3.0, 0.0, 1.0]))
    assert result.reason == "initialized" and ekf.initialized
    assert ekf.counters.resets == 1
    np.testing.assert_array_equal(ekf.pos_enu_m, [3.0, 0.0, 1.0])
    # A controller keeps predicting in small steps, but no sensor speaks: that is silence too.
    t0 = ekf.t_s
    t = t0
    while t < t0 + ekf.cfg.max_gap_s - 0.05:
        t += 0.02
        ekf.predict_to(t)
        assert ekf.initialized
    ekf.predict_to(t0 + ekf.cfg.max_gap_s + 0.05)
    assert not ekf.initialized and ekf.counters.resets == 2
    assert ekf.update_velocity(ekf.t_s + 0.01, np.zeros(3)).reason == "not-initialized"
    assert np.all(np.isfinite(ekf.state_vector()))


def test_reset_disturbance_forgets_the_ground_reaction() -> None:
    """On the ground with idle thrust commanded, d absorbs the ground's support; take-off must not keep it."""
    ekf = DisturbanceEKF(MODEL)
    ekf.initialize(0.0, np.zeros(3))
    for k in range(1, 301):  # 3 s sitting still, thrust 1 N commanded
        t = 0.01 * k
        ekf.set_input(t, np.zeros(3), 1.0)
        ekf.update_position(t, np.zeros(3))
        ekf.update_velocity(t, np.zeros(3))
        ekf.update_attitude(t, np.zeros(3))
    support_n = MODEL.mass_kg * GRAVITY_MPS2 - 1.0
    assert ekf.dist_enu_n[2] == pytest.approx(support_n, rel=0.05)
    ekf.reset_disturbance()
    np.testing.assert_array_equal(ekf.dist_enu_n, np.zeros(3))
    assert ekf.std[11] == pytest.approx(ekf.cfg.init_std_dist_n)
    np.testing.assert_array_equal(ekf.P[9:12, 0:9], 0.0)
    _assert_spd(ekf.P)


# ------------------------------------------------------------------------------------------- divergence
def _monitor_over(flight: Flight, after_s: float = 0.0) -> tuple[InnovationMonitor, list[bool]]:
    monitor, verdicts = InnovationMonitor(), []
    for t, kind, r in flight.results:
        if kind == "pos" and t >= after_s:
            monitor.note(r.nis, r.reason)
            verdicts.append(monitor.verdict().ok)
    return monitor, verdicts


def test_innovation_monitor_never_flags_a_consistent_flight() -> None:
    flight = fly(DisturbanceEKF(MODEL), _quad(mass_kg=1.7), 8.0, dist_true=lambda t: np.array([0.3, -0.2, 0.0]),
                 ref=_circle, seed=11)
    monitor, verdicts = _monitor_over(flight, after_s=0.5)
    assert all(verdicts), "model mismatch and a disturbance are what the filter is for, not divergence"
    assert monitor.mean_nis < 6.0


def test_divergence_is_detected_before_the_block_reinit_and_reset_keeps_the_given_disturbance() -> None:
    """A mocap re-origin by 0.3 m: flagged after MAX_GATED refusals (the EKF alone would wait 25), then the
    reset at the latest measurement with a remembered disturbance brings the innovations back in the gate."""
    ekf = DisturbanceEKF(MODEL)
    offset = np.array([0.3, 0.0, 0.0])
    flight = fly(ekf, MODEL, 2.0, tamper=lambda t, kind, z: z + offset if kind == "pos" and t >= 1.5 else z, seed=3)
    _, verdicts = _monitor_over(flight)
    jumped = [ok for (t, kind, _), ok in zip([r for r in flight.results if r[1] == "pos"], verdicts, strict=True)
              if t >= 1.5]
    assert all(jumped[: MAX_GATED - 1]) and not jumped[MAX_GATED - 1]
    assert ekf.cfg.max_consecutive_rejects > MAX_GATED
    # what the app does on that verdict (companion.flight.estimate.StateEstimate.reset): latest measurements, sane d
    t_last, _, _ = flight.results[-1]
    last_pos = flight.truth[-1][:3] + offset
    resets = ekf.counters.resets
    ekf.reset(t_last, last_pos, flight.truth[-1][3:6], flight.truth[-1][6:9], dist_enu_n=np.array([0.1, 0.0, -0.2]))
    assert ekf.counters.resets == resets + 1
    np.testing.assert_allclose(ekf.dist_enu_n, [0.1, 0.0, -0.2])
    np.testing.assert_allclose(ekf.pos_enu_m, last_pos)
    assert ekf.update_position(t_last + 0.01, last_pos).reason == "ok"
    with pytest.raises(ValueError, match="dist_enu_n"):
        ekf.reset(dist_enu_n=np.array([math.nan, 0.0, 0.0]))


def _bang_bang_through_a_lag(cfg: EkfConfig, lag_s: float = 0.04, seed: int = 5) -> tuple[DisturbanceEKF, list[bool]]:
    """An agile NMPC's 20 Hz bang-bang (full thrust, +-0.7 rad pitch, as on the polygon's 109 ms ramps) flown by
    a vehicle whose motors and attitude loop follow every command through a first-order ``lag_s``, which
    eq. 1 does not have. Returns the filter and the innovation monitor's verdict at each position update."""
    rng = np.random.default_rng(seed)
    hover = np.array([0.0, 0.0, 0.0, MODEL.mass_kg * GRAVITY_MPS2])
    plan = [(1.0, hover), (1.05, np.array([0.0, 0.7, 0.0, 25.0])), (1.15, np.array([0.0, -0.7, 0.0, 25.0])),
            (1.25, np.array([0.0, 0.2, 0.0, 12.0])), (1.35, hover)]
    ekf, monitor, verdicts = DisturbanceEKF(MODEL, cfg), InnovationMonitor(), []
    x = np.zeros(9)
    x[2] = 1.0
    ekf.initialize(0.0, x[:3], att_rad=x[6:9])
    u_cmd, u_real = hover.copy(), hover.copy()
    for k in range(round(2.5 / PHYSICS_DT_S) + 1):
        t = k * PHYSICS_DT_S
        if k % 25 == 0:  # 20 Hz control
            u_cmd = next((u for t_on, u in reversed(plan) if t >= t_on - 1e-9), hover)
            ekf.set_input(t, u_cmd[:3], float(u_cmd[3]))
        if k % 5 == 0 and k > 0:
            r = ekf.update_position(t, x[:3] + rng.normal(0, SIGMA_POS_M, 3))
            ekf.update_attitude(t, x[6:9] + rng.normal(0, SIGMA_ATT_RAD, 3))
            monitor.note(r.nis, r.reason)
            verdicts.append(monitor.verdict().ok)
        if k % 10 == 0 and k > 0:
            ekf.update_velocity(t, x[3:6] + rng.normal(0, SIGMA_VEL_MPS, 3))
        u_real += (u_cmd - u_real) * (1.0 - math.exp(-PHYSICS_DT_S / lag_s))
        x = rk4_step(MODEL, x, u_real[:3], float(u_real[3]), np.zeros(3), PHYSICS_DT_S)
    return ekf, verdicts


def test_a_bang_bang_manoeuvre_through_a_lagging_vehicle_is_not_divergence() -> None:
    """Commands acting 40 ms late: with the input-lag uncertainty the filter stays consistent (no gate storm,
    no divergence flag, no block re-init); taking commands as exact (``input_lag_s=0``) gates every sensor out
    after the first full-thrust step and the monitor calls it divergence: the shipped polygon_agile and
    waypoint missions were abandoned for it."""
    ekf, verdicts = _bang_bang_through_a_lag(EkfConfig())
    assert all(verdicts)
    assert ekf.counters.resets == 0 and ekf.counters.rejected <= 2
    exact, verdicts = _bang_bang_through_a_lag(EkfConfig(input_lag_s=0.0))
    assert exact.counters.rejected > 10
    assert not all(verdicts)


def test_a_command_step_widens_the_covariance_for_a_few_lags_only() -> None:
    """A thrust step of s N leaves a velocity error of at most s * lag / m behind a lagging vehicle: the variance
    it adds reaches that size, grows with the step's square and has stopped growing after ~10 lags."""

    def vel_var(step_n: float, wait_s: float) -> float:
        ekf = DisturbanceEKF(MODEL)
        ekf.initialize(0.0, np.zeros(3), vel_enu_mps=np.zeros(3))
        ekf.set_input(0.0, np.zeros(3), MODEL.mass_kg * GRAVITY_MPS2)
        ekf.predict_to(0.2)
        ekf.set_input(0.2, np.zeros(3), MODEL.mass_kg * GRAVITY_MPS2 + step_n)
        ekf.predict_to(0.2 + wait_s)
        return float(ekf.P[5, 5])

    def added_std(step_n: float, wait_s: float) -> float:
        return math.sqrt(vel_var(step_n, wait_s) - vel_var(0.0, wait_s))

    lag_s = EkfConfig().input_lag_s
    expected = 8.0 * lag_s / MODEL.mass_kg
    assert added_std(8.0, 0.5) == pytest.approx(expected, rel=0.1)
    assert added_std(8.0, 0.5) == pytest.approx(8.0 * added_std(1.0, 0.5), rel=0.02)
    assert added_std(8.0, 0.6) <= added_std(8.0, 0.5)  # only the drag's damping acts on it now


def _kernel_sets(model: VehicleModel) -> dict[str, dict]:
    """The filter's kernels as it flies them (native when there is a compiler) and in CasADi's VM."""
    from companion.estimation import ekf as ekf_mod

    vm = [ekf_mod._predict_expr(model), *(ekf_mod._update_expr(kind) for kind in ("pos", "vel", "att"))]
    return {"flown": ekf_mod._kernels(model), "vm": {fn.name(): fn for fn in vm}}


@pytest.mark.parametrize("which", ["flown", "vm"])
def test_compiled_predict_and_update_are_filterpys_steps(which: str) -> None:
    """The one-call prediction (x, F P F^T + Q with the input-lag term) and Joseph update agree, to rounding,
    with what filterpy computed in numpy from eq. 1's RK4 Jacobians (the filter's reference before)."""
    from filterpy.kalman import ExtendedKalmanFilter

    from companion.estimation.ekf import _ExtendedStateKF
    from companion.model import symbolic

    model = _quad()
    kf = _ExtendedStateKF(_kernel_sets(model)[which])
    jac = symbolic.NumericFunction(symbolic.dense(symbolic.rk4_jacobians(model, dt_s=None)))
    rng = np.random.default_rng(4)
    for _ in range(20):
        x = np.concatenate([rng.normal(0, 1, 6), rng.normal(0, 0.3, 3), rng.normal(0, 2, 3)])
        root = rng.normal(0, 0.1, (12, 12))
        p_mat = root @ root.T + 1e-4 * np.eye(12)
        u = np.array([*rng.normal(0, 0.2, 3), 15.0 + rng.normal()])
        dt, q_density, in_density = 0.005 * rng.uniform(0.2, 1.0), rng.uniform(1e-6, 1e-2, 12), rng.uniform(0, 1, 4)
        x_next, a_mat, b_mat, e_mat = jac(x[:9], u, x[9:], dt)
        f_mat = np.eye(12)
        f_mat[:9, :9], f_mat[:9, 9:] = a_mat, e_mat
        q_mat = np.diag(q_density * dt)
        q_mat[:9, :9] += (b_mat * in_density) @ b_mat.T / dt
        kf.x, kf.P = x.copy(), p_mat.copy()
        kf.predict_step(u, dt, q_density, in_density)
        np.testing.assert_allclose(kf.x, np.concatenate([x_next, x[9:]]), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(kf.P, f_mat @ p_mat @ f_mat.T + q_mat, rtol=1e-11, atol=1e-14)

        for kind, sl in (("pos", slice(0, 3)), ("vel", slice(3, 6)), ("att", slice(6, 9))):
            ref = ExtendedKalmanFilter(dim_x=12, dim_z=3)
            ref.x, ref.P = x.copy(), p_mat.copy()
            h_mat = np.zeros((3, 12))
            h_mat[:, sl] = np.eye(3)
            r_var = rng.uniform(1e-6, 1e-2, 3)
            z = x[sl] + rng.normal(0, 0.05, 3)
            s_mat = p_mat[sl, sl] + np.diag(r_var)
            ref.update(z, lambda _x, h=h_mat: h, lambda x_, s=sl: x_[s], R=np.diag(r_var))
            kf.x, kf.P = x.copy(), p_mat.copy()
            nis, x_post, p_post = kf.update_block(kind, z - x[sl], r_var)
            assert nis == pytest.approx(float((z - x[sl]) @ np.linalg.solve(s_mat, z - x[sl])), rel=1e-11)
            np.testing.assert_allclose(x_post, ref.x, rtol=1e-11, atol=1e-13)
            np.testing.assert_allclose(p_post, 0.5 * (ref.P + ref.P.T), rtol=1e-9, atol=1e-14)
