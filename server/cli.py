"""``roboship``: the command line of the console.

Subcommands:
    serve        the console: control loop, REST/WebSocket API, operator page
    simulate     one wall setpoint, headless, with a summary (simulator or Dynamixel bus)
    plan         the way to one wall point: goal configuration, path, clearance, time
    campaign     many reachable wall setpoints, aggregate figures
    emulate-bus  a virtual Dynamixel Protocol 1.0 bus on a pty, backed by the simulator
    calibrate    actuator offsets from a motion-capture log (appendix B)
    report       PNG figures (the report's kinds) from an MCAP recording, or a mission's
                 report (--mission ID: HTML with inline figures, and CSV)
    recording    ``recording repair FILE``: a recording left unfinished (kill -9, power
                 cut) rewritten with its summary and index

Global options (before the command): ``--log-level`` (default ``info``, or
``ROBOSHIP_LOG_LEVEL``) and ``--version``. Exit codes: 0 done, 2 bad input (one line on
stderr naming the field), 130 interrupted (Ctrl-C); ``simulate`` 3 stalled,
``calibrate`` 1 not identifiable.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import socket
import sys
import threading
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from types import FrameType
from typing import Any, NoReturn

from controller.errors import RoboshipError
from server.paths import calibrated_hardware_file, resolve_data_dir

EXIT_BAD_INPUT = 2
#: ``simulate``: the loop gave up on the setpoint (a stall verdict, with its cause).
EXIT_STALLED = 3
#: Interrupted by SIGINT (Ctrl-C): 128 + 2, as a shell reports it.
EXIT_INTERRUPTED = 130
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")
#: ``serve``'s GIL switch interval [s]. Measured with ``bench/bench_server.py`` on the
#: README's 2-core VM, six 30 s phases at 0.1 ms each beside one at 0.5 ms in the same run
#: (load 0.4-2.9): loop period jitter p99 median 0.47 ms (0.35-1.32) against 0.88 ms
#: (0.51-1.26), lower in five pairs of six; with the page open in Chromium 1.55 against
#: 2.55 ms. WebSocket frame age p95 20-23 ms against 17-22 ms, the same frame counts.
SERVE_GIL_SWITCH_INTERVAL_S = 0.0001
#: Loggers that follow ``--log-level``; everything else (numba, matplotlib, asyncio,
#: websockets, ...) logs warnings and above only.
OWN_LOGGERS = ("controller", "hardware", "server", "uvicorn")

log = logging.getLogger("server.cli")


def configure_logging(level: str) -> None:
    """Configure logging for the process: the one place that does (libraries only
    call ``logging.getLogger(__name__)``). Called by :func:`main` alone.

    Args:
        level: One of :data:`LOG_LEVELS`: the level of the project's loggers and
            uvicorn's; third-party loggers stay at warning; uvicorn's per-request
            access log shows at ``debug`` only.
    """
    numeric = logging.getLevelNamesMapping()[level.upper()]
    handler = logging.StreamHandler()  # stderr
    handler.setFormatter(
        logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S")
    )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(max(numeric, logging.WARNING))
    for name in OWN_LOGGERS:
        logging.getLogger(name).setLevel(numeric)
    access = numeric if numeric <= logging.DEBUG else max(numeric, logging.WARNING)
    logging.getLogger("uvicorn.access").setLevel(access)


def _version() -> str:
    try:
        return metadata.version("roboship")
    except metadata.PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed)"


def _log_level_option(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument(
        "--log-level",
        type=str.lower,
        choices=LOG_LEVELS,
        default=default,
        help="log level of the console's messages on stderr (default: info, or ROBOSHIP_LOG_LEVEL)",
    )


class _Parser(argparse.ArgumentParser):
    """argparse, with a usage error that says it is one (exit 2 is also a refused
    setpoint's code: the message tells them apart)."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(
            EXIT_BAD_INPUT,
            f"{self.prog}: usage error (the command line, not a verdict on the point): {message}\n",
        )


def _global_parser() -> argparse.ArgumentParser:
    """The options that come before the command (``roboship --log-level debug serve``)."""
    p = _Parser(add_help=False)
    _log_level_option(p, os.environ.get("ROBOSHIP_LOG_LEVEL", "info").lower())
    p.add_argument("--version", action="version", version=f"roboship {_version()}")
    return p


def _split_global(raw: list[str]) -> tuple[list[str], list[str]]:
    """``raw`` as (the global options, the command and its arguments)."""
    i = 0
    while i < len(raw) and raw[i].startswith("-"):
        i += 2 if raw[i] == "--log-level" else 1
    return raw[:i], raw[i:]


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers") from None
    if len(values) != n:
        raise argparse.ArgumentTypeError(f"{what} must be {n} comma-separated numbers")
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{what} must be finite numbers")
    return values


def _rate(text: str) -> float:
    """``--rate HZ``: a control rate the console can run at."""
    from controller.impedance import check_rate_hz

    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a control rate [Hz]") from None
    try:
        return check_rate_hz(rate)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


_RATE_HELP = (
    "control rate [Hz], 10 to <1000 (default: the mode's, the report's 16 Hz in seed "
    "mode, 100 Hz in improved mode)"
)


def _carriage(text: str) -> float | str:
    """``--carriage``: a position along the rail [m], or ``auto`` (where to stand)."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            "--carriage must be a position along the rail [m] or 'auto'"
        ) from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError("--carriage must be a finite position [m] or 'auto'")
    return value


_CARRIAGE_HELP = (
    "carriage position along the rail [m], or 'auto': the stop nearest the point from "
    "which the planner finds a collision-free plan (default: the tank file's)"
)


def _uv(text: str) -> tuple[float, ...]:
    return _floats(text, 2, "--at U,V")


def _xyz(text: str) -> tuple[float, ...]:
    return _floats(text, 3, "a point X,Y,Z")


def _add_controller_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mode",
        choices=("seed", "improved"),
        default="improved",
        help="the report's controller (seed) or ours (improved)",
    )
    p.add_argument("--no-integral", action="store_true", help="PD only (no integral stage)")
    p.add_argument("--no-gravity", action="store_true", help="no gravity compensation")
    _add_option_flags(p)
    p.add_argument("--duration", type=float, default=30.0, help="longest simulated time [s]")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--tank", default=None, help="tank TOML (default: the packaged compartment)")


def _add_option_flags(p: argparse.ArgumentParser) -> None:
    """The controller's optional terms; left out, each takes the mode's default."""
    p.add_argument(
        "--avoidance",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="obstacle avoidance, appendix C (default: on in improved, off in seed)",
    )
    p.add_argument(
        "--redundancy",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="null-space task: joint limits, joint 2's load (default: off)",
    )
    p.add_argument(
        "--load-sharing",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the wall carries part of the weight once latched (default: on in improved)",
    )
    p.add_argument(
        "--planner",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="global planning: a collision-free joint-space path to every setpoint, and "
        "only setpoints with one accepted (default: on in improved, off in seed; "
        "--no-planner is the report's direct approach, for comparison)",
    )


def _option_kwargs(args: argparse.Namespace) -> dict[str, bool | None]:
    return {
        "avoidance": args.avoidance,
        "redundancy": args.redundancy,
        "load_sharing": args.load_sharing,
        "planner": args.planner,
    }


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="roboship",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[_global_parser()],
    )
    # Also accepted after an argparse-parsed command (``roboship serve --log-level debug``);
    # SUPPRESS keeps the global value when it is not given there.
    after = _Parser(add_help=False)
    _log_level_option(after, argparse.SUPPRESS)
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser(
        "simulate",
        parents=[after],
        help="one wall setpoint on the simulator, headless",
        description="Run one wall setpoint to its verdict. Exit codes: 0 the run ended "
        "(see 'reached'/'latched'), 2 the setpoint was refused, 3 the loop gave up on it "
        "(stalled, with the cause).",
    )
    where = sim.add_mutually_exclusive_group(required=True)
    where.add_argument("--wall", help="wall name (see the tank file), with --at U,V")
    where.add_argument("--target", type=_xyz, help="a point X,Y,Z [m] on a wall, tank frame")
    sim.add_argument("--at", type=_uv, help="U,V [m] on the wall")
    sim.add_argument("--normal", type=_xyz, help="inward normal NX,NY,NZ with --target")
    sim.add_argument("--seed", type=int, default=0, help="seed of the simulated arm")
    sim.add_argument("--carriage", type=_carriage, default=None, help=_CARRIAGE_HELP)
    sim.add_argument("--trace", default=None, help="write a per-tick CSV trace here")
    sim.add_argument("--settle", type=float, default=3.0, help="run on after latching [s]")
    sim.add_argument("--rate", type=_rate, default=None, metavar="HZ", help=_RATE_HELP)
    sim.add_argument(
        "--backend",
        choices=("sim", "dynamixel"),
        default="sim",
        help="in-process simulator (lock-step) or the Dynamixel driver (real time)",
    )
    sim.add_argument("--port", default=None, help="serial device for --backend dynamixel")
    sim.add_argument("--baud", type=int, default=None, help="baud rate for --backend dynamixel")
    sim.add_argument(
        "--hardware",
        default=None,
        help="hardware file for --backend dynamixel (default: the data directory's "
        "calibrated arm.toml if there is one, else the packaged one)",
    )
    sim.add_argument("--data-dir", default=None, help="where to look for the calibrated arm.toml")
    _add_controller_options(sim)

    plan = sub.add_parser(
        "plan",
        parents=[after],
        help="plan the way to one wall point (goal configuration, path), nothing moves",
        description="Plan the path to one wall point from the arm's park pose (or --from-q): "
        "the goal configuration (IK branch), the path, its smallest clearance and the "
        "estimated time. Nothing moves. Exit codes: 0 planned, 2 refused (the reason on "
        "stderr: off the wall, in a manhole, out of reach, no collision-free path) — or "
        "a usage error, which argparse reports as 'usage error' with the usage line.",
    )
    plan.add_argument("--wall", required=True, help="wall name (see the tank file)")
    plan.add_argument("--at", type=_uv, required=True, help="U,V [m] on the wall")
    plan.add_argument("--carriage", type=_carriage, default=None, help=_CARRIAGE_HELP)
    plan.add_argument(
        "--from-q",
        type=lambda text: _floats(text, 6, "six joint angles Q1,...,Q6 [rad]"),
        default=None,
        help="start pose Q1,...,Q6 [rad] (default: the park pose, where the arm starts)",
    )
    plan.add_argument("--seed", type=int, default=0, help="seed of the planner")
    plan.add_argument("--budget", type=float, default=1.0, help="planning time budget [s]")
    plan.add_argument("--tank", default=None, help="tank TOML (default: the packaged one)")
    plan.add_argument("--json", action="store_true", help="print one JSON object")

    serve = sub.add_parser(
        "serve", parents=[after], help="the console: control loop, REST/WebSocket API, page"
    )
    serve.add_argument(
        "--backend",
        choices=("sim", "dynamixel"),
        default=None,
        help="simulator (default) or the Dynamixel servos",
    )
    serve.add_argument("--port", default=None, help="serial device for --backend dynamixel")
    serve.add_argument("--baud", type=int, default=None, help="bus baud rate")
    serve.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    serve.add_argument("--http-port", type=int, default=None, help="HTTP port (default 8000)")
    serve.add_argument("--viser-port", type=int, default=None, help="3D view port (8080)")
    serve.add_argument("--config", default=None, help="settings TOML file")
    serve.add_argument(
        "--data-dir",
        default=None,
        help="missions database, recordings, calibrated arm.toml (default: "
        "$XDG_DATA_HOME/roboship or ~/.local/share/roboship; or ROBOSHIP_DATA_DIR)",
    )
    serve.add_argument("--mode", choices=("seed", "improved"), default=None)
    serve.add_argument("--rate", type=_rate, default=None, metavar="HZ", help=_RATE_HELP)
    serve.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=8765,
        default=None,
        metavar="PORT",
        help="also start Foxglove's WebSocket server (live 3D view) on PORT (default 8765)",
    )
    serve.add_argument(
        "--loop-thread",
        action="store_true",
        help="run the control loop in a thread of this process, not in a process of its "
        "own (the default: its tick then waits for no thread of the web server)",
    )
    _add_option_flags(serve)

    emu = sub.add_parser(
        "emulate-bus",
        help="a virtual Protocol 1.0 bus on a pty, backed by the simulator",
        add_help=False,
    )
    emu.add_argument("args", nargs=argparse.REMAINDER)

    sub.add_parser(
        "report",
        help="PNG figures from an MCAP recording; --mission ID: a mission's report",
        add_help=False,
    )
    rec = sub.add_parser("recording", help="recordings: repair one left unfinished by a crash")
    rec_sub = rec.add_subparsers(dest="recording_command", required=True)
    repair = rec_sub.add_parser(
        "repair",
        parents=[after],
        help="rewrite an unfinished recording with its summary and index",
        description="A recording cut by kill -9 or a power cut has no summary, index or "
        "footer: indexed readers (mcap's make_reader, Foxglove) refuse it. This reads "
        "every message up to the cut and writes them again with mcap's writer. Exit "
        "codes: 0 repaired (or already complete), 2 not a recording, or still being "
        "recorded by a running console.",
    )
    repair.add_argument("file", type=Path, help="the recording (run-*.mcap)")
    repair.add_argument(
        "-o",
        "--output",
        type=Path,
        default=None,
        help="write the repaired recording here (default: replace FILE, atomically)",
    )
    repair.add_argument(
        "--force", action="store_true", help="even if a running console still records to it"
    )
    cal = sub.add_parser(
        "calibrate", parents=[after], help="actuator offsets from a motion-capture log (app. B)"
    )
    cal.add_argument("log", help="CSV: t_s, j1_counts..j6_counts, pivot_x_m..pivot_z_m[, m1..m4]")
    cal.add_argument(
        "--pivot",
        type=_xyz,
        required=True,
        help="pivot (tracked marker) in joint 6's frame, X,Y,Z [m]",
    )
    cal.add_argument("--estimate-pivot", action="store_true", help="also fit the pivot")
    cal.add_argument("--estimate-base", action="store_true", help="also fit the base pose")
    cal.add_argument(
        "--hardware",
        default=None,
        help="hardware file to calibrate against and, with --write, to write (default: "
        "the data directory's arm.toml if there is one, else the packaged one)",
    )
    cal.add_argument(
        "--write",
        action="store_true",
        help="write the offsets: into --hardware FILE if given, else into arm.toml in the "
        "data directory (never into the installed package)",
    )
    cal.add_argument("--data-dir", default=None, help="data directory (see 'serve --data-dir')")
    cal.add_argument("--force", action="store_true", help="write even if not identifiable")
    cal.add_argument(
        "--marker-areas",
        type=_marker_areas,
        default="report",
        metavar="A1,A2,A3,A4|none",
        help="the marker set's triangle areas [cm²] for the B.3 check, in the order "
        "m1-m2-m3, m1-m2-m4, m1-m3-m4, m2-m3-m4 (default: the report's Table B.1, "
        "45.5,50.9,61.6,67.0); 'none' checks the spread only",
    )
    cal.add_argument("--json", action="store_true", help="print one JSON object")

    camp = sub.add_parser(
        "campaign", parents=[after], help="many reachable wall setpoints, aggregate figures"
    )
    camp.add_argument("--n", type=int, default=20, help="number of setpoints")
    camp.add_argument("--seed", type=int, default=0, help="seed of the draw and the arms")
    camp.add_argument(
        "--compare",
        action="store_true",
        help="run the campaign for each option set (plain, avoidance, redundancy, "
        "load_sharing, all) and report them side by side",
    )
    camp.add_argument(
        "--mission",
        action="store_true",
        help="visit the points one after the other in one run (heat carries over)",
    )
    camp.add_argument("--dwell", type=float, default=None, help="time latched on each point [s]")
    camp.add_argument(
        "--carriage",
        type=_carriage,
        default=None,
        help="carriage position [m] for every point, or 'auto': each point from the stop "
        "nearest it that plans (default: the tank file's position)",
    )
    camp.add_argument("--ambient", type=float, default=None, help="tank air temperature [°C]")
    camp.add_argument(
        "--initial-temperature", type=float, default=None, help="servo temperature at start [°C]"
    )
    camp.add_argument(
        "--draw",
        choices=("reachable", "uniform"),
        default="reachable",
        help="reachable: only IK-reachable points (default); uniform: over all walls, "
        "unfiltered (the console refuses what it cannot do, with the reason)",
    )
    camp.add_argument(
        "--arms",
        type=int,
        default=None,
        help="run every point on N simulated arms (simulator seeds 0..N-1), the points "
        "drawn from --seed alone (default: point k on the arm of seed 1000*SEED+k)",
    )
    camp.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="processes running the campaign's runs (default: the CPUs this process may "
        "use; 1: in this process)",
    )
    camp.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run on a Dask distributed cluster (tcp://HOST:8786; 'local': a LocalCluster "
        "of --jobs workers started here). Needs pip install 'roboship[cluster]' here and on "
        "every worker",
    )
    camp.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE",
        help="stream every run's record to FILE (JSON lines) as it finishes",
    )
    camp.add_argument(
        "--resume",
        action="store_true",
        help="with --out: keep the runs already in FILE (by the hash of their inputs) and "
        "run only the others (failed ones again)",
    )
    camp.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="repeatable; run the product of the values, one row per combination. KEY: a "
        "field of PUT /api/gains (free.k_t_n_m, compliant.damping_nm_s_rad, "
        "torque_limit_nm, integral_enabled, mode, ...; a vector takes one value for all "
        "joints or a|b|c|d|e|f), scale (the seed tables' factor) or rate_hz",
    )
    camp.add_argument(
        "--rate",
        "--rate-hz",
        dest="rate_hz",
        type=_rate,
        default=None,
        metavar="HZ",
        help=_RATE_HELP,
    )
    camp.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress on stderr (default: a bar on a terminal, plain lines otherwise)",
    )
    _add_controller_options(camp)
    return parser


def _print_summary(summary: dict[str, Any]) -> None:
    t = summary["target"]
    print(
        f"setpoint {t['wall']} (u={t['u_m']:.3f}, v={t['v_m']:.3f}) m, "
        f"mode {summary['mode']}, {summary['simulated_s']:.1f} s simulated"
    )
    for s in summary["stages"]:
        print(f"  {s['t_s']:7.2f} s  {s['stage']:<10} {s['reason']}")
    ttm = summary["time_to_margin_s"]
    print(f"reached the margin: {f'yes, at {ttm:.2f} s' if ttm is not None else 'no'}")
    stalled = summary.get("stalled")
    if stalled is not None:
        print(f"stalled at {stalled['t_s']:.2f} s ({stalled['cause']}): {stalled['detail']}")
    print(
        f"final error: {summary['final_position_error_m'] * 100:.1f} cm, "
        f"{summary['final_orientation_error_deg']:.1f}°"
    )
    if summary["latched"]:
        print(
            f"latched on the wall {summary['latch_offset_from_setpoint_m'] * 100:.1f} cm from "
            "the setpoint (small stroke reach 10 cm)"
        )
    else:
        print("not latched")
    for f in summary["faults"]:
        print(f"  fault at {f['t_s']:.2f} s on {f['servo']}: {', '.join(f['errors'])}")
    for c in summary["collisions"]:
        print(f"  collision at {c['t_s']:.2f} s: {c['link']} hit {c['obstacle']}")
    options = [k for k in ("avoidance", "redundancy", "load_sharing") if summary.get(k)]
    clearance = summary.get("min_clearance_m")
    print(
        f"options: {', '.join(options) or 'none'}"
        + (f"; smallest clearance {clearance * 100:.1f} cm" if clearance is not None else "")
        + (f"; via {summary['waypoints']} intermediate points" if summary.get("waypoints") else "")
    )


def _hardware_file(given: str | None, data_dir: str | None) -> str | None:
    """``--hardware`` if given, else the data directory's calibrated file if there is
    one, else ``None`` (the packaged file)."""
    if given is not None:
        return given
    calibrated = calibrated_hardware_file(resolve_data_dir(data_dir))
    return str(calibrated) if calibrated.is_file() else None


def _simulate(args: argparse.Namespace) -> int:
    from server.simulate import Scenario, run_scenario

    if args.wall is not None and args.at is None:
        print("roboship simulate: --wall needs --at U,V", file=sys.stderr)
        return EXIT_BAD_INPUT
    carriage_m = args.carriage
    if carriage_m == "auto":
        if args.wall is None:
            print("roboship simulate: --carriage auto needs --wall and --at", file=sys.stderr)
            return EXIT_BAD_INPUT
        carriage_m = _stand(args.tank, args.wall, args.at, args.seed).carriage_m
        print(f"carriage auto: {carriage_m:.2f} m", file=sys.stderr)
    scenario = Scenario(
        wall=args.wall,
        u_m=args.at[0] if args.at else math.nan,
        v_m=args.at[1] if args.at else math.nan,
        point_m=args.target,
        normal=args.normal,
        mode=args.mode,
        integral=not args.no_integral,
        gravity=not args.no_gravity,
        duration_s=args.duration,
        settle_s=args.settle,
        period_s=None if args.rate is None else 1.0 / args.rate,
        seed=args.seed,
        carriage_m=carriage_m,
        tank_path=args.tank,
        avoidance=args.avoidance,
        redundancy=args.redundancy,
        load_sharing=args.load_sharing,
        planner=args.planner,
        backend=args.backend,
        port=args.port,
        baud=args.baud,
        hardware_path=_hardware_file(args.hardware, args.data_dir),
    )
    if args.trace:
        with open(args.trace, "w", newline="") as trace:
            summary = run_scenario(scenario, trace=trace)
    else:
        summary = run_scenario(scenario)
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    return EXIT_STALLED if summary["stalled"] is not None else 0


def _plan(args: argparse.Namespace) -> int:
    import numpy as np

    from controller.errors import UnreachableTargetError
    from controller.model import ArmModel
    from controller.park import PARK_Q_RAD
    from controller.stand import StandFinder, refusal_with_stand
    from controller.tank import load_tank
    from controller.target import wall_target
    from server.planning import Planner

    if not (math.isfinite(args.budget) and args.budget > 0.0):
        print("roboship plan: refused: --budget must be a time > 0 s", file=sys.stderr)
        return EXIT_BAD_INPUT
    tank = load_tank(args.tank)
    carriage_m = args.carriage
    if carriage_m == "auto":
        carriage_m = _stand(
            args.tank, args.wall, args.at, args.seed, budget_s=args.budget
        ).carriage_m
    arm = ArmModel.load(T_world_base=tank.T_world_base(carriage_m))
    q_start = np.array(PARK_Q_RAD if args.from_q is None else args.from_q, dtype=np.float64)
    if np.any(q_start < arm.q_min_rad) or np.any(q_start > arm.q_max_rad):
        print(
            "roboship plan: refused: --from-q is outside the joint limits "
            f"{np.round(arm.q_min_rad, 3).tolist()} .. {np.round(arm.q_max_rad, 3).tolist()}",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    planner = Planner(arm, tank, carriage_m, time_budget_s=args.budget, seed=args.seed)
    try:
        target = wall_target(tank, arm, arm.create_data(), args.wall, args.at[0], args.at[1])
        planned = planner.plan(target, q_start)
    except UnreachableTargetError as exc:
        # Name the nearest stop from which the point plans ("reachable from carriage 1.65 m").
        here = tank.carriage.position_m if carriage_m is None else float(carriage_m)
        finder = StandFinder(arm, tank, time_budget_s=args.budget, seed=args.seed)
        stand = finder.find(args.wall, args.at[0], args.at[1], prefer_m=here)
        raise UnreachableTargetError(
            refusal_with_stand(exc.reason, stand, here),
            residual_m=exc.residual_m,
            residual_rad=exc.residual_rad,
        ) from None
    finally:
        planner.close()
    plan = planned.plan
    assert plan is not None
    out: dict[str, Any] = {
        "target": {
            "wall": planned.wall,
            "u_m": planned.u_m,
            "v_m": planned.v_m,
            "p_world_m": [round(float(x), 4) for x in planned.p_wall_world_m],
        },
        "carriage_m": tank.carriage.position_m if carriage_m is None else carriage_m,
        "q_start_rad": [round(float(x), 6) for x in q_start],
        **plan.summary(),
        "tool_path_world_m": [[round(float(x), 4) for x in p] for p in plan.tool_path_world_m],
    }
    if args.json:
        print(json.dumps(out))
        return 0
    t = out["target"]
    print(
        f"planned {t['wall']} ({t['u_m']:.3f}, {t['v_m']:.3f}) m from carriage "
        f"{out['carriage_m']:.2f} m with {plan.planner}: "
        f"branch {plan.goal.branch}, smallest clearance {plan.min_clearance_m * 100:.1f} cm, "
        f"transit {plan.transit.duration_s:.1f} s, estimated {plan.estimated_time_s:.1f} s "
        f"(planned in {plan.plan_time_s:.2f} s)"
    )
    print(f"  goal q [rad] {np.round(plan.goal.q_rad, 3).tolist()}")
    print(f"  pre-pose q [rad] {np.round(plan.q_pre_rad, 3).tolist()}")
    if plan.alternatives:
        print(f"  other branches: {', '.join(a.branch for a in plan.alternatives)}")
    if plan.park is None:
        print("  no collision-free park path from the pre-pose: an e-stop there holds")
    return 0


def _stand(
    tank_path: str | None,
    wall: str,
    at: tuple[float, ...],
    seed: int,
    *,
    budget_s: float = 1.0,
) -> Any:
    """Where to stand for (wall, u, v) (:class:`controller.stand.StandFinder`): the stop
    nearest the point that plans; a point no stop reaches is refused (exit 2)."""
    from controller.errors import UnreachableTargetError
    from controller.model import ArmModel
    from controller.stand import StandFinder
    from controller.tank import load_tank

    tank = load_tank(tank_path)
    finder = StandFinder(ArmModel.load(), tank, time_budget_s=budget_s, seed=seed)
    stand = finder.find(wall, at[0], at[1])
    if stand.carriage_m is None:
        raise UnreachableTargetError(
            f"{wall} at u={at[0]:.3f} m, v={at[1]:.3f} m: no carriage stop along the rail "
            f"reaches it ({stand.reason})",
            residual_m=math.nan,
            residual_rad=math.nan,
        )
    return stand


def _campaign(args: argparse.Namespace) -> int:
    from server.campaign import SweepError, check_out, compare_options, run_campaign, usable_cpus

    def refuse(message: str) -> int:
        print(f"roboship campaign: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT

    if args.n < 1:
        return refuse("--n must be at least 1")
    if args.dwell is not None and not (math.isfinite(args.dwell) and args.dwell >= 0.0):
        return refuse("--dwell must be a time >= 0 s")
    if args.arms is not None and args.arms < 1:
        return refuse("--arms must be at least 1")
    if args.jobs is not None and args.jobs < 1:
        return refuse("--jobs must be at least 1 (1: in this process)")
    try:
        check_out(args.out, args.resume)
    except SweepError as exc:
        return refuse(str(exc))
    if args.mission or args.compare:
        what = "--mission" if args.mission else "--compare"
        given = [
            name
            for name, value in (
                ("--arms", args.arms),
                ("--scheduler", args.scheduler),
                ("--out", args.out),
                ("--sweep", args.sweep or None),
            )
            if value is not None
        ]
        if args.mission and args.jobs not in (None, 1):
            given.append("--jobs")
        if given:
            return refuse(
                f"{', '.join(given)} not with {what} "
                + (
                    "(a mission is one run: its points share the arm and its heat)"
                    if args.mission
                    else "(run the option sets one by one with --avoidance etc.)"
                )
            )
    jobs = usable_cpus() if args.jobs is None else args.jobs
    common: dict[str, Any] = {
        "mode": args.mode,
        "integral": not args.no_integral,
        "gravity": not args.no_gravity,
        "duration_s": args.duration,
        "tank_path": args.tank,
        "dwell_s": args.dwell,
        "mission": args.mission,
        "initial_temperature_c": args.initial_temperature,
        "ambient_c": args.ambient,
        "planner": args.planner,
        "draw": args.draw,
        "rate_hz": args.rate_hz,
        "progress": not args.no_progress,
    }
    if not args.mission:
        common["jobs"] = jobs
    if args.compare and args.carriage is not None:
        return refuse("--carriage is not for --compare")
    try:
        if args.sweep:
            return _sweep(args, jobs)
        if args.compare:
            compared = compare_options(args.n, args.seed, **common)
            if args.json:
                print(json.dumps(compared))
            else:
                _print_comparison(compared)
            return 0
        result = run_campaign(
            args.n,
            args.seed,
            **common,
            carriage=args.carriage,
            avoidance=args.avoidance,
            redundancy=args.redundancy,
            load_sharing=args.load_sharing,
            **(
                {}
                if args.mission
                else {
                    "arms": args.arms,
                    "scheduler": args.scheduler,
                    "out": args.out,
                    "resume": args.resume,
                }
            ),
        )
    except SweepError as exc:
        return refuse(str(exc))
    if args.json:
        print(json.dumps(result))
    elif args.mission:
        _print_comparison({"n": args.n, "seed": args.seed, "options": {"mission": result}})
    else:
        print(
            f"{result['runs_total']} runs ({result['n']} setpoints"
            + (f" x {result['arms']} arms" if result["arms"] else "")
            + f"), mode {result['mode']}: reached "
            f"{result['reached_fraction']:.0%}, latched {result['latched_fraction']:.0%}; "
            f"time to margin median {result['median_time_to_margin_s']} s, worst "
            f"{result['worst_time_to_margin_s']} s; overloads {result['runs_with_overload']}, "
            f"overheats {result['runs_with_overheat']}, collisions "
            f"{result['runs_with_collision']}; stalled {result['stalled']}"
            + (
                " (" + ", ".join(f"{k} {v}" for k, v in result["stalls_by_cause"].items()) + ")"
                if result["stalls_by_cause"]
                else ""
            )
            + f"; refused {result['rejected']}; failed {result['failed']}"
        )
        for f in result["failed_tasks"]:
            t = f["target"]
            print(
                f"  failed: {t['wall']} ({t['u_m']:.3f}, {t['v_m']:.3f}) arm {f['arm_seed']}: "
                f"{f['error']}"
            )
    return 0


def _sweep(args: argparse.Namespace, jobs: int) -> int:
    """``campaign --sweep``: the product of the values, one summary per combination."""
    from server.campaign import (
        Task,
        check_combinations,
        combinations,
        draw_points,
        label_of,
        parse_sweep,
        point_campaigns,
    )

    sweep = parse_sweep(args.sweep)
    combos = combinations(sweep)
    base = Task(
        mode=args.mode,
        integral=not args.no_integral,
        gravity=not args.no_gravity,
        avoidance=args.avoidance,
        redundancy=args.redundancy,
        load_sharing=args.load_sharing,
        duration_s=args.duration,
        dwell_s=args.dwell,
        tank_path=args.tank,
        initial_temperature_c=args.initial_temperature,
        ambient_c=args.ambient,
        seed=args.seed,
        carriage=args.carriage,
        rate_hz=args.rate_hz,
    )
    check_combinations(base, combos, args.planner)  # a bad value: refused before the draw
    drawn = draw_points(
        args.n,
        args.seed,
        draw=args.draw,
        tank_path=args.tank,
        carriage=args.carriage,
        jobs=1 if args.scheduler is not None else jobs,
    )
    results = point_campaigns(
        drawn,
        base,
        n=args.n,
        draw=args.draw,
        planner=args.planner,
        combos=combos,
        arms=args.arms,
        jobs=jobs,
        scheduler=args.scheduler,
        out=args.out,
        resume=args.resume,
        progress=not args.no_progress,
    )
    keys = [k for k, _ in sweep]
    if args.json:
        dropped = ("runs", "rejected_targets")
        print(
            json.dumps(
                {
                    "n": args.n,
                    "seed": args.seed,
                    "arms": args.arms,
                    "sweep": {k: [v for kk, vv in sweep if kk == k for v in vv] for k in keys},
                    "combinations": [
                        {
                            "values": {
                                k: list(v) if isinstance(v, tuple) else v
                                for k, v in r["values"].items()
                            },
                            **{k: v for k, v in r["summary"].items() if k not in dropped},
                        }
                        for r in results
                    ],
                }
            )
        )
        return 0
    labels = [label_of(r["values"]) for r in results]
    width = max(len("combination"), *(len(x) for x in labels)) + 2
    first = results[0]["summary"]
    print(
        f"{first['runs_total']} runs per combination ({args.n} setpoints"
        + (f" x {args.arms} arms" if args.arms else "")
        + f", seed {args.seed}), {len(results)} combinations:"
    )
    print(
        f"{'combination':<{width}}{'reached':>8}{'latched':>8}{'median s':>9}{'worst s':>8}"
        f"{'stalled':>8}{'refused':>8}{'overload':>9}{'overheat':>9}{'collide':>8}"
        f"{'failed':>7}"
    )
    for label, r in zip(labels, results, strict=True):
        s = r["summary"]

        def num(value: Any) -> str:
            return "-" if value is None else f"{value:.2f}"

        print(
            f"{label:<{width}}{s['reached_fraction']:>8.0%}{s['latched_fraction']:>8.0%}"
            f"{num(s['median_time_to_margin_s']):>9}{num(s['worst_time_to_margin_s']):>8}"
            f"{s['stalled']:>8}{s['rejected']:>8}{s['runs_with_overload']:>9}"
            f"{s['runs_with_overheat']:>9}{s['runs_with_collision']:>8}{s['failed']:>7}"
        )
    return 0


def _print_comparison(compared: dict[str, Any]) -> None:
    print(
        f"{compared['n']} setpoints, seed {compared['seed']}:\n"
        f"{'option':<13}{'reached':>8}{'refused':>8}{'collisions':>11}{'J2 overheat':>12}"
        f"{'J2 mean |τ|':>12}{'J2 peak °C':>11}"
    )
    for name, r in compared["options"].items():
        overheat = r.get("runs_with_j2_overheat", int(bool(r.get("j2_overheat"))))
        print(
            f"{name:<13}{r['reached_fraction']:>8.0%}{r.get('rejected', 0):>8}"
            f"{r['runs_with_collision']:>11}{overheat:>12}"
            f"{r['j2_mean_abs_torque_nm']:>10.2f} N·m{r['j2_max_temperature_c']:>9.0f}"
        )


def _marker_areas(text: str) -> tuple[float, ...] | None:
    """``--marker-areas``: ``report`` (Table B.1), ``none``, or four areas [cm²]."""
    from hardware.calibration import TABLE_B1_AREAS_CM2

    if text == "report":
        return TABLE_B1_AREAS_CM2
    if text == "none":
        return None
    areas = _floats(text, 4, "--marker-areas (four triangle areas [cm²], 'report' or 'none')")
    if not all(a > 0.0 for a in areas):
        raise argparse.ArgumentTypeError("--marker-areas must be four positive areas [cm²]")
    return areas


def _calibrate(args: argparse.Namespace) -> int:
    from controller.model import ArmModel
    from hardware.calibration import (
        calibrate,
        format_report,
        load_mocap_log,
        marker_area_check,
        result_to_dict,
        write_offsets,
    )
    from hardware.config import DEFAULT_HARDWARE_PATH, load_hardware_config

    # Read the file the driver would use; write the one given, else the data
    # directory's (the packaged file may sit read-only in site-packages).
    target = (
        Path(args.hardware)
        if args.hardware
        else calibrated_hardware_file(resolve_data_dir(args.data_dir))
    )
    config_path = target if args.hardware or target.is_file() else DEFAULT_HARDWARE_PATH
    from server.progress import Progress

    config = load_hardware_config(config_path)
    with Progress("calibrate") as progress:
        progress.stage(f"reading {args.log}")
        log = load_mocap_log(args.log)
        progress.stage(f"fitting the offsets to {len(log.t_s)} samples")
        result = calibrate(
            log,
            config,
            ArmModel.load(),
            pivot_in_j6_m=args.pivot,
            estimate_pivot=args.estimate_pivot,
            estimate_base=args.estimate_base,
        )
        if log.p_markers_base_m is not None:
            progress.stage("checking the marker area")
        area = (
            marker_area_check(log, args.marker_areas) if log.p_markers_base_m is not None else None
        )
    if args.json:
        out = result_to_dict(result)
        if area is not None:
            out["marker_areas"] = {
                **result_to_dict(area),
                "warnings": list(area.warnings),
            }
        print(json.dumps(out, allow_nan=False))
    else:
        print(format_report(result, area))
    if args.write:
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            write_offsets(result, config, target, force=args.force)
        except (ValueError, OSError) as exc:
            print(f"roboship calibrate: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        note = "" if args.hardware else " (read by 'serve' and 'simulate' from there)"
        print(f"offsets written to {target.absolute()}{note}", file=sys.stderr)
    return 0 if result.identifiable else 1


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    overrides = {
        k: v
        for k, v in {
            "backend": args.backend,
            "port": args.port,
            "baud": args.baud,
            "host": args.host,
            "http_port": args.http_port,
            "viser_port": args.viser_port,
            "mode": args.mode,
            "period_s": None if args.rate is None else 1.0 / args.rate,
            "data_dir": args.data_dir,
            "foxglove_port": args.foxglove,
            **_option_kwargs(args),
        }.items()
        if v is not None
    }
    settings = Settings.load(args.config, **overrides)
    # The files the lifespan reads, checked here: a bad one is one line and exit 2, not
    # a traceback from inside uvicorn's startup.
    from controller.tank import load_tank
    from hardware.config import load_hardware_config

    load_tank(settings.tank_file)
    if settings.backend == "dynamixel":
        hardware = load_hardware_config(settings.hardware_file)
        if not settings.port and not hardware.bus.port:
            print(
                "roboship serve: --backend dynamixel needs --port DEVICE (or bus.port in the "
                "hardware file); it never falls back to the simulator",
                file=sys.stderr,
            )
            return EXIT_BAD_INPUT
        # The driver's own check at open, made here: from inside uvicorn's startup it
        # comes out below a traceback (in the loop's process as in a thread).
        from hardware.dynamixel.driver import missing_port

        missing = missing_port(settings.port or hardware.bus.port)
        if missing is not None:
            print(f"roboship serve: {missing}", file=sys.stderr)
            return EXIT_BAD_INPUT
    try:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(
            f"roboship serve: data directory {settings.data_dir}: {exc.strerror or exc} "
            "(choose another with --data-dir or ROBOSHIP_DATA_DIR)",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    # Hand the GIL over every 0.1 ms instead of CPython's 5 ms: the control-loop thread
    # waits less behind the web server's, the 3D view's and the recorder's Python work.
    sys.setswitchinterval(SERVE_GIL_SWITCH_INTERVAL_S)
    host = settings.host
    url = f"http://{'localhost' if host in ('127.0.0.1', '0.0.0.0') else host}:{settings.http_port}"
    print(f"RoboShip console on the {settings.backend}: open {url}/#token={settings.token}")
    print(f"  API docs {url}/docs ; commands need 'Authorization: Bearer {settings.token}'")
    print(f"  data in {settings.data_dir}")
    if settings.foxglove_port is not None:
        fox_host = "localhost" if host in ("127.0.0.1", "0.0.0.0") else host
        print(f"  Foxglove live view: open ws://{fox_host}:{settings.foxglove_port} in Foxglove")
    if settings.backend == "dynamixel":
        print(f"  hardware file {settings.hardware_file or 'packaged'}")
    # Bind the HTTP port before anything starts: uvicorn would bind only after the
    # lifespan (loop started, torque on, recording file created), then give up.
    try:
        sock = _bind(host, settings.http_port)
    except OSError as exc:
        print(
            f"roboship serve: cannot listen on {host}:{settings.http_port}: "
            f"{exc.strerror or exc} (is another console running? choose --http-port)",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    if settings.foxglove_port:
        # Checked here too (foxglove-sdk binds it in the lifespan): a taken port is one
        # line and exit 2, not a failed startup with a traceback.
        try:
            _bind(host, settings.foxglove_port).close()
        except OSError as exc:
            sock.close()
            print(
                f"roboship serve: --foxglove: cannot listen on {host}:{settings.foxglove_port}: "
                f"{exc.strerror or exc} (choose another port: --foxglove PORT)",
                file=sys.stderr,
            )
            return EXIT_BAD_INPUT
    with sock:
        config = uvicorn.Config(
            create_app(
                settings,
                freeze_heap=True,
                loop_process=False if args.loop_thread else settings.loop_process is not False,
            ),
            host=host,
            port=settings.http_port,
            # Logging is configure_logging's: uvicorn's loggers propagate to its handler.
            log_config=None,
            ws_max_size=65536,
            # Frames go uncompressed: permessage-deflate compresses each frame once per
            # client (its context is the client's), which was half the event loop's
            # time with 100 clients (bench/bench_ws.py); 2.6 kB x 30 /s a client is
            # nothing to a LAN.
            ws_per_message_deflate=False,
        )
        uvicorn.Server(config).run(sockets=[sock])
    return 0


def _bind(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host:port`` (as uvicorn binds it), not yet listening."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except BaseException:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


def _recording(args: argparse.Namespace) -> int:
    from server.recorder import repair_recording

    try:
        result = repair_recording(args.file, args.output, force=args.force)
    except (ValueError, OSError) as exc:
        print(f"roboship recording repair: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    topics = ", ".join(f"{topic} {n}" for topic, n in sorted(result.per_topic.items()))
    what = f"{result.messages} messages ({topics or 'none'}) over {result.duration_s:.1f} s"
    if result.output is None:
        print(f"{result.source}: already complete (summary and index present), {what}")
        return 0
    cut = "" if result.was_complete else f"; the unreadable tail was dropped ({result.error})"
    print(f"{result.output}: {what} written with summary and index{cut}")
    return 0


class _Interrupt:
    """SIGINT → :class:`KeyboardInterrupt`, as Python's default does, and remembered:
    a command that catches it (the bus emulator; uvicorn, which shuts down and raises
    the signal again) still exits with :data:`EXIT_INTERRUPTED`."""

    def __init__(self) -> None:
        self.seen = False
        self._previous: Any = None

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.seen = True
        raise KeyboardInterrupt

    def __enter__(self) -> _Interrupt:
        # As Python itself: a SIGINT the parent ignores (``nohup``, ``cmd &`` in a
        # script) stays ignored; off the main thread signals are not ours to set.
        if (
            threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
        ):
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


#: The commands that import the planner (OMPL's nanobind extension) and pinocchio.
_PLANNING_COMMANDS = frozenset({"serve", "simulate", "plan", "campaign"})


def _import_native_extensions() -> None:
    """Import OMPL and pinocchio with Ctrl-C held until they are loaded.

    A :class:`KeyboardInterrupt` raised by the SIGINT handler while nanobind runs an
    extension's module initialisation (OMPL's enums call back into Python) cannot
    unwind through its C++ frames: ``std::terminate``, SIGABRT, exit −6 and a C++
    traceback instead of 130 (CI, 8e2eb4b: Ctrl-C 0.4 s into ``campaign``). Held here,
    the interrupt is raised the moment the imports are done."""
    on_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGINT) if on_main_thread else None
    if not callable(previous):  # ignored, the default, or not ours to set
        _native_imports()
        return
    held: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        _native_imports()
    finally:
        signal.signal(signal.SIGINT, previous)
    if held:
        previous(signal.SIGINT, None)


def _native_imports() -> None:
    import pinocchio  # noqa: F401
    from ompl import base, geometric, util  # noqa: F401


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``roboship`` console script.

    Returns:
        The exit code; :data:`EXIT_INTERRUPTED` after Ctrl-C, without a traceback.
    """
    raw = list(sys.argv[1:] if argv is None else argv)
    with _Interrupt() as interrupt:
        try:
            code = _run(raw)
        except KeyboardInterrupt:
            code = EXIT_INTERRUPTED
    if not interrupt.seen and code != EXIT_INTERRUPTED:
        return code
    print("roboship: interrupted", file=sys.stderr)
    if interrupt.seen:
        # The command has cleaned up (its finally blocks ran). Leave now: a
        # KeyboardInterrupt that crossed an ``exec`` of source text (dataclasses and
        # namedtuples build methods so, at import time) makes CPython kill the process
        # with SIGINT at exit even though it was caught, so the status would be -2, not
        # 130, depending on when Ctrl-C came.
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(EXIT_INTERRUPTED)
    return EXIT_INTERRUPTED


def _run(raw: list[str]) -> int:
    head, tail = _split_global(raw)
    passthrough = tail[:1] in (["report"], ["emulate-bus"]) and not {
        "-h",
        "--help",
        "--version",
    } & set(head)
    if passthrough:
        # Their options are their own; hand them over untouched.
        args = _global_parser().parse_args(head)
        args.command = tail[0]
    else:
        args = _parser().parse_args(raw)
    if args.log_level not in LOG_LEVELS:  # argparse does not check a default
        print(
            f"roboship: ROBOSHIP_LOG_LEVEL={os.environ.get('ROBOSHIP_LOG_LEVEL')!r}: must be "
            f"one of {', '.join(LOG_LEVELS)}",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    configure_logging(args.log_level)
    log.debug(
        "roboship %s %s (pid %d, version %s)", args.command, tail[1:], os.getpid(), _version()
    )
    if args.command in _PLANNING_COMMANDS:
        _import_native_extensions()
    try:
        if args.command == "report":
            from server import report

            return int(report.main(tail[1:]))
        if args.command == "emulate-bus":
            from hardware.dynamixel import emulator

            return int(emulator.main(tail[1:]))
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "plan":
            return _plan(args)
        if args.command == "campaign":
            return _campaign(args)
        if args.command == "serve":
            return _serve(args)
        if args.command == "calibrate":
            return _calibrate(args)
        if args.command == "recording":
            return _recording(args)
    except RoboshipError as exc:
        # Raised on purpose, with a message naming the field (a bad setting, model
        # file or setpoint, a bus that does not answer).
        verdict = "refused: " if args.command == "plan" else ""
        print(f"roboship {args.command}: {verdict}{exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    raise AssertionError(f"unhandled command {args.command}")


if __name__ == "__main__":
    sys.exit(main())
