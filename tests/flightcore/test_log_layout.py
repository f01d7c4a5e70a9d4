"""The run-log layout: Foxglove's types where its panels draw, titled JSON Schemas for the rest, REP-103/105
frames in ENU, message stamps equal to log time, metadata and attachments; checked by our reader and by an
independent one (tests/mcap_reader: @mcap/core, protobufjs and Foxglove's published JSON Schemas)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flightcore import foxglove as fx
from flightcore.frames import enu_to_ned
from flightcore.runlog import RunLog
from mpcflight.logread import inspect, read_attachments, read_messages
from tests.mpcflight.test_log_synth import Flight, Reference, Truth, write_flight

READER = Path(__file__).resolve().parents[1] / "mcap_reader"


def independent_reader(*paths: Path, allow_unfinished: bool = False) -> list[dict]:
    """Run tests/mcap_reader/check.mjs; in CI a missing reader is a failure, elsewhere a skip."""
    node = shutil.which("node")
    if node is None or not (READER / "node_modules" / "@mcap" / "core").is_dir():
        if os.environ.get("CI"):
            pytest.fail("the independent MCAP reader is not installed (make test runs npm ci in tests/mcap_reader)")
        pytest.skip("tests/mcap_reader/node_modules missing: run `make test` (npm ci) to check with @mcap/core")
    args = [node, str(READER / "check.mjs"), *(["--allow-unfinished"] if allow_unfinished else []), *map(str, paths)]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    reports = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    return reports


def _flight(duration_s: float = 3.0) -> Flight:
    yaw = 0.7  # ENU yaw: the body's forward axis points 40 deg north of east

    def truth(t: float) -> Truth:
        return Truth(np.array([1.0 + 0.1 * t, -2.0, 1.5]), np.array([0.1, 0.0, 0.0]), yaw_rad=yaw)

    def ref(t: float) -> Reference:
        return Reference(np.array([1.0 + 0.1 * t, -2.0, 1.5]), np.array([0.1, 0.0, 0.0]), "track")

    return Flight(duration_s, truth=truth, reference=ref)


def test_foxglove_types_frames_and_stamps(tmp_path: Path) -> None:
    log = write_flight(tmp_path, _flight())
    info = inspect(log)
    schema = {t: i.schema_name for t, i in info.topics.items()}
    assert schema["/plant/tf"] == schema["/companion/tf"] == "foxglove.FrameTransforms"
    assert schema["/companion/estimate_pose"] == schema["/companion/reference_pose"] == "foxglove.PoseInFrame"
    assert schema["/companion/reference_path"] == schema["/companion/prediction"] == "foxglove.SceneUpdate"
    assert schema["/plant/events"] == schema["/companion/events"] == "foxglove.Log"
    assert all(info.topics[t].message_encoding == "protobuf" for t, s in schema.items() if s.startswith("foxglove."))
    json_topics = [t for t, i in info.topics.items() if i.message_encoding == "json"]
    assert all(info.topics[t].schema_encoding == "jsonschema" and schema[t] for t in json_topics)
    assert schema["mavlink/LOCAL_POSITION_NED"] == "mavlink.LOCAL_POSITION_NED"
    assert schema["/plant/truth"] == "mpcflight.plant.Truth"

    truth = {m.log_time_ns: m.data for m in read_messages(log, {"/plant/truth"})}
    for m in read_messages(log, {"/plant/tf", "/companion/tf", "/companion/estimate_pose"}):
        stamped = m.data["transforms"][0] if "transforms" in m.data else m.data
        ts = stamped["timestamp"]
        assert ts["sec"] * 1_000_000_000 + ts["nsec"] == m.log_time_ns  # message stamp = log time
        if m.topic == "/plant/tf":
            tf = m.data["transforms"][0]
            assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "base_link")
            tr = tf["translation"]
            assert enu_to_ned(np.array([tr["x"], tr["y"], tr["z"]])) == pytest.approx(truth[m.log_time_ns]["pos_ned_m"])
            q = tf["rotation"]
            forward_enu = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).apply([1.0, 0.0, 0.0])
            assert forward_enu == pytest.approx([np.cos(0.7), np.sin(0.7), 0.0], abs=1e-9)  # FLU x in ENU
            left_enu = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).apply([0.0, 1.0, 0.0])
            assert left_enu == pytest.approx([-np.sin(0.7), np.cos(0.7), 0.0], abs=1e-9)
        elif m.topic == "/companion/tf":
            assert m.data["transforms"][0]["child_frame_id"] == fx.ESTIMATE_FRAME

    paths = list(read_messages(log, {"/companion/reference_path"}))
    times = np.array([p.log_time_ns for p in paths]) * 1e-9
    assert len(paths) >= 3 and np.all(np.diff(times) <= 1.0 + 1e-9)  # republished about once a second
    line = paths[0].data["entities"][0]["lines"][0]
    assert len(line["points"]) >= 2 and paths[0].data["entities"][0]["frame_id"] == "world"
    pred = next(iter(read_messages(log, {"/companion/prediction"}))).data["entities"][0]["lines"][0]["points"]
    assert len(pred) == 71

    events = list(read_messages(log, {"/companion/events"}))
    assert events[0].data["name"] == "companion.land" and events[0].data["level"] == 2

    run = info.metadata["run"]
    assert {"mission", "controller", "seed", "version"} <= set(run)
    assert info.metadata["companion_software"]["foxglove-sdk"] and "vehicle_model" in info.metadata
    assert {"mission.yaml", "vehicle_model.json"} <= set(info.attachments)
    assert read_attachments(log, {"mission.yaml"})["mission.yaml"] == b"name: synthetic\n"
    assert json.loads(read_attachments(log)["vehicle_model.json"])["name"] == "default_quad"


def test_foxglove_codec_refuses_foreign_objects(tmp_path: Path) -> None:
    with RunLog(tmp_path / "x.mcap") as log:
        log.register("/tf", fx.FoxgloveCodec(fx.fm.FrameTransforms))
        with pytest.raises(TypeError, match=r"foxglove\.FrameTransforms channel: expected a FrameTransforms"):
            log.log("/tf", 0, {"transforms": []})
    assert fx.log_level(5).name == "Unknown" and fx.log_level(35).name == "Warning"


def test_independent_reader_accepts_the_logs_and_foxglove_schemas_decode_them(tmp_path: Path) -> None:
    merged = write_flight(tmp_path / "run", _flight(2.0))
    plant, comp = write_flight(tmp_path / "parts", _flight(2.0), merge=False)
    reports = independent_reader(merged, plant, comp)
    for r in reports:
        assert r["complete"] and r["errors"] == [] and r["indexed"] == r["messages"]
        assert r["foxglove"] > 0 and r["json"] > 0
    assert reports[0]["mergedOrder"]  # the merged log is in log-time order
    assert reports[0]["messages"] == reports[1]["messages"] + reports[2]["messages"]


def test_independent_reader_reads_a_cut_file_up_to_the_cut(tmp_path: Path) -> None:
    plant, _ = write_flight(tmp_path, _flight(3.0), merge=False)
    data = plant.read_bytes()
    plant.write_bytes(data[: len(data) * 2 // 3])
    [report] = independent_reader(plant, allow_unfinished=True)
    assert not report["complete"] and report["errors"] == [] and report["messages"] > 0


def test_the_shipped_foxglove_layout_names_only_what_the_logs_hold(tmp_path: Path) -> None:
    import re

    layout = json.loads((Path(__file__).resolve().parents[2] / "foxglove" / "mpcflight.json").read_text())
    info = inspect(write_flight(tmp_path, _flight(2.0)))
    panels = layout["configById"]
    assert {p.split("!")[0] for p in panels} >= {"3D", "Plot", "StateTransitions"}
    for topic in panels["3D!vehicle"]["topics"]:
        assert topic in info.topics, topic
    first = next(iter(read_messages(tmp_path / "run.mcap", {"/plant/tf"}))).data
    for panel in panels.values():
        for p in panel.get("paths", []):
            topic, _, field_path = p["value"].partition(".")
            assert topic in info.topics, p["value"]
            head = re.split(r"[.\[]", field_path)[0]
            if topic == "/plant/tf":
                assert head in first
            else:
                schema = next(m.schema_name for m in read_messages(tmp_path / "run.mcap", {topic}))
                assert schema.startswith("mpcflight.") or schema.startswith("foxglove.")
                assert head in next(iter(read_messages(tmp_path / "run.mcap", {topic}))).data, p["value"]
    assert panels["RosOut!events"]["topicToRender"] in info.topics
