"""The report's findings (a)–(d), measured over a population of simulated arms.

One rule for the test that asserts them (``tests/server/test_findings_population.py``)
and the benchmark that prints them (``bench/findings_population.py``); the rule and the
test's thresholds were fixed before the first run.

* **Points**: the campaign's reachable draw (:func:`server.campaign.draw_points`:
  uniform over the walls, kept when the console's IK reaches it from the park pose) of
  :data:`POINTS` points with seed :data:`DRAW_SEED`, the same for every configuration.
* **Arms**: the simulated arms of seeds ``0 .. ARMS-1`` (friction, masses and offsets
  drawn per arm), every point on every arm.
* **Budget**: :data:`BUDGET_S` of simulated time for every configuration.
* **Rate**: each mode's own (:func:`controller.impedance.default_rate_hz`): the seed
  mode at the report's 16 Hz, the improved mode at 100 Hz.

The findings, from the report's figures:

* (a) 6–7: with friction the PD stops outside the 2 cm margin; the PID gets in.
* (b) 12–13: without gravity compensation the arm gets there later or never, and less
  smoothly ("much faster and smoother" with it).
* (c) 14–15: after the switch to the compliant stage the magnet pulls the tool onto the
  wall and the position error grows (from about 1 to about 3 cm in the report).
* (d) 10–11: the seed mode's position and orientation integrals push joint 2 opposite
  ways and the error stays; the improved mode's joint-space integral has no such
  conflict.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from server.campaign import run_campaign

POINTS = 4
DRAW_SEED = 2021
ARMS = 5
BUDGET_S = 40.0

#: The configurations a population runs, as :func:`server.campaign.run_campaign` options.
CONFIGURATIONS: dict[str, dict[str, Any]] = {
    "pd": {"mode": "seed", "integral": False},
    "pid": {"mode": "seed"},
    "pid_no_g": {"mode": "seed", "gravity": False},
    "improved": {"mode": "improved"},
}

TaskKey = tuple[str, float, float, int]


def run_population(*, jobs: int = 2, rate_hz: float | None = None) -> dict[str, dict[str, Any]]:
    """Every configuration over the population: ``{name: campaign summary}``.
    ``rate_hz``: one rate for all (``None``: each mode's own)."""
    return {
        name: run_campaign(
            POINTS,
            DRAW_SEED,
            arms=ARMS,
            duration_s=BUDGET_S,
            jobs=jobs,
            rate_hz=rate_hz,
            **options,
        )
        for name, options in CONFIGURATIONS.items()
    }


def by_task(summary: dict[str, Any]) -> dict[TaskKey, dict[str, Any]]:
    """A campaign's runs by (wall, u, v, arm seed)."""
    return {
        (r["target"]["wall"], r["target"]["u_m"], r["target"]["v_m"], r["seed"]): r
        for r in summary["runs"]
    }


def _fraction(flags: list[bool]) -> float | None:
    return None if not flags else round(sum(flags) / len(flags), 3)


def _median(values: list[float]) -> float | None:
    return None if not values else round(float(np.median(values)), 4)


def figures(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """What the population shows, finding by finding (JSON-able; an infinite time ratio,
    a run that never got in, is ``None`` in the list and counts as the largest)."""
    pd, pid, no_g, improved = (runs[k] for k in ("pd", "pid", "pid_no_g", "improved"))
    with_g, without = by_task(pid), by_task(no_g)
    pairs = [(with_g[k], without[k]) for k in with_g if with_g[k]["reached"]]
    ratios = [
        math.inf if w["time_to_margin_s"] is None else w["time_to_margin_s"] / g["time_to_margin_s"]
        for g, w in pairs
    ]
    latched = [r for r in pid["runs"] if r["latched"]]
    at_switch = [r["position_error_at_switch_m"] for r in latched]
    after = [r["max_position_error_after_switch_m"] for r in latched]
    final = [r["final_position_error_m"] for r in latched]
    better = by_task(improved)
    stuck = [k for k, r in with_g.items() if not r["reached"]]
    return {
        "population": {
            "points": POINTS,
            "draw_seed": DRAW_SEED,
            "arms": ARMS,
            "budget_s": BUDGET_S,
            "runs_per_configuration": {k: s["runs_total"] for k, s in runs.items()},
            "rate_hz": {k: s["rate_hz"] for k, s in runs.items()},
            "refused": {k: s["rejected"] for k, s in runs.items()},
            "failed": {k: s["failed"] for k, s in runs.items()},
        },
        "a": {
            "pd_stops_outside_fraction": _fraction([not r["reached"] for r in pd["runs"]]),
            "pd_stopped_error_m": sorted(
                round(r["final_position_error_m"], 4) for r in pd["runs"] if not r["reached"]
            ),
            "pid_reached_fraction": _fraction([bool(r["reached"]) for r in pid["runs"]]),
            "pid_median_time_to_margin_s": pid["median_time_to_margin_s"],
            # Where the PID does not get in, why (the loop's verdict), and per point.
            "pid_misses_by_cause": _causes([r for r in pid["runs"] if not r["reached"]]),
            "pid_reached_by_point": _per_point(pid["runs"]),
            "pd_reached_by_point": _per_point(pd["runs"]),
            "pd_median_time_to_margin_s": pd["median_time_to_margin_s"],
        },
        "b": {
            "pairs": len(pairs),
            "no_g_later_or_never_fraction": _fraction(
                [
                    w["time_to_margin_s"] is None or w["time_to_margin_s"] > g["time_to_margin_s"]
                    for g, w in pairs
                ]
            ),
            "no_g_never_fraction": _fraction([w["time_to_margin_s"] is None for _, w in pairs]),
            "time_ratio_median": None if not ratios else _finite(float(np.median(ratios))),
            "time_ratios": sorted(
                (_finite(x) for x in ratios), key=lambda x: math.inf if x is None else x
            ),
            "g_smoother_fraction": _fraction(
                [g["error_rise_to_switch_m"] < w["error_rise_to_switch_m"] for g, w in pairs]
            ),
            "error_rise_median_with_g_m": _median([g["error_rise_to_switch_m"] for g, _ in pairs]),
            "error_rise_median_without_g_m": _median(
                [w["error_rise_to_switch_m"] for _, w in pairs]
            ),
        },
        "c": {
            "latched_runs": len(latched),
            "error_at_switch_median_m": _median(at_switch),
            "max_error_after_switch_median_m": _median(after),
            "final_error_median_m": _median(final),
            "growth_median_m": _median([b - a for a, b in zip(at_switch, after, strict=True)]),
            "max_error_after_switch_range_m": None
            if not after
            else [round(min(after), 4), round(max(after), 4)],
        },
        "d": {
            "improved_reached_fraction": _fraction([bool(r["reached"]) for r in improved["runs"]]),
            "improved_refused": improved["rejected"],
            "seed_pid_stuck": len(stuck),
            "seed_pid_stuck_j2_opposed_late": [
                with_g[k]["j2_integral_opposed_late"] for k in stuck
            ],
            "improved_reached_where_seed_stuck": _fraction(
                [bool(better[k]["reached"]) for k in stuck if k in better]
            ),
            "improved_median_time_to_margin_s": improved["median_time_to_margin_s"],
        },
    }


def _causes(runs: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in runs:
        cause = "no verdict in the budget" if r["stalled"] is None else r["stalled"]["cause"]
        out[cause] = out.get(cause, 0) + 1
    return dict(sorted(out.items()))


def _per_point(runs: list[dict[str, Any]]) -> dict[str, float]:
    """Reached fraction over the arms, per point (``wall u,v``)."""
    points: dict[str, list[bool]] = {}
    for r in runs:
        t = r["target"]
        points.setdefault(f"{t['wall']} {t['u_m']:.3f},{t['v_m']:.3f}", []).append(r["reached"])
    return {k: round(sum(v) / len(v), 3) for k, v in sorted(points.items())}


def _finite(x: float) -> float | None:
    return round(x, 3) if math.isfinite(x) else None
