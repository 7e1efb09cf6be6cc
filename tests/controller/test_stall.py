"""The stall detector as a pure function, on synthetic diagnostics sequences.

Plateaus give a verdict with the cause that was seen; a creep, an integral still winding
up, a reset, the compliant stage or the margin give none.
"""

from __future__ import annotations

import math
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest

from controller.impedance import (
    Diagnostics,
    Stage,
    Transition,
    gains_for,
    improved_gains,
    seed_gains,
)
from controller.stall import (
    StallCause,
    StallConfig,
    StallMemory,
    StallVerdict,
    integral_clamped,
    reset,
    stall_step,
)

Q_MIN = np.array([-2.967, -1.745, -2.618, -2.967, -2.007, -2.618])
Q_MAX = -Q_MIN
TAU_MAX = np.array([6.3, 12.6, 6.3, 6.3, 6.3, 2.1])
Q_FREE = np.array([0.0, 0.9, -0.5, 0.3, 1.0, 0.3])  # far from every limit
DT = 0.01
CONFIG = StallConfig()


def diag(
    *,
    stage: Stage = Stage.APPROACH,
    pe: float = 0.10,
    oe: float = 0.20,
    spring: Iterable[float] = (0.0, 2.0, 0.5, 0.0, 0.2, 0.0),
    integral: Iterable[float] = (0.0,) * 6,
    avoid: Iterable[float] = (0.0,) * 6,
    total: Iterable[float] | None = None,
    saturated: Iterable[bool] = (False,) * 6,
    pairs: tuple[str, ...] = (),
    within: bool = False,
    transition: Transition | None = None,
    waypoint: tuple[int, int] = (0, 0),
) -> Diagnostics:
    z = np.zeros(6)
    tau_total = np.array(total if total is not None else spring, dtype=np.float64)
    return Diagnostics(
        stage=stage,
        transition=transition,
        position_error_m=pe,
        orientation_error_rad=oe,
        e_p_world_m=np.array([pe, 0.0, 0.0]),
        tau_spring_nm=np.array(spring, dtype=np.float64),
        tau_damping_nm=z,
        tau_gravity_nm=z,
        tau_integral_nm=np.array(integral, dtype=np.float64),
        tau_integral_position_nm=z,
        tau_integral_orientation_nm=z,
        tau_constant_nm=z,
        tau_total_nm=tau_total,
        saturated=np.array(saturated, dtype=bool),
        within_margin=within,
        ramp_done=True,
        p_ee_world_m=np.zeros(3),
        R_world_ee=np.eye(3),
        tau_avoidance_nm=np.array(avoid, dtype=np.float64),
        active_pairs=pairs,
        waypoint_index=waypoint[0],
        waypoint_count=waypoint[1],
    )


Frame = Callable[[float], Diagnostics]


def run(
    frame: Frame,
    duration_s: float,
    *,
    t0: float = 0.0,
    memory: StallMemory | None = None,
    q: Callable[[float], np.ndarray] = lambda t: Q_FREE,
    clamped: Callable[[float], tuple[str, ...] | None] = lambda t: None,
    config: StallConfig = CONFIG,
) -> tuple[StallMemory, list[StallVerdict]]:
    """Feed ``frame(t)`` every 10 ms; return the last memory and every verdict."""
    m = StallMemory() if memory is None else memory
    verdicts: list[StallVerdict] = []
    for k in range(round(duration_s / DT)):
        t = t0 + k * DT
        m, v = stall_step(
            config, m, t, frame(t), q(t), Q_MIN, Q_MAX, TAU_MAX, integral_clamped=clamped(t)
        )
        if v is not None:
            verdicts.append(v)
    return m, verdicts


def approach_then_plateau(t_plateau: float, pe_end: float, oe_end: float, **kw: object) -> Frame:
    """The error falls linearly to (pe_end, oe_end) at ``t_plateau`` and stays."""

    def frame(t: float) -> Diagnostics:
        k = min(t / t_plateau, 1.0)
        return diag(pe=0.5 + (pe_end - 0.5) * k, oe=1.0 + (oe_end - 1.0) * k, **kw)  # type: ignore[arg-type]

    return frame


# --- configuration ---------------------------------------------------------------------------


def test_config_defaults_are_valid_and_frozen() -> None:
    c = StallConfig()
    assert c.window_s == 4.0
    with pytest.raises(FrozenInstanceError):
        c.window_s = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "bad",
    [
        {"window_s": 0.0},
        {"window_s": math.nan},
        {"min_improvement_m": -0.001},
        {"min_improvement_rad": math.inf},
        {"min_improvement_fraction": 1.0},
        {"min_improvement_fraction": -0.1},
        {"min_integral_change_nm": 0.0},
        {"integral_patience_s": -1.0},
        {"limit_tolerance_rad": 0.0},
        {"limit_push_nm": -0.1},
        {"balance_fraction": 0.0},
        {"evidence_fraction": 0.0},
        {"evidence_fraction": 1.0},
    ],
)
def test_config_rejects_bad_values(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="StallConfig"):
        StallConfig(**bad)


def test_config_is_keyword_only() -> None:
    with pytest.raises(TypeError):
        StallConfig(4.0)  # type: ignore[call-arg]


# --- a plateau gives a verdict with its cause --------------------------------------------------


def test_plateau_without_evidence_is_unknown_one_window_after_the_last_improvement() -> None:
    m, verdicts = run(approach_then_plateau(3.0, 0.045, 0.03), 12.0)
    assert len(verdicts) == 1
    v = verdicts[0]
    assert v.cause is StallCause.UNKNOWN
    # The last counted improvement is at most a tick or so before the plateau; the verdict
    # exactly one window later.
    assert 2.8 <= v.t_last_improvement_s <= 3.0
    assert v.t_s == pytest.approx(v.t_last_improvement_s + CONFIG.window_s, abs=2 * DT)
    assert v.stalled_for_s == pytest.approx(CONFIG.window_s, abs=2 * DT)
    assert v.position_error_m == pytest.approx(0.045)
    assert v.orientation_error_rad == pytest.approx(0.03)
    assert "4.50 cm / 1.7° not improving for 4 s" in v.detail
    assert v.joint_index is None and v.pair is None
    assert m.verdict == v  # kept, and given once


def test_joint_at_its_upper_limit_pushed_further() -> None:
    q_stuck = Q_FREE.copy()
    q_stuck[1] = Q_MAX[1] + 0.02  # the simulator lets it overshoot its stop a little

    def q(t: float) -> np.ndarray:
        return q_stuck if t >= 2.0 else Q_FREE

    frame = approach_then_plateau(3.0, 0.176, 0.537, spring=(0.0, 7.6, 1.2, 0.0, -1.0, 0.0))
    _, verdicts = run(frame, 10.0, q=q)
    (v,) = verdicts
    assert v.cause is StallCause.JOINT_LIMIT
    assert v.joint_index == 1
    assert v.limit_value == pytest.approx(Q_MAX[1])
    assert v.joint_value == pytest.approx(Q_MAX[1] + 0.02)
    assert v.detail.startswith("J2 at its upper limit (+1.75 rad, now +1.77 rad)")
    assert "17.6 cm / 30.8° not improving for 4 s" in v.detail


def test_joint_at_its_lower_limit_pushed_further() -> None:
    q_stuck = Q_FREE.copy()
    q_stuck[4] = Q_MIN[4] + 0.01
    frame = approach_then_plateau(3.0, 0.08, 0.3, spring=(0.0, 1.0, 0.0, 0.0, -0.8, 0.0))
    _, (v,) = run(frame, 10.0, q=lambda t: q_stuck)
    assert v.cause is StallCause.JOINT_LIMIT
    assert v.joint_index == 4
    assert "J5 at its lower limit (-2.01 rad" in v.detail


def test_a_joint_at_its_limit_pulled_away_from_it_is_not_the_cause() -> None:
    q_stuck = Q_FREE.copy()
    q_stuck[1] = Q_MAX[1]
    frame = approach_then_plateau(3.0, 0.08, 0.3, spring=(0.0, -2.0, 0.5, 0.0, 0.0, 0.0))
    _, (v,) = run(frame, 10.0, q=lambda t: q_stuck)
    assert v.cause is StallCause.UNKNOWN


def test_saturated_torque() -> None:
    sat = (False, True, False, False, False, False)
    frame = approach_then_plateau(
        3.0, 0.06, 0.1, total=(0.0, -12.6, 1.0, 0.0, 0.0, 0.0), saturated=sat
    )
    _, (v,) = run(frame, 10.0)
    assert v.cause is StallCause.TORQUE_SATURATED
    assert v.joint_index == 1
    assert v.joint_value == pytest.approx(-12.6)
    assert v.limit_value == pytest.approx(12.6)
    assert v.detail.startswith("J2 torque saturated at -12.6 N·m (limit 12.6 N·m)")


def test_repulsion_balancing_the_spring_names_the_pair() -> None:
    spring = (-0.08, -0.77, 0.12, 0.07, -0.3, -0.06)
    avoid = (-0.03, 0.51, 0.25, -0.01, 0.12, 0.01)  # cancels ~65 % of the spring

    def frame(t: float) -> Diagnostics:
        pairs = ("link4/shell", "link5/shell", "ee/shell") if t >= 5.0 else ("ee/shell",)
        base = approach_then_plateau(3.0, 0.0208, 0.119, spring=spring, avoid=avoid)(t)
        return replace(base, active_pairs=pairs, stage=Stage.INTEGRATE if t > 2.0 else base.stage)

    _, (v,) = run(frame, 12.0)
    assert v.cause is StallCause.OBSTACLE_REPULSION
    assert v.pair == "ee/shell"  # active longest
    assert v.pairs == ("ee/shell", "link4/shell", "link5/shell")
    assert v.tau_avoidance_nm == pytest.approx(float(np.linalg.norm(avoid)))
    assert v.tau_spring_nm == pytest.approx(float(np.linalg.norm(spring)))
    assert v.detail.startswith(
        "repulsion from ee/shell (also link4/shell, link5/shell) balances the spring "
        "(0.58 against 0.84 N·m); error 2.08 cm / 6.8°"
    )


def test_a_weak_or_helping_repulsion_is_not_the_cause() -> None:
    spring = (0.0, 7.6, 1.2, 0.0, -1.0, 0.0)
    weak = (0.0, -0.5, 0.0, 0.0, 0.0, 0.0)  # cancels 6 % of the spring
    helping = (0.0, 3.0, 0.5, 0.0, 0.0, 0.0)  # pushes the same way
    for avoid in (weak, helping):
        frame = approach_then_plateau(3.0, 0.1, 0.3, spring=spring, avoid=avoid, pairs=("ee/x",))
        _, (v,) = run(frame, 10.0)
        assert v.cause is StallCause.UNKNOWN
        assert v.pairs == ("ee/x",) and v.pair is None


def test_integral_at_its_clamp_as_told_by_the_caller() -> None:
    tau_i = (0.2, 3.0, 0.4, 0.1, 0.1, 0.0)
    frame = approach_then_plateau(3.0, 0.03, 0.1, stage=Stage.INTEGRATE, integral=tau_i)
    _, (v,) = run(frame, 10.0, clamped=lambda t: ("J2",) if t >= 2.5 else ())
    assert v.cause is StallCause.INTEGRAL_CLAMP
    assert v.integral_components == ("J2",)
    assert v.detail.startswith("the integral action is at its clamp on J2")


def test_integral_stopped_while_non_zero_counts_as_clamped_when_not_told() -> None:
    frame = approach_then_plateau(
        3.0, 0.03, 0.1, stage=Stage.INTEGRATE, integral=(0.0, 3.0, 0.0, 0.0, 0.0, 0.0)
    )
    _, (v,) = run(frame, 10.0)
    assert v.cause is StallCause.INTEGRAL_CLAMP
    assert v.integral_components == ()
    # Told that nothing is clamped, the same sequence is unknown.
    _, (v,) = run(frame, 10.0, clamped=lambda t: ())
    assert v.cause is StallCause.UNKNOWN


def test_the_causes_are_checked_in_order() -> None:
    """A joint at its limit explains a saturated torque and a stopped integral."""
    q_stuck = Q_FREE.copy()
    q_stuck[1] = Q_MAX[1]
    frame = approach_then_plateau(
        3.0,
        0.1,
        0.3,
        stage=Stage.INTEGRATE,
        spring=(0.0, 7.6, 0.0, 0.0, 0.0, 0.0),
        integral=(0.0, 3.0, 0.0, 0.0, 0.0, 0.0),
        saturated=(False, True, False, False, False, False),
    )
    _, (v,) = run(frame, 10.0, q=lambda t: q_stuck, clamped=lambda t: ("J2",))
    assert v.cause is StallCause.JOINT_LIMIT


# --- no verdict --------------------------------------------------------------------------------


def test_slow_steady_creep_is_not_a_stall() -> None:
    """2.5 mm/s from 10 cm to the margin (32 s): each window takes off more than 5 %."""
    _, verdicts = run(lambda t: diag(pe=0.10 - 0.0025 * t, oe=0.05), 32.0)
    assert verdicts == []


def test_a_drift_too_slow_to_reach_the_margin_soon_is_a_stall() -> None:
    """0.5 mm/s at 17 cm (5 min to the margin): less than 5 % of the error per window."""
    _, verdicts = run(lambda t: diag(pe=0.17 - 0.0005 * t, oe=0.5), 20.0)
    assert len(verdicts) == 1
    assert verdicts[0].t_s == pytest.approx(CONFIG.window_s, abs=2 * DT)


def test_jitter_on_a_plateau_does_not_count_as_improvement() -> None:
    def frame(t: float) -> Diagnostics:
        wobble = 0.003 * math.sin(2 * math.pi * 1.3 * t)
        return diag(pe=0.05 + wobble, oe=0.2 + 0.01 * math.cos(2 * math.pi * 0.7 * t))

    _, verdicts = run(frame, 8.0)
    assert len(verdicts) == 1
    assert verdicts[0].t_s <= CONFIG.window_s + 1.0


def test_stick_slip_creep_won_by_the_integral_is_not_a_stall() -> None:
    """The report's PID creep: the error sticks for 6 s at a time (longer than the window)
    while the integral winds up, then slips 4 mm: from 4.5 cm toward the margin."""

    def frame(t: float) -> Diagnostics:
        phase = int(t // 7.0)
        pe = 0.045 - 0.004 * phase - 0.004 * min((t % 7.0) - 6.0, 1.0) * ((t % 7.0) > 6.0)
        integral = (0.0, 0.03 * (t % 7.0), 0.01 * (t % 7.0), 0.0, 0.0, 0.0)
        return diag(stage=Stage.INTEGRATE, pe=pe, oe=0.004, integral=integral)

    _, verdicts = run(frame, 42.0, clamped=lambda t: ())
    assert verdicts == []


def test_a_growing_integral_postpones_the_verdict_only_so_long() -> None:
    """An integral that keeps winding against a wall that does not give: the verdict comes
    ``integral_patience_s`` after the window."""

    def frame(t: float) -> Diagnostics:
        return diag(
            stage=Stage.INTEGRATE, pe=0.03, oe=0.1, integral=(0.0, 0.02 * t, 0.0, 0.0, 0.0, 0.0)
        )

    _, verdicts = run(frame, 30.0, clamped=lambda t: ())
    (v,) = verdicts
    assert v.t_s == pytest.approx(CONFIG.window_s + CONFIG.integral_patience_s, abs=2 * DT)
    assert v.cause is StallCause.UNKNOWN


def test_reset_starts_the_window_again() -> None:
    frame = approach_then_plateau(1.0, 0.05, 0.2)
    m, verdicts = run(frame, 4.5)  # plateau since 1 s: 3.5 s, no verdict yet
    assert verdicts == [] and m.active
    m, verdicts = run(frame, 3.9, t0=4.5, memory=reset())
    assert verdicts == []
    _, verdicts = run(frame, 0.5, t0=8.4, memory=m)
    assert len(verdicts) == 1 and verdicts[0].t_s == pytest.approx(8.5, abs=2 * DT)


def test_a_new_setpoint_transition_resets_even_after_a_verdict() -> None:
    frame = approach_then_plateau(1.0, 0.05, 0.2)
    m, (v,) = run(frame, 6.0)
    assert m.verdict == v
    # No second verdict on the same setpoint.
    m, verdicts = run(frame, 10.0, t0=6.0, memory=m)
    assert verdicts == [] and m.verdict == v
    new = Transition(stage=Stage.APPROACH, t_s=16.0, reason="new setpoint on shell")
    m, _ = stall_step(CONFIG, m, 16.0, diag(pe=0.05, transition=new), Q_FREE, Q_MIN, Q_MAX, TAU_MAX)
    assert m.verdict is None and m.active
    _, verdicts = run(frame, 4.5, t0=16.01, memory=m)
    assert len(verdicts) == 1 and verdicts[0].t_s == pytest.approx(20.0, abs=2 * DT)


@pytest.mark.parametrize(
    "quiet",
    [
        {"stage": Stage.COMPLIANT},
        {"stage": Stage.HOLD},
        {"within": True},  # e.g. after an operator release: inside the margin, no latch
        {"waypoint": (1, 3)},  # on the way to an intermediate setpoint
    ],
)
def test_never_judged_outside_the_final_approach(quiet: dict[str, object]) -> None:
    _, verdicts = run(lambda t: diag(pe=0.05, oe=0.2, **quiet), 20.0)  # type: ignore[arg-type]
    assert verdicts == []


def test_leaving_the_judged_stages_ends_the_stall_period() -> None:
    """Heading for a waypoint for a while, then the final leg: judged from its start."""

    def frame(t: float) -> Diagnostics:
        return diag(pe=0.3, oe=0.4, waypoint=(0, 1) if t < 3.0 else (1, 1))

    _, (v,) = run(frame, 10.0)
    assert v.t_s == pytest.approx(3.0 + CONFIG.window_s, abs=2 * DT)


def test_pure_inputs_untouched_and_repeatable() -> None:
    d = diag(pe=0.05, oe=0.2, integral=(0.0, 1.0, 0.0, 0.0, 0.0, 0.0))
    q = Q_FREE.copy()
    m0, _ = stall_step(CONFIG, StallMemory(), 0.0, d, q, Q_MIN, Q_MAX, TAU_MAX)
    a = stall_step(CONFIG, m0, 0.01, d, q, Q_MIN, Q_MAX, TAU_MAX)
    b = stall_step(CONFIG, m0, 0.01, d, q, Q_MIN, Q_MAX, TAU_MAX)
    assert a == b
    assert np.array_equal(q, Q_FREE) and m0.last_t_s == 0.0
    with pytest.raises(FrozenInstanceError):
        m0.best_position_m = 0.0  # type: ignore[misc]


def test_verdict_to_dict() -> None:
    _, (v,) = run(approach_then_plateau(1.0, 0.0208, 0.119), 6.0)
    out = v.to_dict()
    assert out["cause"] == "unknown"
    assert out["position_error_m"] == 0.0208
    assert out["orientation_error_deg"] == pytest.approx(6.82, abs=0.01)
    assert set(out) >= {"t_s", "cause", "detail", "joint", "pair"}


# --- integral_clamped ----------------------------------------------------------------------------


def test_integral_clamped_reads_the_controller_memory() -> None:
    from controller.impedance import Memory

    def memory(integral: np.ndarray) -> Memory:
        import pinocchio as pin

        return Memory(
            stage=Stage.INTEGRATE,
            target=None,
            t_stage_s=0.0,
            integral=integral,
            constant_nm=np.zeros(6),
            fade_nm=np.zeros(6),
            fade_start_s=0.0,
            steady_since_s=None,
            last_t_s=0.0,
            last_errors=(0.0, 0.0),
            p_virtual_m=np.zeros(3),
            y_virtual=np.array([0.0, 1.0, 0.0]),
            hold_pose=pin.SE3.Identity(),
        )

    g = improved_gains()  # joint space: limit / gain = (0.5, 0.5, 0.5, 0.667, 0.667, 1.0)
    limit = g.integral_limit / g.free.integral
    xi = np.zeros(6)
    assert integral_clamped(g, memory(xi)) == ()
    xi[1], xi[4] = limit[1], -limit[4]
    assert integral_clamped(g, memory(xi)) == ("J2", "J5")
    s = seed_gains()  # task space: (x, y, z, rx, ry, rz)
    xi = np.zeros(6)
    xi[0] = s.integral_limit[0] / s.free.integral[0]
    assert integral_clamped(s, memory(xi)) == ("x",)
    pd = gains_for("seed", integral=False)
    assert integral_clamped(pd, memory(np.zeros(6))) == ()


def test_import_pulls_no_hardware_server_nor_numba() -> None:
    code = (
        "import sys, controller.stall; "
        "bad = [m for m in ('numba', 'hardware', 'server') if m in sys.modules]; "
        "sys.exit(1 if bad else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_a_tick_is_cheap() -> None:
    """The detector runs in the 10 ms control tick next to a ~100 µs controller step."""
    d = diag(
        stage=Stage.INTEGRATE,
        pe=0.05,
        integral=(0.0, 1.0, 0.0, 0.0, 0.0, 0.0),
        pairs=("link4/shell", "ee/shell"),
        avoid=(0.0, -0.5, 0.0, 0.0, 0.0, 0.0),
    )
    m, _ = stall_step(CONFIG, StallMemory(), 0.0, d, Q_FREE, Q_MIN, Q_MAX, TAU_MAX)
    samples = []
    for k in range(1, 301):
        t0 = time.perf_counter()
        m, _ = stall_step(
            CONFIG, m, k * 0.001, d, Q_FREE, Q_MIN, Q_MAX, TAU_MAX, integral_clamped=()
        )
        samples.append(time.perf_counter() - t0)
    median = statistics.median(samples)
    print(f"stall_step: median {median * 1e6:.1f} us")
    assert median < 1e-3
