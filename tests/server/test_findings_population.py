"""The report's findings as statements over a population of simulated arms (issue 21).

The rule and the thresholds were fixed before the runs (commit "findings over a
population: the rule and the thresholds, fixed before running"); what the runs showed
is in ``docs/controller.md`` ("The findings, over a population").

* **Points**: the campaign's reachable draw (:func:`server.campaign.draw_points`: uniform
  over the walls, kept when the console's IK reaches it from the park pose) of
  ``POINTS`` points with seed ``DRAW_SEED``, the same for every configuration.
* **Arms**: the simulated arms of seeds ``0 .. ARMS-1`` (friction, masses and offsets
  drawn per arm), every point on every arm.
* **Budget**: ``BUDGET_S`` of simulated time for every configuration (the old tests
  gave PD 20 s and PID 40 s).
* **Rate**: the seed mode's own, the report's 16 Hz; the improved mode's 100 Hz.

The runs are one campaign per configuration (process pool, deterministic per task).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from server.campaign import run_campaign

POINTS = 4
DRAW_SEED = 2021
ARMS = 5
BUDGET_S = 40.0

# The thresholds, fixed before running.
#: (a) figures 6–7: the PD stops outside the margin on at least this fraction of runs...
PD_STALLS_AT_LEAST = 0.60
#: ...and the PID reaches the margin on at least this fraction.
PID_REACHES_AT_LEAST = 0.90
#: (b) figures 12–13: without G(q), later or never on at least this fraction of the runs
#: that reach with G(q)...
NO_G_LATER_AT_LEAST = 0.80
#: ...the median of (time without) / (time with) at least this ("much faster"; never
#: counts as infinitely later)...
NO_G_TIME_RATIO_AT_LEAST = 1.5
#: ...and "smoother": the error rises less on the way (sags, swings, overshoots; the sum
#: of the error's rises up to the switch) with G(q) on at least this fraction of pairs.
G_SMOOTHER_AT_LEAST = 0.70
#: (d) figures 10–11: where the seed mode's PID integrates and does not get in, joint 2's
#: position and orientation integral parts push opposite ways on at least this fraction
#: of the late integrate ticks (the second half)...
J2_CONFLICT_AT_LEAST = 0.80
#: ...and the improved mode reaches the margin on at least this fraction of runs.
IMPROVED_REACHES_AT_LEAST = 0.90


def _campaign(**options: Any) -> dict[str, Any]:
    return run_campaign(POINTS, DRAW_SEED, arms=ARMS, duration_s=BUDGET_S, jobs=2, **options)


@pytest.fixture(scope="module")
def runs() -> dict[str, dict[str, Any]]:
    return {
        "pd": _campaign(mode="seed", integral=False),
        "pid": _campaign(mode="seed"),
        "pid_no_g": _campaign(mode="seed", gravity=False),
        "improved": _campaign(mode="improved"),
    }


def _by_task(summary: dict[str, Any]) -> dict[tuple[Any, ...], dict[str, Any]]:
    return {
        (r["target"]["wall"], r["target"]["u_m"], r["target"]["v_m"], r["seed"]): r
        for r in summary["runs"]
    }


def _fraction(flags: list[bool]) -> float:
    assert flags, "no runs to count"
    return sum(flags) / len(flags)


def test_the_population_is_what_the_rule_says(runs: dict[str, dict[str, Any]]) -> None:
    seed_runs = [runs[k] for k in ("pd", "pid", "pid_no_g")]
    for summary in seed_runs:
        assert summary["rate_hz"] == 16.0 and summary["runs_total"] == POINTS * ARMS
        assert summary["rejected"] == 0 and summary["failed"] == 0
    assert runs["improved"]["rate_hz"] == 100.0
    tasks = [set(_by_task(s)) for s in seed_runs]
    assert tasks[0] == tasks[1] == tasks[2] and len(tasks[0]) == POINTS * ARMS


def test_a_the_pd_stops_outside_the_margin_and_the_pid_reaches_it(
    runs: dict[str, dict[str, Any]],
) -> None:
    pd = runs["pd"]["runs"]
    pid = runs["pid"]["runs"]
    assert _fraction([not r["reached"] for r in pd]) >= PD_STALLS_AT_LEAST
    assert _fraction([bool(r["reached"]) for r in pid]) >= PID_REACHES_AT_LEAST
    # Where the PD stops, it stops outside the 2 cm margin.
    assert all(r["final_position_error_m"] > 0.02 for r in pd if not r["reached"])


def test_b_without_gravity_compensation_later_or_never_and_less_smooth(
    runs: dict[str, dict[str, Any]],
) -> None:
    with_g, without = _by_task(runs["pid"]), _by_task(runs["pid_no_g"])
    pairs = [(with_g[k], without[k]) for k in with_g if with_g[k]["reached"]]
    later = [w["time_to_margin_s"] is None or w["time_to_margin_s"] > g["time_to_margin_s"]
             for g, w in pairs]  # fmt: skip
    assert _fraction(later) >= NO_G_LATER_AT_LEAST
    ratios = [
        math.inf if w["time_to_margin_s"] is None else w["time_to_margin_s"] / g["time_to_margin_s"]
        for g, w in pairs
    ]
    assert float(np.median(ratios)) >= NO_G_TIME_RATIO_AT_LEAST
    smoother = [g["error_rise_to_switch_m"] < w["error_rise_to_switch_m"] for g, w in pairs]
    assert _fraction(smoother) >= G_SMOOTHER_AT_LEAST


def test_c_after_the_switch_the_magnet_pulls_the_tool_off_the_setpoint(
    runs: dict[str, dict[str, Any]],
) -> None:
    latched = [r for r in runs["pid"]["runs"] if r["latched"]]
    assert latched
    at_switch = np.array([r["position_error_at_switch_m"] for r in latched])
    after = np.array([r["max_position_error_after_switch_m"] for r in latched])
    assert np.all(at_switch <= 0.02)
    # Measured (docs/controller.md): the report's 1 -> 3 cm, if the simulator shows it.
    assert np.median(after - at_switch) > 0.0
    assert np.all(after < 0.10)  # the small stroke (10 cm) still reaches the point


def test_d_the_improved_mode_reaches_where_the_seed_modes_integral_conflict_stops(
    runs: dict[str, dict[str, Any]],
) -> None:
    improved = runs["improved"]
    assert _fraction([bool(r["reached"]) for r in improved["runs"]]) >= IMPROVED_REACHES_AT_LEAST
    seed_pid = _by_task(runs["pid"])
    better = _by_task(improved)
    stuck = [k for k, r in seed_pid.items() if not r["reached"]]
    for k in stuck:
        opposed = seed_pid[k]["j2_integral_opposed_late"]
        assert opposed is None or opposed >= J2_CONFLICT_AT_LEAST, (k, opposed)
    # Where the seed mode's PID does not get in, the improved mode does.
    assert all(better[k]["reached"] for k in stuck if k in better)
