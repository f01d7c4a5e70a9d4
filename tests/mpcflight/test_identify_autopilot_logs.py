"""PX4 ULog, ArduPilot DataFlash and MAVLink telemetry logs -> FlightSeries, from flights with known signals.

Every log holds the same flight (``Flight``): a roll setpoint sine of 0.1 rad answered by 0.09 rad 0.1 s
later, a constant 0.05 rad nose-up pitch, a yaw ramp through north-west that crosses +-pi in ENU, a
northward position ramp 1.5 m up, thrust 0.5, armed 2..19 s and airborne 3..18 s. Expected values are
written in the autopilot's NED / FRD and converted here by the axes (roll stays, pitch flips, yaw_enu =
pi/2 - yaw_ned, ENU = (east, north, -down)), not by the frame helpers the readers use.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2
from scipy.spatial.transform import Rotation

from flightcore.frames import euler_zyx_from_wxyz, quat_frd_ned_to_flu_enu, wxyz_from_euler_zyx
from mpcflight.identify.autopilot_logs import read_dataflash, read_tlog, read_ulog
from mpcflight.identify.series import (
    FlightSeries,
    IdentifyError,
    att_flu_enu_from_euler_frd_ned,
    att_flu_enu_from_q_frd_ned,
)
from tests.log_writers import COMPANION, write_dataflash, write_tlog, write_ulog

ROLL_CMD_RAD, ROLL_RAD, DELAY_S, FREQ_HZ = 0.1, 0.09, 0.1, 0.5
PITCH_FRD_RAD = 0.05  # nose up
THRUST, HOVER = 0.5, 0.45
T0_S, T1_S = 1.0, 21.0
ARM_S, TAKEOFF_S, LAND_S, DISARM_S = 2.0, 3.0, 18.0, 19.0
THRUST_ON_S, THRUST_OFF_S = 2.51, 18.51  # off the sample grids, so a µs-rounded stamp cannot move an edge
WALL0_S = 1_766_000_000.0  # the tlog's wall clock: the autopilot's boot at this Unix time
F32 = 2e-6  # float32 on the wire / in the log


def wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Flight:
    """The truth, as the autopilot logs it (NED / FRD), on its boot clock."""

    t_cmd_s: np.ndarray
    t_att_s: np.ndarray
    t_pos_s: np.ndarray

    @staticmethod
    def make() -> Flight:
        return Flight(np.arange(T0_S, T1_S, 0.02), np.arange(T0_S, T1_S, 0.01), np.arange(T0_S, T1_S, 0.04))

    @staticmethod
    def roll_cmd(t: np.ndarray) -> np.ndarray:
        return ROLL_CMD_RAD * np.sin(2 * np.pi * FREQ_HZ * t)

    @staticmethod
    def roll(t: np.ndarray) -> np.ndarray:
        return ROLL_RAD * np.sin(2 * np.pi * FREQ_HZ * (t - DELAY_S))

    @staticmethod
    def yaw_enu(t: np.ndarray) -> np.ndarray:
        """Unwrapped: 3.0 rad at t = 0, crossing pi (facing west) at t = 7 s."""
        return 3.0 + 0.02 * t

    @staticmethod
    def yaw_ned(t: np.ndarray) -> np.ndarray:
        return wrap(np.pi / 2 - Flight.yaw_enu(t))

    @staticmethod
    def thrust(t: np.ndarray) -> np.ndarray:
        return np.where((t >= THRUST_ON_S) & (t < THRUST_OFF_S), THRUST, 0.0)

    @staticmethod
    def pos_ned(t: np.ndarray) -> np.ndarray:
        return np.column_stack([1.0 + 0.5 * t, np.full_like(t, 2.0), np.full_like(t, -1.5)])

    @staticmethod
    def vel_ned(t: np.ndarray) -> np.ndarray:
        return np.column_stack([np.full_like(t, 0.5), np.zeros_like(t), np.zeros_like(t)])

    def q_cmd_frd_ned(self) -> np.ndarray:
        t = self.t_cmd_s
        return quats(self.roll_cmd(t), np.full_like(t, PITCH_FRD_RAD), self.yaw_ned(t))

    def q_att_frd_ned(self) -> np.ndarray:
        t = self.t_att_s
        return quats(self.roll(t), np.full_like(t, 0.9 * PITCH_FRD_RAD), self.yaw_ned(t - DELAY_S))


def quats(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """FRD -> NED [w, x, y, z] from Euler Z-Y-X (aeronautical), by scipy, not the code under test."""
    xyzw = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_quat()
    return xyzw[:, [3, 0, 1, 2]]


FLIGHT = Flight.make()


def assert_flight(fs: FlightSeries, *, thrust: float = THRUST, atol: float = 1e-5) -> None:
    """The flight's values in ENU / FLU, its time axis, and the sign conventions spelled out."""
    t = fs.att_cmd_rad.t_s
    assert t[0] == pytest.approx(T0_S, abs=1e-6) and T1_S - 0.05 < t[-1] < T1_S  # seconds on the boot clock
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 0], Flight.roll_cmd(t), atol=atol)  # roll stays
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 1], -PITCH_FRD_RAD, atol=atol)  # nose up: FLU pitch < 0
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 2], Flight.yaw_enu(t), atol=atol)  # unwrapped through pi
    assert fs.att_cmd_rad.values[:, 2].max() > math.pi + 0.1

    ta = fs.att_rad.t_s
    np.testing.assert_allclose(fs.att_rad.values[:, 0], Flight.roll(ta), atol=atol)
    np.testing.assert_allclose(fs.att_rad.values[:, 1], -0.9 * PITCH_FRD_RAD, atol=atol)
    np.testing.assert_allclose(fs.att_rad.values[:, 2], Flight.yaw_enu(ta - DELAY_S), atol=atol)
    # the response lags the command by DELAY_S on the one time axis
    peak = lambda sig: sig.t_s[np.argmax(np.where((sig.t_s >= 2.0) & (sig.t_s < 3.0), sig.values[:, 0], -1.0))]  # noqa: E731
    assert peak(fs.att_rad) - peak(fs.att_cmd_rad) == pytest.approx(DELAY_S, abs=0.041)

    tt = fs.thrust_cmd.t_s
    np.testing.assert_allclose(fs.thrust_cmd.values, np.where((tt >= THRUST_ON_S) & (tt < THRUST_OFF_S), thrust, 0.0),
                               atol=atol)

    tp = fs.pos_enu_m.t_s
    # NED north -> ENU +y, east -> +x, 1.5 m up (down -1.5) -> z +1.5
    np.testing.assert_allclose(fs.pos_enu_m.values, np.column_stack([np.full_like(tp, 2.0), 1.0 + 0.5 * tp,
                                                                     np.full_like(tp, 1.5)]), atol=1e-4)
    np.testing.assert_allclose(fs.vel_enu_mps.values, [[0.0, 0.5, 0.0]] * len(fs.vel_enu_mps), atol=atol)


# ---------------------------------------------------------------------------------------------- helpers
def test_vectorised_conversions_match_the_companions_per_message_helpers() -> None:
    rng = np.random.default_rng(7)
    q = Rotation.random(200, random_state=rng).as_quat()[:, [3, 0, 1, 2]]
    expected = np.array([euler_zyx_from_wxyz(quat_frd_ned_to_flu_enu(row)) for row in q])
    np.testing.assert_allclose(att_flu_enu_from_q_frd_ned(q), expected, atol=1e-9)
    rpy = rng.uniform([-3, -1.4, -3], [3, 1.4, 3], size=(200, 3))
    expected = np.array([euler_zyx_from_wxyz(quat_frd_ned_to_flu_enu(wxyz_from_euler_zyx(*row))) for row in rpy])
    np.testing.assert_allclose(att_flu_enu_from_euler_frd_ned(rpy), expected, atol=1e-9)
    # a zeroed or NaN quaternion (PX4's "no setpoint") is no attitude, not the identity
    assert np.isnan(att_flu_enu_from_q_frd_ned(np.array([[0, 0, 0, 0], [np.nan, 0, 0, 0]]))).all()


def test_the_axes_by_hand() -> None:
    # level, facing north in NED: FLU -> ENU yaw +90 deg; 0.05 rad nose up: FLU pitch -0.05; right roll stays
    att = att_flu_enu_from_euler_frd_ned(np.array([[0.1, 0.05, 0.0]]))[0]
    np.testing.assert_allclose(att, [0.1, -0.05, np.pi / 2], atol=1e-12)


# ---------------------------------------------------------------------------------------------- ULog
def ulog_topics(flight: Flight = FLIGHT, *, setpoint: bool = True, status: bool = True) -> dict:
    us = lambda t: np.round(np.asarray(t) * 1e6).astype(np.uint64)  # noqa: E731
    f32 = np.float32
    t_cmd, t_att, t_pos = flight.t_cmd_s, flight.t_att_s, flight.t_pos_s
    thrust_body = np.zeros((len(t_cmd), 3), dtype=f32)
    thrust_body[:, 2] = -Flight.thrust(t_cmd)
    pos, vel = Flight.pos_ned(t_pos).astype(f32), Flight.vel_ned(t_pos).astype(f32)
    topics = {
        "vehicle_attitude": {"timestamp": us(t_att), "q": flight.q_att_frd_ned().astype(f32)},
        "vehicle_local_position": {
            "timestamp": us(t_pos), "x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2],
            "vx": vel[:, 0], "vy": vel[:, 1], "vz": vel[:, 2],
            "xy_valid": np.ones(len(t_pos), bool), "z_valid": np.ones(len(t_pos), bool),
            "v_xy_valid": np.ones(len(t_pos), bool), "v_z_valid": np.ones(len(t_pos), bool),
        },
    }
    if setpoint:
        topics["vehicle_attitude_setpoint"] = {
            "timestamp": us(t_cmd),
            "q_d": flight.q_cmd_frd_ned().astype(f32),
            "thrust_body": thrust_body,
        }
    if status:
        topics["vehicle_status"] = {
            "timestamp": us([1.0, ARM_S, 10.0, DISARM_S]),
            "arming_state": np.array([1, 2, 2, 1], dtype=np.uint8),
            "nav_state": np.array([14, 14, 14, 14], dtype=np.uint8),
        }
        topics["vehicle_land_detected"] = {
            "timestamp": us([1.0, TAKEOFF_S, 10.0, LAND_S]),
            "landed": np.array([True, False, False, True]),
        }
    return topics


@pytest.fixture
def ulog_path(tmp_path: Path) -> Path:
    return write_ulog(tmp_path / "flight.ulg", ulog_topics(), {"MPC_THR_HOVER": 0.42, "COM_ARM_WO_GPS": 1},
                      changed_params=[(int(5e6), "MPC_THR_HOVER", HOVER)])


def test_ulog_flight(ulog_path: Path) -> None:
    fs = read_ulog(ulog_path)
    assert (fs.log_format, fs.autopilot, fs.source) == ("ulog", "px4", str(ulog_path))
    assert_flight(fs)
    assert fs.flying == ((TAKEOFF_S, LAND_S),)  # armed and not landed
    assert fs.params["MPC_THR_HOVER"] == HOVER  # the change logged in flight applied, as a float
    assert fs.params["COM_ARM_WO_GPS"] == 1.0
    assert fs.hover_thrust_param == ("MPC_THR_HOVER", HOVER)


def test_ulog_without_status_topics_flies_where_thrust_is_above_idle(tmp_path: Path) -> None:
    fs = read_ulog(write_ulog(tmp_path / "f.ulg", ulog_topics(status=False), {"MPC_THR_HOVER": HOVER}))
    ((t0, t1),) = fs.flying
    assert t0 == pytest.approx(THRUST_ON_S, abs=0.021) and t1 == pytest.approx(THRUST_OFF_S, abs=0.021)


def test_ulog_cut_short_in_its_data_is_read_up_to_where_it_ends(ulog_path: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.ulg"
    data = ulog_path.read_bytes()
    cut.write_bytes(data[: len(data) // 2 + 7])  # mid-message
    fs = read_ulog(cut)
    assert 5.0 < fs.att_cmd_rad.t_s[-1] < 15.0
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 0], Flight.roll_cmd(fs.att_cmd_rad.t_s), atol=1e-5)


# ---------------------------------------------------------------------------------------------- DataFlash
def dataflash_messages(flight: Flight = FLIGHT, *, events: bool = True, att: bool = True) -> dict:
    """ArduCopter logs ATT, CTUN and XKF1 together (here at 25 Hz), two EKF3 cores, degrees with yaw 0..360."""
    t = flight.t_pos_s
    us = np.round(t * 1e6).astype(np.int64)
    deg = np.degrees
    pos, vel = Flight.pos_ned(t), Flight.vel_ned(t)
    thrust = Flight.thrust(t)
    msgs = {
        "CTUN": {"TimeUS": us, "ThI": thrust, "ABst": np.full_like(t, 0.01), "ThO": thrust + 0.01,
                 "ThH": np.full_like(t, HOVER), "Alt": -pos[:, 2]},
        "XKF1": {"TimeUS": np.repeat(us, 2), "C": np.tile([0, 1], len(t)),
                 "Roll": np.repeat(deg(Flight.roll(t)), 2),  # centidegrees on disk ('c')
                 "PN": np.repeat(pos[:, 0], 2) + np.tile([0.0, 50.0], len(t)),  # core 1 elsewhere: not used
                 "PE": np.repeat(pos[:, 1], 2), "PD": np.repeat(pos[:, 2], 2),
                 "VN": np.repeat(vel[:, 0], 2), "VE": np.repeat(vel[:, 1], 2), "VD": np.repeat(vel[:, 2], 2)},
    }
    if att:
        msgs["ATT"] = {
            "TimeUS": us,
            "DesRoll": deg(Flight.roll_cmd(t)), "DesPitch": np.full_like(t, deg(PITCH_FRD_RAD)),
            "DesYaw": deg(Flight.yaw_ned(t)) % 360.0,
            "Roll": deg(Flight.roll(t)), "Pitch": np.full_like(t, deg(0.9 * PITCH_FRD_RAD)),
            "Yaw": deg(Flight.yaw_ned(t - DELAY_S)) % 360.0,
        }
    if events:
        # the log opens on arming, so its first ARM record is the disarm at the end
        msgs["EV"] = {"TimeUS": np.array([ARM_S + 0.1, TAKEOFF_S, 17.5, LAND_S, DISARM_S]) * 1e6,
                      "Id": [15, 28, 17, 18, 11]}  # AUTO_ARMED, NOT_LANDED, LAND_COMPLETE_MAYBE, ..
        msgs["ARM"] = {"TimeUS": [DISARM_S * 1e6], "ArmState": [0]}
    return msgs


@pytest.fixture
def dataflash_path(tmp_path: Path) -> Path:
    return write_dataflash(tmp_path / "00000001.BIN", dataflash_messages(),
                           {"MOT_THST_HOVER": 0.39, "ATC_ANGLE_BOOST": 1.0, "GUID_OPTIONS": 8.0})


def test_dataflash_flight(dataflash_path: Path) -> None:
    fs = read_dataflash(dataflash_path)
    assert (fs.log_format, fs.autopilot) == ("dataflash", "ardupilot")
    assert_flight(fs)  # thrust is ThI (the attitude loop's input), not ThO = ThI + angle boost; core 0 only
    assert fs.flying == ((TAKEOFF_S, LAND_S),)  # NOT_LANDED .. LAND_COMPLETE, while armed
    assert fs.hover_thrust_param == ("MOT_THST_HOVER", 0.39)  # the float32's decimal, not 0.38999998569
    assert fs.params["GUID_OPTIONS"] == 8.0


def test_dataflash_touchdown_before_land_complete_is_not_flight(tmp_path: Path) -> None:
    """ArduCopter declares LAND_COMPLETE ~1 s after touchdown; meanwhile ThO is 0 (and ThI below 0)."""
    msgs = dataflash_messages()
    t = FLIGHT.t_pos_s
    msgs["CTUN"]["ThO"] = np.where(t < 16.98, msgs["CTUN"]["ThO"], 0.0)  # off at 17.0
    msgs["CTUN"]["ThI"] = np.where(t < 16.98, msgs["CTUN"]["ThI"], -0.1)
    fs = read_dataflash(write_dataflash(tmp_path / "touchdown.bin", msgs, {}))
    assert fs.flying == ((TAKEOFF_S, 17.0),)


def test_dataflash_parameter_logged_twice_keeps_the_last_value(tmp_path: Path) -> None:
    msgs = dataflash_messages()
    msgs["PARM"] = {"TimeUS": [10e6], "Name": ["MOT_THST_HOVER"], "Value": [0.41]}  # learnt in flight
    fs = read_dataflash(write_dataflash(tmp_path / "p.bin", msgs, {"MOT_THST_HOVER": 0.39}))
    assert fs.params["MOT_THST_HOVER"] == 0.41


def test_dataflash_without_events_flies_above_idle_and_above_the_start(tmp_path: Path) -> None:
    msgs = dataflash_messages(events=False)
    t = FLIGHT.t_pos_s
    msgs["CTUN"]["Alt"] = np.clip(t - 4.0, 0.0, 1.5)  # spins up at 2.5 s, leaves the ground at 4 s
    msgs["XKF1"]["PD"] = -np.repeat(np.clip(t - 4.0, 0.0, 1.5), 2)
    fs = read_dataflash(write_dataflash(tmp_path / "noev.bin", msgs, {"MOT_THST_HOVER": 0.39}))
    ((t0, t1),) = fs.flying
    assert t0 == pytest.approx(4.2, abs=0.041) and t1 == pytest.approx(THRUST_OFF_S, abs=0.041)


def test_dataflash_without_ekf_uses_pos(tmp_path: Path) -> None:
    msgs = dataflash_messages()
    del msgs["XKF1"]
    t = FLIGHT.t_pos_s
    lat0 = 47.0
    north_m = 0.5 * t
    msgs["POS"] = {"TimeUS": np.round(t * 1e6), "Lat": lat0 + np.degrees(north_m / 6_378_137.0),
                   "Lng": np.full_like(t, 8.0), "Alt": 400.0 + np.clip(t - 2.0, 0, 1.5)}
    fs = read_dataflash(write_dataflash(tmp_path / "pos.bin", msgs, {}))
    rel = fs.pos_enu_m.values - fs.pos_enu_m.values[0]
    np.testing.assert_allclose(rel[:, 1], north_m - north_m[0], atol=0.02)  # 1e-7 deg is 1.1 cm
    np.testing.assert_allclose(rel[:, 0], 0.0, atol=0.02)
    assert rel[-1, 2] == pytest.approx(1.5, abs=0.01)


GUIA_THRUST = 0.55  # what the companion sent; CTUN.ThI says 0.5 (so the two can be told apart)
GUIA_STRETCHES_S = ((2.5, 10.0), (10.8, 18.7))  # a 0.8 s gap: targets stopped arriving, then resumed
SHAPING_S = 0.05  # ATT.Des* here: the target after ArduCopter's input shaping, 50 ms behind the companion's


def guided_messages(*, n: int | None = None, climb_rate: bool = False) -> dict:
    """``dataflash_messages`` with ATT.Des* lagging (the shaped target) and GUIA at 40 Hz in two stretches
    (the first ``n`` records only if given): the companion's roll sine, pitch, yaw in -180..180 deg, and its
    thrust (``climb_rate``: Thrust 0 and ClimbRt 0.3 m/s, as ArduCopter logs a climb-rate target)."""
    msgs = dataflash_messages()
    t_att = msgs["ATT"]["TimeUS"] * 1e-6
    msgs["ATT"]["DesRoll"] = np.degrees(Flight.roll_cmd(t_att - SHAPING_S))
    us = np.concatenate([np.arange(round(a * 1e6), round(b * 1e6) + 1, 25_000) for a, b in GUIA_STRETCHES_S])
    us = us[:n]
    t = us * 1e-6
    msgs["GUIA"] = {
        "TimeUS": us, "Type": np.full(len(t), 6),
        "Roll": np.degrees(Flight.roll_cmd(t)), "Pitch": np.full_like(t, np.degrees(PITCH_FRD_RAD)),
        "Yaw": np.degrees(Flight.yaw_ned(t)),
        "Thrust": np.full_like(t, 0.0 if climb_rate else GUIA_THRUST), "ClimbRt": np.full_like(t, 0.3 * climb_rate),
    }
    return msgs


def test_dataflash_guided_targets_are_the_command(tmp_path: Path) -> None:
    """A companion flew it in GUIDED: GUIA (before the shaping) is the command, and flight is while it arrives."""
    path = write_dataflash(tmp_path / "guided.bin", guided_messages(), {"MOT_THST_HOVER": 0.39, "GUID_OPTIONS": 8})
    fs = read_dataflash(path)
    t = fs.att_cmd_rad.t_s
    assert len(t) == 301 + 317 and t[0] == pytest.approx(2.5) and t[-1] == pytest.approx(18.7)
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 0], Flight.roll_cmd(t), atol=1e-5)  # not 50 ms late
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 1], -PITCH_FRD_RAD, atol=1e-5)
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 2], Flight.yaw_enu(t), atol=1e-5)  # unwrapped, aligned
    # thrust: the companion's 0.55 while targets arrive (GUID_OPTIONS bit 3), CTUN.ThI (0.5) between them
    tt, thrust = fs.thrust_cmd.t_s, fs.thrust_cmd.values
    us = np.round(tt * 1e6)
    guided = ((us >= 2.5e6) & (us <= 10.0e6)) | ((us >= 10.8e6) & (us <= 18.7e6))
    np.testing.assert_allclose(thrust[guided], GUIA_THRUST, atol=F32)
    np.testing.assert_allclose(thrust[~guided], Flight.thrust(tt[~guided]), atol=F32)
    assert ((us > 10.0e6) & (us < 10.8e6)).sum() == 19  # CTUN at 25 Hz in the gap
    assert np.ravel(fs.flying) == pytest.approx([TAKEOFF_S, 10.0, 10.8, LAND_S])  # airborne, on the targets
    assert fs.params["GUID_OPTIONS"] == 8.0


def test_dataflash_guided_climb_rate_targets_keep_ctun_thrust(tmp_path: Path) -> None:
    """GUID_OPTIONS without bit 3: SET_ATTITUDE_TARGET.thrust was a climb rate; the throttle is CTUN.ThI's."""
    path = write_dataflash(tmp_path / "climb.bin", guided_messages(climb_rate=True), {"GUID_OPTIONS": 0})
    fs = read_dataflash(path)
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 0], Flight.roll_cmd(fs.att_cmd_rad.t_s), atol=1e-5)
    assert fs.att_cmd_rad.t_s[0] == pytest.approx(2.5)
    tt = fs.thrust_cmd.t_s
    np.testing.assert_allclose(tt, FLIGHT.t_pos_s, atol=1e-6)
    np.testing.assert_allclose(fs.thrust_cmd.values, Flight.thrust(tt), atol=F32)


def test_dataflash_rate_only_guided_targets_carry_no_attitude(tmp_path: Path) -> None:
    """Attitude ignored: ArduCopter logs the zero quaternion's Euler angles, 0, 0, 0 (not a level command)."""
    msgs = guided_messages()
    msgs["GUIA"]["Roll"][100:110] = msgs["GUIA"]["Pitch"][100:110] = msgs["GUIA"]["Yaw"][100:110] = 0.0
    fs = read_dataflash(write_dataflash(tmp_path / "rates.bin", msgs, {"GUID_OPTIONS": 8}))
    assert len(fs.att_cmd_rad) == 301 + 317 - 10
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 0], Flight.roll_cmd(fs.att_cmd_rad.t_s), atol=1e-5)


def test_dataflash_with_few_guided_targets_falls_back_to_att(tmp_path: Path) -> None:
    path = write_dataflash(tmp_path / "few.bin", guided_messages(n=49), {"GUID_OPTIONS": 8})
    fs = read_dataflash(path)
    t = fs.att_cmd_rad.t_s
    np.testing.assert_allclose(t, FLIGHT.t_pos_s, atol=1e-6)  # ATT's instants
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 0], Flight.roll_cmd(t - SHAPING_S), atol=1e-5)  # Des*
    np.testing.assert_allclose(fs.thrust_cmd.values, Flight.thrust(fs.thrust_cmd.t_s), atol=F32)  # CTUN.ThI
    assert fs.flying == ((TAKEOFF_S, LAND_S),)  # not restricted to the 49 targets' 1.2 s


# ---------------------------------------------------------------------------------------------- tlog
def tlog_messages(
    flight: Flight = FLIGHT,
    *,
    autopilot: int = mav2.MAV_AUTOPILOT_PX4,
    target: bool = True,
    companion_clock_s: float | None = None,
    ext_state: bool = True,
) -> list:
    """The autopilot's telemetry as a ground station logs it, 10 ms after it was sent; with
    ``companion_clock_s`` also a companion's SET_ATTITUDE_TARGET (thrust 0.55) stamped on its own clock."""
    rx_s = 0.01
    out: list = []
    ms = lambda t: round(t * 1e3)  # noqa: E731
    for t in np.arange(0.0, T1_S + 1.0, 0.5):
        armed = ARM_S <= t < DISARM_S
        base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        out.append((WALL0_S + t + rx_s, mav2.MAVLink_heartbeat_message(mav2.MAV_TYPE_QUADROTOR, autopilot, base,
                                                                        0, mav2.MAV_STATE_ACTIVE, 3)))
        out.append((WALL0_S + t + rx_s, mav2.MAVLink_heartbeat_message(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID,
                                                                        0, 0, 0, 3), (255, 190)))
        if ext_state:
            landed = 2 if TAKEOFF_S <= t < LAND_S else 1
            out.append((WALL0_S + t + rx_s, mav2.MAVLink_extended_sys_state_message(0, landed)))
    for t, q, thrust in zip(flight.t_cmd_s, flight.q_cmd_frd_ned(), Flight.thrust(flight.t_cmd_s), strict=True):
        if target:
            out.append((WALL0_S + t + rx_s, mav2.MAVLink_attitude_target_message(ms(t), 7, q, 0, 0, 0, thrust)))
        if companion_clock_s is not None:
            sent = mav2.MAVLink_set_attitude_target_message(ms(t + companion_clock_s), 1, 1, 7, q, 0, 0, 0,
                                                            min(thrust * 1.1, 1.0))
            out.append((WALL0_S + t + 0.002, sent, COMPANION))  # logged on the companion, as it was sent
    t_att = flight.t_att_s
    rolls, yaws = Flight.roll(t_att), Flight.yaw_ned(t_att - DELAY_S)
    for t, roll, yaw in zip(t_att, rolls, yaws, strict=True):
        out.append((WALL0_S + t + rx_s, mav2.MAVLink_attitude_message(ms(t), roll, 0.9 * PITCH_FRD_RAD, yaw, 0, 0, 0)))
    for t, pos, vel in zip(flight.t_pos_s, Flight.pos_ned(flight.t_pos_s), Flight.vel_ned(flight.t_pos_s),
                           strict=True):
        out.append((WALL0_S + t + rx_s, mav2.MAVLink_local_position_ned_message(ms(t), *pos, *vel)))
    # PX4 sends an INT32 parameter's bytes in the float
    int_as_float = struct.unpack("<f", struct.pack("<i", 1))[0]
    out.append((WALL0_S + 1.5, mav2.MAVLink_param_value_message(b"MPC_THR_HOVER", HOVER, mav2.MAV_PARAM_TYPE_REAL32,
                                                                  2, 0)))
    out.append((WALL0_S + 1.5, mav2.MAVLink_param_value_message(b"COM_ARM_WO_GPS", int_as_float,
                                                                  mav2.MAV_PARAM_TYPE_INT32, 2, 1)))
    out.sort(key=lambda item: item[0])
    return out


def test_tlog_flight_on_the_autopilots_clock(tmp_path: Path) -> None:
    fs = read_tlog(write_tlog(tmp_path / "flight.tlog", tlog_messages()))
    assert (fs.log_format, fs.autopilot) == ("tlog", "px4")
    assert_flight(fs)  # time_boot_ms, not the wall stamps 1.77e9 s and 10 ms later
    # armed 2..19 from HEARTBEAT, in the air 3..18 from EXTENDED_SYS_STATE (no time_boot_ms: via the wall clock)
    ((t0, t1),) = fs.flying
    assert t0 == pytest.approx(TAKEOFF_S, abs=1e-3) and t1 == pytest.approx(LAND_S, abs=1e-3)
    assert fs.params == {"MPC_THR_HOVER": HOVER, "COM_ARM_WO_GPS": 1.0}


def test_tlog_prefers_the_companions_set_attitude_target_on_its_own_clock(tmp_path: Path) -> None:
    msgs = tlog_messages(companion_clock_s=1000.0)  # the companion's clock runs 1000 s ahead
    fs = read_tlog(write_tlog(tmp_path / "companion.tlog", msgs))
    t = fs.thrust_cmd.t_s
    np.testing.assert_allclose(fs.thrust_cmd.values, np.where((t >= THRUST_ON_S) & (t < THRUST_OFF_S), 0.55, 0.0),
                               atol=F32)
    # put on the autopilot's clock through the wall stamps: sent 8 ms before the autopilot's echo is logged
    assert t[0] == pytest.approx(T0_S, abs=0.011)
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 0], Flight.roll_cmd(t), atol=0.011 * 2 * np.pi * 0.05)


def test_tlog_companion_stamped_with_the_autopilots_clock_keeps_its_stamps(tmp_path: Path) -> None:
    fs = read_tlog(write_tlog(tmp_path / "own.tlog", tlog_messages(target=False, companion_clock_s=0.0)))
    np.testing.assert_allclose(fs.thrust_cmd.t_s[[0, -1]], FLIGHT.t_cmd_s[[0, -1]], atol=1e-6)
    np.testing.assert_allclose(fs.att_cmd_rad.values[:, 0], Flight.roll_cmd(fs.att_cmd_rad.t_s), atol=1e-5)


def test_tlog_ardupilot_without_extended_sys_state_flies_armed_above_idle(tmp_path: Path) -> None:
    msgs = tlog_messages(autopilot=mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, ext_state=False)
    fs = read_tlog(write_tlog(tmp_path / "ap.tlog", msgs))
    assert fs.autopilot == "ardupilot"
    ((t0, t1),) = fs.flying
    assert t0 == pytest.approx(THRUST_ON_S, abs=0.021) and t1 == pytest.approx(THRUST_OFF_S, abs=0.021)
    # ArduPilot casts integer parameters to float: the PX4-packed bytes are not unpacked for it
    assert fs.params["COM_ARM_WO_GPS"] != 1.0


# ---------------------------------------------------------------------------------------------- refused files
READERS = {"ulog": read_ulog, "dataflash": read_dataflash, "tlog": read_tlog}


def write_good(kind: str, path: Path) -> Path:
    if kind == "ulog":
        return write_ulog(path, ulog_topics(), {"MPC_THR_HOVER": HOVER})
    if kind == "dataflash":
        return write_dataflash(path, dataflash_messages(), {"MOT_THST_HOVER": 0.39})
    return write_tlog(path, tlog_messages())


@pytest.mark.parametrize("kind", READERS)
def test_empty_file(kind: str, tmp_path: Path) -> None:
    path = tmp_path / f"empty.{kind}"
    path.write_bytes(b"")
    with pytest.raises(IdentifyError, match=rf"{path}: empty file"):
        READERS[kind](path)


@pytest.mark.parametrize("kind", READERS)
def test_missing_file(kind: str, tmp_path: Path) -> None:
    with pytest.raises(IdentifyError, match="no such"):
        READERS[kind](tmp_path / "nothing_here")


@pytest.mark.parametrize("kind", READERS)
def test_garbage_file(kind: str, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / f"garbage.{kind}"
    path.write_bytes(np.random.default_rng(3).integers(0, 256, 200_000, dtype=np.uint8).tobytes())
    with pytest.raises(IdentifyError, match=str(path)):
        READERS[kind](path)
    assert capfd.readouterr() == ("", "")  # what the parsers print about the bytes stays off the terminal


@pytest.mark.parametrize(
    ("kind", "missing"),
    [("ulog", "vehicle_attitude_setpoint"), ("dataflash", "ATT"), ("tlog", "ATTITUDE_TARGET")],
)
def test_truncated_before_the_setpoints(kind: str, missing: str, tmp_path: Path) -> None:
    good = write_good(kind, tmp_path / f"good.{kind}").read_bytes()
    cut = {"ulog": 400, "dataflash": 300, "tlog": 200}[kind]  # in the definitions / the first records
    path = tmp_path / f"cut.{kind}"
    path.write_bytes(good[:cut])
    with pytest.raises(IdentifyError, match=rf"{path}: .*{missing}"):
        READERS[kind](path)


@pytest.mark.parametrize("kind", READERS)
def test_garbled_after_the_header(kind: str, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    """A real header, then noise where the records should be."""
    good = write_good(kind, tmp_path / f"good.{kind}").read_bytes()
    noise = np.random.default_rng(5).integers(0, 256, len(good) - 200, dtype=np.uint8).tobytes()
    path = tmp_path / f"garbled.{kind}"
    path.write_bytes(good[:200] + noise)
    with pytest.raises(IdentifyError, match=str(path)):
        READERS[kind](path)
    assert capfd.readouterr() == ("", "")  # not even pymavlink's C indexer's printf() of every bad byte


def test_no_attitude_setpoint(tmp_path: Path) -> None:
    ulg = write_ulog(tmp_path / "nosp.ulg", ulog_topics(setpoint=False), {"MPC_THR_HOVER": HOVER})
    with pytest.raises(IdentifyError, match=rf"{ulg}: no vehicle_attitude_setpoint topic"):
        read_ulog(ulg)
    bin_ = write_dataflash(tmp_path / "noatt.bin", dataflash_messages(att=False), {"MOT_THST_HOVER": 0.39})
    with pytest.raises(IdentifyError, match=rf"{bin_}: no ATT messages"):
        read_dataflash(bin_)
    tlog = write_tlog(tmp_path / "notarget.tlog", tlog_messages(target=False))
    with pytest.raises(IdentifyError, match=rf"{tlog}: no ATTITUDE_TARGET or SET_ATTITUDE_TARGET"):
        read_tlog(tlog)


def test_ulog_without_local_position_names_it(tmp_path: Path) -> None:
    topics = ulog_topics()
    del topics["vehicle_local_position"]
    path = write_ulog(tmp_path / "nopos.ulg", topics, {})
    with pytest.raises(IdentifyError, match=rf"{path}: no vehicle_local_position"):
        read_ulog(path)


def test_ulog_with_a_corrupt_record_is_read_quietly(ulog_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    """A data record for a subscription that does not exist: pyulog warns (prints) and flags the file corrupt;
    the rest of the log is good and is read, and nothing reaches the terminal."""
    with ulog_path.open("ab") as f:
        f.write(struct.pack("<HBH", 10, ord("D"), 999) + bytes(8))
    fs = read_ulog(ulog_path)
    assert len(fs.att_cmd_rad) == len(FLIGHT.t_cmd_s)
    assert capfd.readouterr() == ("", "")
