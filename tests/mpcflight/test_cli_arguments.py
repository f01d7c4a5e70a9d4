"""Bad arguments and unusable paths (issue 15): one line naming the argument or the file, exit code 2, no
traceback, and nothing left behind: no empty log, no ``logs/.parts/<run>/``.

The reported inputs go through the real commands in subprocesses (``python -m mpcflight``, ``python -m
plant``); no flight is flown. The unreachable autopilot is a free UDP port nobody sends to, given up on after a
one-second ``--ready-timeout``. The argparse types themselves (``flightcore.cli_args``) and the URL syntax
(``companion.link.connection.check_url``) are checked in-process.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import re
import socket
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from flightcore import cli_args

REPO = Path(__file__).resolve().parents[2]
MISSION = REPO / "missions" / "hover.yaml"
HAS_PROC = Path("/proc/self").is_dir()  # /proc refuses new files, even root's
needs_proc = pytest.mark.skipif(not HAS_PROC, reason="needs Linux /proc")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(module: str, *args: str, cwd: Path, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout_s)


def _refused(proc: subprocess.CompletedProcess[str], *names: str) -> str:
    """The one line (besides argparse's usage) the refusal printed; it names each of ``names``."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines()
             if line.strip() and not line.startswith("usage:") and not line.startswith(" ")]
    assert len(lines) == 1, proc.stderr
    for name in names:
        assert name in lines[0], lines[0]
    return lines[0]


def _nothing_in(folder: Path) -> None:
    left = sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))
    assert left == [], left


# ------------------------------------------------------------------ the plant's options


@pytest.mark.parametrize(("option", "value", "says"), [
    ("--offboard-port", "99999", "must be a port in 1..65535, got 99999"),
    ("--speed", "0", "must be > 0, got 0"),
    ("--speed", "-1", "must be > 0, got -1"),
    ("--speed", "nan", "must be > 0 (or inf), got nan"),
    ("--duration", "nan", "must be a finite number > 0, got nan"),
    ("--duration", "-5", "must be > 0, got -5"),
    ("--lockstep-period-us", "1", "SIM_LKS_PER_US=1 is outside [1000, 1000000] us"),
])
def test_plant_refuses_a_bad_number_before_it_starts(tmp_path: Path, option: str, value: str, says: str) -> None:
    logs = tmp_path / "logs"
    proc = _cli("plant", "--lockstep", option, value, "--log", str(logs / "plant.mcap"), "--stats",
                str(logs / "stats.json"), "--gcs-port", "0", cwd=tmp_path)
    line = _refused(proc, f"error: argument {option}: {says}")
    assert line.startswith("python -m plant: error:")
    _nothing_in(tmp_path)


def test_plant_refuses_an_output_file_it_cannot_write(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    proc = _cli("plant", "--log", str(blocker / "plant.mcap"), "--gcs-port", "0", cwd=tmp_path)
    _refused(proc, f"error: argument --log: cannot write {blocker / 'plant.mcap'}: Not a directory")
    if HAS_PROC:
        proc = _cli("plant", "--stats", "/proc/x.json", "--gcs-port", "0", cwd=tmp_path)
        _refused(proc, "error: argument --stats: cannot write /proc/x.json: No such file or directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_a_takeoff_to_an_infinite_altitude_is_denied() -> None:
    """MAV_CMD_NAV_TAKEOFF's param7 (AMSL): NaN means the default altitude, an infinity is no altitude."""
    from pymavlink.dialects.v20 import common as mavlink

    from plant.config import plant_config_from_mapping
    from plant.sim import PlantSim, SimOptions

    sim = PlantSim(plant_config_from_mapping({}), SimOptions(gcs_port=0))
    source = (1, 191)
    assert sim.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), source) == (0, "armed")
    for alt in (math.inf, -math.inf):
        result, text = sim.command(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, math.nan, math.nan, alt), source)
        assert result == mavlink.MAV_RESULT_DENIED and "positive height" in text, (alt, text)
        assert sim.stack.commander.active_setpoint != "takeoff"
    result, text = sim.command(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, math.nan, math.nan, math.nan), source)
    assert result == mavlink.MAV_RESULT_ACCEPTED and text.startswith("takeoff to"), text


# ------------------------------------------------------------------ mpcflight run / fly


@pytest.mark.parametrize(("url", "says"), [
    ("garbage", "'garbage' is not a MAVLink connection string; accepted: udpin:HOST:PORT"),
    ("udpin:127.0.0.1", "'udpin:127.0.0.1': expected udpin:HOST:PORT"),
    ("tcp:127.0.0.1:99999", "'tcp:127.0.0.1:99999': the port must be 1..65535"),
])
def test_run_refuses_a_malformed_url(tmp_path: Path, url: str, says: str) -> None:
    proc = _cli("mpcflight", "run", str(MISSION), "--url", url, "--no-progress", cwd=tmp_path)
    _refused(proc, f"mpcflight run: error: argument --url: {says}")
    _nothing_in(tmp_path)  # no logs/ folder, no empty log


def test_run_gives_up_on_an_unreachable_autopilot_and_leaves_no_log(tmp_path: Path) -> None:
    url = f"udpin:127.0.0.1:{_free_udp_port()}"  # bound by the companion, sent to by nobody
    proc = _cli("mpcflight", "run", str(MISSION), "--url", url, "--ready-timeout", "1", "--no-progress",
                cwd=tmp_path)  # the default log path: logs/<mission>-<time>-<pid>.mcap
    line = _refused(proc, f"--url {url}", "no autopilot HEARTBEAT within 1 s")
    assert line.startswith("companion: ")
    _nothing_in(tmp_path)  # neither the log nor the logs/ folder made for it
    log = tmp_path / "out" / "run.mcap"
    proc = _cli("mpcflight", "run", str(MISSION), "--url", "/dev/ttyNO_SUCH_PORT,57600", "--log", str(log),
                "--ready-timeout", "1", "--no-progress", cwd=tmp_path)
    _refused(proc, "--url /dev/ttyNO_SUCH_PORT,57600: cannot open it")
    _nothing_in(tmp_path)


@needs_proc
def test_run_and_fly_refuse_log_paths_they_cannot_write(tmp_path: Path) -> None:
    proc = _cli("mpcflight", "run", str(MISSION), "--log", "/proc/x.mcap", cwd=tmp_path)
    _refused(proc, "error: argument --log: cannot write /proc/x.mcap: No such file or directory")
    proc = _cli("mpcflight", "fly", str(MISSION), "--log-dir", "/proc/nope", "--no-progress", cwd=tmp_path)
    _refused(proc, "mpcflight fly: error: argument --log-dir: cannot write /proc/nope: No such file or directory")
    _nothing_in(tmp_path)


def test_fly_refuses_a_log_dir_below_a_file_and_makes_no_parts_folder(tmp_path: Path) -> None:
    blocker = tmp_path / "logs"
    blocker.write_text("a file where the log folder should be")
    proc = _cli("mpcflight", "fly", str(MISSION), "--log-dir", str(blocker), "--no-progress", cwd=tmp_path)
    _refused(proc, f"error: argument --log-dir: cannot write {blocker}: Not a directory")
    proc = _cli("mpcflight", "fly", str(MISSION), "--no-progress", cwd=tmp_path)  # the default, logs/
    _refused(proc, "error: argument --log-dir: cannot write logs: Not a directory")
    assert [p.name for p in tmp_path.iterdir()] == ["logs"] and blocker.is_file()


# ------------------------------------------------------------------ mpcflight analyze


def _log_cut_before_its_first_chunk(path: Path) -> Path:
    """A companion part whose writer was killed before it closed a chunk: magic, header, metadata only."""
    from mcap.opcode import Opcode

    from flightcore.runlog import RunLog

    full = path.with_name("full.mcap")
    log = RunLog(full, profile="mpcflight-companion", metadata={"run": {"mission": "hover"}})
    for i in range(50):
        log.log("/companion/clock", i * 10_000_000, {"t_s": i * 0.01})
    log.close()
    data = full.read_bytes()
    full.unlink()
    at = 8  # after the magic: records of opcode (1 byte) and length (8 bytes)
    while data[at] != Opcode.CHUNK:
        at += 9 + struct.unpack_from("<Q", data, at + 1)[0]
    path.write_bytes(data[:at])
    return path


def test_analyze_a_log_cut_before_its_first_chunk_fails_with_the_reason(tmp_path: Path) -> None:
    log = _log_cut_before_its_first_chunk(tmp_path / "cut.mcap")
    proc = _cli("mpcflight", "analyze", str(log), "--no-recipe", cwd=tmp_path)
    _refused(proc, f"analyze: {log}: nothing to analyse: no messages", "before its first chunk")
    assert proc.stdout == ""  # no empty summary printed


@needs_proc
def test_analyze_refuses_an_output_it_cannot_write_before_reading_any_log(tmp_path: Path) -> None:
    log = _log_cut_before_its_first_chunk(tmp_path / "cut.mcap")
    proc = _cli("mpcflight", "analyze", str(log), "--md", "/proc/x.md", cwd=tmp_path)
    _refused(proc, "mpcflight analyze: error: argument --md: cannot write /proc/x.md: No such file or directory")


# ------------------------------------------------------------------ the other verbs, in-process


@pytest.mark.parametrize(("argv", "says"), [
    (["plan", str(MISSION), "--solves", "-1"], "argument --solves: must be >= 0, got -1"),
    (["plan", str(MISSION), "--budget-percentile", "nan"], "argument --budget-percentile: must be a finite number"),
    (["plan", str(MISSION), "--figure", "fig.jpg"], "argument --figure: fig.jpg: the format comes from the suffix"),
    (["sweep", "sweeps/table1.yaml", "--trials", "0"], "argument --trials: must be >= 1, got 0"),
    (["sweep", "sweeps/table1.yaml", "--workers", "-2"], "argument --workers: must be >= 1, got -2"),
    (["bench", "--solves", "0"], "argument --solves: must be >= 1, got 0"),
    (["bench", "--track-s", "inf"], "argument --track-s: must be a finite number > 0, got inf"),
    (["bench", "--mission", "no_such_mission.yaml"], "argument --mission: cannot read no_such_mission.yaml"),
    (["compare", str(MISSION), "--controllers", "lmpc,mpc"], "argument --controllers: unknown controller 'mpc'"),
    (["identify", "x.mcap", "--mass-kg", "nan"], "argument --mass-kg: must be a finite number in (0, 100] kg"),
    (["identify", "x.mcap", "--drag-speed", "50"], "argument --drag-speed: must be in [0.1, 20] m/s, got 50"),
    (["run", str(MISSION), "--sysid", "0"], "argument --sysid: must be in 1..255, got 0"),
    (["run", str(MISSION), "--ready-timeout", "nan"], "argument --ready-timeout: must be a finite number > 0 s"),
])
def test_every_verb_refuses_bad_numbers_and_missing_files(argv: list[str], says: str, capsys, monkeypatch,
                                                          tmp_path: Path) -> None:
    from mpcflight.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"mpcflight {argv[0]}: error: {says}" in err, err
    _nothing_in(tmp_path)


# ------------------------------------------------------------------ the shared types and the URL syntax


def test_argument_types_refuse_nan_infinity_and_out_of_range() -> None:
    def refused(parse, text: str) -> str:
        with pytest.raises(argparse.ArgumentTypeError) as info:
            parse(text)
        return str(info.value)

    assert refused(cli_args.positive_float, "0") == "must be > 0, got 0"
    assert refused(cli_args.positive_float, "x") == "expected a number, got 'x'"
    assert refused(cli_args.finite_float, "-inf") == "must be a finite number, got -inf"
    in_range = cli_args.float_range(0.1, 20.0, unit="m/s")
    assert refused(in_range, "nan") == "must be a finite number in [0.1, 20] m/s, got nan"
    assert cli_args.float_range(0.0, lo_open=True, allow_inf=True)("inf") == math.inf
    assert refused(cli_args.port, "0") == "must be a port in 1..65535, got 0"
    assert cli_args.port_or_off("0") == 0 and cli_args.count("0") == 0
    assert refused(cli_args.positive_int, "1.5") == "expected an integer, got '1.5'"


def test_path_types_create_nothing(tmp_path: Path) -> None:
    deep = tmp_path / "a" / "b" / "run.mcap"
    assert cli_args.writable_file(str(deep)) == deep
    assert cli_args.writable_dir(str(tmp_path / "new")) == tmp_path / "new"
    _nothing_in(tmp_path)  # probed, not created
    with pytest.raises(argparse.ArgumentTypeError, match="Is a directory"):
        cli_args.writable_file(str(tmp_path))
    (tmp_path / "f").write_text("")
    with pytest.raises(argparse.ArgumentTypeError, match="Not a directory"):
        cli_args.writable_dir(str(tmp_path / "f"))
    with pytest.raises(argparse.ArgumentTypeError, match="No such file or directory"):
        cli_args.existing_file(str(tmp_path / "missing.yaml"))
    assert [p.name for p in tmp_path.iterdir()] == ["f"]


def test_url_forms() -> None:
    from companion.link.connection import LinkError, MavlinkLink, check_url

    for good in ("udpin:127.0.0.1:14540", "udpin:0.0.0.0:0", "udpout:10.0.0.2:14550", "tcp:localhost:5760",
                 "tcpin:0.0.0.0:5760", "/dev/ttyACM0,921600", "/dev/pts/3", "COM4,57600"):
        assert check_url(good) == good
    for mavsdk, pymavlink in (("udp://:14540", "udpin:0.0.0.0:14540"), ("udpin://0.0.0.0:14540", "udpin:0.0.0.0:14540"),
                              ("udp:127.0.0.1:14540", "udpin:127.0.0.1:14540"), ("udpout://10.0.0.2:14550",
                              "udpout:10.0.0.2:14550"), ("tcpout://localhost:5760", "tcp:localhost:5760"),
                              ("tcp://localhost:5760", "tcp:localhost:5760"), ("tcpin://:5760", "tcpin:0.0.0.0:5760"),
                              ("serial:///dev/ttyACM0:921600", "/dev/ttyACM0,921600"),
                              ("serial:///dev/ttyUSB0", "/dev/ttyUSB0")):
        assert check_url(mavsdk) == pymavlink, mavsdk
    for bad, says in (("", "expected a MAVLink connection string: udpin:HOST:PORT"),
                      ("garbage", "accepted: udpin:HOST:PORT"), ("udp://:port", "expected udpin:HOST:PORT"),
                      ("udpout://:14550", "expected udpout:HOST:PORT"), ("ws://host:80", "accepted: udpin:HOST:PORT"),
                      ("serial:/dev/ttyACM0", "accepted: udpin:HOST:PORT"), ("logs/run.tlog", "accepted: udpin"),
                      ("udpin::14540", "expected udpin:HOST:PORT"), ("udpin:h:p", "expected udpin:HOST:PORT"),
                      ("tcp:host", "expected tcp:HOST:PORT"), ("udpout:host:0", "the port must be 1..65535"),
                      ("/dev/ttyS0,0", "the baud rate must be > 0")):
        with pytest.raises(ValueError, match=re.escape(says)):
            check_url(bad)

    async def opened() -> None:
        await MavlinkLink("garbage").open()

    with pytest.raises(LinkError, match="'garbage' is not a MAVLink connection string"):
        asyncio.run(opened())
