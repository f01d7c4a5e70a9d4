"""PX4's offboard-loss failsafe: setpoints stop -> Hold within COM_OF_LOSS_T, then Land, gently, then disarm."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from mpcflight.logread import read_messages
from tests.plant.test_plant_flight import _altitude_thrust
from tests.plant_harness import MavClient, level_q, running_plant

pytestmark = pytest.mark.slow


def test_offboard_loss_holds_then_lands(tmp_path):
    with running_plant(tmp_path) as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            hover = client.param("MPC_THR_HOVER")
            client.setpoint = {"q": level_q(), "thrust": 0.0}
            client.start_stream(50.0)
            time.sleep(0.6)
            assert client.arm() == mavlink.MAV_RESULT_ACCEPTED
            assert client.set_mode(px4.OFFBOARD_MODE) == mavlink.MAV_RESULT_ACCEPTED
            t_end = time.monotonic() + 6.0
            while time.monotonic() < t_end:
                lp = client.local_position()
                client.setpoint = {"q": level_q(), "thrust": _altitude_thrust(hover, lp.z, lp.vz, 2.0)}
            client.stop_stream()  # the companion "dies": no more setpoints, no mode change
            deadline = time.monotonic() + 30.0
            armed = True
            while time.monotonic() < deadline and armed:
                state = client.heartbeat_mode()
                armed = state is not None and state[0]
            assert not armed, "landed and disarmed by the failsafe"
        finally:
            client.close()

    setpoints = [m.data["t_s"] for m in read_messages(plant.log_path, {"/plant/setpoint"})]
    loop = [m.data for m in read_messages(plant.log_path, {"/plant/attitude_loop"})]
    truth = [m.data for m in read_messages(plant.log_path, {"/plant/truth"})]
    last_sp = max(setpoints)
    modes = [(d["t_s"], d["custom_mode"]) for d in loop]
    t_hold = next(t for t, mode in modes if t > last_sp and mode == px4.HOLD_MODE)
    t_land = next(t for t, mode in modes if t > t_hold and mode == px4.LAND_MODE)
    assert t_hold - last_sp <= 1.1, f"failsafe engaged {t_hold - last_sp:.2f} s after the last setpoint"
    assert 4.0 < t_land - t_hold < 6.5, "held (COM_FAIL_ACT_T = 5 s) before landing"
    t = np.array([d["t_s"] for d in truth])
    z = np.array([d["pos_ned_m"][2] for d in truth])
    vz = np.array([d["vel_ned_mps"][2] for d in truth])
    during_hold = (t > t_hold + 1.0) & (t < t_land)
    assert np.all(np.abs(-z[during_hold] - 2.0) < 0.5), "held altitude during the failsafe hold"
    on_ground = np.array([d["on_ground"] for d in truth])
    touchdown = np.flatnonzero(on_ground[1:] & ~on_ground[:-1])
    assert touchdown.size >= 1
    assert vz[touchdown[-1]] < 1.0, "touched down gently"
    assert z.max() <= 1e-6, "never below the ground"
