"""A verdict for every setpoint (issue 13), through the paths a user takes: the loop gives
up on a setpoint it stopped approaching, holds, and says why — in ``simulate`` (its JSON,
its exit code), in a lock-step mission, and in a mission run by the server.

These are the report's direct approach (``planner`` off): the points that stall here are
the ones the global planner reaches (``tests/server/test_planning_loop.py``,
``tests/controller/test_planner.py``), so the verdicts are tested where they still come."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from controller.impedance import Stage, gains_for, seed_gains
from server.app import create_app
from server.settings import Settings
from server.simulate import Scenario, build, run_mission, run_scenario
from tests.server.test_api import TOKEN, lease, wait_for

#: The verdict comes within this time of the last improvement (issue 13).
VERDICT_WITHIN_S = 10.0
CEILING_STALL = Scenario(wall="ceiling", u_m=0.6, v_m=0.9, planner=False)
#: Campaign seed 40931, point 2: stalls 2.08 cm short, against the shell's repulsion.
NEAR_SHELL = Scenario(
    wall="ceiling",
    u_m=0.07457518008274486,
    v_m=0.9189095180904492,
    seed=40931 * 1000 + 2,
    planner=False,
)


def _last_improvement_s(trace: Path, stalled_t_s: float) -> float:
    """From the per-tick CSV: the last tick whose error was over 1 mm / 0.5° above the
    error at the verdict (measured here, not by the detector)."""
    rows = np.genfromtxt(trace, delimiter=",", names=True, dtype=None, encoding="utf-8")
    t = rows["t_s"].astype(float)
    pe, oe = rows["position_error_m"].astype(float), rows["orientation_error_deg"].astype(float)
    k = int(np.searchsorted(t, stalled_t_s))
    worse = np.flatnonzero((pe[:k] > pe[k - 1] + 0.001) | (oe[:k] > oe[k - 1] + 0.5))
    return float(t[worse[-1]]) if len(worse) else float(t[0])


@pytest.mark.parametrize(
    ("scenario", "cause", "named"),
    [(CEILING_STALL, "joint_limit", "J2"), (NEAR_SHELL, "obstacle_repulsion", "shell")],
    ids=["ceiling-j2-limit", "near-shell-repulsion"],
)
def test_a_stalling_setpoint_gets_a_verdict_with_its_cause_and_the_run_ends_there(
    tmp_path: Path, scenario: Scenario, cause: str, named: str
) -> None:
    trace = tmp_path / "trace.csv"
    with trace.open("w", newline="") as f:
        summary = run_scenario(Scenario(**{**scenario.__dict__, "duration_s": 60.0}), trace=f)
    stalled = summary["stalled"]
    assert stalled is not None, summary["final_position_error_m"]
    assert stalled["cause"] == cause and named in stalled["detail"]
    assert not summary["reached"] and not summary["latched"]
    assert summary["simulated_s"] == pytest.approx(stalled["t_s"], abs=0.02)  # ended there
    assert summary["stages"][-1]["stage"] == "stalled"
    assert stalled["t_s"] - _last_improvement_s(trace, stalled["t_s"]) <= VERDICT_WITHIN_S


def test_simulate_prints_the_verdict_and_exits_3() -> None:
    out = subprocess.run(
        [
            *(sys.executable, "-m", "server.cli", "simulate"),
            *("--wall", "ceiling", "--at", "0.6,0.9", "--no-planner"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 3, out.stderr
    assert "stalled at" in out.stdout and "joint_limit" in out.stdout
    reached = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "simulate",
            "--wall",
            "inner_hull",
            "--at",
            "0.9,0.75",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert reached.returncode == 0, reached.stderr
    assert json.loads(reached.stdout)["stalled"] is None


def test_the_seed_pid_creep_that_reaches_the_margin_is_never_called_a_stall() -> None:
    """The report's friction-limited creep (seed mode with PID): slow, sticking for
    seconds, but the integral is still winning; it reaches the margin at ≈ 31.5 s. At
    100 Hz with Tables 1-2 x 20, where this creep was found (the seed mode's own are 16 Hz
    and x 10 since issue 21; the stall detector's patience is what is tested)."""
    creep = seed_gains(scale={"spring": 20.0, "integral": 20.0, "damping": 2.0})
    summary = run_scenario(
        Scenario(
            wall="ceiling",
            u_m=0.922,
            v_m=0.635,
            mode="seed",
            seed=2002,
            duration_s=40.0,
            period_s=0.01,
        ),
        gains=creep,
    )
    assert summary["stalled"] is None
    assert summary["reached"]


def test_a_mission_records_the_stalled_point_and_completes_the_rest() -> None:
    good = Scenario(wall="inner_hull", u_m=0.9, v_m=0.75)
    tank, arm, first = build(good)
    _, _, stalling = build(CEILING_STALL)
    _, _, last = build(Scenario(wall="inner_hull", u_m=0.8, v_m=0.7))
    result = run_mission(
        [first, stalling, last],
        gains=gains_for("improved"),
        tank=tank,
        arm=arm,
        dwell_s=0.5,
        point_timeout_s=30.0,
    )
    points = result["points"]
    assert [p["latched"] for p in points] == [True, False, True]
    assert points[1]["stalled"] is not None and points[1]["stalled"]["cause"] == "joint_limit"
    assert result["stalled"] == 1 and result["stopped"] is None


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path,
        token=TOKEN,
        record=False,
        scene=False,
        allowed_hosts=["testserver"],
        planner=False,
    )
    with TestClient(create_app(settings)) as c:
        yield c


def test_the_server_shows_the_verdict_and_its_mission_goes_on(client: TestClient) -> None:
    headers = lease(client)
    wait_for(client, lambda s: s["q_rad"] is not None)
    sp = {"wall": "ceiling", "u_m": 0.6, "v_m": 0.9}
    assert client.post("/api/setpoint", json=sp, headers=headers).status_code == 202
    state = wait_for(client, lambda s: s["stalled"] is not None, 30.0)
    assert state["stage"] == "stalled" and state["stalled"]["cause"] == "joint_limit"
    assert state["stage_reason"].startswith("stalled") and state["setpoint"] is None
    assert any(a["kind"] == "stall" and a["active"] for a in state["alarms"])
    later = wait_for(client, lambda s: s["seq"] > state["seq"] + 50)
    assert later["stage"] == "stalled"  # it holds and keeps saying so

    body = {
        "name": "with a stall",
        "points": [
            {"wall": "ceiling", "u_m": 0.6, "v_m": 0.9, "dwell_s": 0.0},
            {"wall": "inner_hull", "u_m": 0.9, "v_m": 0.75, "dwell_s": 0.5},
        ],
    }
    r = client.post("/api/missions", json=body, headers=headers)
    assert r.status_code == 201, r.text
    mission_id = r.json()["id"]
    t0 = time.monotonic()
    mission: dict[str, object] = {}
    while time.monotonic() - t0 < 60.0:
        mission = client.get(f"/api/missions/{mission_id}").json()
        if mission["state"] in ("done", "failed", "cancelled"):
            break
        time.sleep(0.2)
    results = mission["results"]
    assert isinstance(results, list)
    assert results[0]["state"] == "stalled" and "joint_limit" in results[0]["detail"]
    assert results[1]["state"] == "reached"
    assert mission["state"] == "done"
    after = wait_for(client, lambda s: s["setpoint"] is None)
    assert after["stage"] in (Stage.HOLD.value, Stage.APPROACH.value)
    assert "mission released the latch" in [t["reason"] for t in after["transitions"]]
