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


def test_nested_flights_freeze_once_and_release_when_the_last_one_ends(monkeypatch):
    """The plant and the companion on one event loop: one full collection, the heap frozen until both end."""
    collections = []
    real_collect = gc.collect
    monkeypatch.setattr(gc, "collect", lambda *a: collections.append(a) or real_collect(*a))
    with frozen_heap():
        frozen = gc.get_freeze_count()
        with frozen_heap():
            assert gc.get_freeze_count() == frozen
        assert gc.get_freeze_count() == frozen  # the inner flight's end does not unfreeze the outer's heap
    assert len(collections) == 1
    assert gc.get_freeze_count() == 0
