"""The state WebSocket's one broadcaster (server/routes/ws.py::FrameBroadcaster): every
client offered the same frame, a snapshot that does not serialise logged and skipped
(the clients keep being woken and get the next one), the task gone with the last
client. The served end to end (a real uvicorn and WebSockets) is in tests/e2e."""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import pytest

from server.routes.ws import FrameBroadcaster


@dataclass
class _Snap:
    seq: int


class _Console:
    """What the broadcaster reads of a console: the loop's latest snapshot, its frame."""

    def __init__(self, bad_seq: int) -> None:
        self.seq = 0
        self.bad_seq = bad_seq
        self.settings = SimpleNamespace(ws_rate_hz=100.0)
        self.loop = SimpleNamespace(latest=lambda: _Snap(self.seq))

    def frame(self, snap: Any) -> str:
        if snap.seq == self.bad_seq:
            raise ValueError("not JSON-able")
        return f"frame {snap.seq}"


def test_every_client_gets_the_same_frame_and_a_bad_snapshot_is_skipped(
    caplog: pytest.LogCaptureFixture,
) -> None:
    console = _Console(bad_seq=2)

    async def run() -> tuple[list[list[str]], bool]:
        broadcaster = FrameBroadcaster(console)  # type: ignore[arg-type]
        subs = [broadcaster.subscribe(), broadcaster.subscribe()]
        seen: list[list[str]] = [[], []]
        for seq in (1, 2, 3):
            console.seq = seq
            for k, sub in enumerate(subs):
                await asyncio.wait_for(sub.wake.wait(), 1.0)
                sub.wake.clear()
                await asyncio.wait_for(sub.wake.wait(), 1.0)  # a whole period on this seq
                sub.wake.clear()
                seen[k].append(sub.text)
        task = broadcaster._task
        for sub in subs:
            broadcaster.unsubscribe(sub)
        assert task is not None
        await asyncio.wait_for(task, 1.0)  # ends with the last client
        return seen, task.done()

    with caplog.at_level(logging.ERROR, logger="server.routes.ws"):
        seen, ended = asyncio.run(run())
    assert seen[0] == seen[1] == ["frame 1", "frame 1", "frame 3"]  # 2 kept the last good one
    assert ended
    assert any("state frame 2 failed" in r.getMessage() for r in caplog.records)
