"""``serve --foxglove PORT``: Foxglove's WebSocket server beside a real console (TestClient
runs the lifespan; the client speaks the Foxglove WebSocket protocol over real TCP, as the
Foxglove app does): the channels are advertised with Foxglove's schema names, a
subscription gets ``/tf`` messages that validate against the advertised schema and whose
tree is the console's FK (its ``p_ee_world_m``), and ``/robot_description`` carries the
URDF. A taken port is a clear error."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import time
from typing import Any

import jsonschema
import numpy as np
import pytest
from fastapi.testclient import TestClient
from websockets.sync.client import ClientConnection, connect

from controller.model import DEFAULT_URDF_PATH
from controller.tank import load_tank
from server.app import create_app
from server.foxglove_live import FoxgloveLive
from server.foxglove_view import FoxgloveView, compose
from server.settings import Settings
from tests.net import free_port

TOKEN = "test-token-0123456789"


def _until(ws: ClientConnection, op: str, timeout_s: float = 30.0) -> dict[str, Any]:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        msg = ws.recv(timeout=timeout_s)
        if isinstance(msg, str):
            data: dict[str, Any] = json.loads(msg)
            if data.get("op") == op:
                return data
    raise TimeoutError(op)


def _messages(
    ws: ClientConnection, want: dict[int, int], timeout_s: float = 30.0
) -> list[tuple[int, bytes]]:
    """Message Data frames (opcode 1: subscription id u32, log time u64, payload) until
    ``want[sub]`` of each subscription came."""
    out = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if all(sum(s == sub for s, _ in out) >= n for sub, n in want.items()):
            break
        msg = ws.recv(timeout=timeout_s)
        if isinstance(msg, bytes) and msg[0] == 1:
            (sub,) = struct.unpack_from("<I", msg, 1)
            out.append((sub, msg[13:]))
    return out


def test_foxglove_clients_see_the_arm(tmp_path: Any) -> None:
    port = free_port()
    settings = Settings(
        data_dir=tmp_path,
        token=TOKEN,
        record=False,
        scene=False,
        allowed_hosts=["testserver"],
        overrun_limit=50,
        foxglove_port=port,
    )
    with (
        TestClient(create_app(settings)) as client,
        connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws,  # type: ignore[list-item]
    ):
        assert ws.subprotocol == "foxglove.sdk.v1"
        advertised = {c["topic"]: c for c in _until(ws, "advertise")["channels"]}
        assert {t: c["schemaName"] for t, c in advertised.items()} == {
            "/tf": "foxglove.FrameTransforms",
            "/joint_states": "foxglove.JointStates",
            "/scene": "foxglove.SceneUpdate",
            "/robot_description": "std_msgs/String",
            "/state": "roboship.State",
        }
        assert {c["encoding"] for c in advertised.values()} == {"json"}
        ids = {"/tf": 1, "/robot_description": 2}
        ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": sub, "channelId": advertised[topic]["id"]}
                        for topic, sub in ids.items()
                    ],
                }
            )
        )
        # /robot_description comes every 2 s (the protocol has no latching).
        got = _messages(ws, {ids["/tf"]: 20, ids["/robot_description"]: 1})
        state = client.get("/api/state").json()
    tf_schema = json.loads(advertised["/tf"]["schema"])
    tfs = [json.loads(data) for sub, data in got if sub == ids["/tf"]]
    descriptions = [json.loads(data) for sub, data in got if sub == ids["/robot_description"]]
    assert len(tfs) > 10
    for tf in tfs:
        jsonschema.validate(tf, tf_schema)
    assert descriptions and descriptions[0]["data"] == DEFAULT_URDF_PATH.read_text()
    # The arm holds still: the last transforms are the tool point the console reports.
    p_ee = compose(tfs[-1]["transforms"], "ee").translation
    np.testing.assert_allclose(p_ee, state["p_ee_world_m"], atol=1e-3)


def test_a_taken_port_is_a_clear_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        live = FoxgloveLive(FoxgloveView(load_tank()), port=port)
        with pytest.raises(RuntimeError, match=rf"cannot listen on 127.0.0.1:{port}.*--foxglove"):
            live.start()


def test_serve_with_a_taken_foxglove_port_is_one_line_and_exit_2(tmp_path: Any) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        cmd = [sys.executable, "-m", "server.cli", "serve", "--foxglove", str(port)]
        r = subprocess.run(
            [*cmd, "--http-port", str(free_port()), "--data-dir", str(tmp_path)],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [
        f"roboship serve: --foxglove: cannot listen on 127.0.0.1:{port}: Address already in use "
        "(choose another port: --foxglove PORT)"
    ]
    assert not list(tmp_path.glob("recordings/*.mcap"))  # nothing started
