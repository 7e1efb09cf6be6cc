"""controller.path: JointPath's interpolation, reversal and joining; Plan's summary."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.path import GoalConfiguration, JointPath, Plan, path_length_rad


def _path(n: int = 5, seed: int = 0) -> JointPath:
    rng = np.random.default_rng(seed)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 0.5, n - 1))])
    return JointPath(t_s=t, q_rad=rng.uniform(-2, 2, (n, 6)), dq_rad_s=rng.uniform(-1, 1, (n, 6)))


def test_sample_hits_the_samples_and_interpolates_linearly() -> None:
    p = _path()
    for k in range(p.t_s.shape[0] - 1):  # (the last sample: zero speed, see below)
        q, dq = p.sample(float(p.t_s[k]))
        np.testing.assert_array_equal(q, p.q_rad[k])
        if k > 0:
            np.testing.assert_array_equal(dq, p.dq_rad_s[k])
    t = 0.3 * p.t_s[1] + 0.7 * p.t_s[2]
    q, dq = p.sample(float(t))
    np.testing.assert_allclose(q, 0.3 * p.q_rad[1] + 0.7 * p.q_rad[2])
    np.testing.assert_allclose(dq, 0.3 * p.dq_rad_s[1] + 0.7 * p.dq_rad_s[2])


def test_sample_is_clamped_with_zero_speed_outside_and_for_nan() -> None:
    p = _path()
    for t, k in ((-1.0, 0), (0.0, 0), (float("nan"), 0), (p.duration_s, -1), (1e9, -1)):
        q, dq = p.sample(t)
        np.testing.assert_array_equal(q, p.q_rad[k])
        np.testing.assert_array_equal(dq, np.zeros(6))
    # What sample returns is the caller's: not a view of the read-only path.
    q, _ = p.sample(-1.0)
    q[0] = 99.0
    assert p.q_rad[0, 0] != 99.0


def test_a_path_is_read_only_and_validated() -> None:
    p = _path()
    with pytest.raises(ValueError):
        p.q_rad[0, 0] = 1.0
    ok: dict[str, Any] = {
        "t_s": [0.0, 1.0],
        "q_rad": np.zeros((2, 6)),
        "dq_rad_s": np.zeros((2, 6)),
    }
    JointPath(**ok)
    for bad in (
        {"t_s": [0.5, 1.0]},  # does not start at 0
        {"t_s": [0.0, 0.0]},  # not strictly increasing
        {"q_rad": np.zeros((3, 6))},  # one row per time
        {"dq_rad_s": np.zeros((2, 5))},
        {"q_rad": np.full((2, 6), np.nan)},
        {"t_s": [], "q_rad": np.zeros((0, 6)), "dq_rad_s": np.zeros((0, 6))},
    ):
        with pytest.raises(ValueError):
            JointPath(**{**ok, **bad})


def test_hold_is_a_pose() -> None:
    q = np.arange(6.0)
    h = JointPath.hold(q)
    assert h.duration_s == 0.0
    for t in (-1.0, 0.0, 3.0):
        np.testing.assert_array_equal(h.sample(t)[0], q)
    np.testing.assert_array_equal(h.q_start_rad, h.q_end_rad)


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 12), st.integers(0, 10_000), st.floats(0.0, 1.0))
def test_reversed_runs_the_same_path_backwards(n: int, seed: int, frac: float) -> None:
    p = _path(n, seed)
    r = p.reversed()
    assert r.duration_s == pytest.approx(p.duration_s)
    np.testing.assert_array_equal(r.q_start_rad, p.q_end_rad)
    np.testing.assert_array_equal(r.q_end_rad, p.q_start_rad)
    t = frac * p.duration_s
    np.testing.assert_allclose(r.sample(t)[0], p.sample(p.duration_s - t)[0], atol=1e-9)
    if 1e-9 < t < p.duration_s - 1e-9:  # (at either end the speed is zero: clamped)
        np.testing.assert_allclose(r.sample(t)[1], -p.sample(p.duration_s - t)[1], atol=1e-9)
    rr = r.reversed()
    np.testing.assert_allclose(rr.t_s, p.t_s, atol=1e-12)
    np.testing.assert_array_equal(rr.q_rad, p.q_rad)
    np.testing.assert_array_equal(rr.dq_rad_s, p.dq_rad_s)


def test_then_joins_two_paths_end_to_start() -> None:
    a = _path(4, 1)
    b0 = _path(3, 2)
    b = JointPath(t_s=b0.t_s, q_rad=b0.q_rad - b0.q_rad[0] + a.q_end_rad, dq_rad_s=b0.dq_rad_s)
    ab = a.then(b)
    assert ab.duration_s == pytest.approx(a.duration_s + b.duration_s)
    assert ab.t_s.shape[0] == a.t_s.shape[0] + b.t_s.shape[0] - 1
    for t in np.linspace(0.0, a.duration_s, 7):
        np.testing.assert_allclose(ab.sample(float(t))[0], a.sample(float(t))[0])
    for t in np.linspace(0.0, b.duration_s, 7):
        np.testing.assert_allclose(ab.sample(a.duration_s + float(t))[0], b.sample(float(t))[0])
    np.testing.assert_array_equal(ab.q_end_rad, b.q_end_rad)
    with pytest.raises(ValueError, match="do not join"):
        a.then(b0)
    # A hold joined on changes nothing but nothing breaks.
    assert a.then(JointPath.hold(a.q_end_rad)).duration_s == a.duration_s


def test_nearest_time_and_length() -> None:
    q = np.zeros((3, 6))
    q[1, 0], q[2, 0] = 1.0, 3.0
    p = JointPath(t_s=np.array([0.0, 1.0, 2.0]), q_rad=q, dq_rad_s=np.zeros((3, 6)))
    assert p.nearest_time_s(np.array([0.9, 0, 0, 0, 0, 0])) == 1.0
    assert p.nearest_time_s(np.array([2.5, 0, 0, 0, 0, 0])) == 2.0
    assert path_length_rad(p) == pytest.approx(3.0)
    assert path_length_rad(JointPath.hold(np.zeros(6))) == 0.0


def test_plan_summary_is_json_ready() -> None:
    p = _path()
    goal = GoalConfiguration(
        q_rad=p.q_end_rad,
        branch="J1+ elbow-up",
        cost=1.0,
        clearance_m=0.05,
        limit_margin_rad=0.2,
        j2_gravity_nm=4.0,
        travel_rad=1.0,
    )
    plan = Plan(
        goal=goal,
        q_pre_rad=p.q_end_rad,
        pre_distance_m=0.1,
        transit=p,
        park=None,
        min_clearance_m=0.04,
        plan_time_s=0.2,
        estimated_time_s=p.duration_s + 0.4,
        tool_path_world_m=np.zeros((2, 3)),
    )
    s = plan.summary()
    assert s["planned"] is True and s["park_path"] is False and s["branch"] == "J1+ elbow-up"
    assert s["transit_duration_s"] == round(p.duration_s, 3)
    json.dumps(s)
