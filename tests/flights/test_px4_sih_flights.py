"""The plant as PX4 SIH behaves (``plant/conditions/px4_sih.yaml``): what broke the companion on the real PX4.

Flown in lockstep (the preset's clock is a real-time matter, tested in test_source_clock_flights.py): EKF2-like
LOCAL_POSITION_NED whose velocity is biased for seconds against its position, hover at MPC_THR_HOVER 0.5 against
the model's 0.605, a slower attitude loop with 90 ms of dead time, facing north. The companion must fly
Lissajous (2) to its end without a fault or a false divergence reset (issue 13: 30 of 31 PX4 flights were
abandoned by "EKF diverged 3 times within 10 s"); the divergence bound it used then still abandons it here.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.mission.schema import load_mission
from mpcflight.fly import FlyOptions, fly
from mpcflight.logread import read_messages

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


def _lissajous_on_px4_sih(tmp_path: Path, name: str, **extra) -> Path:
    preset = yaml.safe_load((REPO / "plant" / "conditions" / "px4_sih.yaml").read_text())
    preset.pop("clock")
    data = yaml.safe_load((REPO / "missions" / "lissajous_2.yaml").read_text())
    data.update(name=name, start_hold_s=1.0, end_hold_s=0.5, plant={**preset, "seed": 1}, **extra)
    data["trajectory"] = {**data["trajectory"], "duration_s": 12.0}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    result = fly(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
    assert result.log_path is not None, f"no log (companion rc {result.companion_rc})"
    return result.log_path


def _events(log: Path) -> list[str]:
    return [m.data["message"] for m in read_messages(log, {"/companion/events"})
            if m.data.get("name") != "companion.autopilot"]


def test_lissajous_2_on_px4_sih_completes_without_a_false_divergence(tmp_path):
    events = _events(_lissajous_on_px4_sih(tmp_path, "l2_px4_sih"))
    assert any("autopilot_estimate" in m for m in events if m.startswith("position source:")), events
    assert any("MPC_THR_HOVER = 0.500" in m for m in events), events  # the autopilot's hover thrust, read
    assert not [m for m in events if "diverged" in m or m.startswith("fault")], events
    assert "landed and disarmed" in events


def test_the_divergence_bound_of_before_abandons_it(tmp_path):
    """0.25 m/s of position-vs-velocity departure over 2 s (the first autopilot-estimate bound) calls PX4's
    biased velocity a divergence, as the real PX4 SITL showed: three resets, the mission abandoned."""
    log = _lissajous_on_px4_sih(tmp_path, "l2_px4_sih_tight", estimation={"max_departure_mps": 0.25})
    events = _events(log)
    assert len([m for m in events if "EKF diverged" in m]) >= 3, events
    assert any(m.startswith("fault: EKF diverged 3 times") for m in events), events


@pytest.mark.parametrize("model_delay_s", [0.0, 0.09])
def test_the_autopilot_s_dead_time_in_the_vehicle_model_is_predicted_through(tmp_path, model_delay_s):
    """PX4 SIH acts on an attitude setpoint ~90 ms after it arrives (the plant's SIM_LKS_DELAY_US): unmodelled,
    Lissajous (2) tracks at ~8 cm; with ``attitude_delay_s`` in the vehicle model the EKF queues each command
    until it acts and the MPC plans from that instant (0.6 cm, as without any dead time)."""
    model = yaml.safe_load((REPO / "companion" / "vehicle_models" / "default_quad.yaml").read_text())
    model.update(name="quad_with_delay", attitude_delay_s=model_delay_s)
    (tmp_path / "quad_with_delay.yaml").write_text(yaml.safe_dump(model))
    data = yaml.safe_load((REPO / "missions" / "lissajous_2.yaml").read_text())
    data.update(name=f"l2_delay_{model_delay_s:g}", vehicle_model="quad_with_delay.yaml", start_hold_s=1.0,
                end_hold_s=0.5, plant={"airframe": "default_quad", "seed": 1, "params": {"SIM_LKS_DELAY_US": 90000}})
    data["trajectory"] = {**data["trajectory"], "duration_s": 12.0}
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    result = fly(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
    assert result.summary is not None and result.companion_rc == 0, (result.companion_rc, result.plant_rc)
    rmse_cm = 100.0 * result.summary.track.rmse_m
    if model_delay_s:
        assert rmse_cm < 1.5, rmse_cm
    else:
        assert rmse_cm > 3.0, rmse_cm
