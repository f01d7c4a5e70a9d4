"""End-to-end flights: `fly` starts the plant and the companion as two processes over real UDP (lockstep unless
said), then the tests judge the merged MCAP log against the ground truth.

Model mismatch: the plant's true mass and drag are 10 % above the companion's identified model. The companion
calibrates its thrust map with the autopilot's MPC_THR_HOVER, which would absorb the mass error; where a test
wants the observer to see it, the plant's MPC_THR_HOVER stays the model's (an autopilot whose hover thrust was
not re-learnt after the payload was added).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.mission.schema import load_mission
from flightcore.frames import ned_to_enu
from mpcflight.analysis.summary import summarize
from mpcflight.fly import FlyOptions, fly
from mpcflight.logread import inspect, read_messages

pytestmark = pytest.mark.slow
MISSIONS = Path(__file__).resolve().parents[2] / "missions"
MISMATCH = {"mass_scale": 1.1, "drag_scale": 1.1}


def _variant(tmp_path: Path, base: str, name: str, **changes) -> Path:
    data = yaml.safe_load((MISSIONS / f"{base}.yaml").read_text())
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    data["name"] = name
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _fly(tmp_path: Path, mission_path: Path, realtime: bool = False):
    mission = load_mission(mission_path)
    result = fly(mission, mission_path, FlyOptions(realtime=realtime, log_dir=tmp_path / "logs", progress=False))
    assert result.returncode == 0, f"flight failed (companion rc {result.companion_rc})"
    assert result.log_path is not None and result.log_path.exists()
    return result.log_path, summarize(result.log_path)


def test_hover_with_model_mismatch(tmp_path):
    path = _variant(tmp_path, "hover", "hover_mismatch", plant={"airframe": "default_quad", "seed": 2,
                                                                 "mismatch": MISMATCH,
                                                                 "params": {"MPC_THR_HOVER": 0.6051}})
    log_path, s = _fly(tmp_path, path)
    assert s.log_complete
    assert s.track is not None and s.track.rmse_m <= 0.01, f"hover RMS error {100 * s.track.rmse_m:.2f} cm"
    # Lockstep: the plant waits for every setpoint, so a slow solve on a loaded machine is no miss in flight;
    # deadlines are judged in real time (figures: bench/bench_realtime.py; accounting:
    # test_realtime_flight_counts_and_logs_every_deadline_miss).
    assert not s.fallbacks
    info = inspect(log_path)
    for topic in ("/plant/truth", "/plant/attitude_loop", "/plant/setpoint", "/plant/events",
                  "/companion/reference", "/companion/control", "/companion/estimate", "/companion/prediction",
                  "/companion/events", "mavlink/LOCAL_POSITION_NED", "mavlink/HEARTBEAT"):
        assert info.topics.get(topic) and info.topics[topic].message_count > 0, topic
    assert "mission.yaml" in info.attachments and "plant_config.json" in info.attachments
    # The mass mismatch shows up as a downward disturbance of about 0.1 m g once airborne.
    est = [m.data for m in read_messages(log_path, {"/companion/estimate"})]
    dz = np.array([e["dist_enu_n"][2] for e in est[len(est) // 2:]])
    assert dz.mean() == pytest.approx(-0.1 * 1.55 * 9.80665, rel=0.2)
    # The vehicle ended on the ground, disarmed, never below it.
    truth = [m.data for m in read_messages(log_path, {"/plant/truth"})]
    assert truth[-1]["on_ground"]
    assert max(t["pos_ned_m"][2] for t in truth) <= 1e-6


def test_lissajous_2_with_model_mismatch_and_wind(tmp_path):
    half = {"duration_s": 12.0}  # the first half of the period: the suite's time, the same comparison
    calm = _variant(tmp_path, "lissajous_2", "lis2_calm", start_hold_s=4.0, trajectory=half,
                    plant={"airframe": "default_quad", "seed": 3, "mismatch": MISMATCH})
    windy = _variant(tmp_path, "lissajous_2", "lis2_wind", start_hold_s=4.0, trajectory=half,
                     plant={"airframe": "default_quad", "seed": 3, "mismatch": MISMATCH,
                            "wind": {"mean_ned_mps": [1.2, 0.0, 0.0]}})
    _, s_calm = _fly(tmp_path, calm)
    log_wind, s_wind = _fly(tmp_path, windy)
    assert s_calm.track.rmse_m <= 0.03, f"RMSE {100 * s_calm.track.rmse_m:.2f} cm"
    assert s_wind.track.rmse_m <= 1.3 * s_calm.track.rmse_m, (s_calm.track.rmse_m, s_wind.track.rmse_m)
    assert not s_calm.fallbacks and not s_wind.fallbacks
    # The EKF's disturbance in the start hold (settled: last 2 s) against the true aerodynamic force of the wind.
    refs = [m.data for m in read_messages(log_wind, {"/companion/reference"})]
    hold = [r["t_s"] for r in refs if r["phase"] == "start_hold"]
    t0, t1 = hold[-1] - 2.0, hold[-1]
    est = [m.data for m in read_messages(log_wind, {"/companion/estimate"}) if t0 <= m.data["t_s"] <= t1]
    truth = [m.data for m in read_messages(log_wind, {"/plant/truth"}) if t0 <= m.data["t_s"] <= t1]
    d_est = np.mean([e["dist_enu_n"] for e in est], axis=0)
    f_wind = np.mean([ned_to_enu(np.array(t["aero_force_ned_n"])) for t in truth], axis=0)
    # Mass mismatch sits in z; the wind force is horizontal (east in ENU for a wind from... blowing north).
    err = np.linalg.norm(d_est[:2] - f_wind[:2])
    assert np.linalg.norm(f_wind[:2]) > 0.3
    assert err <= 0.1 * np.linalg.norm(f_wind[:2]), (d_est, f_wind)


def test_waypoint_step(tmp_path):
    path = _variant(tmp_path, "waypoint_step", "step_short", trajectory={
        **yaml.safe_load((MISSIONS / "waypoint_step.yaml").read_text())["trajectory"], "repeats": 1})
    log_path, s = _fly(tmp_path, path)
    assert s.track is not None
    refs = [m.data for m in read_messages(log_path, {"/companion/reference"})]
    truth = [m.data for m in read_messages(log_path, {"/plant/truth"})]
    t_true = np.array([t["t_s"] for t in truth])
    p_true = np.array([ned_to_enu(np.array(t["pos_ned_m"])) for t in truth])
    # At the end of the track phase the vehicle has settled on the last waypoint.
    last = [r for r in refs if r["phase"] == "track"][-1]
    i = np.searchsorted(t_true, last["t_s"])
    assert np.linalg.norm(p_true[i] - np.array(last["pos_enu_m"])) < 0.05


def test_realtime_flight_counts_and_logs_every_deadline_miss(tmp_path):
    """In real time the loop keeps its rate and every late setpoint is counted and logged, never absorbed.

    How many misses a machine has is a speed figure, judged by bench/bench_realtime.py (the 60 s flight with zero
    misses of issue 3), not here: a shared 2-core CI machine may stall the process for a tick."""
    path = _variant(tmp_path, "hover", "hover_rt", trajectory={"type": "hover", "position_enu_m": [0, 0, 1.0],
                                                               "duration_s": 6.0})
    log_path, s = _fly(tmp_path, path, realtime=True)
    assert s.duration_s >= 11.0
    assert s.control_ticks > 0.9 * 40 * 6
    controls = [m.data for m in read_messages(log_path, {"/companion/control"})]
    assert len(controls) == s.control_ticks
    dt_s = 1.0 / 40.0
    # The rule (companion/flight/track.py): missed when lateness plus solve time passes the period.
    for c in controls:
        assert c["deadline_miss"] == (max(c["late_s"], 0.0) + c["solve_time_s"] > dt_s), c
    assert s.deadline_misses == sum(c["deadline_miss"] for c in controls)
    late = np.array([c["late_s"] for c in controls])
    # Real time: the timer runs on the wall clock, so some lateness is seen; it is not all one stall.
    assert np.all(np.isfinite(late)) and float(np.median(late)) < dt_s
