"""The shipped missions that push the vehicle hardest fly to completion: no EKF divergence, no fault, landed.

polygon_agile, zigzag (10.1 m/s² ramps, above the quad's ~6.4 m/s²), screw_agile, and the way-point steps on
the slow-attitude plant (an infinite-acceleration reference) make the NMPC command bang-bang: full thrust and
the tilt limit, reversed a tick later. The vehicle follows them through motor lag and a saturated attitude
loop, which eq. 1 does not have. Until the EKF carried the input-lag uncertainty (companion/estimation/ekf.py)
these were abandoned as "EKF diverged 3 times within 10 s" while the estimate was within 2 cm of the truth.

Every other shipped mission is flown by ``python bench/bench_missions.py`` (a table, not a test: together they
take ~6 CPU minutes); the calmer ones are also flown by test_fly_e2e.py and ``make fly``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.mission.schema import load_mission
from mpcflight.fly import FlyOptions, fly_in_process
from mpcflight.logread import read_messages

pytestmark = pytest.mark.slow
MISSIONS = Path(__file__).resolve().parents[2] / "missions"
# Worst tracking error allowed over the track phase (m): the agile ones overshoot their 10 m/s² corners.
CASES = {"polygon_agile": 0.15, "zigzag": 0.2, "screw_agile": 0.12, "waypoint_step_lag": None}
# polygon_agile is `controller: auto`, and the recipe's budget rule times the LMPC on the wall clock: its p99
# sits at the 15 ms budget (13.9-15.1 ms on the development machines), so a quiet machine flies the LMPC (AF_LMPC
# 71 % >= 50 %; 19 cm at the corners) and a loaded one the NMPC (6.7 cm). Whichever flew is held to its bound.
LMPC_CASES = {"polygon_agile": 0.2}


@pytest.mark.parametrize("name", list(CASES))
def test_agile_mission_flies_to_completion(tmp_path: Path, name: str) -> None:
    path = MISSIONS / f"{name}.yaml"
    if name == "waypoint_step_lag":  # two of its five identical step pairs
        data = yaml.safe_load(path.read_text())
        data["trajectory"]["repeats"] = 2
        path = tmp_path / path.name
        path.write_text(yaml.safe_dump(data, sort_keys=False))
    result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
    s = result.summary
    assert s is not None and s.log_complete
    messages = [f"{e.kind}: {e.message}" for e in s.events if e.source == "/companion/events"]
    assert result.returncode == 0, messages
    assert not [m for m in messages if m.startswith("fault") or "diverged" in m], messages
    assert "land: mission complete: landing" in messages
    assert s.estimate.rmse_m < 0.01 and s.estimate.max_m < 0.05  # the estimate was never the problem
    flown = {m.data["controller"].split(":")[0] for m in read_messages(s.path, {"/companion/control"})}
    bound = LMPC_CASES.get(name, CASES[name]) if "lmpc" in flown else CASES[name]
    if bound is not None:
        assert s.track.max_m < bound, f"max error {100 * s.track.max_m:.1f} cm ({', '.join(sorted(flown))})"
    truth = [m.data for m in read_messages(s.path, {"/plant/truth"})]
    assert truth[-1]["on_ground"] and max(t["pos_ned_m"][2] for t in truth) <= 1e-6
    assert np.isfinite([t["pos_ned_m"] for t in truth]).all()
