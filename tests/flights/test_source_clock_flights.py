"""End-to-end flights (``fly``: the plant and the companion as two processes) for the clock and the EKF's
measurement models (issue 13, items 1 and 2), judged from the logs.

* Real time with the plant's clock at 0.9 of wall time (PX4 lockstep SITL runs at 0.85-0.993): the companion
  measures the rate, its clock does not run ahead, so no stale-state fault; before, the estimate led by 0.1 s
  per second of flight and the stale-state check (0.5 s) tripped a few seconds in.
* Lockstep with LOCAL_POSITION_NED as a fused estimator's output (PX4-EKF2-like drift): ``auto`` detects it
  on the ground and flies the autopilot-estimate model, no false divergence reset; the motion-capture model on
  the same stream resets.
* The autopilot-estimate model still catches a real divergence: a 0.3 m mocap step that stays.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from companion.mission.schema import load_mission
from mpcflight.commands.fly import with_faults
from mpcflight.fly import FlyOptions, fly
from mpcflight.logread import read_messages

pytestmark = pytest.mark.slow


def _hover(name: str, duration_s: float = 4.0, **extra) -> dict:
    data = {"name": name, "vehicle_model": "default_quad", "controller": {"type": "lmpc"},
            "trajectory": {"type": "hover", "position_enu_m": [0.0, 0.0, 1.0], "duration_s": duration_s},
            "takeoff_altitude_m": 1.0, "start_hold_s": 1.0, "end_hold_s": 0.5,
            "plant": {"airframe": "default_quad", "seed": 1}}
    for key, value in extra.items():
        data[key] = {**data[key], **value} if isinstance(value, dict) and key in data else value
    return data


def _flight(tmp_path: Path, data: dict, faults: list[str] = (), realtime: bool = False) -> tuple[Path, int]:
    path = tmp_path / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    mission = with_faults(load_mission(path), list(faults))
    result = fly(mission, path, FlyOptions(realtime=realtime, log_dir=tmp_path / "logs", progress=False))
    assert result.log_path is not None, f"no log (companion rc {result.companion_rc})"
    return result.log_path, result.companion_rc


def _events(log: Path) -> list[tuple[float, str]]:
    """The companion's own events (the autopilot's STATUSTEXT relayed as "PX4: ..." left out)."""
    return [(m.log_time_ns * 1e-9, m.data["message"]) for m in read_messages(log, {"/companion/events"})
            if not m.data["message"].startswith("PX4:")]


@pytest.mark.serial
def test_realtime_against_a_plant_clock_at_0_9_of_wall_time(tmp_path):
    data = _hover("clock_rate_0_9", duration_s=5.0, plant={"clock": {"rate": 0.9}})
    log, rc = _flight(tmp_path, data, realtime=True)
    events = [msg for _, msg in _events(log)]
    assert rc == 0, events
    assert not [m for m in events if "fault" in m or "diverged" in m or "no position measurement" in m], events
    synced = [m for m in events if m.startswith("autopilot clock synced")]
    rate = re.search(r"rate (\d+\.\d+)", synced[0]) if synced else None
    assert rate and abs(float(rate.group(1)) - 0.9) < 0.01, synced
    clock = [m.data for m in read_messages(log, {"/companion/clock"})]
    assert len(clock) >= 5
    assert all(abs(c["rate"] - 0.9) < 0.01 for c in clock if c["rate_measured"])
    # the companion's clock against the plant's own stamps: the newest LOCAL_POSITION_NED it logged, stamped
    # on the autopilot's clock, is never far behind the log time (the companion's estimate of that clock)
    lead = [m.log_time_ns * 1e-9 - m.data["time_boot_ms"] * 1e-3
            for m in read_messages(log, {"mavlink/LOCAL_POSITION_NED"})]
    assert max(lead[len(lead) // 4:]) < 0.1, max(lead)


def test_lockstep_autopilot_estimate_is_detected_and_flies_without_a_false_divergence(tmp_path):
    data = _hover("estimator_auto", duration_s=8.0,
                  plant={"sensors": {"local_position": {"source": "estimator"}}})
    log, rc = _flight(tmp_path, data)
    events = [msg for _, msg in _events(log)]
    assert not [m for m in events if "diverged" in m or "fault" in m], events
    assert rc == 0, events
    assert any(m.startswith("position source:") and "autopilot_estimate" in m for m in events), events


def test_lockstep_the_mocap_model_on_an_autopilot_estimate_resets(tmp_path):
    """The same stream with the motion-capture model forced: the false divergence the issue reported."""
    data = _hover("estimator_mocap", duration_s=8.0, estimation={"source": "mocap"},
                  plant={"sensors": {"local_position": {"source": "estimator"}}})
    log, _ = _flight(tmp_path, data)
    assert [m for _, m in _events(log) if "EKF diverged" in m]


def test_lockstep_mocap_is_detected_on_the_default_plant(tmp_path):
    log, rc = _flight(tmp_path, _hover("mocap_auto", duration_s=2.0))
    events = [msg for _, msg in _events(log)]
    assert rc == 0
    assert any(m.startswith("position source:") and "motion capture; measurement model mocap" in m
               for m in events), events


def test_lockstep_the_autopilot_estimate_model_still_catches_a_position_step_that_stays(tmp_path):
    """A 0.3 m mocap step for 3 s, flown with the autopilot-estimate model: caught within half a second by the
    gated streak (the EKF restarts on it), and again when it goes away."""
    data = _hover("estimate_step", duration_s=8.0, estimation={"source": "autopilot_estimate"},
                  faults={"resume": True})
    log, _ = _flight(tmp_path, data, ["sensor_bias@4+3:sensor=mocap,bias=0.3/0/0"])
    plant = [(m.log_time_ns * 1e-9, m.data["message"]) for m in read_messages(log, {"/plant/events"})]
    t_on = next(t for t, m in plant if m.startswith("fault on: #0"))
    diverged = [t for t, m in _events(log) if "EKF diverged" in m and t >= t_on]
    assert diverged and diverged[0] - t_on < 0.5, diverged
