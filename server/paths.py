"""Where the console finds its files at run time, whatever the working directory.

* :func:`web_dir`: the operator page. The repository keeps it at the top level
  (``web/``); a wheel carries the same files inside the ``server`` package as
  ``server/web/`` (the ``server.web`` mapping in ``setup.py``), so one lookup serves a
  checkout, an editable install and a wheel install alike.
* :func:`default_data_dir`: missions, recordings and the calibrated hardware file, in
  the platform's per-user data directory (XDG), never next to wherever the console
  happened to be started.

Nothing here is computed at import time.
"""

from __future__ import annotations

import os
from pathlib import Path

APP_NAME = "roboship"
#: The ``server`` package directory (site-packages/server in a wheel install).
PACKAGE_DIR = Path(__file__).resolve().parent
#: The hardware file that ``roboship calibrate --write`` writes into the data directory;
#: the console reads it from there when no hardware file is configured.
CALIBRATED_HARDWARE_FILE = "arm.toml"


def web_dir() -> Path:
    """The directory holding the operator page (``index.html``, ``style.css``, ``js/``).

    Returns:
        ``server/web`` inside the installed package (a wheel) if it holds
        ``index.html``, else the repository's top-level ``web/`` beside the package
        (a checkout or an editable install); if neither does, the packaged location
        (the app then serves the API without the page).
    """
    packaged = PACKAGE_DIR / "web"
    for candidate in (packaged, PACKAGE_DIR.parent / "web"):
        if (candidate / "index.html").is_file():
            return candidate
    return packaged


def default_data_dir() -> Path:
    """The per-user data directory: ``$XDG_DATA_HOME/roboship``, else
    ``~/.local/share/roboship`` (the XDG Base Directory default; a relative
    ``XDG_DATA_HOME`` is ignored, as the specification says).

    Overridden by ``--data-dir`` or ``ROBOSHIP_DATA_DIR``.
    """
    xdg = os.environ.get("XDG_DATA_HOME", "")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".local" / "share"
    return base / APP_NAME


def calibrated_hardware_file(data_dir: Path) -> Path:
    """Where ``roboship calibrate --write`` puts the hardware file by default."""
    return data_dir / CALIBRATED_HARDWARE_FILE


def resolve_data_dir(given: str | Path | None = None) -> Path:
    """The data directory a command uses: ``given`` (``--data-dir``), else
    ``ROBOSHIP_DATA_DIR``, else :func:`default_data_dir`; ``~`` expanded, absolute."""
    chosen = given or os.environ.get("ROBOSHIP_DATA_DIR") or default_data_dir()
    return Path(chosen).expanduser().absolute()
