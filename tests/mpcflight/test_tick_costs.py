"""The per-tick cost meter: exclusive attribution of nested parts, tick marks, and the loop left as it was."""

from __future__ import annotations

import asyncio
import importlib
import inspect

import pytest

from companion.estimation.ekf import DisturbanceEKF
from companion.flight.companion import Companion
from mpcflight.bench import tick_costs
from mpcflight.bench.tick_costs import PARTS, TickCosts, _instrumented, _Meter, tick_cost_table


def test_nested_parts_are_counted_once_in_the_innermost():
    meter = _Meter(3)
    inner = meter.wrap(lambda: sum(range(20_000)), 2)
    outer = meter.wrap(lambda: inner() + sum(range(20_000)), 1)
    assert outer() == 2 * sum(range(20_000))
    assert meter.calls == [0, 1, 1]
    assert meter.current == 0 and not meter.stack  # back outside every part
    assert meter.acc[1] > 0 and meter.acc[2] > 0


def test_a_part_raising_still_closes_its_interval():
    meter = _Meter(2)

    def boom() -> None:
        raise ValueError("x")

    timed = meter.wrap(boom, 1)
    with pytest.raises(ValueError):
        timed()
    assert meter.current == 0 and not meter.stack and meter.calls[1] == 1


def test_tick_marks_snapshot_the_accumulators():
    meter = _Meter(2)

    async def tick(x: int) -> int:
        return x + 1

    marked = meter.wrap_tick(tick)
    assert asyncio.run(marked(1)) == 2
    asyncio.run(marked(2))
    assert len(meter.marks) == 2 and len(meter.cpu_marks) == 2
    assert meter.marks[0][0] <= meter.marks[1][0]


def test_instrumenting_puts_every_method_back():
    before = (DisturbanceEKF.__dict__["predicted"], Companion.__dict__["_tick"])
    with _instrumented(_Meter(len(PARTS))):
        assert DisturbanceEKF.__dict__["predicted"] is not before[0]
        assert Companion.__dict__["_tick"] is not before[1]
    assert (DisturbanceEKF.__dict__["predicted"], Companion.__dict__["_tick"]) == before


def test_every_target_exists():
    """A refactor that moves a hot function should move its target too, not silently read 0."""
    for _part, module, cls, name in tick_costs._TARGETS:
        assert inspect.isfunction(getattr(importlib.import_module(module), cls).__dict__.get(name)), (cls, name)


def test_the_table_prints_every_part_and_the_fixed_costs():
    parts = [tick_costs.PartCost(p, 10.0, 9.0, 0.1, 1.0) for p in PARTS]
    row = TickCosts("lmpc", "lmpc", 40.0, 70, 100, 100.0, 90.0, 0.4, 0.2, 0.4, 0.2, 2.0, 15.7, parts)
    text = tick_cost_table([row])
    for p in PARTS:
        assert p in text
    assert "before the first" in text and "after the last" in text
