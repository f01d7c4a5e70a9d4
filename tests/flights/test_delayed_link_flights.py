"""Flights through `fly` on a delayed link and with the velocity sensor gone, judged from the plant's truth.

* Real time, 27 ms + 10 ms jitter each way on a moving Lissajous: the companion's clock is the autopilot's
  (TIMESYNC, companion/estimation/clock.py) and its commands act in the EKF when they act on the vehicle, so
  there is no EKF divergence reset and tracking stays within centimetres. Before that, the same flight rang
  vertically and reset the EKF three times in three seconds (docs/faults.md, "Latency in real time").
* Lockstep, a flow dropout: LOCAL_POSITION_NED carries NaN velocity ("unknown", not a frozen value), the
  integer messages their documented substitutes, and the companion flies on, on position alone.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.mission.schema import load_mission
from mpcflight.analysis.summary import summarize
from mpcflight.commands.fly import with_faults
from mpcflight.fly import FlyOptions, fly
from mpcflight.logread import read_messages

pytestmark = pytest.mark.slow


def _flight(tmp_path: Path, data: dict, specs: list[str], realtime: bool) -> Path:
    path = tmp_path / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    mission = with_faults(load_mission(path), specs)
    result = fly(mission, path, FlyOptions(realtime=realtime, log_dir=tmp_path / "logs", progress=False))
    assert result.log_path is not None, f"no log (companion rc {result.companion_rc})"
    assert result.companion_rc == 0, [m.data["message"] for m in read_messages(result.log_path, {"/companion/events"})]
    return result.log_path


def _events(log: Path, topic: str) -> list[tuple[float, str]]:
    """The process's own events (not the autopilot's STATUSTEXT the companion relays as companion.autopilot)."""
    return [(m.log_time_ns * 1e-9, m.data["message"]) for m in read_messages(log, {topic})
            if m.data.get("name") != "companion.autopilot"]


def _fault_window(log: Path) -> tuple[float, float]:
    plant = _events(log, "/plant/events")
    (t_on,) = [t for t, msg in plant if msg.startswith("fault on: #0")]
    (t_off,) = [t for t, msg in plant if msg.startswith("fault off: #0")]
    return t_on, t_off


def test_realtime_latency_on_a_moving_reference_needs_no_ekf_reset(tmp_path):
    """Lissajous (1) of the paper (its first 9 s), 27 ms + U(0, 10) ms each way over 7 s of the track."""
    lissajous = yaml.safe_load((Path(__file__).parents[2] / "missions" / "lissajous_1.yaml").read_text())
    data = {**lissajous, "name": "latency_rt", "start_hold_s": 0.5, "end_hold_s": 0.5}
    data["trajectory"] = {**lissajous["trajectory"], "duration_s": 9.0}
    log = _flight(tmp_path, data, ["latency@3+7:delay_ms=27,jitter_ms=10"], realtime=True)
    t_on, t_off = _fault_window(log)
    assert t_off - t_on == pytest.approx(7.0, abs=0.05)
    companion = [msg for _, msg in _events(log, "/companion/events")]
    assert not [m for m in companion if "diverged" in m or "fault" in m], companion
    assert any("mission complete" in m or "landing" in m for m in companion)
    # The link was slow: setpoints reached the plant ~32 ms after the instant they were computed for (the
    # companion stamps them with its estimate of the autopilot's clock), against ~0 outside the fault.
    lag = np.array([(s["t_s"], s["t_s"] - s["stamp_ms"] * 1e-3) for s in
                    (m.data for m in read_messages(log, {"/plant/setpoint"}))])
    in_fault = lag[(lag[:, 0] > t_on + 0.5) & (lag[:, 0] < t_off)]
    assert 0.020 < float(np.median(in_fault[:, 1])) < 0.060
    s = summarize(log)
    assert s.track is not None and s.track.count > 300
    assert s.track.rmse_m < 0.02 and s.track.max_m < 0.05, s.track  # no-fault flight: ~0.3 cm RMSE, 1.1 cm max
    assert s.estimate is not None and s.estimate.max_m < 0.03, s.estimate


def _nan(v: object) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def test_flow_dropout_is_velocity_unknown_and_flown_through_on_position(tmp_path):
    data = {
        "name": "flow_dropout", "vehicle_model": "default_quad", "controller": {"type": "lmpc"},
        "trajectory": {"type": "hover", "position_enu_m": [0.0, 0.0, 1.0], "duration_s": 6.0},
        "takeoff_altitude_m": 1.0, "start_hold_s": 0.5, "end_hold_s": 0.2,
        "plant": {"airframe": "default_quad", "seed": 4},
        # the GPS-style streams the companion does not read, asked for to see what the plant sends in them
        "stream_rates_hz": {"GLOBAL_POSITION_INT": 50.0, "GPS_RAW_INT": 5.0},
    }
    log = _flight(tmp_path, data, ["sensor_dropout@3.5+2:sensor=flow"], realtime=False)
    t_on, t_off = _fault_window(log)

    def during(topic: str) -> tuple[list[dict], list[dict]]:
        inside, outside = [], []
        for m in read_messages(log, {topic}):
            t = m.log_time_ns * 1e-9
            if t_on + 0.05 < t < t_off:  # the first samples after the start may still be on the way
                inside.append(m.data)
            elif t < t_on - 0.05 or t > t_off + 0.1:
                outside.append(m.data)
        return inside, outside

    lpn_in, lpn_out = during("mavlink/LOCAL_POSITION_NED")
    assert len(lpn_in) > 50 and lpn_out
    assert all(_nan(m[k]) for m in lpn_in for k in ("vx", "vy", "vz")), lpn_in[:3]
    assert all(not _nan(m[k]) for m in lpn_in for k in ("x", "y", "z"))  # the position goes on
    assert all(not _nan(m[k]) for m in lpn_out for k in ("vx", "vy", "vz"))
    gpi_in, _ = during("mavlink/GLOBAL_POSITION_INT")
    assert gpi_in and all((m["vx"], m["vy"], m["vz"]) == (0, 0, 0) for m in gpi_in)  # no "unknown" in int16
    gps_in, _ = during("mavlink/GPS_RAW_INT")
    assert gps_in and all(m["vel"] == 65535 and m["cog"] == 65535 for m in gps_in)  # MAVLink's "unknown"
    # A safe outcome: the companion used the positions (no stale-state fault, no divergence reset), finished
    # the mission, and the vehicle stayed at its hover point.
    companion = [msg for _, msg in _events(log, "/companion/events")]
    assert not [m for m in companion if "diverged" in m or "fault" in m or "rejected" in m], companion
    assert any("mission complete" in m or "landing" in m for m in companion)
    truth = [m.data for m in read_messages(log, {"/plant/truth"})]
    err = [np.linalg.norm(np.array(x["pos_ned_m"]) - [0.0, 0.0, -1.0]) for x in truth if t_on <= x["t_s"] <= t_off + 1]
    assert max(err) < 0.1
    estimates = [m.data for m in read_messages(log, {"/companion/estimate"})]
    assert all(np.all(np.isfinite(e["vel_enu_mps"])) for e in estimates)
