"""Campaigns at scale: one run is one task; the campaign is a map over tasks and a
reduce into the summary ``campaign`` has always printed.

A :class:`Task` is every input of one run (mode, options, gains overrides, the arm's
simulator seed, the wall point, the carriage). :func:`run_task` is a pure function of
it: it loads the world, resolves the setpoint and runs it with
:func:`server.simulate.run_scenario`; the result is the same for the same task on any
process or machine (the planner's *wall-clock* planning times excepted, which are
measurements). :func:`execute` wraps it so that a task that raises comes back as a
``failed`` record with its traceback's last line, and the campaign goes on.

:func:`run_tasks` maps the tasks

* in this process (``jobs=1``),
* on a process pool (``jobs=N``; workers forked from this process when it has no other
  thread, else from a forkserver; SIGINT left to the parent),
* or on a Dask distributed cluster (``scheduler=ADDRESS``, ``local`` for a
  :class:`distributed.LocalCluster` of ``jobs`` workers started here),

streams each result as one JSON line to ``out`` as it finishes (``resume``: the tasks
already there, by the hash of their inputs, are not run again) and returns the results
in task order, whatever the order they finished in.

``--sweep KEY=V1,V2`` (:func:`parse_sweep`): keys are the gains' fields as ``PUT
/api/gains`` takes them (``free.k_t_n_m``, ``compliant.damping_nm_s_rad``,
``torque_limit_nm``, ``integral_enabled``, ``mode`` …), plus ``scale`` (the seed mode's
Tables 1–2 factor: springs and integral × scale, damping × scale / 10, as the scale table
of docs/controller.md) and ``rate_hz`` (the control rate).
"""

from __future__ import annotations

import functools
import gc
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import queue
import signal
import threading
import time
import traceback
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from controller.avoidance import Obstacles
from controller.errors import InvalidTargetError, UnreachableTargetError
from controller.impedance import (
    Gains,
    check_rate_hz,
    default_rate_hz,
    gains_for,
    seed_gains,
)
from controller.model import ArmModel
from controller.stand import StandFinder
from controller.tank import Tank, load_tank
from controller.target import Target, wall_target
from hardware.sim import SimConfig
from server.planning import Planner, default_enabled
from server.progress import Progress
from server.simulate import (
    DRAWS,
    OPTION_SETS,
    Scenario,
    _campaign_by_stop,
    _draw,
    _j2_overheated,
    _refusal_kind,
    draw_campaign_points,
    options_of,
    reachable_candidates,
    run_mission,
    run_scenario,
    too_few_reachable,
)

#: Bumped when a task's meaning changes, so that ``--resume`` does not reuse old results
#: (2: a rate left ``None`` is the mode's, 16 Hz in ``seed``; it was 100 Hz).
TASK_VERSION = 2
#: The planner's wall-clock budget in a campaign run [s]: far above what a search takes,
#: so a search ends at its state-check cap (deterministic), never at a deadline that a
#: loaded machine reaches first (the console's 1 s did, at 4 helpers on 2 cores).
CAMPAIGN_PLAN_BUDGET_S = 60.0

_STAGES = ("free", "compliant")
_STAGE_FIELDS = {
    "k_t_n_m": "scalar",
    "k_o_nm_rad": "scalar",
    "damping_nm_s_rad": "vector",
    "integral": "vector",
}
_TOP_FIELDS = {
    "mode": "mode",
    "integral_enabled": "bool",
    "gravity_compensation": "bool",
    "torque_limit_nm": "vector",
}
#: Every ``--sweep`` key, with the kind of value it takes.
SWEEP_KEYS: dict[str, str] = {
    **_TOP_FIELDS,
    **{f"{s}.{f}": kind for s in _STAGES for f, kind in _STAGE_FIELDS.items()},
    "scale": "positive",
    "rate_hz": "rate",
}
_N_JOINTS = 6


class SweepError(ValueError):
    """A ``--sweep`` that cannot be run; the message says what to change."""


@dataclass(frozen=True, kw_only=True)
class Task:
    """Every input of one campaign run (JSON-able; its hash is its key).

    Attributes:
        mode: ``seed`` or ``improved``.
        integral: Integral action on.
        gravity: Gravity compensation on.
        avoidance: Obstacle avoidance (``None``: the mode's default).
        redundancy: Null-space task (``None``: the mode's default).
        load_sharing: Load sharing (``None``: the mode's default).
        planner: Global planning on.
        duration_s: Longest simulated time to the latch [s].
        dwell_s: Time latched (``None``: 3 s of settling) [s].
        rate_hz: Control rate [Hz] (``None``: the mode's,
            :func:`controller.impedance.default_rate_hz`; see :attr:`control_rate_hz`).
        tank_path: Tank file (``None``: the packaged compartment).
        initial_temperature_c: Servo temperature at start [°C] (``None``: the ambient).
        ambient_c: Tank air temperature [°C] (``None``: the simulator's).
        gains: Overrides of the gains, ``(key, value)`` with the keys of ``PUT
            /api/gains`` (``free.k_t_n_m``; a vector as six values).
        scale: The seed mode's table factor (``None``: ``SEED_SCALE``).
        seed: The campaign's seed (the draw of the points, the carriage stop finder).
        arm_seed: The simulated arm's seed (its deviations from the URDF, the planner).
        wall: Wall name.
        u_m: Wall coordinate [m].
        v_m: Wall coordinate [m].
        carriage: Carriage position [m], ``None`` (the tank's) or ``auto``.
    """

    mode: str = "improved"
    integral: bool = True
    gravity: bool = True
    avoidance: bool | None = None
    redundancy: bool | None = None
    load_sharing: bool | None = None
    planner: bool = True
    duration_s: float = 30.0
    dwell_s: float | None = None
    rate_hz: float | None = None
    tank_path: str | None = None
    initial_temperature_c: float | None = None
    ambient_c: float | None = None
    gains: tuple[tuple[str, Any], ...] = ()
    scale: float | None = None
    seed: int = 0
    arm_seed: int = 0
    wall: str = ""
    u_m: float = math.nan
    v_m: float = math.nan
    carriage: float | str | None = None

    @property
    def control_rate_hz(self) -> float:
        """The rate the run controls at [Hz]: ``rate_hz``, or the mode's."""
        return default_rate_hz(self.mode) if self.rate_hz is None else self.rate_hz

    def inputs(self) -> dict[str, Any]:
        """The task as JSON (what its key hashes)."""
        out = asdict(self)
        out["gains"] = [[k, list(v) if isinstance(v, tuple) else v] for k, v in self.gains]
        return out

    def key(self) -> str:
        """The hash of the task's inputs (``--resume`` skips the keys in ``--out``)."""
        text = json.dumps(
            {"version": TASK_VERSION, **self.inputs()}, sort_keys=True, allow_nan=True
        )
        return hashlib.sha256(text.encode()).hexdigest()[:32]


# -- gains ------------------------------------------------------------------------------


def task_gains(task: Task) -> Gains:
    """The gains of ``task``: the mode's (``scale``: the seed tables scaled), then the
    overrides, validated as ``PUT /api/gains`` validates its body."""
    if task.scale is not None:
        if task.mode != "seed":
            raise SweepError(
                "scale multiplies the seed mode's Tables 1-2: use it with --mode seed "
                "(or --sweep mode=seed)"
            )
        s = float(task.scale)
        base = seed_gains(
            integral=task.integral,
            gravity=task.gravity,
            scale={"spring": s, "integral": s, "damping": s / 10.0},
            avoidance=bool(task.avoidance),
            redundancy=bool(task.redundancy),
            load_sharing=bool(task.load_sharing),
        )
    else:
        base = gains_for(
            task.mode,
            integral=task.integral,
            gravity=task.gravity,
            avoidance=task.avoidance,
            redundancy=task.redundancy,
            load_sharing=task.load_sharing,
        )
    if not task.gains:
        return base
    from pydantic import ValidationError

    from server.gains_body import gains_from_model, gains_model
    from server.schemas import GainsModel

    body = gains_model(base).model_dump()
    for key, value in task.gains:
        where = body
        *parents, name = key.split(".")
        for part in parents:
            where = where[part]
        where[name] = list(value) if isinstance(value, tuple) else value
    try:
        model = GainsModel.model_validate(body)
    except ValidationError as exc:
        errors = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        values = ", ".join(f"{k}={_format_value(v)}" for k, v in task.gains)
        raise SweepError(
            f"gains {values} refused as PUT /api/gains refuses them: {errors}"
        ) from None
    return gains_from_model(base, model)


# -- one run ----------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _world(tank_path: str | None, carriage_m: float | None) -> tuple[Tank, ArmModel, Obstacles]:
    """The tank, the arm mounted at ``carriage_m`` and the obstacles, loaded once per
    process (read-only for a run: the serial campaign always shared them)."""
    tank = load_tank(tank_path)
    arm = ArmModel.load(T_world_base=tank.T_world_base(carriage_m))
    return tank, arm, Obstacles.from_tank(tank, carriage_m)


def _target(task: Task) -> tuple[Tank, ArmModel, Target, float | None]:
    """The setpoint of ``task`` (raises the typed refusals) and the arm it runs on."""
    fixed_m = None if task.carriage is None or task.carriage == "auto" else float(task.carriage)
    tank, arm, obstacles = _world(task.tank_path, fixed_m)
    if task.carriage == "auto":
        # A finder of its own: nothing it caches is shared with another task.
        finder = StandFinder(arm, tank, seed=task.seed, time_budget_s=CAMPAIGN_PLAN_BUDGET_S)
        stand = finder.find(task.wall, task.u_m, task.v_m)
        if stand.carriage_m is None:
            raise UnreachableTargetError(
                f"{task.wall} at u={task.u_m:.3f} m, v={task.v_m:.3f} m: no carriage stop "
                f"along the rail reaches it ({stand.reason})",
                residual_m=math.nan,
                residual_rad=math.nan,
            )
        assert stand.target is not None
        return (
            tank,
            finder.stop(stand.carriage_m).arm,
            replace(stand.target, plan=None),
            (stand.carriage_m),
        )
    gains = task_gains(task)
    # Without the planner the avoiding console refuses setpoints reachable only through
    # a collision in the poses it tries; with it, the goal branches and the path decide.
    avoid = obstacles if gains.avoidance_enabled and not task.planner else None
    target = wall_target(
        tank, arm, arm.create_data(), task.wall, task.u_m, task.v_m, obstacles=avoid
    )
    return tank, arm, target, fixed_m


def run_task(task: Task) -> dict[str, Any]:
    """Run one task: ``{"status": "ok", "run": <the run's record>}`` or ``{"status":
    "refused", "reason": ...}`` (the console would not take the setpoint). Raises what
    the run raises."""
    gains = task_gains(task)
    try:
        tank, arm, target, carriage_m = _target(task)
    except (InvalidTargetError, UnreachableTargetError) as exc:
        return {"status": "refused", "reason": str(exc)}
    sim = SimConfig(initial_temperature_c=task.initial_temperature_c)
    if task.ambient_c is not None:
        sim = replace(sim, ambient_c=task.ambient_c)
    scenario = Scenario(
        wall=target.wall,
        u_m=target.u_m,
        v_m=target.v_m,
        mode=task.mode,
        duration_s=task.duration_s + (task.dwell_s or 0.0),
        settle_s=3.0 if task.dwell_s is None else task.dwell_s,
        period_s=1.0 / task.control_rate_hz,
        seed=task.arm_seed,
        sim=sim,
        planner=task.planner,
        carriage_m=carriage_m,
        plan_budget_s=CAMPAIGN_PLAN_BUDGET_S,
    )
    try:
        run = run_scenario(scenario, gains=gains, prepared=(tank, arm, target))
    except UnreachableTargetError as exc:  # no collision-free plan: refused
        return {"status": "refused", "reason": str(exc)}
    run["carriage_m"] = tank.carriage.position_m if carriage_m is None else carriage_m
    return {"status": "ok", "run": run}


def execute(task: Task) -> dict[str, Any]:
    """:func:`run_task`, with an exception recorded as a ``failed`` result (the last
    line of its traceback, and where it was raised) instead of raised; ``timing``: this
    execution's wall and CPU time [s] and process (measurements, not results)."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
        result = run_task(task)
    except Exception as exc:
        frames = traceback.extract_tb(exc.__traceback__)
        where = f"{frames[-1].filename}:{frames[-1].lineno} in {frames[-1].name}" if frames else ""
        last = traceback.format_exception_only(type(exc), exc)[-1].strip()
        result = {"status": "failed", "error": last, "where": where}
    # Measurements of this execution (not inputs' consequences: they differ run to run).
    result["timing"] = {
        "wall_s": round(time.perf_counter() - wall0, 3),
        "cpu_s": round(time.process_time() - cpu0, 3),
        "pid": os.getpid(),
    }
    return result


def warm_worker() -> None:
    """Load once in a process what every task uses: the planner's native modules (OMPL,
    coal), the packaged world and the simulator's compiled kernels (``warm_up``: 0.3 s
    of CPU). A pool's workers are forked from a parent that did this; a cluster's are
    told to before the first task, so no task's time includes it."""
    from controller.planner import PlannerLimits  # noqa: F401  (OMPL: loaded here)
    from hardware.sim import warm_up

    _world(None, None)
    warm_up()


def _execute_indexed(item: tuple[int, Task]) -> tuple[int, dict[str, Any]]:
    return item[0], execute(item[1])


def _worker_init(ready: Any) -> None:
    # Ctrl-C goes to the whole foreground group: the parent decides (it stops the pool);
    # a worker must not print a KeyboardInterrupt traceback of its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # A forked worker inherits the mask the pool was started under (SIGINT blocked).
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    ready.release()


# -- the map ----------------------------------------------------------------------------


def usable_cpus() -> int:
    """The CPUs this process may run on (``campaign --jobs``' default)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def pool_start_method() -> str:
    """How :func:`run_tasks` starts its workers: ``fork`` while this process has no other
    thread, else ``forkserver``.

    A forked worker starts in milliseconds with this process's imports and caches (the
    world of :func:`_world`, the simulator's compiled kernels) already warm, where a
    forkserver's first pool pays ≈ 1.3 s to import the simulator and every worker its
    own warm-up in its first task (measured: the first result of 16 runs on 2 workers
    came 1.7 s after the pool was asked for). A fork copies only the calling thread, and
    a lock another thread held at that instant stays held in the child for ever; so a
    process with other threads (a console's loop, a planner's executor) gets the
    forkserver, whose workers come from a clean single-threaded server.
    """
    if threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods():
        return "fork"
    return "forkserver"


def _serial(items: Sequence[tuple[int, Task]]) -> Iterator[tuple[int, dict[str, Any]]]:
    for item in items:
        yield _execute_indexed(item)


def _pool(
    items: Sequence[Any],
    jobs: int,
    fn: Callable[[Any], tuple[int, Any]] | None = None,
    *,
    ordered: bool = False,
    longest_first: bool = False,
) -> Generator[tuple[int, Any], None, None]:
    """``fn`` (default: a task's execution) over ``items`` on ``jobs`` worker processes:
    as they finish, or in the order of ``items`` (``ordered``), or, for ``(index, task)``
    items, dispatched one by one by :class:`LongestFirst`. Closing the iterator early
    stops the workers (the draw stops once it has its points)."""
    fn = _execute_indexed if fn is None else fn
    context = multiprocessing.get_context(pool_start_method())
    if context.get_start_method() == "forkserver":
        context.set_forkserver_preload(["server.campaign", "server.simulate"])
    n = min(jobs, len(items))
    ready = context.Semaphore(0)
    # Ctrl-C held back until every worker is up: a pool terminated while a worker is
    # still being forked leaves that worker a traceback to print (a semaphore gone).
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    pool = None
    try:
        try:
            pool = context.Pool(n, initializer=_worker_init, initargs=(ready,))
            for _ in range(n):
                ready.acquire(timeout=300.0)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)  # a Ctrl-C held back: here
        if longest_first:
            yield from _dispatch_longest_first(pool, items, n)
        else:
            mapper = pool.imap if ordered else pool.imap_unordered
            yield from mapper(fn, items, chunksize=1)
    except BaseException as exc:
        # The interrupted frames (the pool's iterator among them) hold the pool: free
        # them, or the pool's semaphores outlive a process that leaves with os._exit.
        traceback.clear_frames(exc.__traceback__)
        raise
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
            # A map closed early (the draw, once it has its points) leaves its iterator in
            # the pool's cache, and the iterator holds the pool: drop it, so the pool and
            # its semaphores are freed below (else a Ctrl-C later reports them leaked).
            pool._cache.clear()  # type: ignore[attr-defined]
        # Freed now, not when the traceback of a Ctrl-C is (never, if the process
        # leaves with os._exit): the resource tracker would report leaked semaphores.
        del pool, ready
        gc.collect()


class LongestFirst:
    """The order a pool or a cluster runs a campaign's tasks in, decided as workers free
    up: the longest expected first, so the campaign does not end on one long run while
    the other workers idle (the tail of a map in the given order cost up to 10 % of a
    2-core pool's wall time).

    A run's length is not known before it runs, but its point's is, once one run of it
    finished: runs of one wall point (the arms of ``--arms``, the combinations of a
    sweep) take alike long (a refused point 0.1-0.3 s, a far one 1.5 s, within 0.35 s of
    each other on 16 runs of the bench). So the first run of every point goes first, in
    the given order (each teaches the length of its point's other runs), and then the
    rest by the longest mean wall time measured for their point. The order changes only
    when results arrive; the results themselves are those of any order.
    """

    def __init__(self, items: Sequence[tuple[int, Task]]) -> None:
        self._first: list[tuple[int, Task]] = []
        self._rest: list[tuple[int, Task]] = []
        seen: set[tuple[Any, ...]] = set()
        for item in items:
            group = self.group(item[1])
            (self._rest if group in seen else self._first).append(item)
            seen.add(group)
        self._first.reverse()  # popped from the end: in the given order
        self._measured_s: dict[tuple[Any, ...], list[float]] = {}

    @staticmethod
    def group(task: Task) -> tuple[Any, ...]:
        """The runs expected to take alike long: one wall point, one carriage."""
        return (task.wall, task.u_m, task.v_m, task.carriage, task.tank_path)

    def __len__(self) -> int:
        return len(self._first) + len(self._rest)

    def next(self) -> tuple[int, Task]:
        """The item to run next (raises ``IndexError`` when none is left)."""
        if self._first:
            return self._first.pop()
        if not self._rest:
            raise IndexError("every task has been handed out")

        def expected_s(k: int) -> float:
            times = self._measured_s.get(self.group(self._rest[k][1]))
            return math.inf if not times else sum(times) / len(times)

        return self._rest.pop(max(range(len(self._rest)), key=expected_s))

    def finished(self, task: Task, wall_s: float) -> None:
        """A run of ``task`` took ``wall_s``."""
        self._measured_s.setdefault(self.group(task), []).append(wall_s)


def _dispatch_longest_first(
    pool: Any, items: Sequence[tuple[int, Task]], workers: int
) -> Iterator[tuple[int, dict[str, Any]]]:
    """Run ``items`` on ``pool`` at most ``workers`` at a time, the next chosen by
    :class:`LongestFirst` as each finishes (``imap`` would queue them all at once)."""
    order = LongestFirst(items)
    tasks = dict(items)
    done: queue.SimpleQueue[Any] = queue.SimpleQueue()
    in_flight = 0
    while order or in_flight:
        while order and in_flight < workers:
            pool.apply_async(
                _execute_indexed, (order.next(),), callback=done.put, error_callback=done.put
            )
            in_flight += 1
        outcome = done.get()
        in_flight -= 1
        if isinstance(outcome, BaseException):  # the pool's own failure (not a task's)
            raise outcome
        i, result = outcome
        order.finished(tasks[i], result["timing"]["wall_s"])
        yield i, result


def _reachable_indexed(
    item: tuple[int, str | None, float | None, str, float, float],
) -> tuple[int, bool]:
    """Whether candidate ``i`` of the draw is a reachable setpoint (a worker's part of
    :func:`draw_points`)."""
    i, tank_path, carriage_m, wall, u, v = item
    tank, arm, _ = _world(tank_path, carriage_m)
    try:
        wall_target(tank, arm, arm.create_data(), wall, u, v)
    except (InvalidTargetError, UnreachableTargetError):
        return i, False
    return i, True


def draw_points(
    n: int,
    seed: int,
    *,
    draw: str = "reachable",
    tank_path: str | None = None,
    carriage: float | str | None = None,
    jobs: int = 1,
) -> list[tuple[str, float, float]]:
    """The points ``campaign`` draws (:func:`server.simulate.draw_campaign_points`), the
    reachable draw's candidates checked on ``jobs`` processes: the same points, in the
    same order (the first ``n`` reachable candidates), in a fraction of the time (the
    check of a candidate out of reach is the slow part of a campaign's start)."""
    if draw != "reachable" or jobs <= 1:
        return draw_campaign_points(n, seed, draw=draw, tank_path=tank_path, carriage=carriage)
    tank = load_tank(tank_path)
    fixed_m = None if carriage is None or carriage == "auto" else float(carriage)
    candidates = reachable_candidates(seed, tank=tank)
    items = [(i, tank_path, fixed_m, w, u, v) for i, (w, u, v) in enumerate(candidates)]
    found: list[tuple[str, float, float]] = []
    checks = _pool(items, jobs, _reachable_indexed, ordered=True)
    try:
        for i, ok in checks:
            if ok:
                found.append(candidates[i])
                if len(found) == n:
                    return found
    finally:
        # The workers stop (the candidates past the n-th are not needed), and the pool is
        # freed now: its iterator and the pool hold each other, and a pool left to the
        # cyclic collector outlives a Ctrl-C (os._exit), its semaphores reported leaked.
        checks.close()
        del checks
        gc.collect()
    raise too_few_reachable(len(found))


#: Dask settings for the workers of a campaign: their housekeeping is cut down to what
#: runs of a few seconds need. With the defaults an *idle* 2-worker LocalCluster took
#: 15 % of a core (each worker 4.4 %, the process of the scheduler and the nannies
#: 6.1 %; 0.4 % and 1.2 % with these), on the same cores as the runs and, in the
#: workers, taking the GIL from them: the event loop's blocked-loop check every 20 ms,
#: the statistical profiler sampling every thread's stack every 10 ms, the system
#: monitor every 0.5 s, the nanny's memory check every 0.1 s. A worker started by hand
#: takes them as environment variables (:func:`dask_worker_environment`, in the README).
QUIET_WORKER_CONFIG: dict[str, Any] = {
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.worker.profile.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
}


def dask_worker_environment() -> dict[str, str]:
    """:data:`QUIET_WORKER_CONFIG` as Dask reads it from the environment
    (``DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL=1s`` …), for ``dask worker``."""
    return {
        "DASK_" + key.upper().replace(".", "__").replace("-", "_"): str(value)
        for key, value in QUIET_WORKER_CONFIG.items()
    }


def local_cluster(n_workers: int) -> Any:
    """A :class:`distributed.LocalCluster` of ``n_workers`` one-thread worker processes
    (a run is CPU-bound Python), no dashboard, with :data:`QUIET_WORKER_CONFIG` (the
    nannies hand the configuration in force when they start to their workers)."""
    import dask
    from distributed import LocalCluster

    with dask.config.set(QUIET_WORKER_CONFIG):
        return LocalCluster(
            n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None
        )


def _dask(
    items: Sequence[tuple[int, Task]], scheduler: str, jobs: int
) -> Iterator[tuple[int, dict[str, Any]]]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise SweepError(
            "--scheduler needs Dask distributed: pip install 'roboship[cluster]' "
            "(and the project installed on every worker)"
        ) from None
    cluster = None
    if scheduler == "local":
        cluster = local_cluster(jobs)
        address: Any = cluster
    else:
        address = scheduler
    try:
        try:
            client = Client(address, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise SweepError(
                f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc}); start one "
                "with 'dask scheduler' and workers with 'dask worker ADDRESS', or use "
                "--scheduler local"
            ) from None
        with client:
            client.run(warm_worker)
            # Handed out as on a pool (LongestFirst), two a worker thread in flight: one
            # running, one queued, so a worker does not wait for the round trip.
            order = LongestFirst(items)
            tasks = dict(items)
            in_flight = 2 * max(1, sum(client.nthreads().values()))
            futures: dict[Any, int] = {}
            running = as_completed(loop=client.loop)

            def submit() -> None:
                i, task = order.next()
                key = f"roboship-task-{i}-{task.key()}"
                future = client.submit(execute, task, key=key, pure=False)
                futures[future] = i
                running.add(future)

            for _ in range(min(in_flight, len(order))):
                submit()
            for future in running:
                i = futures.pop(future)
                result = future.result()
                order.finished(tasks[i], result["timing"]["wall_s"])
                if order:
                    submit()
                yield i, result
    finally:
        if cluster is not None:
            cluster.close()


def _read_out(path: Path) -> dict[str, dict[str, Any]]:
    """The finished results in a ``--out`` file, by key (a line cut by a crash, and the
    failed tasks, which are run again, left out)."""
    done: dict[str, dict[str, Any]] = {}
    with path.open() as lines:
        for line in lines:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict) and record.get("status") in ("ok", "refused"):
                done[str(record.get("key"))] = record
    return done


def _result_of(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in ("key", "index", "task")}


def check_out(out: str | Path | None, resume: bool) -> None:
    """Refuse an ``--out``/``--resume`` pair that would lose results or cannot work
    (checked before anything runs)."""
    if resume and out is None:
        raise SweepError("--resume needs --out FILE (the file to resume)")
    if out is None:
        return
    path = Path(out)
    if path.is_dir():
        raise SweepError(f"--out {path} is a directory: give a file")
    if not resume and path.exists() and path.stat().st_size > 0:
        raise SweepError(
            f"--out {path} exists: add --resume to skip the tasks already there, or "
            "give another file"
        )
    if not path.parent.is_dir():
        raise SweepError(f"--out {path}: no directory {path.parent}")


def run_tasks(
    tasks: Sequence[Task],
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    label: str = "campaign",
) -> list[dict[str, Any]]:
    """Run ``tasks``; their results (:func:`execute`) in the order of ``tasks``.

    Args:
        tasks: The tasks.
        jobs: Processes (1: this one); with ``scheduler="local"``, the workers.
        scheduler: A Dask scheduler's address (``tcp://host:8786``), or ``local``.
        out: JSONL file: one line per finished task (key, index, task, result), written
            as it finishes. Must not exist unless ``resume``.
        resume: Keep ``out``'s finished tasks (by key) and run only the others.
        progress: Show done/total, failures and ETA on stderr (:class:`Progress`).
        label: The progress lines' prefix.
    """
    if jobs < 1:
        raise SweepError(f"jobs must be at least 1, got {jobs}")
    check_out(out, resume)
    results: dict[int, dict[str, Any]] = {}
    keys = [t.key() for t in tasks]
    path = None if out is None else Path(out)
    if path is not None and resume and path.exists():
        done = _read_out(path)
        results = {i: _result_of(done[k]) for i, k in enumerate(keys) if k in done}
    todo = [(i, t) for i, t in enumerate(tasks) if i not in results]
    stream = None if path is None else path.open("a")
    if stream is not None and stream.tell() > 0:
        with path.open("rb") as tail:  # type: ignore[union-attr]
            tail.seek(-1, os.SEEK_END)
            if tail.read(1) != b"\n":
                stream.write("\n")  # after a line cut by a crash: start a new one
    try:
        with Progress(label, len(tasks), enabled=progress, done=len(results)) as shown:
            if scheduler is not None:
                mapped: Iterable[tuple[int, dict[str, Any]]] = _dask(todo, scheduler, jobs)
            elif jobs == 1 or len(todo) <= 1:
                mapped = _serial(todo)
            else:
                if pool_start_method() == "fork":
                    warm_worker()  # once here, for every forked worker
                mapped = _pool(todo, jobs, longest_first=True)
            for i, result in mapped:
                results[i] = result
                if stream is not None:
                    line = {"key": keys[i], "index": i, "task": tasks[i].inputs(), **result}
                    stream.write(json.dumps(line) + "\n")
                    stream.flush()
                shown.advance(failed=int(result["status"] == "failed"))
    finally:
        if stream is not None:
            stream.close()
    return [results[i] for i in range(len(tasks))]


# -- sweeps -----------------------------------------------------------------------------


def _format_value(value: Any) -> str:
    if isinstance(value, tuple):
        return "|".join(_format_value(v) for v in value)
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _number(text: str, key: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SweepError(f"--sweep {key}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise SweepError(f"--sweep {key}: {text!r} is not a finite number")
    return value


def _value(key: str, kind: str, text: str) -> Any:
    text = text.strip()
    if kind == "mode":
        if text not in ("seed", "improved"):
            raise SweepError(f"--sweep mode: {text!r} must be seed or improved")
        return text
    if kind == "bool":
        low = text.lower()
        if low in ("true", "on", "1", "yes"):
            return True
        if low in ("false", "off", "0", "no"):
            return False
        raise SweepError(f"--sweep {key}: {text!r} must be true or false")
    if kind == "vector":
        parts = text.split("|")
        if len(parts) == 1:
            return (_number(parts[0], key),) * _N_JOINTS
        if len(parts) != _N_JOINTS:
            raise SweepError(
                f"--sweep {key}: {text!r} must be one value for all joints or "
                f"{_N_JOINTS} values a|b|c|d|e|f"
            )
        return tuple(_number(p, key) for p in parts)
    value = _number(text, key)
    if kind == "positive" and value <= 0.0:
        raise SweepError(f"--sweep {key}: {text!r} must be > 0")
    if kind == "rate":
        try:
            check_rate_hz(value)
        except ValueError as exc:
            raise SweepError(f"--sweep rate_hz: {text!r}: {exc}") from None
    return value


def parse_sweep(items: Sequence[str]) -> list[tuple[str, list[Any]]]:
    """``--sweep KEY=V1,V2,...`` options as ``(key, values)``, in the order given.

    Raises:
        SweepError: an unknown key, a key given twice, a value of the wrong kind.
    """
    out: list[tuple[str, list[Any]]] = []
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not text.strip():
            raise SweepError(f"--sweep {item!r}: write KEY=V1,V2,... (e.g. free.k_t_n_m=200,400)")
        if key not in SWEEP_KEYS:
            raise SweepError(
                f"--sweep: unknown key {key!r}; the keys are the fields of PUT /api/gains "
                f"plus scale and rate_hz: {', '.join(SWEEP_KEYS)}"
            )
        if any(k == key for k, _ in out):
            raise SweepError(f"--sweep {key} is given twice: give all its values in one")
        values = [_value(key, SWEEP_KEYS[key], v) for v in text.split(",")]
        if len({json.dumps(v) for v in values}) != len(values):
            raise SweepError(f"--sweep {key}: a value is given twice")
        out.append((key, values))
    return out


def combinations(sweep: Sequence[tuple[str, list[Any]]]) -> list[dict[str, Any]]:
    """The product of the sweep's values, the last key varying fastest (one empty
    combination without a sweep)."""
    keys = [k for k, _ in sweep]
    return [
        dict(zip(keys, values, strict=True)) for values in itertools.product(*(v for _, v in sweep))
    ]


def label_of(combination: dict[str, Any]) -> str:
    """``free.k_t_n_m=200 scale=20``."""
    return " ".join(f"{k}={_format_value(v)}" for k, v in combination.items())


def apply_combination(task: Task, combination: dict[str, Any]) -> Task:
    """``task`` with one sweep combination's values."""
    changes: dict[str, Any] = {}
    gains = dict(task.gains)
    for key, value in combination.items():
        if key == "mode":
            changes["mode"] = value
        elif key == "scale":
            changes["scale"] = float(value)
        elif key == "rate_hz":
            changes["rate_hz"] = float(value)
        else:
            gains[key] = value
    return replace(task, **changes, gains=tuple(gains.items()))


# -- the campaign -----------------------------------------------------------------------


def _check_rate(task: Task) -> None:
    if task.rate_hz is not None:
        try:
            check_rate_hz(task.rate_hz)
        except ValueError as exc:
            raise SweepError(f"rate_hz: {exc}") from None


def check_combinations(
    base: Task, combos: Sequence[dict[str, Any]], planner: bool | None
) -> list[tuple[Task, Gains]]:
    """Each combination's task template and gains (``planner=None``: the mode's
    default); raises :class:`SweepError` for the first one ``PUT /api/gains`` would
    refuse, before anything runs."""
    _check_rate(base)
    out = []
    for combination in combos:
        task = apply_combination(base, combination)
        task = replace(task, planner=default_enabled(task.mode) if planner is None else planner)
        out.append((task, task_gains(task)))
    return out


def point_campaigns(
    drawn: Sequence[tuple[str, float, float]],
    base: Task,
    *,
    n: int,
    draw: str,
    planner: bool | None,
    combos: Sequence[dict[str, Any]] = ({},),
    arms: int | None = None,
    jobs: int = 1,
    scheduler: str | None = None,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """The campaign over the ``drawn`` points for each sweep combination: ``[{"values":
    combination, "summary": <campaign summary>}]``, in the order of ``combos``.

    Every combination's gains are built (and validated) before anything runs. Tasks:
    combination × point × arm, in that order; ``arms=None`` runs point ``k`` on the arm
    of seed ``1000 base.seed + k`` (the pairing ``campaign`` always had), ``arms=N`` every
    point on the arms of seeds ``0 .. N-1``. ``planner=None``: each combination's mode's
    default."""

    if arms is not None and arms < 1:
        raise SweepError(f"arms must be at least 1, got {arms}")
    _check_rate(base)
    per_combo: list[tuple[dict[str, Any], Gains, list[Task]]] = []
    tasks: list[Task] = []
    checked = check_combinations(base, combos, planner)  # all refused before any run
    for combination, (first, gains) in zip(combos, checked, strict=True):
        mine = [
            replace(first, wall=w, u_m=u, v_m=v, arm_seed=arm_seed)
            for k, (w, u, v) in enumerate(drawn)
            for arm_seed in ([base.seed * 1000 + k] if arms is None else range(arms))
        ]
        per_combo.append((combination, gains, mine))
        tasks += mine
    results = run_tasks(
        tasks, jobs=jobs, scheduler=scheduler, out=out, resume=resume, progress=progress
    )
    out_list = []
    start = 0
    for combination, gains, mine in per_combo:
        mine_results = results[start : start + len(mine)]
        start += len(mine)
        out_list.append(
            {
                "values": combination,
                "summary": summarize(
                    mine, mine_results, gains=gains, n=n, draw=draw, arms=arms, base=mine[0]
                ),
            }
        )
    return out_list


def summarize(
    tasks: Sequence[Task],
    results: Sequence[dict[str, Any]],
    *,
    gains: Gains,
    n: int,
    draw: str,
    arms: int | None,
    base: Task,
) -> dict[str, Any]:
    """The reduce: one combination's results as the summary ``campaign`` prints (the
    fractions over all its runs: points × arms, failed ones included)."""
    total = len(tasks)
    runs = [r["run"] for r in results if r["status"] == "ok"]
    rejected = [
        {"target": {"wall": t.wall, "u_m": t.u_m, "v_m": t.v_m}, "reason": r["reason"]}
        for t, r in zip(tasks, results, strict=True)
        if r["status"] == "refused"
    ]
    failed = [
        {
            "target": {"wall": t.wall, "u_m": t.u_m, "v_m": t.v_m},
            "arm_seed": t.arm_seed,
            "error": r["error"],
            "where": r.get("where", ""),
        }
        for t, r in zip(tasks, results, strict=True)
        if r["status"] == "failed"
    ]
    accepted = len(runs)
    times = [r["time_to_margin_s"] for r in runs if r["time_to_margin_s"] is not None]
    plan_times = [r["plan_time_s"] for r in runs if r["plan_time_s"] is not None]
    overloads = sum(any("OVERLOAD" in f["errors"] for f in r["faults"]) for r in runs)
    overheats = sum(any("OVERHEATING" in f["errors"] for f in r["faults"]) for r in runs)
    clearances = [r["min_clearance_m"] for r in runs if r["min_clearance_m"] is not None]
    stalls: dict[str, int] = {}
    for r in runs:
        if r["stalled"] is not None:
            stalls[r["stalled"]["cause"]] = stalls.get(r["stalled"]["cause"], 0) + 1
    refusals: dict[str, int] = {}
    for rej in rejected:
        key = _refusal_kind(rej["reason"])
        refusals[key] = refusals.get(key, 0) + 1
    within = sum(bool(r["latch_within_small_stroke"]) for r in runs)
    return {
        "mode": gains.mode,
        "n": n,
        "seed": base.seed,
        "arms": arms,
        "runs_total": total,
        "rate_hz": base.control_rate_hz,
        "draw": draw,
        "carriage": base.carriage,
        "carriage_stops_m": sorted({r["carriage_m"] for r in runs}),
        "planner": base.planner,
        "integral": gains.integral_enabled,
        "gravity_compensation": gains.gravity_compensation,
        **options_of(gains),
        "accepted": accepted,
        "failed": len(failed),
        "failed_tasks": failed,
        "reached_fraction": round(sum(r["reached"] for r in runs) / total, 3),
        "latched_fraction": round(sum(r["latched"] for r in runs) / total, 3),
        "clean_fraction": round(sum(r["reached"] and not r["collisions"] for r in runs) / total, 3),
        "reached_of_accepted": None
        if not accepted
        else round(sum(r["reached"] for r in runs) / accepted, 3),
        "latched_within_small_stroke_of_accepted": None
        if not accepted
        else round(within / accepted, 3),
        "rejected": len(rejected),
        "refusals_by_reason": dict(sorted(refusals.items())),
        "stalled": sum(stalls.values()),
        "stalls_by_cause": dict(sorted(stalls.items())),
        "median_time_to_margin_s": None if not times else round(float(np.median(times)), 3),
        "worst_time_to_margin_s": None
        if not times or len(times) < accepted
        else round(max(times), 3),
        "median_plan_time_s": None if not plan_times else round(float(np.median(plan_times)), 4),
        "max_plan_time_s": None if not plan_times else round(max(plan_times), 4),
        "runs_with_overload": overloads,
        "runs_with_overheat": overheats,
        "runs_with_j2_overheat": sum(_j2_overheated(r["faults"]) for r in runs),
        "runs_with_collision": sum(bool(r["collisions"]) for r in runs),
        "runs_replanned": sum(bool(r["replans"]) for r in runs),
        "j2_mean_abs_torque_nm": round(
            float(np.mean([r["mean_abs_torque_nm"][1] for r in runs])) if runs else 0.0, 3
        ),
        "j2_max_temperature_c": max(
            (max(r["max_temperature_c"][1:3]) for r in runs), default=math.nan
        ),
        "min_clearance_m": None if not clearances else min(clearances),
        "runs_via_waypoints": sum(r["waypoints"] > 0 for r in runs),
        "runs": [
            {
                k: r[k]
                for k in (
                    "target",
                    "seed",
                    "carriage_m",
                    "reached",
                    "time_to_margin_s",
                    "stalled",
                    "latched",
                    "latch_within_small_stroke",
                    "final_position_error_m",
                    "faults",
                    "collisions",
                    "waypoints",
                    "min_clearance_m",
                    "mean_abs_torque_nm",
                    "planned",
                    "plan_time_s",
                    "planned_min_clearance_m",
                    "replans",
                    "initial_position_error_m",
                    "error_rise_to_switch_m",
                    "position_error_at_switch_m",
                    "max_position_error_after_switch_m",
                    "j2_integral_opposed_late",
                )
            }
            for r in runs
        ],
        "rejected_targets": rejected,
    }


# -- the campaign command -----------------------------------------------------------


def run_campaign(
    n: int,
    seed: int,
    *,
    mode: str = "improved",
    integral: bool = True,
    gravity: bool = True,
    duration_s: float = 30.0,
    tank_path: str | Path | None = None,
    avoidance: bool | None = None,
    redundancy: bool | None = None,
    load_sharing: bool | None = None,
    dwell_s: float | None = None,
    mission: bool = False,
    initial_temperature_c: float | None = None,
    ambient_c: float | None = None,
    planner: bool | None = None,
    draw: str = "reachable",
    carriage: float | str | None = None,
    arms: int | None = None,
    rate_hz: float | None = None,
    jobs: int = 1,
    scheduler: str | None = None,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """``n`` wall points; aggregate figures.

    Without ``mission`` each (point, arm) is one task of :mod:`server.campaign`, run on
    ``jobs`` processes or the Dask ``scheduler``, streamed to ``out`` (JSONL; ``resume``
    skips the tasks already there); ``arms``: every point on the simulated arms of seeds
    ``0 .. arms-1`` (``None``: point ``k`` on the arm of seed ``1000 seed + k``, as
    always). ``rate_hz``: the control rate (``None``: the mode's, 16 Hz in ``seed``, 100 Hz in
    ``improved``). ``progress``: done/total and
    ETA on stderr.

    ``carriage``: the carriage position for every point [m] (``None``: the tank's
    default), or ``auto``: each point from the stop nearest it along the rail from which
    the planner finds a collision-free plan (:class:`controller.stand.StandFinder`; a
    point no stop reaches is refused, with the reason). Not with ``mission``.

    Each point is run from the parked pose with cold servos (``settle_s`` = ``dwell_s``
    or 3 s after the latch), or, with ``mission``, all points in one run, one after the
    other with ``dwell_s`` latched on each (:func:`run_mission`), so the servos' heat
    carries over from point to point as on a real inspection. ``ambient_c`` and
    ``initial_temperature_c`` set the tank air and the servos' starting temperature
    (a hot tank, an arm that has been working).

    ``draw`` (:data:`DRAWS`): ``reachable`` (only IK-reachable points) or ``uniform``
    (over all walls; the console refuses what it cannot do, with the reason, and the
    fractions ``*_of_accepted`` count the points it accepted). ``planner``: global planning
    (``None``: on in ``improved`` mode); without it, with avoidance on, a point reachable
    only through a collision in the poses tried is refused.
    """
    if draw not in DRAWS:
        raise InvalidTargetError(f"must be one of {', '.join(DRAWS)}", field="draw")
    if carriage is not None and carriage != "auto" and mission:
        raise InvalidTargetError(
            "a mission campaign runs from the default stop, or by stop with 'auto'",
            field="carriage",
        )
    tank = load_tank(tank_path)
    fixed_m = None if carriage is None or carriage == "auto" else float(carriage)
    arm = ArmModel.load(T_world_base=tank.T_world_base(fixed_m))
    gains = gains_for(
        mode,
        integral=integral,
        gravity=gravity,
        avoidance=avoidance,
        redundancy=redundancy,
        load_sharing=load_sharing,
    )
    planning = default_enabled(mode) if planner is None else planner
    sim = SimConfig(initial_temperature_c=initial_temperature_c)
    if ambient_c is not None:
        sim = replace(sim, ambient_c=ambient_c)
    rejected: list[dict[str, Any]] = []
    data = arm.create_data()
    # Without the planner the avoiding console refuses setpoints reachable only through a
    # collision in the poses it tries; with it, the goal branches and the path decide.
    obstacles = (
        Obstacles.from_tank(tank, fixed_m) if gains.avoidance_enabled and not planning else None
    )
    drawn = (
        _draw(n, seed, draw=draw, tank=tank, arm=arm)
        if mission or scheduler is not None
        else draw_points(
            n,
            seed,
            draw=draw,
            tank_path=None if tank_path is None else str(tank_path),
            carriage=carriage,
            jobs=jobs,
        )
    )
    if not mission:
        base = Task(
            mode=mode,
            integral=integral,
            gravity=gravity,
            avoidance=avoidance,
            redundancy=redundancy,
            load_sharing=load_sharing,
            planner=planning,
            duration_s=duration_s,
            dwell_s=dwell_s,
            tank_path=None if tank_path is None else str(tank_path),
            initial_temperature_c=initial_temperature_c,
            ambient_c=ambient_c,
            seed=seed,
            carriage=carriage,
            rate_hz=rate_hz,
        )
        return point_campaigns(
            drawn,
            base,
            n=n,
            draw=draw,
            planner=planner,
            arms=arms,
            jobs=jobs,
            scheduler=scheduler,
            out=out,
            resume=resume,
            progress=progress,
        )[0]["summary"]
    finder = StandFinder(arm, tank, seed=seed) if carriage == "auto" else None
    if finder is not None:
        return _campaign_by_stop(
            drawn,
            finder,
            n=n,
            seed=seed,
            draw=draw,
            planning=planning,
            gains=gains,
            tank=tank,
            arm=arm,
            dwell_s=30.0 if dwell_s is None else dwell_s,
            point_timeout_s=duration_s,
            sim=sim,
            progress=progress,
        )
    targets: list[Target] = []
    for wall, u, v in drawn:
        try:
            targets.append(wall_target(tank, arm, data, wall, u, v, obstacles=obstacles))
        except (InvalidTargetError, UnreachableTargetError) as exc:
            rejected.append({"target": {"wall": wall, "u_m": u, "v_m": v}, "reason": str(exc)})
    mission_planner = Planner(arm, tank, seed=seed) if planning else None
    try:
        result = run_mission(
            targets,
            gains=gains,
            tank=tank,
            arm=arm,
            dwell_s=30.0 if dwell_s is None else dwell_s,
            point_timeout_s=duration_s,
            seed=seed,
            sim=sim,
            planner=mission_planner,
            progress=progress,
        )
    finally:
        if mission_planner is not None:
            mission_planner.close()
    return {
        "n": n,
        "seed": seed,
        "draw": draw,
        "planner": planning,
        "rejected": len(rejected),
        "rejected_targets": rejected,
        **result,
    }


def compare_options(
    n: int,
    seed: int,
    *,
    options: tuple[str, ...] = tuple(OPTION_SETS),
    **campaign: Any,
) -> dict[str, Any]:
    """The same campaign for each option set of :data:`OPTION_SETS` (``campaign
    --compare``); each entry without its per-point runs."""
    out: dict[str, Any] = {"n": n, "seed": seed, "options": {}}
    for name in options:
        avoid, red, share = OPTION_SETS[name]
        result = run_campaign(
            n, seed, avoidance=avoid, redundancy=red, load_sharing=share, **campaign
        )
        out["options"][name] = {
            k: v for k, v in result.items() if k not in ("runs", "points", "rejected_targets")
        }
    return out
