"""Benchmark: loop period jitter under WebSocket load, and WebSocket latency. Prints JSON.

Starts ``roboship serve`` on the simulator (its own process, real time, 100 Hz),
connects N WebSocket clients plus one that never reads, lets them run, then reads
the loop's own period statistics (last minute) and each client's latency from the
snapshot's time stamp to its arrival.
"""

from __future__ import annotations

import asyncio
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time

import httpx
import numpy as np
import websockets

DURATION_S = float(os.environ.get("BENCH_SECONDS", "60"))
CLIENTS = 10
TOKEN = "bench-token-0123456789ab"


async def _client(port: int, until: float, latencies: list[float]) -> None:
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/state") as ws:
        while time.time() < until:
            frame = json.loads(await ws.recv())
            latencies.append(time.time() - frame["wall_time"])


async def _stalled(port: int, until: float) -> None:
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/state", max_queue=1) as ws:
        while time.time() < until:
            await asyncio.sleep(0.5)  # never reads: the server must drop frames for it
        del ws


async def _load(port: int) -> list[list[float]]:
    until = time.time() + DURATION_S
    latencies: list[list[float]] = [[] for _ in range(CLIENTS)]
    await asyncio.gather(
        *(_client(port, until, latencies[i]) for i in range(CLIENTS)), _stalled(port, until)
    )
    return latencies


_BARE_LOOP = """
import sys, time, numpy as np
from hardware.clock import RealTimeClock
clock, periods, t_next = RealTimeClock(), [], 0.0
last = clock.now()
end = last + float(sys.argv[1])
while clock.now() < end:
    t_next += 0.01
    clock.sleep_until(t_next)
    now = clock.now(); periods.append(now - last); last = now
print(np.percentile(periods[1:], 99) * 1e3, max(periods[1:]) * 1e3)
"""


def main() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    data = tempfile.mkdtemp(prefix="roboship-bench-")
    env = {**os.environ, "ROBOSHIP_TOKEN": TOKEN, "ROBOSHIP_DATA_DIR": data}
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--http-port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(300):
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/health").status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        auth = {"Authorization": f"Bearer {TOKEN}"}
        lease = httpx.post(f"http://127.0.0.1:{port}/api/lease", headers=auth).json()["lease_id"]
        httpx.post(
            f"http://127.0.0.1:{port}/api/setpoint",
            headers={**auth, "X-Lease": lease},
            json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75},
            timeout=30,
        )
        start = httpx.get(f"http://127.0.0.1:{port}/api/state").json()["loop"]
        # A bare 100 Hz loop in its own process, at the same time: what this machine gives
        # any Python loop under the same load (the ratio is the figure to look at).
        bare = subprocess.Popen(
            [sys.executable, "-c", _BARE_LOOP, str(DURATION_S)], stdout=subprocess.PIPE, text=True
        )
        latencies = asyncio.run(_load(port))
        bare_p99_ms, bare_max_ms = (float(x) for x in bare.communicate(timeout=60)[0].split())
        loop = httpx.get(f"http://127.0.0.1:{port}/api/state").json()["loop"]
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
    lat = np.concatenate([np.array(x) for x in latencies]) * 1e3
    print(
        json.dumps(
            {
                "benchmark": "server_under_load",
                "duration_s": DURATION_S,
                "websocket_clients": CLIENTS,
                "stalled_clients": 1,
                "viser_clients": 0,
                "machine": f"{platform.machine()} python {platform.python_version()}",
                "loop": {
                    "period_s": loop["period_s"],
                    "period_p50_ms": round(loop["period_p50_s"] * 1e3, 3),
                    "period_p99_ms": round(loop["period_p99_s"] * 1e3, 3),
                    "period_max_ms": round(loop["period_max_s"] * 1e3, 3),
                    "jitter_p99_ms": round((loop["period_p99_s"] - loop["period_s"]) * 1e3, 3),
                    "overruns_during_run": loop["overruns"] - start["overruns"],
                    "cycles": loop["cycles"],
                },
                "bare_python_100hz_loop_same_time": {
                    "period_p99_ms": round(bare_p99_ms, 3),
                    "period_max_ms": round(bare_max_ms, 3),
                },
                "websocket_latency_ms": {
                    "frames": int(lat.size),
                    "p50": round(float(np.percentile(lat, 50)), 2),
                    "p95": round(float(np.percentile(lat, 95)), 2),
                    "max": round(float(lat.max()), 2),
                },
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
