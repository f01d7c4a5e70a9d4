"""The identification mission flown on the plant (two processes, lockstep), then `mpcflight identify` on its
log: the fitted parameters against the plant's own (``mpcflight.identify.step_response``, first order plus dead
time), an axis the flight did not excite refused by name, and the fit in `analyze --report`."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.mission.schema import load_mission
from companion.model.vehicle_model import load_vehicle_model
from mpcflight.cli import main
from mpcflight.fly import FlyOptions, fly
from mpcflight.identify.step_response import fit_first_order_delay, identify, linear_drag_ned
from plant.autopilot.attitude_control import ATTITUDE_DEFAULTS
from plant.autopilot.position_control import POSITION_DEFAULTS
from plant.dynamics.airframe import load_airframe

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("identify_flight")
    data = yaml.safe_load(Path("missions/identify.yaml").read_text())
    # roll, yaw and thrust pulses only, one each, and no climb: pitch is excited by the legs alone (the MPC's own
    # commands) and the vertical drag by nothing
    data["trajectory"] |= {"axes": ["roll", "yaw", "thrust"], "repeats_per_axis": 1, "leg_m": 2.5,
                           "climb_m": 0.0}
    path = tmp / "identify_short.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    result = fly(load_mission(path), path, FlyOptions(log_dir=tmp / "logs", progress=False))
    assert result.returncode == 0 and result.log_path is not None
    return result.log_path, tmp


@pytest.fixture(scope="module")
def truth():
    airframe = load_airframe("default_quad")
    result = identify(airframe, dict(ATTITUDE_DEFAULTS) | dict(POSITION_DEFAULTS))
    return {axis: fit_first_order_delay(result["records"][axis]) for axis in ("roll", "yaw")} | {
        "hover": result["hover_thrust"], "drag_x": float(linear_drag_ned(airframe)[1])}  # ENU x is NED y


def test_identify_recovers_the_plant_and_refuses_the_vertical_drag(flight, truth, capsys):
    log, tmp = flight
    out = tmp / "model.yaml"
    rc = main(["identify", str(log), "--out", str(out), "--dead-time"])  # the parameters as fitted
    printed = capsys.readouterr().out
    assert rc == 1, printed  # no vertical motion: its drag refused, the rest identified
    assert "drag_z: REFUSED, no vertical motion" in printed and printed.count("REFUSED") == 1, printed
    model = load_vehicle_model(out)
    assert model.hover_thrust == pytest.approx(truth["hover"], rel=0.03)
    assert model.roll.tau_s == pytest.approx(truth["roll"].tau_s, rel=0.10)
    assert model.roll.gain == pytest.approx(truth["roll"].gain, rel=0.05)
    assert model.attitude_delay_s == pytest.approx(truth["roll"].delay_s, abs=0.011)
    assert model.yaw.tau_s == pytest.approx(truth["yaw"].tau_s, rel=0.15)
    assert model.drag[0] == pytest.approx(truth["drag_x"], rel=0.20)
    assert model.pitch.tau_s == pytest.approx(truth["roll"].tau_s, rel=0.10)  # the quad is symmetric
    assert model.drag[1] == pytest.approx(truth["drag_x"], rel=0.20)
    assert model.drag[2] == load_vehicle_model("default_quad").drag[2]  # kept from the base model
    assert model.measurement_noise is not None and model.measurement_noise.position_m == pytest.approx(0.0015,
                                                                                                      rel=0.2)


def test_the_report_shows_the_fit(flight, capsys):
    log, tmp = flight
    assert main(["analyze", str(log), "--report", "--report-dir", str(tmp / "report")]) == 0
    capsys.readouterr()
    page = next((tmp / "report").glob("*.html")).read_text()
    assert "Identification (mpcflight identify on this log)" in page and "alt='identification fits'" in page
    assert "roll attitude: tau_s" in page
