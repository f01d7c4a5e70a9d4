import gc

from flightcore.heap import frozen_heap


def test_the_heap_is_frozen_during_a_flight_and_released_after():
    before = gc.get_freeze_count()
    with frozen_heap():
        assert gc.get_freeze_count() > before
        cycle: list = []
        cycle.append(cycle)  # made in flight: still collectable
        del cycle
        assert gc.collect() >= 1
    assert gc.get_freeze_count() == 0
