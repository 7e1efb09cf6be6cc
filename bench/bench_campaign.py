"""Benchmark: one campaign of 16 runs, serial (``--jobs 1``), on a 2-process pool
(``--jobs 2``) and on a 2-worker Dask ``LocalCluster``, in one run. Prints JSON.

The 16 runs: 8 reachable points of ``--seed`` on 2 simulated arms each (``campaign --n 8
--arms 2``), improved mode with the planner, 30 s at most to the latch and 3 s after it.
Wall time includes the pool's start (:func:`server.campaign.pool_start_method` says how
its workers start). The cluster (:func:`server.campaign.local_cluster`, with the
campaign's quiet worker settings) lives in a child process, so that this one stays
single-threaded and its pool forks; it is started once (its workers up and warmed by
:func:`server.campaign.warm_worker`, as the pool's parent is before it forks), that
start reported separately, and each round times it beside the pool
(``cluster_vs_pool``, its spread over the rounds); every process is warm before anything
is timed. ``*_cpus_obtained``: the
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
import subprocess
import sys
import time
from typing import Any

from server.campaign import (
    Task,
    _pool,
    draw_points,
    local_cluster,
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
    parser.add_argument("--cluster-child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    drawn = draw_campaign_points(args.points, args.seed)
    tasks = [
        Task(seed=args.seed, arm_seed=arm, wall=w, u_m=u, v_m=v)
        for w, u, v in drawn
        for arm in range(args.arms)
    ]
    if args.cluster_child:
        cluster_child(tasks)
        return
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
    # The cluster lives in a child process (its LocalCluster's threads there, not here:
    # this process must stay single-threaded for its pool to fork), started once and
    # timed apart; each round then times it beside the pool.
    child = subprocess.Popen(
        [sys.executable, __file__, "--cluster-child", *sys.argv[1:]],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdin is not None and child.stdout is not None
    out["cluster_2_start_s"] = json.loads(child.stdout.readline())["start_s"]
    results = {}
    rounds = []
    try:
        for _ in range(args.repeat):
            row: dict[str, Any] = {"load_avg_1min": round(os.getloadavg()[0], 2)}
            row["start_method"] = pool_start_method()
            for name, jobs in (
                ("jobs_1", 1),
                ("jobs_2_given_order", 2),
                ("jobs_2", 2),
                ("cluster_2", 2),
            ):
                t0 = time.perf_counter()
                if name == "jobs_2_given_order":  # the tasks queued in their order (imap)
                    by_index = dict(_pool(list(enumerate(tasks)), jobs))
                    results[name] = [by_index[i] for i in range(len(tasks))]
                elif name != "cluster_2":
                    results[name] = run_tasks(tasks, jobs=jobs, progress=False)
                wall_s = time.perf_counter() - t0
                if name == "cluster_2":
                    child.stdin.write("run\n")
                    child.stdin.flush()
                    reply = json.loads(child.stdout.readline())
                    results[name], wall_s = reply["results"], reply["wall_s"]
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
            row["cluster_cpu_inflation_2"] = round(
                _tasks_cpu_s(results["cluster_2"]) / _tasks_cpu_s(results["jobs_1"]), 3
            )
            row["cluster_vs_pool"] = round(row["cluster_2_wall_s"] / row["jobs_2_wall_s"], 3)
            rounds.append(row)
    finally:
        child.stdin.close()
        child.wait(60)
    out["rounds"] = rounds
    for key in (
        "speedup_jobs_2",
        "speedup_jobs_2_given_order",
        "speedup_bound_2",
        "pool_over_bound",
        "cluster_vs_pool",
    ):
        out[key] = _spread([r[key] for r in rounds])
    # The totals below are the last round's.
    for name in ("jobs_1", "jobs_2", "jobs_2_given_order", "cluster_2"):
        out[f"{name}_wall_s"] = rounds[-1][f"{name}_wall_s"]
    out["draw_start_method"] = pool_start_method()
    draws = {}
    for name, jobs in (("draw_jobs_1", 1), ("draw_jobs_2", 2)):
        t0 = time.perf_counter()
        draws[name] = draw_points(args.draw_n, args.draw_seed, jobs=jobs)
        out[f"{name}_wall_s"] = round(time.perf_counter() - t0, 2)
    out["speedup_draw_2"] = round(out["draw_jobs_1_wall_s"] / out["draw_jobs_2_wall_s"], 2)
    out["identical_draw"] = draws["draw_jobs_1"] == draws["draw_jobs_2"]
    for name, r in results.items():
        cpu = _tasks_cpu_s(r)
        wall = out[f"{name}_wall_s"]
        out[f"{name}_tasks_cpu_s"] = round(cpu, 2)
        # CPUs' worth the runs got on average (2 = both cores all the time): below the
        # worker count, the machine's other load took the rest.
        out[f"{name}_cpus_obtained"] = round(cpu / wall, 2)
        out[f"{name}_processes"] = len({x["timing"]["pid"] for x in r})
    out["speedup_cluster_2"] = round(out["jobs_1_wall_s"] / out["cluster_2_wall_s"], 2)
    reference = _timeless(json.loads(json.dumps(results["jobs_1"])))  # as the child's came
    out["identical_results"] = {k: _timeless(v) == reference for k, v in results.items()}
    out["statuses"] = sorted({r["status"] for r in results["jobs_1"]})
    print(json.dumps(out, indent=1))


def cluster_child(tasks: list[Task]) -> None:
    """The cluster's side: start a 2-worker LocalCluster (warmed), say how long that took,
    then run the tasks on it at each ``run`` line of stdin, replying one JSON line."""
    t0 = time.perf_counter()
    with local_cluster(2) as cluster:
        from distributed import Client

        with Client(cluster.scheduler_address, set_as_default=False) as client:
            client.run(warm_worker)
        print(json.dumps({"start_s": round(time.perf_counter() - t0, 2)}), flush=True)
        for _ in sys.stdin:
            t0 = time.perf_counter()
            results = run_tasks(tasks, scheduler=cluster.scheduler_address, progress=False)
            wall_s = time.perf_counter() - t0
            print(json.dumps({"wall_s": wall_s, "results": results}), flush=True)


if __name__ == "__main__":
    main()
