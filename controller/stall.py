"""Stall detection: a verdict, with its cause, for a setpoint the controller cannot reach.

A pure function, like :func:`controller.impedance.step`: :func:`stall_step` takes the
detector's tuning, its memory (an explicit frozen value), the time and what the controller
saw this tick, and returns the new memory and, on the one tick the stall is decided, a
:class:`StallVerdict`. No threads, no clock, no I/O.

What counts as a stall
----------------------
The detector judges only while a setpoint is pursued on its final leg: stage ``approach``
or ``integrate``, outside the 2 cm / 10° margin, not heading for an intermediate setpoint
(C.4; the waypoints have their own timeout), not in a planned transit. Anything else
(``hold``, ``compliant``, inside the margin, on the way to a waypoint) ends the current
stall period.

**A planned transit** (``Diagnostics.transit``: the virtual setpoint follows the target's
plan, :class:`controller.impedance.PathParams`) is judged by the path's own progress, not
by the error to the target (which may well grow on the way round an obstacle): the path's
clock ``τ`` (``Diagnostics.path_time_s``) stops when the tool cannot keep up, so a transit
whose clock has not advanced by ``transit_min_progress_s`` for ``transit_window_s`` is
stuck — a stall with ``phase == "transit"``, its cause named from the same evidence
(what held the tool back). The end of the transit starts a new period, judged as above.

* **Improvement** is a ratchet on the best errors since the stall period began: the
  position error improves when it drops below its best by more than
  ``max(min_improvement_m, min_improvement_fraction · best)``, the orientation error
  likewise with ``min_improvement_rad``. An improvement of either restarts the period.
  Jitter and oscillation cannot fake progress (the best only goes down), and the relative
  part asks a far-off error to shrink by a fixed fraction per window, so progress that
  counts reaches the margin in bounded time (not a slow drift that would take minutes).
* **The integral's progress.** In ``integrate`` the friction-limited creep of the report
  sticks for seconds while the integral winds up, then slips. So while the integral torque
  still moves (``‖τ_I − τ_I,mark‖ ≥ min_integral_change_nm`` within a window; the clamp and
  the anti-windup rules of :func:`controller.impedance.step` stop it when it cannot help:
  at its clamp, with the output saturated, or against the obstacle repulsion), the
  integral is still working and there is no verdict, for at most ``integral_patience_s``
  beyond the window without any error improvement.
* **Stall**: no improvement for ``window_s`` and the integral not moving for ``window_s``
  (or no improvement for ``window_s + integral_patience_s`` whatever the integral does).

The cause
---------
Named from what was seen over the stall period (since the last improvement), first match:

1. ``joint_limit``: a joint within ``limit_tolerance_rad`` of a limit (or past it) with the
   task torque (spring + integral) pushing it further, for at least ``evidence_fraction``
   of the period;
2. ``torque_saturated``: a joint's command clipped at its limit for that long;
3. ``obstacle_repulsion``: a pair of table C.1 active and the repulsion cancelling at least
   ``balance_fraction`` of the spring (``−τ_avoid·τ_spring / ‖τ_spring‖²``) for that long;
4. ``integral_clamp``: in ``integrate``, the integral at its anti-windup clamp (as told by
   the caller, see :func:`integral_clamped`; when not told: it stopped moving while
   non-zero) for that long;
5. ``unknown`` (friction, model error, a local minimum of the task).

Use: ``memory = StallMemory()`` on every new setpoint (a transition to ``approach`` in the
diagnostics also resets it); then each tick
``memory, verdict = stall_step(config, memory, t, diagnostics, q, q_min, q_max, tau_max,
integral_clamped=integral_clamped(gains, controller_memory))``. The verdict is returned
once; ``memory.verdict`` keeps it until the next reset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from controller.impedance import Diagnostics, Gains, Memory, Stage

FloatArray = npt.NDArray[np.float64]

_NQ = 6
_TASK_LABELS = ("x", "y", "z", "rx", "ry", "rz")
_JOINT_LABELS = tuple(f"J{j + 1}" for j in range(_NQ))


class StallCause(StrEnum):
    """Why the arm stopped short of its setpoint, as the API and the UI name it."""

    JOINT_LIMIT = "joint_limit"
    TORQUE_SATURATED = "torque_saturated"
    OBSTACLE_REPULSION = "obstacle_repulsion"
    INTEGRAL_CLAMP = "integral_clamp"
    UNKNOWN = "unknown"


@dataclass(frozen=True, kw_only=True)
class StallConfig:
    """Tuning of the stall detector (see the module docstring for the rules).

    Attributes:
        window_s: Time without improvement (and without integral progress) that makes a
            stall [s].
        min_improvement_m: Smallest drop of the position error below its best that counts
            as an improvement [m].
        min_improvement_rad: Same for the orientation error [rad].
        min_improvement_fraction: ... or this fraction of the best error, if larger [-].
        min_integral_change_nm: Change of the integral torque (vector norm) since the last
            mark that counts as the integral still working [N·m].
        integral_patience_s: Longest time beyond ``window_s`` a still-moving integral may
            postpone the verdict without any error improvement [s].
        limit_tolerance_rad: A joint this close to (or past) a limit is at it [rad].
        limit_push_nm: Smallest task torque (spring + integral) toward the limit that
            counts as pushing it further [N·m].
        balance_fraction: Share of the spring torque the repulsion must cancel to balance
            it [-].
        evidence_fraction: Share of the stall period a cause must be seen for [-].
        transit_window_s: Time a planned transit's clock may stand still (advance by less
            than ``transit_min_progress_s``) before it is a stall [s].
        transit_min_progress_s: Advance of the path's clock that counts as progress [s of
            path time].
    """

    window_s: float = 4.0
    min_improvement_m: float = 0.001
    min_improvement_rad: float = math.radians(0.5)
    min_improvement_fraction: float = 0.05
    min_integral_change_nm: float = 0.02
    integral_patience_s: float = 20.0
    limit_tolerance_rad: float = 0.03
    limit_push_nm: float = 0.05
    balance_fraction: float = 0.25
    evidence_fraction: float = 0.5
    transit_window_s: float = 4.0
    transit_min_progress_s: float = 0.1

    def __post_init__(self) -> None:
        for name in (
            "window_s",
            "min_improvement_m",
            "min_improvement_rad",
            "min_integral_change_nm",
            "limit_tolerance_rad",
            "balance_fraction",
            "transit_window_s",
            "transit_min_progress_s",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"StallConfig.{name} must be finite and > 0, got {value!r}")
        for name in ("integral_patience_s", "limit_push_nm"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"StallConfig.{name} must be finite and >= 0, got {value!r}")
        for name in ("min_improvement_fraction", "evidence_fraction"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 <= value < 1.0):
                raise ValueError(f"StallConfig.{name} must be in [0, 1), got {value!r}")
        if self.evidence_fraction <= 0.0:
            raise ValueError("StallConfig.evidence_fraction must be > 0")


@dataclass(frozen=True, kw_only=True)
class StallVerdict:
    """The detector's verdict on a setpoint.

    Attributes:
        t_s: When the stall was decided [s].
        cause: What holds the arm back.
        detail: One sentence for the operator, with the joint / pair and the numbers.
        position_error_m: Position error at the verdict [m].
        orientation_error_rad: Orientation error at the verdict [rad].
        stalled_for_s: Time since the last improvement [s].
        t_last_improvement_s: When the errors last improved [s].
        joint_index: Joint at its limit or saturated (0-based; ``J{joint_index + 1}``),
            else ``None``.
        joint_value: Its angle [rad] (``joint_limit``) or its clipped torque [N·m]
            (``torque_saturated``), else ``None``.
        limit_value: The limit it is at [rad] or the torque limit [N·m], else ``None``.
        pair: The obstacle pair active longest (``obstacle_repulsion``), e.g.
            ``"link4/shell"``, else ``None``.
        pairs: Every pair active during the stall, longest first.
        tau_avoidance_nm: Mean ‖τ_avoid‖ over the stall [N·m].
        tau_spring_nm: Mean ‖τ_spring‖ over the stall [N·m].
        integral_components: Integral components at their clamp (``integral_clamp``), e.g.
            ``("J2",)`` or ``("x", "rz")``; empty when unknown or not clamped.
        phase: ``"approach"`` (the error to the setpoint stopped improving) or
            ``"transit"`` (the planned path's clock stood still). Not in :meth:`to_dict`
            (the wire's ``StalledVerdict`` has no such field yet); the detail says it.
        path_progress: Fraction of the transit done at a transit stall, 0..1, else ``None``.
    """

    t_s: float
    cause: StallCause
    detail: str
    position_error_m: float
    orientation_error_rad: float
    stalled_for_s: float
    t_last_improvement_s: float
    joint_index: int | None = None
    joint_value: float | None = None
    limit_value: float | None = None
    pair: str | None = None
    pairs: tuple[str, ...] = ()
    tau_avoidance_nm: float = 0.0
    tau_spring_nm: float = 0.0
    integral_components: tuple[str, ...] = ()
    phase: str = "approach"
    path_progress: float | None = None

    def to_dict(self) -> dict[str, object]:
        """JSON-able form (``{t_s, cause, detail, ...}``)."""
        return {
            "t_s": round(self.t_s, 3),
            "cause": self.cause.value,
            "detail": self.detail,
            "position_error_m": round(self.position_error_m, 4),
            "orientation_error_deg": round(math.degrees(self.orientation_error_rad), 2),
            "stalled_for_s": round(self.stalled_for_s, 3),
            "joint": None if self.joint_index is None else f"J{self.joint_index + 1}",
            "pair": self.pair,
            "pairs": list(self.pairs),
            "integral_components": list(self.integral_components),
        }


_ZEROS: tuple[float, ...] = (0.0,) * _NQ


@dataclass(frozen=True, kw_only=True)
class StallMemory:
    """The detector's state between ticks; an explicit value, never mutated.

    ``StallMemory()`` is the fresh memory of a new setpoint.

    Attributes:
        active: A stall period is running (the last tick was judged).
        last_t_s: Time of the last judged tick [s].
        best_position_m: Best position error of the period [m].
        best_orientation_rad: Best orientation error of the period [rad].
        t_improved_s: When the period began (the last improvement) [s].
        integral_mark_nm: Integral torque at the last integral progress [N·m].
        t_integral_s: When the integral last moved by ``min_integral_change_nm`` [s].
        integrating_s: Time of the period spent in ``integrate`` [s].
        period_s: Judged time of the period [s].
        at_upper_s: Per joint, time at its upper limit with the task pushing up [s].
        at_lower_s: Per joint, time at its lower limit with the task pushing down [s].
        saturated_s: Per joint, time with its torque clipped [s].
        balanced_s: Time with the repulsion balancing the spring [s].
        pair_s: Per obstacle pair, time active ``(name, seconds)``.
        clamped_s: Time with the integral at its clamp [s].
        clamped: Integral components seen at their clamp during the period.
        clamp_known: The caller has told whether the integral is at its clamp.
        avoidance_sum: ∫‖τ_avoid‖ dt over the period [N·m·s].
        spring_sum: ∫‖τ_spring‖ dt over the period [N·m·s].
        transit: The period judges a planned transit (by its path clock).
        best_path_s: Farthest the path's clock has got in the period [s].
        verdict: The verdict, once given (kept until the next reset).
    """

    active: bool = False
    last_t_s: float = -math.inf
    best_position_m: float = math.inf
    best_orientation_rad: float = math.inf
    t_improved_s: float = -math.inf
    integral_mark_nm: tuple[float, ...] = _ZEROS
    t_integral_s: float = -math.inf
    integrating_s: float = 0.0
    period_s: float = 0.0
    at_upper_s: tuple[float, ...] = _ZEROS
    at_lower_s: tuple[float, ...] = _ZEROS
    saturated_s: tuple[float, ...] = _ZEROS
    balanced_s: float = 0.0
    pair_s: tuple[tuple[str, float], ...] = ()
    clamped_s: float = 0.0
    clamped: tuple[str, ...] = ()
    clamp_known: bool = False
    avoidance_sum: float = 0.0
    spring_sum: float = 0.0
    transit: bool = False
    best_path_s: float = -math.inf
    verdict: StallVerdict | None = field(default=None)


def reset() -> StallMemory:
    """The fresh memory of a new setpoint."""
    return StallMemory()


def integral_clamped(gains: Gains, memory: Memory) -> tuple[str, ...]:
    """Integral components at their anti-windup clamp in ``memory`` (``J1``..``J6`` for the
    joint-space integral, ``x``..``rz`` for the task-space one); empty when none is.

    :func:`controller.impedance.step` clips each integral output ``G_i ξ`` to
    ``gains.integral_limit``; :class:`~controller.impedance.Diagnostics` does not say
    whether it did, so the caller passes this to :func:`stall_step`."""
    gain = gains.free.integral
    output = np.abs(gain * memory.integral)
    at = (gain > 0.0) & (output >= gains.integral_limit * (1.0 - 1e-9))
    if not at.any():  # (every tick asks; nearly always none is)
        return ()
    labels = _TASK_LABELS if gains.integral_space == "task" else _JOINT_LABELS
    return tuple(label for label, hit in zip(labels, at.tolist(), strict=True) if hit)


def _add(times: tuple[float, ...], hit: npt.NDArray[np.bool_], dt: float) -> tuple[float, ...]:
    return tuple((np.asarray(times) + dt * hit).tolist())


def _norm(v: FloatArray) -> float:
    return math.sqrt(float(v @ v))


def _start(memory: StallMemory, t: float, d: Diagnostics) -> StallMemory:
    """A new stall period from this tick (keeps the verdict)."""
    return StallMemory(
        active=True,
        last_t_s=t,
        best_position_m=d.position_error_m,
        best_orientation_rad=d.orientation_error_rad,
        t_improved_s=t,
        integral_mark_nm=tuple(float(x) for x in d.tau_integral_nm),
        t_integral_s=t,
        transit=d.transit,
        best_path_s=-math.inf if d.path_time_s is None else d.path_time_s,
        verdict=memory.verdict,
    )


def _idle(memory: StallMemory) -> StallMemory:
    return memory if not memory.active else StallMemory(verdict=memory.verdict)


def stall_step(
    config: StallConfig,
    memory: StallMemory,
    t_s: float,
    diagnostics: Diagnostics,
    q_rad: FloatArray,
    q_min_rad: FloatArray,
    q_max_rad: FloatArray,
    torque_limit_nm: FloatArray,
    *,
    integral_clamped: tuple[str, ...] | None = None,
) -> tuple[StallMemory, StallVerdict | None]:
    """One tick of the stall detector.

    Args:
        config: The tuning.
        memory: The previous memory (``StallMemory()`` for a new setpoint).
        t_s: Time of the tick [s].
        diagnostics: What :func:`controller.impedance.step` returned this tick.
        q_rad: Measured joint angles [rad].
        q_min_rad: Lower joint limits [rad].
        q_max_rad: Upper joint limits [rad].
        torque_limit_nm: Torque limits of the command [N·m] (for the verdict's numbers).
        integral_clamped: Integral components at their clamp (:func:`integral_clamped`),
            or ``None`` if the caller cannot tell (then a non-zero integral that stopped
            moving in ``integrate`` counts as clamped).

    Returns:
        The new memory, and the verdict on the tick the stall is decided (``None`` on
        every other tick, and after the verdict until the next reset).
    """
    d = diagnostics
    t = float(t_s)
    if d.transition is not None and d.transition.stage is Stage.APPROACH:
        memory = StallMemory()  # a new setpoint (or a release): judge afresh
    transit = d.transit
    judged = transit or (
        d.stage in (Stage.APPROACH, Stage.INTEGRATE)
        and not d.within_margin
        and d.waypoint_index >= d.waypoint_count
    )
    if memory.verdict is not None or not judged:
        return _idle(memory), None
    if not memory.active or memory.transit != transit:
        return _start(memory, t, d), None

    if transit:
        tau = -math.inf if d.path_time_s is None else d.path_time_s
        if tau >= memory.best_path_s + config.transit_min_progress_s:
            return _start(memory, t, d), None
    else:
        pe, oe = d.position_error_m, d.orientation_error_rad
        need_p = max(
            config.min_improvement_m, config.min_improvement_fraction * memory.best_position_m
        )
        need_o = max(
            config.min_improvement_rad,
            config.min_improvement_fraction * memory.best_orientation_rad,
        )
        if pe < memory.best_position_m - need_p or oe < memory.best_orientation_rad - need_o:
            return _start(memory, t, d), None

    dt = max(t - memory.last_t_s, 0.0)
    integrating = d.stage is Stage.INTEGRATE
    tau_i = d.tau_integral_nm
    mark, t_integral = memory.integral_mark_nm, memory.t_integral_s
    if _norm(tau_i - np.asarray(mark)) >= config.min_integral_change_nm:
        mark, t_integral = tuple(float(x) for x in tau_i), t

    # Evidence for the cause.
    push = d.tau_spring_nm + d.tau_integral_nm
    q = np.asarray(q_rad, dtype=np.float64)
    upper = (q >= q_max_rad - config.limit_tolerance_rad) & (push > config.limit_push_nm)
    lower = (q <= q_min_rad + config.limit_tolerance_rad) & (push < -config.limit_push_nm)
    spring = _norm(d.tau_spring_nm)
    avoid = _norm(d.tau_avoidance_nm)
    balance = (
        -float(d.tau_avoidance_nm @ d.tau_spring_nm) / (spring * spring) if spring > 1e-9 else 0.0
    )
    balanced = bool(d.active_pairs) and balance >= config.balance_fraction
    pair_s = dict(memory.pair_s)
    for name in d.active_pairs:
        pair_s[name] = pair_s.get(name, 0.0) + dt
    clamped = memory.clamped
    if integrating and integral_clamped:
        clamped = tuple(dict.fromkeys(clamped + integral_clamped))
    clamp_now = integrating and bool(integral_clamped)

    # Built field by field, the per-joint times as one vector sum each (this runs every tick).
    new = StallMemory(
        active=True,
        last_t_s=t,
        best_position_m=memory.best_position_m,
        best_orientation_rad=memory.best_orientation_rad,
        t_improved_s=memory.t_improved_s,
        integral_mark_nm=mark,
        t_integral_s=t_integral,
        integrating_s=memory.integrating_s + (dt if integrating else 0.0),
        period_s=memory.period_s + dt,
        at_upper_s=memory.at_upper_s if not upper.any() else _add(memory.at_upper_s, upper, dt),
        at_lower_s=memory.at_lower_s if not lower.any() else _add(memory.at_lower_s, lower, dt),
        saturated_s=memory.saturated_s
        if not d.saturated.any()
        else _add(memory.saturated_s, d.saturated, dt),
        balanced_s=memory.balanced_s + (dt if balanced else 0.0),
        pair_s=tuple(pair_s.items()) if d.active_pairs else memory.pair_s,
        clamped_s=memory.clamped_s + (dt if clamp_now else 0.0),
        clamped=clamped,
        clamp_known=memory.clamp_known or integral_clamped is not None,
        avoidance_sum=memory.avoidance_sum + avoid * dt,
        spring_sum=memory.spring_sum + spring * dt,
        transit=transit,
        best_path_s=memory.best_path_s,
    )

    stalled_for = t - new.t_improved_s
    if transit:
        if stalled_for < config.transit_window_s:
            return new, None
    else:
        integral_working = integrating and t - t_integral < config.window_s
        if stalled_for < config.window_s or (
            integral_working and stalled_for < config.window_s + config.integral_patience_s
        ):
            return new, None
    verdict = _verdict(config, new, t, d, q, q_min_rad, q_max_rad, torque_limit_nm)
    return replace(new, verdict=verdict), verdict


def _errors(d: Diagnostics, stalled_for: float) -> str:
    cm = d.position_error_m * 100
    # Near the 2 cm margin a tenth of a millimetre matters ("2.08 cm", not "2.1 cm").
    position = f"{cm:.1f}" if cm >= 10.0 else f"{cm:.2f}"
    if d.transit:
        done = 0.0 if d.path_progress is None else d.path_progress
        return (
            f"the planned transit is stuck at {done * 100:.0f} % of its path, not advancing "
            f"for {stalled_for:.0f} s ({position} cm from the setpoint)"
        )
    return (
        f"error {position} cm / {math.degrees(d.orientation_error_rad):.1f}° "
        f"not improving for {stalled_for:.0f} s"
    )


def _verdict(
    config: StallConfig,
    m: StallMemory,
    t: float,
    d: Diagnostics,
    q: FloatArray,
    q_min: FloatArray,
    q_max: FloatArray,
    tau_max: FloatArray,
) -> StallVerdict:
    period = max(m.period_s, 1e-9)
    need = config.evidence_fraction * period
    stalled_for = t - m.t_improved_s
    errors = _errors(d, stalled_for)
    pairs = tuple(name for name, _ in sorted(m.pair_s, key=lambda item: -item[1]))
    base = StallVerdict(
        t_s=t,
        cause=StallCause.UNKNOWN,
        detail=(
            f"{errors}; no joint at a limit, no torque saturated, no obstacle balancing the "
            "spring, the integral not at its clamp (friction or a local minimum)"
        ),
        position_error_m=d.position_error_m,
        orientation_error_rad=d.orientation_error_rad,
        stalled_for_s=stalled_for,
        t_last_improvement_s=m.t_improved_s,
        pairs=pairs,
        tau_avoidance_nm=m.avoidance_sum / period,
        tau_spring_nm=m.spring_sum / period,
        phase="transit" if m.transit else "approach",
        path_progress=d.path_progress if m.transit else None,
    )

    limit_s = np.maximum(np.asarray(m.at_upper_s), np.asarray(m.at_lower_s))
    j = int(np.argmax(limit_s))
    if limit_s[j] >= need:
        up = m.at_upper_s[j] >= m.at_lower_s[j]
        limit = float(q_max[j] if up else q_min[j])
        return replace(
            base,
            cause=StallCause.JOINT_LIMIT,
            detail=(
                f"J{j + 1} at its {'upper' if up else 'lower'} limit ({limit:+.2f} rad, "
                f"now {float(q[j]):+.2f} rad) with the spring pushing it further; {errors}"
            ),
            joint_index=j,
            joint_value=float(q[j]),
            limit_value=limit,
        )

    sat_s = np.asarray(m.saturated_s)
    j = int(np.argmax(sat_s))
    if sat_s[j] >= need:
        tau = float(d.tau_total_nm[j])
        return replace(
            base,
            cause=StallCause.TORQUE_SATURATED,
            detail=(
                f"J{j + 1} torque saturated at {tau:+.1f} N·m (limit {float(tau_max[j]):.1f} N·m) "
                f"for {sat_s[j]:.0f} of the last {stalled_for:.0f} s; {errors}"
            ),
            joint_index=j,
            joint_value=tau,
            limit_value=float(tau_max[j]),
        )

    if m.balanced_s >= need and pairs:
        others = f" (also {', '.join(pairs[1:])})" if len(pairs) > 1 else ""
        return replace(
            base,
            cause=StallCause.OBSTACLE_REPULSION,
            detail=(
                f"repulsion from {pairs[0]}{others} balances the spring "
                f"({base.tau_avoidance_nm:.2f} against {base.tau_spring_nm:.2f} N·m); {errors}"
            ),
            pair=pairs[0],
        )

    if m.clamp_known:
        at_clamp = m.clamped_s >= need
    else:  # not told: a non-zero integral that stopped moving can only be at its clamp here
        at_clamp = t - m.t_integral_s >= config.window_s and _norm(d.tau_integral_nm) > 1e-9
    if m.integrating_s >= need and at_clamp:
        which = f" on {', '.join(m.clamped)}" if m.clamped else ""
        return replace(
            base,
            cause=StallCause.INTEGRAL_CLAMP,
            detail=f"the integral action is at its clamp{which} and cannot push further; {errors}",
            integral_components=m.clamped,
        )
    return base
