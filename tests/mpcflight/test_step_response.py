"""Attitude-loop identification: the fit itself, the identified default_quad loop, and the model file CLI."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from companion.model.vehicle_model import load_vehicle_model
from mpcflight.identify.step_response import (
    AXES,
    StepRecord,
    first_order_response,
    fit_first_order,
    identify,
    main,
)
from plant.dynamics.airframe import load_airframe

AF = load_airframe("default_quad")


@pytest.fixture(scope="module")
def result() -> dict:
    return identify(AF)


def test_fit_recovers_a_known_first_order_system() -> None:
    """A response integrated independently (scipy ODE) of t_dot = (K u - t)/tau is fitted back exactly."""
    tau, gain, step = 0.18, 0.93, math.radians(4.0)
    t = np.arange(0.0, 1.5, 0.01)
    sol = solve_ivp(lambda _t, x: [(gain * step - x[0]) / tau], (0.0, 1.5), [0.0], t_eval=t, rtol=1e-10)
    offset = 0.3  # the fit works relative to the angle at the step
    record = StepRecord("roll", step, t, sol.y[0] + offset, offset, 0.6)
    fit = fit_first_order(record)
    assert fit.tau_s == pytest.approx(tau, rel=1e-4)
    assert fit.gain == pytest.approx(gain, rel=1e-4)
    assert fit.fit_rms_rad < 1e-6
    # 10-90 % rise time of a first-order system is tau ln 9.
    assert fit.rise_time_s == pytest.approx(tau * math.log(9.0), abs=0.011)
    assert fit.overshoot == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("axis", AXES)
def test_identified_loop_is_plausible(result: dict, axis: str) -> None:
    fit = result[axis]
    assert 0.0 < fit.tau_s < 0.5
    assert fit.gain == pytest.approx(1.0, abs=0.1)
    assert fit.fit_rms_rel < 0.1, "first-order model should describe the loop to within 10 % RMS of the step"


@pytest.mark.parametrize("axis", AXES)
def test_fitted_model_reproduces_the_measured_response(result: dict, axis: str) -> None:
    record: StepRecord = result["records"][axis]
    fit = result[axis]
    measured = record.angle_rad - record.initial_rad
    model = first_order_response(record.t_s, fit.tau_s, fit.gain, record.step_rad)
    # A first-order model cannot follow the first few samples of the S-shaped start (rate loop and motor
    # lag); over the record it stays close.
    error = model - measured
    assert np.sqrt(np.mean(error**2)) < 0.08 * abs(record.step_rad)
    assert np.max(np.abs(error)) < 0.25 * abs(record.step_rad)
    assert np.max(np.abs(error[record.t_s >= 3.0 * fit.tau_s])) < 0.05 * abs(record.step_rad)
    # The measurement itself: it really moved by the step and settled there.
    assert np.mean(measured[-20:]) == pytest.approx(record.step_rad, rel=0.05)


def test_roll_and_pitch_fits_are_faster_than_yaw(result: dict) -> None:
    """MC_ROLL_P = MC_PITCH_P = 6.5 vs MC_YAW_P = 2.8: roll/pitch time constants near 1/6.5 s, yaw slower."""
    assert result["roll"].tau_s < result["yaw"].tau_s
    assert result["roll"].tau_s == pytest.approx(1.0 / 6.5, rel=0.35)


def test_hover_thrust_is_measured(result: dict) -> None:
    assert result["hover_thrust"] == pytest.approx(AF.hover_thrust_norm, rel=0.01)


def test_cli_writes_a_valid_scaled_vehicle_model(tmp_path: Path, result: dict, capsys) -> None:
    path = tmp_path / "model.yaml"
    assert main(["--airframe", "default_quad", "--write", str(path), "--scale", "1.1"]) == 0
    printed = capsys.readouterr().out
    for axis in AXES:
        assert axis in printed
    model = load_vehicle_model(path)  # the companion's own loader and schema
    assert model.mass_kg == pytest.approx(1.1 * AF.mass_kg)
    np.testing.assert_allclose(
        model.drag, 1.1 * np.abs(result["drag_lin_ned_n_per_mps"][[1, 0, 2]]), rtol=1e-5
    )
    assert model.roll.tau_s == pytest.approx(result["roll"].tau_s, rel=1e-4)
    assert model.hover_thrust == pytest.approx(result["hover_thrust"], rel=1e-4)
    assert model.limits.max_thrust_n == pytest.approx(AF.max_thrust_n)


def test_cli_reports_a_bad_airframe(tmp_path: Path, capsys) -> None:
    assert main(["--airframe", str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml" in capsys.readouterr().err
