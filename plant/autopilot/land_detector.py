"""Multicopter land detector in PX4's three stages: ground contact -> maybe landed -> landed.

Each stage must hold for LNDMC_TRIG_TIME / 3 before the next may start (so a touchdown is confirmed after
LNDMC_TRIG_TIME) and drops at once when its condition fails, as PX4's hysteresis does.

* Ground contact: no vertical (|v_d| <= LNDMC_Z_VEL_MAX) or horizontal (|v_xy| <= LNDMC_XY_VEL_MAX) movement,
  and either low thrust (below MPC_THR_MIN + LNDMC_LOW_T_THR * (MPC_THR_HOVER - MPC_THR_MIN)) or a hit on the
  ground: PX4's "descent commanded but not descending" (``vel_sp_down_mps``) or the plant's contact model
  (``ground_contact_hint``). A hint of False (physically airborne) rules contact out.
* Maybe landed: ground contact and thrust at its minimum (10 % of the way from MPC_THR_MIN to hover), or the
  contact model says it is down.
* Landed: maybe landed for one more stage.

The result is a MAV_LANDED_STATE for the commander and EXTENDED_SYS_STATE: ON_GROUND when landed (always
when disarmed, unless the contact model says airborne); leaving the ground needs the vehicle off the ground
(hint False), climbing, or thrust near hover, and is reported as TAKEOFF for LNDMC_TRIG_TIME, then IN_AIR;
LANDING while a touchdown is being confirmed (ground contact or maybe landed in flight).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
LANDING = mavlink.MAV_LANDED_STATE_LANDING

MINIMAL_THRUST_FRAC = 0.1  # PX4: "minimal thrust" is 10 % of the way from MPC_THR_MIN to hover
HOVERISH_FRAC = 0.9  # thrust this close to hover counts as trying to fly
HIT_GROUND_DESCENT_FRAC = 0.5  # descent setpoint beyond this fraction of MPC_LAND_SPEED = "in descend"
_PARAM_NAMES = ("LNDMC_TRIG_TIME", "MPC_THR_MIN", "MPC_THR_HOVER", "LNDMC_LOW_T_THR", "LNDMC_Z_VEL_MAX",
                "LNDMC_XY_VEL_MAX", "MPC_LAND_SPEED")
_F64 = np.dtype(np.float64)


class _Params(Protocol):
    def get(self, name: str) -> float | int: ...


class _Hysteresis:
    """True only after the input has been true for ``hold_s``; false at once."""

    def __init__(self) -> None:
        self.state = False
        self._since_s: float | None = None

    def update(self, t_s: float, raw: bool, hold_s: float) -> bool:
        if not raw:
            self._since_s = None
            self.state = False
        else:
            if self._since_s is None:
                self._since_s = t_s
            self.state = t_s - self._since_s >= hold_s - 1e-9
        return self.state

    def force(self, t_s: float, state: bool) -> None:
        self.state = state
        self._since_s = t_s if state else None


class LandDetector:
    # Flying with the contact model saying airborne, skip the evaluation whose result is known (IN_AIR, every
    # stage down); tests turn it off to check it against the full evaluation.
    airborne_shortcut = True

    def __init__(self, params: _Params | Mapping[str, float]) -> None:
        self.params = params
        # A ParamTable tells us when a value changes, so its values are read once per change, not per tick;
        # anything else (a plain mapping) is read on every call.
        self._cache: dict[str, float] | None = None
        self._cacheable = callable(getattr(params, "on_change", None))
        if self._cacheable:
            params.on_change(self._params_changed)  # type: ignore[union-attr]
        self.landed_state = ON_GROUND
        self.ground_contact = _Hysteresis()
        self.maybe_landed = _Hysteresis()
        self.landed = _Hysteresis()
        self._t_last_s: float | None = None
        self._t_takeoff_s: float | None = None
        self._started = False

    def _p(self, name: str) -> float:
        return float(self.params.get(name))  # type: ignore[arg-type]

    def _params_changed(self, *_: object) -> None:
        self._cache = None

    def _values(self) -> dict[str, float]:
        """The parameters this detector reads (cached while a ParamTable reports no change)."""
        cache = self._cache
        if cache is None:
            cache = {name: self._p(name) for name in _PARAM_NAMES}
            if self._cacheable:
                self._cache = cache
        return cache

    def update(
        self,
        t_s: float,
        vel_ned_mps: np.ndarray,
        thrust_norm: float,
        armed: bool,
        ground_contact_hint: bool | None = None,
        *,
        vel_sp_down_mps: float | None = None,
    ) -> int:
        """One step; ``thrust_norm`` is the collective thrust setpoint in [0, 1] (0 when disarmed)."""
        t_s = self._check_time(t_s)
        if type(vel_ned_mps) is list and len(vel_ned_mps) == 3:
            vel = vel_ned_mps  # the flight stack's floats (checked for finiteness below all the same)
        elif type(vel_ned_mps) is np.ndarray and vel_ned_mps.dtype is _F64 and vel_ned_mps.shape == (3,):
            vel = vel_ned_mps.tolist()  # the 100 Hz case: floats are much cheaper to compute on
        else:
            arr = np.asarray(vel_ned_mps, dtype=float).reshape(-1)
            vel = arr.tolist() if arr.shape == (3,) else []
        isf = math.isfinite
        if len(vel) != 3 or not (isf(vel[0]) and isf(vel[1]) and isf(vel[2])):
            raise ValueError(f"vel_ned_mps: need 3 finite values, got {np.ravel(vel_ned_mps).tolist()}")
        thrust = float(thrust_norm)
        if not math.isfinite(thrust):
            raise ValueError(f"thrust_norm: must be finite, got {thrust_norm!r}")
        if not self._started:
            self._started = True
            for stage in (self.ground_contact, self.maybe_landed, self.landed):
                stage.force(t_s, True)

        if not armed:
            airborne = ground_contact_hint is False
            for stage in (self.ground_contact, self.maybe_landed, self.landed):
                stage.force(t_s, not airborne)
            self._t_takeoff_s = None
            self.landed_state = IN_AIR if airborne else ON_GROUND
            return self.landed_state

        previous = self.landed_state
        if ground_contact_hint is False and previous in (IN_AIR, LANDING) and self.airborne_shortcut:
            # Airborne by the contact model while flying (every tick of a flight): no ground contact, so every
            # stage drops and the state is IN_AIR, what the full evaluation below gives, without it.
            for stage in (self.ground_contact, self.maybe_landed, self.landed):
                stage.update(t_s, False, 0.0)  # a false input drops a stage at once
            self.landed_state = IN_AIR
            return IN_AIR

        p = self._values()
        trig_s = p["LNDMC_TRIG_TIME"]
        stage_s = trig_s / 3.0
        thr_min, hover = p["MPC_THR_MIN"], p["MPC_THR_HOVER"]
        low_thrust = thrust <= thr_min + p["LNDMC_LOW_T_THR"] * (hover - thr_min)
        minimal_thrust = thrust <= thr_min + MINIMAL_THRUST_FRAC * (hover - thr_min)
        vertical_movement = abs(vel[2]) > p["LNDMC_Z_VEL_MAX"]
        horizontal_movement = math.hypot(vel[0], vel[1]) > p["LNDMC_XY_VEL_MAX"]
        in_descend = (
            vel_sp_down_mps is not None
            and math.isfinite(vel_sp_down_mps)
            and vel_sp_down_mps > HIT_GROUND_DESCENT_FRAC * p["MPC_LAND_SPEED"]
        )
        hit_ground = (in_descend or ground_contact_hint is True) and not vertical_movement
        contact = (
            ground_contact_hint is not False
            and not vertical_movement
            and not horizontal_movement
            and (low_thrust or hit_ground)
        )
        self.ground_contact.update(t_s, contact, stage_s)
        maybe = self.ground_contact.state and (minimal_thrust or ground_contact_hint is True)
        self.maybe_landed.update(t_s, maybe, stage_s)
        self.landed.update(t_s, self.maybe_landed.state, stage_s)

        if self.landed.state:
            state = ON_GROUND
        elif previous == ON_GROUND:
            climbing = vel[2] < -0.5 * p["LNDMC_Z_VEL_MAX"]
            leaving = ground_contact_hint is False or climbing or thrust >= HOVERISH_FRAC * hover
            state = TAKEOFF if leaving else ON_GROUND
        elif previous == TAKEOFF:
            off_ground_s = t_s - (self._t_takeoff_s if self._t_takeoff_s is not None else t_s)
            state = IN_AIR if off_ground_s >= trig_s - 1e-9 else TAKEOFF
        else:
            state = LANDING if (self.ground_contact.state or self.maybe_landed.state) else IN_AIR
        if state == TAKEOFF and previous != TAKEOFF:
            self._t_takeoff_s = t_s
        if state == ON_GROUND and previous != ON_GROUND:
            # A confirmed touchdown: all stages are down, so the next takeoff starts clean.
            self._t_takeoff_s = None
        self.landed_state = state
        return state

    def _check_time(self, t_s: float) -> float:
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        if self._t_last_s is not None and t < self._t_last_s - 1e-9:
            raise ValueError(f"t_s went backwards: {t} s after {self._t_last_s} s")
        self._t_last_s = t if self._t_last_s is None else max(t, self._t_last_s)
        return t
