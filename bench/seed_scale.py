"""The sweep that chose the seed mode's gain scale: Tables 1 and 2 times a factor, PD
against PID, at the report's 16 Hz and the console's 100 Hz. Prints JSON.

One ``roboship campaign --sweep`` call (the population of
``tests/server/test_findings_population.py``: ``--n 4 --seed 2021 --arms 5``, 40 s for
every run, the seed mode without the planner, as the report ran it):

    roboship campaign --mode seed --no-planner --n 4 --seed 2021 --arms 5 --duration 40 \\
        --sweep rate_hz=16,100 --sweep scale=5,10,20,40 \\
        --sweep integral_enabled=false,true --json

``scale`` multiplies the springs and the integral gains by the factor and the damping
by a tenth of it (20 → springs and integral × 20, damping × 2): two factors tied by a
fixed ratio, a one-parameter family. The rows say, per rate and factor, how often the PD
stops outside the 2 cm margin and how often the PID gets in, in the same 40 s: the
report's finding (a) holds where the first is high and the second near 1. The factor
is a fit to that finding, not a quantity the report gives.

    .venv/bin/python bench/seed_scale.py [--scales 5,10,20,40] [--rates 16,100]
        [--n 4 --seed 2021 --arms 5 --duration 40] [--jobs N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from typing import Any


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scales", default="5,10,20,40")
    parser.add_argument("--rates", default="16,100")
    parser.add_argument("--n", type=int, default=4)
    parser.add_argument("--seed", type=int, default=2021)
    parser.add_argument("--arms", type=int, default=5)
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--jobs", type=int, default=None)
    args = parser.parse_args()
    command = [
        *(sys.executable, "-m", "server.cli", "campaign"),
        *("--mode", "seed", "--no-planner", "--no-progress", "--json"),
        *("--n", str(args.n), "--seed", str(args.seed), "--arms", str(args.arms)),
        *("--duration", str(args.duration)),
        *("--sweep", f"rate_hz={args.rates}", "--sweep", f"scale={args.scales}"),
        *("--sweep", "integral_enabled=false,true"),
        *(() if args.jobs is None else ("--jobs", str(args.jobs))),
    ]
    t0 = time.perf_counter()
    out = subprocess.run(command, capture_output=True, text=True, check=True)
    wall_s = time.perf_counter() - t0
    sweep = json.loads(out.stdout)
    by: dict[tuple[float, float], dict[bool, dict[str, Any]]] = {}
    for combo in sweep["combinations"]:
        v = combo["values"]
        by.setdefault((v["rate_hz"], v["scale"]), {})[v["integral_enabled"]] = combo
    rows = []
    for (rate, scale), pair in sorted(by.items()):
        pd, pid = pair[False], pair[True]
        rows.append(
            {
                "rate_hz": rate,
                "scale": scale,
                "pd_stops_outside_fraction": round(1.0 - pd["reached_fraction"], 3),
                "pd_stalled": pd["stalled"],
                "pid_reached_fraction": pid["reached_fraction"],
                "pid_median_time_to_margin_s": pid["median_time_to_margin_s"],
                "pid_worst_time_to_margin_s": pid["worst_time_to_margin_s"],
                "pid_latched_fraction": pid["latched_fraction"],
                "overloads": pd["runs_with_overload"] + pid["runs_with_overload"],
                "collisions": pd["runs_with_collision"] + pid["runs_with_collision"],
                "runs": pd["runs_total"] + pid["runs_total"],
            }
        )
    print(
        json.dumps(
            {
                "command": " ".join(command[2:]),
                "population": {"n": args.n, "seed": args.seed, "arms": args.arms},
                "rows": rows,
                "wall_s": round(wall_s, 1),
                "machine": {
                    "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                    "platform": platform.platform(),
                },
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
