"""Benchmark: the console's loop timing with the recorder's Foxglove extras on and off.
Prints JSON.

Four in-process consoles (TestClient: the lifespan, the loop on the simulator, recording
on), alternating extras on/off, 40 s each after 5 s of warm-up; per run the loop's own
period statistics over its last minute (p50, p99, max) and the overruns in the 40 s.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

import server.app as app_mod
from server.settings import Settings

REAL: Callable[..., Any] = app_mod.recording_extras


def one(extras: bool) -> dict[str, Any]:
    app_mod.recording_extras = REAL if extras else (lambda *a, **k: None)  # type: ignore[assignment]
    with tempfile.TemporaryDirectory() as d:
        s = Settings(
            data_dir=Path(d),
            token="ab-token-0123456789",
            scene=False,
            planner=False,
            allowed_hosts=["testserver"],
            overrun_limit=10**6,
        )
        with TestClient(app_mod.create_app(s)) as c:
            time.sleep(5)
            o0 = c.get("/api/state").json()["loop"]
            time.sleep(40)
            loop = c.get("/api/state").json()["loop"]
    return {
        "extras": extras,
        "p50_ms": round(loop["period_p50_s"] * 1e3, 3),
        "p99_ms": round(loop["period_p99_s"] * 1e3, 3),
        "max_ms": round(loop["period_max_s"] * 1e3, 2),
        "overruns_per_40s": loop["overruns"] - o0["overruns"],
        "ticks": loop["cycles"] - o0["cycles"],
    }


if __name__ == "__main__":
    print(json.dumps([one(e) for e in (True, False, True, False)]))
