"""The console's shared state is safe from the threads that touch it: setpoint ids from
pool threads and the event loop, missions handed from a pool thread to the runner."""

from __future__ import annotations

import asyncio
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.console import Console
from server.settings import Settings
from tests.server.test_api import TOKEN, lease, wait_for


def _bare_console(**fields: Any) -> Console:
    """A console with nothing behind it: only its own state is exercised."""
    blank: dict[str, Any] = dict.fromkeys(
        ("settings", "tank", "arm", "loop", "gate", "store", "recorder")
    )
    return Console(**{**blank, **fields})


@pytest.fixture
def fast_switching() -> Iterator[None]:
    """Threads switch as often as the interpreter allows: a race shows up at once."""
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        yield
    finally:
        sys.setswitchinterval(interval)


def test_setpoint_ids_are_distinct_from_many_threads(fast_switching: None) -> None:
    console = _bare_console()
    n_threads, per_thread = 8, 2000
    barrier = threading.Barrier(n_threads)

    def take() -> list[str]:
        barrier.wait()
        return [console.next_setpoint_id() for _ in range(per_thread)]

    with ThreadPoolExecutor(n_threads) as pool:
        ids = [i for batch in pool.map(lambda _: take(), range(n_threads)) for i in batch]
    assert len(set(ids)) == len(ids) == n_threads * per_thread
    assert console.setpoint_counter == n_threads * per_thread


def test_a_mission_queued_from_a_pool_thread_wakes_the_runner_at_once() -> None:
    """``enqueue_mission`` from another thread goes through the event loop: the waiting
    ``get`` wakes within milliseconds (a bare ``put_nowait`` from a thread neither is
    safe nor wakes a loop that is waiting in its selector)."""

    async def scenario() -> tuple[list[str], float]:
        console = _bare_console(aio_loop=asyncio.get_running_loop())
        got: list[str] = []
        t_put: list[float] = []

        async def runner() -> None:
            while len(got) < 20:
                got.append(await console.mission_queue.get())

        task = asyncio.create_task(runner())
        await asyncio.sleep(0.05)  # the runner waits; the loop sleeps in its selector

        def put_all() -> None:
            for i in range(20):
                console.enqueue_mission(f"m-{i}")
            t_put.append(time.monotonic())

        threading.Thread(target=put_all).start()
        await asyncio.wait_for(task, timeout=5.0)
        return got, time.monotonic() - t_put[0]

    got, latency_s = asyncio.run(scenario())
    assert got == [f"m-{i}" for i in range(20)]  # all of them, in order
    assert latency_s < 0.5, latency_s


def test_enqueue_on_the_event_loop_puts_at_once() -> None:
    async def scenario() -> str:
        console = _bare_console(aio_loop=asyncio.get_running_loop())
        console.enqueue_mission("m-1")
        return console.mission_queue.get_nowait()

    assert asyncio.run(scenario()) == "m-1"


def test_many_concurrent_setpoint_posts_get_distinct_ids(tmp_path: Path) -> None:
    """Through the app: sync routes on FastAPI's thread pool, all at once. (Eight IK
    solves at once starve the loop thread of the GIL: its watchdog is off here, this is
    about the ids; so is the lease's longest life: 32 solves took 21 s beside two other
    test workers, past the default 10 s since the only heartbeat, the lease taken.)"""
    settings = Settings(
        data_dir=tmp_path,
        token=TOKEN,
        record=False,
        scene=False,
        allowed_hosts=["testserver"],
        overrun_limit=1_000_000,
        lease_ttl_s=60.0,
    )
    with TestClient(create_app(settings)) as client:
        headers = lease(client)
        wait_for(client, lambda s: s["q_rad"] is not None)
        body = {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75}
        with ThreadPoolExecutor(8) as pool:
            answers = list(
                pool.map(
                    lambda _: client.post("/api/setpoint", json=body, headers=headers), range(32)
                )
            )
        refused = [r.text for r in answers if r.status_code != 202]
        assert not refused, refused
        ids = [r.json()["id"] for r in answers]
        assert sorted(ids, key=lambda i: int(i[3:])) == [f"sp-{i}" for i in range(1, 33)]
