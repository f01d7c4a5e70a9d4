"""PX4 SITL conventions by default: UDP 14540 (offboard API) and 14550 (ground station) on loopback, system 1
component 1, MAVLink 2; and a configurable home location that GPS_RAW_INT, GLOBAL_POSITION_INT and HOME_POSITION
report around."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink

from plant.cli import build_parser
from plant.config import plant_config_from_mapping
from plant.sim import PlantSim, SimOptions
from tests.plant_harness import REPO, MavClient, running_plant

OFFBOARD, GCS, OFFBOARD_LOCAL, GCS_LOCAL = 14540, 14550, 14580, 18570  # PX4 SITL instance 0


def test_command_line_and_options_default_to_px4_sitl_ports_on_loopback():
    args = build_parser().parse_args([])
    assert (args.host, args.offboard_port, args.gcs_port) == ("127.0.0.1", OFFBOARD, GCS)
    assert (args.offboard_local_port, args.gcs_local_port) == (OFFBOARD_LOCAL, GCS_LOCAL)
    assert args.remote_host is None and not args.lockstep and args.conditions is None
    opts = SimOptions()
    assert (opts.host, opts.offboard_port, opts.gcs_port, opts.lockstep) == ("127.0.0.1", OFFBOARD, GCS, False)
    # The sim built from those options (its sockets are opened only by run): where it binds and sends, its ids.
    sim = PlantSim(plant_config_from_mapping({}), SimOptions(host=args.host, offboard_port=args.offboard_port,
                                                           gcs_port=args.gcs_port))
    links = {link.name: (link.bind, link.remote) for link in sim.endpoint.links}
    assert links == {"offboard": (("127.0.0.1", OFFBOARD_LOCAL), ("127.0.0.1", OFFBOARD)),
                     "gcs": (("127.0.0.1", GCS_LOCAL), ("127.0.0.1", GCS))}
    assert (sim.endpoint.sysid, sim.endpoint.compid) == (1, 1)
    assert (sim.params.get("MAV_SYS_ID"), sim.params.get("MAV_COMP_ID")) == (1, 1)
    frame = sim.endpoint.links[0].mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                                        0).pack(sim.endpoint.links[0].mav)
    assert frame[0] == mavlink.PROTOCOL_MARKER_V2
    parsed = mavlink.MAVLink(None).parse_char(frame)
    assert (parsed.get_srcSystem(), parsed.get_srcComponent()) == (1, 1)


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_python_m_plant_with_no_arguments_talks_px4_sitl_on_the_default_ports(tmp_path):
    """The real ports: run alone (tests/conftest.py SERIAL_TESTS), skipped if anything here holds them."""
    receivers: dict[int, socket.socket] = {}
    try:
        for port in (OFFBOARD, GCS):  # held by the test from here on: nobody else gets them meanwhile
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                s.close()
                pytest.skip(f"UDP 127.0.0.1:{port} is in use on this machine")
            s.settimeout(0.2)
            receivers[port] = s
        if not (_bindable(OFFBOARD_LOCAL) and _bindable(GCS_LOCAL)):
            pytest.skip("the plant's own default ports are in use on this machine")
        out = tmp_path / "plant_output.txt"
        with open(out, "w") as sink:
            proc = subprocess.Popen([sys.executable, "-m", "plant"], cwd=tmp_path, stdout=sink,
                                    stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONPATH=str(REPO)))
        try:
            seen: dict[int, dict] = {}
            deadline = time.monotonic() + 30.0
            parsers = {port: mavlink.MAVLink(None) for port in receivers}
            while time.monotonic() < deadline and not all({"hb", "landed"} <= set(seen.get(p, {})) for p in receivers):
                for port, sock in receivers.items():
                    with contextlib.suppress(TimeoutError):
                        data, addr = sock.recvfrom(65535)
                        for msg in parsers[port].parse_buffer(data) or []:
                            info = seen.setdefault(port, {})
                            if msg.get_type() == "HEARTBEAT":
                                info.update(hb=msg, addr=addr, magic=data[0],
                                            ids=(msg.get_srcSystem(), msg.get_srcComponent()))
                            elif msg.get_type() == "EXTENDED_SYS_STATE":
                                info["landed"] = msg.landed_state
            assert proc.poll() is None, out.read_text()
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=15)
    finally:
        for sock in receivers.values():
            sock.close()
    print(out.read_text()[-2000:])
    for port, local in ((OFFBOARD, OFFBOARD_LOCAL), (GCS, GCS_LOCAL)):
        info = seen.get(port, {})
        assert "hb" in info, f"no HEARTBEAT on {port}"
        assert info["addr"] == ("127.0.0.1", local) and info["ids"] == (1, 1)
        assert info["magic"] == mavlink.PROTOCOL_MARKER_V2
        hb = info["hb"]
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert info.get("landed") == mavlink.MAV_LANDED_STATE_ON_GROUND, "sitting on the ground, disarmed"


HOME = {"lat_deg": -33.4489, "lon_deg": -70.6693, "alt_amsl_m": 570.0}  # not the default (Zurich)


@pytest.mark.slow
def test_a_configured_home_is_where_gps_global_position_and_home_position_are(tmp_path):
    conditions = tmp_path / "conditions.yaml"
    conditions.write_text(yaml.safe_dump({"home": HOME}))
    assert plant_config_from_mapping({}).home.lat_deg != HOME["lat_deg"]
    with running_plant(tmp_path, "--conditions", str(conditions), log=False) as plant:
        client = MavClient(plant.client_port)
        try:
            client.wait_heartbeat()
            gps = client.recv("GPS_RAW_INT", 5.0)
            gpi = client.recv("GLOBAL_POSITION_INT", 5.0)
            home = client.recv("HOME_POSITION", 5.0)  # streamed at 0.5 Hz
            assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == \
                mavlink.MAV_RESULT_ACCEPTED
            requested = client.recv("HOME_POSITION", 3.0)
        finally:
            client.close()
    lat7, lon7, alt_mm = round(HOME["lat_deg"] * 1e7), round(HOME["lon_deg"] * 1e7), round(HOME["alt_amsl_m"] * 1e3)
    for msg in (home, requested):
        assert msg is not None and (msg.latitude, msg.longitude, msg.altitude) == (lat7, lon7, alt_mm)
    # The vehicle sits at home: the mocap-derived fixes are within centimetres (1e-7 deg is ~1 cm).
    assert gps is not None and gps.fix_type >= mavlink.GPS_FIX_TYPE_3D_FIX
    assert abs(gps.lat - lat7) <= 10 and abs(gps.lon - lon7) <= 10 and abs(gps.alt - alt_mm) <= 50
    assert gpi is not None and abs(gpi.lat - lat7) <= 10 and abs(gpi.lon - lon7) <= 10
    assert abs(gpi.alt - alt_mm) <= 50 and abs(gpi.relative_alt) <= 50
