"""End to end: a real ``roboship serve`` killed with SIGKILL leaves a recording that
``roboship report`` reads and ``roboship recording repair`` makes whole (issue 12,
item 6); a console that cannot listen leaves no recording behind (item 7)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from server.recorder import STATE_TOPIC, ReadStatus, iter_recording
from tests.net import free_port

# The server runs in a subprocess that the test kills -9 on purpose; it must stop within
# seconds of a signal: run with the machine to itself (marker ``alone``).
pytestmark = [
    pytest.mark.filterwarnings(
        "ignore::ResourceWarning", "ignore::pytest.PytestUnraisableExceptionWarning"
    ),
    pytest.mark.alone,
]

TOKEN = "e2e-kill-token-0123456789ab"
REPO = Path(__file__).resolve().parents[2]


def _env() -> dict[str, str]:
    return {
        **os.environ,
        "PYTHONPATH": str(REPO),
        "ROBOSHIP_TOKEN": TOKEN,
        "ROBOSHIP_SCENE": "false",  # no 3D view: no second port to find
    }


def _roboship(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "server.cli", *args],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], str, Path]]:
    port = free_port()
    data = tmp_path / "data"
    log = (tmp_path / "serve.log").open("wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "serve",
            "--backend",
            "sim",
            "--http-port",
            str(port),
            "--data-dir",
            str(data),
        ],
        env=_env(),
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        yield proc, url, data
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        log.close()


def _wait_recording(proc: subprocess.Popen[bytes], url: str) -> dict[str, object]:
    t0 = time.monotonic()
    while time.monotonic() - t0 < 90:
        assert proc.poll() is None, "the console died on its own"
        try:
            health = httpx.get(f"{url}/api/health", timeout=1).json()
            rec = health["recorder"]
            if health["status"] == "ok" and rec["state"] == "recording" and rec["written"] > 50:
                return rec  # type: ignore[no-any-return]
        except (httpx.HTTPError, KeyError, ValueError):
            pass
        time.sleep(0.2)
    raise TimeoutError("the console did not start recording")


def test_a_recording_left_by_kill_9_is_reported_and_repaired(
    server: tuple[subprocess.Popen[bytes], str, Path], tmp_path: Path
) -> None:
    proc, url, _data = server
    rec = _wait_recording(proc, url)
    path = Path(str(rec["file"]))
    time.sleep(2.5)  # a few more flushes: some seconds of 100 Hz snapshots

    # While the console records to it, repairing in place would lose what comes next.
    busy = _roboship("recording", "repair", str(path))
    assert busy.returncode == 2 and "still recording" in busy.stderr, busy

    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    assert proc.returncode == -signal.SIGKILL

    # The symptom: mcap's indexed reader cannot open the unfinished file.
    with open(path, "rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())
    # Our linear read recovers what was flushed before the kill, and stops cleanly.
    status = ReadStatus()
    linear = list(iter_recording(path, status=status))
    n_states = sum(m.topic == STATE_TOPIC for m in linear)
    assert not status.complete and n_states > 100
    seqs = [m.data["seq"] for m in linear if m.topic == STATE_TOPIC]
    assert seqs == sorted(seqs)

    # `roboship report` opens it (figures of the snapshots before the cut).
    report = _roboship("report", str(path), "--out", str(tmp_path / "report"))
    assert report.returncode == 0, report.stderr
    pngs = sorted((tmp_path / "report").glob("*.png"))
    assert len(pngs) >= 3 and "truncated" in report.stderr

    # Repair to another file: the source stays as it was.
    copy = tmp_path / "repaired.mcap"
    out = _roboship("recording", "repair", str(path), "-o", str(copy))
    assert out.returncode == 0, out.stderr
    assert "summary and index" in out.stdout and "tail was dropped" in out.stdout
    with open(path, "rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())
    # Repair in place: mcap's own indexed reader now opens it, with every message.
    inplace = _roboship("recording", "repair", str(path))
    assert inplace.returncode == 0, inplace.stderr
    for repaired in (copy, path):
        with open(repaired, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None
            messages = list(reader.iter_messages())
        assert len(messages) >= len(linear)
        assert summary.statistics.message_count == len(messages)
        assert sum(c.topic == STATE_TOPIC for _s, c, _m in messages) >= n_states
        status = ReadStatus()
        assert len(list(iter_recording(repaired, status=status))) == len(messages)
        assert status.complete
    # Once complete there is nothing to repair.
    again = _roboship("recording", "repair", str(path))
    assert again.returncode == 0 and "already complete" in again.stdout


def test_a_console_that_cannot_listen_leaves_no_recording_and_never_starts_the_loop(
    tmp_path: Path,
) -> None:
    data = tmp_path / "data"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        t0 = time.monotonic()
        # The data directory from the environment (as any deployment may set it).
        result = subprocess.run(
            [sys.executable, "-m", "server.cli", "serve", "--http-port", str(port)],
            env={**_env(), "ROBOSHIP_DATA_DIR": str(data)},
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        elapsed_s = time.monotonic() - t0
    assert result.returncode != 0, result
    assert not list(data.glob("recordings/*.mcap")), list(data.glob("recordings/*"))
    assert "cannot listen" in result.stderr and str(port) in result.stderr
    assert elapsed_s < 60


def test_with_its_bus_gone_the_console_stops_within_3_s_of_sigterm(tmp_path: Path) -> None:
    """The Dynamixel backend on the emulated bus; the bus disappears (the emulator and its
    pty go, as an unplugged USB adapter); SIGTERM must stop the console within 3 s. The
    shutdown park cannot run without a bus, and the driver fails every call at once."""
    from hardware.dynamixel.emulator import EmulatorProcess

    port = free_port()
    emu = EmulatorProcess(baud=1_000_000, seed=0)
    emu.__enter__()
    log = (tmp_path / "serve.log").open("wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "serve",
            "--backend",
            "dynamixel",
            "--port",
            emu.port,
            "--http-port",
            str(port),
            "--data-dir",
            str(tmp_path / "data"),
        ],
        env=_env(),
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        url = f"http://127.0.0.1:{port}"
        t0 = time.monotonic()
        cycles = 0
        while time.monotonic() - t0 < 90 and cycles < 100:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()
            with contextlib.suppress(httpx.HTTPError, KeyError, ValueError):
                cycles = httpx.get(f"{url}/api/health", timeout=1).json()["cycles"]
            time.sleep(0.2)
        assert cycles >= 100, "the console did not run on the bus"
        emu.close()  # the bus is gone
        time.sleep(0.5)
        assert proc.poll() is None
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(10)
        took_s = time.monotonic() - t_term
        assert proc.poll() is not None and took_s < 3.0, f"stopped after {took_s:.1f} s"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        log.close()
        emu.close()
