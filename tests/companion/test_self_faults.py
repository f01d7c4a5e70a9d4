"""``mpcflight run --inject-fault``: faults inside the companion, for flying its fault handling on a real
autopilot (bench/interop.py). The end-to-end effect is flown there; here, the spec and what each kind drops."""

from __future__ import annotations

import pytest

from companion.link.self_faults import SelfFaults, parse_self_fault


def test_specs_parse_and_bad_ones_say_why():
    f = parse_self_fault("stale@8+3")
    assert (f.kind, f.start_s, f.duration_s) == ("stale", 8.0, 3.0)
    assert parse_self_fault("position_offset:0.5@2+1").offset_m == 0.5
    for bad, why in [("stale", "expected"), ("nosuch@1+1", "unknown kind"), ("stale@1+0", "DURATION > 0"),
                     ("position_offset@1+1", "non-zero offset"), ("stale:3@1+1", "takes no argument")]:
        with pytest.raises(ValueError, match=why):
            parse_self_fault(bad)


def test_each_kind_drops_or_moves_only_its_measurements_within_its_window():
    faults = SelfFaults((parse_self_fault("stale@8+3"), parse_self_fault("position_offset:0.4@20+1")))
    assert faults.drops("LOCAL_POSITION_NED", 9.0) and faults.drops("ATTITUDE", 9.0)
    assert not faults.drops("LOCAL_POSITION_NED", 7.9) and not faults.drops("ATTITUDE", 11.0)
    assert not faults.drops("LOCAL_POSITION_NED", None)  # before the companion took control
    assert not faults.drops("HEARTBEAT", 9.0)
    position_only = SelfFaults((parse_self_fault("position_stale@0+5"),))
    assert position_only.drops("LOCAL_POSITION_NED", 1.0) and not position_only.drops("ATTITUDE", 1.0)
    assert faults.position_offset_up_m(20.5) == 0.4 and faults.position_offset_up_m(21.5) == 0.0
    assert not SelfFaults()
