"""Benchmark: state WebSocket frames per client and their age, 10 and 100 clients. JSON.

Goal (issue 22): ≥ 30 frames/s per client with 100 clients (``ws_rate_hz`` is 30), p95
frame age ≤ 50 ms.

Each phase starts ``roboship serve`` on the simulator (its own process, real time,
100 Hz, as ``make run`` serves it, a setpoint sent so the arm moves), connects N
clients plus one that never reads (the server must drop frames for it, not stall), and
for ``BENCH_SECONDS`` (default 12) counts, per client, the frames received and each
frame's age (receipt time minus the snapshot's ``wall_time``; one machine, one clock).
The clients run in this process, one asyncio loop (reading only each frame's first
fields); on this 2-core machine they compete with the server, and a client loop near
one whole CPU (``client_cpus``) adds its own lag to the ages, so the figures are a
lower bound on what the server offers. Also per phase: the server process's CPU
(from ``/proc``), and how many of the first client's snapshots (``seq``) the second
client received too (with one broadcaster for all clients, every client is offered the
same snapshots: a plot on the page and a planner's log share their points).

``BENCH_CLIENTS`` (default ``10,100``) lists the phases.
"""

from __future__ import annotations

import asyncio
import json
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "bench-token-0123456789ab"
DURATION_S = float(os.environ.get("BENCH_SECONDS", "12"))
PHASES = [int(n) for n in os.environ.get("BENCH_CLIENTS", "10,100").split(",")]


_HEAD = re.compile(r'\{"type":"state","seq":(\d+),"t_s":[^,]*,"wall_time":([^,]+),')


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _client(port: int, t0: float, t1: float, ages: list[float], seqs: list[int]) -> None:
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/state", max_size=None) as ws:
        while time.perf_counter() < t1:
            text = await ws.recv()
            now = time.time()
            if time.perf_counter() >= t0:
                head = _HEAD.match(text)  # the frame's first fields, without parsing it all
                if head is None:
                    frame = json.loads(text)
                    seq, wall_time = frame["seq"], frame["wall_time"]
                else:
                    seq, wall_time = int(head[1]), float(head[2])
                ages.append(now - wall_time)
                seqs.append(seq)


async def _stalled(port: int, t1: float) -> None:
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/state", max_queue=1):
        while time.perf_counter() < t1:
            await asyncio.sleep(0.5)


async def _load(port: int, pid: int, clients: int) -> dict[str, Any]:
    t0 = time.perf_counter() + 2.0  # every client connected and receiving
    t1 = t0 + DURATION_S
    ages: list[list[float]] = [[] for _ in range(clients)]
    seqs: list[list[int]] = [[] for _ in range(clients)]

    async def cpu_window() -> float:
        await asyncio.sleep(max(0.0, t0 - time.perf_counter()))
        start, mine = _cpu_s(pid), time.process_time()
        await asyncio.sleep(DURATION_S)
        return (_cpu_s(pid) - start) / DURATION_S, (time.process_time() - mine) / DURATION_S

    *_, (server_cpus, client_cpus) = await asyncio.gather(
        *(_client(port, t0, t1, ages[i], seqs[i]) for i in range(clients)),
        _stalled(port, t1),
        cpu_window(),
    )
    fps = np.array([len(a) / DURATION_S for a in ages])
    every_age_s = np.concatenate([np.asarray(a) for a in ages])
    shared = len(set(seqs[0]) & set(seqs[1])) / max(len(seqs[0]), 1) if clients > 1 else None
    return {
        "clients": clients,
        "frames_per_s_min": round(float(fps.min()), 2),
        "frames_per_s_median": round(float(np.median(fps)), 2),
        "age_ms_p50": round(float(np.percentile(every_age_s, 50)) * 1e3, 1),
        "age_ms_p95": round(float(np.percentile(every_age_s, 95)) * 1e3, 1),
        "age_ms_max": round(float(every_age_s.max()) * 1e3, 1),
        "server_cpus": round(server_cpus, 2),
        "client_cpus": round(client_cpus, 2),
        "snapshots_shared_by_two_clients": None if shared is None else round(shared, 3),
    }


def _phase(clients: int) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="roboship-bench-ws-"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "ROBOSHIP_TOKEN": TOKEN,
        "ROBOSHIP_DATA_DIR": str(tmp / "data"),
    }
    with open(tmp / "server.log", "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "serve", "--http-port", str(port)],
            env=env,
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=log,
        )
    try:
        base = f"http://127.0.0.1:{port}"
        for _ in range(600):
            try:
                if httpx.get(f"{base}/api/health").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None:
                raise RuntimeError(f"server exited: {(tmp / 'server.log').read_text()[-2000:]}")
            time.sleep(0.2)
        auth = {"Authorization": f"Bearer {TOKEN}"}
        lease = httpx.post(f"{base}/api/lease", headers=auth).json()["lease_id"]
        httpx.post(
            f"{base}/api/setpoint",
            headers={**auth, "X-Lease": lease},
            json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75},
            timeout=30,
        )
        row = asyncio.run(_load(port, proc.pid, clients))
        row["load_avg_1min"] = round(os.getloadavg()[0], 2)
        return row
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def main() -> None:
    out: dict[str, Any] = {
        "benchmark": "ws",
        "machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} CPUs",
        "python": platform.python_version(),
        "seconds_per_phase": DURATION_S,
        "ws_rate_hz": Settings.model_fields["ws_rate_hz"].default,
        "phases": [_phase(n) for n in PHASES],
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
