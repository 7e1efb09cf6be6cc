"""Recordings Foxglove shows in 3D (issue 19, item 5), read back with the ``mcap`` reader.

A real console (TestClient: the lifespan's loop on the simulator, the recorder with its
extras) moves the arm to a setpoint; its run file is then read with
``mcap.reader.make_reader``: every message of every channel validates against the schema
recorded for its channel (``jsonschema``), the schemas are Foxglove's own, the ``/tf``
tree composed from ``world`` to ``ee`` is the controller's pinocchio FK of the same
snapshot's ``q_rad`` (and its ``p_ee_world_m``), the joint states carry the joint names,
the URDF, tank and hardware files are attached byte for byte, the metadata names the
version, mode and gains. The same holds of an alarm dump, and the recorder's extras do
their work on its writer thread, never the caller's.
"""

from __future__ import annotations

import importlib.metadata
import json
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from fastapi.testclient import TestClient
from mcap.reader import make_reader

from controller.model import DEFAULT_URDF_PATH, JOINT_NAMES, ArmModel
from controller.tank import DEFAULT_TANK_PATH, load_tank
from hardware.config import DEFAULT_HARDWARE_PATH
from server.app import create_app, recording_extras
from server.foxglove_view import (
    JOINTS_TOPIC,
    ROBOT_DESCRIPTION_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    WORLD_FRAME,
    FoxgloveRecording,
    FoxgloveView,
    compose,
    foxglove_schema,
)
from server.recorder import STATE_TOPIC, Recorder
from server.settings import Settings

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
FOXGLOVE_NAMES = {
    TF_TOPIC: "foxglove.FrameTransforms",
    JOINTS_TOPIC: "foxglove.JointStates",
    SCENE_TOPIC: "foxglove.SceneUpdate",
}


@pytest.fixture(scope="module")
def run_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data_dir = tmp_path_factory.mktemp("data")
    settings = Settings(
        data_dir=data_dir,
        token=TOKEN,
        record=True,
        scene=False,
        allowed_hosts=["testserver"],
        overrun_limit=50,
        planner=False,
    )
    with TestClient(create_app(settings)) as client:
        r = client.post("/api/lease", json={"holder": "test"}, headers=AUTH)
        headers = {**AUTH, "X-Lease": r.json()["lease_id"]}
        r = client.post(
            "/api/setpoint", json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}, headers=headers
        )
        assert r.status_code in (200, 202), r.text
        t0 = time.monotonic()
        q0 = client.get("/api/state").json()["q_rad"]
        while time.monotonic() - t0 < 30:  # until the arm has moved (or 30 s)
            client.post("/api/lease/heartbeat", headers=headers)
            q = client.get("/api/state").json()["q_rad"]
            if q and q0 and float(np.max(np.abs(np.subtract(q, q0)))) > 0.05:
                time.sleep(1.0)
                break
            time.sleep(0.2)
    (path,) = sorted((data_dir / "recordings").glob("run-*.mcap"))
    return path


def _read(path: Path) -> dict[str, Any]:
    """Everything in a closed MCAP file, by the mcap package's seeking reader."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "no summary: the file was not closed"
        messages: dict[str, list[tuple[int, int, dict[str, Any]]]] = {}
        schemas: dict[str, tuple[str, str, dict[str, Any]]] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and channel.message_encoding == "json"
            if channel.topic not in schemas:
                schemas[channel.topic] = (
                    schema.name,
                    schema.encoding,
                    json.loads(schema.data),
                )
            messages.setdefault(channel.topic, []).append(
                (message.log_time, message.sequence, json.loads(message.data))
            )
        attachments = {a.name: (a.media_type, a.data) for a in reader.iter_attachments()}
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return {
        "messages": messages,
        "schemas": schemas,
        "attachments": attachments,
        "metadata": metadata,
    }


def test_every_message_validates_against_its_channels_schema(run_file: Path) -> None:
    rec = _read(run_file)
    assert {STATE_TOPIC, TF_TOPIC, JOINTS_TOPIC, SCENE_TOPIC, ROBOT_DESCRIPTION_TOPIC} <= set(
        rec["messages"]
    )
    for topic, (name, encoding, schema) in rec["schemas"].items():
        assert encoding == "jsonschema"
        if topic in FOXGLOVE_NAMES:
            # Foxglove's own schema, under the name its 3D panel recognises.
            assert name == FOXGLOVE_NAMES[topic]
            assert schema == foxglove_schema(name.removeprefix("foxglove."))
        validator = jsonschema.validators.validator_for(schema)(schema)
        validator.check_schema(schema)
        for _, _, data in rec["messages"][topic]:
            validator.validate(data)


def test_transforms_are_the_controllers_forward_kinematics(run_file: Path) -> None:
    rec = _read(run_file)
    states = {seq: data for _, seq, data in rec["messages"][STATE_TOPIC]}
    tfs = rec["messages"][TF_TOPIC]
    assert len(tfs) > 10
    tank = load_tank()
    moved = 0
    q_first = None
    for _, seq, data in tfs:
        frame = states[seq]
        q = np.array(frame["q_rad"])
        q_first = q if q_first is None else q_first
        moved = max(moved, float(np.max(np.abs(q - q_first))))
        arm = ArmModel.load(T_world_base=tank.T_world_base(frame["carriage_m"]))
        oMee = arm.forward(arm.create_data(), q)
        T = compose(data["transforms"], "ee")
        np.testing.assert_allclose(T.homogeneous, oMee.homogeneous, atol=1e-9)
        if frame["p_ee_world_m"] is not None:
            # The frame's tool point, rounded to 5 digits on the wire.
            np.testing.assert_allclose(T.translation, frame["p_ee_world_m"], atol=2e-5)
        roots = {t["parent_frame_id"] for t in data["transforms"]} - {
            t["child_frame_id"] for t in data["transforms"]
        }
        assert roots == {WORLD_FRAME}
    assert moved > 0.05, "the arm did not move: the test would not tell a frozen /tf"


def test_joint_states_name_the_joints(run_file: Path) -> None:
    rec = _read(run_file)
    states = {seq: data for _, seq, data in rec["messages"][STATE_TOPIC]}
    for _, seq, data in rec["messages"][JOINTS_TOPIC]:
        assert [j["name"] for j in data["joints"]] == list(JOINT_NAMES)
        np.testing.assert_allclose(
            [j["position"] for j in data["joints"]], states[seq]["q_rad"], atol=1e-12
        )


def test_scene_draws_links_in_their_frames_and_the_tank(run_file: Path) -> None:
    rec = _read(run_file)
    scenes = rec["messages"][SCENE_TOPIC]
    first_log_ns = min(t for msgs in rec["messages"].values() for t, _, _ in msgs)
    assert scenes[0][0] == first_log_ns  # at the file's start: a player shows it at once
    entities = {e["id"]: e for e in scenes[0][2]["entities"]}
    links = {e["frame_id"] for i, e in entities.items() if i.startswith("arm/")}
    assert {"base_link", "link1", "link2", "link3", "link4", "link5", "link6"} <= links
    assert all(e["frame_locked"] for e in entities.values())
    assert entities["tank/walls"]["frame_id"] == WORLD_FRAME
    assert len(entities["tank/walls"]["cubes"]) >= len(load_tank().walls)
    # Every frame a scene entity names is in the /tf tree.
    tf_frames = {WORLD_FRAME} | {
        t["child_frame_id"] for t in rec["messages"][TF_TOPIC][0][2]["transforms"]
    }
    assert {e["frame_id"] for e in entities.values()} <= tf_frames


def test_urdf_tank_and_hardware_files_are_attached_and_published(run_file: Path) -> None:
    rec = _read(run_file)
    att = rec["attachments"]
    assert att["robot.urdf"] == ("application/xml", DEFAULT_URDF_PATH.read_bytes())
    assert att["tank.toml"] == ("application/toml", DEFAULT_TANK_PATH.read_bytes())
    assert att["hardware.toml"] == ("application/toml", DEFAULT_HARDWARE_PATH.read_bytes())
    ((_, _, description),) = rec["messages"][ROBOT_DESCRIPTION_TOPIC]
    assert description["data"] == DEFAULT_URDF_PATH.read_text()
    assert rec["schemas"][ROBOT_DESCRIPTION_TOPIC][0] == "std_msgs/String"


def test_metadata_names_version_mode_and_gains(run_file: Path) -> None:
    meta = _read(run_file)["metadata"]
    assert meta["roboship"]["version"] == importlib.metadata.version("roboship")
    assert meta["roboship"]["mode"] == "improved"
    assert meta["roboship"]["backend"] == "sim"
    assert float(meta["roboship"]["period_s"]) == 0.01
    gains = {k: json.loads(v) for k, v in meta["gains"].items()}
    assert gains["mode"] == "improved"
    assert {"free", "compliant", "torque_limit_nm"} <= set(gains)
    assert len(gains["torque_limit_nm"]) == len(JOINT_NAMES)


class _ThreadSpy(FoxgloveRecording):
    """The console's extras, noting the thread each snapshot is turned into messages on."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.threads: set[str] = set()

    def per_snapshot(self, snapshot: dict[str, Any], t_ns: int) -> list[Any]:
        self.threads.add(threading.current_thread().name)
        return super().per_snapshot(snapshot, t_ns)


def _frame(seq: int, q: list[float]) -> dict[str, Any]:
    return {"t_s": seq * 0.01, "seq": seq, "q_rad": q, "dq_rad_s": [0.0] * 6, "carriage_m": None}


def test_alarm_dump_carries_the_same_and_the_work_is_on_the_writer_thread(
    tmp_path: Path,
) -> None:
    settings = Settings(data_dir=tmp_path, token=TOKEN)
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base(None))
    base = recording_extras(settings, tank, arm, settings.controller_gains())
    spy = _ThreadSpy(
        FoxgloveView(tank), metadata=base.metadata(), files=base.files, tf_period_s=0.0
    )
    rec = Recorder(tmp_path / "rec", extras=spy, flush_period_s=0.05)
    rec.start()
    for seq in range(50):
        rec.submit(_frame(seq, [0.01 * seq, -0.5, 0.7, 0.0, 0.3, 0.0]))
    rec.dump_alarm({"id": "7", "message": "test alarm", "severity": "critical"})
    t0 = time.monotonic()
    while not rec.dumps and time.monotonic() - t0 < 20:
        time.sleep(0.05)
    rec.stop()
    assert spy.threads == {"roboship-recorder"}
    (dump,) = rec.dumps
    got = _read(dump)
    assert len(got["messages"][TF_TOPIC]) == 50  # tf_period_s=0: one per snapshot
    assert set(got["attachments"]) == {"robot.urdf", "tank.toml", "hardware.toml"}
    assert got["metadata"]["roboship"]["mode"] == "improved"
    for topic, (_, _, schema) in got["schemas"].items():
        for _, _, data in got["messages"][topic]:
            jsonschema.validate(data, schema)
    assert not rec.errors


def test_extras_that_fail_never_cost_the_state(tmp_path: Path) -> None:
    class Broken(FoxgloveRecording):
        def per_snapshot(self, snapshot: dict[str, Any], t_ns: int) -> list[Any]:
            raise RuntimeError("boom")

    rec = Recorder(tmp_path, extras=Broken(FoxgloveView(load_tank())))
    rec.start()
    for seq in range(10):
        rec.submit(_frame(seq, [0.0] * 6))
    rec.stop()
    assert rec.path is not None
    got = _read(rec.path)
    assert len(got["messages"][STATE_TOPIC]) == 10
    assert TF_TOPIC not in got["messages"]
    assert rec.errors == 10
