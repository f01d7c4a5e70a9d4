"""Lockstep: the plant waits at each control instant for the answer, runs faster than real time, and is
deterministic for a seed; a silent peer makes it fall back to the wall clock so failsafes still engage."""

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
PERIOD_US = 25_000


def _fly_lockstep(client: MavClient, sim_seconds: float, stop_answering_at_s: float | None = None) -> dict:
    """Answer every tick marker with a setpoint stamped with it; arm and climb on the way."""
    client.wait_heartbeat()
    hover = client.param("MPC_THR_HOVER")
    lp = client.local_position(5.0)
    state = {"z": lp.z, "vz": lp.vz}
    client.send_attitude(level_q(), 0.0, time_boot_ms=0)  # the first setpoint starts the clock
    ticks, armed_sent, offboard_sent = 0, False, False
    wall0 = time.monotonic()
    last_stamp = 0
    while True:
        msg = client.recv(["SYSTEM_TIME", "LOCAL_POSITION_NED"], 5.0)
        if msg is None:
            break
        if msg.get_type() == "LOCAL_POSITION_NED":
            state = {"z": msg.z, "vz": msg.vz}
            continue
        stamp = msg.time_boot_ms
        if stamp <= last_stamp:
            continue
        last_stamp = stamp
        t_s = stamp * 1e-3
        if t_s > sim_seconds:
            break
        if stop_answering_at_s is not None and t_s >= stop_answering_at_s:
            break
        ticks += 1
        if t_s >= 0.5 and not armed_sent:
            client.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            armed_sent = True
        if t_s >= 0.6 and not offboard_sent:
            main, sub = px4.decode_custom_mode(px4.OFFBOARD_MODE)
            flag = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            client.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, flag, main, sub, 0, 0, 0, 0)
            offboard_sent = True
        thrust = _altitude_thrust(hover, state["z"], state["vz"], 1.5) if offboard_sent else 0.0
        client.send_attitude(level_q(), thrust, time_boot_ms=stamp)
    return {"ticks": ticks, "wall_s": time.monotonic() - wall0, "last_stamp_ms": last_stamp}


def _truth(path) -> np.ndarray:
    return np.array([m.data["pos_ned_m"] for m in read_messages(path, {"/plant/truth"})])


def test_lockstep_is_deterministic_and_faster_than_real_time(tmp_path):
    results, truths = [], []
    for run in range(2):
        d = tmp_path / f"run{run}"
        d.mkdir()
        with running_plant(d, "--lockstep", "--lockstep-period-us", str(PERIOD_US), "--seed", "3") as plant:
            client = MavClient(plant.client_port)
            results.append(_fly_lockstep(client, sim_seconds=8.0))
            client.close()
        truths.append(_truth(plant.log_path))
    for r in results:
        assert r["ticks"] == pytest.approx(8.0 / 0.025, abs=2), "one answer per control instant"
        assert r["wall_s"] < 8.0, "lockstep ran faster than real time"
    n = min(len(truths[0]), len(truths[1]))
    assert n > 700
    assert -truths[0][:n, 2].min() > 1.2, "climbed"
    np.testing.assert_array_equal(truths[0][:n], truths[1][:n])


def test_clock_frozen_until_first_setpoint(tmp_path):
    with running_plant(tmp_path, "--lockstep", log=False) as plant:
        client = MavClient(plant.client_port)
        client.wait_heartbeat()
        stamps = {client.recv("ATTITUDE", 2.0).time_boot_ms for _ in range(10)}
        client.close()
    assert stamps == {0} or max(stamps) < 10, "no time passes without a setpoint"


def test_silent_peer_falls_back_to_wall_clock_and_failsafe_engages(tmp_path):
    with running_plant(tmp_path, "--lockstep", "--lockstep-timeout", "0.5") as plant:
        client = MavClient(plant.client_port)
        _fly_lockstep(client, sim_seconds=6.0, stop_answering_at_s=5.0)
        # Peer silent now: after 0.5 s wall the plant paces itself and the offboard-loss failsafe engages.
        hold = client.recv("HEARTBEAT", 6.0,
                           lambda m: m.get_srcComponent() == 1 and m.custom_mode == px4.HOLD_MODE)
        client.close()
    assert hold is not None, "failsafe Hold engaged with the companion silent"
