"""plant/faults piece by piece: the schedule, the datagram shim (alone and in the real endpoint over real UDP
sockets), the sensor filters on a real SensorSuite, the gust, the weak motor through the real dynamics."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from plant.config import plant_config_from_mapping
from plant.dynamics.airframe import load_airframe
from plant.dynamics.multirotor import Multirotor
from plant.faults.config import validate_fault
from plant.faults.injector import RUN, SKIP, FaultInjector, GustWind
from plant.faults.link import IN, OUT, LinkShim, lockstep_stamps_ms
from plant.faults.schedule import Schedule
from plant.faults.sensors import DROPOUT_MESSAGES, HEALTH_BITS
from plant.link.mavlink_endpoint import MavlinkEndpoint
from plant.link.telemetry import TelemetrySnapshot
from plant.sensors.sensors import SensorsConfig, SensorSuite


def _f(spec: str):
    return validate_fault(spec)


# ---- schedule -----------------------------------------------------------------------------------------------
def test_boot_windows_are_known_and_offboard_ones_wait_for_offboard():
    s = Schedule([_f("link_loss@1+2:after=boot"), _f("duplicate@0.5+1:dup_pct=5")])
    assert s.faults[0].start_us == 1_000_000 and s.faults[0].end_us == 3_000_000
    assert s.faults[1].start_us is None and s.waiting_for_offboard
    assert s.update(900_000) == []
    (tr,) = s.update(1_000_000)
    assert tr.started and tr.fault.index == 0 and [sf.index for sf in s.active()] == [0]
    s.engage_offboard(2_000_000)
    s.engage_offboard(9_000_000)  # only the first engagement counts
    assert (s.faults[1].start_us, s.faults[1].end_us) == (2_500_000, 3_500_000)
    trs = s.update(10_000_000)  # a long step: every edge up to now, in time order
    assert [(t.t_us, t.started, t.fault.index) for t in trs] == [
        (2_500_000, True, 1), (3_000_000, False, 0), (3_500_000, False, 1)]
    assert s.active() == [] and s.update(20_000_000) == []


def test_a_fault_shorter_than_a_step_still_starts_and_ends():
    s = Schedule([_f("attitude_stuck@1+0.001:after=boot")])
    trs = s.update(1_010_000)
    assert [t.started for t in trs] == [True, False] and not s.active()


# ---- the shim alone ---------------------------------------------------------------------------------------------
def _shim(direction: str, *specs: str) -> LinkShim:
    shim = LinkShim("offboard", seed=7)
    shim.set_faults(direction, [_f(s) for s in specs])
    return shim


def test_idle_shim_passes_everything_untouched():
    shim = LinkShim("offboard", seed=1)
    assert shim.idle and shim.inbound(b"abc", "peer", 5) == [(b"abc", "peer")]


def test_link_loss_drops_one_direction_only():
    shim = _shim(IN, "link_loss@0+1")
    assert shim.inbound(b"x", None, 0) == [] and shim.outbound(b"y", None, 0) == [(b"y", None)]
    assert shim.stats()["dropped_in"] == 1 and shim.stats()["dropped_out"] == 0


@pytest.mark.parametrize(("loss_pct", "burst_len"), [(30.0, 1.0), (20.0, 5.0)])
def test_packet_loss_rate_and_burst_length(loss_pct, burst_len):
    shim = _shim(OUT, f"packet_loss@0+1:loss_pct={loss_pct},burst_len={burst_len}")
    lost = np.array([not shim.outbound(b"d", None, 0) for _ in range(40_000)])
    assert lost.mean() == pytest.approx(loss_pct / 100.0, abs=0.02)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(int), [0]])))
    runs = edges[1::2] - edges[::2]
    assert runs.mean() == pytest.approx(burst_len, rel=0.12)


def test_packet_loss_is_reproducible_for_a_seed():
    a, b = (_shim(OUT, "packet_loss@0+1:loss_pct=40") for _ in range(2))
    draws_a = [bool(a.outbound(b"d", None, 0)) for _ in range(500)]
    assert draws_a == [bool(b.outbound(b"d", None, 0)) for _ in range(500)] and 100 < sum(draws_a) < 400


def test_latency_holds_on_the_plant_clock_and_keeps_order():
    shim = _shim(IN, "latency@0+1:delay_ms=40,jitter_ms=30")
    for i in range(50):
        assert shim.inbound(bytes([i]), None, i * 1000) == []
    assert shim.due(39_999) == []
    released, t = [], 0
    while t < 200_000:
        released += [(t, d[1][0]) for d in shim.due(t)]
        t += 1000
    order = [v for _, v in released]
    assert order == list(range(50))  # jitter never reorders
    delays_ms = [(t_rel - v * 1000) / 1000 for t_rel, v in released]
    assert min(delays_ms) >= 40 and max(delays_ms) <= 71


def test_reorder_lets_later_datagrams_overtake():
    shim = _shim(OUT, "reorder@0+1:reorder_pct=30,delay_ms=20")
    out = []
    for i in range(200):
        out += [data[0] for data, _ in shim.outbound(bytes([i]), None, i * 1000)]
        out += [data[0] for _, data, _ in shim.due(i * 1000)]
    out += [data[0] for _, data, _ in shim.due(10**9)]
    assert sorted(out) == list(range(200)) and out != list(range(200))
    assert 0.2 < shim.stats()["reordered_out"] / 200 < 0.4


def test_duplicate_delivers_twice():
    shim = _shim(IN, "duplicate@0+1:dup_pct=100")
    assert shim.inbound(b"z", "a", 0) == [(b"z", "a"), (b"z", "a")]


def _setpoint_frame(mav: mavlink.MAVLink, stamp_ms: int) -> bytes:
    return mav.set_attitude_target_encode(stamp_ms, 1, 1, 0b111, [1, 0, 0, 0], 0, 0, 0, 0.6).pack(mav)


@pytest.mark.parametrize("stamp_ms", [0, 1, 256, 65_536, 123_456_789])
def test_setpoint_stamps_are_read_from_raw_frames(stamp_ms):
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    other = mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav)
    assert lockstep_stamps_ms(_setpoint_frame(mav, stamp_ms)) == [stamp_ms]
    assert lockstep_stamps_ms(other + _setpoint_frame(mav, stamp_ms)) == [stamp_ms]
    assert lockstep_stamps_ms(other) == []
    mav1 = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    mav1.WIRE_PROTOCOL_VERSION = "1.0"
    msg_v1 = mav1.set_attitude_target_encode(stamp_ms, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5)
    frame_v1 = msg_v1.pack(mav1, force_mavlink1=True)
    assert lockstep_stamps_ms(frame_v1) == [stamp_ms]
    signed = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    signed.signing.secret_key, signed.signing.sign_outgoing, signed.signing.timestamp = bytes(32), True, 1
    assert lockstep_stamps_ms(_setpoint_frame(signed, stamp_ms) + other) == [stamp_ms]
    answer = mav.system_time_encode(0, stamp_ms).pack(mav)  # a lockstep answer that is not a setpoint
    assert lockstep_stamps_ms(other + answer) == [stamp_ms]


# ---- the shim in the real endpoint, over real UDP ----------------------------------------------------------------
class _Vehicle:
    """The endpoint's view of a vehicle: a clock the test moves, the setpoints that reached it."""

    def __init__(self) -> None:
        self.snapshot = TelemetrySnapshot()
        self.t_us = 0
        self.applied: list[int] = []
        self.withheld: list[int] = []

    def now_us(self) -> int:
        return self.t_us

    def command(self, cmd, params, source):
        return mavlink.MAV_RESULT_ACCEPTED, ""

    def attitude_target(self, msg, source) -> None:
        self.applied.append(int(msg.time_boot_ms))

    def position_target(self, msg, source) -> None:
        pass

    def setpoint_withheld(self, stamp_ms: int) -> None:
        self.withheld.append(stamp_ms)


class _Params:
    def names(self):
        return []


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Rig:
    """A real MavlinkEndpoint on loopback and a peer socket; faults from specs through the real injector."""

    def __init__(self, *specs: str, sensors: SensorSuite | None = None) -> None:
        self.peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.peer.bind(("127.0.0.1", 0))
        self.peer.setblocking(False)
        self.plant_port = _free_port()
        self.vehicle = _Vehicle()
        self.endpoint = MavlinkEndpoint(self.vehicle, _Params(), offboard_port=self.peer.getsockname()[1],
                                        offboard_local_port=self.plant_port, gcs_port=0)
        cfg = plant_config_from_mapping({"faults": list(specs)})
        self.injector = FaultInjector(cfg.faults, n_rotors=4, seed=3, sensors_cfg=cfg.sensors)
        self.sensors = self.injector.wrap_sensors(sensors or SensorSuite(cfg.sensors, seed=3))
        self.injector.attach(self.endpoint)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)

    async def open(self) -> None:
        await self.endpoint.open()
        self.injector.update(0, offboard=True)

    def step(self, t_us: int) -> list[str]:
        self.vehicle.t_us = t_us
        texts = self.injector.update(t_us, offboard=True)
        self.endpoint.publish_due(t_us)
        return texts

    def send_setpoint(self, stamp_ms: int) -> None:
        self.peer.sendto(_setpoint_frame(self.mav, stamp_ms), ("127.0.0.1", self.plant_port))

    async def settle(self, s: float = 0.05) -> None:
        await asyncio.sleep(s)

    def received(self) -> list:
        parser = mavlink.MAVLink(None)
        out = []
        while True:
            try:
                data = self.peer.recv(65536)
            except BlockingIOError:
                return out
            out += parser.parse_buffer(data) or []

    def close(self) -> None:
        self.endpoint.close()
        self.peer.close()


def _run(coro):
    return asyncio.run(coro)


def test_dropped_setpoint_still_releases_the_lockstep_instant():
    async def body():
        rig = _Rig("link_loss@0+1:direction=in")
        await rig.open()
        rig.step(10_000)
        rig.send_setpoint(10)
        await rig.settle()
        assert rig.vehicle.applied == [] and rig.vehicle.withheld == [10]
        rig.step(1_000_000)  # the fault is over: setpoints reach the vehicle again
        rig.send_setpoint(1000)
        await rig.settle()
        assert rig.vehicle.applied == [1000]
        rig.close()

    _run(body())


def test_delayed_setpoint_releases_now_and_applies_later_on_the_plant_clock():
    async def body():
        rig = _Rig("latency@0+1:direction=in,delay_ms=30")
        await rig.open()
        rig.step(20_000)
        rig.send_setpoint(20)
        await rig.settle()
        assert rig.vehicle.withheld == [20] and rig.vehicle.applied == []
        rig.step(49_000)
        assert rig.vehicle.applied == []
        rig.step(50_000)  # 20 ms + 30 ms of plant time, however long the wall took
        assert rig.vehicle.applied == [20]
        rig.close()

    _run(body())


def test_outbound_link_loss_spares_the_tick_markers():
    async def body():
        rig = _Rig("link_loss@0+1:direction=out")
        await rig.open()
        rig.send_setpoint(0)  # the endpoint answers whoever writes to it
        await rig.settle()
        for t in range(0, 200_000, 10_000):
            rig.step(t)
            rig.endpoint.send_tick_marker(t)
        await rig.settle()
        kinds = [m.get_type() for m in rig.received()]
        assert kinds and set(kinds) == {"SYSTEM_TIME"}, set(kinds)
        assert len(kinds) == 20
        rig.step(1_000_000)
        rig.step(1_100_000)
        await rig.settle()
        assert {"ATTITUDE", "LOCAL_POSITION_NED"} <= {m.get_type() for m in rig.received()}
        rig.close()

    _run(body())


def test_outbound_duplicates_arrive_twice():
    async def body():
        rig = _Rig("duplicate@0+1:direction=out,dup_pct=100")
        await rig.open()
        rig.endpoint.status_text("hello")
        await rig.settle()
        texts = [m.text for m in rig.received() if m.get_type() == "STATUSTEXT"]
        assert texts == ["hello", "hello"]
        rig.close()

    _run(body())


def test_sensor_dropout_stops_its_messages_and_clears_its_health_bits():
    async def body():
        rig = _Rig("sensor_dropout@0.1+0.2:sensor=mocap")
        await rig.open()
        rig.send_setpoint(0)
        await rig.settle()

        def window(t0: int, t1: int) -> list:
            for t in range(t0, t1, 10_000):
                rig.step(t)
            return rig.received()

        before = window(0, 100_000)
        during = window(100_000, 300_000)
        after = window(300_000, 500_000)
        await rig.settle()
        after += rig.received()
        lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        assert any(m.get_msgId() == lpn for m in before) and any(m.get_msgId() == lpn for m in after)
        assert not any(m.get_msgId() in DROPOUT_MESSAGES["mocap"] for m in during)
        health = [m.onboard_control_sensors_health for m in during if m.get_type() == "SYS_STATUS"]
        assert health and all(not h & HEALTH_BITS["mocap"] for h in health)
        assert all(h & HEALTH_BITS["imu"] == HEALTH_BITS["imu"] for h in health)
        assert all(m.onboard_control_sensors_health & HEALTH_BITS["mocap"]
                   for m in after if m.get_type() == "SYS_STATUS")
        rig.close()

    _run(body())


# ---- sensor filters on a real SensorSuite ----------------------------------------------------------------------
class _Truth:
    def __init__(self, t_s: float) -> None:
        self.pos_ned_m = np.array([0.1 * t_s, 0.0, -1.0])
        self.vel_ned_mps = np.array([0.1, 0.0, 0.0])
        self.q_frd_ned = np.array([1.0, 0.0, 0.0, 0.0])
        self.omega_frd_radps = np.zeros(3)


def _sensor_rig(*specs: str):
    cfg = plant_config_from_mapping({"faults": list(specs), "sensors": {"noise_scale": 0.0}})
    inj = FaultInjector(cfg.faults, n_rotors=4, seed=5, sensors_cfg=cfg.sensors)
    sensors = inj.wrap_sensors(SensorSuite(cfg.sensors, seed=5))

    def run_to(t_end_s: float, t_s: float = 0.0, dt: float = 0.01):
        out = []
        while t_s < t_end_s - 1e-9:
            t_s = round(t_s + dt, 6)
            inj.update(round(t_s * 1e6), offboard=True)
            sensors.update(t_s, _Truth(t_s), np.array([0.0, 0.0, -9.80665]))
            out.append((t_s, sensors.latest("mocap", t_s), sensors.latest("imu", t_s)))
        return out

    return inj, sensors, run_to


def test_dropout_holds_the_last_sample_then_resumes():
    _, _, run_to = _sensor_rig("sensor_dropout@0.5+0.3:sensor=mocap,after=boot")
    rows = run_to(1.2)
    during = [m for t, m, _ in rows if 0.5 <= t < 0.8]
    assert len({m.seq for m in during}) == 1 and during[0].t_sample_s < 0.5
    after = [m for t, m, _ in rows if t >= 0.85]
    assert after[-1].t_sample_s > 1.1
    imu = [i for t, _, i in rows if 0.5 <= t < 0.8]
    assert len({i.seq for i in imu}) > 20  # other sensors untouched


def test_bias_step_applies_during_the_fault_only():
    _, _, run_to = _sensor_rig("sensor_bias@0.5+0.5:sensor=mocap,bias=0.2/0/-0.1,after=boot",
                               "sensor_bias@0.5+0.5:sensor=imu,channel=accel,bias=0/0.3/0,after=boot")
    rows = run_to(1.5)
    for t, m, i in rows[5:]:
        truth = _Truth(m.t_sample_s).pos_ned_m
        inside = 0.5 <= m.t_sample_s < 1.0
        expected = truth + (np.array([0.2, 0.0, -0.1]) if inside else 0.0)
        if abs(m.t_sample_s - 0.5) > 0.011 and abs(m.t_sample_s - 1.0) > 0.011:  # samples taken at the edges
            assert m.values["pos_ned_m"] == pytest.approx(expected, abs=1e-9), (t, m.t_sample_s)
        if 0.6 < t < 0.95:
            assert i.values["accel_frd_mps2"][1] == pytest.approx(0.3, abs=1e-9)
    assert rows[-1][2].values["accel_frd_mps2"][1] == pytest.approx(0.0, abs=1e-9)


def test_outliers_have_the_magnitude_and_share_asked_for():
    inj, sensors, run_to = _sensor_rig("sensor_outliers@0+20:sensor=mocap,prob_pct=10,magnitude=0.5")
    rows = run_to(20.0)
    off = [np.linalg.norm(m.values["pos_ned_m"] - _Truth(m.t_sample_s).pos_ned_m) for t, m, _ in rows[10:]]
    off = np.array(off)
    outliers = off > 1e-6
    assert np.allclose(off[outliers], 0.5) and outliers.mean() == pytest.approx(0.10, abs=0.03)
    again = sensors.latest("mocap", rows[-1][0])
    assert np.array_equal(again.values["pos_ned_m"], rows[-1][1].values["pos_ned_m"])  # same sample, same outlier
    assert inj.stats()["outliers_applied"] > 0


def test_sensor_faults_refuse_a_disabled_sensor():
    cfg = plant_config_from_mapping({"faults": ["sensor_dropout@0+1:sensor=flow"],
                                     "sensors": {"flow": {"enabled": False}}})
    inj = FaultInjector(cfg.faults, n_rotors=4, seed=0, sensors_cfg=cfg.sensors)
    with pytest.raises(ValueError, match="#0 sensor_dropout: sensor flow is disabled"):
        inj.wrap_sensors(SensorSuite(cfg.sensors, seed=0))


def test_no_faults_wraps_nothing():
    cfg = plant_config_from_mapping({})
    inj = FaultInjector([], n_rotors=4, seed=0, sensors_cfg=SensorsConfig())
    suite = SensorSuite(cfg.sensors, seed=0)
    assert inj.wrap_sensors(suite) is suite and inj.wrap_wind("wind") == "wind" and not inj.enabled
    cmd = np.array([0.5, 0.5, 0.5, 0.5])
    assert inj.motors(cmd) is cmd and inj.attitude_mode() == RUN


# ---- wind, motors, attitude loop -----------------------------------------------------------------------------
class _CalmWind:
    def velocity_ned_mps(self, t_s: float) -> np.ndarray:
        return np.array([1.0, 0.0, 0.0])


@pytest.mark.parametrize(("shape", "mid", "quarter"), [("one_minus_cosine", 1.0, 0.5), ("triangle", 1.0, 0.5),
                                                       ("step", 1.0, 1.0)])
def test_gust_pulse_shape(shape, mid, quarter):
    s = Schedule([_f(f"wind_gust@1+2:peak_mps=4,direction_ned=0/2/0,shape={shape},after=boot")])
    wind = GustWind(_CalmWind(), s.of_kind("wind_gust"))
    assert wind.velocity_ned_mps(0.99) == pytest.approx([1.0, 0.0, 0.0])
    assert wind.velocity_ned_mps(2.0) == pytest.approx([1.0, 4.0 * mid, 0.0])
    assert wind.velocity_ned_mps(1.5) == pytest.approx([1.0, 4.0 * quarter, 0.0], abs=1e-9)
    assert wind.velocity_ned_mps(3.0) == pytest.approx([1.0, 0.0, 0.0])


def test_weak_motor_loses_the_asked_share_of_thrust_in_the_real_dynamics():
    airframe = load_airframe("default_quad")
    cfg = plant_config_from_mapping({"faults": ["weak_motor@0+1:rotor=2,thrust_loss_pct=36,after=boot"]})
    inj = FaultInjector(cfg.faults, n_rotors=airframe.n_rotors, seed=0, sensors_cfg=cfg.sensors)
    inj.update(0, offboard=False)
    cmd = np.full(airframe.n_rotors, 0.7)
    healthy, weak = Multirotor(airframe), Multirotor(airframe)
    for _ in range(50):  # 0.5 s: the first-order motors settle
        healthy.step(cmd, 0.01)
        weak.step(inj.motors(cmd), 0.01)
    ratio = weak.rotor_thrust_n / healthy.rotor_thrust_n
    assert ratio[2] == pytest.approx(0.64, rel=1e-3)
    assert np.delete(ratio, 2) == pytest.approx(1.0)
    inj.update(1_000_000, offboard=False)
    assert inj.motors(cmd) is cmd


def test_stuck_and_slow_attitude_loop_modes():
    cfg = plant_config_from_mapping({"faults": ["attitude_stuck@0+0.1:after=boot",
                                                "attitude_slow@0.2+0.1:divisor=4,after=boot"]})
    inj = FaultInjector(cfg.faults, n_rotors=4, seed=0, sensors_cfg=cfg.sensors)
    modes = []
    for tick in range(40):
        inj.update(tick * 10_000, offboard=False)
        modes.append(inj.attitude_mode())
    assert modes[:10] == [SKIP] * 10 and modes[10:20] == [RUN] * 10
    assert modes[20:30] == [RUN, SKIP, SKIP, SKIP] * 2 + [RUN, SKIP] and modes[30:] == [RUN] * 10


def test_fault_texts_for_events_and_statustext():
    cfg = plant_config_from_mapping({"faults": ["link_loss@1+0.5:link=gcs"]})
    inj = FaultInjector(cfg.faults, n_rotors=4, seed=0, sensors_cfg=cfg.sensors)
    assert inj.update(0, offboard=False) == [] and inj.schedule.offboard_us is None
    assert inj.update(2_000_000, offboard=True) == []
    assert inj.update(3_000_000, offboard=True) == ["fault on: #0 link_loss@1+0.5:link=gcs,direction=both"]
    assert inj.stats()["active"] == ["#0 link_loss@1+0.5:link=gcs,direction=both"]
    assert inj.update(3_500_000, offboard=True) == ["fault off: #0 link_loss@1+0.5:link=gcs,direction=both"]
    assert inj.stats()["windows_s"] == {"#0 link_loss@1+0.5:link=gcs,direction=both": [3.0, 3.5]}
