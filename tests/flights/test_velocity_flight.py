"""Velocity setpoints end to end (issue 18): the gates mission flown in lockstep on the plant by seed 003's velocity
MPC and by its "No MPC" feedforward, both sending SET_POSITION_TARGET_LOCAL_NED (velocity and yaw only) that the
plant's own velocity loop flies, with the EKF still running on what the vehicle does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.link.connection import VELOCITY_YAW_ONLY
from companion.mission.schema import load_mission
from mpcflight.analysis.summary import summarize
from mpcflight.fly import FlyOptions, fly_in_process
from mpcflight.logread import read_messages

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]


def _fly(tmp_path: Path, kind: str) -> tuple[Path, int]:
    data = yaml.safe_load((ROOT / "missions" / "gates.yaml").read_text())
    data |= {"name": f"gates_{kind}", "controller": {"type": kind}, "end_hold_s": 1.0}
    path = tmp_path / f"gates_{kind}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
    assert result.log_path is not None
    return result.log_path, result.companion_rc


def test_the_gates_fly_on_velocity_setpoints_and_the_mpc_beats_the_feedforward(tmp_path: Path) -> None:
    rmse = {}
    for kind in ("velocity_mpc", "feedforward"):
        log, rc = _fly(tmp_path, kind)
        assert rc == 0
        s = summarize(log)
        assert s.fallbacks == {} and s.deadline_misses == 0
        events = [m.data["message"] for m in read_messages(log, {"/companion/events"})]
        assert any("landed and disarmed" in msg for msg in events), events
        targets = [m.data for m in read_messages(log, {"/plant/mavlink_rx/SET_POSITION_TARGET_LOCAL_NED"})]
        assert len(targets) > 200, "the track went out as velocity targets"
        # the take-off and the holds on attitude targets (the default approach, the NMPC), the track on velocity
        controllers = {m.data["controller"] for m in read_messages(log, {"/companion/control"})}
        assert controllers == {"nmpc", kind}, controllers
        assert {int(t["type_mask"]) for t in targets} == {VELOCITY_YAW_ONLY}
        speeds = np.linalg.norm([[t["vx"], t["vy"], t["vz"]] for t in targets], axis=1)
        assert np.all(np.isfinite(speeds)) and speeds.max() < 3.0
        estimates = [m.data for m in read_messages(log, {"/companion/estimate"})]
        assert len(estimates) > 200, "the EKF runs and is logged"
        assert s.track is not None
        rmse[kind] = s.track.rmse_m
    assert rmse["velocity_mpc"] < 0.10 and rmse["velocity_mpc"] < 0.5 * rmse["feedforward"]
