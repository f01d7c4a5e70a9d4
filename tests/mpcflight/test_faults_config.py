"""The ``faults:`` schema of the plant conditions: mapping and ``KIND@START+DURATION:k=v`` forms, clear errors
naming the fault and the field, merged from the command line (`python -m plant --fault`, `mpcflight fly --fault`)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from companion.mission.schema import load_mission
from mpcflight.commands.fly import with_faults
from plant.cli import build_parser, resolve_config
from plant.config import PlantConfigError, load_plant_config, plant_config_from_mapping
from plant.faults.config import KINDS, FaultSpecError, parse_fault_spec, validate_fault
from tests.plant_harness import REPO


def _faults(*items):
    return plant_config_from_mapping({"faults": list(items)}).faults


def _error(*items) -> str:
    with pytest.raises(PlantConfigError) as exc:
        plant_config_from_mapping({"faults": list(items)})
    return str(exc.value)


def test_spec_string_and_mapping_are_the_same_fault():
    (a,) = _faults("packet_loss@2+3:loss_pct=30,burst_len=4,link=offboard")
    (b,) = _faults({"kind": "packet_loss", "start_s": 2, "duration_s": 3, "loss_pct": 30, "burst_len": 4,
                    "link": "offboard"})
    assert a == b
    assert (a.after, a.direction, a.link) == ("offboard", "both", "offboard")


def test_vectors_and_defaults():
    gust, bias = _faults("wind_gust@1+2:peak_mps=3,direction_ned=0/1/0,after=boot",
                         "sensor_bias@0.5+1:sensor=imu,channel=gyro,bias=[0.1, 0, 0]")
    assert gust.direction_ned == (0.0, 1.0, 0.0) and gust.shape == "one_minus_cosine" and gust.after == "boot"
    assert bias.bias == (0.1, 0.0, 0.0) and bias.channel == "gyro"


def test_round_trip_through_a_conditions_file(tmp_path):
    cfg = plant_config_from_mapping({"faults": ["latency@1+2:delay_ms=40,jitter_ms=10", "attitude_slow@3+1:divisor=4"]})
    path = tmp_path / "conditions.yaml"
    path.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    assert load_plant_config(path) == cfg


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_has_a_minimal_valid_spec(kind):
    extra = {"packet_loss": "loss_pct=10", "duplicate": "dup_pct=10", "reorder": "reorder_pct=10",
             "sensor_dropout": "sensor=mocap", "sensor_bias": "sensor=mocap,bias=0.1/0/0",
             "sensor_outliers": "sensor=flow,prob_pct=5,magnitude=1", "wind_gust": "peak_mps=2",
             "weak_motor": "rotor=1,thrust_loss_pct=25", "attitude_slow": "divisor=3"}.get(kind)
    fault = validate_fault(f"{kind}@1+2" + (f":{extra}" if extra else ""))
    assert fault.kind == kind and (fault.start_s, fault.duration_s) == (1.0, 2.0)
    assert fault.label().startswith(f"{kind}@1+2")


@pytest.mark.parametrize(("item", "expected"), [
    ("packet_loss@2+3", "#0 'packet_loss@2+3': loss_pct: required field missing"),
    ("packet_loss@2+3:loss_pct=300", "loss_pct: must be <= 100, got 300"),
    ("latency@1+0", "duration_s: must be > 0, got '0'"),
    ("latency@-1+2", "start_s: must be >= 0, got '-1'"),
    ("latency@1+2:delay=3", "delay: unknown field 'delay' (did you mean 'delay_ms'?)"),
    ("latency@1+2:delay_ms=nan", "delay_ms"),
    ("link_loss@1+2:link=radio", "link: must be one of both, offboard, gcs, got 'radio'"),
    ("link_loss@1", "expected KIND@START+DURATION"),
    ("link_loss@1+2:oops", "'oops' is not key=value"),
    ("meteor@1+2", "kind: unknown kind 'meteor'; known kinds: attitude_slow, attitude_stuck, duplicate"),
    ("sensor_bias@1+1:sensor=imu,bias=1/2/3", "channel: the imu has channels gyro and accel"),
    ("sensor_bias@1+1:sensor=mocap,channel=gyro,bias=1/2/3", "channel: mocap has one channel (main)"),
    ("sensor_bias@1+1:sensor=mocap,bias=1/2", "bias: need three numbers"),
    ("sensor_dropout@1+1:sensor=baro", "sensor: must be one of mocap, flow, attitude, imu, got 'baro'"),
    ("wind_gust@1+1:peak_mps=2,direction_ned=0/0/0", "direction_ned: must not be the zero vector"),
    ("weak_motor@1+1:rotor=1", "thrust_loss_pct: required field missing"),
    ("attitude_slow@1+1:divisor=1", "divisor: must be >= 2, got 1"),
    ({"start_s": 1, "duration_s": 1}, "missing 'kind' (one of: attitude_slow, attitude_stuck"),
])
def test_errors_name_the_fault_and_the_field(item, expected):
    text = _error(item)
    assert text.startswith("plant conditions: faults: #0 ")
    assert expected in text, text


def test_the_index_names_which_fault():
    assert "faults: #1 'duplicate@1+2': dup_pct: required field missing" in _error("latency@1+2:delay_ms=5",
                                                                                      "duplicate@1+2")


def test_faults_must_be_a_list():
    with pytest.raises(PlantConfigError, match="faults must be a list, got str"):
        plant_config_from_mapping({"faults": "link_loss@1+2"})


def test_parse_fault_spec_keeps_values_for_the_schema():
    assert parse_fault_spec("reorder@0+5:reorder_pct=20,delay_ms=30,link=gcs") == {
        "kind": "reorder", "start_s": "0", "duration_s": "5", "reorder_pct": 20, "delay_ms": 30, "link": "gcs"}
    with pytest.raises(FaultSpecError, match="expected KIND@START"):
        parse_fault_spec("reorder 0 5")


def test_plant_command_line_adds_to_the_conditions(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"seed": 3, "faults": ["link_loss@1+1"]}))
    args = build_parser().parse_args(["--conditions", str(path), "--fault", "duplicate@2+1:dup_pct=10",
                                      "--fault", "attitude_stuck@4+0.5"])
    cfg = resolve_config(args)
    assert [f.kind for f in cfg.faults] == ["link_loss", "duplicate", "attitude_stuck"] and cfg.seed == 3


def _plant_check(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plant", "--check", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=60)


def test_plant_check_judges_faults_against_the_airframe_and_sensors(tmp_path):
    ok = _plant_check("--fault", "weak_motor@1+2:rotor=3,thrust_loss_pct=30")
    assert ok.returncode == 0 and "1 fault(s)" in ok.stdout
    bad = _plant_check("--fault", "weak_motor@1+2:rotor=4,thrust_loss_pct=30")
    assert bad.returncode == 2
    assert "#0 weak_motor: rotor 4: the airframe has 4 rotors (0..3)" in bad.stderr
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"sensors": {"flow": {"enabled": False}}}))
    off = _plant_check("--conditions", str(path), "--fault", "sensor_dropout@1+1:sensor=flow")
    assert off.returncode == 2 and "sensor flow is disabled" in off.stderr


def test_fly_fault_goes_into_the_mission_plant_block():
    mission = load_mission(REPO / "missions" / "hover.yaml")
    out = with_faults(mission, ["link_loss@1+2"])
    assert out.plant["faults"] == ["link_loss@1+2"] and out.plant["seed"] == mission.plant["seed"]
    assert "faults" not in mission.plant  # the loaded mission is untouched
    assert with_faults(out, ["duplicate@1+1:dup_pct=5"]).plant["faults"] == ["link_loss@1+2", "duplicate@1+1:dup_pct=5"]


def test_fly_refuses_a_bad_fault_before_starting_anything(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mpcflight", "fly", str(REPO / "missions" / "hover.yaml"),
                           "--log-dir", str(tmp_path), "--no-progress", "--fault", "packet_loss@1+2:loss_pct=0"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 2
    assert "faults: #0 'packet_loss@1+2:loss_pct=0': loss_pct: must be > 0, got 0" in proc.stderr
    assert not list(tmp_path.glob("*.mcap"))
