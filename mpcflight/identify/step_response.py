"""Identify the closed attitude loop as the companion's first-order model t_dot = (K t_cmd - t) / tau.

The real loop is flown: the true Multirotor under the AttitudeController at 100 Hz (no MAVLink), hovering on a
simple altitude hold, is given a step of a few degrees in roll, in pitch and in yaw. ``tau`` and ``K`` are
fitted by least squares (scipy) to each measured response, and the fit residual says how well a first-order
model describes the loop. Angles are Euler Z-Y-X of ``q_frd_ned``; tau and K do not depend on the sign
conventions, so they carry over to the companion's ENU/FLU angles unchanged.

The model file written with ``--write`` also carries a linear drag per world axis: the secant of the plant's
drag (body drag, linear + quadratic, plus rotor drag at hover rotor speed) at ``DRAG_FIT_SPEED_MPS``, i.e.
``c = |F_drag(v)| / v`` at v = 1 m/s, a typical speed of the paper's indoor flights. Mass and drag can be
scaled (``--scale``) to produce deliberately mismatched models.

    python -m mpcflight.identify.step_response [--airframe default_quad] [--write PATH] [--scale 1.1]
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from rich.console import Console
from rich.table import Table
from scipy.optimize import least_squares

from companion.model.vehicle_model import VehicleModel
from flightcore.frames import euler_zyx_from_wxyz, ned_to_enu, wrap_pi, wxyz_from_euler_zyx
from plant.autopilot.attitude_control import ATTITUDE_DEFAULTS, AttitudeController
from plant.autopilot.param_values import merged_params
from plant.autopilot.position_control import POSITION_DEFAULTS
from plant.dynamics.airframe import GRAVITY_MPS2, Airframe, load_airframe
from plant.dynamics.multirotor import Multirotor, VehicleState

CONTROL_DT_S = 0.01
AXES = ("roll", "pitch", "yaw")
STEP_DEFAULTS_RAD = {"roll": math.radians(5.0), "pitch": math.radians(5.0), "yaw": math.radians(10.0)}
RECORD_S = {"roll": 1.5, "pitch": 1.5, "yaw": 2.5}
SETTLE_S = 3.0
DRAG_FIT_SPEED_MPS = 1.0
_START_POS_NED_M = (0.0, 0.0, -20.0)
# Altitude hold during the steps (1/s^2, 1/s, 1/s^3): keeps z while the attitude is identified.
_ALT_KP, _ALT_KD, _ALT_KI = 4.0, 3.0, 2.0


@dataclass(frozen=True)
class StepRecord:
    """One flown step: time since the step (s), commanded and measured angle of the axis (rad)."""

    axis: str
    step_rad: float
    t_s: np.ndarray
    angle_rad: np.ndarray
    initial_rad: float
    hover_thrust: float  # mean collective thrust that held altitude before the step


@dataclass(frozen=True)
class FirstOrderFit:
    tau_s: float
    gain: float
    rise_time_s: float  # 10 % -> 90 % of the final value
    overshoot: float  # (peak - final) / final, 0 if none
    fit_rms_rad: float
    step_rad: float

    @property
    def fit_rms_rel(self) -> float:
        return self.fit_rms_rad / abs(self.step_rad)


def first_order_response(t_s: np.ndarray, tau_s: float, gain: float, step_rad: float) -> np.ndarray:
    """Response of t_dot = (K t_cmd - t)/tau from rest to a step of ``step_rad`` applied at t = 0."""
    return gain * step_rad * (1.0 - np.exp(-np.asarray(t_s) / tau_s))


class _AltitudeHold:
    """PID on altitude around a hover-thrust guess, divided by the tilt so the vertical force is kept; the
    integral makes the thrust that holds altitude a measurement, not the guess."""

    def __init__(self, z_sp_m: float, hover_guess: float) -> None:
        self.z_sp_m = z_sp_m
        self.hover_guess = hover_guess
        self._int = 0.0

    def thrust(self, state: VehicleState, dt_s: float) -> float:
        roll, pitch, _ = euler_zyx_from_wxyz(state.q_frd_ned)
        err = self.z_sp_m - state.pos_ned_m[2]
        self._int += err * dt_s
        acc_down = _ALT_KP * err - _ALT_KD * state.vel_ned_mps[2] + _ALT_KI * self._int
        thrust = self.hover_guess * (1.0 - acc_down / GRAVITY_MPS2)
        return float(np.clip(thrust / max(math.cos(roll) * math.cos(pitch), 0.5), 0.0, 1.0))


def fly_step(
    airframe: Airframe,
    params: Mapping[str, float],
    axis: str,
    step_rad: float | None = None,
    record_s: float | None = None,
) -> StepRecord:
    """Hover, then step the attitude setpoint of ``axis`` (roll/pitch/yaw) and record the response."""
    if axis not in AXES:
        raise ValueError(f"axis: must be one of {AXES}, got {axis!r}")
    step = STEP_DEFAULTS_RAD[axis] if step_rad is None else float(step_rad)
    duration = RECORD_S[axis] if record_s is None else float(record_s)
    if not math.isfinite(step) or step == 0.0:
        raise ValueError(f"step_rad: must be finite and non-zero, got {step_rad}")
    vehicle = Multirotor(airframe, pos_ned_m=_START_POS_NED_M)
    controller = AttitudeController(params, airframe)
    hover_guess = merged_params(POSITION_DEFAULTS, params)["MPC_THR_HOVER"]
    # Start with the rotors at the guessed hover speed (rotor speed = sqrt(thrust fraction) * max).
    start = vehicle.state
    start.rotor_speed_radps[:] = math.sqrt(hover_guess) * airframe.rotor_speed_max_radps
    vehicle.set_state(start)
    hold = _AltitudeHold(_START_POS_NED_M[2], hover_guess)
    idx = AXES.index(axis)
    n_settle = round(SETTLE_S / CONTROL_DT_S)
    n_record = round(duration / CONTROL_DT_S)
    thrusts, t_rec, ang_rec = [], [], []
    cmd = np.zeros(3)
    for k in range(n_settle + n_record):
        state = vehicle.state
        if k == n_settle:
            cmd[idx] = step
        thrust = hold.thrust(state, CONTROL_DT_S)
        q_sp = wxyz_from_euler_zyx(*cmd)
        out = controller.update(q_sp, thrust, state.q_frd_ned, state.omega_frd_radps, CONTROL_DT_S)
        vehicle.step(out.motor_cmd, CONTROL_DT_S)
        if n_settle - round(0.5 / CONTROL_DT_S) <= k < n_settle:
            thrusts.append(thrust)
        if k >= n_settle - 1:
            t_rec.append((k + 1 - n_settle) * CONTROL_DT_S)
            ang_rec.append(euler_zyx_from_wxyz(vehicle.state.q_frd_ned)[idx])
    angle = np.unwrap(np.asarray(ang_rec))
    return StepRecord(
        axis=axis,
        step_rad=step,
        t_s=np.asarray(t_rec),
        angle_rad=angle,
        initial_rad=float(angle[0]),
        hover_thrust=float(np.mean(thrusts)),
    )


def fit_first_order(record: StepRecord) -> FirstOrderFit:
    """Least-squares tau and K of the first-order model on the measured step response."""
    t = record.t_s
    y = np.asarray(wrap_pi(record.angle_rad - record.initial_rad), dtype=float)
    step = record.step_rad

    def residual(x: np.ndarray) -> np.ndarray:
        return first_order_response(t, x[0], x[1], step) - y

    sol = least_squares(residual, x0=[0.15, 1.0], bounds=([1e-3, 0.05], [2.0, 2.0]))
    tau, gain = float(sol.x[0]), float(sol.x[1])
    rms = float(np.sqrt(np.mean(sol.fun**2)))
    norm = y / step
    final = float(np.mean(norm[-5:]))  # the end of the record, where the response has settled
    i10 = int(np.argmax(norm >= 0.1 * final))
    i90 = int(np.argmax(norm >= 0.9 * final))
    rise = float(t[i90] - t[i10]) if norm[i90] >= 0.9 * final else math.nan
    overshoot = max(0.0, (float(np.max(norm)) - final) / final) if final > 0 else math.nan
    return FirstOrderFit(tau, gain, rise, overshoot, rms, step)


@dataclass(frozen=True)
class DeadTimeFit:
    """First order plus dead time: the same response delayed by ``delay_s`` (the structure ``mpcflight identify``
    fits from flights, so the two can be compared parameter by parameter)."""

    tau_s: float
    gain: float
    delay_s: float
    fit_rms_rad: float


def fit_first_order_delay(record: StepRecord, max_delay_s: float = 0.3, grid_s: float = 0.005) -> DeadTimeFit:
    """Least-squares tau and K for each dead time on a ``grid_s`` grid; the best kept."""
    t = record.t_s
    y = np.asarray(wrap_pi(record.angle_rad - record.initial_rad), dtype=float)
    best: DeadTimeFit | None = None
    x0 = [0.15, 1.0]
    for delay in np.arange(0.0, max_delay_s + 1e-9, grid_s):
        shifted = np.clip(t - delay, 0.0, None)

        def residual(x: np.ndarray, shifted: np.ndarray = shifted) -> np.ndarray:
            return first_order_response(shifted, x[0], x[1], record.step_rad) - y

        sol = least_squares(residual, x0=x0, bounds=([1e-3, 0.05], [2.0, 2.0]))
        rms = float(np.sqrt(np.mean(sol.fun**2)))
        if best is None or rms < best.fit_rms_rad:
            best = DeadTimeFit(float(sol.x[0]), float(sol.x[1]), float(delay), rms)
            x0 = list(sol.x)
    assert best is not None
    return best


def linear_drag_ned(airframe: Airframe, speed_mps: float = DRAG_FIT_SPEED_MPS) -> np.ndarray:
    """Secant drag coefficient N/(m/s) per NED axis at ``speed_mps``, level, rotors at hover speed."""
    if not speed_mps > 0.0:
        raise ValueError(f"speed_mps: must be > 0, got {speed_mps}")
    vehicle = Multirotor(airframe, pos_ned_m=_START_POS_NED_M)
    hover_speed = math.sqrt(airframe.hover_thrust_norm) * airframe.rotor_speed_max_radps
    coeff = np.zeros(3)
    for i in range(3):
        vel = np.zeros(3)
        vel[i] = speed_mps
        vehicle.set_state(
            VehicleState(
                np.asarray(_START_POS_NED_M, dtype=float),
                vel,
                np.array([1.0, 0.0, 0.0, 0.0]),
                np.zeros(3),
                np.full(airframe.n_rotors, hover_speed),
            )
        )
        # Level and yaw 0: body FRD axes coincide with NED.
        coeff[i] = abs(float(vehicle.drag_frd_n[i])) / speed_mps
    return coeff


def identify(
    airframe: Airframe,
    params: Mapping[str, float] | None = None,
    steps_rad: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Fly the three steps and fit them; also the hover thrust that held altitude and the drag secants.

    Returns ``{"roll"|"pitch"|"yaw": FirstOrderFit, "records": {axis: StepRecord}, "hover_thrust": float,
    "drag_lin_ned_n_per_mps": np.ndarray}``.
    """
    params = {} if params is None else params
    steps = dict(STEP_DEFAULTS_RAD, **(steps_rad or {}))
    result: dict[str, Any] = {"records": {}}
    hovers = []
    for axis in AXES:
        record = fly_step(airframe, params, axis, steps[axis])
        result["records"][axis] = record
        result[axis] = fit_first_order(record)
        hovers.append(record.hover_thrust)
    result["hover_thrust"] = float(np.mean(hovers))
    result["drag_lin_ned_n_per_mps"] = linear_drag_ned(airframe)
    return result


def vehicle_model_dict(
    airframe: Airframe,
    params: Mapping[str, float],
    result: Mapping[str, Any],
    mass_scale: float = 1.0,
    drag_scale: float = 1.0,
    name: str | None = None,
) -> dict[str, Any]:
    """The companion VehicleModel (companion/model/vehicle_model.py schema) for an identification result."""
    for label, value in (("mass_scale", mass_scale), ("drag_scale", drag_scale)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{label}: must be finite and > 0, got {value}")
    pos = merged_params(POSITION_DEFAULTS, params)
    drag_enu = np.abs(ned_to_enu(result["drag_lin_ned_n_per_mps"])) * drag_scale
    suffix = "" if mass_scale == drag_scale == 1.0 else f"_m{mass_scale:g}_d{drag_scale:g}"
    return {
        "name": name or f"{airframe.name}_identified{suffix}",
        "mass_kg": round(airframe.mass_kg * mass_scale, 6),
        "hover_thrust": round(float(result["hover_thrust"]), 6),
        **{
            axis: {"tau_s": round(result[axis].tau_s, 6), "gain": round(result[axis].gain, 6)}
            for axis in AXES
        },
        "drag_lin_n_per_mps": [round(float(c), 6) for c in drag_enu],
        "limits": {
            "max_tilt_rad": round(math.radians(pos["MPC_TILTMAX_AIR"]), 6),
            "min_thrust_n": round(pos["MPC_THR_MIN"] * airframe.max_thrust_n, 6),
            "max_thrust_n": round(pos["MPC_THR_MAX"] * airframe.max_thrust_n, 6),
            "max_speed_mps": pos["MPC_XY_VEL_MAX"],
        },
    }


def write_vehicle_model(path: Path, model: Mapping[str, Any], header: str = "") -> None:
    """Validate against the companion's schema, then write YAML."""
    VehicleModel.model_validate(dict(model))
    text = "".join(f"# {line}\n" for line in header.splitlines()) + yaml.safe_dump(
        dict(model), sort_keys=False
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


def _print_table(result: Mapping[str, Any]) -> None:
    table = Table(title="attitude step response, first-order fit t_dot = (K t_cmd - t) / tau")
    for col in (
        "axis",
        "step deg",
        "tau_s",
        "gain",
        "rise time s",
        "overshoot %",
        "fit RMS deg",
        "RMS/step %",
    ):
        table.add_column(col, justify="right")
    for axis in AXES:
        f: FirstOrderFit = result[axis]
        table.add_row(
            axis,
            f"{math.degrees(f.step_rad):.1f}",
            f"{f.tau_s:.4f}",
            f"{f.gain:.4f}",
            f"{f.rise_time_s:.3f}",
            f"{100 * f.overshoot:.1f}",
            f"{math.degrees(f.fit_rms_rad):.4f}",
            f"{100 * f.fit_rms_rel:.2f}",
        )
    console = Console()
    console.print(table)
    drag = result["drag_lin_ned_n_per_mps"]
    console.print(
        f"hover thrust {result['hover_thrust']:.4f}; linear drag NED at {DRAG_FIT_SPEED_MPS:g} m/s "
        f"[{drag[0]:.3f}, {drag[1]:.3f}, {drag[2]:.3f}] N/(m/s)"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m mpcflight.identify.step_response",
        description="Identify the emulated autopilot's attitude loop as a first-order model per axis.",
    )
    parser.add_argument("--airframe", default="default_quad", help="packaged airframe name or YAML path")
    parser.add_argument("--write", type=Path, help="write a companion vehicle model YAML here")
    parser.add_argument("--scale", type=float, help="multiply mass and drag in the written model")
    parser.add_argument("--mass-scale", type=float, help="multiply the mass in the written model")
    parser.add_argument("--drag-scale", type=float, help="multiply the drag in the written model")
    parser.add_argument("--name", help="model name (default <airframe>_identified[...])")
    args = parser.parse_args(argv)
    try:
        airframe = load_airframe(args.airframe)
        params = dict(ATTITUDE_DEFAULTS) | dict(POSITION_DEFAULTS)
        result = identify(airframe, params)
        _print_table(result)
        if args.write is not None:
            base = 1.0 if args.scale is None else args.scale
            mass_scale = base if args.mass_scale is None else args.mass_scale
            drag_scale = base if args.drag_scale is None else args.drag_scale
            model = vehicle_model_dict(airframe, params, result, mass_scale, drag_scale, args.name)
            steps = ", ".join(f"{math.degrees(STEP_DEFAULTS_RAD[a]):g} deg {a}" for a in AXES)
            header = (
                f"Identified by mpcflight.identify.step_response from airframe {airframe.name}:\n"
                f"attitude tau/gain from {steps} steps; "
                f"drag = secant at {DRAG_FIT_SPEED_MPS:g} m/s (ENU axes).\n"
                f"mass scale {mass_scale:g}, drag scale {drag_scale:g}."
            )
            write_vehicle_model(args.write, model, header)
            print(f"wrote {args.write}")
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
