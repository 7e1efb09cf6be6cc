"""Settings: defaults < TOML file < ROBOSHIP_* environment < explicit overrides."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from server.paths import default_data_dir
from server.settings import InvalidSettingsError, Settings


def test_precedence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    file = tmp_path / "console.toml"
    file.write_text('mode = "seed"\nhttp_port = 8765\nperiod_s = 0.02\n')
    s = Settings.load(file)
    assert (s.mode, s.http_port, s.period_s, s.host) == ("seed", 8765, 0.02, "127.0.0.1")
    monkeypatch.setenv("ROBOSHIP_HTTP_PORT", "8766")
    assert Settings.load(file).http_port == 8766
    assert Settings.load(file, http_port=9000).http_port == 9000
    assert len(Settings().token) >= 16  # generated when not given


def test_the_period_is_the_modes_rate_unless_given(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Seed mode runs at the report's 16 Hz, improved at 100 Hz; a period from any source
    (file, environment, ``serve --rate``) wins over the mode's."""
    assert Settings().period_s == 0.01
    assert Settings(mode="seed").period_s == 1.0 / 16.0
    file = tmp_path / "console.toml"
    file.write_text('mode = "seed"\n')
    assert Settings.load(file).period_s == 1.0 / 16.0
    monkeypatch.setenv("ROBOSHIP_MODE", "seed")
    assert Settings.load().period_s == 1.0 / 16.0
    assert Settings.load(period_s=0.01).period_s == 0.01
    monkeypatch.setenv("ROBOSHIP_PERIOD_S", "0.02")
    assert Settings.load().period_s == 0.02


def test_bad_values_name_the_field(tmp_path: Path) -> None:
    file = tmp_path / "console.toml"
    file.write_text('mode = "turbo"\n')
    # One error type for every source (the CLI prints it as one line, exit 2).
    with pytest.raises(InvalidSettingsError, match=r"console\.toml: mode: .*'turbo'"):
        Settings.load(file)
    file.write_text("period_s = 0.0\n")
    with pytest.raises(InvalidSettingsError, match="period_s"):
        Settings.load(file)
    file.write_text("colour = 3\n")
    with pytest.raises(InvalidSettingsError, match="colour: not a setting"):
        Settings.load(file)
    with pytest.raises(InvalidSettingsError, match=r"none\.toml: settings file not found"):
        Settings.load(tmp_path / "none.toml")


def test_the_data_dir_is_the_xdg_one_not_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("ROBOSHIP_DATA_DIR", raising=False)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert Settings.load().data_dir == tmp_path / "xdg" / "roboship"
    monkeypatch.setenv("XDG_DATA_HOME", "relative/ignored")  # the XDG spec: ignore it
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_data_dir() == tmp_path / "home" / ".local" / "share" / "roboship"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert Settings.load().data_dir == tmp_path / "home" / ".local" / "share" / "roboship"
    monkeypatch.setenv("ROBOSHIP_DATA_DIR", "~/boat")
    assert Settings.load().data_dir == tmp_path / "home" / "boat"
    assert Settings.load(data_dir="here").data_dir == tmp_path / "here"  # absolute at load
    assert not list(tmp_path.glob("roboship-data*"))


def test_a_calibrated_hardware_file_in_the_data_dir_is_used(tmp_path: Path) -> None:
    assert Settings.load(data_dir=tmp_path).hardware_file is None  # the packaged one
    (tmp_path / "arm.toml").write_text("")
    assert Settings.load(data_dir=tmp_path).hardware_file == tmp_path / "arm.toml"
    other = tmp_path / "other.toml"
    assert Settings.load(data_dir=tmp_path, hardware_file=other).hardware_file == other


def test_dynamixel_without_a_port_is_refused_not_simulated() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--backend", "dynamixel"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "needs --port" in out.stderr and "never falls back" in out.stderr
