"""The report's findings, reproduced in the simulator (friction and model error on).

Each test runs the real loop body against the simulated arm in lock-step. The
setpoints are fixed; the assertions are about behaviour (reached or not, which
got there first, whether the integral parts oppose each other), not numbers.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from controller.impedance import Diagnostics, Stage, gains_for
from hardware.backend import JointReading
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.campaign import run_campaign
from server.loop import ControlLoop, SetTarget, Snapshot
from server.simulate import Scenario, build, run_scenario

# Setpoints where the PD controller stalls on friction in the default tank.
PD_STALLS = [("ceiling", 0.9, 0.6), ("inner_hull", 1.3, 0.9), ("inner_hull", 0.9, 0.75)]


def _diag(snapshot: Snapshot) -> Diagnostics:
    assert snapshot.diagnostics is not None
    return snapshot.diagnostics


def _reading(snapshot: Snapshot) -> JointReading:
    assert snapshot.reading is not None
    return snapshot.reading


def _run(wall: str, u: float, v: float, **kw: object) -> dict[str, object]:
    return run_scenario(Scenario(wall=wall, u_m=u, v_m=v, settle_s=2.0, **kw))  # type: ignore[arg-type]


def test_a_pd_stops_outside_the_margin_and_pid_reaches_it() -> None:
    """Figures 6–7: friction stalls the PD; the integral action gets it in."""
    for wall, u, v in PD_STALLS:
        pd = _run(wall, u, v, mode="seed", integral=False, duration_s=20.0)
        pid = _run(wall, u, v, mode="seed", integral=True, duration_s=40.0)
        assert not pd["reached"], (wall, u, v)
        assert pd["final_position_error_m"] > 0.02  # type: ignore[operator]
        # The PD never leaves the approach; the loop then calls it a stall (issue 13).
        assert [s["stage"] for s in pd["stages"]] == ["approach", "stalled"]  # type: ignore[union-attr]
        assert pd["stalled"] is not None
        assert pid["reached"] and pid["latched"], (wall, u, v)
        assert "integrate" in [s["stage"] for s in pid["stages"]]  # type: ignore[union-attr]


@pytest.mark.parametrize(("wall", "u", "v"), [("inner_hull", 0.9, 0.75), ("shell", 2.0, 0.6)])
def test_b_without_gravity_compensation_later_or_never(wall: str, u: float, v: float) -> None:
    """Figures 12–13: without G(q) the arm sags and reaches the margin later or not at all."""
    with_g = _run(wall, u, v, mode="seed", duration_s=30.0)
    without = _run(wall, u, v, mode="seed", gravity=False, duration_s=30.0)
    assert with_g["reached"]
    t_with = with_g["time_to_margin_s"]
    t_without = without["time_to_margin_s"]
    assert t_without is None or t_without > t_with  # type: ignore[operator]


def test_c_magnet_pulls_onto_the_wall_error_grows_and_the_arm_stays_stable() -> None:
    """Figures 14–15: after the switch the magnet pulls the tool onto the wall; the
    'position error' grows (1 → 3 cm in the report) and the arm stays stable."""
    scenario = Scenario(wall="inner_hull", u_m=0.9, v_m=0.75, mode="seed", duration_s=40.0)
    tank, arm, target = build(scenario)
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    sim.open()
    loop = ControlLoop(sim, arm, gains_for("seed"), clock, 0.01, park_on_shutdown=False)
    loop.open_lockstep()
    loop.submit(SetTarget(target=target, setpoint_id="c"))
    log: list[Snapshot] = []
    loop.run_lockstep(40.0, on_tick=lambda rec: log.append(rec) or False)
    switch = next(i for i, r in enumerate(log) if r.stage is Stage.COMPLIANT)
    at_switch = _diag(log[switch]).position_error_m
    assert at_switch <= 0.02
    truth = sim.truth()
    assert truth.latched and truth.contact_wall == "inner_hull"
    after = [_diag(r).position_error_m for r in log[switch:]]
    assert max(after) > at_switch + 0.003  # the magnet pulled it away from the setpoint
    assert max(after) < 0.10  # but the small stroke (10 cm) still reaches the point
    assert np.linalg.norm(truth.p_tool_world_m - target.p_wall_world_m) < 0.10
    speeds = np.array([np.abs(_reading(r).dq_rad_s).max() for r in log[switch:]])
    tail = speeds[-200:]  # the last 2 s
    assert tail.max() < 0.02  # settled, no growing oscillation
    assert all(r.stage is Stage.COMPLIANT for r in log[switch:])  # latched


def test_d_seed_stalls_in_the_integral_conflict_and_improved_reaches() -> None:
    """Figures 10–11: the position and orientation integrals push joint 2 opposite ways
    and the error stays; the improved mode's joint-space integral has no such conflict."""
    wall, u, v, seed = "ceiling", 0.922, 0.635, 2002
    scenario = Scenario(wall=wall, u_m=u, v_m=v, mode="seed", seed=seed)
    tank, arm, target = build(scenario)
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=seed))
    sim.open()
    loop = ControlLoop(sim, arm, gains_for("seed"), clock, 0.01, park_on_shutdown=False)
    loop.open_lockstep()
    loop.submit(SetTarget(target=target, setpoint_id="d"))
    log: list[Snapshot] = []
    loop.run_lockstep(30.0, on_tick=lambda rec: log.append(rec) or False)
    integrating = [
        r.diagnostics for r in log if r.diagnostics is not None and r.stage is Stage.INTEGRATE
    ]
    assert integrating and not any(
        r.diagnostics is not None and r.diagnostics.within_margin for r in log
    )
    late = integrating[len(integrating) // 2 :]
    opposed = [d.tau_integral_position_nm[1] * d.tau_integral_orientation_nm[1] < 0 for d in late]
    assert all(opposed)  # joint 2: position part and orientation part fight
    assert late[-1].position_error_m > 0.02

    improved = _run(wall, u, v, mode="improved", seed=seed, duration_s=15.0)
    assert improved["reached"] and improved["latched"]


def test_campaign_improved_beats_seed() -> None:
    seed_run = run_campaign(5, 3, mode="seed", duration_s=30.0)
    improved = run_campaign(5, 3, mode="improved", duration_s=30.0)
    # Reached without a link hitting anything: the avoiding console refuses a setpoint
    # that only a collision reaches, which the report's controller would drive into.
    assert improved["clean_fraction"] >= seed_run["clean_fraction"]
    assert improved["median_time_to_margin_s"] < seed_run["median_time_to_margin_s"]
    assert improved["runs_with_overload"] == 0
    # The same setpoints, less those refused as reachable only through a collision; and
    # no link hits anything on the way to the others.
    kept = [r["target"] for r in improved["runs"]]
    assert len(kept) + improved["rejected"] == len(seed_run["runs"])
    assert all(t in [r["target"] for r in seed_run["runs"]] for t in kept)
    assert improved["runs_with_collision"] == 0


def test_a_new_setpoint_while_latched_makes_no_torque_jump() -> None:
    scenario = Scenario(wall="inner_hull", u_m=0.9, v_m=0.75)
    tank, arm, target = build(scenario)
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=0))
    sim.open()
    loop = ControlLoop(sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False)
    loop.open_lockstep()
    loop.submit(SetTarget(target=target, setpoint_id="first"))
    loop.run_lockstep(8.0)
    snapshot = loop.tick_once()
    assert snapshot.stage is Stage.COMPLIANT and snapshot.diagnostics is not None
    before = snapshot.diagnostics.tau_total_nm
    # The part of the weight the wall carried while latched (load sharing) comes back to
    # the joints in the tick the magnet lets go: that step matches the load's own step.
    shared = snapshot.diagnostics.tau_load_share_nm
    clock.sleep_until(clock.now() + 0.01)
    _, _, other = build(Scenario(wall="inner_hull", u_m=0.7, v_m=0.6))
    loop.submit(SetTarget(target=other, setpoint_id="second"))
    after = loop.tick_once()
    assert after.diagnostics is not None
    assert after.diagnostics.stage is Stage.APPROACH and not after.magnet_on
    assert np.abs(after.diagnostics.tau_total_nm - before + shared).max() < 0.5  # [N·m]


def test_simulate_cli_json_and_bad_input() -> None:
    out = subprocess.run(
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
            "--duration",
            "10",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    summary = json.loads(out.stdout)
    for key in (
        "reached",
        "time_to_margin_s",
        "final_position_error_m",
        "final_orientation_error_deg",
        "latched",
        "position_error_after_latch_m",
        "stages",
        "max_abs_torque_nm",
        "faults",
        "collisions",
    ):
        assert key in summary
    assert summary["reached"] and summary["stages"][0]["stage"] == "approach"
    for args, message in [
        (["--wall", "inner_hull", "--at", "9,0.5"], "outside wall"),
        (["--wall", "attic", "--at", "1,1"], "unknown wall"),
        (["--target", "1.0,0.6,0.7"], "not on a wall"),
        (["--wall", "ceiling", "--at", "0.1,2.9"], "out of reach"),
    ]:
        bad = subprocess.run(
            [sys.executable, "-m", "server.cli", "simulate", *args], capture_output=True, text=True
        )
        assert bad.returncode == 2, (args, bad.stderr)
        assert message in bad.stderr
