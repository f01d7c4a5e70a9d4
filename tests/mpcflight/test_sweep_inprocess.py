"""The sweep's in-process flight: plant and companion as two tasks on one event loop, over real loopback UDP.

It must give what ``fly``'s two processes give for the same seeds (the numbers a sweep records), also when the
same process has flown other runs before (a persistent sweep worker), and refuse what it cannot do.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.mission.schema import load_mission
from mpcflight.fly import FlyOptions, fly, fly_in_process

ROOT = Path(__file__).resolve().parents[2]
BASE = ROOT / "sweeps" / "missions" / "lissajous_table1.yaml"


def _mission(tmp_path: Path, name: str, rate_hz: int, horizon: int, **changes) -> Path:
    data = yaml.safe_load(BASE.read_text())
    data["controller"].update(rate_hz=rate_hz, horizon_steps=horizon)
    data["trajectory"]["duration_s"] = 1.5
    data.update(name=name, start_hold_s=0.3, **changes)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _numbers(result) -> tuple:
    s = result.summary
    assert result.returncode == 0 and s is not None and s.track is not None, result
    return (s.track.rmse_m, s.track.max_m, s.track.count, s.control_ticks, s.solve.count,
            dict(s.fallbacks), s.estimate.rmse_m)  # (deadline misses are wall time: not compared)


@pytest.mark.slow
def test_in_process_flight_matches_two_process_fly_also_after_other_runs(tmp_path, capfd):
    a, b = _mission(tmp_path, "a", 60, 20), _mission(tmp_path, "b", 20, 40, seed=5)
    fly_a = fly(load_mission(a), a, FlyOptions(log_dir=tmp_path / "two", progress=False))
    first = fly_in_process(load_mission(a), a, FlyOptions(log_dir=tmp_path / "one", progress=False))
    other = fly_in_process(load_mission(b), b, FlyOptions(log_dir=tmp_path / "one", progress=False))
    again = fly_in_process(load_mission(a), a, FlyOptions(log_dir=tmp_path / "one", progress=False))
    assert _numbers(first) == _numbers(fly_a)
    assert _numbers(again) == _numbers(fly_a)
    assert _numbers(other) != _numbers(fly_a)
    for result in (first, other, again):  # each run its own complete log, both sides in it, parts cleaned up
        assert result.log_path.parent == tmp_path / "one" and result.summary.log_complete
        assert {p.name.split("-")[0] for p in result.log_path.parent.glob("*.mcap")} == {"a", "b"}
    assert not any((tmp_path / "one" / ".parts").iterdir())
    out = capfd.readouterr()
    assert "companion: mission complete" in out.err and "Flight summary" in out.out


def test_in_process_flight_reports_bad_plant_conditions_without_flying(tmp_path, capfd):
    path = _mission(tmp_path, "bad", 20, 20, plant={"airframe": "default_quad", "mismatch": {"mass_scale": -1}})
    result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path, progress=False))
    assert (result.returncode, result.log_path, result.summary) == (2, None, None)
    err = capfd.readouterr().err
    assert f"{path}: plant" in err and "mismatch.mass_scale" in err, err


def test_in_process_flight_is_lockstep_only(tmp_path):
    path = _mission(tmp_path, "rt", 20, 20)
    with pytest.raises(ValueError, match="lockstep only"):
        fly_in_process(load_mission(path), path, FlyOptions(realtime=True, log_dir=tmp_path, progress=False))


def test_mission_stream_rates_reach_the_autopilot(tmp_path):
    """The companion stops the high-rate streams nothing reads; a mission's ``stream_rates_hz`` turns one back on
    (here the IMU at 20 Hz, to have it in the log) and stops another (SYS_STATUS), over the plant's real link."""
    from mpcflight.logread import inspect

    default = _mission(tmp_path, "default_streams", 20, 20)
    custom = _mission(tmp_path, "custom_streams", 20, 20, stream_rates_hz={"HIGHRES_IMU": 20.0, "SYS_STATUS": 0})
    counts = {}
    for path in (default, custom):
        result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path / "logs", progress=False))
        assert result.returncode == 0, result
        topics = inspect(result.log_path).topics
        counts[path.stem] = {name: topics[f"mavlink/{name}"].message_count if f"mavlink/{name}" in topics else 0
                             for name in ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "ATTITUDE", "SYS_STATUS")}
    flown_s = counts["default_streams"]["ATTITUDE"] / 50.0  # ATTITUDE streams at 50 Hz in both flights
    assert counts["default_streams"]["HIGHRES_IMU"] < 0.5 * flown_s  # only what came before the request landed
    assert counts["default_streams"]["ATTITUDE_QUATERNION"] < 0.5 * flown_s
    assert counts["default_streams"]["SYS_STATUS"] > 1.0 * flown_s
    assert 15.0 * flown_s < counts["custom_streams"]["HIGHRES_IMU"] < 25.0 * flown_s
    assert counts["custom_streams"]["SYS_STATUS"] < 0.5 * flown_s


@pytest.mark.parametrize(("rates", "needle"), [({"NOT_A_MESSAGE": 1.0}, "not a MAVLink message"),
                                               ({"HIGHRES_IMU": -1.0}, "must be >= 0")])
def test_mission_stream_rates_validated(tmp_path, rates, needle):
    from companion.mission.schema import MissionError

    path = _mission(tmp_path, "bad_streams", 20, 20, stream_rates_hz=rates)
    with pytest.raises(MissionError, match=needle):
        load_mission(path)


@pytest.mark.parametrize("side", ["companion", "plant"])
def test_in_process_flight_flies_again_when_a_picked_port_is_taken(tmp_path, capfd, monkeypatch, side):
    """Another process binds the port picked for one side before that side's socket does: the flight is flown
    again on new ports, with the same numbers as a flight that never met the race."""
    import socket

    import mpcflight.fly as fly_module

    path = _mission(tmp_path, f"clash_{side}", 20, 20)
    clean = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path / "clean", progress=False))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))  # the other process's socket, on the port this flight was given
        taken = holder.getsockname()[1]
        real = fly_module.free_udp_port
        picks = iter([taken, real()] if side == "companion" else [real(), taken])  # (client port, plant port)
        monkeypatch.setattr(fly_module, "free_udp_port", lambda: next(picks, None) or real())
        result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path / "raced", progress=False))
    err = capfd.readouterr().err
    assert f"fly: [Errno 98] {side}:" in err and "flying again on new ports" in err, err
    assert _numbers(result) == _numbers(clean)
    assert result.summary.log_complete


def test_in_process_flight_gives_up_after_three_taken_ports(tmp_path, capfd, monkeypatch):
    import socket

    import mpcflight.fly as fly_module

    path = _mission(tmp_path, "clash_always", 20, 20)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        taken = holder.getsockname()[1]
        monkeypatch.setattr(fly_module, "free_udp_port", lambda: taken)  # every pick: the held port
        result = fly_in_process(load_mission(path), path, FlyOptions(log_dir=tmp_path, progress=False))
    err = capfd.readouterr().err
    assert result.returncode != 0
    assert err.count("flying again on new ports") == 2 and "(3 attempts, each on new ports)" in err, err
