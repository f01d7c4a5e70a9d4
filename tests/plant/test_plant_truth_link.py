"""Ground truth never goes on the companion's link: what a real plant sends over UDP (LOCAL_POSITION_NED,
ATTITUDE, HIGHRES_IMU) against the truth in its own MCAP log. The values are the truth at their sample time plus
the configured bias and noise (near it, within the noise, never equal), and they lag the truth by the configured
sensor latency. Lockstep with one block per tick, so the plant time each message was sent at is known exactly."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from flightcore import px4
from flightcore.frames import wxyz_from_euler_zyx
from mpcflight.logread import read_messages
from tests import lockstep_driver as ls
from tests.plant.test_plant_flight import _altitude_thrust
from tests.plant_harness import MavClient, level_q, running_plant

pytestmark = pytest.mark.slow
G = 9.80665
SENSORS = {
    "mocap": {"latency_s": 0.05, "noise_std": 0.002, "bias": [0.01, -0.02, 0.015]},
    "attitude": {"latency_s": 0.03, "bias": [0.01, -0.01, 0.02]},  # noise: the default 0.006, 0.006, 0.008 rad
    "imu": {"latency_s": 0.02, "gyro_bias": [0.01, -0.01, 0.02], "accel_bias": [0.1, 0.0, -0.1]},
}
ATT_STD = np.array([0.006, 0.006, 0.008])
GYRO_STD, ACCEL_STD = 0.003, 0.03  # the defaults
ARM_AT, OFFBOARD_AT, YAW_FROM = 1.0, 1.1, 1.5
YAW_RATE = 0.8  # rad/s from YAW_FROM on: the attitude moves, so its lag shows


def _fly(tmp_path):
    conditions = tmp_path / "conditions.yaml"
    conditions.write_text(yaml.safe_dump({"seed": 11, "sensors": SENSORS}))
    with running_plant(tmp_path, "--lockstep", "--lockstep-period-us", str(ls.PERIOD_US),
                       "--conditions", str(conditions)) as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()  # a udpin client can answer only once it has heard the plant
            hover = client.param("MPC_THR_HOVER")
            assert hover is not None
            done: set = set()

            def control(t_s: float, rx):
                if ls.once(t_s, ARM_AT, done):
                    ls.arm(client)
                if ls.once(t_s, OFFBOARD_AT, done):
                    ls.set_mode(client, px4.OFFBOARD_MODE)
                lp = ls.latest(rx, "LOCAL_POSITION_NED")
                if t_s <= OFFBOARD_AT or lp is None:
                    return level_q(), 0.0
                return level_q(YAW_RATE * max(0.0, t_s - YAW_FROM)), _altitude_thrust(hover, lp.z, lp.vz, 1.5)

            rx = ls.fly(client, 4.5, control)
        finally:
            client.close()
    truth = [m.data for m in read_messages(plant.log_path, {"/plant/truth"})]
    return rx, truth


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return _fly(tmp_path_factory.mktemp("truth_link"))


class Truth:
    def __init__(self, rows: list[dict]) -> None:
        self.t = np.array([r["t_s"] for r in rows])
        self.pos = np.array([r["pos_ned_m"] for r in rows])
        self.q = np.array([r["q_frd_ned"] for r in rows])
        self.omega = np.array([r["omega_frd_radps"] for r in rows])
        self.on_ground = np.array([r["on_ground"] for r in rows])
        assert np.all(np.diff(self.t) > 0)

    def at(self, values: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Linear interpolation between the logged blocks: what the sensors do between two physics blocks."""
        return np.stack([np.interp(t, self.t, values[:, i]) for i in range(values.shape[1])], axis=1)

    def q_at(self, t: np.ndarray) -> np.ndarray:
        q = self.at(self.q, t)  # nlerp, as the attitude sensor interpolates
        return q / np.linalg.norm(q, axis=1, keepdims=True)


def _rotations(q_wxyz: np.ndarray) -> Rotation:
    """One rotation per row of [w, x, y, z] quaternions."""
    return Rotation.from_quat(np.asarray(q_wxyz)[:, [1, 2, 3, 0]])


def _streamed(rx, kind: str) -> list:
    return [r for r in rx if r.kind == kind and r.t_block_us is not None and r.t_block_us > 100_000]


def _sent_and_stamped(rx, kind: str, at_least: int, stamp_s) -> tuple[list, np.ndarray, np.ndarray]:
    """The streamed messages of ``kind``, their send times and their own stamps (s, plant clock)."""
    msgs = _streamed(rx, kind)
    assert len(msgs) > at_least, len(msgs)
    return msgs, np.array([r.t_block_us for r in msgs]) * 1e-6, np.array([stamp_s(r.msg) for r in msgs])


def _best_lag_s(sent_t: np.ndarray, values: np.ndarray, truth_of, offset: np.ndarray) -> float:
    """The delay that best explains ``values`` (sent at ``sent_t``) as truth + offset."""
    lags = np.arange(0.0, 0.1001, 0.001)
    cost = [np.mean(np.sum((values - offset - truth_of(sent_t - lag)) ** 2, axis=1)) for lag in lags]
    return float(lags[int(np.argmin(cost))])


def _is_truth_plus_bias_and_noise(err: np.ndarray, bias: np.ndarray, std) -> None:
    """Per-axis errors against truth: within 5 sigma of the bias, their mean the bias, their spread the noise."""
    std = np.broadcast_to(np.asarray(std, dtype=float), (3,))
    assert np.all(np.abs(err - bias) < 5 * std), np.abs(err - bias).max(axis=0)
    assert np.allclose(err.mean(axis=0), bias, atol=4 * std.max() / np.sqrt(len(err))), err.mean(axis=0)
    assert np.all((err.std(axis=0) > 0.6 * std) & (err.std(axis=0) < 1.5 * std)), err.std(axis=0)


def test_position_is_truth_plus_bias_and_noise_and_lags_by_the_mocap_latency(flight):
    rx, rows = flight
    truth = Truth(rows)
    msgs, sent, stamp = _sent_and_stamped(rx, "LOCAL_POSITION_NED", 90, lambda m: m.time_boot_ms * 1e-3)  # 30 Hz
    pos = np.array([[r.msg.x, r.msg.y, r.msg.z] for r in msgs])
    cfg = SENSORS["mocap"]
    lat, std, bias = cfg["latency_s"], cfg["noise_std"], np.array(cfg["bias"])
    # the newest sample whose latency has passed: taken latency .. latency + one sample period (100 Hz) ago
    assert np.all(sent - stamp >= lat - 1e-3) and np.all(sent - stamp <= lat + 0.01 + 1e-3), sent - stamp
    err = pos - truth.at(truth.pos, stamp)
    _is_truth_plus_bias_and_noise(err, bias, std)  # truth + bias at the sample time, within the noise
    assert not np.any(np.all(np.abs(err) < 1e-6, axis=1)), "no message carries the truth"
    # It lags: the vehicle climbs (up to ~1 m/s), and the delay that best explains the values is the latency.
    assert np.ptp(truth.pos[:, 2]) > 1.0
    lag = _best_lag_s(sent, pos, lambda t: truth.at(truth.pos, t), bias)
    assert lat - 0.002 <= lag <= lat + 0.011, lag
    now_err = pos - bias - truth.at(truth.pos, sent)
    moving = np.abs(np.gradient(truth.at(truth.pos, sent)[:, 2], sent)) > 0.3
    assert moving.sum() > 20
    assert np.sqrt(np.mean(now_err[moving, 2] ** 2)) > 5 * std, "behind the truth at the time it is sent"


def test_attitude_is_truth_rotated_by_bias_and_noise_and_lags_by_its_latency(flight):
    rx, rows = flight
    truth = Truth(rows)
    msgs, sent, stamp = _sent_and_stamped(rx, "ATTITUDE", 350, lambda m: m.time_boot_ms * 1e-3)  # 100 Hz
    q_msg = np.array([wxyz_from_euler_zyx(r.msg.roll, r.msg.pitch, r.msg.yaw) for r in msgs])
    cfg = SENSORS["attitude"]
    lat, bias = cfg["latency_s"], np.array(cfg["bias"])
    assert np.all(sent - stamp >= lat - 1e-3) and np.all(sent - stamp <= lat + 0.004 + 1e-3), sent - stamp

    def body_error(q_true: np.ndarray) -> np.ndarray:  # the rotation from the truth to the message, body frame
        return (_rotations(q_true).inv() * _rotations(q_msg)).as_rotvec()

    err = body_error(truth.q_at(stamp))
    _is_truth_plus_bias_and_noise(err, bias, ATT_STD)
    # It lags: with the yaw ramp the delay that best explains the attitude is the latency (up to a 250 Hz period).
    turning = sent > YAW_FROM + 0.5
    lags = np.arange(0.0, 0.1001, 0.001)
    q_msg_turning = q_msg[turning]

    def cost_at(lag: float) -> float:
        q_true = truth.q_at(sent[turning] - lag)
        e = (_rotations(q_true).inv() * _rotations(q_msg_turning)).as_rotvec()
        return float(np.mean(np.sum((e - bias) ** 2, axis=1)))

    lag = float(lags[int(np.argmin([cost_at(lag) for lag in lags]))])
    assert lat - 0.002 <= lag <= lat + 0.006, lag


def test_imu_is_truth_plus_bias_and_noise_sampled_before_it_is_sent(flight):
    rx, rows = flight
    truth = Truth(rows)
    msgs, sent, stamp = _sent_and_stamped(rx, "HIGHRES_IMU", 180, lambda m: m.time_usec * 1e-6)  # 50 Hz
    gyro = np.array([[r.msg.xgyro, r.msg.ygyro, r.msg.zgyro] for r in msgs])
    acc = np.array([[r.msg.xacc, r.msg.yacc, r.msg.zacc] for r in msgs])
    cfg = SENSORS["imu"]
    lat = cfg["latency_s"]
    assert np.all(sent - stamp >= lat - 1e-6) and np.all(sent - stamp <= lat + 0.004 + 1e-6), sent - stamp
    gyro_bias, accel_bias = np.array(cfg["gyro_bias"]), np.array(cfg["accel_bias"])
    _is_truth_plus_bias_and_noise(gyro - truth.at(truth.omega, stamp), gyro_bias, GYRO_STD)
    # At rest on the ground before arming the specific force is -g along body z, level.
    still = stamp < ARM_AT - 0.05
    assert still.sum() > 30 and np.all(truth.on_ground[truth.t < ARM_AT])
    acc_err = acc[still] - np.array([0.0, 0.0, -G])
    assert np.abs(acc_err - accel_bias).max() < 5 * ACCEL_STD
    assert np.allclose(acc_err.mean(axis=0), accel_bias, atol=4 * ACCEL_STD / np.sqrt(still.sum()))
    assert np.all(acc_err.std(axis=0) > 0.6 * ACCEL_STD), acc_err.std(axis=0)
