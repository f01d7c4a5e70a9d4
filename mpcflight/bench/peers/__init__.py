"""The MPCs a user would pick instead of ours, on the same OCP: do-mpc (IPOPT) and CasADi Opti + IPOPT.

Optional: do-mpc comes with the ``peers`` extra (``pip install 'mpcflight[peers]'``); CasADi (and IPOPT inside
it) is a dependency of the project anyway.
"""

from __future__ import annotations

from collections.abc import Callable

from companion.control.types import Controller, MpcConfig
from companion.model.vehicle_model import VehicleModel

__all__ = ["PEERS", "available_peers"]


def _dompc(model: VehicleModel, cfg: MpcConfig) -> Controller:
    from mpcflight.bench.peers.dompc import DoMpc

    return DoMpc(model, cfg)


def _opti(model: VehicleModel, cfg: MpcConfig) -> Controller:
    from mpcflight.bench.peers.opti import OptiMpc

    return OptiMpc(model, cfg)


PEERS: dict[str, Callable[[VehicleModel, MpcConfig], Controller]] = {"do-mpc": _dompc, "casadi-opti": _opti}


def available_peers() -> dict[str, str | None]:
    """Peer name -> None if it can run here, else the reason it cannot."""
    from mpcflight.bench.peers.dompc import available

    return {"do-mpc": available(), "casadi-opti": None}
