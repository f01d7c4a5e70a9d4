"""A MAVLink link served on TCP, as ArduPilot SITL serves its first serial port on 5760.

One client at a time: the simulation waits for the first connection (``first_client``), and after a client leaves
the next one is taken (a second client that connects meanwhile waits in the accept queue, as a SITL's listening
socket keeps it). Frames span reads on a stream, so the parser keeps its partial frame between reads. What is
sent while nobody is connected is dropped, as a serial port with nothing attached; a client that stops reading
loses frames once ``MAX_BUFFERED_BYTES`` are queued rather than the plant's memory growing without bound.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Any

from plant.link.udp_link import UdpLink

log = logging.getLogger(__name__)

MAX_BUFFERED_BYTES = 1 << 20
READ_BYTES = 4096


class TcpServerLink(UdpLink):
    """UdpLink's parser, streams, statistics and fault shim over a TCP server socket."""

    stream = True  # frames may span reads: the parser keeps a partial frame

    def __init__(self, name: str, endpoint: Any, bind: tuple[str, int], rates_hz: dict[int, float],
                 **kwargs: Any) -> None:
        super().__init__(name, endpoint, bind, ("", 0), rates_hz, **kwargs)
        self.server: asyncio.AbstractServer | None = None
        self.first_client = asyncio.Event()
        self.clients_served = 0
        self._free = asyncio.Event()
        self._free.set()
        self._writer: asyncio.StreamWriter | None = None

    @property
    def connected(self) -> bool:
        return self._writer is not None

    @property
    def local_address(self) -> tuple[str, int]:
        assert self.server is not None and self.server.sockets
        return self.server.sockets[0].getsockname()[:2]

    async def open(self) -> None:
        self.server = await asyncio.start_server(self._serve, self.bind[0], self.bind[1], reuse_address=True)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        self.transport = None
        if self.server is not None:
            self.server.close()
            self.server = None

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while not self._free.is_set():  # one client at a time: the next waits until this one leaves
            await self._free.wait()
        self._free.clear()
        peer = writer.get_extra_info("peername") or ("", 0)
        self._writer, self.transport, self.remote = writer, writer.transport, tuple(peer[:2])
        self.mav.buf, self.mav.buf_index = bytearray(), 0  # a new client starts a new byte stream
        self.clients_served += 1
        self.first_client.set()
        log.info("%s: TCP client %s:%s connected", self.name, *self.remote)
        try:
            while True:
                data = await reader.read(READ_BYTES)
                if not data:
                    break
                self.on_datagram(data, self.remote)
        except (ConnectionError, OSError) as exc:
            log.info("%s: TCP client lost: %s", self.name, exc)
        except asyncio.CancelledError:  # the plant is shutting down
            pass
        finally:
            log.info("%s: TCP client %s:%s left", self.name, *self.remote)
            self._writer = self.transport = None
            with contextlib.suppress(Exception):
                writer.close()
            self._free.set()

    def _sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        writer = self._writer
        if writer is None or writer.is_closing():
            return
        if writer.transport.get_write_buffer_size() > MAX_BUFFERED_BYTES:
            self.stats.tx_dropped = getattr(self.stats, "tx_dropped", 0) + 1
            return
        writer.write(data)
