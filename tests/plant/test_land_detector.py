"""Land detector: on the ground, in the air in a climb, landed after a touchdown (PX4's three stages)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from plant.autopilot.land_detector import LandDetector
from plant.autopilot.params import ParamTable

ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
LANDING = mavlink.MAV_LANDED_STATE_LANDING
DT = 0.01


class Rig:
    def __init__(self, **overrides: float) -> None:
        self.params = ParamTable()
        self.params.load_overrides(overrides)
        self.ld = LandDetector(self.params)
        self.t = 0.0
        self.history: list[tuple[float, int]] = []

    def run(self, duration_s: float, vel=(0.0, 0.0, 0.0), thrust: float = 0.0, armed: bool = True, hint=None,
            **kw) -> int:
        for _ in range(round(duration_s / DT)):
            self.t += DT
            state = self.ld.update(self.t, np.array(vel, float), thrust, armed, hint, **kw)
            self.history.append((self.t, state))
        return self.history[-1][1]

    def first_time(self, state: int, after: float = -1.0) -> float | None:
        return next((t for t, s in self.history if s == state and t > after), None)

    @property
    def hover(self) -> float:
        return float(self.params.get("MPC_THR_HOVER"))

    @property
    def idle(self) -> float:
        return float(self.params.get("MPC_THR_MIN"))


def test_disarmed_is_on_ground_unless_physically_airborne() -> None:
    rig = Rig()
    assert rig.run(1.0, armed=False) == ON_GROUND
    assert rig.run(0.1, armed=False, hint=True) == ON_GROUND
    assert rig.run(0.1, vel=(0, 0, 3.0), armed=False, hint=False) == IN_AIR  # falling after a forced disarm


def test_armed_at_idle_on_the_ground_stays_landed() -> None:
    rig = Rig()
    rig.run(0.5, armed=False)
    assert rig.run(5.0, thrust=rig.idle) == ON_GROUND
    assert all(s == ON_GROUND for _, s in rig.history)
    # Spooling up towards hover while still pressed on the ground (contact model) keeps it landed too.
    assert rig.run(1.0, thrust=0.8 * rig.hover, hint=True) == ON_GROUND


@pytest.mark.parametrize("hint", [None, False])
def test_climb_is_takeoff_then_in_air(hint) -> None:
    rig = Rig()
    rig.run(0.5, armed=False)
    rig.run(0.5, thrust=rig.idle)
    t0 = rig.t
    assert rig.run(DT, vel=(0.0, 0.0, -1.0), thrust=1.2 * rig.hover, hint=hint) == TAKEOFF
    rig.run(3.0, vel=(0.0, 0.0, -1.0), thrust=1.1 * rig.hover, hint=hint)
    t_air = rig.first_time(IN_AIR)
    trig = float(rig.params.get("LNDMC_TRIG_TIME"))
    assert t_air is not None and t_air == pytest.approx(t0 + DT + trig, abs=DT + 1e-9)
    assert rig.history[-1][1] == IN_AIR


@pytest.mark.parametrize("trig_s", [1.0, 2.0])
def test_landed_after_a_touchdown(trig_s: float) -> None:
    rig = Rig(LNDMC_TRIG_TIME=trig_s)
    rig.run(0.5, armed=False)
    rig.run(2.0, vel=(0.0, 0.0, -1.0), thrust=1.1 * rig.hover)
    rig.run(2.0, vel=(0.3, 0.0, 0.7), thrust=0.9 * rig.hover)  # descending at land speed
    assert rig.history[-1][1] == IN_AIR
    t_touch = rig.t
    rig.run(2.0 * trig_s + 1.0, thrust=rig.idle)  # on the ground, thrust at minimum
    t_landing = rig.first_time(LANDING, after=t_touch)
    t_landed = rig.first_time(ON_GROUND, after=t_touch)
    assert t_landing is not None and t_landed is not None and t_landing < t_landed
    # Three stages of trig_s / 3 each, every one starting on the update where the previous one held and
    # rounded up to whole updates; the first update on the ground starts the first stage.
    stage_s = math.ceil(trig_s / 3.0 / DT - 1e-6) * DT
    assert t_landed == pytest.approx(t_touch + DT + 3.0 * stage_s, abs=DT / 2)


def test_hovering_is_never_landed() -> None:
    rig = Rig()
    rig.run(0.5, armed=False)
    rig.run(2.0, vel=(0.0, 0.0, -1.0), thrust=1.1 * rig.hover)
    assert rig.run(10.0, vel=(0.05, 0.0, 0.02), thrust=rig.hover) == IN_AIR
    # Low thrust with no vertical speed for a moment in the air: the contact model rules out a landing.
    assert rig.run(3.0, thrust=rig.idle, hint=False) == IN_AIR


def test_sliding_on_the_ground_is_not_landed() -> None:
    rig = Rig()
    rig.run(0.5, armed=False)
    rig.run(2.0, vel=(0.0, 0.0, -1.0), thrust=1.1 * rig.hover)
    xy_max = float(rig.params.get("LNDMC_XY_VEL_MAX"))
    assert rig.run(3.0, vel=(xy_max + 0.5, 0.0, 0.0), thrust=rig.idle) != ON_GROUND
    assert rig.run(3.0, vel=(xy_max - 0.5, 0.0, 0.0), thrust=rig.idle) == ON_GROUND


def test_hit_ground_with_thrust_still_up() -> None:
    """PX4's 'descent commanded but not descending' is ground contact before the thrust has wound down (landed
    once it is at minimum); the plant's contact model confirms a landing at any thrust; without either, that
    thrust level reads as hovering."""
    trig = 1.0
    cases = (({}, IN_AIR), ({"vel_sp_down_mps": 0.7}, LANDING), ({"hint": True}, ON_GROUND))
    for kw, expect in cases:
        rig = Rig(LNDMC_TRIG_TIME=trig)
        rig.run(0.5, armed=False)
        rig.run(2.0, vel=(0.0, 0.0, -1.0), thrust=1.1 * rig.hover)
        assert rig.run(trig + 0.2, thrust=0.8 * rig.hover, **kw) == expect, kw
        if expect == LANDING:
            assert rig.run(trig + 0.2, thrust=rig.idle, **kw) == ON_GROUND


def test_bad_inputs() -> None:
    rig = Rig()
    rig.run(0.1)
    with pytest.raises(ValueError, match="vel_ned_mps"):
        rig.ld.update(rig.t + DT, np.array([0.0, np.nan, 0.0]), 0.1, True)
    with pytest.raises(ValueError, match="thrust_norm"):
        rig.ld.update(rig.t + DT, np.zeros(3), float("nan"), True)
    with pytest.raises(ValueError, match="backwards"):
        rig.ld.update(rig.t - 1.0, np.zeros(3), 0.1, True)


def test_touchdown_is_confirmed_only_at_minimum_thrust() -> None:
    """Low thrust gives ground contact; 'maybe landed' needs the thrust at its minimum (PX4's stages)."""
    rig = Rig()
    rig.run(0.5, armed=False)
    rig.run(2.0, vel=(0.0, 0.0, -1.0), thrust=1.1 * rig.hover)
    span = rig.hover - rig.idle
    low_frac = float(rig.params.get("LNDMC_LOW_T_THR"))
    between = rig.idle + 0.5 * (0.1 + low_frac) * span  # below the low-thrust level, above the minimum
    assert rig.run(3.0, thrust=between) == LANDING
    assert rig.run(2.0, thrust=rig.idle) == ON_GROUND
