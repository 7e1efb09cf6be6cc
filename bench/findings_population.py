"""The report's findings (a)-(d) over the population of :mod:`server.findings` (4 reachable
points of seed 2021 on 5 simulated arms, 40 s each, each mode at its own rate: seed
16 Hz, improved 100 Hz), the figures ``tests/server/test_findings_population.py``
asserts thresholds on. Prints JSON.

    .venv/bin/python bench/findings_population.py [--jobs 2] [--rate HZ]

``--rate HZ``: every configuration at that rate instead (what the rate alone changes).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

from server.findings import figures, run_population


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--rate", type=float, default=None)
    args = parser.parse_args()
    t0 = time.perf_counter()
    runs = run_population(jobs=args.jobs, rate_hz=args.rate)
    out = {
        **figures(runs),
        "wall_s": round(time.perf_counter() - t0, 1),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
