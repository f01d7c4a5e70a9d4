"""The MPCs a user would pick instead of ours, on the same OCP: do-mpc (IPOPT), CasADi Opti + IPOPT, acados.

Optional: do-mpc comes with the ``peers`` extra (``pip install 'mpcflight[peers]'``); CasADi (and IPOPT inside
it) is a dependency of the project anyway; acados (SQP_RTI + HPIPM, generated C) is installed beside the
environment, not into it (``mpcflight/bench/peers/acados.py`` says why and how).
"""

from __future__ import annotations

from collections.abc import Callable

from companion.control.types import Controller, MpcConfig
from companion.model.vehicle_model import VehicleModel
from mpcflight.bench.peers.acados import AcadosMpc
from mpcflight.bench.peers.acados import available as acados_available
from mpcflight.bench.peers.dompc import DoMpc, available
from mpcflight.bench.peers.opti import OptiMpc

__all__ = ["PEERS", "available_peers"]


PEERS: dict[str, Callable[[VehicleModel, MpcConfig], Controller]] = {
    "do-mpc": DoMpc, "casadi-opti": OptiMpc, "acados": AcadosMpc}


def available_peers() -> dict[str, str | None]:
    """Peer name -> None if it can run here, else the reason it cannot."""
    return {"do-mpc": available(), "casadi-opti": None, "acados": acados_available()}
