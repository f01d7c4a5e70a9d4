"""What a contouring controller (MPCC, seed 000) adds to the Controller protocol, and its configuration.

A contouring controller flies a path, not a trajectory in time: the flight hands it the (placed) path and the
distance to its end once (``follow``) before the track starts, then calls ``solve`` every tick as for any
controller. Of the reference window it reads only the times (its warm start's shift) and the yaw. After every
solve ``state`` says where it is along the path (``ContouringState``): the flight logs it
(``/companion/contouring``), logs the progress point as the reference, and ends the track once ``done``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

from companion.control.types import Controller, MpcConfig, ResolvedLimits
from companion.mission.paths import ArcLengthPath
from companion.model.vehicle_model import GRAVITY_MPS2, VehicleModel
from flightcore.strict import STRICT_CONFIG


@dataclass(frozen=True)
class ContouringState:
    """Where a contouring controller is along its path after a solve (lengths in m, along the path)."""

    progress_m: float  # s of the measured state: distance from the path's s = 0, unwrapped over laps
    progress_rate_mps: float  # v_s, the planned progress speed of the first step
    contour_m: float  # |e_c| of the measured position against p(s)
    lag_m: float  # e_l, signed (+: the vehicle ahead of p(s))
    point_enu_m: np.ndarray  # p(s), the progress point (3,)
    tangent_enu: np.ndarray  # t(s), the path's unit tangent there (3,)
    end_m: float  # where the path ends (laps x the length of a closed path)
    length_m: float  # one lap
    done: bool  # reached the end and slowed down: the track is over

    @property
    def lap(self) -> int:
        """Laps completed (0 during the first; every lap once the path is flown)."""
        if self.length_m <= 0.0:
            return 0
        if self.done:
            return round(self.end_m / self.length_m)
        return int(self.progress_m // self.length_m)


class ContouringController(Controller, Protocol):
    """A Controller that follows a path (``registry.ControllerKind.contouring``)."""

    def follow(self, path: ArcLengthPath, end_m: float) -> None:
        """Fly ``path`` (local ENU, placed) up to ``end_m`` along it; progress restarts at the nearest point."""
        ...

    @property
    def state(self) -> ContouringState | None:
        """After a solve: progress, errors and whether the end is reached; None before the first."""
        ...


@pydantic_dataclass(frozen=True, config=STRICT_CONFIG)
class MpccConfig(MpcConfig):
    """An MpcConfig with the contouring cost (``companion.mission.schema.MpccSettings`` fills it from a mission).

    The MPC weights of the base (``weights``) are not used but for the fallback's LQR hover; ``r_att`` and
    ``r_thrust`` here weigh the inputs' size (about the hover trim), the rate weights their change per step.
    """

    q_contour: float = Field(default=2000.0, ge=0.0)
    q_lag: float = Field(default=1000.0, ge=0.0)
    q_contour_terminal: float = Field(default=1000.0, ge=0.0)
    progress_reward: float = Field(default=5.0, ge=0.0)
    r_input_att: float = Field(default=1.0, ge=0.0)
    r_input_thrust: float = Field(default=0.02, ge=0.0)
    r_rate_att: tuple[float, float] = (200.0, 200.0)
    r_rate_thrust: float = Field(default=0.05, ge=0.0)
    r_rate_progress: float = Field(default=1.0, gt=0.0)
    q_vel: float = Field(default=0.1, ge=0.0)
    # (v_s - t . v)^2: the progress speed held to the vehicle's speed along the path, so that the progress point
    # does not run ahead of the vehicle where the linearised errors stop describing it
    q_progress_match: float = Field(default=20.0, ge=0.0)
    max_progress_mps: float = Field(default=3.0, gt=0.0)
    done_speed_mps: float = Field(default=0.15, gt=0.0)
    # The progress reward keeps the plan on its limits all the time (where a tracking MPC only visits them), so it
    # plans inside the vehicle's: with the vehicle's own tilt and thrust, the plant's attitude and motor lags left
    # the QP infeasible at the limits within seconds and the fallback flew. ``max_tilt_rad`` (if set) wins.
    tilt_margin: float = Field(default=0.9, gt=0.0, le=1.0)  # of the vehicle's tilt limit
    thrust_margin: float = Field(default=0.85, gt=0.0, le=1.0)  # of the thrust above the weight

    def planning_limits(self, model: VehicleModel) -> ResolvedLimits:
        """The limits the plan keeps to (and the recipe judges it by): ``limits``, inside the vehicle's by the
        margins; a ``max_tilt_rad`` given wins over the tilt margin."""
        lim = self.limits(model)
        tilt = lim.max_tilt_rad if self.max_tilt_rad is not None else self.tilt_margin * lim.max_tilt_rad
        weight_n = model.mass_kg * GRAVITY_MPS2
        thrust = min(lim.max_thrust_n, weight_n + self.thrust_margin * (lim.max_thrust_n - weight_n))
        return ResolvedLimits(tilt, lim.min_thrust_n, thrust, lim.max_speed_mps)
