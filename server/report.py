"""Figures of one recorded run: ``roboship report FILE [--out DIR]``.

Reads the ``/state`` snapshots of a recording made by :class:`server.recorder.Recorder`
(also a crashed, truncated one) and writes up to six PNG figures:

1. ``01-position-error-xyz.png``: position error x/y/z vs time (``e_p_world_m``);
2. ``02-position-error-norm.png``: its norm (``position_error_m``) and the 2 cm margin;
3. ``03-orientation-error.png``: ``orientation_error_rad`` in degrees and the 10° margin;
4. ``04-stage-timeline.png``: ``stage`` as coloured bands, ``transitions`` as lines;
5. ``05-integral-action.png``: ``torques_nm.integral`` per joint and its
   ``integral_position``/``integral_orientation`` parts;
6. ``06-torques-by-term.png``: ``torques_nm`` spring, damping, gravity, integral,
   constant and total per joint.

A figure whose keys no snapshot has is skipped and a note says why; a figure
with some of its keys missing is drawn with the others (and a note).

Figures are drawn on :class:`matplotlib.figure.Figure` with the Agg canvas set
explicitly, without pyplot: no display is needed, no global backend is changed,
nothing is left open, and rendering is safe from a server worker thread.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from server.recorder import STATE_TOPIC, ReadStatus, iter_recording

log = logging.getLogger(__name__)

#: Position margin drawn on figure 2 [m].
POSITION_MARGIN_M = 0.02
#: Orientation margin drawn on figure 3 [deg].
ORIENTATION_MARGIN_DEG = 10.0
#: Number of joints in the torque vectors.
N_JOINTS = 6
#: Torque terms of figure 6, in drawing order.
TORQUE_TERMS = ("spring", "damping", "gravity", "integral", "constant", "total")
#: Integral parts of figure 5.
INTEGRAL_TERMS = ("integral", "integral_position", "integral_orientation")
#: Band colours of figure 4 (other stage names get grey).
STAGE_COLOURS = {
    "hold": "#9e9e9e",
    "approach": "#4c72b0",
    "integrate": "#dd8452",
    "compliant": "#55a868",
}
_OTHER_STAGE_COLOUR = "#c44e52"
_DPI = 110
_FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class ReportResult:
    """What :func:`build_report` did.

    Attributes:
        figures: PNG files written, in figure order (skipped ones absent).
        notes: Why figures were skipped or drawn incomplete, in figure order.
        snapshots: ``/state`` snapshots read.
        complete: The recording was closed cleanly (not truncated by a crash).
    """

    figures: tuple[Path, ...]
    notes: tuple[str, ...]
    snapshots: int
    complete: bool


@dataclass(kw_only=True)
class _Data:
    """Columns extracted from the snapshots (NaN where a snapshot lacks a value)."""

    t_s: list[float] = field(default_factory=list)
    e_p: list[list[float]] = field(default_factory=list)
    pos_err: list[float] = field(default_factory=list)
    orient_err: list[float] = field(default_factory=list)
    stage: list[str | None] = field(default_factory=list)
    torques: dict[str, list[list[float]]] = field(default_factory=dict)
    transitions: dict[tuple[str, float, str], None] = field(default_factory=dict)
    seen: set[str] = field(default_factory=set)


def render_report(mcap_path: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the figures of a recording; see :func:`build_report`.

    Returns:
        The PNG files written, in figure order; skipped figures are logged.
    """
    result = build_report(mcap_path, out_dir)
    for note in result.notes:
        log.warning("report %s: %s", mcap_path, note)
    return list(result.figures)


def build_report(
    mcap_path: str | Path,
    out_dir: str | Path,
    *,
    on_stage: Callable[[str], None] | None = None,
) -> ReportResult:
    """Read ``mcap_path`` and write its figures into ``out_dir`` (created if missing).

    ``on_stage``: told what is being done (reading, each figure), for a progress display.

    Raises:
        ValueError: The file is missing, empty, unreadable, not MCAP, or holds no
            usable ``/state`` snapshot.
    """
    path = Path(mcap_path)
    status = ReadStatus()
    data = _Data()
    if on_stage is not None:
        on_stage(f"reading {path.name}")
    try:
        for message in iter_recording(path, topics=[STATE_TOPIC], status=status):
            _add(data, message.data)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the recording: {exc.strerror or exc}") from None
    if not data.t_s:
        why = f" (reading stopped: {status.error})" if status.error else ""
        raise ValueError(f"{path}: no /state snapshots with a finite t_s{why}")

    notes: list[str] = []
    if not status.complete:
        notes.append(
            f"the recording is truncated (the recorder did not stop cleanly: {status.error}); "
            f"figures show the {len(data.t_s)} snapshots before the cut; "
            f"'roboship recording repair {path}' rewrites it with its index"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    order = np.argsort(np.asarray(data.t_s), kind="stable")
    t0 = data.t_s[int(order[0])]
    t = np.asarray(data.t_s)[order] - t0

    def col(values: Sequence[Any]) -> _FloatArray:
        return np.asarray(values, dtype=np.float64)[order]

    figures: list[Path] = []
    plots: list[tuple[str, Callable[[], Figure | str]]] = [
        ("01-position-error-xyz.png", lambda: _fig_xyz(data, t, col)),
        ("02-position-error-norm.png", lambda: _fig_norm(data, t, col)),
        ("03-orientation-error.png", lambda: _fig_orientation(data, t, col)),
        ("04-stage-timeline.png", lambda: _fig_stages(data, t, order, t0, col)),
        ("05-integral-action.png", lambda: _fig_integral(data, t, col, notes)),
        ("06-torques-by-term.png", lambda: _fig_torques(data, t, col, notes)),
    ]
    for k, (name, make) in enumerate(plots):
        if on_stage is not None:
            on_stage(f"figure {k + 1}/{len(plots)} {name}")
        fig = make()
        if isinstance(fig, str):
            notes.append(f"{name} skipped: {fig}")
            continue
        target = out / name
        FigureCanvasAgg(fig).print_png(str(target))
        figures.append(target)
    return ReportResult(
        figures=tuple(figures),
        notes=tuple(notes),
        snapshots=len(data.t_s),
        complete=status.complete,
    )


# -- extraction ----------------------------------------------------------------------------


def _add(data: _Data, snap: dict[str, Any]) -> None:
    t = _scalar(snap.get("t_s"))
    if not math.isfinite(t):
        return
    data.t_s.append(t)
    e_p = _vector(snap.get("e_p_world_m"), 3)
    data.e_p.append(e_p if e_p is not None else [math.nan] * 3)
    if e_p is not None:
        data.seen.add("e_p_world_m")
    for key, column in (
        ("position_error_m", data.pos_err),
        ("orientation_error_rad", data.orient_err),
    ):
        value = _scalar(snap.get(key))
        column.append(value)
        if math.isfinite(value):
            data.seen.add(key)
    stage = snap.get("stage")
    data.stage.append(stage if isinstance(stage, str) and stage else None)
    if isinstance(stage, str) and stage:
        data.seen.add("stage")
    transitions = snap.get("transitions")
    if isinstance(transitions, list):
        for tr in transitions:
            if isinstance(tr, dict) and math.isfinite(tt := _scalar(tr.get("t_s"))):
                mark = (str(tr.get("stage", "?")), tt, str(tr.get("reason", "")))
                data.transitions[mark] = None
    torques = snap.get("torques_nm")
    n = len(data.t_s)
    for term in (*TORQUE_TERMS, "integral_position", "integral_orientation"):
        vec = _vector(torques.get(term), N_JOINTS) if isinstance(torques, dict) else None
        if vec is None and term not in data.torques:
            continue
        if term not in data.torques:  # first seen now: earlier snapshots lacked it
            data.torques[term] = [[math.nan] * N_JOINTS for _ in range(n - 1)]
        rows = data.torques[term]
        rows.append(vec if vec is not None else [math.nan] * N_JOINTS)
        if vec is not None:
            data.seen.add(f"torques_nm.{term}")


def _scalar(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value)


def _vector(value: Any, n: int) -> list[float] | None:
    """``n`` floats (None → NaN), or None if ``value`` is not such a list."""
    if not isinstance(value, list | tuple) or len(value) != n:
        return None
    out = [_scalar(v) for v in value]
    return out if any(math.isfinite(v) for v in out) else None


# -- figures ---------------------------------------------------------------------------------


def _new_figure(*, height_in: float = 5.0) -> Figure:
    # Fixed margins rather than a layout engine: constrained layout costs ~60 % more time.
    fig = Figure(figsize=(11.0, height_in), dpi=_DPI)
    fig.subplots_adjust(left=0.07, right=0.93, bottom=0.55 / height_in, top=1 - 0.45 / height_in)
    FigureCanvasAgg(fig)
    return fig


def _time_axis(ax: Axes) -> None:
    ax.set_xlabel("time since the first snapshot [s]")
    ax.grid(True, alpha=0.3)


def _fig_xyz(data: _Data, t: _FloatArray, col: Callable[[Any], _FloatArray]) -> Figure | str:
    if "e_p_world_m" not in data.seen:
        return "no snapshot has e_p_world_m"
    e = col(data.e_p) * 100.0
    fig = _new_figure()
    ax = fig.add_subplot()
    for k, (axis, colour) in enumerate(zip("xyz", ("#c44e52", "#55a868", "#4c72b0"), strict=True)):
        ax.plot(t, e[:, k], color=colour, lw=1.2, label=f"e_{axis}")
    ax.axhline(0.0, color="black", lw=0.6)
    ax.set_ylabel("position error, world frame [cm]")
    ax.set_title("Position error per axis")
    ax.legend(loc="upper right")
    _time_axis(ax)
    return fig


def _fig_norm(data: _Data, t: _FloatArray, col: Callable[[Any], _FloatArray]) -> Figure | str:
    if "position_error_m" not in data.seen:
        return "no snapshot has position_error_m"
    fig = _new_figure()
    ax = fig.add_subplot()
    ax.plot(t, col(data.pos_err) * 100.0, color="#4c72b0", lw=1.2, label="|e_p|")
    ax.axhline(POSITION_MARGIN_M * 100.0, color="#c44e52", ls="--", lw=1.2, label="margin (2 cm)")
    ax.set_ylim(bottom=0.0)
    ax.set_ylabel("position error [cm]")
    ax.set_title("Position error norm")
    ax.legend(loc="upper right")
    _time_axis(ax)
    return fig


def _fig_orientation(
    data: _Data, t: _FloatArray, col: Callable[[Any], _FloatArray]
) -> Figure | str:
    if "orientation_error_rad" not in data.seen:
        return "no snapshot has orientation_error_rad"
    fig = _new_figure()
    ax = fig.add_subplot()
    ax.plot(t, np.degrees(col(data.orient_err)), color="#8172b3", lw=1.2, label="orientation error")
    ax.axhline(ORIENTATION_MARGIN_DEG, color="#c44e52", ls="--", lw=1.2, label="10°")
    ax.set_ylim(bottom=0.0)
    ax.set_ylabel("orientation error [deg]")
    ax.set_title("Tool orientation error")
    ax.legend(loc="upper right")
    _time_axis(ax)
    return fig


def _fig_stages(
    data: _Data,
    t: _FloatArray,
    order: npt.NDArray[np.intp],
    t0: float,
    col: Callable[[Any], _FloatArray],
) -> Figure | str:
    if "stage" not in data.seen:
        return "no snapshot has stage"
    stages = [data.stage[int(i)] for i in order]
    fig = _new_figure(height_in=4.0)
    ax = fig.add_subplot()
    t_end = float(t[-1]) if t[-1] > 0 else 1.0  # one snapshot, or all at the same time
    labelled: set[str] = set()
    start = 0
    for k in range(1, len(stages) + 1):
        if k < len(stages) and stages[k] == stages[start]:
            continue
        name = stages[start]
        if name is not None:
            right = float(t[k]) if k < len(stages) else t_end
            ax.axvspan(
                float(t[start]),
                max(right, float(t[start]) + 1e-6),
                color=STAGE_COLOURS.get(name, _OTHER_STAGE_COLOUR),
                alpha=0.55,
                lw=0,
                label=None if name in labelled else name,
            )
            labelled.add(name)
        start = k
    transitions = sorted(data.transitions, key=lambda tr: tr[1])
    for stage, tt, reason in transitions:
        x = tt - t0
        ax.axvline(x, color="black", lw=0.9, ls=":")
        if len(transitions) <= 30:
            text = f"→ {stage}" + (f": {reason}" if reason else "")
            ax.text(
                x,
                0.02,
                text,
                rotation=90,
                va="bottom",
                ha="right",
                fontsize=8,
                transform=ax.get_xaxis_transform(),
            )
    ax.set_yticks([])
    ax.set_xlim(0.0, t_end)
    ax.set_title("Controller stage")
    if "position_error_m" in data.seen:  # context: the error the stages react to
        twin = ax.twinx()
        twin.plot(t, col(data.pos_err) * 100.0, color="black", lw=1.0, label="|e_p| [cm]")
        twin.axhline(POSITION_MARGIN_M * 100.0, color="black", ls="--", lw=0.8)
        twin.set_ylabel("position error [cm]")
        twin.set_ylim(bottom=0.0)
    ax.legend(loc="upper right", ncols=min(4, max(1, len(labelled))), fontsize=9)
    _time_axis(ax)
    return fig


def _joint_grid(
    title: str,
    t: _FloatArray,
    series: list[tuple[str, _FloatArray, dict[str, Any]]],
) -> Figure:
    fig = _new_figure(height_in=7.0)
    fig.subplots_adjust(wspace=0.3, hspace=0.25, top=0.9)
    axes = fig.subplots(2, 3, sharex=True)
    for j, ax in enumerate(axes.flat):
        for label, values, style in series:
            ax.plot(t, values[:, j], label=label, **style)
        ax.axhline(0.0, color="black", lw=0.5)
        ax.set_title(f"joint {j + 1}", fontsize=10)
        ax.grid(True, alpha=0.3)
        if j % 3 == 0:
            ax.set_ylabel("torque [N·m]")
        if j >= 3:
            ax.set_xlabel("time [s]")
    axes.flat[0].legend(fontsize=8, loc="best")
    fig.suptitle(title)
    return fig


def _fig_integral(
    data: _Data, t: _FloatArray, col: Callable[[Any], _FloatArray], notes: list[str]
) -> Figure | str:
    present = [term for term in INTEGRAL_TERMS if f"torques_nm.{term}" in data.seen]
    if not present:
        return "no snapshot has torques_nm.integral or its parts"
    missing = [f"torques_nm.{term}" for term in INTEGRAL_TERMS if term not in present]
    if missing:
        notes.append(f"05-integral-action.png drawn without {', '.join(missing)}")
    styles = {
        "integral": {"color": "black", "lw": 1.4},
        "integral_position": {"color": "#4c72b0", "lw": 1.1, "ls": "--"},
        "integral_orientation": {"color": "#dd8452", "lw": 1.1, "ls": ":"},
    }
    series = [(term, col(data.torques[term]), styles[term]) for term in present]
    return _joint_grid(
        "Integral action per joint (total and its position/orientation parts)", t, series
    )


def _fig_torques(
    data: _Data, t: _FloatArray, col: Callable[[Any], _FloatArray], notes: list[str]
) -> Figure | str:
    present = [term for term in TORQUE_TERMS if f"torques_nm.{term}" in data.seen]
    if not present:
        return "no snapshot has torques_nm terms"
    missing = [f"torques_nm.{term}" for term in TORQUE_TERMS if term not in present]
    if missing:
        notes.append(f"06-torques-by-term.png drawn without {', '.join(missing)}")
    colours = dict(
        zip(
            TORQUE_TERMS,
            ("#4c72b0", "#55a868", "#8172b3", "#dd8452", "#937860", "black"),
            strict=True,
        )
    )
    series = [
        (
            term,
            col(data.torques[term]),
            {"color": colours[term], "lw": 1.6 if term == "total" else 1.0},
        )
        for term in present
    ]
    return _joint_grid("Joint torques by term", t, series)


# -- command line ------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """``roboship report FILE [--out DIR]``; ``argv`` is what follows ``report``.

    Prints the PNG paths written (one a line) on stdout and notes on stderr.

    Returns:
        0 on success, 2 if the file cannot be reported on.
    """
    args_in = list(sys.argv[1:] if argv is None else argv)
    if any(a == "--mission" or a.startswith("--mission=") for a in args_in):
        # ``roboship report --mission ID``: a mission's report from the missions database.
        from server import inspection_report

        return inspection_report.main(args_in)
    parser = argparse.ArgumentParser(
        prog="roboship report",
        description="Figures (PNG) of a run recorded by the console (an .mcap file). "
        "With --mission ID [--data-dir DIR] [--out DIR]: that mission's report (HTML with "
        "inline figures, and CSV of its points) from the missions database.",
    )
    parser.add_argument("file", type=Path, help="the recording (run-*.mcap or alarm-*.mcap)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output directory (default: <file without .mcap>-report next to the file)",
    )
    args = parser.parse_args(args_in)
    file: Path = args.file
    out: Path = args.out if args.out is not None else file.with_name(f"{file.stem}-report")
    from server.progress import Progress

    try:
        with Progress("report") as progress:
            result = build_report(file, out, on_stage=progress.stage)
    except ValueError as exc:
        print(f"roboship report: {exc}", file=sys.stderr)
        return 2
    for path in result.figures:
        print(path)
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    return 0
