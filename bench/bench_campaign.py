"""Benchmark: one campaign of 16 runs, serial (``--jobs 1``), on a 2-process pool
(``--jobs 2``) and on a 2-worker Dask ``LocalCluster``, in one run. Prints JSON.

The 16 runs: 8 reachable points of ``--seed`` on 2 simulated arms each (``campaign --n 8
--arms 2``), improved mode with the planner, 30 s at most to the latch and 3 s after it.
Wall time includes the pool's start (:func:`server.campaign.pool_start_method` says how
its workers start); the cluster's start (its workers up and warmed by
:func:`server.campaign.warm_worker`, as the pool's parent is before it forks) is
reported separately; every process is warm before anything is timed. ``*_cpus_obtained``: the
CPU time the runs took (measured in the process that ran each) over the wall time, i.e.
how many cores the campaign actually got: on a shared machine the other load takes the
rest. The results of the three are compared (the measured times excepted).

Each round also runs the pool with the tasks queued in their given order
(``jobs_2_given_order``, ``imap`` as before :class:`server.campaign.LongestFirst`): what
the longest-first dispatch buys, in the same round.

The machine's own ceiling, in the same round: two busy cores of this VM do not do two
cores' worth of work (shared cache, the hypervisor), so the same runs take more CPU on
the pool than serially. ``cpu_inflation_2`` is that ratio (CPU of the pooled runs over
the serial runs') and ``speedup_bound_2`` = 2 / it, what a perfectly packed pool could
reach in that round; ``pool_over_bound`` is the campaign's speedup over it: what the
campaign's own overheads (pool start, the tail of unequal runs, pickling) leave.

Then the reachable draw of the issue's example (``campaign --n 30 --seed 8675``: IK on
the candidates until 30 are reachable, the slow part of that campaign's start), in this
process and on a 2-process pool (:func:`server.campaign.draw_points`), the points
compared.

    .venv/bin/python bench/bench_campaign.py [--points 8 --arms 2 --seed 1 --repeat 3]
        [--draw-n 30 --draw-seed 8675]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from typing import Any

from server.campaign import (
    Task,
    _pool,
    draw_points,
    pool_start_method,
    run_tasks,
    usable_cpus,
    warm_worker,
)
from server.simulate import draw_campaign_points


def _timeless(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _timeless(v) for k, v in value.items() if "plan_time" not in k and k != "timing"}
    if isinstance(value, list):
        return [_timeless(v) for v in value]
    return value


def _tasks_cpu_s(results: list[dict[str, Any]]) -> float:
    """The CPU time the runs took, measured in the process that ran each."""
    return sum(r["timing"]["cpu_s"] for r in results)


def _spread(values: list[float]) -> dict[str, float]:
    return {
        "min": round(min(values), 2),
        "median": round(statistics.median(values), 2),
        "max": round(max(values), 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=8)
    parser.add_argument("--arms", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=3, help="rounds of serial and pooled")
    parser.add_argument("--draw-n", type=int, default=30)
    parser.add_argument("--draw-seed", type=int, default=8675)
    args = parser.parse_args()
    drawn = draw_campaign_points(args.points, args.seed)
    tasks = [
        Task(seed=args.seed, arm_seed=arm, wall=w, u_m=u, v_m=v)
        for w, u, v in drawn
        for arm in range(args.arms)
    ]
    out: dict[str, Any] = {
        "runs": len(tasks),
        "points": args.points,
        "arms": args.arms,
        "seed": args.seed,
        "cpus_usable": usable_cpus(),
        "load_avg_1min_at_start": round(os.getloadavg()[0], 2),
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }
    # What a campaign loads once per process (the CLI's parent before it forks its pool,
    # a cluster's workers before their first task), here too: no round's serial run
    # pays it and the pooled ones do not.
    warm_worker()
    results = {}
    rounds = []
    for _ in range(args.repeat):
        row: dict[str, Any] = {"load_avg_1min": round(os.getloadavg()[0], 2)}
        for name, jobs in (("jobs_1", 1), ("jobs_2_given_order", 2), ("jobs_2", 2)):
            row["start_method"] = pool_start_method()
            t0 = time.perf_counter()
            if name == "jobs_2_given_order":  # the tasks queued in their order (imap)
                by_index = dict(_pool(list(enumerate(tasks)), jobs))
                results[name] = [by_index[i] for i in range(len(tasks))]
            else:
                results[name] = run_tasks(tasks, jobs=jobs, progress=False)
            wall_s = time.perf_counter() - t0
            row[f"{name}_wall_s"] = round(wall_s, 2)
            row[f"{name}_cpus_obtained"] = round(_tasks_cpu_s(results[name]) / wall_s, 2)
        row["speedup_jobs_2"] = round(row["jobs_1_wall_s"] / row["jobs_2_wall_s"], 2)
        row["speedup_jobs_2_given_order"] = round(
            row["jobs_1_wall_s"] / row["jobs_2_given_order_wall_s"], 2
        )
        inflation = _tasks_cpu_s(results["jobs_2"]) / _tasks_cpu_s(results["jobs_1"])
        row["cpu_inflation_2"] = round(inflation, 3)
        row["speedup_bound_2"] = round(2.0 / inflation, 2)
        row["pool_over_bound"] = round(row["speedup_jobs_2"] * inflation / 2.0, 2)
        rounds.append(row)
    out["rounds"] = rounds
    for key in (
        "speedup_jobs_2",
        "speedup_jobs_2_given_order",
        "speedup_bound_2",
        "pool_over_bound",
    ):
        out[key] = _spread([r[key] for r in rounds])
    # The cluster is compared with the last round's pool.
    out["jobs_1_wall_s"] = rounds[-1]["jobs_1_wall_s"]
    out["jobs_2_wall_s"] = rounds[-1]["jobs_2_wall_s"]
    out["jobs_2_given_order_wall_s"] = rounds[-1]["jobs_2_given_order_wall_s"]
    out["draw_start_method"] = pool_start_method()
    draws = {}
    for name, jobs in (("draw_jobs_1", 1), ("draw_jobs_2", 2)):
        t0 = time.perf_counter()
        draws[name] = draw_points(args.draw_n, args.draw_seed, jobs=jobs)
        out[f"{name}_wall_s"] = round(time.perf_counter() - t0, 2)
    out["speedup_draw_2"] = round(out["draw_jobs_1_wall_s"] / out["draw_jobs_2_wall_s"], 2)
    out["identical_draw"] = draws["draw_jobs_1"] == draws["draw_jobs_2"]
    from distributed import LocalCluster

    t0 = time.perf_counter()
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        from distributed import Client

        with Client(cluster.scheduler_address, set_as_default=False) as client:
            client.run(warm_worker)  # part of the start, as a forked pool's warm parent
        started = time.perf_counter()
        results["cluster_2"] = run_tasks(tasks, scheduler=cluster.scheduler_address, progress=False)
        done = time.perf_counter()
    out["cluster_2_start_s"] = round(started - t0, 2)
    out["cluster_2_wall_s"] = round(done - started, 2)
    out["cluster_2_wall_with_start_s"] = round(done - t0, 2)
    for name, r in results.items():
        cpu = _tasks_cpu_s(r)
        wall = out[f"{name}_wall_s"]
        out[f"{name}_tasks_cpu_s"] = round(cpu, 2)
        # CPUs' worth the runs got on average (2 = both cores all the time): below the
        # worker count, the machine's other load took the rest.
        out[f"{name}_cpus_obtained"] = round(cpu / wall, 2)
        out[f"{name}_processes"] = len({x["timing"]["pid"] for x in r})
    serial = out["jobs_1_wall_s"]
    out["speedup_cluster_2"] = round(serial / out["cluster_2_wall_s"], 2)
    out["cluster_vs_pool"] = round(out["cluster_2_wall_s"] / out["jobs_2_wall_s"], 3)
    reference = _timeless(results["jobs_1"])
    out["identical_results"] = {k: _timeless(v) == reference for k, v in results.items()}
    out["statuses"] = sorted({r["status"] for r in results["jobs_1"]})
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
