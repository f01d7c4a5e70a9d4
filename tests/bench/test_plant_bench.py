"""`python bench/bench_plant.py` runs, and its per-component table times the code the loop really runs (a component
that stopped being called would read 0 calls per block)."""

from __future__ import annotations

import re

from bench import bench_plant as bench


def test_bench_prints_the_real_time_factor_and_a_live_component_table(capsys) -> None:
    assert bench.main(["--seconds", "1.5"]) == 0
    out = capsys.readouterr().out
    rtf = re.search(r"real-time factor (\d+)x wall, (\d+)x CPU .* altitude at end ([\d.]+) m", out)
    assert rtf is not None, out
    assert int(rtf.group(1)) > 0 and int(rtf.group(2)) > 0 and float(rtf.group(3)) > 0.5  # it took off
    calls = {m.group(1).strip(): float(m.group(3))
             for m in re.finditer(r"^\s+(.+?)\s+([\d.]+)\s+\(([\d.]+) calls/block\)$", out, re.M)}
    for label in ("autopilot tick (FlightStack.update)", "land detector", "commander", "physics (Multirotor.step)",
                  "sensors (SensorSuite.update)", "telemetry snapshot (sim._refresh_snapshot)",
                  "MAVLink streams (publish_due)", "stream schedule"):
        assert calls[label] == 1.0, (label, out)
    assert calls["position loop + attitude cascade + mixer (one native call)"] > 0.5  # takeoff and hold
    assert calls["build + pack frames (telemetry framers)"] > 3.0 and calls["sendto (UdpLink.send_frame)"] > 3.0
    for line in ("physics, one 10 ms step", "autopilot tick", "attitude loop alone", "position + attitude loop",
                 "sensors, one 10 ms block", "load average before"):
        assert line in out, line
