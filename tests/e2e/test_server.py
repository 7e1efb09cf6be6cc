"""End to end: a real uvicorn in its own process, a real WebSocket client, kill -9."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets
from websockets.exceptions import WebSocketException

from tests.net import free_port
from tests.signals import default_sigint

TOKEN = "e2e-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# Real consoles that must stop within seconds of a signal, frame rates counted: run with
# the machine to itself (marker ``alone``).
pytestmark = pytest.mark.alone


class Server:
    """``roboship serve`` on the simulator in a subprocess."""

    def __init__(self, data_dir: Path) -> None:
        self.port = free_port()
        self.data_dir = data_dir
        self.proc: subprocess.Popen[bytes] | None = None
        # A file, not a pipe: nobody reads a pipe while the test runs, and a full one would
        # block the server's logging (its loop thread among them).
        self.log = data_dir / f"serve-{self.port}.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> Server:
        env = {**os.environ, "ROBOSHIP_TOKEN": TOKEN, "ROBOSHIP_DATA_DIR": str(self.data_dir)}
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "server.cli", "serve", "--http-port", str(self.port)],
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                preexec_fn=default_sigint,  # stop() Ctrl-Cs it
            )
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:
            if self.proc.poll() is not None:
                raise RuntimeError(self.log.read_text())
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError("server did not start")

    def kill9(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    srv = Server(tmp_path).start()
    try:
        yield srv
    finally:
        srv.stop()


def _lease(srv: Server) -> dict[str, str]:
    r = httpx.post(f"{srv.url}/api/lease", json={"holder": "e2e"}, headers=AUTH)
    r.raise_for_status()
    return {**AUTH, "X-Lease": r.json()["lease_id"]}


def test_setpoint_stages_stream_over_the_websocket_to_latched(server: Server) -> None:
    headers = _lease(server)

    async def run() -> list[dict[str, Any]]:
        frames: list[dict[str, Any]] = []
        async with websockets.connect(f"ws://127.0.0.1:{server.port}/ws/state") as ws:
            first = json.loads(await ws.recv())
            assert first["type"] == "state"
            async with httpx.AsyncClient(timeout=60) as client:  # a setpoint is planned first
                r = await client.post(
                    f"{server.url}/api/setpoint",
                    headers=headers,
                    json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75},
                )
                assert r.status_code == 202, r.text
                t0 = time.monotonic()
                while time.monotonic() - t0 < 30:
                    frame = json.loads(await asyncio.wait_for(ws.recv(), 5))
                    frames.append(frame)
                    if frame["stage"] == "compliant" and frame["magnet_on"]:
                        break
        return frames

    frames = asyncio.run(run())
    stages = [f["stage"] for f in frames]
    assert "approach" in stages and stages[-1] == "compliant", server.log.read_text()[-4000:]
    assert frames[-1]["setpoint"]["wall"] == "inner_hull"
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # fresh frames only


def test_events_stream_over_the_websocket_when_asked_and_only_then(server: Server) -> None:
    """``?events=true``: a refused command comes back as an event with its reason, and a
    recover with its outcome; a plain client gets state frames only."""
    headers = _lease(server)

    async def run() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        url = f"ws://127.0.0.1:{server.port}/ws/state"
        async with websockets.connect(url + "?events=true") as ws, websockets.connect(url) as plain:
            await ws.recv()
            await plain.recv()
            async with httpx.AsyncClient(timeout=60) as client:
                r = await client.post(f"{server.url}/api/servos/3/recover", headers=headers)
                assert r.status_code == 202, r.text
            events: list[dict[str, Any]] = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < 10 and not any(e["type"] == "recover" for e in events):
                frame = json.loads(await asyncio.wait_for(ws.recv(), 5))
                if frame["type"] == "event":
                    events.append(frame["event"])
            others = [json.loads(await asyncio.wait_for(plain.recv(), 5)) for _ in range(20)]
        return events, others

    events, others = asyncio.run(run())
    recover = next(e for e in events if e["type"] == "recover")
    assert recover["servo"] == "J3" and recover["outcome"] == "done"
    assert {f["type"] for f in others} == {"state"}


def test_every_websocket_client_is_offered_the_same_snapshots_and_a_stalled_one_slows_none(
    server: Server,
) -> None:
    """One broadcaster for all clients: two clients that keep up receive the same
    snapshots (the page's plot and a planner's log share their points; with a timer
    per client each took every third of the loop's 100 Hz snapshots at its own phase
    and two of them could share none), while a client that never reads only loses
    frames itself."""
    url = f"ws://127.0.0.1:{server.port}/ws/state"

    async def run() -> tuple[list[int], list[int]]:
        async with (
            # It never reads, so its closing handshake would wait out the default 10 s.
            websockets.connect(url, max_queue=1, close_timeout=0.5) as stalled,
            websockets.connect(url) as a,
        ):
            await a.recv()
            await asyncio.sleep(0.013)  # a different phase of the loop's 10 ms tick
            async with websockets.connect(url) as b:
                await b.recv()

                async def seqs(ws: Any) -> list[int]:
                    return [
                        json.loads(await asyncio.wait_for(ws.recv(), 5))["seq"] for _ in range(60)
                    ]

                seq_a, seq_b = await asyncio.gather(seqs(a), seqs(b))
            del stalled
        return seq_a, seq_b

    seq_a, seq_b = asyncio.run(run())
    common = set(seq_a[5:-5]) & set(seq_b)  # the edges: one may start or end a frame later
    assert len(common) >= 0.9 * len(seq_a[5:-5]), (seq_a, seq_b)
    assert seq_a == sorted(seq_a) and len(set(seq_a)) == 60  # fresh frames, in order


def test_websocket_from_a_foreign_origin_is_refused(server: Server) -> None:
    async def run() -> None:
        async with websockets.connect(
            f"ws://127.0.0.1:{server.port}/ws/state", origin="http://evil.example"
        ) as ws:  # type: ignore[arg-type]
            await ws.recv()

    with pytest.raises(WebSocketException):
        asyncio.run(run())


def test_a_mission_survives_kill_9_and_nothing_restarts_by_itself(tmp_path: Path) -> None:
    srv = Server(tmp_path).start()
    try:
        headers = _lease(srv)
        body = {
            "name": "long",
            "points": [
                {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75, "dwell_s": 60.0},
                {"wall": "inner_hull", "u_m": 1.0, "v_m": 0.6, "dwell_s": 1.0},
            ],
        }
        r = httpx.post(f"{srv.url}/api/missions", json=body, headers=headers, timeout=30)
        assert r.status_code == 201, r.text
        mission_id = r.json()["id"]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            mission = httpx.get(f"{srv.url}/api/missions/{mission_id}").json()
            if mission["state"] == "running":
                break
            time.sleep(0.2)
        assert mission["state"] == "running"
        srv.kill9()
        srv = Server(tmp_path).start()
        mission = httpx.get(f"{srv.url}/api/missions/{mission_id}").json()
        assert mission["state"] == "interrupted"
        assert [p["wall"] for p in mission["points"]] == ["inner_hull", "inner_hull"]
        time.sleep(1.0)
        state = httpx.get(f"{srv.url}/api/state").json()
        assert state["setpoint"] is None and state["stage"] == "hold"
    finally:
        srv.stop()
