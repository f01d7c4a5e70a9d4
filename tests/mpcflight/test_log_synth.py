"""Synthetic flights written with the processes' own log writers (PlantLog, CompanionLog), whose answers are
known because the test chooses the truth, the reference and the estimate. Used by the analyze and log tests
and by bench/bench_logs.py (the one-hour log); the tests here check the synthesizer itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from companion.control.types import ControlOutput
from companion.flight.log import CompanionLog
from companion.model.vehicle_model import load_vehicle_model
from flightcore import px4
from flightcore.frames import enu_to_ned, quat_flu_enu_to_frd_ned, wxyz_from_euler_zyx
from mpcflight.logread import merge_logs
from plant.flight_log import PlantLog

NS = 1_000_000_000
TRUTH_PERIOD_US = 10_000  # the plant's 100 Hz truth
CONTROL_PERIOD_US = 25_000  # the companion's 40 Hz tick
MODEL = load_vehicle_model("default_quad")


@dataclass
class Truth:
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    aero_enu_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    on_ground: bool = False
    yaw_rad: float = 0.0


@dataclass
class Reference:
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    phase: str


@dataclass
class Flight:
    """What the synthetic flight is: functions of time (s)."""

    duration_s: float
    truth: Callable[[float], Truth]
    reference: Callable[[float], Reference]
    estimate_pos: Callable[[float, Truth], np.ndarray] = lambda t, tr: tr.pos_enu_m
    disturbance: Callable[[float, Truth], np.ndarray] = lambda t, tr: np.zeros(3)
    solve_time_s: Callable[[int], float] = lambda k: 0.002
    fallback_level: Callable[[int], int] = lambda k: 0
    saturated: Callable[[float], bool] = lambda t: False
    custom_mode: Callable[[float], int] = lambda t: px4.OFFBOARD_MODE
    armed: Callable[[float], bool] = lambda t: True
    recipe: dict[str, float] | None = None
    mavlink: bool = True  # the autopilot's telemetry on the companion's side, at PX4-like rates
    prediction_steps: int = 70
    mission: str = "synthetic"
    mission_yaml: str = "name: synthetic\n"  # the attached mission.yaml (analysis reads its path, if any)
    contouring: Callable[[float], Any] | None = None  # a ContouringState-like record per control tick, or None


def _vehicle(tr: Truth) -> SimpleNamespace:
    q_flu_enu = wxyz_from_euler_zyx(0.0, 0.0, tr.yaw_rad)
    q_frd_ned = quat_flu_enu_to_frd_ned(q_flu_enu)
    state = SimpleNamespace(pos_ned_m=enu_to_ned(tr.pos_enu_m), vel_ned_mps=enu_to_ned(tr.vel_enu_mps),
                            q_frd_ned=q_frd_ned, omega_frd_radps=np.zeros(3), rotor_speed_radps=np.full(4, 700.0))
    # drag_frd_n is rotated into NED by the writer; level attitude with yaw: rotate the wanted NED force back
    from flightcore.frames import wxyz_to_rotation

    drag_frd = wxyz_to_rotation(q_frd_ned).inv().apply(enu_to_ned(tr.aero_enu_n))
    return SimpleNamespace(state=state, wind_ned_mps=np.zeros(3), drag_frd_n=drag_frd,
                           rotor_thrust_n=np.full(4, MODEL.mass_kg * 9.80665 / 4), on_ground=tr.on_ground)


def _stack(flight: Flight, t: float) -> SimpleNamespace:
    internals = SimpleNamespace(source="offboard", q_sp_frd_ned=np.array([1.0, 0, 0, 0]), thrust_sp_norm=0.6,
                                rate_sp_frd_radps=np.zeros(3), torque_norm_frd=np.zeros(3),
                                motor_cmd=np.full(4, 0.6), saturated=flight.saturated(t))
    commander = SimpleNamespace(armed=flight.armed(t), custom_mode=flight.custom_mode(t))
    return SimpleNamespace(internals=internals, commander=commander, landed_state=2)


class _Path:
    def __init__(self, flight: Flight) -> None:
        self.flight = flight
        self.duration_s = flight.duration_s

    def sample(self, t: np.ndarray) -> Any:
        return SimpleNamespace(pos_enu_m=np.array([self.flight.reference(float(x)).pos_enu_m for x in t]))


_NOISE = np.random.default_rng(0)


def _telemetry(t_us: int) -> list[Any]:
    """Messages the autopilot streams at this instant (100 Hz base; PX4-like rates), with sensor-like noise so
    that they compress as real telemetry does (the analysis does not read them)."""
    ms = t_us // 1000
    out: list[Any] = []
    tick = t_us // TRUTH_PERIOD_US
    n = _NOISE.normal(0.0, 0.01, 12).tolist()
    out.append(mav.MAVLink_attitude_quaternion_message(ms, 1.0, n[0], n[1], n[2], n[3], n[4], n[5], [0.0] * 4))
    out.append(mav.MAVLink_highres_imu_message(t_us, n[6], n[7], -9.8 + n[8], n[9], n[10], n[11], 0.2, 0.2, 0.4,
                                               1013.0, 0.0, 0.0, 25.0, 0x1FFF, 0))
    if tick % 2 == 0:
        out.append(mav.MAVLink_attitude_message(ms, n[0], n[1], n[2], n[3], n[4], n[5]))
        out.append(mav.MAVLink_local_position_ned_message(ms, 1.0 + n[6], 2.0 + n[7], -1.5 + n[8], n[9], n[10], n[11]))
        out.append(mav.MAVLink_global_position_int_message(ms, 473977420, 85455940, 489000, 1500, 10, 0, 0, 9000))
    if tick % 100 == 0:
        out.append(mav.MAVLink_heartbeat_message(2, 12, 129, px4.OFFBOARD_MODE, 4, 3))
    return out


def write_flight(tmp: Path, flight: Flight, *, merge: bool = True) -> Path | tuple[Path, Path]:
    """Write the plant's and the companion's parts (and merge them): the layout `fly` produces."""
    tmp.mkdir(parents=True, exist_ok=True)
    plant_path, comp_path = tmp / "plant.mcap", tmp / "companion.mcap"
    plant = PlantLog(plant_path, {"plant": {"airframe": "default_quad", "seed": "1", "lockstep": "True"}})
    comp = CompanionLog(comp_path, {"run": {"mission": flight.mission, "controller": "lmpc", "seed": "0",
                                            "lockstep": "True", "url": "synthetic"}})
    comp.attach("mission.yaml", flight.mission_yaml.encode(), "application/yaml")
    comp.reference_path(0.0, _Path(flight))
    if flight.recipe is not None:
        comp.recipe(0.0, {"chosen": "lmpc", "reason": "synthetic", **flight.recipe})
    end_us = round(flight.duration_s * 1e6)
    k = 0
    for t_us in range(0, end_us + 1, 5_000):  # the common grid of the 100 Hz truth and the 40 Hz tick
        t = t_us * 1e-6
        tr = flight.truth(t)
        if t_us % TRUTH_PERIOD_US == 0:
            plant.truth(t_us, _vehicle(tr), _stack(flight, t))
            if flight.mavlink:
                for msg in _telemetry(t_us):
                    comp.mavlink(t, msg)
        if t_us % CONTROL_PERIOD_US == 0:
            ref = flight.reference(t)
            window = SimpleNamespace(pos_enu_m=[ref.pos_enu_m], vel_enu_mps=[ref.vel_enu_mps],
                                     acc_enu_mps2=[np.zeros(3)], yaw_rad=[0.0], phase=[ref.phase])
            comp.reference(t, t, window)
            level = flight.fallback_level(k)
            n1 = flight.prediction_steps + 1
            pred = np.tile(ref.pos_enu_m, (n1, 1)) + np.linspace(0.0, 0.1, n1)[:, None]
            out = ControlOutput(att_cmd_rad=np.zeros(3), thrust_n=15.2, thrust_norm=0.6, predicted_pos_enu_m=pred,
                                predicted_inputs=np.zeros((flight.prediction_steps, 3)), status="solved",
                                solver_iterations=5, solve_time_s=flight.solve_time_s(k), fallback_level=level,
                                fallback_reason="solver_failed" if level else "", controller="lmpc")
            comp.control(t, out, deadline_miss=out.solve_time_s > 0.025, late_s=0.0)
            p_est = flight.estimate_pos(t, tr)
            ekf = SimpleNamespace(pos_enu_m=p_est, vel_enu_mps=tr.vel_enu_mps, att_rad=np.zeros(3),
                                  dist_enu_n=flight.disturbance(t, tr), P=np.eye(12) * 1e-4,
                                  counters=SimpleNamespace(accepted=k, rejected=0), model=MODEL)
            comp.estimate(t, ekf)
            state = flight.contouring(t) if flight.contouring is not None else None
            if state is not None:
                comp.contouring(t, state)
            q = quat_flu_enu_to_frd_ned(wxyz_from_euler_zyx(0.0, 0.0, 0.0))
            sp = mav.MAVLink_set_attitude_target_message(t_us // 1000, 1, 1, 7, list(q), 0.0, 0.0, 0.0, 0.6)
            plant.setpoint(t_us, sp)
            k += 1
    plant.event(0, "arming", "armed")
    comp.event(flight.duration_s, "land", "mission complete: landing")
    plant.close()
    comp.close()
    if not merge:
        return plant_path, comp_path
    return merge_logs([plant_path, comp_path], tmp / "run.mcap")


# --------------------------------------------------------------------------------------------- self-checks


def hover_flight(duration_s: float = 4.0, offset_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Flight:
    target = np.array([0.0, 0.0, 1.0])

    def phase(t: float) -> str:
        return "start_hold" if t < 1.0 else "track" if t < duration_s - 1.0 else "end_hold"

    return Flight(duration_s, truth=lambda t: Truth(target + np.asarray(offset_enu_m)),
                  reference=lambda t: Reference(target, np.zeros(3), phase(t)))


def test_synthetic_flight_has_the_layout_of_a_real_one(tmp_path: Path) -> None:
    from mpcflight.logread import inspect

    path = write_flight(tmp_path, hover_flight(2.0))
    info = inspect(path)
    assert info.complete
    assert info.topics["/plant/truth"].message_count == 201
    assert info.topics["/companion/control"].message_count == 81
    assert info.topics["mavlink/LOCAL_POSITION_NED"].message_count == 101
    assert info.topics["/companion/prediction"].schema_name == "foxglove.SceneUpdate"
