"""One self-contained report per mission: HTML with its figures inline, and CSV of the points.

The HTML needs nothing but itself: the figures are SVG written here (no script, no font,
no stylesheet, no image to fetch; a ``Content-Security-Policy`` of ``default-src 'none'``
makes a browser refuse any request it would make), and the points' CSV rides along as a
``data:`` link. It opens on a ship's PC with no network, from a USB stick or a mail.

* :func:`render_html` / :func:`render_csv`: the report of a stored mission and its
  inspection records (:mod:`server.inspection`); the same text whether it comes from
  ``GET /api/missions/{id}/report`` or ``roboship report --mission ID`` (the output
  depends only on what is stored, never on when it is rendered).
* :func:`write_report`: both files into a directory; :func:`main` is the command line.

Figures: where the points are (each wall of the compartment seen from inside, ``u`` to
the right and ``v`` up, its openings, the points numbered and coloured by result), the
time each point spent per stage, and the residual error at the latch against the 2 cm
margin.
"""

from __future__ import annotations

import argparse
import base64
import csv
import html
import io
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from controller.tank import Tank
from controller.target import MARGIN_POSITION_M
from server.inspection import (
    FINDING_COLOURS,
    InspectionRecord,
    record_lines,
    records_from_dicts,
)
from server.missions import Mission
from server.verdicts import STAGE_KEYS, Finding

#: The CSV's columns, in order (one row per point with a record).
CSV_COLUMNS: tuple[str, ...] = (
    "index",
    "wall",
    "u_m",
    "v_m",
    "x_m",
    "y_m",
    "z_m",
    "normal_x",
    "normal_y",
    "normal_z",
    "carriage_m",
    "result",
    "verdict",
    "residual_m",
    "orientation_error_deg",
    "final_error_m",
    "latch_offset_m",
    "within_small_stroke",
    "time_to_margin_s",
    "time_to_latch_s",
    "duration_s",
    *(f"{k}_s" for k in STAGE_KEYS),
    "q_at",
    *(f"q{j}_rad" for j in range(1, 7)),
    "tool_x_m",
    "tool_y_m",
    "tool_z_m",
    "alarms",
    "detail",
    "started_at",
    "finished_at",
)

#: Colours of the stage buckets in the time figure.
STAGE_COLOURS = {
    "planning": "#8a7fd0",
    "transit": "#b08cff",
    "approach": "#4a90d9",
    "integrate": "#f0a030",
    "compliant": "#3cb371",
    "dwell": "#1f7a4a",
    "hold": "#888888",
}
#: Pixels per metre of the wall maps.
WALL_SCALE_PX = 110.0


def _num(x: float | None) -> str:
    return "" if x is None else repr(float(x))


def _rgb(colour: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*colour)


def render_csv(records: Sequence[InspectionRecord]) -> str:
    """The points as CSV (:data:`CSV_COLUMNS`; empty cells for unknown values; floats in
    Python's shortest round-trip form, so the numbers parse back exactly)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in records:
        p = r.p_world_m or (None, None, None)
        n = r.normal_world or (None, None, None)
        q = r.q_rad or (None,) * 6
        tool = r.p_tool_world_m or (None, None, None)
        small = "" if r.within_small_stroke is None else str(r.within_small_stroke).lower()
        writer.writerow(
            [
                r.index,
                r.wall,
                _num(r.u_m),
                _num(r.v_m),
                *(_num(x) for x in p),
                *(_num(x) for x in n),
                _num(r.carriage_m),
                str(r.result),
                r.verdict,
                _num(r.residual_m),
                _num(r.orientation_error_deg),
                _num(r.final_error_m),
                _num(r.latch_offset_m),
                small,
                _num(r.time_to_margin_s),
                _num(r.time_to_latch_s),
                _num(r.duration_s),
                *(_num(r.stage_s.get(k, 0.0)) for k in STAGE_KEYS),
                r.q_at,
                *(_num(x) for x in q),
                *(_num(x) for x in tool),
                " | ".join(r.alarms),
                r.detail,
                r.started_at or "",
                r.finished_at or "",
            ]
        )
    return out.getvalue()


# -- figures -------------------------------------------------------------------------------


def _wall_maps_svg(tank: Tank, records: Sequence[InspectionRecord]) -> str:
    """Each wall seen from inside, its openings, the points on it numbered and coloured."""
    pad, gap, title_h, min_col_px = 14.0, 24.0, 34.0, 150.0
    cells = []
    for wall in tank.walls:
        w = wall.size_u_m * WALL_SCALE_PX
        h = wall.size_v_m * WALL_SCALE_PX
        cells.append((wall, w, h))
    per_row = 3
    rows = [cells[i : i + per_row] for i in range(0, len(cells), per_row)]
    col_w = [
        max([min_col_px, *(row[i][1] for row in rows if i < len(row))])  # a title fits
        for i in range(per_row)
    ]
    row_h = [max(c[2] for c in row) for row in rows]
    width = pad + sum(cw + gap for cw in col_w)
    height = pad + sum(rh + title_h + gap for rh in row_h)
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" class="figure" id="fig-walls" '
        f'role="img" aria-label="points on the walls" width="{width:.0f}" '
        f'height="{height:.0f}" viewBox="0 0 {width:.0f} {height:.0f}">'
    ]
    y0 = pad
    for row, rh in zip(rows, row_h, strict=True):
        x0 = pad
        for i, (wall, w, h) in enumerate(row):
            top = y0 + title_h
            on_wall = [r for r in records if r.wall == wall.name]
            parts.append(
                f'<g class="wall" data-wall="{html.escape(wall.name)}">'
                f'<text x="{x0:.1f}" y="{y0 + 12:.1f}" class="wall-title">'
                f"{html.escape(wall.name.replace('_', ' '))}</text>"
                f'<text x="{x0:.1f}" y="{y0 + 26:.1f}" class="axis">'
                f"{wall.size_u_m:g} × {wall.size_v_m:g} m · {len(on_wall)} "
                f"point{'' if len(on_wall) == 1 else 's'}</text>"
                f'<rect x="{x0:.1f}" y="{top:.1f}" width="{w:.1f}" height="{h:.1f}" '
                'fill="#eef1f4" stroke="#5a6470"/>'
            )
            for o in wall.openings:
                ox = x0 + o.u_min_m * WALL_SCALE_PX
                oy = top + (wall.size_v_m - o.v_max_m) * WALL_SCALE_PX
                ow = (o.u_max_m - o.u_min_m) * WALL_SCALE_PX
                oh = (o.v_max_m - o.v_min_m) * WALL_SCALE_PX
                parts.append(
                    f'<rect x="{ox:.1f}" y="{oy:.1f}" width="{ow:.1f}" height="{oh:.1f}" '
                    f'fill="#ffffff" stroke="#9aa4ae" stroke-dasharray="3 2">'
                    f"<title>{html.escape(o.name)}</title></rect>"
                )
            for r in on_wall:
                cx = x0 + r.u_m * WALL_SCALE_PX
                cy = top + (wall.size_v_m - r.v_m) * WALL_SCALE_PX
                colour = _rgb(FINDING_COLOURS[r.result])
                parts.append(
                    f'<g class="marker" data-point="{r.index}" data-result="{r.result}">'
                    f'<circle cx="{cx:.1f}" cy="{cy:.1f}" r="6" fill="{colour}" '
                    f'stroke="#202428"/><text x="{cx + 8:.1f}" y="{cy + 4:.1f}" '
                    f'class="marker-label">{r.index + 1}</text>'
                    f"<title>{html.escape(r.summary())}</title></g>"
                )
            parts.append("</g>")
            x0 += col_w[i] + gap
        y0 += rh + title_h + gap
    parts.append("</svg>")
    return "".join(parts)


def _stage_times_svg(records: Sequence[InspectionRecord]) -> str:
    """Per point, a bar of the time spent in each stage bucket."""
    bar_h, gap, left, right, top = 14.0, 6.0, 70.0, 30.0, 30.0
    plot_w = 560.0
    longest = max((sum(r.stage_s.values()) for r in records), default=0.0)
    longest = max(longest, 1.0)
    height = top + len(records) * (bar_h + gap) + 34.0
    width = left + plot_w + right
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" class="figure" id="fig-stages" '
        f'role="img" aria-label="time per stage" width="{width:.0f}" height="{height:.0f}" '
        f'viewBox="0 0 {width:.0f} {height:.0f}">'
    ]
    x = left
    for k in STAGE_KEYS:  # legend
        parts.append(
            f'<rect x="{x:.0f}" y="6" width="10" height="10" fill="{STAGE_COLOURS[k]}"/>'
            f'<text x="{x + 13:.0f}" y="15" class="axis">{k}</text>'
        )
        x += 13 + 8 * len(k) + 12
    for row, r in enumerate(records):
        y = top + row * (bar_h + gap)
        parts.append(
            f'<text x="{left - 6:.0f}" y="{y + bar_h - 3:.1f}" text-anchor="end" '
            f'class="axis">point {r.index + 1}</text>'
        )
        x = left
        for k in STAGE_KEYS:
            t = float(r.stage_s.get(k, 0.0))
            if t <= 0.0:
                continue
            w = plot_w * t / longest
            parts.append(
                f'<rect class="stage" data-point="{r.index}" data-stage="{k}" x="{x:.2f}" '
                f'y="{y:.1f}" width="{w:.2f}" height="{bar_h:.0f}" fill="{STAGE_COLOURS[k]}">'
                f"<title>point {r.index + 1}: {k} {t:.2f} s</title></rect>"
            )
            x += w
        parts.append(
            f'<text x="{x + 4:.1f}" y="{y + bar_h - 3:.1f}" class="axis">'
            f"{r.duration_s:.1f} s</text>"
        )
    axis_y = top + len(records) * (bar_h + gap) + 4
    parts.append(
        f'<line x1="{left}" y1="{axis_y:.1f}" x2="{left + plot_w}" y2="{axis_y:.1f}" '
        'stroke="#5a6470"/>'
    )
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        tx = left + frac * plot_w
        parts.append(
            f'<text x="{tx:.0f}" y="{axis_y + 14:.1f}" text-anchor="middle" class="axis">'
            f"{frac * longest:.1f} s</text>"
        )
    parts.append("</svg>")
    return "".join(parts)


def _residuals_svg(records: Sequence[InspectionRecord]) -> str:
    """The residual error at the latch per latched point, against the 2 cm margin."""
    left, top, plot_h, bar_w, gap = 54.0, 16.0, 160.0, 22.0, 10.0
    n = max(len(records), 1)
    width = max(360.0, left + n * (bar_w + gap) + 20.0)
    height = top + plot_h + 40.0
    top_mm = 1000.0 * MARGIN_POSITION_M * 1.25
    worst = max((r.residual_m or 0.0 for r in records), default=0.0)
    top_mm = max(top_mm, 1000.0 * worst * 1.1)

    def y_of(mm: float) -> float:
        return top + plot_h * (1.0 - mm / top_mm)

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" class="figure" id="fig-residuals" '
        f'role="img" aria-label="residual at the latch" width="{width:.0f}" '
        f'height="{height:.0f}" viewBox="0 0 {width:.0f} {height:.0f}">',
        f'<line x1="{left}" y1="{top}" x2="{left}" y2="{top + plot_h}" stroke="#5a6470"/>',
        f'<line x1="{left}" y1="{top + plot_h}" x2="{width - 10:.0f}" y2="{top + plot_h}" '
        'stroke="#5a6470"/>',
    ]
    for mm in (0.0, 10.0, 20.0):
        if mm <= top_mm:
            parts.append(
                f'<text x="{left - 6}" y="{y_of(mm) + 4:.1f}" text-anchor="end" '
                f'class="axis">{mm:.0f} mm</text>'
            )
    margin_y = y_of(1000.0 * MARGIN_POSITION_M)
    parts.append(
        f'<line id="margin-line" x1="{left}" y1="{margin_y:.1f}" x2="{width - 10:.0f}" '
        f'y2="{margin_y:.1f}" stroke="#c0392b" stroke-dasharray="5 3">'
        "<title>2 cm position margin</title></line>"
    )
    for i, r in enumerate(records):
        x = left + gap + i * (bar_w + gap)
        parts.append(
            f'<text x="{x + bar_w / 2:.1f}" y="{top + plot_h + 14:.1f}" text-anchor="middle" '
            f'class="axis">{r.index + 1}</text>'
        )
        if r.residual_m is None:
            parts.append(
                f'<text x="{x + bar_w / 2:.1f}" y="{top + plot_h - 4:.1f}" '
                f'text-anchor="middle" class="axis">{html.escape(str(r.result)[:1])}</text>'
            )
            continue
        mm = 1000.0 * r.residual_m
        y = y_of(mm)
        parts.append(
            f'<rect class="residual" data-point="{r.index}" x="{x:.1f}" y="{y:.1f}" '
            f'width="{bar_w:.0f}" height="{top + plot_h - y:.1f}" '
            f'fill="{_rgb(FINDING_COLOURS[r.result])}"><title>point {r.index + 1}: '
            f"{mm:.1f} mm at the latch</title></rect>"
        )
    parts.append(
        f'<text x="{left}" y="{height - 6:.0f}" class="axis">point; no latch: r refused, '
        "s stalled, f faulted</text></svg>"
    )
    return "".join(parts)


# -- the page --------------------------------------------------------------------------------

_STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 24px; color: #1d2125; }
h1 { font-size: 20px; margin: 0 0 4px; } h2 { font-size: 16px; margin: 22px 0 8px; }
.muted { color: #5a6470; } .figure { display: block; margin: 6px 0 14px; max-width: 100%; }
.axis, .marker-label { font: 11px system-ui, sans-serif; fill: #3a4148; }
.wall-title { font: 600 12px system-ui, sans-serif; fill: #1d2125; }
table { border-collapse: collapse; font-size: 12px; } th, td { border: 1px solid #ccd2d8;
padding: 3px 6px; vertical-align: top; text-align: left; } th { background: #eef1f4; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.result { display: inline-block; padding: 0 6px; border-radius: 3px; color: #fff; }
.legend span { margin-right: 14px; } .swatch { display: inline-block; width: 10px;
height: 10px; margin-right: 4px; border-radius: 50%; }
ul.record { margin: 0 0 8px; padding-left: 0; list-style: none; }
"""


def _fmt(x: float | None, scale: float = 1.0, digits: int = 1, unit: str = "") -> str:
    return "—" if x is None else f"{scale * x:.{digits}f}{unit}"


def render_html(mission: Mission, records: Sequence[InspectionRecord], tank: Tank) -> str:
    """The mission's report as one HTML document (see the module docstring)."""
    esc = html.escape
    counts = {f: sum(1 for r in records if r.result is f) for f in Finding}
    total_s = sum(r.duration_s for r in records)
    carriages = sorted({r.carriage_m for r in records if r.carriage_m is not None})
    csv_text = render_csv(records)
    csv_href = "data:text/csv;charset=utf-8;base64," + base64.b64encode(
        csv_text.encode("utf-8")
    ).decode("ascii")
    legend = "".join(
        f'<span><i class="swatch" style="background:{_rgb(FINDING_COLOURS[f])}"></i>'
        f"{f} {counts[f]}</span>"
        for f in Finding
    )
    rows = []
    for r in records:
        q_deg = None if r.q_rad is None else ", ".join(f"{math.degrees(q):.1f}" for q in r.q_rad)
        xyz = "—" if r.p_world_m is None else ", ".join(f"{x:.3f}" for x in r.p_world_m)
        colour = _rgb(FINDING_COLOURS[r.result])
        rows.append(
            f'<tr data-point="{r.index}" data-result="{r.result}">'
            f'<td class="num">{r.index + 1}</td>'
            f"<td>{esc(r.wall)}<br>u {r.u_m:.3f}, v {r.v_m:.3f} m</td>"
            f"<td>{xyz}</td>"
            f'<td class="num">{_fmt(r.carriage_m, digits=3, unit=" m")}</td>'
            f'<td><span class="result" style="background:{colour}">{r.result}</span>'
            f"<br>{esc(r.detail)}</td>"
            f'<td class="num">{_fmt(r.residual_m, 1000.0, 1, " mm")}<br>'
            f"{_fmt(r.orientation_error_deg, unit='°')}</td>"
            f'<td class="num">{_fmt(r.latch_offset_m, 1000.0, 0, " mm")}</td>'
            f'<td class="num">{r.duration_s:.1f} s</td>'
            f"<td>{'—' if q_deg is None else f'{q_deg} ({r.q_at})'}</td>"
            f"<td>{esc('; '.join(r.alarms)) or 'none'}</td></tr>"
        )
    records_html = "".join(
        f'<li data-point="{r.index}"><ul class="record">'
        + "".join(f"<li>{esc(line)}</li>" for line in record_lines(r))
        + "</ul></li>"
        for r in records
    )
    empty = "" if records else '<p class="muted" id="no-records">No point has a verdict yet.</p>'
    return f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; style-src 'unsafe-inline'">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>Mission report — {esc(mission.name)}</title>
<style>{_STYLE}</style>
</head>
<body data-mission-id="{esc(mission.id)}">
<h1>Mission report — {esc(mission.name)}</h1>
<p class="muted">mission {esc(mission.id)} · {esc(str(mission.state))} · created
{esc(mission.created_at.isoformat(timespec="seconds"))} · last change
{esc(mission.updated_at.isoformat(timespec="seconds"))} · compartment {esc(tank.name)}</p>
<p id="summary">{len(records)} of {len(mission.points)} points with a verdict ·
{total_s:.1f} s at the points · carriage at
{", ".join(f"{c:.3f} m" for c in carriages) or "—"}</p>
<p class="legend">{legend}</p>
<p><a id="csv-link" download="mission-{esc(mission.id)}.csv" href="{csv_href}">The points
as CSV</a></p>
{empty}
<h2>Where: the walls seen from inside (u right, v up)</h2>
{_wall_maps_svg(tank, records)}
<h2>Time per stage</h2>
{_stage_times_svg(records)}
<h2>Residual error at the latch</h2>
{_residuals_svg(records)}
<h2>Points</h2>
<table id="points">
<thead><tr><th>#</th><th>wall, (u, v)</th><th>tank frame x, y, z [m]</th><th>carriage</th>
<th>result</th><th>residual, orientation at the latch</th><th>latch offset</th><th>time</th>
<th>joints [deg]</th><th>alarms</th></tr></thead>
<tbody>{"".join(rows)}</tbody>
</table>
<h2>Records</h2>
<ol id="records">{records_html}</ol>
</body>
</html>
"""


def write_report(
    mission: Mission, records: Sequence[InspectionRecord], tank: Tank, out_dir: Path
) -> tuple[Path, Path]:
    """Write ``mission-<id>.html`` and ``mission-<id>.csv`` into ``out_dir`` (created)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    html_path = out_dir / f"mission-{mission.id}.html"
    csv_path = out_dir / f"mission-{mission.id}.csv"
    html_path.write_text(render_html(mission, records, tank), encoding="utf-8")
    csv_path.write_text(render_csv(records), encoding="utf-8")
    return html_path, csv_path


def mission_report(
    mission_id: str, *, data_dir: str | Path | None, out: Path | None, tank_file: str | None
) -> int:
    """``roboship report --mission ID``: the mission's report from the missions database,
    offline (no console needed). Prints the two paths; 2 with a message on stderr when
    there is no such mission or no database."""
    from controller.tank import load_tank
    from server.missions import MissionStore
    from server.paths import resolve_data_dir

    directory = resolve_data_dir(data_dir)
    db = directory / "missions.sqlite"
    if not db.is_file():
        print(f"roboship report: no missions database at {db}", file=sys.stderr)
        return 2
    with MissionStore(db) as store:
        mission = store.get(mission_id)
        if mission is None:
            print(f"roboship report: no mission {mission_id!r} in {db}", file=sys.stderr)
            return 2
        records = records_from_dicts(store.inspections(mission_id))
    tank = load_tank(tank_file)
    out_dir = out if out is not None else Path(f"mission-{mission_id}-report")
    for path in write_report(mission, records, tank, out_dir):
        print(path)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``roboship report --mission ID [--data-dir DIR] [--out DIR] [--tank FILE]``."""
    parser = argparse.ArgumentParser(
        prog="roboship report --mission",
        description="A mission's report (HTML with inline figures, and CSV of the points).",
    )
    parser.add_argument("--mission", required=True, help="the mission's id")
    parser.add_argument("--data-dir", default=None, help="where missions.sqlite is")
    parser.add_argument("--out", type=Path, default=None, help="output directory")
    parser.add_argument("--tank", default=None, help="tank file (default: the packaged one)")
    args = parser.parse_args(argv)
    from server.progress import Progress

    with Progress("report") as progress:
        progress.stage(f"mission {args.mission}")
        return mission_report(
            args.mission, data_dir=args.data_dir, out=args.out, tank_file=args.tank
        )


if __name__ == "__main__":
    sys.exit(main())
