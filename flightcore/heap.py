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


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
