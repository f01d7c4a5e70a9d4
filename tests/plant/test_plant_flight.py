"""Real clients fly the plant in real time: MAVSDK (native, asyncio) and a plain pymavlink script."""

from __future__ import annotations

import asyncio
import contextlib
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4
from mpcflight.logread import read_messages
from tests.plant_harness import MavClient, level_q, running_plant

pytestmark = pytest.mark.slow
# MAVSDK's Health: health_all_ok() is the calibration and position flags; is_armable the PREARM_CHECK bit.
HEALTH_FLAGS = ("is_gyrometer_calibration_ok", "is_accelerometer_calibration_ok", "is_magnetometer_calibration_ok",
                "is_local_position_ok", "is_global_position_ok", "is_home_position_ok", "is_armable")


def _altitude_thrust(hover: float, z_ned_m: float, vz_ned_mps: float, target_alt_m: float) -> float:
    """The client's own altitude hold on thrust (PD on LOCAL_POSITION_NED)."""
    err = target_alt_m - (-z_ned_m)
    return float(np.clip(hover + 0.12 * err - 0.15 * (-vz_ned_mps), 0.1, 0.9))


def test_pymavlink_script_flies_offboard_attitude(tmp_path):
    with running_plant(tmp_path) as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            hover = client.param("MPC_THR_HOVER")
            assert hover is not None and 0.3 < hover < 0.8
            # Offboard is refused before the setpoint stream runs, as on PX4.
            assert client.set_mode(px4.OFFBOARD_MODE) != mavlink.MAV_RESULT_ACCEPTED
            client.setpoint = {"q": level_q(), "thrust": 0.0}
            client.start_stream(50.0)
            time.sleep(1.0)
            assert client.arm() == mavlink.MAV_RESULT_ACCEPTED
            assert client.set_mode(px4.OFFBOARD_MODE) == mavlink.MAV_RESULT_ACCEPTED
            t_end = time.monotonic() + 8.0
            alts = []
            while time.monotonic() < t_end:
                lp = client.local_position()
                assert lp is not None
                client.setpoint = {"q": level_q(), "thrust": _altitude_thrust(hover, lp.z, lp.vz, 2.0)}
                alts.append(-lp.z)
            assert 1.7 < np.mean(alts[-20:]) < 2.3, "climbed to about 2 m on thrust and held"
            # Stop offboard: switch to Hold, the autopilot holds position.
            assert client.set_mode(px4.HOLD_MODE) == mavlink.MAV_RESULT_ACCEPTED
            client.stop_stream()
            time.sleep(2.0)
            lp = client.local_position()
            assert 1.5 < -lp.z < 2.5
            assert client.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_ACCEPTED
            deadline = time.monotonic() + 20.0
            armed = True
            while time.monotonic() < deadline and armed:
                state = client.heartbeat_mode()
                armed = state is not None and state[0]
            assert not armed, "auto-disarmed after landing"
        finally:
            client.close()
    truth = [m.data for m in read_messages(plant.log_path, {"/plant/truth"})]
    assert truth, "plant logged ground truth"
    z = np.array([t["pos_ned_m"][2] for t in truth])
    assert z.max() <= 1e-6, "never below the ground"
    assert -z.min() > 1.7


async def _mavsdk_flight(port: int) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    result: dict = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        drone = await mavsdk.first_autopilot(timeout_s=20.0)
        assert drone is not None, "MAVSDK found the autopilot"
        telemetry, action, offboard = TelemetryAsync(drone), ActionAsync(drone), OffboardAsync(drone)

        async def all_flags_ok() -> dict[str, bool]:
            """The health flags once every one is OK (or as they stood when the wait ran out)."""
            flags: dict[str, bool] = {}
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(20.0):
                    async for health in telemetry.subscribe_health():
                        flags = {name: bool(getattr(health, name)) for name in HEALTH_FLAGS}
                        if all(flags.values()):
                            break
            return flags

        result["health"] = await all_flags_ok()
        result["health_all_ok"] = await telemetry.health_all_ok()  # MAVSDK's own verdict
        await action.arm()
        await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
        await offboard.start()
        result["offboard_active"] = await offboard.is_active()
        hover = await ParamAsync(drone).get_param_float("MPC_THR_HOVER")
        result["hover"] = hover
        alts = []
        t_end = asyncio.get_running_loop().time() + 8.0
        async for pv in telemetry.subscribe_position_velocity_ned():
            thrust = _altitude_thrust(hover, pv.position.down_m, pv.velocity.down_m_s, 2.0)
            await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, thrust))
            alts.append(-pv.position.down_m)
            if asyncio.get_running_loop().time() > t_end:
                break
        result["alt_hold"] = float(np.mean(alts[-30:]))
        await offboard.stop()
        await asyncio.sleep(2.0)
        pv = await telemetry.position_velocity_ned()
        result["alt_after_stop"] = -pv.position.down_m
        await action.land()

        async def landed() -> None:
            async for state in telemetry.subscribe_landed_state():
                if state == LandedState.ON_GROUND:
                    return

        await asyncio.wait_for(landed(), 25.0)

        async def disarmed() -> None:
            async for armed in telemetry.subscribe_armed():
                if not armed:
                    return

        await asyncio.wait_for(disarmed(), 10.0)
        result["disarmed"] = True
    return result


def test_mavsdk_flies_offboard_attitude(tmp_path):
    with running_plant(tmp_path) as plant:
        result = asyncio.run(_mavsdk_flight(plant.client_port))
    assert result["health"] == dict.fromkeys(HEALTH_FLAGS, True), result["health"]
    assert result["health_all_ok"] is True, "MAVSDK's telemetry.health_all_ok()"
    assert result["offboard_active"]
    assert 1.6 < result["alt_hold"] < 2.4
    assert 1.4 < result["alt_after_stop"] < 2.6, "offboard stop -> Hold keeps altitude"
    assert result["disarmed"]
