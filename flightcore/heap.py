"""Keep Python's cyclic garbage collector from stalling a control loop.

A full (generation 2) collection walks every object the process holds, and after importing CasADi, SciPy and
pymavlink that is hundreds of thousands: tens of milliseconds with the loop stopped, longer than a 40 Hz
control period (a 68 ms stall was a deadline miss in a 60 s real-time flight). Freezing the heap as it is
when a flight starts moves those objects out of the collector's sight; collections then scan only what the
flight itself allocates. Unfrozen at the end, so a process that flies many times (sweep workers) still
reclaims the cycles of flights past.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator

_depth = 0  # nested freezes (the plant and the companion on one event loop): one collection, one unfreeze


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    global _depth
    if _depth == 0:
        gc.collect()  # a full collection walks the whole heap (~50 ms): once per flight, not once per side
        gc.freeze()
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if _depth == 0:
            gc.unfreeze()
