"""The EKF on a delayed link, with exact delays: measurements arrive a downlink delay after they were sampled
and a command acts an uplink delay after it was computed (what the plant's ``latency`` fault does, and what
any radio link does). The truth is eq. 1 (``dynamics_enu``) at 500 Hz; a position controller flies a moving
circle on the filter's estimate. Expected values come from the simulation's truth and from chi-square
statistics, never from the filter.

The companion's real-time loop (companion/flight/) does what ``_fly(..., stamped_when_acting=True)`` does:
the clock is the autopilot's (companion/estimation/clock.py, not the newest stamp), inputs are stamped when
they act, the plan starts from ``DisturbanceEKF.predicted`` at that instant. The other variant is what it did
before: the newest stamp as the clock, commands stamped when computed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from companion.control.closed_loop import rk4_step
from companion.estimation.ekf import DisturbanceEKF, EkfConfig
from companion.estimation.health import InnovationMonitor
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel
from flightcore.frames import wrap_pi

SIGMA_POS_M = 0.002
SIGMA_VEL_MPS = 0.05
SIGMA_ATT_RAD = math.radians(0.5)
PHYSICS_DT_S = 0.002
FLIGHT_EKF = EkfConfig(q_dist_n_per_sqrt_s=0.3)  # the companion's in-flight tuning (MOCAP_EKF)

MODEL = VehicleModel.model_validate({
    "name": "test_quad", "mass_kg": 1.55, "hover_thrust": 0.6,
    "roll": {"tau_s": 0.12, "gain": 1.0}, "pitch": {"tau_s": 0.12, "gain": 1.0}, "yaw": {"tau_s": 0.3, "gain": 1.0},
    "drag_lin_n_per_mps": (0.25, 0.25, 0.3), "limits": {"max_thrust_n": 25.0},
})


def _circle(t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radius 1 m at 0.6 rad/s (0.6 m/s, 0.36 m/s^2: faster than the paper's Lissajous (1)), and z waves."""
    w = 0.6
    p = np.array([math.cos(w * t_s), math.sin(w * t_s), 1.0 + 0.2 * math.sin(2 * w * t_s)])
    v = np.array([-w * math.sin(w * t_s), w * math.cos(w * t_s), 0.4 * w * math.cos(2 * w * t_s)])
    a = np.array([-w * w * math.cos(w * t_s), -w * w * math.sin(w * t_s), -0.8 * w * w * math.sin(2 * w * t_s)])
    return p, v, a


def _command(pos: np.ndarray, vel: np.ndarray, dist: np.ndarray, t_s: float) -> tuple[np.ndarray, float]:
    """A stiff PD position loop with feed-forward (stiff like the MPC: its margin does not cover 64 ms of delay
    it does not know about, as the LMPC's did not), yaw 0, as attitude + thrust."""
    p_ref, v_ref, a_ref = _circle(t_s)
    a_des = a_ref + 25.0 * (p_ref - pos) + 8.0 * (v_ref - vel)
    force = MODEL.mass_kg * (a_des + np.array([0.0, 0.0, GRAVITY_MPS2])) + MODEL.drag * vel - dist
    thrust = float(np.linalg.norm(force))
    z = force / thrust
    return np.array([math.asin(-z[1]), math.atan2(z[0], z[2]), 0.0]), thrust


@dataclass
class Result:
    pos_err_m: np.ndarray  # |p_true - p_ref| at the control instants after the first second
    est_err_m: np.ndarray  # |p_est - p_true| at the control instants (estimate at the true instant)
    nis: np.ndarray  # NIS of the accepted position updates
    divergence_flags: int  # control instants the innovation monitor flagged (companion: an EKF reset)


def _fly(
    up_s: float,
    down_s: float,
    stamped_when_acting: bool,
    duration_s: float = 6.0,
    seed: int = 3,
    cfg: EkfConfig = FLIGHT_EKF,
) -> Result:
    rng = np.random.default_rng(seed)
    ekf = DisturbanceEKF(MODEL, cfg)
    monitor = InnovationMonitor()
    x = np.zeros(9)
    x[:3], x[3:6] = _circle(0.0)[:2]
    ekf.initialize(0.0, x[:3], vel_enu_mps=x[3:6], att_rad=x[6:9])
    hover = (np.zeros(3), MODEL.mass_kg * GRAVITY_MPS2)
    acting: list[tuple[float, np.ndarray, float]] = [(0.0, *hover)]  # (t when it acts on the vehicle, cmd, thrust)
    in_flight: list[tuple[float, str, np.ndarray]] = []  # (arrival, kind, z) with the sample stamp in kind
    newest_stamp_s = 0.0
    pos_err, est_err, nis = [], [], []
    flags = 0
    d_true = np.array([0.2, -0.1, 0.3])
    for k in range(round(duration_s / PHYSICS_DT_S) + 1):
        t = k * PHYSICS_DT_S
        if k % 5 == 0 and k > 0:  # mocap and attitude at 100 Hz, flow velocity at 50 Hz, sampled now
            in_flight.append((t + down_s, f"pos@{t}", x[:3] + rng.normal(0, SIGMA_POS_M, 3)))
            att = x[6:9] + rng.normal(0, SIGMA_ATT_RAD, 3)
            att[2] = wrap_pi(att[2])
            in_flight.append((t + down_s, f"att@{t}", att))
        if k % 10 == 0 and k > 0:
            in_flight.append((t + down_s, f"vel@{t}", x[3:6] + rng.normal(0, SIGMA_VEL_MPS, 3)))
        while in_flight and in_flight[0][0] <= t + 1e-9:
            _, tag, z = in_flight.pop(0)
            kind, stamp = tag.split("@")
            stamp_s = float(stamp)
            newest_stamp_s = max(newest_stamp_s, stamp_s)
            r = {"pos": ekf.update_position, "vel": ekf.update_velocity, "att": ekf.update_attitude}[kind](stamp_s, z)
            if kind == "pos":
                monitor.note(r.nis, r.reason)
                if r.reason == "ok":
                    nis.append(r.nis)
        if k % 10 == 0:  # control at 50 Hz
            if stamped_when_acting:  # the autopilot's clock is known (TIMESYNC): now is t
                t_act = t + up_s
                plan_from = ekf.predicted(t_act)
                cmd, thrust = _command(plan_from.pos_enu_m, plan_from.vel_enu_mps, plan_from.dist_enu_n, t_act)
                ekf.set_input(t_act, cmd, thrust)
                now = ekf.predicted(t)
            else:  # the newest stamp is "now", and a command acts when computed
                ekf.predict_to(newest_stamp_s)
                cmd, thrust = _command(ekf.pos_enu_m, ekf.vel_enu_mps, ekf.dist_enu_n, newest_stamp_s)
                ekf.set_input(newest_stamp_s, cmd, thrust)
                now = ekf.predicted(t)
            acting.append((t + up_s, cmd, thrust))
            if t >= 1.0:
                pos_err.append(float(np.linalg.norm(x[:3] - _circle(t)[0])))
                est_err.append(float(np.linalg.norm(now.pos_enu_m - x[:3])))
                flags += not monitor.verdict().ok
        while len(acting) > 1 and acting[1][0] <= t + 1e-9:
            acting.pop(0)
        _, cmd_now, thrust_now = acting[0]

        x = rk4_step(MODEL, x, cmd_now, thrust_now, d_true, PHYSICS_DT_S)
    return Result(np.array(pos_err), np.array(est_err), np.array(nis), flags)


def test_no_delay_baseline_is_consistent() -> None:
    r = _fly(0.0, 0.0, stamped_when_acting=True)
    assert r.divergence_flags == 0
    assert 2.0 < float(np.mean(r.nis)) < 4.5  # chi-square, 3 dof: mean 3
    assert float(np.sqrt(np.mean(r.pos_err_m**2))) < 0.02


def test_a_delayed_link_stays_consistent_when_inputs_are_stamped_when_they_act() -> None:
    """32 ms each way (the plant's latency fault 27 ms + half its 10 ms jitter): no divergence, the filter's
    innovations stay chi-square, the estimate at the true instant is within a few mm and tracking stays close
    to the no-delay flight."""
    base = _fly(0.0, 0.0, stamped_when_acting=True)
    r = _fly(0.032, 0.032, stamped_when_acting=True)
    assert r.divergence_flags == 0
    assert float(np.mean(r.nis)) < 4.5
    assert float(np.sqrt(np.mean(r.est_err_m**2))) < 0.005
    assert float(np.sqrt(np.mean(r.pos_err_m**2))) < 2.0 * float(np.sqrt(np.mean(base.pos_err_m**2))) + 0.005


def test_the_old_timing_on_the_same_link_is_inconsistent() -> None:
    """The cause of the real-time reset storms, reproduced without a wall clock: on the same link, the newest
    stamp as "now" and commands stamped when computed hide 64 ms of loop delay from the controller and make
    eq. 1 see every command 64 ms before it acts. The loop oscillates and tracking is centimetres off. With
    commands taken as exact (the filter of that time, ``input_lag_s=0``) eq. 1's errors outgrow the
    disturbance state: the estimate is several times worse and the innovation monitor flags divergence (an EKF
    reset in the companion). The input-lag uncertainty of today's filter absorbs the estimator's part (a
    command acting late is what it models); the tracking's part remains."""
    rms = lambda a: float(np.sqrt(np.mean(a**2)))  # noqa: E731
    exact_inputs = replace(FLIGHT_EKF, input_lag_s=0.0)
    good = _fly(0.032, 0.032, stamped_when_acting=True, cfg=exact_inputs)
    bad = _fly(0.032, 0.032, stamped_when_acting=False, cfg=exact_inputs)
    assert good.divergence_flags == 0 and bad.divergence_flags > 0
    assert rms(bad.est_err_m) > 3.0 * rms(good.est_err_m)
    assert rms(bad.pos_err_m) > 5.0 * rms(good.pos_err_m)
    good = _fly(0.032, 0.032, stamped_when_acting=True)
    bad = _fly(0.032, 0.032, stamped_when_acting=False)
    assert good.divergence_flags == 0 and bad.divergence_flags == 0
    assert rms(bad.pos_err_m) > 5.0 * rms(good.pos_err_m)


def test_predicted_leaves_the_filter_unchanged_and_equals_predict_to() -> None:
    """``predicted`` is ``predict_to`` on a copy: same state and covariance, queued commands switched in at their
    stamps, and the filter afterwards exactly as before (clock, state, queue, history, counters)."""
    a, b = DisturbanceEKF(MODEL), DisturbanceEKF(MODEL)
    z = np.array([0.0, 0.0, 1.0])
    for f in (a, b):
        f.initialize(0.0, z)
        f.update_position(0.01, z)
        f.set_input(0.02, np.array([0.1, 0.0, 0.0]), 16.0)  # in flight: acts at 20 ms
        f.set_input(0.05, np.array([0.0, -0.1, 0.0]), 15.0)  # acts at 50 ms, after the prediction's end
    before = (a.t_s, a.state_vector(), a.P, len(a._history), len(a._pending.events), vars(a.counters).copy())
    est = a.predicted(0.04)
    b.predict_to(0.04)
    assert est.t_s == pytest.approx(0.04)
    np.testing.assert_allclose(est.x, b.state_vector(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(est.P, b.P, rtol=0, atol=1e-15)
    assert est.att_rad[0] > 0.0  # the first queued command acted
    after = (a.t_s, a.state_vector(), a.P, len(a._history), len(a._pending.events), vars(a.counters))
    assert after[0] == before[0] and after[3:] == before[3:]
    np.testing.assert_array_equal(after[1], before[1])
    np.testing.assert_array_equal(after[2], before[2])
    # and it goes on exactly like a filter that never predicted
    c = DisturbanceEKF(MODEL)
    c.initialize(0.0, z)
    c.update_position(0.01, z)
    c.set_input(0.02, np.array([0.1, 0.0, 0.0]), 16.0)
    c.set_input(0.05, np.array([0.0, -0.1, 0.0]), 15.0)
    for f in (a, c):
        f.update_position(0.03, z + 0.001)
        f.predict_to(0.1)
    np.testing.assert_array_equal(a.state_vector(), c.state_vector())
    # the past, or an uninitialised filter, is the estimate as it is
    np.testing.assert_array_equal(a.predicted(0.05).x, a.state_vector())
    assert DisturbanceEKF(MODEL).predicted(1.0).t_s == 0.0


def test_thrust_and_attitude_take_effect_at_their_own_instants():
    """``set_input(t_att, ..., thrust_t_s=t_thrust)``: the thrust acts from its instant while the attitude
    command waits for its own (an attitude loop's dead time is not the thrust's), each part held over the
    other's; the same command without ``thrust_t_s`` acts all at once."""
    weight_n = MODEL.mass_kg * GRAVITY_MPS2
    split, joint = DisturbanceEKF(MODEL, FLIGHT_EKF), DisturbanceEKF(MODEL, FLIGHT_EKF)
    for ekf in (split, joint):
        ekf.initialize(0.0, np.array([0.0, 0.0, 1.0]), np.zeros(3), np.zeros(3))
        ekf.set_input(0.0, np.zeros(3), weight_n)
    split.set_input(0.3, np.array([0.2, 0.0, 0.0]), 1.5 * weight_n, thrust_t_s=0.1)
    joint.set_input(0.3, np.array([0.2, 0.0, 0.0]), 1.5 * weight_n)
    early_split, early_joint = split.predicted(0.29), joint.predicted(0.29)
    # by 0.29 s the split thrust has climbed for 0.19 s at 0.5 g; the joint one has not started
    assert early_split.vel_enu_mps[2] == pytest.approx(0.5 * GRAVITY_MPS2 * 0.19, rel=0.05)
    assert abs(early_joint.vel_enu_mps[2]) < 1e-6
    assert abs(early_split.att_rad[0]) < 1e-6 and abs(early_joint.att_rad[0]) < 1e-6  # roll waits in both
    late_split, late_joint = split.predicted(0.6), joint.predicted(0.6)
    assert late_split.att_rad[0] == pytest.approx(late_joint.att_rad[0], abs=1e-9)  # the same roll command
    assert late_split.att_rad[0] > 0.1
