"""The state WebSocket: frames at ``ws_rate_hz``, and the loop's events on request."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.console import Console

router = APIRouter(tags=["ws"])
log = logging.getLogger(__name__)


@router.websocket("/ws/state")
async def ws_state(websocket: WebSocket, events: bool = False) -> None:
    """JSON snapshots at ``ws_rate_hz``. Each client gets the latest state only: a slow
    client drops frames and never slows the loop or the others.

    With ``?events=true`` the loop's events since the client connected come too, each as
    ``{"type": "event", "event": {...}}`` before the next state frame: recover outcomes,
    refused commands with their reason, stage changes, alarms, stall verdicts (events
    are never dropped for a client that keeps up within the loop's last 1000).
    """
    console: Console = websocket.app.state.console
    origin = websocket.headers.get("origin")
    if origin is not None and not _origin_allowed(origin, websocket, console):
        await websocket.close(code=1008, reason="origin not allowed")
        return
    await websocket.accept()
    broadcaster = _broadcaster(websocket, console)
    subscriber = broadcaster.subscribe()
    sent_seq = -1
    mark = console.loop.events_since(0)[0]
    try:
        while True:
            await subscriber.wake.wait()
            subscriber.wake.clear()
            if events:
                mark, new = console.loop.events_since(mark)
                for event in new:
                    text = json.dumps({"type": "event", "event": event})
                    async with asyncio.timeout(SEND_TIMEOUT_S):
                        await websocket.send_text(text)
            if subscriber.seq != sent_seq:
                sent_seq = subscriber.seq
                async with asyncio.timeout(SEND_TIMEOUT_S):
                    await websocket.send_text(subscriber.text)
    except (TimeoutError, WebSocketDisconnect, RuntimeError):
        with contextlib.suppress(Exception):
            await websocket.close()
    finally:
        broadcaster.unsubscribe(subscriber)


SEND_TIMEOUT_S = 2.0  # a client that takes longer to accept one frame is closed


class _Subscriber:
    """One client's slot: the latest frame's text and sequence number, and a wake-up."""

    __slots__ = ("seq", "text", "wake")

    def __init__(self) -> None:
        self.seq = -1
        self.text = ""
        self.wake = asyncio.Event()


class FrameBroadcaster:
    """One task paces the state frames for every client of a console.

    Every ``1 / ws_rate_hz`` it takes the loop's latest snapshot, serialises it once, and
    puts the same text in every client's slot, overwriting a frame a slow client has not
    sent yet (it drops frames; it never slows the others or the loop), then wakes each
    client's sender. So every client is offered the same snapshots at the same moments
    (a plot on the page and a planner's log share their points), and a hundred clients
    cost one timer and one serialisation per frame, not a hundred. The clients are woken
    every period even when no new snapshot came (a stopped loop), so events still flow.
    The task runs while there are clients and ends with the last one.
    """

    def __init__(self, console: Console) -> None:
        self._console = console
        self._period_s = 1.0 / console.settings.ws_rate_hz
        self._subscribers: set[_Subscriber] = set()
        self._task: asyncio.Task[None] | None = None

    def subscribe(self) -> _Subscriber:
        subscriber = _Subscriber()
        self._subscribers.add(subscriber)
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="ws-frames")
        return subscriber

    def unsubscribe(self, subscriber: _Subscriber) -> None:
        self._subscribers.discard(subscriber)

    async def _run(self) -> None:
        clock = asyncio.get_running_loop().time
        deadline = clock()
        seq, text = -1, ""
        failures = 0
        while self._subscribers:
            snap = self._console.loop.latest()
            if snap is not None and snap.seq != seq:
                try:
                    text = self._console.frame(snap)
                    seq = snap.seq
                except Exception:  # one snapshot that does not serialise: log, go on
                    failures += 1
                    if failures == 1 or failures % 1000 == 0:
                        log.exception("state frame %d failed (%d times)", snap.seq, failures)
            for subscriber in self._subscribers:
                subscriber.seq, subscriber.text = seq, text
                subscriber.wake.set()
            deadline = next_frame_deadline(deadline, clock(), self._period_s)
            await asyncio.sleep(max(0.0, deadline - clock()))


def _broadcaster(websocket: WebSocket, console: Console) -> FrameBroadcaster:
    """The app's one broadcaster (made by the first client, in the event loop's thread)."""
    state = websocket.app.state
    broadcaster: FrameBroadcaster | None = getattr(state, "ws_frames", None)
    if broadcaster is None:
        broadcaster = FrameBroadcaster(console)
        state.ws_frames = broadcaster
    return broadcaster


def next_frame_deadline(deadline_s: float, now_s: float, period_s: float) -> float:
    """When a client's next frame is due: one period after the last deadline, so the
    time spent sending does not stretch the period (``ws_rate_hz`` frames a second, not
    fewer; a frame a little late is sent at once and the next keeps the phase); a client
    that fell a whole period behind (a slow reader, a busy event loop) starts again
    from now, dropping the missed frames instead of sending a burst of stale ones."""
    following = deadline_s + period_s
    return following if following > now_s - period_s else now_s


def _origin_allowed(origin: str, websocket: WebSocket, console: Console) -> bool:
    host = websocket.headers.get("host", "")
    allowed = {f"http://{host}", f"https://{host}", *console.settings.allowed_origins}
    return origin in allowed
