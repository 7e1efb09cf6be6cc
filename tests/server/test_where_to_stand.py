"""Where to stand: a point out of reach from the carriage's stop is refused naming the
stop it can be reached from, then reached with ``--carriage auto`` (the real command line
in a subprocess); the console's setpoint route says the same."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.errors import InvalidTargetError
from controller.model import ArmModel
from controller.stand import StandFinder
from controller.tank import load_tank
from controller.target import unverified_wall_target

REPO = Path(__file__).resolve().parents[2]
#: On the inner hull, 1.3 m along from the default stop's base: out of its reach.
FAR = ("inner_hull", 2.2, 0.75)


def _roboship(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("ROBOSHIP_")}
    env["XDG_DATA_HOME"] = str(tmp_path / "xdg")
    env["PYTHONPATH"] = str(REPO)
    return subprocess.run(
        [sys.executable, "-m", "server.cli", *args],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )


def test_a_point_out_of_reach_is_refused_with_the_stop_named_then_reached_with_auto(
    tmp_path: Path,
) -> None:
    wall, u, v = FAR
    at = f"{u},{v}"
    refused = _roboship(tmp_path, "plan", "--wall", wall, "--at", at)
    assert refused.returncode == 2, refused.stderr
    named = re.search(r"reachable from carriage (\d+\.\d+) m", refused.stderr)
    assert named, refused.stderr
    stop_m = float(named.group(1))
    tank = load_tank()
    assert abs(stop_m - tank.carriage.position_m) > 0.3  # a real move
    # From the stop named, it plans.
    there = _roboship(tmp_path, "plan", "--wall", wall, "--at", at, "--carriage", str(stop_m))
    assert there.returncode == 0, there.stderr
    # With --carriage auto the simulator stands where it must and latches.
    run = _roboship(
        tmp_path, "simulate", "--wall", wall, "--at", at, "--carriage", "auto", "--json"
    )
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert summary["reached"] and summary["latched"], summary
    assert summary["latch_within_small_stroke"] and not summary["collisions"]
    chosen = re.search(r"carriage auto: (\d+\.\d+) m", run.stderr)
    assert chosen and abs(float(chosen.group(1)) - tank.carriage.position_m) > 0.3


def test_a_point_no_stop_reaches_is_refused_with_auto_too(tmp_path: Path) -> None:
    out = _roboship(tmp_path, "plan", "--wall", "floor", "--at", "1.5,0.02", "--carriage", "auto")
    assert out.returncode == 2 and "no carriage stop along the rail reaches it" in out.stderr


@pytest.mark.parametrize("bad", ["nowhere", "nan", "inf"])
def test_a_bad_carriage_is_a_usage_error(tmp_path: Path, bad: str) -> None:
    out = _roboship(tmp_path, "plan", "--wall", "inner_hull", "--at", "1,0.7", "--carriage", bad)
    assert out.returncode == 2 and "--carriage" in out.stderr


def test_the_stand_search_tries_only_stops_within_reach_nearest_first() -> None:
    tank = load_tank()
    finder = StandFinder(ArmModel.load(T_world_base=tank.T_world_base()), tank)
    stand = finder.find(*FAR, prefer_m=0.9)
    assert stand.carriage_m is not None and stand.target is not None and stand.target.plan
    assert list(stand.tried_m) == sorted(stand.tried_m, key=lambda s: abs(s - 0.9))
    reach = finder.within_reach(*FAR)
    assert set(stand.tried_m) <= set(reach) and 0.35 not in reach  # the far end: unseen


#: A point of ``campaign --n 100 --seed 1 --draw uniform``, 7.5 cm from the shell and
#: 24 cm below the ceiling, at the edge of the reach from the aft end of the travel:
#: ``wall_target``'s one IK judged it out of reach (1.0 cm and 3.6° short) or reachable
#: depending on the last bits of the base placement.
EDGE = ("aft_bulkhead", 0.0752615070849219, 1.1556829387509782)


def test_a_point_at_the_edge_of_the_reach_is_decided_by_the_goal_search() -> None:
    tank = load_tank()
    finder = StandFinder(ArmModel.load(T_world_base=tank.T_world_base()), tank)
    target = finder.goal_ok(0.35, *EDGE)
    assert target is not None
    # Its reachability evidence solves the task at that stop.
    arm = finder.stop(0.35).arm
    oMee = arm.forward(arm.create_data(), target.q_ik_rad)
    assert np.linalg.norm(oMee.translation - target.p_desired_world_m) < 1e-3
    assert float(oMee.rotation[:, 1] @ target.y_desired_world) > math.cos(math.radians(0.5))
    stand = finder.find(*EDGE)
    assert stand.carriage_m == 0.35 and stand.target is not None and stand.target.plan


def test_an_unverified_setpoint_is_validated_like_a_checked_one() -> None:
    tank = load_tank()
    target = unverified_wall_target(tank, *EDGE)
    assert np.all(np.isnan(target.q_ik_rad))
    np.testing.assert_allclose(
        target.p_desired_world_m, target.p_wall_world_m + 0.01 * target.normal_world
    )
    with pytest.raises(InvalidTargetError, match="opening"):
        unverified_wall_target(tank, "aft_bulkhead", 0.6, 0.5)
    with pytest.raises(InvalidTargetError):
        unverified_wall_target(tank, "aft_bulkhead", math.nan, 0.5)
