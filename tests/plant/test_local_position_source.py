"""LOCAL_POSITION_NED's source: mocap (+ flow) as ever, or a fused estimator's output as PX4's EKF2 gives it.

PX4's local position departs from the integral of its own velocity by 5-14 cm/s rms (peaks 0.7 m/s) and its z at
rest sits up to +-0.39 m off the ground truth (issue 13). The estimator source must show that (and be seeded),
the mocap source must stay what it was: mm-consistent with the truth.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from flightcore import px4
from mpcflight.logread import read_messages
from plant.config import PlantConfigError, load_plant_config, plant_config_from_mapping
from plant.link import telemetry
from plant.sensors.estimator import FusedPositionOutput, inconsistency_mps
from plant.sensors.sensors import LocalPositionSpec, SensorsConfig, SensorSuite
from plant.sim import PlantSim, SimOptions
from tests import lockstep_driver as ls
from tests.plant.test_plant_flight import _altitude_thrust
from tests.plant_harness import MavClient, free_udp_port, level_q, running_plant

ESTIMATOR = {"local_position": {"source": "estimator"}}
BAND_MPS = (0.05, 0.14)  # PX4 SIH, measured: rms of d(pos)/dt - vel
PEAK_MPS = 0.7


def _hover_state(t_s: float) -> list[float]:
    """A vehicle 1.5 m up drifting slowly on a circle (pos, vel, q, omega): smooth, so its own d/dt is its vel."""
    w, r = 0.2, 0.5
    return [r * math.cos(w * t_s), r * math.sin(w * t_s), -1.5, -r * w * math.sin(w * t_s), r * w * math.cos(w * t_s),
            0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def _run(cfg: SensorsConfig, seed: int, seconds: float, every: int = 2) -> tuple[np.ndarray, ...]:
    """(t, fused pos, fused vel, truth pos, mocap pos) every ``every`` 10 ms blocks."""
    suite = SensorSuite(cfg, seed)
    rows = []
    for k in range(round(seconds / 0.01) + 1):
        t = k * 0.01
        x = _hover_state(t)
        suite.update_floats(t, x, [0.0, 0.0, -9.80665])
        if k % every == 0 and k > 0:  # (mocap's first sample is 10 ms late)
            fused = suite.local_position()
            mocap = suite.latest_values("mocap", t)
            assert fused is not None and mocap is not None
            rows.append([t, *fused[1], *fused[2], *x[0:3], *mocap[1][0]])
    a = np.array(rows)
    return a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7:10], a[:, 10:13]


# ---- configuration ------------------------------------------------------------------------------------------
def test_default_is_mocap_and_the_estimator_is_chosen_by_name() -> None:
    assert SensorsConfig().local_position.source == "mocap"
    assert SensorSuite(SensorsConfig(), 0).local_position() is None  # nothing fused: mocap + flow, as ever
    cfg = plant_config_from_mapping({"sensors": ESTIMATOR})
    assert cfg.sensors.local_position == LocalPositionSpec(source="estimator")


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"source": "ekf2"}, "sensors.local_position.source: must be one of mocap, estimator, got 'ekf2'"),
        ({"pos_drift_std_mps": -0.1}, "sensors.local_position.pos_drift_std_mps: a standard deviation cannot be"),
        ({"vel_error_std_mps": [0.1, 0.1]}, "sensors.local_position.vel_error_std_mps: need one value or three"),
        ({"pos_wander_tau_s": 0.0}, "sensors.local_position.pos_wander_tau_s: must be > 0, got 0.0"),
        ({"pos_drift_tau_s": math.nan}, "sensors.local_position.pos_drift_tau_s: must be a finite number, got nan"),
        ({"vel_lag_s": 2.0}, "sensors.local_position.vel_lag_s: must be <= 1, got 2.0"),
        ({"z_offset_max_m": -0.1}, "sensors.local_position.z_offset_max_m: must be >= 0, got -0.1"),
        ({"z_offset_m": 20.0}, "sensors.local_position.z_offset_m: must be <= 10, got 20.0"),
        ({"drift": 0.1}, "sensors.local_position.drift: unknown field 'drift'"),
    ],
)
def test_bad_values_are_refused_naming_the_field(fields: dict, message: str) -> None:
    with pytest.raises(PlantConfigError) as err:
        plant_config_from_mapping({"sensors": {"local_position": {"source": "estimator", **fields}}}, "c.yaml")
    assert str(err.value).startswith("c.yaml: ") and message in str(err.value), str(err.value)


# ---- the estimator's statistics ---------------------------------------------------------------------------
def test_position_and_velocity_are_each_smooth_but_apart_by_the_measured_band() -> None:
    cfg = SensorsConfig.model_validate(ESTIMATOR)
    t, pos, vel, truth, _ = _run(cfg, seed=4, seconds=120.0)
    d = inconsistency_mps(t, pos, vel)  # at 50 Hz, the companion's LOCAL_POSITION_NED rate
    rms = np.sqrt(np.mean(d**2, axis=0))
    assert np.all((rms >= BAND_MPS[0]) & (rms <= BAND_MPS[1])), rms
    assert np.max(np.linalg.norm(d, axis=1)) < PEAK_MPS
    windowed = np.sqrt(np.mean(inconsistency_mps(t, pos, vel, window_s=0.2) ** 2, axis=0))
    assert np.all(windowed >= 0.04), windowed  # correlated: averaging over 0.2 s does not take it away
    # the position wanders by a few cm to tens of cm about the truth (plus the constant z offset)
    err = pos - truth
    wander = err - err.mean(axis=0)
    assert np.all((wander.std(axis=0) > 0.02) & (wander.std(axis=0) < 0.15)), wander.std(axis=0)
    assert 0.1 < np.max(np.abs(wander)) < 0.5
    # smooth: no white noise on either (steps between samples far below the inconsistency)
    assert np.max(np.abs(np.diff(pos - truth, axis=0))) < 0.01
    assert np.sqrt(np.mean(np.diff(vel, axis=0) ** 2)) < 0.01


def test_velocity_lags_the_truth_by_vel_lag_s() -> None:
    spec = LocalPositionSpec(source="estimator", pos_drift_std_mps=0.0, vel_error_std_mps=0.0, vel_lag_s=0.1,
                             z_offset_m=0.0)
    out = FusedPositionOutput(spec, seed=0)
    for k in range(301):  # a ramp in velocity: 1 m/s^2 on x
        out.update(k * 0.01, [0.5 * (k * 0.01) ** 2, 0.0, 0.0], [k * 0.01, 0.0, 0.0])
    # a first-order lag trails a ramp by tau (less half a block: each block's end value is held over it)
    assert out.vel_ned_mps[0] == pytest.approx(3.0 - 0.1 + 0.005, abs=1e-3)
    assert out.pos_ned_m == pytest.approx([4.5, 0.0, 0.0])


def test_z_offset_is_constant_per_run_within_04_m_and_differs_between_seeds() -> None:
    spec = LocalPositionSpec(source="estimator")
    offsets = np.array([FusedPositionOutput(spec, seed).z_offset_m for seed in range(200)])
    assert np.all(np.abs(offsets) <= 0.39)
    assert offsets.min() < -0.3 and offsets.max() > 0.3  # spread over the measured -0.39 .. +0.39
    assert FusedPositionOutput(spec.model_copy(update={"z_offset_m": -0.25}), 3).z_offset_m == -0.25
    cfg = SensorsConfig.model_validate(ESTIMATOR)
    _, pos, _, truth, _ = _run(cfg, seed=7, seconds=60.0)
    z_off = FusedPositionOutput(cfg.local_position, 7).z_offset_m
    mean_err = (pos - truth).mean(axis=0)
    assert mean_err[2] == pytest.approx(z_off, abs=0.06)  # the offset, the wander averaging to ~0
    assert np.all(np.abs(mean_err[:2]) < 0.06)


def test_a_seed_gives_the_same_output_another_seed_another() -> None:
    cfg = SensorsConfig.model_validate(ESTIMATOR)
    a, b, c = (_run(cfg, seed, 5.0) for seed in (3, 3, 4))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[1], c[1]) and not np.allclose(a[2], c[2])


def test_choosing_the_estimator_leaves_every_sensor_stream_alone() -> None:
    base, fused = SensorSuite(SensorsConfig(), 5), SensorSuite(SensorsConfig.model_validate(ESTIMATOR), 5)
    for k in range(200):
        x = _hover_state(k * 0.01)
        for suite in (base, fused):
            suite.update_floats(k * 0.01, x, [0.0, 0.0, -9.80665])
        for name in ("mocap", "flow", "imu", "attitude"):
            assert base.latest_values(name, k * 0.01) == fused.latest_values(name, k * 0.01)


def test_mocap_source_is_consistent_with_the_truth_to_the_mm() -> None:
    _, _, _, truth, mocap = _run(SensorsConfig.model_validate(ESTIMATOR), seed=2, seconds=20.0)
    err = mocap - truth  # truth now vs the sample 10 ms old: the slow circle moves 1 mm in that time
    assert np.all(np.abs(err.mean(axis=0)) < 1.5e-3) and np.all(err.std(axis=0) < 2.5e-3)


# ---- what the plant sends -----------------------------------------------------------------------------------
def _sim(sensors: dict) -> PlantSim:
    opts = SimOptions(offboard_port=free_udp_port(), offboard_local_port=free_udp_port(), gcs_port=0)
    return PlantSim(plant_config_from_mapping({"seed": 3, "sensors": sensors}), opts)


def test_the_snapshot_carries_mocap_and_flow_by_default_and_the_estimator_when_chosen() -> None:
    for sensors in ({}, ESTIMATOR):
        sim = _sim(sensors)
        suite = sim.sensors
        for k in range(50):
            suite.update_floats(k * 0.01, _hover_state(k * 0.01), [0.0, 0.0, -9.80665])
        sim.t_us = 490_000
        sim._refresh_snapshot(telemetry.READS_ALL)
        s = sim.snapshot
        if sensors:
            t_s, pos, vel = suite.local_position()
            assert (s.pos_ned_m, s.vel_ned_mps, s.pos_time_us) == (pos, vel, round(t_s * 1e6))
        else:
            mocap, flow = suite.latest_values("mocap", 0.49), suite.latest_values("flow", 0.49)
            assert (s.pos_ned_m, s.vel_ned_mps) == (mocap[1][0], flow[1][1])
            assert s.pos_time_us == round(mocap[0] * 1e6)


def test_the_px4_sih_preset_uses_the_estimator_north_and_sih_hover() -> None:
    cfg = load_plant_config("px4_sih")
    assert cfg.sensors.local_position.source == "estimator"
    assert cfg.initial.yaw_rad == 0.0  # NED yaw 0: facing north, as PX4 starts
    assert 0.85 <= cfg.clock.rate <= 0.993 and cfg.clock.jitter > 0.0
    opts = SimOptions(offboard_port=free_udp_port(), offboard_local_port=free_udp_port(), gcs_port=0)
    sim = PlantSim(cfg, opts)
    assert sim.params.get("MPC_THR_HOVER") == pytest.approx(0.5, abs=0.002)
    q = sim.vehicle.state.q_frd_ned
    assert math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2)) == pytest.approx(0.0)


@pytest.mark.parametrize("yaw_rad", [0.0, 1.2])
def test_initial_yaw_reaches_the_vehicle_and_attitude(yaw_rad: float) -> None:
    opts = SimOptions(offboard_port=free_udp_port(), offboard_local_port=free_udp_port(), gcs_port=0)
    sim = PlantSim(plant_config_from_mapping({"initial": {"yaw_rad": yaw_rad}}), opts)
    for k in range(3):  # the attitude sensor's first samples, into the snapshot ATTITUDE is built from
        sim.sensors.update_floats(k * 0.01, sim.vehicle.state_floats(), sim.vehicle.specific_force_floats())
    sim.t_us = 20_000
    sim._refresh_snapshot(telemetry.READS_ALL)
    for q in (sim.vehicle.state.q_frd_ned, sim.snapshot.q_frd_ned):  # the truth and what ATTITUDE sends
        q = np.asarray(q, float)
        yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
        assert yaw == pytest.approx(yaw_rad, abs=0.05)  # (the attitude sensor's noise and bias: < 0.05 rad)


@pytest.mark.slow
def test_a_real_plant_in_lockstep_sends_the_estimators_position_over_udp(tmp_path) -> None:
    """LOCAL_POSITION_NED over a real socket from a plant with the estimator source, against the truth in its own
    log: apart from its velocity by the measured band, z off the truth by the seed's offset."""
    conditions = tmp_path / "conditions.yaml"
    conditions.write_text(yaml.safe_dump({"seed": 9, "sensors": ESTIMATOR}))
    with running_plant(tmp_path, "--lockstep", "--lockstep-period-us", str(ls.PERIOD_US),
                       "--conditions", str(conditions)) as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            hover = client.param("MPC_THR_HOVER")
            assert hover is not None
            client.command(511, 32, 20_000)  # MAV_CMD_SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED at 50 Hz
            done: set = set()

            def control(t_s: float, rx):
                if ls.once(t_s, 1.0, done):
                    ls.arm(client)
                if ls.once(t_s, 1.1, done):
                    ls.set_mode(client, px4.OFFBOARD_MODE)
                lp = ls.latest(rx, "LOCAL_POSITION_NED")
                if t_s <= 1.1 or lp is None:
                    return level_q(), 0.0
                return level_q(), _altitude_thrust(hover, lp.z, lp.vz, 1.5)

            rx = ls.fly(client, 30.0, control)
        finally:
            client.close()
    truth = [m.data for m in read_messages(plant.log_path, {"/plant/truth"})]
    lp = [r.msg for r in rx if r.kind == "LOCAL_POSITION_NED"]
    t = np.array([m.time_boot_ms for m in lp]) * 1e-3
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, lp = t[keep], [m for m, k in zip(lp, keep, strict=True) if k]
    pos = np.array([[m.x, m.y, m.z] for m in lp])
    vel = np.array([[m.vx, m.vy, m.vz] for m in lp])
    assert len(t) > 1000 and np.median(np.diff(t)) == pytest.approx(0.02)
    d = inconsistency_mps(t, pos, vel)[t[1:] > 1.0]  # (from the first 50 Hz pair on)
    rms = np.sqrt(np.mean(d**2, axis=0))
    assert np.all((rms >= BAND_MPS[0]) & (rms <= BAND_MPS[1])), rms
    assert np.max(np.linalg.norm(d, axis=1)) < PEAK_MPS
    # at rest on the ground (before the arm), the local z is off the truth by the seed's offset
    tt = np.array([r["t_s"] for r in truth])
    z_truth = np.interp(t, tt, np.array([r["pos_ned_m"][2] for r in truth]))
    z_off = FusedPositionOutput(LocalPositionSpec(source="estimator"), 9).z_offset_m
    rest = t < 1.0
    assert abs(np.mean(pos[rest, 2] - z_truth[rest]) - z_off) < 0.2
    assert abs(z_off) <= 0.4
