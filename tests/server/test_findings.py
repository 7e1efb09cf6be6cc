"""Seed against improved over a campaign, the torque on a new setpoint while latched, and
the ``simulate`` command (friction and model error on).

The report's findings (a)-(d) are statements over a population of simulated arms in
``tests/server/test_findings_population.py``; they were single seeds with hand-picked
setpoints here.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from controller.impedance import Stage, gains_for
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.campaign import run_campaign
from server.loop import ControlLoop, SetTarget
from server.simulate import Scenario, build, run_scenario


def _run(wall: str, u: float, v: float, **kw: object) -> dict[str, object]:
    return run_scenario(Scenario(wall=wall, u_m=u, v_m=v, settle_s=2.0, **kw))  # type: ignore[arg-type]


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
