"""Sensors: noise and bias statistics, rates, latency, dropout, determinism, frames (flow, attitude)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from flightcore import frames
from flightcore.frames import rotation_to_wxyz, wxyz_from_euler_zyx, wxyz_to_rotation
from plant.dynamics.multirotor import VehicleState
from plant.sensors import sensors as sensors_mod
from plant.sensors.sensors import SENSOR_NAMES, SensorsConfig, SensorSuite

DT = 0.01  # physics block
G_FRD = np.array([0.0, 0.0, -9.80665])


def state(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0)):
    return VehicleState(
        np.array(pos, float), np.array(vel, float), np.array(q, float), np.array(omega, float), np.zeros(4)
    )


def quiet(**changes) -> SensorsConfig:
    """Every sensor noise-free and without latency, then ``changes`` (section -> dict) applied."""
    base = SensorsConfig().model_dump()
    for name in ("mocap", "flow", "attitude"):
        base[name].update(noise_std=0.0, latency_s=0.0)
    base["attitude"]["rate_noise_std"] = 0.0
    base["imu"].update(gyro_noise_std=0.0, accel_noise_std=0.0, latency_s=0.0)
    base["baro"].update(noise_std_m=0.0, latency_s=0.0)
    for name, fields in changes.items():
        if isinstance(fields, dict):
            base[name].update(fields)
        else:
            base[name] = fields
    return SensorsConfig.model_validate(base)


def collect(suite: SensorSuite, name: str, duration_s: float, truth=None, sf=G_FRD, t0: float = 0.0):
    truth = truth if truth is not None else state()
    t = t0
    suite.update(t, truth, sf)
    out = suite.since(name, -1.0, t)
    for _ in range(round(duration_s / DT)):
        t_prev, t = t, t + DT
        suite.update(t, truth, sf)
        out += suite.since(name, t_prev, t)
    return out


def stack(samples, key: str) -> np.ndarray:
    return np.array([s.values[key] for s in samples])


def check_stats(x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> None:
    n = len(x)
    se_mean = np.maximum(std, 1e-12) / math.sqrt(n)
    assert np.all(np.abs(x.mean(axis=0) - mean) < 5.0 * se_mean + 1e-12), (x.mean(axis=0), mean)
    # std of a sample std is ~ std / sqrt(2 n): allow 5 of those.
    np.testing.assert_allclose(x.std(axis=0, ddof=1), std, rtol=5.0 / math.sqrt(2 * n), atol=1e-12)


# ---- statistics --------------------------------------------------------------------------------------
def test_mocap_noise_and_bias_statistics() -> None:
    std, bias = np.array([0.01, 0.02, 0.03]), np.array([0.1, -0.2, 0.3])
    cfg = quiet(mocap={"noise_std": tuple(std), "bias": tuple(bias), "rate_hz": 1000.0})
    pos = np.array([1.0, 2.0, -3.0])
    x = stack(collect(SensorSuite(cfg, seed=3), "mocap", 5.0, state(pos=pos)), "pos_ned_m")
    assert len(x) >= 4990
    check_stats(x, pos + bias, std)


def test_imu_noise_and_bias_statistics_per_channel() -> None:
    g_std, g_bias = np.array([0.01, 0.02, 0.005]), np.array([0.01, -0.02, 0.03])
    a_std, a_bias = np.array([0.1, 0.05, 0.2]), np.array([-0.3, 0.2, 0.1])
    cfg = quiet(
        imu={
            "gyro_noise_std": tuple(g_std),
            "gyro_bias": tuple(g_bias),
            "accel_noise_std": tuple(a_std),
            "accel_bias": tuple(a_bias),
            "rate_hz": 1000.0,
        }
    )
    omega = np.array([0.1, -0.2, 0.3])
    samples = collect(SensorSuite(cfg, seed=4), "imu", 5.0, state(omega=omega))
    check_stats(stack(samples, "gyro_frd_radps"), omega + g_bias, g_std)
    check_stats(stack(samples, "accel_frd_mps2"), G_FRD + a_bias, a_std)


def test_attitude_error_statistics_in_the_body_frame() -> None:
    std, bias = np.array([0.004, 0.006, 0.01]), np.array([0.01, -0.005, 0.02])
    cfg = quiet(attitude={"noise_std": tuple(std), "bias": tuple(bias), "rate_hz": 1000.0})
    q_true = wxyz_from_euler_zyx(0.3, -0.2, 2.0)
    samples = collect(SensorSuite(cfg, seed=5), "attitude", 5.0, state(q=q_true))
    r_true = wxyz_to_rotation(q_true)
    err = np.array([(r_true.inv() * wxyz_to_rotation(s.values["q_frd_ned"])).as_rotvec() for s in samples])
    check_stats(err, bias, std)


def test_noise_scale_multiplies_every_std() -> None:
    cfg = quiet(mocap={"noise_std": 0.01, "rate_hz": 1000.0}, noise_scale=3.0)
    x = stack(collect(SensorSuite(cfg, seed=6), "mocap", 3.0), "pos_ned_m")
    check_stats(x, np.zeros(3), np.full(3, 0.03))
    zero = quiet(mocap={"noise_std": 0.01}, noise_scale=0.0)
    assert np.all(stack(collect(SensorSuite(zero, seed=6), "mocap", 1.0), "pos_ned_m") == 0.0)


# ---- timing ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["mocap", "flow", "imu", "attitude"])
def test_default_rates_and_even_stamps(name: str) -> None:
    cfg = SensorsConfig()
    rate = getattr(cfg, name).rate_hz
    samples = collect(SensorSuite(cfg, seed=1), name, 4.0)
    stamps = np.array([s.t_sample_s for s in samples])
    assert len(stamps) == pytest.approx(rate * 4.0, abs=2)
    np.testing.assert_allclose(np.diff(stamps), 1.0 / rate, atol=1e-9)


def test_rate_is_independent_of_the_update_pattern() -> None:
    """Irregular physics blocks (3 ms, 7 ms, 12 ms ...) still give samples every 1/rate."""
    suite = SensorSuite(quiet(imu={"rate_hz": 250.0}), seed=1)
    t, blocks = 0.0, [0.003, 0.007, 0.012, 0.001, 0.009]
    suite.update(t, state(), G_FRD)
    for i in range(400):
        t += blocks[i % len(blocks)]
        suite.update(t, state(), G_FRD)
    stamps = np.array([s.t_sample_s for s in suite.since("imu", -1.0, t)])
    n_expected = math.floor(t * 250.0 + 1e-9) + 1
    window = stamps[stamps > t - 0.9]  # the suite keeps about a second
    np.testing.assert_allclose(np.diff(window), 1.0 / 250.0, atol=1e-9)
    assert suite.counts("imu")[0] == n_expected


def test_samples_between_updates_use_interpolated_truth() -> None:
    """A 250 Hz sample between two 10 ms updates sees the truth of its own instant."""
    vel = np.array([2.0, -1.0, 0.5])
    omega_rate = np.array([0.5, 0.0, -1.0])  # omega ramps linearly with time
    suite = SensorSuite(quiet(mocap={"rate_hz": 250.0}, imu={"rate_hz": 250.0}), seed=1)
    for k in range(101):
        t = k * DT
        suite.update(t, state(pos=vel * t, vel=vel, omega=omega_rate * t), G_FRD)
    for s in suite.since("mocap", 0.0, 1.0):
        np.testing.assert_allclose(s.values["pos_ned_m"], vel * s.t_sample_s, atol=1e-12)
    for s in suite.since("imu", 0.0, 1.0):
        np.testing.assert_allclose(s.values["gyro_frd_radps"], omega_rate * s.t_sample_s, atol=1e-12)


def test_latency_a_sample_appears_only_after_it() -> None:
    latency = 0.05
    suite = SensorSuite(quiet(mocap={"latency_s": latency, "rate_hz": 100.0}), seed=1)
    vel = np.array([1.0, 0.0, 0.0])
    seen_first_at = None
    for k in range(101):
        t = k * DT
        suite.update(t, state(pos=vel * t, vel=vel), G_FRD)
        s = suite.latest("mocap", t)
        if s is None:
            assert t < latency - 1e-9
            continue
        seen_first_at = t if seen_first_at is None else seen_first_at
        assert s.t_available_s == pytest.approx(s.t_sample_s + latency)
        assert s.t_sample_s <= t - latency + 1e-9
        assert t - s.t_sample_s < latency + 1.0 / 100.0  # the newest one that is due
        np.testing.assert_allclose(s.values["pos_ned_m"], vel * s.t_sample_s, atol=1e-12)
    assert seen_first_at == pytest.approx(latency)
    # Asking for an earlier instant gives the sample that was newest then.
    assert suite.latest("mocap", 0.5).t_sample_s == pytest.approx(0.5 - latency)


def test_default_latencies_are_positive_and_respected() -> None:
    cfg = SensorsConfig()
    suite = SensorSuite(cfg, seed=2)
    for k in range(60):
        suite.update(k * DT, state(), G_FRD)
    t_now = 59 * DT
    for name in ("mocap", "flow", "imu", "attitude"):
        latency = getattr(cfg, name).latency_s
        assert latency > 0.0
        assert t_now - suite.latest(name, t_now).t_sample_s >= latency - 1e-9


# ---- dropout -----------------------------------------------------------------------------------------
def test_dropout_fraction() -> None:
    p = 0.3
    suite = SensorSuite(quiet(imu={"dropout_prob": p, "rate_hz": 1000.0}), seed=7)
    collect(suite, "imu", 5.0)
    taken, dropped = suite.counts("imu")
    n = taken + dropped
    assert abs(dropped / n - p) < 4.0 * math.sqrt(p * (1 - p) / n)


def test_dropout_and_bias_hooks() -> None:
    suite = SensorSuite(quiet(), seed=8)
    collect(suite, "mocap", 0.5)
    suite.set_dropout("mocap", 1.0)
    before = suite.counts("mocap")[0]
    collect(suite, "mocap", 0.5, t0=0.5)
    assert suite.counts("mocap")[0] == before  # everything lost during the fault window
    suite.set_dropout("mocap", 0.0)
    suite.set_bias("imu", (0.0, 0.0, 0.5), channel="gyro")
    suite.set_bias("mocap", 0.25)
    samples = collect(suite, "imu", 0.2, t0=1.0)
    np.testing.assert_allclose(samples[-1].values["gyro_frd_radps"], [0.0, 0.0, 0.5])
    np.testing.assert_allclose(suite.latest("mocap", 1.2).values["pos_ned_m"], [0.25, 0.25, 0.25])
    with pytest.raises(ValueError, match="channels"):
        suite.set_bias("imu", 0.1)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        suite.set_dropout("flow", 1.5)
    with pytest.raises(ValueError, match="disabled"):
        suite.set_dropout("baro", 0.1)


# ---- determinism -------------------------------------------------------------------------------------
def _run(seed: int, cfg: SensorsConfig | None = None) -> dict[str, np.ndarray]:
    suite = SensorSuite(cfg or SensorsConfig(), seed=seed)
    out = {}
    for name, key in (("mocap", "pos_ned_m"), ("flow", "vel_ned_mps"), ("imu", "accel_frd_mps2")):
        out[name] = key
    got = {name: [] for name in out}
    for k in range(101):
        t = k * DT
        suite.update(t, state(vel=(1.0, 0.0, 0.0)), G_FRD)
        for name in out:
            got[name] += suite.since(name, t - DT if k else -1.0, t)
    return {name: stack(got[name], key) for name, key in out.items()}


def test_same_seed_same_sequence_other_seed_other_sequence() -> None:
    a, b, c = _run(11), _run(11), _run(12)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
        assert not np.array_equal(a[name], c[name])


def test_one_sensors_dropout_leaves_the_others_alone() -> None:
    base = _run(5)
    cfg = SensorsConfig.model_validate({"flow": {"dropout_prob": 0.5}})
    changed = _run(5, cfg)
    np.testing.assert_array_equal(base["mocap"], changed["mocap"])
    np.testing.assert_array_equal(base["imu"], changed["imu"])
    assert len(changed["flow"]) < len(base["flow"])


# ---- frames ------------------------------------------------------------------------------------------
def test_flow_is_measured_in_body_frd_and_reported_in_ned() -> None:
    bias_frd = np.array([0.5, 0.0, 0.0])  # a forward bias
    cfg = quiet(flow={"bias": tuple(bias_frd)})
    # Yaw 90 deg: the nose points east. Flying north means moving to the vehicle's left.
    q = wxyz_from_euler_zyx(0.0, 0.0, math.pi / 2)
    s = collect(SensorSuite(cfg, seed=1), "flow", 0.1, state(vel=(1.0, 0.0, 0.0), q=q))[-1]
    np.testing.assert_allclose(s.values["vel_frd_mps"], [0.5, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(s.values["vel_ned_mps"], [1.0, 0.5, 0.0], atol=1e-12)  # bias shows east

    q = wxyz_from_euler_zyx(0.4, -0.3, -2.5)
    vel = np.array([1.0, -2.0, 0.5])
    s = collect(SensorSuite(cfg, seed=1), "flow", 0.1, state(vel=vel, q=q))[-1]
    r = wxyz_to_rotation(q)
    np.testing.assert_allclose(s.values["vel_frd_mps"], r.inv().apply(vel) + bias_frd, atol=1e-12)
    np.testing.assert_allclose(s.values["vel_ned_mps"], vel + r.apply(bias_frd), atol=1e-12)


def test_attitude_bias_is_a_body_rotation() -> None:
    cfg = quiet(attitude={"bias": (0.0, 0.0, 0.1)})
    q = wxyz_from_euler_zyx(0.0, 0.0, 0.5)
    s = collect(SensorSuite(cfg, seed=1), "attitude", 0.1, state(q=q, omega=(0.1, 0.2, 0.3)))[-1]
    expect = rotation_to_wxyz(wxyz_to_rotation(q) * Rotation.from_rotvec([0.0, 0.0, 0.1]))
    np.testing.assert_allclose(s.values["q_frd_ned"], expect, atol=1e-12)
    np.testing.assert_allclose(s.values["omega_frd_radps"], [0.1, 0.2, 0.3])


def _composed_measure(name: str, prev, now, w: float, n: list[float], i: int, std, bias):
    """A sensor's measure written with the quaternion (``flightcore.frames``, pinned to scipy there) and
    interpolation helpers: the form the measures inline."""
    m = sensors_mod
    if name == "mocap":
        p, b, s = m._lerp3(now.pos_ned_m, prev.pos_ned_m, w), bias["main"], std["main"]
        return ([p[j] + b[j] + n[i + j] * s[j] for j in range(3)],)
    if name == "imu":
        g, f = m._lerp3(now.omega_frd_radps, prev.omega_frd_radps, w), m._lerp3(
            now.specific_force_frd_mps2, prev.specific_force_frd_mps2, w)
        bg, ba, sg, sa = bias["gyro"], bias["accel"], std["gyro"], std["accel"]
        return ([g[j] + bg[j] + n[i + j] * sg[j] for j in range(3)],
                [f[j] + ba[j] + n[i + 3 + j] * sa[j] for j in range(3)])
    if name == "flow":
        r = frames.matrix_rows_floats(frames.wxyz_nlerp_floats(now.q_frd_ned, prev.q_frd_ned, w))
        v, b, s = m._lerp3(now.vel_ned_mps, prev.vel_ned_mps, w), bias["main"], std["main"]
        frd = [r[0][j] * v[0] + r[1][j] * v[1] + r[2][j] * v[2] + b[j] + n[i + j] * s[j] for j in range(3)]
        return frd, [r[j][0] * frd[0] + r[j][1] * frd[1] + r[j][2] * frd[2] for j in range(3)]
    b, s = bias["main"], std["main"]
    q = frames.wxyz_mul_floats(frames.wxyz_nlerp_floats(now.q_frd_ned, prev.q_frd_ned, w),
                               frames.wxyz_from_rotvec_floats([b[j] + n[i + j] * s[j] for j in range(3)]))
    norm = math.sqrt(sum(c * c for c in q)) * (-1.0 if q[0] < 0.0 else 1.0)
    r, t = m._lerp3(now.omega_frd_radps, prev.omega_frd_radps, w), std["rate"]
    return [c / norm for c in q], [r[j] + n[i + 3 + j] * t[j] for j in range(3)]


def test_measures_are_the_helpers_composed_exactly() -> None:
    """The measures inline the helpers pinned to scipy above: the same operations, so the same numbers (==)."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        truths = []
        for _ in range(2):
            q = rng.normal(size=4)
            truths.append(sensors_mod._Truth(*(rng.normal(size=3).tolist() for _ in range(2)),
                                             (q / np.linalg.norm(q)).tolist(),
                                             *(rng.normal(size=3).tolist() for _ in range(2))))
        w = float(rng.choice([0.0, rng.uniform(), 1.0]))
        normals, i = rng.normal(size=12).tolist(), int(rng.integers(0, 6))
        std = {c: tuple(rng.uniform(0.0, 0.1, size=3).tolist()) for c in ("main", "rate", "gyro", "accel")}
        bias = {c: tuple(rng.normal(0.0, 0.05, size=3).tolist()) for c in ("main", "gyro", "accel")}
        for name in ("mocap", "flow", "imu", "attitude"):
            measure = sensors_mod._MEASURES[name][0]
            got = measure(truths[0], truths[1], w, normals, i, std, bias)
            assert [list(v) for v in got] == [list(v) for v in _composed_measure(name, *truths, w, normals, i, std,
                                                                                 bias)], name


def test_latest_values_is_latest_and_the_kept_state_stays_bounded() -> None:
    """The per-block read (``latest_values``) gives ``latest``'s sample, with dropouts and long latencies too, and
    a long run keeps only what a read can still reach (about a second of updates and samples)."""
    cfg = SensorsConfig.model_validate({"imu": {"dropout_prob": 0.4, "latency_s": 0.03}, "flow": {"latency_s": 0.5},
                                        "mocap": {"dropout_prob": 0.1}})
    fast, slow = SensorSuite(cfg, seed=9), SensorSuite(cfg, seed=9)
    for k in range(6000):  # 60 s of 10 ms blocks
        t = k * DT
        truth = state(pos=(math.sin(t), 0.0, -1.0), vel=(math.cos(t), 0.0, 0.0), omega=(0.0, 0.0, 0.1 * t))
        fast.update(t, truth, G_FRD)
        slow.update(t, truth, G_FRD)
        if k % 7 == 0:
            for name in fast.names:
                got, sample = fast.latest_values(name, t), slow.latest(name, t)
                assert (got is None) == (sample is None), (name, t)
                if sample is not None:
                    assert got[0] == sample.t_sample_s and list(got[1]) == list(sample.raw), (name, t)
    assert len(fast._updates) <= 210  # _BUFFER_S + the longest latency (0.5 s) + a clean-up period, of 10 ms
    for s in fast._sensors.values():
        assert len(s._values) + len(s._samples) < 400 and len(s._normal_blocks) <= 3, s.name
        assert len(s.dropped_slots) < 2 * s.rate_hz, s.name


def test_baro_when_enabled() -> None:
    cfg = quiet(baro={"enabled": True, "bias_m": 0.3})
    s = collect(SensorSuite(cfg, seed=1), "baro", 0.1, state(pos=(0.0, 0.0, -4.0)))[-1]
    assert s.values["alt_m"][0] == pytest.approx(4.3)
    assert SensorSuite(SensorsConfig(), seed=1).latest("baro", 1.0) is None  # off by default


# ---- configuration and bad input ---------------------------------------------------------------------
def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValidationError, match=r"mocap\.noise_std"):
        SensorsConfig.model_validate({"mocap": {"noise_std": -0.1}})
    with pytest.raises(ValidationError, match=r"flow\.rate_hz"):
        SensorsConfig.model_validate({"flow": {"rate_hz": 0.0}})
    with pytest.raises(ValidationError, match=r"imu\.gyro_bais"):
        SensorsConfig.model_validate({"imu": {"gyro_bais": 0.1}})  # typo: extra fields are forbidden
    with pytest.raises(ValidationError, match=r"attitude\.bias"):
        SensorsConfig.model_validate({"attitude": {"bias": [0.1, 0.2]}})
    with pytest.raises(ValidationError, match=r"mocap\.dropout_prob"):
        SensorsConfig.model_validate({"mocap": {"dropout_prob": 1.2}})
    cfg = SensorsConfig.model_validate({"mocap": {"noise_std": 0.002}})
    assert cfg.mocap.noise_std == (0.002, 0.002, 0.002)


def test_bad_input_is_a_clear_error() -> None:
    suite = SensorSuite(SensorsConfig(), seed=1)
    suite.update(1.0, state(), G_FRD)
    with pytest.raises(ValueError, match="backwards"):
        suite.update(0.5, state(), G_FRD)
    with pytest.raises(ValueError, match="vel_ned_mps"):
        suite.update(1.1, state(vel=(np.nan, 0.0, 0.0)), G_FRD)
    with pytest.raises(ValueError, match="specific_force"):
        suite.update(1.1, state(), np.array([0.0, 0.0]))
    with pytest.raises(ValueError, match="unknown sensor 'gps'"):
        suite.latest("gps", 1.0)
    with pytest.raises(ValueError, match="seed"):
        SensorSuite(SensorsConfig(), seed=-1)
    assert set(SENSOR_NAMES) >= set(suite.names)


def test_each_sensor_has_its_own_stream() -> None:
    """Same seed, two sensors with identical settings: their noise must not be the same numbers."""
    same = {"noise_std": 1.0, "rate_hz": 100.0, "latency_s": 0.0}
    suite = SensorSuite(quiet(mocap=same, flow=same), seed=9)
    n_mocap = stack(collect(suite, "mocap", 5.0), "pos_ned_m")
    suite = SensorSuite(quiet(mocap=same, flow=same), seed=9)
    n_flow = stack(collect(suite, "flow", 5.0), "vel_frd_mps")
    n = min(len(n_mocap), len(n_flow))
    corr = np.corrcoef(n_mocap[:n].ravel(), n_flow[:n].ravel())[0, 1]
    assert abs(corr) < 0.1  # independent: |corr| ~ 1/sqrt(1500)
