"""Settings: defaults < TOML file < ROBOSHIP_* environment < explicit overrides."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from server.settings import Settings


def test_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    file = tmp_path / "console.toml"
    file.write_text('mode = "seed"\nhttp_port = 8765\nperiod_s = 0.02\n')
    s = Settings.load(file)
    assert (s.mode, s.http_port, s.period_s, s.host) == ("seed", 8765, 0.02, "127.0.0.1")
    monkeypatch.setenv("ROBOSHIP_HTTP_PORT", "8766")
    assert Settings.load(file).http_port == 8766
    assert Settings.load(file, http_port=9000).http_port == 9000
    assert len(Settings().token) >= 16  # generated when not given


def test_bad_values_name_the_field(tmp_path: Path) -> None:
    file = tmp_path / "console.toml"
    file.write_text('mode = "turbo"\n')
    with pytest.raises(ValidationError, match="mode"):
        Settings.load(file)
    file.write_text("period_s = 0.0\n")
    with pytest.raises(ValidationError, match="period_s"):
        Settings.load(file)
    file.write_text("colour = 3\n")
    with pytest.raises(ValidationError, match="colour"):
        Settings.load(file)
    with pytest.raises(FileNotFoundError):
        Settings.load(tmp_path / "none.toml")


def test_dynamixel_without_a_port_is_refused_not_simulated() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--backend", "dynamixel"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "needs --port" in out.stderr and "never falls back" in out.stderr
