"""Campaigns at scale (server/campaign.py): one run is one pure task; a process pool and
a Dask cluster give the serial results in the serial order; results stream to JSONL and
``--resume`` skips what is there; a task that raises is recorded and the campaign goes
on; ``--sweep`` over the gains' API field names."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.impedance import SEED_SCALE, TABLE_1, gains_for
from server import campaign as campaign_module
from server.campaign import (
    SweepError,
    Task,
    check_out,
    combinations,
    parse_sweep,
    run_tasks,
    task_gains,
)
from server.cli import main
from server.progress import Progress
from server.simulate import draw_campaign_points

#: Short runs: the improved controller latches in about 3 s on these points.
DURATION_S = 8.0


def _timeless(value: Any) -> Any:
    """``value`` without the measured times (the planner's wall-clock planning times, the
    task's ``timing``)."""
    if isinstance(value, dict):
        return {k: _timeless(v) for k, v in value.items() if "plan_time" not in k and k != "timing"}
    if isinstance(value, list):
        return [_timeless(v) for v in value]
    return value


@pytest.fixture(scope="module")
def tasks() -> list[Task]:
    """Two points of seed 5 on two simulated arms each: four tasks."""
    drawn = draw_campaign_points(2, 5)
    return [
        Task(seed=5, arm_seed=arm, wall=w, u_m=u, v_m=v, duration_s=DURATION_S, dwell_s=0.5)
        for w, u, v in drawn
        for arm in (0, 1)
    ]


@pytest.fixture(scope="module")
def serial(tasks: list[Task]) -> list[dict[str, Any]]:
    return run_tasks(tasks, jobs=1, progress=False)


def test_the_serial_runs_are_real_runs_on_distinct_arms(
    tasks: list[Task], serial: list[dict[str, Any]]
) -> None:
    assert [r["status"] for r in serial] == ["ok"] * 4
    runs = [r["run"] for r in serial]
    assert [r["seed"] for r in runs] == [0, 1, 0, 1]
    assert all(r["reached"] and r["simulated_s"] > 1.0 for r in runs)
    # Two arms on one point: the same setpoint, different arms (different trajectories).
    assert runs[0]["target"] == runs[1]["target"]
    assert runs[0]["max_abs_torque_nm"] != runs[1]["max_abs_torque_nm"]


@pytest.mark.parametrize("start_method", ["fork", "forkserver"])
def test_a_process_pool_gives_the_serial_results_in_the_serial_order(
    tasks: list[Task],
    serial: list[dict[str, Any]],
    start_method: str,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Either way the workers start (forked from this process, warm, or from the
    forkserver's clean process): the serial results, computed in other processes."""
    monkeypatch.setattr(campaign_module, "pool_start_method", lambda: start_method)
    pooled = run_tasks(tasks, jobs=2, progress=False)
    assert _timeless(pooled) == _timeless(serial)
    pids = {r["timing"]["pid"] for r in pooled}
    assert os.getpid() not in pids and len(pids) == 2


def test_the_pool_runs_one_task_of_every_point_first_then_the_longest_points_first() -> None:
    """The dispatch order (:class:`LongestFirst`): the first run of each point in the
    given order, then the other runs by their point's measured length, longest first
    (a point not measured yet counts as long), so the campaign's last runs are short."""
    points = [("shell", 2.0, 0.6), ("ceiling", 0.9, 0.6), ("floor", 1.1, 0.4)]
    items = [
        (i, Task(wall=w, u_m=u, v_m=v, arm_seed=arm))
        for i, ((w, u, v), arm) in enumerate((p, a) for p in points for a in range(3))
    ]
    order = campaign_module.LongestFirst(items)
    firsts = [order.next() for _ in range(3)]
    assert [i for i, _ in firsts] == [0, 3, 6]  # one per point, in the given order
    for (_, task), wall_s in zip(firsts[:2], (0.5, 1.5), strict=True):
        order.finished(task, wall_s)  # the floor point's first run is still running
    # Unmeasured (floor) first, then ceiling (1.5 s) before shell (0.5 s).
    nxt = order.next()
    assert nxt[1].wall == "floor"
    order.finished(firsts[2][1], 0.2)
    order.finished(nxt[1], 0.3)
    rest = [order.next()[1].wall for _ in range(len(order))]
    assert rest == ["ceiling", "ceiling", "shell", "shell", "floor"]
    with pytest.raises(IndexError):
        order.next()


def test_the_pool_forks_only_a_process_without_other_threads() -> None:
    """A fork copies only the calling thread (a lock another thread holds stays held in
    the child): with a second thread alive, the workers come from the forkserver."""
    code = (
        "import threading\n"
        "from server.campaign import pool_start_method\n"
        "alone = pool_start_method()\n"
        "stop = threading.Event()\n"
        "t = threading.Thread(target=stop.wait)\n"
        "t.start()\n"
        "print(alone, pool_start_method())\n"
        "stop.set()\n"
        "t.join()\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert done.stdout.split() == ["fork", "forkserver"]


def test_a_dask_cluster_gives_the_serial_results_in_the_serial_order(
    tasks: list[Task], serial: list[dict[str, Any]]
) -> None:
    distributed = pytest.importorskip("distributed")
    with campaign_module.local_cluster(2) as cluster:
        with distributed.Client(cluster.scheduler_address, set_as_default=False) as client:
            # The workers run with the campaign's quiet housekeeping (the nannies handed
            # it on), as a worker started with dask_worker_environment() would.
            settings = client.run(_worker_settings)
        clustered = run_tasks(tasks, scheduler=cluster.scheduler_address, progress=False)
    assert _timeless(clustered) == _timeless(serial)
    assert len(settings) == 2
    for got in settings.values():
        assert got == campaign_module.QUIET_WORKER_CONFIG


def _worker_settings() -> dict[str, Any]:
    import dask

    return {key: dask.config.get(key) for key in campaign_module.QUIET_WORKER_CONFIG}


def test_the_worker_environment_is_the_quiet_config_as_dask_reads_it() -> None:
    dask_config = pytest.importorskip("dask.config")
    env = campaign_module.dask_worker_environment()
    assert env["DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL"] == "1s"
    read = dask_config.collect_env(env)
    for key, value in campaign_module.QUIET_WORKER_CONFIG.items():
        assert dask_config.get(key, config=read) == value


def test_the_draw_on_a_pool_gives_the_serial_points_in_the_serial_order() -> None:
    """The reachable draw's candidates checked on two processes: the same first ``n``
    reachable points as the serial draw (the check of a candidate out of reach is the
    slow part of a campaign's start). Seed 8675 is the issue's own example; its first
    candidates include points out of reach, so the order matters."""
    serial = draw_campaign_points(5, 8675)
    pooled = campaign_module.draw_points(5, 8675, jobs=2)
    assert pooled == serial
    candidates = campaign_module.reachable_candidates(8675, tank=campaign_module.load_tank())
    assert candidates.index(serial[-1]) + 1 > len(serial)  # some refused on the way
    assert campaign_module.draw_points(3, 8675, draw="uniform", jobs=2) == (
        draw_campaign_points(3, 8675, draw="uniform")
    )


def test_results_stream_to_jsonl_and_resume_runs_only_what_is_missing(
    tasks: list[Task], serial: list[dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "runs.jsonl"
    lines = [
        {"key": t.key(), "index": i, "task": t.inputs(), **r}
        for i, (t, r) in enumerate(zip(tasks, serial, strict=True))
    ]
    # As a crash leaves it: two finished, one failed (run again), a line cut mid-write.
    failed = {**lines[2], "status": "failed", "error": "MemoryError", "run": None}
    out.write_text(
        json.dumps(lines[0]) + "\n" + json.dumps(lines[1]) + "\n" + json.dumps(failed) + "\n"
        '{"key": "' + tasks[3].key()[:10]
    )
    ran: list[Task] = []

    def fake_run(task: Task) -> dict[str, Any]:
        ran.append(task)
        return serial[tasks.index(task)]

    monkeypatch.setattr(campaign_module, "run_task", fake_run)
    with pytest.raises(SweepError, match="exists: add --resume"):
        run_tasks(tasks, out=out, progress=False)
    resumed = run_tasks(tasks, out=out, resume=True, progress=False)
    assert ran == [tasks[2], tasks[3]]
    assert _timeless(resumed) == _timeless(serial)
    # Every task now has a finished line: a second resume runs nothing.
    ran.clear()
    assert _timeless(run_tasks(tasks, out=out, resume=True, progress=False)) == _timeless(serial)
    assert ran == []
    written = [json.loads(x) for x in out.read_text().splitlines()[-2:]]
    assert [w["index"] for w in written] == [2, 3]
    assert all(w["key"] == tasks[w["index"]].key() and w["status"] == "ok" for w in written)


def test_a_task_that_raises_is_recorded_and_the_campaign_goes_on(
    tasks: list[Task], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    real = campaign_module.run_scenario

    def flaky(scenario: Any, **kwargs: Any) -> dict[str, Any]:
        if scenario.seed == 1:
            raise ZeroDivisionError("the arm of seed 1 divides by zero")
        return real(scenario, **kwargs)

    monkeypatch.setattr(campaign_module, "run_scenario", flaky)
    argv = ["campaign", "--n", "2", "--seed", "5", "--arms", "2", "--jobs", "1"]
    assert main([*argv, "--duration", str(DURATION_S), "--json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)  # one object: the progress went to stderr
    assert summary["runs_total"] == 4 and summary["arms"] == 2
    assert summary["failed"] == 2 and summary["accepted"] == 2
    assert summary["reached_fraction"] == 0.5  # of all four runs, the failed included
    assert {f["arm_seed"] for f in summary["failed_tasks"]} == {1}
    assert all(
        f["error"] == "ZeroDivisionError: the arm of seed 1 divides by zero"
        and "in flaky" in f["where"]
        for f in summary["failed_tasks"]
    )
    assert "campaign: 4/4 done, 2 failed" in captured.err


def test_a_task_key_is_the_hash_of_its_inputs() -> None:
    task = Task(seed=5, arm_seed=0, wall="inner_hull", u_m=0.9, v_m=0.75)
    assert task.key() == Task(seed=5, arm_seed=0, wall="inner_hull", u_m=0.9, v_m=0.75).key()
    changed = [
        Task(seed=5, arm_seed=1, wall="inner_hull", u_m=0.9, v_m=0.75),
        Task(seed=5, arm_seed=0, wall="inner_hull", u_m=0.9, v_m=0.76),
        Task(seed=5, arm_seed=0, wall="inner_hull", u_m=0.9, v_m=0.75, rate_hz=200.0),
        Task(seed=5, arm_seed=0, wall="inner_hull", u_m=0.9, v_m=0.75, carriage="auto"),
        Task(
            seed=5,
            arm_seed=0,
            wall="inner_hull",
            u_m=0.9,
            v_m=0.75,
            gains=(("free.k_t_n_m", 200.0),),
        ),
    ]
    assert len({task.key(), *(t.key() for t in changed)}) == 1 + len(changed)


def test_sweep_keys_are_the_api_fields_and_bad_values_are_refused() -> None:
    sweep = parse_sweep(
        ["free.k_t_n_m=200,400", "compliant.damping_nm_s_rad=1|1|1|0.5|0.5|0.1", "rate_hz=50"]
    )
    assert sweep[1] == ("compliant.damping_nm_s_rad", [(1.0, 1.0, 1.0, 0.5, 0.5, 0.1)])
    combos = combinations(sweep)
    assert [c["free.k_t_n_m"] for c in combos] == [200.0, 400.0]
    assert parse_sweep(["free.integral=2"])[0][1] == [(2.0,) * 6]
    assert parse_sweep(["integral_enabled=false,true"])[0][1] == [False, True]
    for bad, why in [
        ("free.k_t=1", "unknown key 'free.k_t'"),
        ("free.k_t_n_m", "KEY=V1,V2"),
        ("free.k_t_n_m=abc", "not a number"),
        ("free.k_t_n_m=nan", "not a finite number"),
        ("free.k_t_n_m=1,1", "given twice"),
        ("torque_limit_nm=1|2", "one value for all joints or 6 values"),
        ("integral_enabled=maybe", "true or false"),
        ("mode=fast", "seed or improved"),
        ("rate_hz=5", r"\[10, 1000\) Hz"),
        ("scale=0", "must be > 0"),
    ]:
        with pytest.raises(SweepError, match=why):
            parse_sweep([bad])
    with pytest.raises(SweepError, match="given twice"):
        parse_sweep(["scale=1", "scale=2"])


def test_sweep_values_set_the_gains_as_the_api_would() -> None:
    base = Task(mode="improved")
    task = campaign_module.apply_combination(
        base, {"free.k_t_n_m": 200.0, "torque_limit_nm": (2.0,) * 6, "rate_hz": 50.0}
    )
    gains = task_gains(task)
    assert gains.free.spring.K_t[0, 0] == 200.0 and task.rate_hz == 50.0
    assert np.array_equal(gains.torque_limit_nm, [2.0] * 6)
    default = gains_for("improved")
    assert gains.free.spring.K_o[0, 0] == default.free.spring.K_o[0, 0]
    # Scale: the seed tables × scale (springs, integral), damping × scale / 10.
    scaled = task_gains(Task(mode="seed", scale=50.0))
    assert scaled.free.spring.K_t[0, 0] == pytest.approx(TABLE_1.k_t * 50.0)
    assert scaled.free.damping_nm_s_rad[0] == pytest.approx(TABLE_1.damping[0] * 5.0)
    seed = task_gains(Task(mode="seed", scale=SEED_SCALE["spring"]))
    assert np.array_equal(seed.free.integral, gains_for("seed").free.integral)
    with pytest.raises(SweepError, match="with --mode seed"):
        task_gains(Task(mode="improved", scale=20.0))
    over = campaign_module.apply_combination(base, {"torque_limit_nm": (20.0,) * 6})
    with pytest.raises(SweepError, match=r"torque_limit_nm: .*servo capacity"):
        task_gains(over)


def test_sweep_prints_a_row_per_combination(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["campaign", "--n", "1", "--seed", "5", "--jobs", "1", "--duration", str(DURATION_S)]
    assert main([*argv, "--sweep", "free.k_t_n_m=200,400", "--sweep", "rate_hz=100"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("1 runs per combination (1 setpoints, seed 5), 2 combinations")
    assert "reached" in out[1] and "failed" in out[1]
    assert out[2].startswith("free.k_t_n_m=200 rate_hz=100 ")
    assert out[3].startswith("free.k_t_n_m=400 rate_hz=100 ")
    assert len(out) == 4


def test_sweep_json_is_one_object(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["campaign", "--n", "1", "--seed", "5", "--jobs", "1", "--mode", "seed"]
    argv += ["--no-planner", "--duration", "4", "--sweep", "scale=10,50", "--json"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["sweep"] == {"scale": [10.0, 50.0]}
    assert [c["values"] for c in result["combinations"]] == [{"scale": 10.0}, {"scale": 50.0}]
    assert all(c["runs_total"] == 1 and c["mode"] == "seed" for c in result["combinations"])
    assert "campaign: 2/2 done, 0 failed" in captured.err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--jobs", "0"], "--jobs must be at least 1"),
        (["--arms", "0"], "--arms must be at least 1"),
        (["--resume"], "--resume needs --out FILE"),
        (["--rate-hz", "5"], "control rate must be in"),
        (["--rate", "nan"], "control rate must be in"),
        (["--mission", "--sweep", "scale=1"], "--sweep not with --mission"),
        (["--compare", "--out", "x.jsonl"], "--out not with --compare"),
        (["--sweep", "scale=20"], "with --mode seed"),
        (["--sweep", "free.k_t_n_m=9000"], "less than or equal to 5000"),
    ],
)
def test_campaign_refuses_bad_options_before_running(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = main(["campaign", "--n", "1", *args])
    except SystemExit as exc:  # argparse's usage error (a bad --rate)
        code = exc.code  # type: ignore[assignment]
    assert code == 2
    captured = capsys.readouterr()
    assert message in captured.err and captured.out == ""


def test_out_that_exists_is_not_overwritten(tmp_path: Path) -> None:
    out = tmp_path / "runs.jsonl"
    out.write_text("{}\n")
    with pytest.raises(SweepError, match="exists"):
        check_out(out, resume=False)
    check_out(out, resume=True)
    with pytest.raises(SweepError, match="is a directory"):
        check_out(tmp_path, resume=False)
    with pytest.raises(SweepError, match="no directory"):
        check_out(tmp_path / "missing" / "runs.jsonl", resume=False)
    assert out.read_text() == "{}\n"


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_is_plain_lines_off_a_terminal_and_a_bar_on_one() -> None:
    plain = io.StringIO()
    with Progress("campaign", 3, stream=plain, interval_s=1e9) as progress:
        for failed in (0, 1, 0):
            progress.advance(failed=failed)
    lines = plain.getvalue().splitlines()
    # The first and the last line always; none between (the interval is long).
    assert lines[0].startswith("campaign: 0/3 done, 0 failed")
    assert lines[-1].startswith("campaign: 3/3 done, 1 failed") and "ETA" not in lines[-1]
    assert len(lines) == 2
    terminal = _Terminal()
    with Progress("campaign", 3, stream=terminal) as progress:
        progress.advance(failed=1)
        progress.advance(2)
    shown = terminal.getvalue()
    assert "3/3" in shown and "1 failed" in shown and "━" in shown
    assert "done," not in shown  # the bar, not the plain lines
    quiet = io.StringIO()
    with Progress("campaign", 3, stream=quiet, enabled=False) as progress:
        progress.advance(3)
    assert quiet.getvalue() == ""


def test_ctrl_c_stops_a_pooled_campaign_and_keeps_the_finished_runs(tmp_path: Path) -> None:
    """SIGINT while the pool runs: exit 130, no traceback from the parent or a worker, no
    leaked semaphores reported, and every line of ``--out`` whole."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from tests.signals import default_sigint

    out = tmp_path / "runs.jsonl"
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROBOSHIP_")}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2])
    argv = ["campaign", "--n", "6", "--seed", "5", "--jobs", "2", "--duration", "8"]
    log = tmp_path / "stderr.log"
    with log.open("wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", *argv, "--out", str(out)],
            env=env,
            cwd=tmp_path,
            stdout=subprocess.DEVNULL,
            stderr=err,
            preexec_fn=default_sigint,
        )
    try:
        while proc.poll() is None and not (out.exists() and out.read_text().count("\n") >= 1):
            time.sleep(0.2)
        assert proc.poll() is None, log.read_text()  # six runs: still running after one
        proc.send_signal(signal.SIGINT)
        code = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    stderr = log.read_text()
    assert code == 130, stderr
    assert "Traceback" not in stderr and "leaked" not in stderr, stderr
    assert stderr.rstrip().endswith("roboship: interrupted"), stderr
    lines = out.read_text().splitlines()
    assert 1 <= len(lines) < 6
    assert all(json.loads(line)["status"] == "ok" for line in lines)


def test_a_mission_shows_its_points_as_they_are_done(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["campaign", "--mission", "--n", "2", "--seed", "5", "--dwell", "0.5"]
    assert main([*argv, "--duration", str(DURATION_S), "--json"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)  # one object: the progress is on stderr
    assert result["points_visited"] == 2
    lines = [line for line in captured.err.splitlines() if line.startswith("mission:")]
    assert lines[0].startswith("mission: 0/2 done")
    assert lines[-1].startswith("mission: point 2 reached: 2/2 done, 0 failed")
