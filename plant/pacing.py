"""The plant clock's pace against the wall in real time: a set rate that varies (seeded), plus per-step jitter.

PX4 lockstep SITL does not keep wall time: it runs at 0.85-0.993 of it, depending on load (issue 13). In real
time ``PlantSim._pace`` sleeps until the wall time at which the plant clock should read its current time; this
class says when that is for a ``clock:`` section (``plant.config.ClockConfig``). Plant time is cut into periods
of ``period_s``; period i runs at rate r_i (plant seconds per wall second) drawn once, so the wall time of a plant
time is the sum over the periods before it of period / r_i plus the part of its own. Everything the autopilot
stamps (TIMESYNC, message times, the physics) stays on the plant clock: only the wall time it takes changes.
"""

from __future__ import annotations

import math

import numpy as np

from plant.config import ClockConfig

CLOCK_SEED_INDEX = 200  # beside the sensors' (seed, index) streams
_DRAW_BLOCK = 1024


class ClockPacer:
    """Wall seconds for plant microseconds under a ``ClockConfig`` (rates drawn lazily, in order)."""

    def __init__(self, cfg: ClockConfig, seed: int, speed_factor: float = 1.0) -> None:
        if not (math.isfinite(speed_factor) and speed_factor > 0.0):
            raise ValueError(f"clock: speed factor must be finite and > 0, got {speed_factor!r}")
        self.cfg = cfg
        self.speed_factor = float(speed_factor)
        rate_seq, step_seq = np.random.SeedSequence([int(seed), CLOCK_SEED_INDEX]).spawn(2)
        self._rate_rng = np.random.default_rng(rate_seq)
        self._step_rng = np.random.default_rng(step_seq)
        self.period_us = max(1, round(cfg.period_s * 1e6))
        self._rates: list[float] = []  # plant s per wall s, per period (times the speed factor)
        self._wall_at: list[float] = [0.0]  # wall s at the start of each period, from plant time 0
        self._step_std_s = cfg.step_jitter_ms * 1e-3
        self._steps: list[float] = []
        self._i_step = 0

    @staticmethod
    def for_run(cfg: ClockConfig, seed: int, speed_factor: float) -> ClockPacer | None:
        """The pacer a real-time run needs; None for the wall clock itself (the default) or free-running."""
        if cfg.is_wall or math.isinf(speed_factor):
            return None
        return ClockPacer(cfg, seed, speed_factor)

    def rate(self, period: int) -> float:
        """Period ``period``'s rate: plant seconds per wall second (``--speed`` included)."""
        rates = self._rates
        while len(rates) <= period:
            n = float(self._rate_rng.standard_normal())
            n = max(-3.0, min(3.0, n))
            rates.append(self.cfg.rate * (1.0 + self.cfg.jitter * n) * self.speed_factor)
            self._wall_at.append(self._wall_at[-1] + self.period_us * 1e-6 / rates[-1])
        return rates[period]

    def rate_at(self, t_us: int) -> float:
        """The rate at plant time ``t_us``."""
        return self.rate(max(0, t_us) // self.period_us)

    def wall_s(self, t_us: int) -> float:
        """Wall seconds the plant clock takes from 0 to ``t_us`` (without the per-step jitter)."""
        period = max(0, t_us) // self.period_us
        rate = self.rate(period)
        return self._wall_at[period] + (t_us - period * self.period_us) * 1e-6 / rate

    def step_jitter_s(self) -> float:
        """The next pacing step's offset of its wall target (0 without ``step_jitter_ms``)."""
        if self._step_std_s <= 0.0:
            return 0.0
        if self._i_step >= len(self._steps):
            self._steps, self._i_step = self._step_rng.standard_normal(_DRAW_BLOCK).tolist(), 0
        n = self._steps[self._i_step]
        self._i_step += 1
        return self._step_std_s * max(-3.0, min(3.0, n))

    def wall_between_s(self, t0_us: int, t1_us: int) -> float:
        """Wall seconds from plant time ``t0_us`` to ``t1_us``, with this step's jitter (``_pace``'s target)."""
        return self.wall_s(t1_us) - self.wall_s(t0_us) + self.step_jitter_s()
