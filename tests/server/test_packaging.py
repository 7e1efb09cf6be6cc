"""A wheel, installed into a fresh virtualenv, serves the operator page.

The wheel is built from a copy of the tree (so the build leaves nothing in the
checkout) without build isolation and installed with ``--no-deps``; the fresh venv
sees the project venv's third-party packages through a ``.pth`` path line and copies
of that venv's ``.pth`` hooks, all but the editable install's (so the ``roboship``
there is not picked up). Nothing is downloaded. The console is then
started from that venv, in an empty working directory, with no ``ROBOSHIP_*``
settings: it must serve ``/`` and ``/static/js/main.js`` from the package and keep
its data in the XDG data directory.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import httpx

from tests.net import free_port
from tests.signals import default_sigint

REPO = Path(__file__).resolve().parents[2]


def _copy_tree(dest: Path) -> None:
    """The source tree as git sees it (tracked and new files), else (an unpacked
    archive) everything but the venv and the build leftovers."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        ignore = shutil.ignore_patterns(".*", "build", "*.egg-info", "__pycache__", "artifacts")
        shutil.copytree(REPO, dest, ignore=ignore)
        return
    for name in out.stdout.splitlines():
        if (REPO / name).is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, dest / name)


def _run(*args: str | Path, cwd: Path, env: dict[str, str]) -> str:
    out = subprocess.run(
        [str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, (args, out.stdout, out.stderr)
    return out.stdout


def test_a_wheel_install_serves_the_page_and_keeps_data_in_the_xdg_dir(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("ROBOSHIP_")}
    env.pop("PYTHONPATH", None)
    env["PIP_NO_INDEX"] = "1"  # nothing to fetch: fail rather than download
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    src = tmp_path / "src"
    _copy_tree(src)
    dist = tmp_path / "dist"
    _run(
        *(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation"),
        *("-w", dist, src),
        cwd=tmp_path,
        env=env,
    )
    (wheel,) = dist.glob("roboship-*.whl")

    venv = tmp_path / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp_path, env=env)
    python = venv / "bin" / "python"
    site = Path(
        _run(python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))", cwd=tmp_path,
             env=env).strip()
    )  # fmt: skip
    # The project venv's packages, then its .pth hooks (cmeel's, for pinocchio) but not
    # the editable roboship's; .pth files run in name order, so this one first.
    deps = Path(sysconfig.get_path("purelib"))
    (site / "00-project-deps.pth").write_text(f"{deps}\n")
    for pth in deps.glob("*.pth"):
        if not pth.name.startswith("__editable__"):
            shutil.copy2(pth, site / pth.name)
    _run(
        *(sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", wheel),
        cwd=tmp_path,
        env=env,
    )

    work = tmp_path / "work"  # an empty working directory, not the checkout
    work.mkdir()
    env["XDG_DATA_HOME"] = str(tmp_path / "xdg")
    roboship = venv / "bin" / "roboship"
    where = _run(python, "-c", "from server.paths import web_dir; print(web_dir())", cwd=work,
                 env=env).strip()  # fmt: skip
    assert Path(where) == site / "server" / "web", where
    assert (Path(where) / "index.html").is_file() and (Path(where) / "js" / "main.js").is_file()
    assert _run(roboship, "--version", cwd=work, env=env).strip() == "roboship 0.1.0"

    port = free_port()
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [roboship, "serve", "--http-port", str(port), "--viser-port", str(free_port())],
            cwd=work,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            preexec_fn=default_sigint,  # Ctrl-C reaches it however the suite was started
        )
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.monotonic()
        while True:
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() - t0 < 120, log.read_text()
            try:
                if httpx.get(f"{url}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.3)
        page = httpx.get(f"{url}/", timeout=10)
        assert page.status_code == 200, (page.headers, log.read_text())
        assert "text/html" in page.headers["content-type"]
        assert page.text == (src / "web" / "index.html").read_text()
        js = httpx.get(f"{url}/static/js/main.js", timeout=10)
        assert js.status_code == 200 and "javascript" in js.headers["content-type"]
        assert js.text == (src / "web" / "js" / "main.js").read_text()
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 130, log.read_text()
    data = tmp_path / "xdg" / "roboship"
    assert (data / "missions.sqlite").is_file(), log.read_text()
    assert f"data in {data}" in log.read_text()
    assert list(work.iterdir()) == []  # nothing follows the working directory
