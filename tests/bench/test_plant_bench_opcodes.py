"""`python bench/bench_plant.py --opcodes`: the plant loop's Python work as a bytecode count, the figure a loaded
machine does not change (two runs give the same count), with the functions that spend it."""

from __future__ import annotations

import re

import pytest

from bench import bench_plant as bench


@pytest.mark.slow  # ~5 s CPU: a traced loop is ~50x slower than the loop
def test_bytecode_count_is_the_same_on_every_run_and_names_the_loop_functions(capsys) -> None:
    assert bench.main(["--seconds", "0.3", "--opcodes"]) == 0
    out = capsys.readouterr().out
    printed = re.search(r"Python work \(0 s traced\): (\d+) bytecodes and (\d+) Python calls per block", out)
    assert printed is not None, out
    per_block, calls, where = bench.count_opcodes(0.3, top=8)
    assert (round(per_block), round(calls)) == (int(printed.group(1)), int(printed.group(2)))  # no clock in it
    assert per_block > 1000.0 and calls > 20.0  # the autopilot, physics, sensors and streams all ran
    assert len(where) == 8 and sum(n for _, n in where) < per_block
    assert all(name.split("(")[1].startswith(("plant/", "flightcore/")) for name, _ in where), where
