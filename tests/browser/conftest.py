"""Browser fixtures: a real ``roboship serve`` on the simulator and Debian's Chromium.

The console runs in its own process (uvicorn, the control loop in real time, the
viser 3D view), exactly as ``make run`` starts it. Chromium is the Debian package
at ``/usr/bin/chromium`` driven by Playwright; no browser is downloaded. Each test
saves a screenshot of its last state under ``artifacts/screenshots/``.
"""

from __future__ import annotations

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
from playwright.sync_api import Browser, ConsoleMessage, Page, Playwright, sync_playwright
from playwright.sync_api import Error as PlaywrightError

from tests.net import free_port
from tests.signals import default_sigint

CHROMIUM = Path(os.environ.get("ROBOSHIP_CHROMIUM", "/usr/bin/chromium"))
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts" / "screenshots"
TOKEN = "browser-token-0123456789abcdef"
#: Flags for a headless Chromium in a closed network, as root in a container.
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
]

# The console subprocess is stopped with SIGINT; CPython may still report the pipes
# it made for exec errors.
pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning")


class Console:
    """``roboship serve`` on the simulator in a subprocess, with an authenticated client."""

    def __init__(self, data_dir: Path) -> None:
        self.port = free_port()
        self.viser_port = free_port()
        self.data_dir = data_dir
        self.token = TOKEN
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = data_dir / "serve.log"
        self._lease: str | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def viser_url(self) -> str:
        return f"http://127.0.0.1:{self.viser_port}"

    def start(self) -> Console:
        env = {**os.environ, "ROBOSHIP_TOKEN": self.token, "ROBOSHIP_DATA_DIR": str(self.data_dir)}
        # The page's tests are not about the loop's watchdog: beside Chromium's software
        # WebGL on a 2-core VM, 5 overruns in a row (the default) stopped the arm mid-test
        # now and then (a setpoint dropped to hold). 50 in a row is half a second late.
        env["ROBOSHIP_OVERRUN_LIMIT"] = "50"
        cmd = [sys.executable, "-m", "server.cli", "serve", "--http-port", str(self.port)]
        cmd += ["--viser-port", str(self.viser_port)]
        with self.log.open("wb") as log:
            self.proc = subprocess.Popen(
                cmd, env=env, stdout=log, stderr=subprocess.STDOUT, preexec_fn=default_sigint
            )
        t0 = time.monotonic()
        while time.monotonic() - t0 < 90:
            if self.proc.poll() is not None:
                raise RuntimeError(f"roboship serve exited:\n{self.log.read_text()}")
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"roboship serve did not start:\n{self.log.read_text()}")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)

    def api(self, method: str, path: str, json: Any = None, lease: bool = False) -> httpx.Response:
        """An authenticated request; ``lease=True`` takes (over) the control lease first."""
        headers = {"Authorization": f"Bearer {self.token}"}
        if lease:
            r = httpx.post(
                f"{self.url}/api/lease/take", json={"holder": "browser tests"}, headers=headers
            )
            r.raise_for_status()
            headers["X-Lease"] = r.json()["lease_id"]
        return httpx.request(method, f"{self.url}{path}", json=json, headers=headers, timeout=60)

    def state(self) -> dict[str, Any]:
        r = httpx.get(f"{self.url}/api/state", timeout=5)
        r.raise_for_status()
        out: dict[str, Any] = r.json()
        return out

    def inject_fault(self, kind: str, servo: int = 0, value: float = 0.0) -> httpx.Response:
        """``POST /api/sim/fault`` (a motion-class command: it takes the lease)."""
        body = {"kind": kind, "servo": servo, "value": value}
        return self.api("POST", "/api/sim/fault", body, lease=True)


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    srv = Console(tmp_path_factory.mktemp("console")).start()
    try:
        yield srv
    finally:
        srv.stop()


# Module scope, not session: Playwright's sync API keeps an event loop running while it
# is open, and asyncio.run() in the tests after the browser ones would refuse to start.
@pytest.fixture(scope="module")
def playwright_session() -> Iterator[Playwright]:
    if not CHROMIUM.is_file():
        pytest.fail(
            f"Chromium not found at {CHROMIUM}: `make test` installs Debian's chromium "
            "package; or set ROBOSHIP_CHROMIUM to a Chromium binary"
        )
    with sync_playwright() as pw:
        yield pw


@pytest.fixture(scope="module")
def browser(playwright_session: Playwright) -> Iterator[Browser]:
    b = playwright_session.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def page(browser: Browser, request: pytest.FixtureRequest) -> Iterator[Page]:
    """A fresh page (its own context, dark colour scheme); errors logged by the page collect in
    ``page.console_errors``; a screenshot of the last state is saved at teardown."""
    # The system's dark setting, so the page is in its control-room theme (the colours
    # the tests of the wall map look for); test_operator.py tries the light one.
    context = browser.new_context(viewport={"width": 1600, "height": 1000}, color_scheme="dark")
    pg = context.new_page()
    errors: list[str] = []

    def on_console(msg: ConsoleMessage) -> None:
        if msg.type == "error":
            errors.append(f"console: {msg.text} ({msg.location})")

    pg.on("console", on_console)
    pg.on("pageerror", lambda exc: errors.append(f"pageerror: {exc}"))
    pg.console_errors = errors  # type: ignore[attr-defined]
    try:
        yield pg
    finally:
        try:
            shot(pg, request.node.name, full_page=False)
        except PlaywrightError as exc:
            # The last-state picture is an artifact, not a verdict: software WebGL in
            # an embedded 3D view can make a screenshot slow on a loaded machine.
            print(f"screenshot of {request.node.name} failed: {exc}")
        finally:
            context.close()


def shot(page: Page, name: str, *, full_page: bool = True) -> Path:
    """Save a screenshot of ``page`` as ``artifacts/screenshots/<name>.png``."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=full_page, timeout=60_000)
    return path
