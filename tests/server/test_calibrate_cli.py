"""``roboship calibrate``: a log in, offsets out into the hardware file the driver reads."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from controller.model import ArmModel
from hardware.calibration import save_mocap_log, synthesize_log
from hardware.config import DEFAULT_HARDWARE_PATH, load_hardware_config

TRUE = [2060, 2030, 2048, 2070, 2040, 2052]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "server.cli", "calibrate", *args], capture_output=True, text=True
    )


def test_calibrate_writes_offsets_the_driver_reads(tmp_path: Path) -> None:
    config = load_hardware_config()
    log = synthesize_log(
        ArmModel.load(),
        config,
        TRUE,
        n=800,
        seed=2,
        pivot_in_j6_m=[0.06, 0.02, 0.0],
        noise_m=0.001,
        gap_fraction=0.1,
    )
    csv = tmp_path / "log.csv"
    save_mocap_log(log, csv)
    hw = tmp_path / "arm.toml"
    shutil.copy(DEFAULT_HARDWARE_PATH, hw)
    out = _cli(str(csv), "--pivot", "0.06,0.02,0", "--hardware", str(hw), "--write", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)  # one JSON object: the progress is on stderr
    assert result["identifiable"]
    progress = [line for line in out.stderr.splitlines() if line.startswith("calibrate:")]
    assert progress[0] == f"calibrate: reading {csv}: 0 s elapsed"
    assert progress[1].startswith(f"calibrate: fitting the offsets to {len(log.t_s)} samples:")
    assert progress[-1].startswith("calibrate: done:")
    written = load_hardware_config(hw)
    got = [written.joint_servo(j).offset_counts for j in range(6)]
    np.testing.assert_allclose(got, TRUE, atol=1.0)


def test_the_marker_check_compares_with_table_b1_unless_told(tmp_path: Path) -> None:
    csv = _good_log(tmp_path)
    hw = tmp_path / "arm.toml"
    shutil.copy(DEFAULT_HARDWARE_PATH, hw)
    out = _cli(str(csv), "--pivot", "0.06,0.02,0", "--hardware", str(hw), "--json")
    assert out.returncode == 0, out.stderr
    areas = json.loads(out.stdout)["marker_areas"]
    assert [t["reference_cm2"] for t in areas["triangles"]] == [45.5, 50.9, 61.6, 67.0]
    assert areas["warnings"] == [] and not any(t["biased"] for t in areas["triangles"])
    # Another marker set's areas: every triangle is off, and the text says what to do.
    other = _cli(str(csv), "--pivot", "0.06,0.02,0", "--hardware", str(hw),
                 "--marker-areas", "40,45,55,60")  # fmt: skip
    assert other.returncode == 0, other.stderr
    assert "BIASED" in other.stdout and "give its areas" in other.stdout
    none = _cli(str(csv), "--pivot", "0.06,0.02,0", "--hardware", str(hw),
                "--marker-areas", "none", "--json")  # fmt: skip
    spread_only = json.loads(none.stdout)["marker_areas"]["triangles"]
    assert all(t["reference_cm2"] is None for t in spread_only)
    for bad in ("1,2,3", "1,2,3,-4", "a,b,c,d"):
        refused = _cli(str(csv), "--pivot", "0.06,0.02,0", "--marker-areas", bad)
        assert refused.returncode == 2 and "--marker-areas" in refused.stderr, bad


def test_a_degenerate_log_is_flagged_and_not_written(tmp_path: Path) -> None:
    config = load_hardware_config()
    log = synthesize_log(
        ArmModel.load(),
        config,
        TRUE,
        n=600,
        seed=3,
        pivot_in_j6_m=[0.06, 0.02, 0.0],
        noise_m=0.001,
        gap_fraction=0.0,
        frozen_joints=(3,),
    )
    csv = tmp_path / "log.csv"
    save_mocap_log(log, csv)
    hw = tmp_path / "arm.toml"
    shutil.copy(DEFAULT_HARDWARE_PATH, hw)
    before = hw.read_text()
    out = _cli(str(csv), "--pivot", "0.06,0.02,0", "--hardware", str(hw), "--write")
    assert out.returncode == 2
    assert "not identifiable" in out.stderr and "J4" in out.stderr
    assert hw.read_text() == before


def test_a_malformed_log_names_the_line(tmp_path: Path) -> None:
    csv = tmp_path / "bad.csv"
    csv.write_text(
        "t_s,j1_counts,j2_counts,j3_counts,j4_counts,j5_counts,j6_counts,pivot_x_m,pivot_y_m,pivot_z_m\n"
        "0.0,2048,2048,2048,2048,2048,2048,0.1,0.2,0.3\n"
        "0.1,2048,abc,2048,2048,2048,2048,0.1,0.2,0.3\n"
    )
    out = _cli(str(csv), "--pivot", "0.06,0.02,0")
    assert out.returncode == 2
    assert "line 3" in out.stderr and "j2_counts" in out.stderr


def _good_log(tmp_path: Path) -> Path:
    log = synthesize_log(
        ArmModel.load(),
        load_hardware_config(),
        TRUE,
        n=800,
        seed=2,
        pivot_in_j6_m=[0.06, 0.02, 0.0],
        noise_m=0.001,
        gap_fraction=0.1,
    )
    csv = tmp_path / "log.csv"
    save_mocap_log(log, csv)
    return csv


def test_write_without_a_file_goes_to_the_data_dir_never_the_package(tmp_path: Path) -> None:
    csv = _good_log(tmp_path)
    packaged = DEFAULT_HARDWARE_PATH.read_text()
    env = {**os.environ, "XDG_DATA_HOME": str(tmp_path / "xdg")}
    env.pop("ROBOSHIP_DATA_DIR", None)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "calibrate",
            str(csv),
            "--pivot",
            "0.06,0.02,0",
            "--write",
        ],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    written = tmp_path / "xdg" / "roboship" / "arm.toml"
    assert f"offsets written to {written}" in out.stderr
    got = [load_hardware_config(written).joint_servo(j).offset_counts for j in range(6)]
    np.testing.assert_allclose(got, TRUE, atol=1.0)
    assert DEFAULT_HARDWARE_PATH.read_text() == packaged
    # The console then drives the arm with it.
    from server.settings import Settings

    assert Settings.load(data_dir=tmp_path / "xdg" / "roboship").hardware_file == written


def test_write_into_site_packages_is_refused(tmp_path: Path) -> None:
    csv = _good_log(tmp_path)
    inside = tmp_path / "venv" / "lib" / "site-packages" / "hardware" / "models" / "arm.toml"
    inside.parent.mkdir(parents=True)
    shutil.copy(DEFAULT_HARDWARE_PATH, inside)
    before = inside.read_text()
    out = _cli(str(csv), "--pivot", "0.06,0.02,0", "--hardware", str(inside), "--write")
    assert out.returncode == 2
    assert "site-packages" in out.stderr and "Traceback" not in out.stderr
    assert inside.read_text() == before
