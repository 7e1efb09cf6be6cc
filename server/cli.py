"""``roboship``: the command line of the console.

Subcommands:
    serve        the console: control loop, REST/WebSocket API, operator page
    simulate     one wall setpoint, headless, with a summary (simulator or Dynamixel bus)
    campaign     many reachable wall setpoints, aggregate figures
    emulate-bus  a virtual Dynamixel Protocol 1.0 bus on a pty, backed by the simulator
    calibrate    actuator offsets from a motion-capture log (appendix B)
    report       PNG figures (the report's kinds) from an MCAP recording
    recording    ``recording repair FILE``: a recording left unfinished (kill -9, power
                 cut) rewritten with its summary and index
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from controller.errors import InvalidTargetError, ModelFileError, UnreachableTargetError
from hardware.errors import BackendError

EXIT_BAD_INPUT = 2
#: ``simulate``: the loop gave up on the setpoint (a stall verdict, with its cause).
EXIT_STALLED = 3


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


def _option_kwargs(args: argparse.Namespace) -> dict[str, bool | None]:
    return {
        "avoidance": args.avoidance,
        "redundancy": args.redundancy,
        "load_sharing": args.load_sharing,
    }


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="roboship", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser(
        "simulate",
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
    sim.add_argument("--carriage", type=float, default=None, help="carriage position [m]")
    sim.add_argument("--trace", default=None, help="write a per-tick CSV trace here")
    sim.add_argument("--settle", type=float, default=3.0, help="run on after latching [s]")
    sim.add_argument(
        "--backend",
        choices=("sim", "dynamixel"),
        default="sim",
        help="in-process simulator (lock-step) or the Dynamixel driver (real time)",
    )
    sim.add_argument("--port", default=None, help="serial device for --backend dynamixel")
    sim.add_argument("--baud", type=int, default=None, help="baud rate for --backend dynamixel")
    sim.add_argument("--hardware", default=None, help="hardware file (IDs, offsets)")
    _add_controller_options(sim)

    serve = sub.add_parser("serve", help="the console: control loop, REST/WebSocket API, page")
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
        "--data-dir", default=None, help="missions database and recordings (roboship-data)"
    )
    serve.add_argument("--mode", choices=("seed", "improved"), default=None)
    _add_option_flags(serve)

    emu = sub.add_parser(
        "emulate-bus",
        help="a virtual Protocol 1.0 bus on a pty, backed by the simulator",
        add_help=False,
    )
    emu.add_argument("args", nargs=argparse.REMAINDER)

    sub.add_parser("report", help="PNG figures from an MCAP recording", add_help=False)
    rec = sub.add_parser("recording", help="recordings: repair one left unfinished by a crash")
    rec_sub = rec.add_subparsers(dest="recording_command", required=True)
    repair = rec_sub.add_parser(
        "repair",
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
    cal = sub.add_parser("calibrate", help="actuator offsets from a motion-capture log (app. B)")
    cal.add_argument("log", help="CSV: t_s, j1_counts..j6_counts, pivot_x_m..pivot_z_m[, m1..m4]")
    cal.add_argument(
        "--pivot",
        type=_xyz,
        required=True,
        help="pivot (tracked marker) in joint 6's frame, X,Y,Z [m]",
    )
    cal.add_argument("--estimate-pivot", action="store_true", help="also fit the pivot")
    cal.add_argument("--estimate-base", action="store_true", help="also fit the base pose")
    cal.add_argument("--hardware", default=None, help="hardware file (default: packaged)")
    cal.add_argument("--write", action="store_true", help="write the offsets into it")
    cal.add_argument("--force", action="store_true", help="write even if not identifiable")
    cal.add_argument("--json", action="store_true", help="print one JSON object")

    camp = sub.add_parser("campaign", help="many reachable wall setpoints, aggregate figures")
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
    camp.add_argument("--ambient", type=float, default=None, help="tank air temperature [°C]")
    camp.add_argument(
        "--initial-temperature", type=float, default=None, help="servo temperature at start [°C]"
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


def _simulate(args: argparse.Namespace) -> int:
    from server.simulate import Scenario, run_scenario

    if args.wall is not None and args.at is None:
        print("roboship simulate: --wall needs --at U,V", file=sys.stderr)
        return EXIT_BAD_INPUT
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
        seed=args.seed,
        carriage_m=args.carriage,
        tank_path=args.tank,
        avoidance=args.avoidance,
        redundancy=args.redundancy,
        load_sharing=args.load_sharing,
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


def _campaign(args: argparse.Namespace) -> int:
    from server.simulate import compare_options, run_campaign

    if args.n < 1:
        print("roboship campaign: --n must be at least 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.dwell is not None and not (math.isfinite(args.dwell) and args.dwell >= 0.0):
        print("roboship campaign: --dwell must be a time >= 0 s", file=sys.stderr)
        return EXIT_BAD_INPUT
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
    }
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
        avoidance=args.avoidance,
        redundancy=args.redundancy,
        load_sharing=args.load_sharing,
    )
    if args.json:
        print(json.dumps(result))
    elif args.mission:
        _print_comparison({"n": args.n, "seed": args.seed, "options": {"mission": result}})
    else:
        print(
            f"{result['n']} setpoints, mode {result['mode']}: reached "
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

    config_path = args.hardware or DEFAULT_HARDWARE_PATH
    config = load_hardware_config(config_path)
    log = load_mocap_log(args.log)
    result = calibrate(
        log,
        config,
        ArmModel.load(),
        pivot_in_j6_m=args.pivot,
        estimate_pivot=args.estimate_pivot,
        estimate_base=args.estimate_base,
    )
    area = marker_area_check(log) if log.p_markers_base_m is not None else None
    if args.json:
        print(json.dumps(result_to_dict(result), allow_nan=False))
    else:
        print(format_report(result, area))
    if args.write:
        try:
            write_offsets(result, config, config_path, force=args.force)
        except ValueError as exc:
            print(f"roboship calibrate: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        print(f"offsets written to {config_path}", file=sys.stderr)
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
            "data_dir": args.data_dir,
            **_option_kwargs(args),
        }.items()
        if v is not None
    }
    settings = Settings.load(args.config, **overrides)
    if settings.backend == "dynamixel" and not settings.port:
        from hardware.config import load_hardware_config

        if not load_hardware_config(settings.hardware_file).bus.port:
            print(
                "roboship serve: --backend dynamixel needs --port DEVICE (or bus.port in the "
                "hardware file); it never falls back to the simulator",
                file=sys.stderr,
            )
            return EXIT_BAD_INPUT
    # Hand the GIL over every 0.5 ms instead of 5 ms: the control-loop thread waits
    # less behind the web server's and the recorder's Python work.
    sys.setswitchinterval(0.0005)
    host = settings.host
    url = f"http://{'localhost' if host in ('127.0.0.1', '0.0.0.0') else host}:{settings.http_port}"
    print(f"RoboShip console on the {settings.backend}: open {url}/#token={settings.token}")
    print(f"  API docs {url}/docs ; commands need 'Authorization: Bearer {settings.token}'")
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
    with sock:
        config = uvicorn.Config(
            create_app(settings),
            host=host,
            port=settings.http_port,
            log_level="warning",
            ws_max_size=65536,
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


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``roboship`` console script."""
    raw = list(sys.argv[1:] if argv is None else argv)
    if raw[:1] == ["report"]:
        from server import report

        return int(report.main(raw[1:]))
    if raw[:1] == ["emulate-bus"]:
        # Its options are the emulator's own; hand them over untouched.
        from hardware.dynamixel import emulator

        return int(emulator.main(raw[1:]))
    args = _parser().parse_args(raw)
    try:
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "campaign":
            return _campaign(args)
        if args.command == "serve":
            return _serve(args)
        if args.command == "calibrate":
            return _calibrate(args)
        if args.command == "recording":
            return _recording(args)
    except (InvalidTargetError, UnreachableTargetError, ModelFileError, BackendError) as exc:
        print(f"roboship {args.command}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    raise AssertionError(f"unhandled command {args.command}")


if __name__ == "__main__":
    sys.exit(main())
