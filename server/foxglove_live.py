"""``roboship serve --foxglove [PORT]``: Foxglove's WebSocket server beside the console.

Foxglove (app or desktop: "Open connection" → "Foxglove WebSocket" →
``ws://HOST:PORT``) sees the same channels a recording carries (:mod:`server.foxglove_view`:
``/tf``, ``/joint_states``, ``/scene``, ``/robot_description``) plus ``/state``, live.

The loop's sink only stores the latest snapshot (no work on the loop thread); a publisher
thread of its own turns it into messages at most ``rate_hz`` times a second and logs them
through foxglove-sdk (its server runs in the SDK's own threads). ``/scene`` and
``/robot_description`` are sent again every ``latch_period_s``, as a client that connects
later must get them (the protocol has no latched topics).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

from server.foxglove_view import (
    JOINTS_TOPIC,
    ROBOT_DESCRIPTION_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    FoxgloveView,
    channel_schemas,
)
from server.loop import Snapshot
from server.recorder import STATE_SCHEMA, STATE_TOPIC, _dumps
from server.wire import frame_dict

log = logging.getLogger(__name__)

#: Default port of ``--foxglove`` (Foxglove's own default).
DEFAULT_PORT = 8765


class FoxgloveLive:
    """Publishes the console's state to Foxglove over its WebSocket protocol.

    Args:
        view: Builds the messages (owned by this object's thread).
        host: Bind address.
        port: TCP port (0: any free one, see :attr:`port`).
        rate_hz: Most state messages per second.
        latch_period_s: ``/scene`` and ``/robot_description`` again this often [s].
    """

    def __init__(
        self,
        view: FoxgloveView,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        rate_hz: float = 30.0,
        latch_period_s: float = 2.0,
    ) -> None:
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"foxglove port must be 0..65535 (got {port!r})")
        self.view = view
        self.host = host
        self.requested_port = int(port)
        self.period_s = 1.0 / float(rate_hz)
        self.latch_period_s = float(latch_period_s)
        self._latest: Snapshot | None = None
        self._fresh = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._channels: dict[str, Any] = {}
        self._context: Any = None
        self.published = 0

    @property
    def port(self) -> int:
        """The port the server listens on (after :meth:`start`)."""
        return int(self._server.port) if self._server is not None else self.requested_port

    def start(self) -> None:
        """Start the WebSocket server and the publisher thread.

        Raises:
            RuntimeError: The server could not listen (port taken...).
        """
        import foxglove

        # Kept: the channels close when their context is collected.
        context = self._context = foxglove.Context()
        for topic, schema in (*channel_schemas(), (STATE_TOPIC, STATE_SCHEMA)):
            self._channels[topic] = foxglove.Channel(
                topic,
                schema=foxglove.Schema(
                    name=str(schema["title"]),
                    encoding="jsonschema",
                    data=json.dumps(schema).encode(),
                ),
                message_encoding="json",
                context=context,
            )
        try:
            self._server = foxglove.start_server(
                name="RoboShip console", host=self.host, port=self.requested_port, context=context
            )
        except Exception as exc:
            raise RuntimeError(
                f"Foxglove live view: cannot listen on {self.host}:{self.requested_port}: "
                f"{exc} (choose another port: --foxglove PORT)"
            ) from None
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()
        log.info("Foxglove live view on ws://%s:%d", self.host, self.port)

    def put(self, snapshot: Snapshot) -> None:
        """The loop's sink: keep the newest snapshot (no work here)."""
        self._latest = snapshot
        self._fresh.set()

    def stop(self) -> None:
        self._stop.set()
        self._fresh.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self._server is not None:
            try:
                self._server.stop()
            except Exception:
                log.exception("Foxglove live view: stopping the server failed")

    def _run(self) -> None:
        last_latch = -float("inf")
        failures = 0
        while not self._stop.is_set():
            self._fresh.wait(1.0)
            self._fresh.clear()
            if self._stop.is_set():
                return
            t0 = time.monotonic()
            try:
                now_ns = time.time_ns()
                if t0 - last_latch >= self.latch_period_s:
                    last_latch = t0
                    self._log(ROBOT_DESCRIPTION_TOPIC, self.view.robot_description(), now_ns)
                    self._log(SCENE_TOPIC, self.view.scene(now_ns), now_ns)
                snapshot = self._latest
                if snapshot is not None:
                    frame = frame_dict(snapshot)
                    self._log(STATE_TOPIC, frame, now_ns)
                    tf = self.view.transforms(frame, now_ns)
                    if tf is not None:
                        self._log(TF_TOPIC, tf, now_ns)
                    joints = self.view.joint_states(frame, now_ns)
                    if joints is not None:
                        self._log(JOINTS_TOPIC, joints, now_ns)
                    self.published += 1
            except Exception:
                failures += 1
                if failures == 1 or failures % 1000 == 0:
                    log.exception("Foxglove live view: publishing failed (%d times)", failures)
            self._stop.wait(max(self.period_s - (time.monotonic() - t0), 0.0))

    def _log(self, topic: str, message: dict[str, Any], t_ns: int) -> None:
        self._channels[topic].log(_dumps(message), log_time=t_ns)
