"""``roboship`` as a user meets it: version, log level, bad settings, Ctrl-C.

Every test runs the real command line in a subprocess (its own environment, data
directory and working directory), as a shell would.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import httpx
import pytest

from tests.net import free_port
from tests.signals import default_sigint

REPO = Path(__file__).resolve().parents[2]


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("ROBOSHIP_")}
    env["XDG_DATA_HOME"] = str(tmp_path / "xdg")
    env["PYTHONPATH"] = str(REPO)
    env.update(extra)
    return env


def _roboship(
    tmp_path: Path, *args: str, env: dict[str, str] | None = None, timeout: float = 120
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "server.cli", *args],
        env=env if env is not None else _env(tmp_path),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def test_version_comes_from_the_package_metadata(tmp_path: Path) -> None:
    out = _roboship(tmp_path, "--version")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"roboship {metadata.version('roboship')}"


def test_log_level_option_and_environment(tmp_path: Path) -> None:
    missing = str(tmp_path / "none.mcap")
    quiet = _roboship(tmp_path, "recording", "repair", missing)
    assert quiet.returncode == 2 and "DEBUG" not in quiet.stderr
    for args, env in (
        (("--log-level", "debug", "recording", "repair", missing), _env(tmp_path)),
        (("recording", "repair", missing, "--log-level", "DEBUG"), _env(tmp_path)),
        (("recording", "repair", missing), _env(tmp_path, ROBOSHIP_LOG_LEVEL="debug")),
    ):
        loud = _roboship(tmp_path, *args, env=env)
        assert loud.returncode == 2, loud.stderr
        assert re.search(r"DEBUG server\.cli: roboship recording", loud.stderr), loud.stderr
    # The global option before a command whose options are its own.
    report = _roboship(tmp_path, "--log-level", "debug", "report", missing)
    assert report.returncode == 2 and "DEBUG server.cli: roboship report" in report.stderr


def _one_line(out: subprocess.CompletedProcess[str]) -> str:
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    assert "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    return lines[0]


BAD_TANK = "walls = 3\n"
BAD_ARM = "[bus]\nbaud = 'fast'\n"


@pytest.mark.parametrize(
    ("env", "files", "args", "expected"),
    [
        ({"ROBOSHIP_HTTP_PORT": "abc"}, {}, (), ["ROBOSHIP_HTTP_PORT='abc'", "integer"]),
        ({"ROBOSHIP_MODE": "turbo"}, {}, (), ["ROBOSHIP_MODE='turbo'", "'improved' or 'seed'"]),
        ({"ROBOSHIP_PERIOD_S": "0"}, {}, (), ["ROBOSHIP_PERIOD_S='0'", "greater than"]),
        ({"ROBOSHIP_ALLOWED_ORIGINS": "a,b"}, {}, (), ["ROBOSHIP_ALLOWED_ORIGINS", "JSON"]),
        ({"ROBOSHIP_LOG_LEVEL": "loud"}, {}, (), ["ROBOSHIP_LOG_LEVEL='loud'", "debug, info"]),
        ({}, {"c.toml": 'mode = "turbo"\n'}, ("--config", "c.toml"), ["c.toml: mode", "turbo"]),
        ({}, {"c.toml": "colour = 3\n"}, ("--config", "c.toml"), ["c.toml: colour", "not a"]),
        ({}, {"c.toml": "mode = \n"}, ("--config", "c.toml"), ["c.toml", "not valid TOML"]),
        ({}, {}, ("--config", "none.toml"), ["none.toml", "not found"]),
        ({"ROBOSHIP_TANK_FILE": "tank.toml"}, {"tank.toml": BAD_TANK}, (), ["tank.toml", "rail"]),
        ({"ROBOSHIP_TANK_FILE": "gone.toml"}, {}, (), ["gone.toml", "not found"]),
        (
            {"ROBOSHIP_HARDWARE_FILE": "arm.toml", "ROBOSHIP_BACKEND": "dynamixel"},
            {"arm.toml": BAD_ARM},
            ("--port", "/dev/null"),
            ["arm.toml: bus.baud", "int"],
        ),
    ],
)
def test_a_bad_setting_or_file_is_one_line_naming_it_and_exit_2(
    tmp_path: Path,
    env: dict[str, str],
    files: dict[str, str],
    args: tuple[str, ...],
    expected: list[str],
) -> None:
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    # A free port in case it started after all (an explicit --http-port beats the env).
    port = [] if "ROBOSHIP_HTTP_PORT" in env else ["--http-port", str(free_port())]
    out = _roboship(tmp_path, "serve", *port, *args, env=_env(tmp_path, **env), timeout=60)
    line = _one_line(out)
    for part in expected:
        assert part in line, line
    assert not (tmp_path / "xdg").exists()  # refused before anything was created


def test_simulate_with_a_bad_tank_file_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "tank.toml").write_text(BAD_TANK)
    out = _roboship(tmp_path, "simulate", "--wall", "floor", "--at", "1,1", "--tank", "tank.toml")
    assert "tank.toml: rail" in _one_line(out)


def test_simulate_on_the_dynamixel_backend_never_falls_back_to_the_simulator(
    tmp_path: Path,
) -> None:
    """``--backend dynamixel`` was parsed and then dropped: the run went to the simulator."""
    out = _roboship(
        tmp_path,
        *("simulate", "--backend", "dynamixel", "--port", str(tmp_path / "ttyUSB9")),
        *("--wall", "inner_hull", "--at", "0.9,0.75", "--duration", "1"),
    )
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert "ttyUSB9" in out.stderr and "Traceback" not in out.stderr
    assert "setpoint inner_hull" not in out.stdout


def test_serve_on_a_port_that_does_not_exist_is_one_line_and_exit_2(tmp_path: Path) -> None:
    """Checked before anything starts: the driver's own message came out of uvicorn's
    startup below a traceback."""
    out = _roboship(
        tmp_path,
        *("serve", "--backend", "dynamixel", "--port", str(tmp_path / "ttyUSB9")),
        *("--http-port", "0", "--data-dir", str(tmp_path / "data")),
    )
    assert out.returncode == 2, (out.stdout, out.stderr)
    line = _one_line(out)
    assert "ttyUSB9 does not exist" in line and "dialout" in line
    assert "Traceback" not in out.stderr and "RoboShip console on" not in out.stdout


def _wait_for(predicate: object, what: str, proc: subprocess.Popen[bytes], log: Path) -> None:
    assert callable(predicate)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode} before {what}:\n{log.read_text()}")
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"no {what} within 120 s:\n{log.read_text()}")


def _healthy(url: str) -> bool:
    try:
        return httpx.get(f"{url}/api/health", timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


#: A lock-step run ends at latch + settle or at the duration, far faster than real time.
LONG = ("--duration", "900", "--settle", "900")


@pytest.fixture(scope="module")
def compiled_kernels() -> None:
    """The simulator's numba kernels compiled and cached before the Ctrl-C tests: a
    SIGINT that lands in the middle of a JIT compile is swallowed by llvmlite's ctypes
    callback ("Exception ignored on calling ctypes callback function"), so the command
    would go on (a second Ctrl-C stops it); that is numba's, not what is tested here."""
    from hardware.sim import warm_up

    warm_up()


@pytest.mark.usefixtures("compiled_kernels")
@pytest.mark.parametrize(
    ("args", "delay_s"),
    [
        (("serve", "--viser-port", "PORT2", "--http-port", "PORT"), 0.0),
        (("simulate", "--wall", "inner_hull", "--at", "0.9,0.75", *LONG), 2.0),
        (("campaign", "--n", "200"), 2.0),
        # While it still imports: a KeyboardInterrupt through an exec() made CPython
        # end the process with SIGINT (-2) after it had been caught.
        (("campaign", "--n", "50"), 0.4),
        (("emulate-bus", "--baud", "1000000"), 2.0),
    ],
    ids=["serve", "simulate", "campaign", "campaign-importing", "emulate-bus"],
)
def test_ctrl_c_exits_130_without_a_traceback(
    tmp_path: Path, args: tuple[str, ...], delay_s: float
) -> None:
    port, port2 = free_port(), free_port()
    argv = [str(port) if a == "PORT" else str(port2) if a == "PORT2" else a for a in args]
    log = tmp_path / "stderr.log"
    with log.open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "--log-level", "debug", *argv],
            env=_env(tmp_path),
            cwd=tmp_path,
            stdin=subprocess.PIPE,  # the bus emulator reads commands from it until EOF
            stdout=subprocess.DEVNULL,
            stderr=err,
            preexec_fn=default_sigint,  # Ctrl-C reaches it however the suite was started
        )
    try:
        if args[0] == "serve":
            url = f"http://127.0.0.1:{port}"
            _wait_for(lambda: _healthy(url), "a healthy console", proc, log)
        else:
            started = f"roboship {args[0]}"
            _wait_for(lambda: started in log.read_text(), "the start line", proc, log)
            time.sleep(delay_s)
        assert proc.poll() is None, log.read_text()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        assert proc.stdin is not None
        proc.stdin.close()
    stderr = log.read_text()
    assert code == 130, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    assert stderr.rstrip().endswith("roboship: interrupted"), stderr


def test_no_library_module_configures_logging() -> None:
    """Only the entry points set handlers or levels: the CLI (``server.cli.configure_logging``)
    and the loop's process (``server.loop_process._child_logging``, at the CLI's levels)."""
    pattern = re.compile(
        r"basicConfig|dictConfig|fileConfig|addHandler|\.handlers\b|getLogger\([^)]*\)\.setLevel"
    )
    child = (REPO / "server" / "loop_process.py").read_text()
    child_entry = child[child.index("def _child_logging(") :]
    child_entry = child_entry[: child_entry.index("\ndef ")]
    offenders = [
        f"{path.relative_to(REPO)}:{n}: {line.strip()}"
        for package in ("controller", "hardware", "server")
        for path in sorted((REPO / package).rglob("*.py"))
        if path != REPO / "server" / "cli.py"
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
        and not (path.name == "loop_process.py" and line in child_entry.splitlines())
    ]
    assert not offenders, offenders
    assert len([line for line in child_entry.splitlines() if pattern.search(line)]) == 2
    cli = (REPO / "server" / "cli.py").read_text()
    assert cli.count("configure_logging(") == 2  # defined once, called once (in main)


def test_ctrl_c_while_the_native_extensions_import_waits_for_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A SIGINT during OMPL's import is held until the import is done, then raised
    (inside nanobind's module initialisation it aborted the process: exit -6)."""
    from server import cli

    done: list[bool] = []

    def imports() -> None:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # an unheld handler would raise here
        done.append(True)

    monkeypatch.setattr(cli, "_native_imports", imports)
    # SIGINT as a shell's foreground command has it (a pytest-xdist worker, like any
    # process started in the background, inherits it ignored, which _Interrupt keeps).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with cli._Interrupt() as interrupt:
            with pytest.raises(KeyboardInterrupt):
                cli._import_native_extensions()
            assert done == [True] and interrupt.seen
            # Without a SIGINT the imports just happen.
            done.clear()
            monkeypatch.setattr(cli, "_native_imports", lambda: done.append(True))
            cli._import_native_extensions()
            assert done == [True]
    finally:
        signal.signal(signal.SIGINT, previous)
