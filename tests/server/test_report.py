"""Report: six figures from a recorder-made file; missing keys, bad files, the CLI."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import pytest

from server.recorder import Recorder
from server.report import build_report, main, render_report

NAMES = [
    "01-position-error-xyz.png",
    "02-position-error-norm.png",
    "03-orientation-error.png",
    "04-stage-timeline.png",
    "05-integral-action.png",
    "06-torques-by-term.png",
]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _stage(t: float) -> str:
    return "hold" if t < 1 else "approach" if t < 8 else "integrate" if t < 14 else "compliant"


def _snapshot(i: int, dt_s: float = 0.01, t0_s: float = 1000.0) -> dict[str, Any]:
    """A plausible tick: the error decays, the integral grows, the magnet latches at 14 s."""
    t = i * dt_s
    decay = math.exp(-t / 4.0)
    transitions = [
        {"stage": s, "t_s": t0_s + ts, "reason": r}
        for s, ts, r in (
            ("approach", 1.0, "target set"),
            ("integrate", 8.0, "stalled"),
            ("compliant", 14.0, "within margin"),
        )
        if ts <= t
    ]
    integral_p = [0.02 * min(t, 14.0) * (j + 1) / 6 for j in range(6)]
    integral_o = [-0.01 * min(t, 14.0) * math.sin(j + 1) for j in range(6)]
    return {
        "t_s": t0_s + t,
        "seq": i,
        "stage": _stage(t),
        "transitions": transitions,
        "e_p_world_m": None if t < 0.5 else [0.08 * decay, -0.05 * decay, 0.03 * decay],
        "position_error_m": None if t < 0.5 else 0.1 * decay,
        "orientation_error_rad": 0.3 * decay + 0.01 * math.sin(3 * t),
        "torques_nm": {
            "spring": [2.0 * decay * math.cos(j + t) for j in range(6)],
            "damping": [-0.3 * decay * math.sin(5 * t + j) for j in range(6)],
            "gravity": [0.5 * (j % 3) + 0.05 * math.sin(t) for j in range(6)],
            "integral": [a + b for a, b in zip(integral_p, integral_o, strict=True)],
            "integral_position": integral_p,
            "integral_orientation": integral_o,
            "constant": [0.1] * 6,
            "total": [2.0 * decay + 0.5 * (j % 3) + 0.1 for j in range(6)],
        },
    }


def _record(directory: Path, snapshots: list[dict[str, Any]]) -> Path:
    rec = Recorder(directory)
    path = rec.start()
    for s in snapshots:
        rec.submit(s)
    rec.stop()
    assert rec.written == len(snapshots) and rec.dropped == 0
    return path


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _record(tmp_path_factory.mktemp("run"), [_snapshot(i) for i in range(2000)])


def test_six_figures_from_a_recording(full_run: Path, tmp_path: Path) -> None:
    open_before = plt.get_fignums()
    result = build_report(full_run, tmp_path / "out")
    assert [p.name for p in result.figures] == NAMES
    for p in result.figures:
        assert p.parent == tmp_path / "out"
        assert p.read_bytes()[:8] == PNG_MAGIC
        assert p.stat().st_size > 5_000, (p.name, p.stat().st_size)
    assert plt.get_fignums() == open_before == []  # nothing left open in pyplot
    assert result.snapshots == 2000 and result.complete and result.notes == ()


def test_missing_keys_are_skipped_with_notes(tmp_path: Path) -> None:
    snaps: list[dict[str, Any]] = [
        {"t_s": i * 0.01, "seq": i, "position_error_m": 0.05 - i * 1e-4} for i in range(300)
    ]
    for s in snaps[100:]:
        s["torques_nm"] = {"total": [0.1] * 6, "spring": [0.2] * 6}
    result = build_report(_record(tmp_path, snaps), tmp_path / "out")
    assert [p.name for p in result.figures] == [NAMES[1], NAMES[5]]
    skipped = [n.split(" ")[0] for n in result.notes if "skipped" in n]
    assert skipped == [NAMES[0], NAMES[2], NAMES[3], NAMES[4]]  # in figure order
    assert any("06-torques-by-term.png drawn without" in n and "gravity" in n for n in result.notes)


def test_wrong_shapes_and_nulls_do_not_crash(tmp_path: Path) -> None:
    snaps = [_snapshot(i) for i in range(200)]
    snaps[10]["e_p_world_m"] = [1.0, 2.0]  # wrong length: treated as missing
    snaps[11]["torques_nm"] = "garbage"
    snaps[12]["stage"] = 7
    snaps[13]["transitions"] = [None, {"t_s": "x"}]
    snaps[14]["torques_nm"]["total"] = [None] * 6
    paths = render_report(_record(tmp_path, snaps), tmp_path / "out")
    assert [p.name for p in paths] == NAMES


@pytest.mark.parametrize("times_s", [[3.0], [5.0, 5.0, 5.0]], ids=["one", "same-time"])
def test_degenerate_time_spans(tmp_path: Path, times_s: list[float]) -> None:
    snaps = [dict(_snapshot(1000 + i), t_s=t) for i, t in enumerate(times_s)]
    assert [p.name for p in render_report(_record(tmp_path, snaps), tmp_path / "out")] == NAMES


def test_truncated_recording_is_reported_with_a_note(full_run: Path, tmp_path: Path) -> None:
    cut = tmp_path / "crashed.mcap"
    data = full_run.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    result = build_report(cut, tmp_path / "out")
    assert len(result.figures) == 6 and not result.complete
    assert 0 < result.snapshots < 2000
    assert "truncated" in result.notes[0]


def test_empty_and_unreadable_files_raise_value_error(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty file"):
        render_report(empty, tmp_path / "out")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(4096))
    with pytest.raises(ValueError, match="not an MCAP file"):
        render_report(junk, tmp_path / "out")
    with pytest.raises(ValueError, match="cannot read"):
        render_report(tmp_path / "missing.mcap", tmp_path / "out")
    rec = Recorder(tmp_path / "events-only")
    rec.start()
    rec.event({"kind": "stage"})
    rec.stop()
    assert rec.path is not None
    with pytest.raises(ValueError, match="no /state snapshots"):
        render_report(rec.path, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli(full_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    copy = tmp_path / "run-x.mcap"
    copy.write_bytes(full_run.read_bytes())
    assert main([str(copy)]) == 0  # default: a folder next to the file
    captured = capsys.readouterr()
    printed = captured.out.split()
    assert printed == [str(tmp_path / "run-x-report" / name) for name in NAMES]
    # The progress, on stderr: reading, then each figure, then done.
    stages = [line.split(":")[1].strip() for line in captured.err.splitlines()]
    assert stages[0] == "reading run-x.mcap"
    assert stages[1:7] == [f"figure {k + 1}/6 {name}" for k, name in enumerate(NAMES)]
    assert stages[7] == "done"
    assert sorted(p.name for p in (tmp_path / "run-x-report").iterdir()) == NAMES

    small = _record(tmp_path / "small", [_snapshot(i, dt_s=0.1) for i in range(50)])
    assert main([str(small), "--out", str(tmp_path / "cli")]) == 0
    assert [Path(p).parent for p in capsys.readouterr().out.split()] == [tmp_path / "cli"] * 6

    assert main([str(tmp_path / "nope.mcap")]) == 2
    assert "roboship report:" in capsys.readouterr().err
