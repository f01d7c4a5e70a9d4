"""The plant's ArduCopter personality (``python -m plant --autopilot ardupilot``): ArduCopter SITL 4.7.0-dev,
``--model quad``, default copter parameters, MAVLink 2 on TCP 5760. See docs/ardupilot.md.

``ArduCopterSetup`` is the one object ``plant.sim`` asks for what differs from the PX4 personality: the thrust
map (the true airframe's thrust scaled so that it hovers at ``HOVER_THRUST_NORM``, as SITL's quad does), the
parameter tables, the flight stack, the endpoint's wire conventions, and the start on the first TCP connection.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from plant.autopilot.ardupilot.params import ArduParamStore, copter_param_table
from plant.autopilot.ardupilot.stack import CopterFlightStack
from plant.autopilot.params import ParamTable
from plant.dynamics.airframe import Airframe
from plant.link.ardupilot import ArduPilotLink

log = logging.getLogger(__name__)

HOVER_THRUST_NORM = 0.39  # ArduCopter SITL quad: MOT_THST_HOVER learnt 0.39 (measured hover 0.369)
DEFAULT_TCP_PORT = 5760
# Position-sourced messages ArduPilot does not send before its EKF origin is set.
NO_ORIGIN_MSG_IDS = frozenset({mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                               mavlink.MAVLINK_MSG_ID_HOME_POSITION})
NOT_READY_BITS = mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
NO_ORIGIN_BITS = (mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
                  | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)


def ardupilot_airframe(airframe: Airframe, hover_thrust_norm: float = HOVER_THRUST_NORM) -> Airframe:
    """``airframe`` with its rotors' thrust scaled so that it hovers at ``hover_thrust_norm`` of full thrust:
    the companion's packaged model (0.605) then disagrees with the vehicle as it does on ArduCopter SITL."""
    scale = airframe.hover_thrust_norm / hover_thrust_norm
    return airframe.model_copy(update={"thrust_coeff_n_per_radps2": airframe.thrust_coeff_n_per_radps2 * scale})


class ArduCopterSetup:
    """What ``PlantSim`` builds differently for ArduCopter; ``origin_delay_s`` overrides SIM_ORIGIN_S (and caps
    SIM_EKF_READY_S) from the command line."""

    def __init__(self, cfg_params: dict[str, float], tcp_port: int = DEFAULT_TCP_PORT,
                 origin_delay_s: float | None = None) -> None:
        self.copter_params = copter_param_table()
        self.cfg_params = dict(cfg_params)
        self.tcp_port = tcp_port
        self.origin_delay_s = origin_delay_s
        self.stack: CopterFlightStack | None = None

    def airframe(self, airframe: Airframe) -> Airframe:
        return ardupilot_airframe(airframe)

    def takes_param(self, name: str) -> bool:
        """An override the ArduCopter table takes (the rest go to the internal, PX4-named one)."""
        return name in self.copter_params

    def flight_stack(self, airframe: Airframe, params: ParamTable, home_alt_amsl_m: float) -> CopterFlightStack:
        cp = self.copter_params
        cp.set("MOT_THST_HOVER", round(airframe.hover_thrust_norm, 4))
        cp.load_overrides({k: v for k, v in self.cfg_params.items() if k in cp}, "conditions params")
        if self.origin_delay_s is not None:
            cp.set("SIM_ORIGIN_S", self.origin_delay_s)
            cp.set("SIM_EKF_READY_S", min(float(cp.get("SIM_EKF_READY_S")), self.origin_delay_s))
        params.set("MPC_Z_VEL_MAX_DN", 4.0)  # the modes pass their own descent speeds (LOITER: 2.5 m/s)
        self._sync(params)
        cp.on_change(lambda *_: self._sync(params))
        self.stack = CopterFlightStack(airframe, params, cp, home_alt_amsl_m)
        return self.stack

    def _sync(self, params: ParamTable) -> None:
        """The ArduCopter values the PX4-named controllers and land detector read."""
        params.set("MPC_THR_HOVER", min(max(float(self.copter_params.get("MOT_THST_HOVER")), 0.1), 0.8))
        params.set("MPC_LAND_SPEED", min(max(float(self.copter_params.get("LAND_SPEED")) / 100.0, 0.1), 3.0))

    def param_store(self, params: ParamTable) -> ArduParamStore:
        return ArduParamStore(self.copter_params, params)

    def endpoint_options(self) -> dict[str, Any]:
        return {"personality": ArduPilotLink(), "tcp_port": self.tcp_port}

    def attach(self, sim: Any) -> None:
        """Wire the stack's readiness and ArduPilot's GCS heartbeat watch into the endpoint."""
        endpoint, stack = sim.endpoint, self.stack
        assert stack is not None

        def readiness(ekf_ready: bool, origin_set: bool) -> None:
            endpoint.withheld_msg_ids = frozenset() if origin_set else NO_ORIGIN_MSG_IDS
            endpoint.not_ready_bits = (0 if ekf_ready else NOT_READY_BITS) | (0 if origin_set else NO_ORIGIN_BITS)

        stack.on_readiness = readiness
        stack._refresh_readiness(sim.t_us * 1e-6)
        endpoint.heartbeat_listener = lambda source: stack.commander.heartbeat_from(source[0], sim.t_us * 1e-6)

    async def wait_for_client(self, sim: Any) -> None:
        """ArduPilot SITL starts its simulation at the first TCP connection ("Waiting for connection ....")."""
        link = sim.endpoint.links[0]
        log.info("Waiting for connection on TCP %s:%d ....", *link.local_address)
        stop = asyncio.ensure_future(sim._stop.wait())
        client = asyncio.ensure_future(link.first_client.wait())
        await asyncio.wait({stop, client}, return_when=asyncio.FIRST_COMPLETED)
        for task in (stop, client):
            task.cancel()
