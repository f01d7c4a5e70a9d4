"""Pre-arm checks in the running plant: a sensor dropout fails them as on PX4 (arming refused with
TEMPORARILY_REJECTED and a STATUSTEXT that says why, SYS_STATUS's PREARM_CHECK health bit cleared), and they
pass again when it ends. Lockstep, so every window and command falls on a known plant time."""

from __future__ import annotations

import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink

from plant.faults.sensors import HEALTH_BITS
from tests import lockstep_driver as ls
from tests.plant_harness import MavClient, running_plant

pytestmark = pytest.mark.slow
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
# sensor -> its dropout window [start, end) s after boot, and the time an arm command is sent inside it
WINDOWS = {"imu": (0.2, 0.8), "attitude": (1.2, 1.8), "mocap": (2.2, 2.8), "flow": (3.2, 3.8)}
ARM_AT = {sensor: round(start + 0.3, 3) for sensor, (start, _) in WINDOWS.items()}
DISARM_AT = 3.7


def _conditions(tmp_path) -> str:
    faults = [f"sensor_dropout@{start}+{end - start:.1f}:sensor={sensor},after=boot"
              for sensor, (start, end) in WINDOWS.items()]
    path = tmp_path / "conditions.yaml"
    path.write_text(yaml.safe_dump({"seed": 1, "faults": faults}))
    return str(path)


def _statustexts(received: list) -> list[tuple[float, str]]:
    """STATUSTEXTs as a MAVLink 2 client reads them: the chunks of one id (chunk_seq 0, 1, ...) joined."""
    texts: list[tuple[float, str]] = []
    pending: dict[int, list[str]] = {}
    for r in received:
        m = r.msg
        if m.id == 0:
            texts.append((r.t_block_us * 1e-6, m.text))
            continue
        parts = pending.setdefault(m.id, [])
        assert m.chunk_seq == len(parts), "chunks in order"
        parts.append(m.text)
        if len(m.text) < 50:  # the last chunk (null-terminated, or the empty terminator)
            texts.append((r.t_block_us * 1e-6, "".join(pending.pop(m.id))))
    assert not pending, pending
    return texts


def test_a_sensor_dropout_fails_the_prearm_checks_and_arming(tmp_path):
    with running_plant(tmp_path, "--lockstep", "--lockstep-period-us", str(ls.PERIOD_US),
                       "--conditions", _conditions(tmp_path), log=False) as plant:
        client = MavClient(plant.client_port)
        sent: set = set()

        def control(t_s: float, _rx):
            for t_cmd, action in [*((t, True) for t in ARM_AT.values()), (DISARM_AT, False)]:
                if ls.once(t_s, t_cmd, sent):
                    ls.arm(client, action)
            return ls.idle(t_s)

        try:
            rx = ls.fly(client, 4.0, control)
        finally:
            client.close()

    # The answers, in order: refused while imu, attitude or mocap (Hold needs a position) are out; flow is not
    # required (the position comes from mocap), so arming in its window is accepted, as is the disarm.
    answers = ls.acks(rx, ARM)
    tags = [round(ARM_AT[s] + 0.01, 3) for s in WINDOWS] + [round(DISARM_AT + 0.01, 3)]
    assert [(round(t * 1e-6, 3), result) for t, result in answers] == list(zip(tags, [
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED,  # PX4 answers a failed arming check so (Commander.cpp)
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
        mavlink.MAV_RESULT_ACCEPTED,
        mavlink.MAV_RESULT_ACCEPTED,
    ], strict=True)), answers

    texts = _statustexts([r for r in rx if r.kind == "STATUSTEXT" and r.t_block_us])
    for sensor, why in [("imu", "sensors unhealthy (imu)"), ("attitude", "sensors unhealthy (attitude)"),
                        ("mocap", "Hold mode needs a local position estimate")]:  # (two chunks)
        t_arm = ARM_AT[sensor]
        said = [text for t, text in texts if t_arm < t <= t_arm + 0.02]
        assert any("Arming denied" in text and why in text for text in said), (sensor, said)

    # SYS_STATUS (5 Hz): PREARM_CHECK healthy except in the three windows that fail the checks; the dropped
    # sensor's own health bits cleared in its window (flow's too, though it does not stop arming).
    status = [(r.t_block_us * 1e-6, r.msg.onboard_control_sensors_health) for r in rx
              if r.kind == "SYS_STATUS" and r.t_block_us is not None]
    assert len(status) >= 18

    def window_of(t: float) -> str | None:
        return next((s for s, (a, b) in WINDOWS.items() if a + 0.005 < t < b - 0.005), None)

    for t, health in status:
        sensor = window_of(t)
        if sensor is None and any(abs(t - edge) < 0.015 for w in WINDOWS.values() for edge in w):
            continue  # a block on a window's edge
        fails = sensor in ("imu", "attitude", "mocap")
        assert bool(health & PREARM) == (not fails), (t, sensor, hex(health))
        if sensor is not None:
            assert not health & HEALTH_BITS[sensor], (t, sensor, hex(health))
    for sensor in WINDOWS:  # each window was seen by at least two SYS_STATUS
        assert sum(window_of(t) == sensor for t, _ in status) >= 2, sensor


@pytest.mark.parametrize("missing, why", [("imu", "sensors unhealthy (imu)"), ("flow", None)])
def test_a_sensor_the_vehicle_lacks_is_not_reported_and_a_required_one_denies_arming(tmp_path, missing, why):
    """A sensor disabled in the conditions is one the vehicle does not have: SYS_STATUS leaves its bits out of
    present, enabled and health; without an IMU arming is refused for good, without flow it is not."""
    path = tmp_path / "conditions.yaml"
    path.write_text(yaml.safe_dump({"seed": 1, "sensors": {missing: {"enabled": False}}}))
    done: set = set()

    def control(t_s: float, _rx: list) -> tuple[list[float], float]:
        if ls.once(t_s, 0.3, done):
            ls.arm(client)
        return ls.idle(t_s)

    with running_plant(tmp_path, "--lockstep", "--lockstep-period-us", str(ls.PERIOD_US), "--conditions", str(path),
                       log=False) as plant:
        client = MavClient(plant.client_port)
        try:
            rx = ls.fly(client, 0.6, control)
        finally:
            client.close()
    status = [r.msg for r in rx if r.kind == "SYS_STATUS" and r.t_block_us is not None]
    assert status
    bits = HEALTH_BITS[missing]
    for m in status:
        assert not m.onboard_control_sensors_present & bits and not m.onboard_control_sensors_enabled & bits
        assert not m.onboard_control_sensors_health & bits
        others = HEALTH_BITS["mocap"] | HEALTH_BITS["attitude"]
        assert m.onboard_control_sensors_present & others == others  # the ones it has are still there
    (_, result), = ls.acks(rx, ARM)
    if why is None:
        assert result == mavlink.MAV_RESULT_ACCEPTED
        return
    assert result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("Arming denied" in text and why in text for _, text in _statustexts(
        [r for r in rx if r.kind == "STATUSTEXT" and r.t_block_us]))
    assert all(not m.onboard_control_sensors_health & PREARM for m in status if m is not status[0])
