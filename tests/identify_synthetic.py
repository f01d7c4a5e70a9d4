"""Synthetic flights with known parameters, for the identification tests.

A vehicle that is exactly eq. 1 with a first-order-plus-dead-time attitude loop: the setpoints are the
identification mission's pulses over a slow wander (and optional legs), the response is integrated on a 1 ms
grid, the telemetry sampled at 50 Hz with white noise. ``write_project_mcap`` writes it as the companion's
run log would hold it (the topics ``mpcflight.identify.project_log`` reads).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.model.vehicle_model import GRAVITY_MPS2
from flightcore.frames import enu_to_ned, euler_zyx_floats, quat_flu_enu_to_frd_ned, wxyz_from_euler_zyx
from flightcore.runlog import RunLog
from mpcflight.identify.series import FlightSeries, Segment, Signal


@dataclass(frozen=True)
class Truth:
    tau_s: tuple[float, float, float] = (0.12, 0.13, 0.3)
    gain: tuple[float, float, float] = (1.0, 0.97, 1.03)
    delay_s: tuple[float, float, float] = (0.04, 0.04, 0.08)
    hover_thrust: float = 0.45
    drag_per_kg: tuple[float, float, float] = (0.5, 0.35, 0.3)
    mass_kg: float = 1.8
    wind_acc_mps2: tuple[float, float, float] = (0.05, -0.03, 0.0)
    noise: dict[str, float] = field(default_factory=lambda: {"pos": 0.002, "vel": 0.03, "att": 0.004})


SIM_DT_S = 0.001
TELEMETRY_DT_S = 0.02
CONTROL_DT_S = 0.02


def _pulse_train(t: np.ndarray, starts: list[float], amplitude: float, pulse_s: float) -> np.ndarray:
    out = np.zeros_like(t)
    for k, t0 in enumerate(starts):
        sign = 1.0 if k % 2 == 0 else -1.0
        out += np.where((t >= t0) & (t < t0 + pulse_s), sign * amplitude, 0.0)
        out += np.where((t >= t0 + pulse_s) & (t < t0 + 2 * pulse_s), -sign * amplitude, 0.0)
    return out


def simulate(truth: Truth = Truth(), duration_s: float = 40.0, excite: tuple[str, ...] = ("roll", "pitch", "yaw",
             "thrust"), legs: bool = True, seed: int = 0, wander_rad: float = 0.004) -> FlightSeries:
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, SIM_DT_S)
    t_cmd = np.arange(0.0, duration_s, CONTROL_DT_S)
    cmd = np.zeros((len(t_cmd), 3))
    segments = []
    slot = 0
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        if axis in excite:
            starts = [2.0 + 3.0 * slot, 3.5 + 3.0 * slot]
            slot += 1
            amp, pulse = (0.2, 0.6) if axis == "yaw" else (0.1, 0.3)
            cmd[:, i] = _pulse_train(t_cmd, starts, amp, pulse)
            segments += [Segment(f"{axis}_{k}", s, s + 2 * pulse) for k, s in enumerate(starts)]
    thrust_cmd = np.full(len(t_cmd), truth.hover_thrust)
    if "thrust" in excite:
        starts = [2.0 + 3.0 * slot, 3.5 + 3.0 * slot]
        thrust_cmd += _pulse_train(t_cmd, starts, 0.1 * truth.hover_thrust, 0.3)
        segments += [Segment(f"thrust_{k}", s, s + 0.6) for k, s in enumerate(starts)]
    if legs:  # pitch/roll held for ~2 s at a time: speeds of ~1-2 m/s along x and y, and a climb
        cmd[:, 1] += np.where((t_cmd > 20) & (t_cmd < 22), 0.08, 0.0) - np.where((t_cmd > 24) & (t_cmd < 26), 0.08, 0)
        cmd[:, 0] += np.where((t_cmd > 28) & (t_cmd < 30), 0.08, 0.0) - np.where((t_cmd > 32) & (t_cmd < 34), 0.08, 0)
        thrust_cmd *= 1.0 + np.where((t_cmd > 35) & (t_cmd < 36), 0.08, 0.0) - np.where((t_cmd > 37) & (t_cmd < 38),
                                                                                       0.08, 0.0)
    cmd += wander_rad * np.cumsum(rng.standard_normal(cmd.shape), axis=0) * math.sqrt(CONTROL_DT_S)  # a slow wander
    # the vehicle: FOPDT attitude, eq. 1 translation
    att = np.zeros((len(t), 3))
    vel = np.zeros((len(t), 3))
    pos = np.zeros((len(t), 3))
    pos[0, 2] = 1.5
    c = GRAVITY_MPS2 / truth.hover_thrust
    tau, gain, delay = (np.asarray(v) for v in (truth.tau_s, truth.gain, truth.delay_s))
    k_drag, wind = np.asarray(truth.drag_per_kg), np.asarray(truth.wind_acc_mps2)
    idx_cmd = np.clip(((t[:, None] - delay[None, :]) / CONTROL_DT_S).astype(int), 0, len(t_cmd) - 1)
    u = cmd[idx_cmd, np.arange(3)]
    u_thrust = thrust_cmd[np.clip(((t - 0.03) / CONTROL_DT_S).astype(int), 0, len(t_cmd) - 1)]
    yaw_relative = np.array([0.0, 0.0, 1.0])  # the yaw gain acts on the change of heading (fit._first_order)
    for k in range(len(t) - 1):
        a = att[k]
        att[k + 1] = a + SIM_DT_S * (gain * u[k] + yaw_relative * (1.0 - gain) * u[0] - a) / tau
        cr, sr, cp, sp, cy, sy = math.cos(a[0]), math.sin(a[0]), math.cos(a[1]), math.sin(a[1]), math.cos(a[2]), \
            math.sin(a[2])
        body_z = np.array([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr])
        acc = c * u_thrust[k] * body_z - k_drag * vel[k] + wind
        acc[2] -= GRAVITY_MPS2
        vel[k + 1] = vel[k] + SIM_DT_S * acc
        pos[k + 1] = pos[k] + SIM_DT_S * vel[k]
    step = round(TELEMETRY_DT_S / SIM_DT_S)
    tt = t[::step]
    n = len(tt)
    noise = truth.noise
    return FlightSeries(
        source="synthetic", log_format="synthetic", autopilot="px4",
        att_cmd_rad=Signal(t_cmd, cmd), thrust_cmd=Signal(t_cmd, thrust_cmd),
        att_rad=Signal(tt, att[::step] + noise["att"] * rng.standard_normal((n, 3))),
        pos_enu_m=Signal(tt, pos[::step] + noise["pos"] * rng.standard_normal((n, 3))),
        vel_enu_mps=Signal(tt, vel[::step] + noise["vel"] * rng.standard_normal((n, 3))),
        flying=((0.5, duration_s - 0.1),), segments=tuple(segments),
        params={"MPC_THR_HOVER": truth.hover_thrust * 1.08}, mass_kg=truth.mass_kg,
    )


def write_project_mcap(series: FlightSeries, path: Path, model: dict | None = None) -> Path:
    """The series as a companion run log: /companion/control, /companion/reference (phase), the excitation
    pulses, and the autopilot's mavlink/ATTITUDE, LOCAL_POSITION_NED, PARAM_VALUE, HEARTBEAT."""
    import json

    log = RunLog(path, profile="mpcflight")
    try:
        log.log("mavlink/HEARTBEAT", 0, {"type": 2, "autopilot": 12, "base_mode": 129, "custom_mode": 0,
                                         "system_status": 4, "mavlink_version": 3})
        for name, value in series.params.items():
            log.log("mavlink/PARAM_VALUE", 0, {"param_id": name, "param_value": value, "param_type": 9,
                                               "param_count": 1, "param_index": 0})
        t0, t1 = series.flying[0]
        for t, a, thr in zip(series.att_cmd_rad.t_s, series.att_cmd_rad.values, series.thrust_cmd.values,
                             strict=True):
            ns = round(t * 1e9)
            log.log("/companion/control", ns, {"t_s": t, "att_cmd_rad": a.tolist(), "thrust_norm": float(thr),
                                               "thrust_n": 0.0, "controller": "lmpc"})
            phase = "track" if t0 <= t <= t1 else "takeoff"
            log.log("/companion/reference", ns, {"t_s": t, "phase": phase})
            for seg in series.segments:
                if seg.t0_s <= t < seg.t1_s:
                    log.log("/companion/excitation", ns, {"t_s": t, "name": seg.name})
        for t, a, p, v in zip(series.att_rad.t_s, series.att_rad.values, series.pos_enu_m.values,
                              series.vel_enu_mps.values, strict=True):
            ms = round(t * 1e3)
            roll, pitch, yaw = euler_zyx_floats(*quat_flu_enu_to_frd_ned(wxyz_from_euler_zyx(*a)))
            log.log("mavlink/ATTITUDE", round(t * 1e9), {"time_boot_ms": ms, "roll": roll, "pitch": pitch,
                                                          "yaw": yaw})
            pn, vn = enu_to_ned(p), enu_to_ned(v)
            log.log("mavlink/LOCAL_POSITION_NED", round(t * 1e9), {
                "time_boot_ms": ms, "x": pn[0], "y": pn[1], "z": pn[2], "vx": vn[0], "vy": vn[1], "vz": vn[2]})
        if model is not None:
            log.attach("vehicle_model.json", json.dumps(model).encode(), "application/json")
    finally:
        log.close()
    return path
