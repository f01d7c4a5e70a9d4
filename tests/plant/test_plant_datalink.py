"""GCS data-link loss in the running plant, as PX4: HEARTBEATs of type MAV_TYPE_GCS on either link keep the link
alive; with NAV_DLL_ACT set, none for COM_DL_LOSS_T runs the action (and arming needs the link), with the
default (0, disabled) nothing happens. Lockstep, so the timeout is measured on the plant clock exactly."""

from __future__ import annotations

import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from mpcflight.logread import read_messages
from tests import lockstep_driver as ls
from tests.plant.test_plant_flight import _altitude_thrust
from tests.plant_harness import MavClient, free_udp_port, level_q, running_plant

pytestmark = pytest.mark.slow
LOSS_T_S = 5.0  # COM_DL_LOSS_T (its minimum)
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


def _gcs_heartbeat(client: MavClient) -> None:
    with client._lock:
        client.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                       mavlink.MAV_STATE_ACTIVE)


def _flight(tmp_path, params: dict, gcs_beats: dict[str, list[float]], until_s: float, arm_at: list[float]):
    """Lockstep flight: arm at ``arm_at`` (the last one should work), Offboard, climb to 1.5 m; GCS heartbeats
    at the plant times ``gcs_beats[link]`` on the offboard link (the client itself, as MAVSDK configured as a
    ground station does) or on the GCS link (a second client on the plant's 14550-style port)."""
    conditions = tmp_path / "conditions.yaml"
    conditions.write_text(yaml.safe_dump({"seed": 2, "params": params}))
    gcs_port = free_udp_port()
    with running_plant(tmp_path, "--lockstep", "--lockstep-period-us", str(ls.PERIOD_US), "--conditions",
                       str(conditions), "--gcs-port", str(gcs_port), "--gcs-local-port",
                       str(free_udp_port())) as plant:
        client = MavClient(plant.client_port)
        gcs = MavClient(gcs_port, source_system=px4.GCS_SYSID, source_component=mavlink.MAV_COMP_ID_MISSIONPLANNER)
        try:
            gcs.wait_heartbeat()  # the GCS client learns the plant's address from its stream
            client.wait_heartbeat()
            hover = client.param("MPC_THR_HOVER")
            assert hover is not None
            done: set = set()
            offboard_at = arm_at[-1] + 0.1

            def control(t_s: float, rx):
                for link, times in gcs_beats.items():
                    for t_beat in times:
                        if ls.once(t_s, t_beat, done, link):
                            _gcs_heartbeat(client if link == "offboard" else gcs)
                for t_arm in arm_at:
                    if ls.once(t_s, t_arm, done, "arm"):
                        ls.arm(client)
                if ls.once(t_s, offboard_at, done, "offboard"):
                    ls.set_mode(client, px4.OFFBOARD_MODE)
                lp = ls.latest(rx, "LOCAL_POSITION_NED")
                thrust = _altitude_thrust(hover, lp.z, lp.vz, 1.5) if t_s > offboard_at and lp else 0.0
                return level_q(), thrust

            rx = ls.fly(client, until_s, control)
        finally:
            gcs.close()
            client.close()
    loop = [(m.data["t_s"], m.data["custom_mode"], m.data["armed"])
            for m in read_messages(plant.log_path, {"/plant/attitude_loop"})]
    events = [(m.data["message"]) for m in read_messages(plant.log_path, {"/plant/events"})]
    return rx, loop, events


def test_gcs_heartbeats_stopping_run_nav_dll_act_after_com_dl_loss_t(tmp_path):
    # One GCS heartbeat on the offboard link lets the second arming through; then the GCS link alone keeps
    # the data link alive until 2.1 s (the offboard-link beat alone would run out at 5.35 s).
    rx, loop, events = _flight(tmp_path, {"NAV_DLL_ACT": 1, "COM_DL_LOSS_T": LOSS_T_S},
                               {"offboard": [0.35], "gcs": [0.6, 1.1, 1.6, 2.1]}, 8.0, arm_at=[0.3, 0.5])
    answers = [result for _, result in ls.acks(rx, ARM)]
    assert answers == [mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_ACCEPTED], answers
    texts = [r.msg.text for r in rx if r.kind == "STATUSTEXT"]
    assert any("no connection to the ground station" in t for t in texts), texts
    t_hold = next(t for t, mode, armed in loop if t > 1.0 and mode == px4.HOLD_MODE)
    assert all(mode == px4.OFFBOARD_MODE for t, mode, _ in loop if 0.7 < t < t_hold), "flew Offboard until then"
    last_beat = 2.1
    assert LOSS_T_S < t_hold - last_beat <= LOSS_T_S + 0.03, f"data link loss {t_hold - last_beat:.3f} s after"
    assert any("no connection to the ground station, holding" in e for e in events), events
    assert all(armed for t, _, armed in loop if t > t_hold), "Hold (NAV_DLL_ACT = 1), still flying"


def test_default_nav_dll_act_ignores_the_gcs_going_quiet(tmp_path):
    # NAV_DLL_ACT left at its default; arming needs no GCS then, and its silence after 0.8 s changes nothing
    rx, loop, events = _flight(tmp_path, {"COM_DL_LOSS_T": LOSS_T_S}, {"gcs": [0.3, 0.8]}, 7.0, arm_at=[0.2])
    assert [result for _, result in ls.acks(rx, ARM)] == [mavlink.MAV_RESULT_ACCEPTED]
    assert all(mode == px4.OFFBOARD_MODE for t, mode, _ in loop if 0.6 < t <= 7.0), "stayed in Offboard"
    assert max(t for t, _, _ in loop) > 0.8 + LOSS_T_S + 1.0
    assert not [e for e in events if "ground station" in e], events
