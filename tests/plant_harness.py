"""Start the real plant process on free loopback ports and talk to it with plain pymavlink."""

from __future__ import annotations

import contextlib
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from flightcore import px4

REPO = Path(__file__).resolve().parent.parent


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class PlantProcess:
    proc: subprocess.Popen
    client_port: int  # where the plant sends (the client listens here)
    plant_port: int  # the plant's own UDP port
    log_path: Path | None
    stats_path: Path | None

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


@contextlib.contextmanager
def running_plant(tmp_path: Path, *extra: str, log: bool = True) -> Iterator[PlantProcess]:
    client_port, plant_port = free_udp_port(), free_udp_port()
    log_path = tmp_path / "plant.mcap" if log else None
    stats_path = tmp_path / "plant_stats.json"
    cmd = [sys.executable, "-m", "plant", "--offboard-port", str(client_port),
           "--offboard-local-port", str(plant_port), "--gcs-port", "0", "--stats", str(stats_path), *extra]
    if log_path is not None:
        cmd += ["--log", str(log_path)]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out_path = tmp_path / "plant_output.txt"
    with open(out_path, "w") as out:  # a file, not a pipe: a full pipe would stall the plant
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT, text=True)
    plant = PlantProcess(proc, client_port, plant_port, log_path, stats_path)
    try:
        yield plant
    finally:
        plant.stop()
        print(out_path.read_text()[-4000:])


class MavClient:
    """A small offboard client in the style of a pymavlink script written for PX4 SITL."""

    def __init__(self, port: int, source_system: int = 1, source_component: int = px4.COMPANION_COMPID,
                 url: str | None = None) -> None:
        self.conn = mavutil.mavlink_connection(
            url or f"udpin:127.0.0.1:{port}", source_system=source_system, source_component=source_component,
            dialect="common",
        )
        # A reader thread drains the socket all the time, as a real client does: a client that stops reading
        # lets the OS buffer fill, and then the plant's answers are dropped by the kernel.
        self._inbox: queue.Queue = queue.Queue()
        self._closed = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, daemon=True)
        self._reader.start()
        self._stream: threading.Thread | None = None
        self._stream_stop = threading.Event()
        self.setpoint: dict[str, Any] = {"q": [1.0, 0.0, 0.0, 0.0], "thrust": 0.0}
        self.setpoints_sent = 0
        self.last_setpoint_wall = 0.0
        self._lock = threading.Lock()

    def _read_loop(self) -> None:
        while not self._closed.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError):
                return
            if msg is not None and msg.get_type() != "BAD_DATA":
                self._inbox.put(msg)

    def close(self) -> None:
        self.stop_stream()
        self._closed.set()
        self._reader.join(timeout=2.0)
        self.conn.close()

    def wait_heartbeat(self, timeout_s: float = 20.0) -> Any:
        hb = self.recv("HEARTBEAT", timeout_s, lambda m: m.get_srcComponent() == 1)
        assert hb is not None, "no heartbeat from the plant"
        return hb

    def recv(self, kind: str | list[str], timeout_s: float = 5.0, condition=None) -> Any:
        """The next message of that type (older messages of other types are dropped)."""
        kinds = {kind} if isinstance(kind, str) else set(kind)
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                msg = self._inbox.get(timeout=min(remaining, 0.05))
            except queue.Empty:
                continue
            if msg.get_type() in kinds and (condition is None or condition(msg)):
                return msg

    def next_message(self, timeout_s: float = 5.0) -> Any:
        """The next message of any type, in arrival order (None after ``timeout_s``)."""
        try:
            return self._inbox.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self) -> None:
        """Forget what has queued up (the next recv sees only newer messages)."""
        while True:
            try:
                self._inbox.get_nowait()
            except queue.Empty:
                return

    def command(self, cmd: int, *params: float, confirmation: int = 0, timeout_s: float = 3.0) -> int | None:
        p = [*params, *[0.0] * (7 - len(params))]
        with self._lock:
            self.conn.mav.command_long_send(1, 1, cmd, confirmation, *p)
        ack = self.recv("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)
        return None if ack is None else ack.result

    def arm(self, arm: bool = True) -> int | None:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    def set_mode(self, custom_mode: int) -> int | None:
        main, sub = px4.decode_custom_mode(custom_mode)
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def send_attitude(self, q: list[float], thrust: float, time_boot_ms: int = 0, type_mask: int = 0b111) -> None:
        with self._lock:
            self.conn.mav.set_attitude_target_send(time_boot_ms, 1, 1, type_mask, q, 0.0, 0.0, 0.0, thrust)
        self.setpoints_sent += 1
        self.last_setpoint_wall = time.monotonic()

    def start_stream(self, rate_hz: float = 50.0, send: Callable[[], None] | None = None) -> None:
        """Setpoints on a thread at ``rate_hz``, as an offboard program streams them: ``self.setpoint`` as
        SET_ATTITUDE_TARGET, or whatever ``send()`` sends."""
        self._stream_stop.clear()

        def send_setpoint() -> None:
            sp = self.setpoint
            self.send_attitude(sp["q"], sp["thrust"])

        def loop(send: Callable[[], None] = send or send_setpoint) -> None:
            while not self._stream_stop.is_set():
                send()
                time.sleep(1.0 / rate_hz)

        self._stream = threading.Thread(target=loop, daemon=True)
        self._stream.start()

    def stop_stream(self) -> None:
        self._stream_stop.set()
        if self._stream is not None:
            self._stream.join(timeout=2.0)
            self._stream = None

    def param(self, name: str) -> float | None:
        with self._lock:
            self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
        msg = self.recv("PARAM_VALUE", 3.0, lambda m: m.param_id == name)
        return None if msg is None else msg.param_value

    def local_position(self, timeout_s: float = 2.0) -> Any:
        """The newest position: what queued up while nobody asked is skipped."""
        self.drain()
        return self.recv("LOCAL_POSITION_NED", timeout_s)

    def heartbeat_mode(self, timeout_s: float = 3.0) -> tuple[bool, int] | None:
        hb = self.recv("HEARTBEAT", timeout_s, lambda m: m.get_srcComponent() == 1)
        if hb is None:
            return None
        return bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), hb.custom_mode


def level_q(yaw_rad: float = 0.0) -> list[float]:
    return [math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0)]
