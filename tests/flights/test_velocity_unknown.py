"""A flow dropout is "velocity unknown": the plant's messages say so (never a frozen value, never a crash on
packing) and the companion's decoder keeps the position and skips the velocity. Real pymavlink framing and
parsing, a real SensorSuite behind the fault filter; the lockstep flight is tests/flights/test_delayed_link_flights.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.link.measurements import MeasurementDecoder, PositionMeasurement
from plant.dynamics.multirotor import VehicleState
from plant.faults.sensors import FaultySensors
from plant.link import telemetry
from plant.sensors.sensors import SensorsConfig, SensorSuite

UNKNOWN_VEL = np.full(3, math.nan)


def _wire(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    """Through real framing: pack as the plant does, parse as the companion does."""
    (parsed,) = mavlink.MAVLink(None).parse_buffer(msg.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1)))
    return parsed


def _snapshot(vel_ned_mps: np.ndarray) -> telemetry.TelemetrySnapshot:
    return telemetry.TelemetrySnapshot(time_us=5_000_000, pos_time_us=4_990_000, pos_ned_m=np.array([1.0, -2.0, -1.5]),
                                       vel_ned_mps=vel_ned_mps)


def test_unknown_velocity_packs_as_nan_or_the_documented_unknown() -> None:
    snap = _snapshot(UNKNOWN_VEL)
    build = {name: _wire(telemetry.build(None, getattr(mavlink, f"MAVLINK_MSG_ID_{name}"), snap))
             for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "VFR_HUD")}
    lpn = build["LOCAL_POSITION_NED"]
    assert all(math.isnan(getattr(lpn, k)) for k in ("vx", "vy", "vz"))
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((1.0, -2.0, -1.5))  # the position goes on
    gpi = build["GLOBAL_POSITION_INT"]
    assert (gpi.vx, gpi.vy, gpi.vz) == (0, 0, 0) and gpi.relative_alt == 1500
    gps = build["GPS_RAW_INT"]
    assert gps.vel == 65535 and gps.cog == 65535  # MAVLink: "If unknown, set to: UINT16_MAX"
    hud = build["VFR_HUD"]
    assert math.isnan(hud.groundspeed) and math.isnan(hud.climb)
    # a known velocity is unchanged
    known = _snapshot(np.array([0.3, -0.4, 0.1]))
    gps = _wire(telemetry.build(None, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, known))
    assert gps.vel == 50 and abs(gps.cog - math.degrees(math.atan2(-0.4, 0.3)) % 360 * 100) < 1.0
    gpi = _wire(telemetry.build(None, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, known))
    assert (gpi.vx, gpi.vy, gpi.vz) == (30, -40, 10)


def test_flow_dropout_makes_the_held_sample_unknown_and_the_end_restores_it() -> None:
    cfg = SensorsConfig()
    suite = SensorSuite(cfg, seed=1)
    sensors = FaultySensors(suite, cfg, seed=1)
    truth_vel = np.array([0.5, 0.0, -0.2])
    for k in range(1, 40):  # 0.2 s of a vehicle moving at truth_vel
        t = 0.005 * k
        state = VehicleState(truth_vel * t, truth_vel.copy(), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(4))
        suite.update(t, state, np.array([0.0, 0.0, -9.80665]))
    before = sensors.latest("flow", 0.2)
    assert before is not None and np.all(np.isfinite(before.raw[1]))
    sensors.start_dropout("flow", 0.2)
    held = sensors.latest("flow", 0.3)
    assert all(math.isnan(v) for v in held.raw[1]) and all(math.isnan(v) for v in held.raw[0])
    assert sensors.unhealthy_bits() == mavlink.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW
    assert not sensors.suppressed_messages()  # LOCAL_POSITION_NED goes on, with mocap's position
    mocap = sensors.latest("mocap", 0.2)
    assert mocap is not None and np.all(np.isfinite(mocap.raw[0]))
    sensors.end_dropout("flow")
    assert np.all(np.isfinite(sensors.latest("flow", 0.2).raw[1]))


def test_decoder_keeps_the_position_and_skips_an_unknown_velocity() -> None:
    dec = MeasurementDecoder()
    lpn = mavlink.MAVLink_local_position_ned_message
    (pos,) = dec.decode(_wire(lpn(1000, 1.0, 2.0, -3.0, math.nan, math.nan, math.nan)))
    assert isinstance(pos, PositionMeasurement) and pos.t_s == pytest.approx(1.0)
    np.testing.assert_allclose(pos.pos_enu_m, [2.0, 1.0, 3.0])
    assert len(dec.decode(_wire(lpn(1010, 1.0, 2.0, -3.0, 0.1, math.inf, 0.0)))) == 1  # one bad axis: all unknown
    assert len(dec.decode(_wire(lpn(1020, 1.0, 2.0, -3.0, 0.1, 0.2, 0.0)))) == 2
    assert dec.decode(_wire(lpn(1030, math.nan, 2.0, -3.0, 0.1, 0.2, 0.0))) == []  # no position: rejected
    s = dec.stats
    assert (s.accepted, s.velocity_unknown, s.non_finite) == (3, 2, 1)
