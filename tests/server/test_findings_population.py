"""The report's findings as statements over a population of simulated arms (issue 21).

The rule (:mod:`server.findings`: 4 reachable points of seed 2021 on the arms of seeds
0-4, 40 s for every configuration, each mode at its own rate) and the thresholds below
were fixed before the first run (commit d56952a); what the runs showed, and where it
falls short of a threshold, is in ``docs/controller.md`` ("The findings, over a
population"), from ``bench/findings_population.py``.
"""

from __future__ import annotations

from typing import Any

import pytest

from server.findings import ARMS, POINTS, by_task, figures, run_population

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


@pytest.fixture(scope="module")
def runs() -> dict[str, dict[str, Any]]:
    return run_population(jobs=2)


@pytest.fixture(scope="module")
def shown(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    return figures(runs)


def test_the_population_is_what_the_rule_says(runs: dict[str, dict[str, Any]]) -> None:
    seed_runs = [runs[k] for k in ("pd", "pid", "pid_no_g")]
    for summary in seed_runs:
        assert summary["rate_hz"] == 16.0 and summary["runs_total"] == POINTS * ARMS
        assert summary["rejected"] == 0 and summary["failed"] == 0
    assert runs["improved"]["rate_hz"] == 100.0 and runs["improved"]["failed"] == 0
    tasks = [set(by_task(s)) for s in seed_runs]
    assert tasks[0] == tasks[1] == tasks[2] and len(tasks[0]) == POINTS * ARMS


def test_a_the_pd_stops_outside_the_margin_and_the_pid_reaches_it(
    shown: dict[str, Any],
) -> None:
    a = shown["a"]
    assert a["pd_stops_outside_fraction"] >= PD_STALLS_AT_LEAST, a
    assert a["pid_reached_fraction"] >= PID_REACHES_AT_LEAST, a
    assert all(e > 0.02 for e in a["pd_stopped_error_m"])  # outside the 2 cm margin


def test_b_without_gravity_compensation_later_or_never_and_less_smooth(
    shown: dict[str, Any],
) -> None:
    b = shown["b"]
    assert b["pairs"] >= 0.9 * POINTS * ARMS  # the PID runs that got in (finding a)
    assert b["no_g_later_or_never_fraction"] >= NO_G_LATER_AT_LEAST, b
    ratio = b["time_ratio_median"]
    assert ratio is None or ratio >= NO_G_TIME_RATIO_AT_LEAST, b  # None: never, the median
    assert b["g_smoother_fraction"] >= G_SMOOTHER_AT_LEAST, b


def test_c_after_the_switch_the_magnet_pulls_the_tool_off_the_setpoint(
    shown: dict[str, Any],
) -> None:
    c = shown["c"]
    assert c["latched_runs"] >= 0.9 * POINTS * ARMS
    assert c["error_at_switch_median_m"] <= 0.02
    assert c["growth_median_m"] > 0.0, c  # the error grows after the switch
    assert c["max_error_after_switch_range_m"][1] < 0.10  # the small stroke still reaches


def test_d_the_improved_mode_reaches_where_the_seed_modes_integral_conflict_stops(
    shown: dict[str, Any],
) -> None:
    d = shown["d"]
    assert d["improved_reached_fraction"] >= IMPROVED_REACHES_AT_LEAST, d
    assert all(
        x is None or x >= J2_CONFLICT_AT_LEAST for x in d["seed_pid_stuck_j2_opposed_late"]
    ), d
    assert d["improved_reached_where_seed_stuck"] in (None, 1.0), d
