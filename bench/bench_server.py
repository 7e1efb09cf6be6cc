"""Benchmark: loop period jitter under WebSocket load, and WebSocket latency. Prints JSON.

Goal (issue 5): at 100 Hz with 10 WebSocket clients and one viser client, period jitter
p99 ≤ 1 ms and no overrun in 60 s; WebSocket latency p95 ≤ 50 ms.

The machine is noisy (a shared VM), so every figure is taken side by side, in one
window, with one estimator. Each *phase* starts ``roboship serve`` on the simulator
(its own process, real time, 100 Hz) in one server variant, connects 10 WebSocket
clients plus one that never reads, and runs beside it, over the same window:

* a bare Python 100 Hz loop at normal priority (what any Python loop gets here),
* the same bare loop in ``SCHED_FIFO`` (what the OS gives a real-time thread here).

Every loop's tick times (``time.perf_counter``, the same ``CLOCK_MONOTONIC`` in every
process) are recorded and cut to the window: the server's through a wrapper that
timestamps ``ControlLoop._tick`` and names the loop thread ``control-loop`` (so its
scheduler counters can be read from ``/proc``). Jitter is ``|period - the period|``
(10 ms at 100 Hz).
Attribution: per loop thread, involuntary context switches and run-queue wait; per
machine, steal time (hypervisor), CPU pressure (PSI) and load average. An optional
probe phase first spins a ``SCHED_FIFO`` thread and counts the gaps in its own time
line, pinned to one CPU: time the virtual CPU was taken away (steal, interrupts, or
neither: the host), which no scheduling class can win back.

Server variants (``BENCH_VARIANTS``, comma-separated; default ``as_is,fifo,fifo_swi5``):

* ``as_is``: the server as ``roboship serve`` runs it (the loop in a process of its own
  since session 12, its thread in SCHED_FIFO where the OS grants it; the CLI sets the
  console's GIL switch interval to 0.1 ms); ``as_is_thread``: the loop in a thread of
  the console's process, as before (``ROBOSHIP_LOOP_PROCESS=false``, ``serve
  --loop-thread``); ``as_is_thread_bare``: that, without the recorder and the 3D view,
* ``fifo``: the loop thread in ``SCHED_FIFO`` (``BENCH_PRIORITY``, default 50) with the
  process's memory locked; through the server's own setting when it has one
  (``ROBOSHIP_REALTIME_PRIORITY``; then ``/api/health`` field ``loop_realtime`` says
  whether it was applied), else injected by the wrapper at the top of
  ``ControlLoop._run``,
* ``fifo_swi5``, ``as_is_swi5``: with CPython's default 5 ms GIL switch interval, to
  show what the CLI's 0.1 ms buys; ``as_is_swi05``: at the 0.5 ms the CLI set until
  session 11; ``as_is_swi005``, ``as_is_swi002``: at 50 and 20 µs,
* ``*_plain_sleep``, ``*_yield_sleep``: the loop's clock sleeping all the way (no
  spin), or doing as ``RealTimeClock`` did before (``sleep(0)`` in the last
  millisecond, handing the GIL over each time), to see what the spin buys,
* ``as_is_no_record``, ``as_is_no_scene``, ``as_is_bare`` (both off): ``as_is`` with the
  MCAP recorder or the viser 3D view off (``ROBOSHIP_RECORD`` / ``ROBOSHIP_SCENE``);
  ``as_is_no_ws``: without the bench's WebSocket clients (the viser client stays, and
  finds no view where it is off): which of the process's other threads the tick waits
  for (attribution); ``as_is_bare_swi05``: the bare one at a 0.5 ms switch interval,
* ``as_is_no_freeze``: ``as_is`` without the ``gc.collect()`` and ``gc.freeze()`` that
  ``serve`` does before its loop starts, so the collector's full passes walk the whole
  heap, as before session 11. Every phase's ``garbage_collector`` entry times each pass
  of the collector in the server and names the generation of any pass inside a period
  that was off by more than 1 ms.

``BENCH_SECONDS`` (default 60) per phase, ``BENCH_PROBE_SECONDS`` (default 5, 0: none),
``BENCH_RATE_HZ`` (default 100: the loop's ``serve --rate`` and the bare loops' rate;
every phase also gives its jitter p99 as a fraction of the period).

``BENCH_BROWSER=1`` (or a variant named ``NAME+page``, e.g. ``as_is,as_is+page`` to
have both in one run) also opens the operator page in a headless Chromium beside the
phase's clients (``BENCH_CHROMIUM``, default ``/usr/bin/chromium``; software WebGL, as
the browser tests run it), loaded before the window opens: the issue's "with the page
open in Chromium on the same machine". The phase reports the CPU Chromium's processes
took over the window (``browser_cpus``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hardware.realtime import (
    MachineCounters,
    ThreadCounters,
    find_thread,
    read_machine_counters,
    read_thread_counters,
)

DURATION_S = float(os.environ.get("BENCH_SECONDS", "60"))
PROBE_S = float(os.environ.get("BENCH_PROBE_SECONDS", "5"))
PRIORITY = int(os.environ.get("BENCH_PRIORITY", "50"))
BROWSER = os.environ.get("BENCH_BROWSER", "0") == "1"
CHROMIUM = os.environ.get("BENCH_CHROMIUM", "/usr/bin/chromium")
#: Headless Chromium in a closed network, as root in a container, WebGL in software
#: (SwiftShader): the flags the browser tests use.
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--window-size=1600,1000",
    "--remote-debugging-port=0",  # keeps the headless browser open on the page
]
# name: (loop thread in SCHED_FIFO, GIL switch interval override [s], clock's sleep)
VARIANT_OPTIONS: dict[str, tuple[bool, float | None, str]] = {
    "as_is": (False, None, "spin"),
    "as_is_swi5": (False, 0.005, "spin"),
    "as_is_plain_sleep": (False, None, "plain"),
    "as_is_yield_sleep": (False, None, "yield"),
    "fifo": (True, None, "spin"),
    "fifo_swi5": (True, 0.005, "spin"),
    "fifo_swi01": (True, 0.0001, "spin"),
    "as_is_swi01": (False, 0.0001, "spin"),
    "as_is_swi05": (False, 0.0005, "spin"),
    "as_is_swi002": (False, 0.00002, "spin"),
    "as_is_swi005": (False, 0.00005, "spin"),
    "fifo_plain_sleep": (True, None, "plain"),
    "fifo_yield_sleep": (True, None, "yield"),
}
# Attribution: the console as ``as_is`` with one of its GIL users left out (its settings),
# or without the bench's WebSocket clients.
VARIANT_ENV: dict[str, dict[str, str]] = {
    "as_is_no_record": {"ROBOSHIP_RECORD": "false"},
    "as_is_no_scene": {"ROBOSHIP_SCENE": "false"},
    "as_is_no_ws": {},
    "as_is_bare": {"ROBOSHIP_RECORD": "false", "ROBOSHIP_SCENE": "false"},
    "as_is_bare_swi05": {"ROBOSHIP_RECORD": "false", "ROBOSHIP_SCENE": "false"},
    "as_is_no_freeze": {"BENCH_NO_FREEZE": "1"},
    # The loop in a thread of the console's process, as serve ran it until session 12.
    "as_is_thread": {"ROBOSHIP_LOOP_PROCESS": "false"},
    "as_is_thread_bare": {
        "ROBOSHIP_LOOP_PROCESS": "false",
        "ROBOSHIP_RECORD": "false",
        "ROBOSHIP_SCENE": "false",
    },
}
VARIANT_OPTIONS.update(
    {name: VARIANT_OPTIONS["as_is_swi05" if "swi05" in name else "as_is"] for name in VARIANT_ENV}
)
#: Variants without the WebSocket clients (state frames, the stalled one).
NO_WS_VARIANTS = ("as_is_no_ws", "as_is_bare", "as_is_bare_swi05")
VARIANTS = [
    v.strip() for v in os.environ.get("BENCH_VARIANTS", "as_is,fifo,fifo_swi5").split(",") if v
]
CLIENTS = 10
TOKEN = "bench-token-0123456789ab"
#: The loop's rate (``BENCH_RATE_HZ``, default 100; ``serve --rate``), the bare loops' too.
RATE_HZ = float(os.environ.get("BENCH_RATE_HZ", "100"))
PERIOD_S = 1.0 / RATE_HZ
GOAL_JITTER_P99_MS = 1.0
GOAL_WS_P95_MS = 50.0
ROOT = Path(__file__).resolve().parents[1]

# --- the processes under test ---------------------------------------------------------------------

# The server, wrapped: timestamps each tick, names the loop thread and, when asked and
# the server has no setting for it, promotes the loop thread (the hook proposed for
# ControlLoop._run). Writes what it did to BENCH_INFO at start and the ticks at exit.
_PRELUDE = r"""
import json, os, sys, time
from array import array
from hardware.realtime import name_current_thread, promote_current_thread
import server.loop as L

info_path, ticks_path = os.environ["BENCH_INFO"], os.environ["BENCH_TICKS"]
prio = int(os.environ.get("BENCH_WRAPPER_PRIORITY", "0"))
swi = os.environ.get("BENCH_SWITCH_INTERVAL_S")
ticks = array("d")
info = {"wrapper_promotion": None, "switch_interval_s": None}
run, tick = L.ControlLoop._run, L.ControlLoop._tick
# The garbage collector's passes: (generation, start, end) on perf_counter.
import gc
gc_passes, gc_start = array("d"), [0.0]

def _gc_timer(phase, gc_info):
    if phase == "start":
        gc_start[0] = time.perf_counter()
    else:
        gc_passes.extend((gc_info["generation"], gc_start[0], time.perf_counter()))

gc.callbacks.append(_gc_timer)

def _run(self):
    name_current_thread("control-loop")
    if prio > 0:
        info["wrapper_promotion"] = promote_current_thread(prio, lock_memory_too=True)
    info["switch_interval_s"] = sys.getswitchinterval()
    with open(info_path, "w") as f:
        json.dump(info, f)
    try:
        run(self)
    finally:  # the loop thread ends with the console (the CLI may leave by os._exit)
        with open(ticks_path + ".gc", "wb") as f:
            gc_passes.tofile(f)
        with open(ticks_path + ".part", "wb") as f:  # whole or absent: the bench waits
            ticks.tofile(f)
        os.replace(ticks_path + ".part", ticks_path)

def _tick(self, t):
    ticks.append(time.perf_counter())
    tick(self, t)

L.ControlLoop._run, L.ControlLoop._tick = _run, _tick

import hardware.clock as C

def _yield_sleep(self, t_s):  # RealTimeClock before this bench: sleep(0) in the last ms
    while True:
        remaining = t_s - self.now()
        if remaining <= 0.0:
            return
        if remaining > 0.002:
            time.sleep(remaining - 0.001)
        else:
            time.sleep(0)

def _plain_sleep(self, t_s):
    while (remaining := t_s - self.now()) > 0.0:
        time.sleep(remaining)

clock_mode = os.environ.get("BENCH_CLOCK", "spin")
if clock_mode != "spin":  # spin: RealTimeClock as it is
    C.RealTimeClock.sleep_until = {"yield": _yield_sleep, "plain": _plain_sleep}[clock_mode]
if os.environ.get("BENCH_NO_FREEZE"):  # no collection and no freeze before the loop starts
    gc.freeze = lambda: None
    gc.collect = lambda generation=2: 0
if swi:  # override the CLI's own setswitchinterval
    sys.setswitchinterval(float(swi))
    sys.setswitchinterval = lambda _interval: None
"""
# The console runs the prelude itself; the loop's process runs it too, before its loop is
# built (ROBOSHIP_LOOP_PRELUDE, server/loop_process.py): the ticks are timed where they run.
_SERVER = (
    _PRELUDE
    + r"""
from server.cli import main
main(sys.argv[1:])
"""
)

# A bare loop at the server's rate on the same clock and the same skip-nothing catch-up.
_BARE_LOOP = r"""
import dataclasses, json, sys, time
from hardware.clock import RealTimeClock
from hardware.realtime import promote_current_thread, read_thread_counters
prio, t_start, t_end, out = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
period = float(sys.argv[5])
promotion = promote_current_thread(prio)
clock, ticks, c0, c1 = RealTimeClock(), [], None, None
t_next = clock.now()
while True:
    t_next += period
    clock.sleep_until(t_next)
    now = time.perf_counter()
    ticks.append(now)
    if c0 is None and now >= t_start:
        c0 = read_thread_counters()
    if now >= t_end:
        c1 = read_thread_counters()
        break
delta = None if c0 is None or c1 is None else dataclasses.asdict(c1 - c0)
with open(out, "w") as f:
    json.dump({"promotion": promotion, "ticks": ticks, "counters": delta}, f)
"""

# Spin in SCHED_FIFO and count the holes in our own time line (hwlat-style). Half duty
# cycle, far from the kernel's RT throttling (950 ms per second).
_PROBE = r"""
import json, os, sys, time
from hardware.realtime import promote_current_thread, read_thread_counters
secs, prio = float(sys.argv[1]), int(sys.argv[2])
cpu = max(os.sched_getaffinity(0))
os.sched_setaffinity(0, {cpu})  # one CPU, so its own /proc/stat line attributes the gaps
promotion = promote_current_thread(prio)
hz = os.sysconf("SC_CLK_TCK")

def cpu_line():
    for line in open("/proc/stat"):
        if line.startswith(f"cpu{cpu} "):
            v = [int(x) for x in line.split()[1:9]]
            return {"irq_softirq": (v[5] + v[6]) / hz, "steal": v[7] / hz}

pc, gaps, spun = time.perf_counter, [], 0.0
c0, s0 = read_thread_counters(), cpu_line()
end = pc() + secs
while pc() < end:
    burst_end = last = pc()
    burst_end += 0.2
    while last < burst_end:
        now = pc()
        if now - last > 0.0001:
            gaps.append(now - last)
        last = now
    spun += 0.2
    time.sleep(0.2)
c, s1 = read_thread_counters() - c0, cpu_line()
gaps.sort(reverse=True)
lost = sum(gaps)
irq = s1["irq_softirq"] - s0["irq_softirq"]
steal = s1["steal"] - s0["steal"]
print(json.dumps({
    "promotion": promotion,
    "cpu": cpu,
    "spun_s": round(spun, 1),
    "gaps_over_0_1ms": len(gaps),
    "gaps_over_1ms": sum(g > 1e-3 for g in gaps),
    "longest_gaps_ms": [round(g * 1e3, 2) for g in gaps[:5]],
    "time_lost_ms": round(lost * 1e3, 1),
    "time_lost_fraction": round(lost / spun, 4),
    "thread_run_queue_wait_ms": round(c.run_delay_s * 1e3, 1),
    "thread_involuntary_switches": c.involuntary_switches,
    "this_cpu_steal_ms": round(steal * 1e3),
    "this_cpu_irq_softirq_ms": round(irq * 1e3),
    "unaccounted_ms": round((lost - steal - irq) * 1e3, 1),
    "proc_stat_resolution_ms": round(1e3 / hz),
}))
"""


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def _has_setting(name: str) -> bool:
    from server.settings import Settings

    return name in Settings.model_fields


def _kernel_preemption() -> str:
    with contextlib.suppress(OSError):
        return Path("/sys/kernel/debug/sched/preempt").read_text().strip()
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        out = subprocess.run(["dmesg"], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines():
            if "Dynamic Preempt:" in line:
                return "dynamic: " + line.split("Dynamic Preempt:")[1].strip()
    return platform.version()


# --- statistics ----------------------------------------------------------------------------------


def _tick_stats(ticks: np.ndarray, t0: float, t1: float) -> dict[str, Any]:
    t = ticks[(ticks >= t0) & (ticks <= t1)]
    if t.size < 3:
        return {"ticks": int(t.size)}
    period = np.diff(t)
    jitter = np.abs(period - PERIOD_S) * 1e3

    def pct(a: np.ndarray, q: float) -> float:
        return round(float(np.percentile(a, q)), 3)

    return {
        "ticks": int(t.size),
        "ticks_missing": max(round((t1 - t0) / PERIOD_S) - int(t.size), 0),
        "period_p50_ms": pct(period * 1e3, 50),
        "period_p99_ms": pct(period * 1e3, 99),
        "period_max_ms": round(float(period.max()) * 1e3, 3),
        "jitter_p50_ms": pct(jitter, 50),
        "jitter_p99_ms": pct(jitter, 99),
        "jitter_p99_9_ms": pct(jitter, 99.9),
        "jitter_max_ms": round(float(jitter.max()), 3),
        "jitter_p99_fraction_of_period": round(
            float(np.percentile(jitter, 99)) / (PERIOD_S * 1e3), 5
        ),
        "periods_off_by_more_than_1ms": int((jitter > 1.0).sum()),
    }


def _gc_stats(passes: np.ndarray, ticks: np.ndarray, t0: float, t1: float) -> dict[str, Any]:
    """The server's garbage-collector passes in the window, per generation, and how many
    of the periods off by more than 1 ms had a pass of the collector inside them."""
    rows = passes.reshape(-1, 3)
    rows = rows[(rows[:, 1] >= t0) & (rows[:, 2] <= t1)]
    out: dict[str, Any] = {}
    for gen in (0, 1, 2):
        r = rows[rows[:, 0] == gen]
        ms = (r[:, 2] - r[:, 1]) * 1e3
        out[f"gen{gen}"] = {
            "passes": int(r.shape[0]),
            "max_ms": round(float(ms.max()), 3) if ms.size else None,
            "total_ms": round(float(ms.sum()), 3),
        }
    t = ticks[(ticks >= t0) & (ticks <= t1)]
    late = np.flatnonzero(np.abs(np.diff(t) - PERIOD_S) > 1e-3)
    with_gc = [
        int(rows[(rows[:, 1] < t[k + 1]) & (rows[:, 2] > t[k]), 0].max(initial=-1)) for k in late
    ]
    out["late_periods"] = int(late.size)
    out["late_periods_with_a_pass_by_generation"] = {
        str(g): with_gc.count(g) for g in (0, 1, 2) if with_gc.count(g)
    }
    return out


def _thread(c: ThreadCounters | None, window_s: float) -> dict[str, Any] | None:
    """A loop thread's counters over the window. One tick sleeps once: voluntary switches
    beyond one a tick are waits for the GIL (or a lock)."""
    if c is None:
        return None
    return {
        "involuntary_switches": c.involuntary_switches,
        "voluntary_switches_per_tick": round(c.voluntary_switches * PERIOD_S / window_s, 2),
        "run_queue_wait_ms": round(c.run_delay_s * 1e3, 1),
        "cpu_ms": round(c.cpu_s * 1e3, 1),
    }


def _machine(d: MachineCounters | None, start: MachineCounters | None, window_s: float) -> Any:
    if d is None or start is None:
        return None
    return {
        "cpus": d.cpus,
        "steal_ms": round(d.steal_s * 1e3),
        "steal_fraction_of_cpu_time": round(d.steal_s / max(d.total_s, 1e-9), 4),
        "busy_fraction": round(d.busy_s / max(d.total_s, 1e-9), 3),
        "cpu_pressure_some_fraction": None
        if d.cpu_pressure_s is None
        else round(d.cpu_pressure_s / window_s, 3),
        "loadavg_1m_start": start.loadavg_1m,
        "loadavg_1m_end": d.loadavg_1m,
    }


# --- the load ------------------------------------------------------------------------------------


async def _client(port: int, t0: float, t1: float, latencies: list[float]) -> None:
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/state") as ws:
        while time.perf_counter() < t1:
            frame = json.loads(await ws.recv())
            if time.perf_counter() >= t0:
                latencies.append(time.time() - frame["wall_time"])


async def _stalled(port: int, t1: float) -> None:
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/state", max_queue=1) as ws:
        while time.perf_counter() < t1:
            await asyncio.sleep(0.5)  # never reads: the server must drop frames for it
        del ws


async def _viser_client(port: int, t1: float, counts: list[int]) -> None:
    """One 3D-view client: viser's own WebSocket protocol (its version as subprotocol),
    receiving the scene and its updates, as a browser tab with the view open does."""
    import viser

    http = httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=10)
    async with http:
        url = (await http.get("/api/scene")).json()["viser_url"]
    if url is None:
        return
    ws_url = url.replace("http://", "ws://").replace("localhost", "127.0.0.1")
    protocol = websockets.Subprotocol(f"viser-v{viser.__version__}")
    async with websockets.connect(ws_url, subprotocols=[protocol], max_size=None) as ws:
        while time.perf_counter() < t1:
            try:
                await asyncio.wait_for(ws.recv(), timeout=max(t1 - time.perf_counter(), 0.01))
            except TimeoutError:
                break
            counts[0] += 1


def _loop_thread(pid: int) -> tuple[int, int | None]:
    """The process and thread of the console's loop: its own process's or, with the loop
    in a process of its own (serve's default), a child's."""
    tid = find_thread(pid, "control-loop")
    if tid is not None:
        return pid, tid
    with contextlib.suppress(OSError):  # a child is listed under the thread that made it
        for task in Path(f"/proc/{pid}/task").iterdir():
            for child in (task / "children").read_text().split():
                tid = find_thread(int(child), "control-loop")
                if tid is not None:
                    return int(child), tid
    return pid, None


async def _window(port: int, pid: int, t0: float, t1: float) -> dict[str, Any]:
    """Counters and the loop's own figures at the window's two ends."""
    pid, tid = _loop_thread(pid)
    out: dict[str, Any] = {"loop_pid": pid, "loop_tid": tid}
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=10) as http:
        await asyncio.sleep(max(t0 - time.perf_counter(), 0.0))
        m0, c0 = read_machine_counters(), read_thread_counters(pid, tid)
        loop0 = (await http.get("/api/state")).json()["loop"]
        await asyncio.sleep(max(t1 - time.perf_counter(), 0.0))
        m1, c1 = read_machine_counters(), read_thread_counters(pid, tid)
        loop1 = (await http.get("/api/state")).json()["loop"]
        out["health"] = (await http.get("/api/health")).json()
    out["machine"] = _machine(None if m0 is None or m1 is None else m1 - m0, m0, t1 - t0)
    out["loop_thread"] = _thread(None if c0 is None or c1 is None else c1 - c0, t1 - t0)
    out["overruns"] = loop1["overruns"] - loop0["overruns"]
    out["loop_self_reported_last_60s"] = {
        k: round(loop1[k] * 1e3, 3) for k in ("period_p50_s", "period_p99_s", "period_max_s")
    }
    out["last_work_ms"] = round(loop1["last_work_s"] * 1e3, 3)
    return out


async def _load(
    port: int, pid: int, t0: float, t1: float, *, websockets: bool = True
) -> tuple[list[float], dict[str, Any]]:
    clients = CLIENTS if websockets else 0
    latencies: list[list[float]] = [[] for _ in range(clients)]
    viser_messages = [0]
    results = await asyncio.gather(
        _window(port, pid, t0, t1),
        *([_stalled(port, t1)] if websockets else []),
        _viser_client(port, t1, viser_messages),
        *(_client(port, t0, t1, latencies[i]) for i in range(clients)),
    )
    results[0]["viser_messages_received"] = viser_messages[0]
    return [x for lat in latencies for x in lat], results[0]


# --- one phase -----------------------------------------------------------------------------------


def _group_cpu_s(pgid: int) -> float:
    """CPU time [s] of the live processes of process group ``pgid`` (Chromium's)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid:  # pgrp, after state and ppid
            total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


def _start_server(variant: str, tmp: Path, port: int) -> subprocess.Popen[bytes]:
    fifo, switch_interval_s, clock = VARIANT_OPTIONS[variant]
    prelude = tmp / "prelude.py"
    prelude.write_text(_PRELUDE)
    env = {
        **_env(),
        "ROBOSHIP_TOKEN": TOKEN,
        "ROBOSHIP_DATA_DIR": str(tmp / "data"),
        "BENCH_INFO": str(tmp / "info.json"),
        "BENCH_TICKS": str(tmp / "ticks.bin"),
        "ROBOSHIP_LOOP_PRELUDE": str(prelude),
        "BENCH_CLOCK": clock,
        **VARIANT_ENV.get(variant, {}),
    }
    if fifo:
        if _has_setting("realtime_priority"):
            env["ROBOSHIP_REALTIME_PRIORITY"] = str(PRIORITY)
        else:
            env["BENCH_WRAPPER_PRIORITY"] = str(PRIORITY)
    if switch_interval_s is not None:
        env["BENCH_SWITCH_INTERVAL_S"] = str(switch_interval_s)
    with open(tmp / "server.log", "wb") as log:  # the child keeps its own descriptor
        return subprocess.Popen(
            [sys.executable, "-c", _SERVER, "serve", "--http-port", str(port)]
            + ([] if RATE_HZ == 100.0 else ["--rate", f"{RATE_HZ:g}"]),
            env=env,
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=log,
        )


def _phase(phase: str) -> dict[str, Any]:
    variant, _, extra = phase.partition("+")
    with_page = BROWSER or extra == "page"
    tmp = Path(tempfile.mkdtemp(prefix=f"roboship-bench-{variant}-"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = _start_server(variant, tmp, port)
    bare: dict[str, subprocess.Popen[bytes]] = {}
    browser: subprocess.Popen[bytes] | None = None
    browser_cpus: float | None = None
    try:
        for _ in range(600):
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/health").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None:
                raise RuntimeError(f"server exited: {(tmp / 'server.log').read_text()[-2000:]}")
            time.sleep(0.2)
        auth = {"Authorization": f"Bearer {TOKEN}"}
        base = f"http://127.0.0.1:{port}"
        lease = httpx.post(f"{base}/api/lease", headers=auth).json()["lease_id"]
        httpx.post(
            f"{base}/api/setpoint",
            headers={**auth, "X-Lease": lease},
            json={"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75},
            timeout=30,
        )
        if with_page:
            # The page's address as `roboship serve` prints it: the token in the fragment.
            page = f"{base}/#token={TOKEN}"
            browser = subprocess.Popen(
                [CHROMIUM, *CHROMIUM_ARGS, f"--user-data-dir={tmp / 'chromium'}", page],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
            time.sleep(8.0)  # the page, its uPlot charts and the 3D view's WebGL loaded
        # The window opens once the bare loops have imported numpy and settled.
        t0 = time.perf_counter() + 3.0
        t1 = t0 + DURATION_S
        for name, prio in (("bare_normal", 0), ("bare_fifo", PRIORITY)):
            bare[name] = subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    _BARE_LOOP,
                    str(prio),
                    str(t0),
                    str(t1),
                    str(tmp / name),
                    str(PERIOD_S),
                ],
                env=_env(),
                cwd=ROOT,
            )
        browser_cpu_0 = _group_cpu_s(browser.pid) if browser is not None else 0.0
        latencies, window = asyncio.run(
            _load(port, proc.pid, t0, t1, websockets=variant not in NO_WS_VARIANTS)
        )
        if browser is not None:
            browser_cpus = round((_group_cpu_s(browser.pid) - browser_cpu_0) / (t1 - t0), 2)
        for p in bare.values():
            p.wait(60)
    finally:
        if browser is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(browser.pid, signal.SIGKILL)
            browser.wait(10)
        for p in bare.values():
            if p.poll() is None:
                p.kill()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    # The loop's process writes its ticks as it ends, which may be after the console's.
    deadline = time.monotonic() + 30.0
    while not (tmp / "ticks.bin").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    info = json.loads((tmp / "info.json").read_text())
    server_ticks = np.fromfile(tmp / "ticks.bin", dtype=np.float64)
    loops: dict[str, Any] = {}
    for name in bare:
        rec = json.loads((tmp / name).read_text())
        loops[name] = {
            "promotion": rec["promotion"],
            **_tick_stats(np.array(rec["ticks"]), t0, t1),
            "thread": _thread(
                None if rec["counters"] is None else ThreadCounters(**rec["counters"]), t1 - t0
            ),
        }
    health = window.pop("health")
    promotion = health.get("loop_realtime") or info["wrapper_promotion"] or "normal scheduling"
    loops["server"] = {
        "promotion": promotion,
        "promotion_applied_by": "server setting (/api/health loop_realtime)"
        if "loop_realtime" in health
        else ("bench wrapper" if info["wrapper_promotion"] else "none"),
        "gil_switch_interval_ms": round(info["switch_interval_s"] * 1e3, 3),
        "clock_sleep": VARIANT_OPTIONS[variant][2],
        **_tick_stats(server_ticks, t0, t1),
        "overruns_during_window": window.pop("overruns"),
        "last_work_ms": window.pop("last_work_ms"),
        "thread": window.pop("loop_thread"),
        "self_reported_last_60s_ms": window.pop("loop_self_reported_last_60s"),
        "garbage_collector": _gc_stats(
            np.fromfile(tmp / "ticks.bin.gc", dtype=np.float64), server_ticks, t0, t1
        ),
    }
    lat = np.array(latencies) * 1e3
    server, ref_n, ref_f = loops["server"], loops["bare_normal"], loops["bare_fifo"]

    def ratio(a: dict[str, Any], b: dict[str, Any]) -> float | None:
        if "jitter_p99_ms" not in a or "jitter_p99_ms" not in b:
            return None
        return round(a["jitter_p99_ms"] / max(b["jitter_p99_ms"], 1e-6), 2)

    return {
        "variant": phase,
        "window_s": DURATION_S,
        "machine": window["machine"],
        "viser_messages_received": window["viser_messages_received"],
        "browser_page_open": with_page,
        "browser_cpus": browser_cpus,
        "loops": loops,
        "jitter_p99_ratio": {
            "server_to_bare_normal": ratio(server, ref_n),
            "server_to_bare_fifo": ratio(server, ref_f),
            "bare_fifo_to_bare_normal": ratio(ref_f, ref_n),
        },
        "websocket_latency_ms": {
            "frames": int(lat.size),
            "p50": round(float(np.percentile(lat, 50)), 2) if lat.size else None,
            "p95": round(float(np.percentile(lat, 95)), 2) if lat.size else None,
            "max": round(float(lat.max()), 2) if lat.size else None,
        },
        "goal_met": bool(
            server.get("jitter_p99_ms", 1e9) <= GOAL_JITTER_P99_MS
            and server["overruns_during_window"] == 0
            and lat.size
            and float(np.percentile(lat, 95)) <= GOAL_WS_P95_MS
        ),
        "machine_allows_goal": ref_f.get("jitter_p99_ms", 1e9) <= GOAL_JITTER_P99_MS,
    }


def main() -> None:
    out: dict[str, Any] = {
        "benchmark": "server_under_load",
        "goal": "jitter |period - 10 ms| p99 <= 1 ms, no overrun; websocket latency p95 <= 50 ms",
        "duration_s_per_phase": DURATION_S,
        "websocket_clients": CLIENTS,
        "stalled_clients": 1,
        "viser_clients": 1,
        "browser_page_open_in_every_phase": BROWSER,
        "machine": {
            "arch": platform.machine(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "kernel": platform.release(),
            "preemption": _kernel_preemption(),
            "counters_now": None
            if (m := read_machine_counters()) is None
            else {k: v for k, v in asdict(m).items() if k in ("cpus", "loadavg_1m")},
        },
    }
    if PROBE_S > 0:
        probe = subprocess.run(
            [sys.executable, "-c", _PROBE, str(PROBE_S), str(PRIORITY)],
            env=_env(),
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=PROBE_S + 60,
        )
        out["cpu_availability_probe"] = (
            json.loads(probe.stdout) if probe.returncode == 0 else probe.stderr[-500:]
        )
    out["phases"] = [_phase(v) for v in VARIANTS]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
