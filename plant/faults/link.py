"""The datagram shim: link faults on one UDP link's receive and send paths, timed on the plant clock.

Every datagram passes ``inbound`` (peer -> plant) or ``outbound`` (plant -> peer). With no fault active on
that direction and nothing held it comes straight back (one attribute test). Otherwise, in this order: link
loss drops it; packet loss drops it (a two-state burst model whose long-run loss is ``loss_pct`` and whose
mean burst is ``burst_len``); duplication delivers it twice; latency holds it ``delay_ms`` plus a uniform
``jitter_ms`` draw, order kept; reordering holds a share of the datagrams ``delay_ms`` more so that later ones
overtake them. Held datagrams are released by ``due(now_us)`` on the plant clock, so a delay means the same
in lockstep and in real time.
"""

from __future__ import annotations

import heapq
import random
import struct
from dataclasses import dataclass
from typing import Any

IN, OUT = "in", "out"
SET_ATTITUDE_TARGET_ID = 82
SYSTEM_TIME_ID = 2  # from the companion: a lockstep answer that is not a setpoint (docs/architecture.md)
_U32 = struct.Struct("<I")


@dataclass
class ShimStats:
    dropped: int = 0  # link loss and packet loss
    delayed: int = 0
    duplicated: int = 0
    reordered: int = 0


class _Direction:
    def __init__(self, rng: random.Random) -> None:
        self.faults: list[Any] = []  # active fault configs on this direction
        self.rng = rng
        self.in_burst: dict[int, bool] = {}  # per packet_loss fault (id): in the lossy state
        self.last_release_us = 0  # latency keeps order: no release before the previous one
        self.stats = ShimStats()


class LinkShim:
    """Link faults on one link; ``seed`` and the link's name seed its draws (a run is reproducible)."""

    def __init__(self, name: str, seed: int) -> None:
        self.name = name
        self.dirs = {IN: _Direction(random.Random(f"{seed}:{name}:in")),
                     OUT: _Direction(random.Random(f"{seed}:{name}:out"))}
        self._held: list[tuple[int, int, str, bytes, Any]] = []  # (release_us, order, direction, data, addr)
        self._order = 0

    @property
    def idle(self) -> bool:
        return not (self.dirs[IN].faults or self.dirs[OUT].faults or self._held)

    def set_faults(self, direction: str, faults: list[Any]) -> None:
        d = self.dirs[direction]
        d.faults = list(faults)
        d.in_burst = {id(f): d.in_burst.get(id(f), False) for f in d.faults if f.kind == "packet_loss"}

    def has_faults(self, direction: str) -> bool:
        return bool(self.dirs[direction].faults)

    def inbound(self, data: bytes, addr: Any, now_us: int) -> list[tuple[bytes, Any]]:
        return self._apply(IN, data, addr, now_us)

    def outbound(self, data: bytes, addr: Any, now_us: int) -> list[tuple[bytes, Any]]:
        return self._apply(OUT, data, addr, now_us)

    def _apply(self, direction: str, data: bytes, addr: Any, now_us: int) -> list[tuple[bytes, Any]]:
        """The copies of ``data`` to deliver now (others are held for ``due``); [] when dropped or held."""
        d = self.dirs[direction]
        if not d.faults:
            return [(data, addr)]
        rng = d.rng
        copies = 1
        delay_us = 0
        keep_order = False
        for f in d.faults:
            kind = f.kind
            if kind == "link_loss":
                d.stats.dropped += 1
                return []
            if kind == "packet_loss":
                if self._lost(d, f):
                    d.stats.dropped += 1
                    return []
            elif kind == "duplicate":
                if rng.random() * 100.0 < f.dup_pct:
                    copies = 2
            elif kind == "latency":
                delay_us += round((f.delay_ms + rng.random() * f.jitter_ms) * 1000.0)
                keep_order = True
            elif kind == "reorder" and rng.random() * 100.0 < f.reorder_pct:
                delay_us += round(f.delay_ms * 1000.0)
                d.stats.reordered += 1
        if copies == 2:
            d.stats.duplicated += 1
        if delay_us <= 0 and not keep_order:
            return [(data, addr)] * copies
        release = now_us + delay_us
        if keep_order:
            release = max(release, d.last_release_us)
            d.last_release_us = release
        if release <= now_us:
            return [(data, addr)] * copies
        d.stats.delayed += 1
        for _ in range(copies):
            heapq.heappush(self._held, (release, self._order, direction, data, addr))
            self._order += 1
        return []

    @staticmethod
    def _lost(d: _Direction, f: Any) -> bool:
        """Two-state (Gilbert) model: P(good -> lossy) = p / (b (1 - p)), P(lossy -> good) = 1 / b."""
        p, b = f.loss_pct / 100.0, f.burst_len
        key = id(f)
        if p >= 1.0:
            return True
        if d.in_burst.get(key, False):
            d.in_burst[key] = d.rng.random() >= 1.0 / b
        else:
            d.in_burst[key] = d.rng.random() < p / (b * (1.0 - p))
        return d.in_burst[key]

    def due(self, now_us: int) -> list[tuple[str, bytes, Any]]:
        """Held datagrams whose release time has come, in release order: (direction, data, address)."""
        out = []
        held = self._held
        while held and held[0][0] <= now_us:
            _, _, direction, data, addr = heapq.heappop(held)
            out.append((direction, data, addr))
        return out

    def stats(self) -> dict[str, Any]:
        return {
            "held": len(self._held),
            **{f"{k}_{direction}": v for direction, d in self.dirs.items() for k, v in vars(d.stats).items()},
        }


def lockstep_stamps_ms(data: bytes) -> list[int]:
    """``time_boot_ms`` of every SET_ATTITUDE_TARGET and SYSTEM_TIME frame in a datagram, from the raw bytes.

    A fault may drop or delay a setpoint before it is parsed; the lockstep instant it answers is released all
    the same (the companion did send it), so the plant needs its stamp without delivering it.
    """
    out = []
    i, n = 0, len(data)
    while i + 8 <= n:
        magic = data[i]
        if magic == 0xFD and i + 12 <= n:
            length, incompat = data[i + 1], data[i + 2]
            msg_id = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            payload = data[i + 10 : i + 10 + length]
            size = 12 + length + (13 if incompat & 0x01 else 0)
        elif magic == 0xFE:
            length = data[i + 1]
            msg_id = data[i + 5]
            payload = data[i + 6 : i + 6 + length]
            size = 8 + length
        else:
            i += 1
            continue
        if i + size <= n and msg_id in (SET_ATTITUDE_TARGET_ID, SYSTEM_TIME_ID):
            offset = 0 if msg_id == SET_ATTITUDE_TARGET_ID else 8  # SYSTEM_TIME: after time_unix_usec
            field = (bytes(payload[offset : offset + 4]) + bytes(4))[:4]  # MAVLink 2 trims trailing zeros
            out.append(_U32.unpack(field)[0])
        i += size
    return out
