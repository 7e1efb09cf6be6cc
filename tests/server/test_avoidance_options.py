"""The avoidance/redundancy options at the console's edges: settings, the command line
(simulate, campaign --compare) and the summaries they print."""

from __future__ import annotations

import json

import pytest

from server.cli import main
from server.settings import Settings


def test_settings_choose_the_options(monkeypatch: pytest.MonkeyPatch) -> None:
    default = Settings().controller_gains()
    assert default.mode == "improved" and default.load_sharing_enabled
    assert default.avoidance_enabled and not default.redundancy_enabled
    chosen = Settings(avoidance=False, redundancy=True, load_sharing=False).controller_gains()
    assert not chosen.avoidance_enabled and chosen.redundancy_enabled
    assert not chosen.load_sharing_enabled
    monkeypatch.setenv("ROBOSHIP_AVOIDANCE", "true")
    monkeypatch.setenv("ROBOSHIP_MODE", "seed")
    from_env = Settings.load().controller_gains()
    assert from_env.mode == "seed" and from_env.avoidance_enabled
    assert not from_env.load_sharing_enabled  # seed's default


def test_simulate_cli_takes_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["simulate", "--wall", "inner_hull", "--at", "0.9,0.75", "--duration", "8"]
    assert main([*argv, "--json", "--avoidance", "--no-load-sharing", "--settle", "0.5"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["avoidance"] and not summary["load_sharing"] and not summary["redundancy"]
    assert summary["reached"] and summary["collisions"] == []
    assert summary["min_clearance_m"] is not None and summary["min_clearance_m"] > 0.0
    assert len(summary["mean_abs_torque_nm"]) == 6
    assert main([*argv, "--settle", "0.5"]) == 0
    text = capsys.readouterr().out
    assert "options: avoidance, load_sharing" in text


def test_simulate_refuses_a_setpoint_reachable_only_through_a_collision(
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["simulate", "--wall", "floor", "--at", "1.13,0.38", "--duration", "1"]
    # The planner tries every IK branch of the point and names the pair of the best one.
    assert main([*argv, "--avoidance"]) == 2
    err = capsys.readouterr().err
    assert "every branch collides" in err and "robot_body" in err
    # Without it, the poses the target check tries.
    assert main([*argv, "--avoidance", "--no-planner"]) == 2
    assert "only through a collision" in capsys.readouterr().err


def test_campaign_compares_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["campaign", "--n", "1", "--seed", "4", "--duration", "8", "--compare"]) == 0
    text = capsys.readouterr().out
    for name in ("plain", "avoidance", "redundancy", "load_sharing", "all"):
        assert f"\n{name} " in text
    assert "J2 overheat" in text and "collisions" in text


def test_campaign_rejects_a_negative_dwell(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["campaign", "--n", "1", "--dwell", "-1"]) == 2
    assert "--dwell" in capsys.readouterr().err
