"""`mpcflight identify`'s fits on synthetic flights whose parameters are known (tests/identify_synthetic.py):
every parameter recovered, and a flight that cannot identify one refused by name."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from companion.model.vehicle_model import load_vehicle_model
from mpcflight.cli import main
from mpcflight.identify import fit
from mpcflight.identify.model_fit import identify, model_yaml
from mpcflight.identify.project_log import read_project_log
from tests.identify_synthetic import Truth, simulate, write_project_mcap

TRUTH = Truth()


@pytest.fixture(scope="module")
def flight():
    return simulate(TRUTH, seed=3)


@pytest.mark.parametrize("axis", fit.AXES)
def test_attitude_axis_recovered(flight, axis):
    i = fit.AXES.index(axis)
    res = fit.fit_attitude_axis([flight], axis)
    assert isinstance(res, fit.Fit), res
    p = res.params
    assert p["tau_s"].value == pytest.approx(TRUTH.tau_s[i], rel=0.08)
    assert p["gain"].value == pytest.approx(TRUTH.gain[i], rel=0.04)
    assert abs(p["delay_s"].value - TRUTH.delay_s[i]) <= 0.011
    lo, hi = p["delay_s"].ci95
    assert lo <= p["delay_s"].value <= hi
    assert res.r2 > 0.9
    assert [s for s in res.segments if s.startswith(axis)], res.segments


def test_hover_thrust_drag_and_noise_recovered(flight):
    vertical = fit.fit_vertical([flight])
    assert isinstance(vertical, fit.Fit), vertical
    hover = vertical.params["hover_thrust"]
    # the log's MPC_THR_HOVER says 8 % more: the acceleration evidence wins
    assert hover.value == pytest.approx(TRUTH.hover_thrust, rel=0.01)
    assert hover.ci95[0] < hover.value < hover.ci95[1]
    assert vertical.params["drag_z_per_kg"].value == pytest.approx(TRUTH.drag_per_kg[2], rel=0.25)
    for axis in (0, 1):
        drag = fit.fit_horizontal_drag([flight], hover.value, axis)
        assert isinstance(drag, fit.Fit), drag
        label = "xyz"[axis]
        assert drag.params[f"drag_{label}_per_kg"].value == pytest.approx(TRUTH.drag_per_kg[axis], rel=0.1)
        assert drag.params[f"bias_{label}_mps2"].value == pytest.approx(TRUTH.wind_acc_mps2[axis], abs=0.02)
    noise = fit.measurement_noise([flight])
    assert noise["position_m"].value == pytest.approx(TRUTH.noise["pos"], rel=0.1)
    assert noise["velocity_mps"].value == pytest.approx(TRUTH.noise["vel"], rel=0.1)
    assert noise["attitude_rad"].value == pytest.approx(TRUTH.noise["att"], rel=0.15)


def test_no_excitation_is_refused_by_name():
    from dataclasses import replace

    quiet = simulate(replace(TRUTH, wind_acc_mps2=(0.0, 0.0, 0.0)), excite=("roll",), legs=False, seed=1,
                     wander_rad=0.0)
    assert isinstance(fit.fit_attitude_axis([quiet], "roll"), fit.Fit)
    for axis in ("pitch", "yaw"):
        res = fit.fit_attitude_axis([quiet], axis)
        assert isinstance(res, fit.Refused) and "no excitation" in res.reason and axis in res.reason, res
    drag = fit.fit_horizontal_drag([quiet], TRUTH.hover_thrust, 0)
    assert isinstance(drag, fit.Refused) and drag.parameter == "drag_x" and "leg_m" in drag.reason


def test_too_short_is_refused():
    short = simulate(TRUTH, duration_s=4.0, seed=2)
    res = fit.fit_attitude_axis([short], "roll")
    assert isinstance(res, fit.Refused) and "only" in res.reason and "s of flight" in res.reason
    assert isinstance(fit.fit_vertical([short]), fit.Refused)


def test_saturated_thrust_is_no_evidence():
    flight = simulate(TRUTH, seed=4)
    pinned = type(flight.thrust_cmd)(flight.thrust_cmd.t_s, np.ones(len(flight.thrust_cmd)))
    from dataclasses import replace

    res = fit.fit_vertical([replace(flight, thrust_cmd=pinned)])
    assert isinstance(res, fit.Refused) and res.parameter == "hover_thrust"


def test_model_from_fits_loads_as_a_vehicle_model(flight, tmp_path):
    base = load_vehicle_model("default_quad").model_copy(update={"attitude_delay_s": 0.2})
    lag = identify([flight], base).model  # the default: a first-order lag of tau + dead time, no dead time
    assert lag.attitude_delay_s == 0.0 and lag.thrust_delay_s is None
    assert lag.roll.tau_s == pytest.approx(TRUTH.tau_s[0] + TRUTH.delay_s[0], rel=0.08)
    ident = identify([flight], base, dead_time=True)
    assert not ident.refused, ident.refused
    m = ident.model
    assert m.roll.tau_s == pytest.approx(TRUTH.tau_s[0], rel=0.08)
    # the synthetic thrust acts 30 ms late (the setpoint then held); 50 Hz velocity with 3 cm/s noise says so
    # within its interval
    delay = ident.fit_named("vertical").params["thrust_delay_s"]
    assert delay.ci95[0] <= 0.03 <= delay.ci95[1] and m.thrust_delay_s == delay.value
    assert m.mass_kg == TRUTH.mass_kg  # the series' own mass
    assert m.hover_thrust == pytest.approx(TRUTH.hover_thrust, rel=0.01)
    assert m.drag[0] == pytest.approx(TRUTH.drag_per_kg[0] * TRUTH.mass_kg, rel=0.1)
    assert m.attitude_delay_s == pytest.approx(0.04, abs=0.011)
    assert m.measurement_noise is not None and m.measurement_noise.position_m == pytest.approx(0.002, rel=0.1)
    # full thrust follows the identified map; the limits keep their share of it
    assert m.limits.max_thrust_n / m.max_thrust_full_n == pytest.approx(25.12 / 25.12, rel=1e-3)
    path = tmp_path / "model.yaml"
    path.write_text(model_yaml(ident))
    text = path.read_text()
    assert text.startswith("# Identified by `mpcflight identify`") and "R²" in text and "roll_0" in text
    assert load_vehicle_model(path) == m


def test_cli_on_a_project_log_writes_the_model_a_mission_flies(flight, tmp_path, capsys):
    log = write_project_mcap(flight, tmp_path / "flight.mcap", load_vehicle_model("default_quad").model_dump())
    series = read_project_log(log)
    assert series.segments and series.flying and series.hover_thrust_param == ("MPC_THR_HOVER", pytest.approx(
        TRUTH.hover_thrust * 1.08))
    out, report = tmp_path / "fitted.yaml", tmp_path / "fit.json"
    rc = main(["identify", str(log), "--out", str(out), "--json", str(report), "--mass-kg", "2.0", "--name", "mine"])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    assert "roll attitude: tau_s" in printed and "REFUSED" not in printed
    model = load_vehicle_model(out)
    assert model.name == "mine" and model.mass_kg == 2.0
    assert model.roll.tau_s == pytest.approx(TRUTH.tau_s[0] + TRUTH.delay_s[0], rel=0.08)
    assert "model written: attitude as a first-order lag" in printed
    data = json.loads(report.read_text())
    assert data["fits"]["vertical"]["params"]["hover_thrust"]["value"] == pytest.approx(TRUTH.hover_thrust, rel=0.01)
    mission = tmp_path / "m.yaml"
    mission.write_text(yaml.safe_dump({"name": "m", "vehicle_model": str(out),
                                       "trajectory": {"type": "hover", "position_enu_m": [0, 0, 1],
                                                      "duration_s": 1.0}}))
    assert main(["check", str(mission)]) == 0


def test_cli_refusals_and_bad_logs(tmp_path, capsys):
    from dataclasses import replace

    quiet = simulate(replace(TRUTH, wind_acc_mps2=(0.0, 0.0, 0.0)), excite=("roll", "thrust"), legs=False, seed=5,
                     wander_rad=0.0)
    log = write_project_mcap(quiet, tmp_path / "quiet.mcap")
    out = tmp_path / "m.yaml"
    rc = main(["identify", str(log), "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 1, printed
    assert "pitch attitude: REFUSED, no excitation" in printed and "drag_x: REFUSED" in printed, printed
    base = load_vehicle_model("default_quad")
    model = load_vehicle_model(out)  # written, with the base model's values where refused
    assert model.pitch == base.pitch and model.drag[0] == base.drag[0]
    assert "# drag_x: REFUSED" in out.read_text()
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log at all")
    assert main(["identify", str(junk), str(tmp_path / "none.ulg")]) == 2
    err = capsys.readouterr().err
    assert "junk.mcap: not a mcap file" in err and "none.ulg: no such log file" in err
    assert main(["identify", str(log), "--mass-kg", "nan"]) == 2
    assert "--mass-kg" in capsys.readouterr().err


def test_identified_noise_reaches_the_ekf():
    from companion.estimation.sources import measurement_model
    from companion.mission.schema import EstimationConfig
    from companion.model.vehicle_model import MeasurementNoise

    noise = MeasurementNoise(position_m=0.004, velocity_mps=0.1, attitude_rad=0.01)
    model = measurement_model("mocap", EstimationConfig(), noise)
    assert (model.ekf.r_pos_m, model.ekf.r_vel_mps, model.ekf.r_att_rad) == (0.004, 0.1, 0.01)
    # the mission's estimation block still has the last word
    model = measurement_model("mocap", EstimationConfig(position_noise_m=0.001), noise)
    assert model.ekf.r_pos_m == 0.001 and model.ekf.r_vel_mps == 0.1
    assert math.isclose(measurement_model("mocap").ekf.r_pos_m, 0.002)
    # an autopilot's estimate wanders: its identified white noise may raise the source's numbers, never lower
    default = measurement_model("autopilot_estimate").ekf
    tiny = MeasurementNoise(position_m=0.0005, velocity_mps=0.9)
    model = measurement_model("autopilot_estimate", EstimationConfig(), tiny).ekf
    assert model.r_pos_m == default.r_pos_m and model.r_vel_mps == 0.9


def test_a_noise_free_source_is_written_at_the_noise_floor():
    from dataclasses import replace

    from mpcflight.identify.model_fit import NOISE_FLOOR, report_lines

    quiet = simulate(replace(TRUTH, noise={"pos": 1e-6, "vel": 1e-6, "att": 1e-6}), seed=6)
    ident = identify([quiet], load_vehicle_model("default_quad"))
    assert ident.noise["position_m"].value < 1e-5
    assert ident.model.measurement_noise.position_m == NOISE_FLOOR["position_m"]
    assert any("written at its floor" in line for line in report_lines(ident))
