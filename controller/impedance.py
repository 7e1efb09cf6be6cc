"""The three-stage operational-space impedance controller of the report (eqs. 2.1–2.8).

A pure function: :func:`step` takes the arm model, a ``pin.Data`` owned by the
caller's thread, the measured state, the target, the gains and the controller
memory, and returns the command, the new memory and diagnostics. No threads,
no clock, no I/O.

Stages (names used by the API and the UI):

* ``approach`` (stage 1): stiff spatial spring (eq. 2.5) mapped by Jᵀ (eq. 2.3),
  joint damping −G_d q̇ (eq. 2.4) and gravity compensation G(q).
* ``integrate`` (stage 2): adds the integral action J^T G_i ∫e dt (eq. 2.7) once
  the arm is in steady state outside the margin (see :class:`SteadyState`).
* ``compliant`` (stage 3): once within 2 cm and 10° (section 4), springs divided
  by 10, damping and integral per Table 2, the integral output frozen and added as
  a constant torque (eq. 2.8), electromagnet on. Latched until a new setpoint or
  an operator release.
* ``hold``: no setpoint; the spring holds the pose where the setpoint was cleared.

Optional terms (``Gains`` flags, all off in ``seed``; see docs/controller.md, "Avoidance
and redundancy"):

* obstacle avoidance (appendix C): the repulsive torque of
  :func:`controller.avoidance.repulsion_torque` and, where the straight approach is
  blocked by the rail or the robot body, intermediate setpoints (C.4) that the virtual
  setpoint passes through before it heads for the target; needs the ``obstacles``
  argument of :func:`step`;
* redundancy: the null-space torque of :func:`controller.redundancy.redundancy_torque`
  (joint limits, joint 2's gravity load), dynamically consistent, whenever a setpoint
  is pursued;
* load sharing: once latched, the wall carries part of the arm's weight through the
  magnet's holding force and friction (:class:`LoadSharing`), relieving joint 2.

Frames: the geometric Jacobian is ``LOCAL_WORLD_ALIGNED`` (``[v; ω]`` of the tool
origin in tank-frame axes); the spring wrench of eq. 2.5 is computed in the tool
frame ψ_e and rotated to tank axes before ``τ = Jᵀ W``; the integral error
``e = (e_p, e_o)`` is in tank axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.avoidance import (
    AvoidanceParams,
    Obstacles,
    motion_bound_m,
    plan_waypoints,
    repulsion_torque,
)
from controller.model import NQ, ArmModel
from controller.redundancy import RedundancyParams, redundancy_torque
from controller.spatial import (
    SpringStiffness,
    cross,
    orientation_error,
    relative_placement,
    spring_wrench,
    swing_toward,
)
from controller.target import MARGIN_ORIENTATION_RAD, MARGIN_POSITION_M, Target

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

_ZERO = np.zeros(NQ)
_ZERO.flags.writeable = False
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


class Stage(StrEnum):
    """Controller stage, as the API and the UI name it.

    ``STALLED`` is not a stage of the law (:func:`step` never enters it): it names the
    hold that follows a stall verdict (:mod:`controller.stall`), so that the stage
    timeline and the views say why the arm holds short of its setpoint.
    """

    HOLD = "hold"
    APPROACH = "approach"
    INTEGRATE = "integrate"
    COMPLIANT = "compliant"
    STALLED = "stalled"


def _vec(values: npt.ArrayLike, n: int, name: str) -> FloatArray:
    out = np.array(values, dtype=np.float64)
    if out.shape != (n,) or not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be {n} finite numbers, got {values!r}")
    out.flags.writeable = False
    return out


@dataclass(frozen=True, kw_only=True)
class StageGains:
    """Gains of one stage.

    Attributes:
        spring: Spatial spring stiffness (K_t [N/m], K_o [N·m/rad], K_c [N/rad]).
        damping_nm_s_rad: Joint damping G_d, per joint [N·m·s/rad].
        integral: Integral gain G_i on ``(e_p, e_o)``: three [N/(m·s)] then three
            [N·m/(rad·s)] (task-space integral); per joint [N·m/(rad·s)] for the
            joint-space integral of the improved mode.
    """

    spring: SpringStiffness
    damping_nm_s_rad: FloatArray
    integral: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "damping_nm_s_rad", _vec(self.damping_nm_s_rad, NQ, "damping_nm_s_rad")
        )
        object.__setattr__(self, "integral", _vec(self.integral, NQ, "integral"))
        if np.any(self.damping_nm_s_rad < 0) or np.any(self.integral < 0):
            raise ValueError("damping and integral gains must be non-negative")


@dataclass(frozen=True, kw_only=True)
class SteadyState:
    """When stage 1 counts as settled, so the integral may start (section 2.7).

    The arm is in steady state when every joint speed is below ``speed_rad_s``, the
    position error changes slower than ``error_rate_m_s`` and the orientation error
    slower than ``error_rate_rad_s``, continuously for ``dwell_s`` — or when stage 1
    has lasted ``timeout_s`` (a stalled creep counts as settled).
    """

    speed_rad_s: float = 0.02
    error_rate_m_s: float = 0.005
    error_rate_rad_s: float = 0.02
    dwell_s: float = 0.5
    timeout_s: float = 20.0


@dataclass(frozen=True, kw_only=True)
class LoadSharing:
    """How much of the arm's weight the wall may carry once the magnet has latched.

    Latched, the arm is a closed chain: the wall can push or pull on the tool (magnet
    pull, contact normal force, friction), so the joints need not hold the whole
    weight. The controller lowers its gravity compensation by ``J_vᵀ F``, ``F`` the
    force of the wall on the tool that minimises the copper loss of the servos (each
    joint's torque squared, divided by its number of servos) within a conservative
    contact budget, and checks that the wall really carries it: if the tool moves
    more than ``slip_limit_m`` from where sharing began, sharing stops until the next
    setpoint.

    Attributes:
        holding_force_n: Magnet pull the controller counts on at contact [N] (the
            magnet's rating derated for paint, rust and a rough wall).
        friction: Friction coefficient counted on between tool face and wall [-].
        pull_fraction: Largest share of ``holding_force_n`` that may carry load along
            the wall normal (away from the wall), the rest keeps the latch [-].
        push_n: Largest extra push of the tool into the wall [N].
        delay_s: Sharing starts this long after the compliant stage began (the magnet
            pulls the tool onto the wall first) [s].
        ramp_s: ... and ramps in over this time (no torque step) [s].
        slip_limit_m: Tool motion from where sharing began that proves the wall is not
            carrying the load [m].
        servos_per_joint: Servos driving each joint, J1..J6 (joint 2 has two); weights
            of the copper-loss objective. J6 is included: its virtual torque (eq. 2.1)
            makes its position servo hold the torque asked of it, so the wall's force
            on J6 must be accounted for like on the others, or the wrist turns about the
            contact point.
    """

    holding_force_n: float = 40.0
    friction: float = 0.3
    pull_fraction: float = 0.5
    push_n: float = 10.0
    delay_s: float = 0.5
    ramp_s: float = 1.0
    slip_limit_m: float = 0.01
    servos_per_joint: tuple[int, ...] = (1, 2, 1, 1, 1, 1)

    def __post_init__(self) -> None:
        for name in ("holding_force_n", "friction", "push_n", "delay_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"LoadSharing.{name} must be finite and >= 0, got {value!r}")
        for name in ("ramp_s", "slip_limit_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"LoadSharing.{name} must be positive, got {value!r}")
        if not 0.0 <= self.pull_fraction < 1.0:
            raise ValueError(
                f"LoadSharing.pull_fraction must be in [0, 1), got {self.pull_fraction}"
            )
        if len(self.servos_per_joint) != NQ or min(self.servos_per_joint) < 1:
            raise ValueError(f"LoadSharing.servos_per_joint needs {NQ} counts >= 1")


@dataclass(frozen=True, kw_only=True)
class Gains:
    """Everything that tunes the controller.

    Attributes:
        mode: ``seed`` (the report's law and Tables 1–2) or ``improved``.
        free: Gains of stages 1–2 (Table 1).
        compliant: Gains of stage 3 (Table 2).
        steady: The steady-state detector.
        integral_enabled: ``False`` gives the report's PD controller.
        gravity_compensation: ``False`` drops G(q) (figures 12–13).
        integral_space: ``task`` integrates ``e`` and maps by Jᵀ (eq. 2.7);
            ``joint`` integrates the joint motion ``J⁺ e`` that would fix the error.
        integral_limit: Anti-windup clamp of each integral output: three [N] and
            three [N·m] in task space, or six [N·m] in joint space.
        torque_limit_nm: Largest joint torque commanded, per joint [N·m]
            (J6: the virtual torque before eq. 2.1).
        alpha_rad_per_nm: ``α`` of eq. 2.1, ``Δq6 = α τ6`` [rad/(N·m)].
        ramp_speed_m_s: Speed of the virtual setpoint from the measured pose to
            the target [m/s] (a new setpoint must not make a torque jump).
        ramp_rate_rad_s: Turn rate of the virtual setpoint's tool axis [rad/s].
        handover_s: Time over which the integral/constant torque of the previous
            setpoint fades out [s].
        margin_position_m: Translational margin of error (2 cm).
        margin_orientation_rad: Rotational margin of error (10°).
        avoidance_enabled: Repulsion from the obstacles and C.4 intermediate setpoints
            (needs the ``obstacles`` argument of :func:`step`).
        avoidance: Tuning of the repulsive field and the intermediate setpoints.
        redundancy_enabled: Null-space torque (joint limits, joint 2's load).
        redundancy: Tuning of the null-space task.
        load_sharing_enabled: Let the wall carry part of the weight once latched.
        load_sharing: Budget and timing of the load sharing.
    """

    mode: Literal["seed", "improved"]
    free: StageGains
    compliant: StageGains
    steady: SteadyState = field(default_factory=SteadyState)
    integral_enabled: bool = True
    gravity_compensation: bool = True
    integral_space: Literal["task", "joint"] = "task"
    integral_limit: FloatArray = field(
        default_factory=lambda: np.array([20.0, 20.0, 20.0, 3.0, 3.0, 3.0])
    )
    torque_limit_nm: FloatArray = field(
        default_factory=lambda: np.array([7.4, 14.8, 7.4, 7.4, 7.4, 2.5])
    )
    alpha_rad_per_nm: float = 0.04
    ramp_speed_m_s: float = 0.25
    ramp_rate_rad_s: float = 1.0
    handover_s: float = 0.5
    margin_position_m: float = MARGIN_POSITION_M
    margin_orientation_rad: float = MARGIN_ORIENTATION_RAD
    avoidance_enabled: bool = False
    avoidance: AvoidanceParams = field(default_factory=AvoidanceParams)
    redundancy_enabled: bool = False
    redundancy: RedundancyParams = field(default_factory=RedundancyParams)
    load_sharing_enabled: bool = False
    load_sharing: LoadSharing = field(default_factory=LoadSharing)

    def __post_init__(self) -> None:
        object.__setattr__(self, "integral_limit", _vec(self.integral_limit, NQ, "integral_limit"))
        object.__setattr__(
            self, "torque_limit_nm", _vec(self.torque_limit_nm, NQ, "torque_limit_nm")
        )
        for name in (
            "alpha_rad_per_nm",
            "ramp_speed_m_s",
            "ramp_rate_rad_s",
            "handover_s",
            "margin_position_m",
            "margin_orientation_rad",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"Gains.{name} must be positive, got {value!r}")
        if np.any(self.torque_limit_nm <= 0):
            raise ValueError("torque_limit_nm must be positive")


@dataclass(frozen=True, kw_only=True)
class ArmState:
    """What the controller is told each tick.

    Attributes:
        t_s: Time of the reading [s] (injected; the law never reads a clock).
        q_rad: Measured joint angles [rad].
        dq_rad_s: Measured joint speeds [rad/s].
    """

    t_s: float
    q_rad: FloatArray
    dq_rad_s: FloatArray


@dataclass(frozen=True, kw_only=True)
class ControlCommand:
    """What the controller asks of the arm.

    Attributes:
        torque_nm: Joint torques J1..J5 [N·m] and, last, J6's virtual torque.
        q6_goal_rad: Goal position for the J6 position servo, ``q6 + α τ6`` [rad].
        magnet_on: Whether the electromagnet should be energised.
    """

    torque_nm: FloatArray
    q6_goal_rad: float
    magnet_on: bool


@dataclass(frozen=True, kw_only=True)
class Transition:
    """A stage change, with its reason for the operator's timeline."""

    stage: Stage
    t_s: float
    reason: str


@dataclass(frozen=True, kw_only=True)
class Memory:
    """The controller's state between ticks; an explicit value, never mutated.

    Attributes:
        stage: Current stage.
        target: The setpoint being pursued (``None`` in ``hold``).
        t_stage_s: When the stage was entered [s].
        integral: ∫e dt (task space, ``(m·s, rad·s)``) or ∫J⁺e dt (joint, rad·s).
        constant_nm: Frozen integral output added in stage 3 [N·m].
        fade_nm: Torque of the previous setpoint, fading out [N·m].
        fade_start_s: When the fade began [s].
        steady_since_s: Since when the arm has looked settled, or ``None``.
        last_t_s: Time of the previous tick [s].
        last_errors: Position [m] and orientation [rad] errors at the previous tick.
        p_virtual_m: Virtual setpoint (ramping toward the target), tank frame [m].
        y_virtual: Virtual tool axis (turning toward the target's), tank frame.
        hold_pose: Placement held in ``hold``.
        latch_allowed: ``False`` after an operator release, until a new setpoint.
        task_torque_nm: Spring + integral + constant torque of the last tick [N·m]; it
            fades out when the setpoint changes, so the command does not jump.
        waypoints: Intermediate setpoints (C.4) of the tool point on the way to the
            target, tank frame [m]; empty when the straight approach is clear.
        waypoint_index: Index of the waypoint the virtual setpoint heads for;
            ``len(waypoints)`` once it heads for the target.
        waypoint_since_s: Since when the virtual setpoint sits on the current waypoint.
        t_leg_s: When the current leg (to a waypoint or the target) began [s].
        share_anchor_m: Tool point where load sharing began, tank frame [m], or None.
        share_force_n: The full shared force chosen when sharing began (the latched arm
            does not move, so it is not re-solved every tick), tank frame [N], or None.
        share_lost: The tool slipped while sharing: no sharing until a new setpoint.
        avoid_q_rad: Joint angles at the last full evaluation of the repulsion, or None.
        avoid_slack_m: Its :attr:`~controller.avoidance.Repulsion.slack_m` [m].
        avoid_key: The avoidance parameters and obstacles it was evaluated with.
        avoid_min_clearance_m: Its smallest clearance [m].
    """

    stage: Stage
    target: Target | None
    t_stage_s: float
    integral: FloatArray
    constant_nm: FloatArray
    fade_nm: FloatArray
    fade_start_s: float
    steady_since_s: float | None
    last_t_s: float
    last_errors: tuple[float, float]
    p_virtual_m: FloatArray
    y_virtual: FloatArray
    hold_pose: pin.SE3
    latch_allowed: bool = True
    task_torque_nm: FloatArray = field(default_factory=lambda: np.zeros(NQ))
    waypoints: tuple[FloatArray, ...] = ()
    waypoint_index: int = 0
    waypoint_since_s: float | None = None
    t_leg_s: float = -math.inf
    share_anchor_m: FloatArray | None = None
    share_force_n: FloatArray | None = None
    share_lost: bool = False
    avoid_q_rad: FloatArray | None = None
    avoid_slack_m: float = -math.inf
    avoid_key: tuple[AvoidanceParams, Obstacles] | None = None
    avoid_min_clearance_m: float | None = None

    @property
    def heading_for_waypoint(self) -> bool:
        """The virtual setpoint is on its way to an intermediate setpoint."""
        return self.waypoint_index < len(self.waypoints)

    @property
    def magnet_on(self) -> bool:
        """The magnet is on exactly in the compliant stage."""
        return self.stage is Stage.COMPLIANT


@dataclass(frozen=True, kw_only=True)
class Diagnostics:
    """What one tick computed, for plots, alarms and tests.

    Attributes:
        stage: Stage after this tick.
        transition: The stage change of this tick, if any.
        position_error_m: ‖p_d − p_e‖ to the target (not the virtual setpoint) [m].
        orientation_error_rad: acos(y_e · y_d) (eq. 4.1) [rad].
        e_p_world_m: p_d − p_e in tank axes [m].
        tau_spring_nm: Jᵀ W of the spring [N·m].
        tau_damping_nm: −G_d q̇ [N·m].
        tau_gravity_nm: G(q) [N·m].
        tau_integral_nm: Integral torque (stage 2) [N·m].
        tau_integral_position_nm: Its part from the position error (task-space integral;
            zero for the joint-space integral) [N·m] — figure 11 of the report.
        tau_integral_orientation_nm: Its part from the orientation error [N·m].
        tau_constant_nm: Frozen integral plus fading handover torque [N·m].
        tau_total_nm: Sum, after saturation [N·m].
        saturated: Joints whose torque was clipped.
        within_margin: Inside 2 cm and 10° of the target.
        ramp_done: The virtual setpoint has reached the target.
        p_ee_world_m: Tool point, tank frame [m].
        R_world_ee: Tool orientation.
        tau_avoidance_nm: Repulsion from the obstacles [N·m] (zero when off).
        tau_redundancy_nm: Null-space torque [N·m] (zero when off).
        tau_load_share_nm: Gravity load taken off the joints by the wall [N·m]
            (``−J_vᵀ F``; zero when off or not latched).
        min_clearance_m: Smallest link–obstacle surface distance the avoidance saw [m]
            at its last full evaluation (skipped while no pair can have become active,
            see :func:`controller.avoidance.motion_bound_m`), ``None`` when it is off.
        active_pairs: Pairs of table C.1 inside the critical distance, e.g.
            ``("ee/rail",)``.
        waypoint_index: Waypoint being headed for (``waypoint_count`` = the target).
        waypoint_count: Number of intermediate setpoints of this approach.
        p_goal_world_m: Where the virtual setpoint is heading: the current waypoint or
            the target's tool point, tank frame [m]; ``None`` in ``hold``.
        joint2_gravity_nm: ``G₂(q)``, the nominal gravity load of joint 2 [N·m].
        load_share_force_n: ``F``, the force the wall is asked to carry, tank frame [N]
            (already scaled by the ramp).
    """

    stage: Stage
    transition: Transition | None
    position_error_m: float
    orientation_error_rad: float
    e_p_world_m: FloatArray
    tau_spring_nm: FloatArray
    tau_damping_nm: FloatArray
    tau_gravity_nm: FloatArray
    tau_integral_nm: FloatArray
    tau_integral_position_nm: FloatArray
    tau_integral_orientation_nm: FloatArray
    tau_constant_nm: FloatArray
    tau_total_nm: FloatArray
    saturated: BoolArray
    within_margin: bool
    ramp_done: bool
    p_ee_world_m: FloatArray
    R_world_ee: FloatArray
    tau_avoidance_nm: FloatArray = field(default_factory=lambda: _ZERO)
    tau_redundancy_nm: FloatArray = field(default_factory=lambda: _ZERO)
    tau_load_share_nm: FloatArray = field(default_factory=lambda: _ZERO)
    min_clearance_m: float | None = None
    active_pairs: tuple[str, ...] = ()
    waypoint_index: int = 0
    waypoint_count: int = 0
    p_goal_world_m: FloatArray | None = None
    joint2_gravity_nm: float = 0.0
    load_share_force_n: FloatArray = field(default_factory=lambda: _ZERO3)


# --- the two modes ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class ReportTable:
    """A parameter table of the report, as printed (the report gives no units).

    Attributes:
        k_t: Translational spring constant of ``diag([k, k, k])``.
        k_o: Orientational spring constant.
        k_c: Coupled spring constant.
        integral: Row ``I``: integral gains on ``(e_p, e_o)``; ``None`` = "output is
            kept constant".
        damping: Row ``D``: joint damping gains.
    """

    k_t: float
    k_o: float
    k_c: float
    integral: tuple[float, ...] | None
    damping: tuple[float, ...]


#: Table 1: free-space stage.
TABLE_1 = ReportTable(
    k_t=5.0, k_o=0.6, k_c=0.0, integral=(0.25,) * 3 + (0.5,) * 3, damping=(0.5,) * 6
)
#: Table 2: interaction stage.
TABLE_2 = ReportTable(k_t=0.5, k_o=0.06, k_c=0.0, integral=None, damping=(0.0,) * 6)

#: Scale applied to the tables in ``seed`` mode; see docs/controller.md for why.
SEED_SCALE = {"spring": 20.0, "integral": 20.0, "damping": 2.0}


def seed_gains(
    *,
    integral: bool = True,
    gravity: bool = True,
    scale: dict[str, float] | None = None,
    avoidance: bool = False,
    redundancy: bool = False,
    load_sharing: bool = False,
) -> Gains:
    """The report's controller: Tables 1 and 2, scaled by ``SEED_SCALE`` (documented).

    The report has neither avoidance nor redundancy; the flags add ours to its law."""
    s = SEED_SCALE if scale is None else scale
    assert TABLE_1.integral is not None
    free = StageGains(
        spring=SpringStiffness.diagonal(TABLE_1.k_t, TABLE_1.k_o, TABLE_1.k_c).scaled(s["spring"]),
        damping_nm_s_rad=np.asarray(TABLE_1.damping) * s["damping"],
        integral=np.asarray(TABLE_1.integral) * s["integral"],
    )
    compliant = StageGains(
        spring=SpringStiffness.diagonal(TABLE_2.k_t, TABLE_2.k_o, TABLE_2.k_c).scaled(s["spring"]),
        damping_nm_s_rad=np.asarray(TABLE_2.damping) * s["damping"],
        integral=np.zeros(NQ),  # "output is kept constant"
    )
    return Gains(
        mode="seed",
        free=free,
        compliant=compliant,
        integral_enabled=integral,
        gravity_compensation=gravity,
        avoidance_enabled=avoidance,
        redundancy_enabled=redundancy,
        load_sharing_enabled=load_sharing,
    )


#: What ``improved`` turns on by default (measured in docs/controller.md).
IMPROVED_DEFAULTS = {"avoidance": True, "redundancy": False, "load_sharing": True}


def improved_gains(
    *,
    integral: bool = True,
    gravity: bool = True,
    avoidance: bool | None = None,
    redundancy: bool | None = None,
    load_sharing: bool | None = None,
) -> Gains:
    """Our tuning; every change from ``seed`` is argued in docs/controller.md.

    ``None`` for a flag takes :data:`IMPROVED_DEFAULTS`."""
    free = StageGains(
        spring=SpringStiffness.diagonal(400.0, 8.0),
        damping_nm_s_rad=np.array([2.0, 3.0, 1.5, 0.6, 0.6, 0.2]),
        integral=np.array([3.0, 6.0, 3.0, 1.5, 1.5, 0.5]),
    )
    compliant = StageGains(
        spring=SpringStiffness.diagonal(40.0, 0.8),
        damping_nm_s_rad=np.array([1.0, 1.5, 0.8, 0.3, 0.3, 0.1]),
        integral=np.zeros(NQ),
    )
    return Gains(
        mode="improved",
        free=free,
        compliant=compliant,
        integral_enabled=integral,
        gravity_compensation=gravity,
        integral_space="joint",
        steady=SteadyState(
            speed_rad_s=0.03,
            error_rate_m_s=0.01,
            error_rate_rad_s=0.03,
            dwell_s=0.15,
            timeout_s=6.0,
        ),
        integral_limit=np.array([1.5, 3.0, 1.5, 1.0, 1.0, 0.5]),
        torque_limit_nm=np.array([6.3, 12.6, 6.3, 6.3, 6.3, 2.1]),
        ramp_speed_m_s=0.3,
        ramp_rate_rad_s=1.2,
        avoidance_enabled=IMPROVED_DEFAULTS["avoidance"] if avoidance is None else avoidance,
        redundancy_enabled=IMPROVED_DEFAULTS["redundancy"] if redundancy is None else redundancy,
        load_sharing_enabled=IMPROVED_DEFAULTS["load_sharing"]
        if load_sharing is None
        else load_sharing,
    )


def gains_for(
    mode: str,
    *,
    integral: bool = True,
    gravity: bool = True,
    avoidance: bool | None = None,
    redundancy: bool | None = None,
    load_sharing: bool | None = None,
) -> Gains:
    """Gains of a mode by name; a flag left ``None`` takes the mode's default (all off
    in ``seed``, :data:`IMPROVED_DEFAULTS` in ``improved``)."""
    if mode == "seed":
        return seed_gains(
            integral=integral,
            gravity=gravity,
            avoidance=bool(avoidance),
            redundancy=bool(redundancy),
            load_sharing=bool(load_sharing),
        )
    if mode == "improved":
        return improved_gains(
            integral=integral,
            gravity=gravity,
            avoidance=avoidance,
            redundancy=redundancy,
            load_sharing=load_sharing,
        )
    raise ValueError(f"unknown mode {mode!r}; use 'seed' or 'improved'")


# --- the law ------------------------------------------------------------------------------------


def initial_memory(arm: ArmModel, data: pin.Data, state: ArmState) -> Memory:
    """Memory for a controller that starts by holding the measured pose."""
    oMee = arm.forward(data, state.q_rad)
    return Memory(
        stage=Stage.HOLD,
        target=None,
        t_stage_s=state.t_s,
        integral=np.zeros(NQ),
        constant_nm=np.zeros(NQ),
        fade_nm=np.zeros(NQ),
        fade_start_s=state.t_s,
        steady_since_s=None,
        last_t_s=state.t_s,
        last_errors=(0.0, 0.0),
        p_virtual_m=oMee.translation.copy(),
        y_virtual=oMee.rotation[:, 1].copy(),
        hold_pose=oMee,
    )


def release(memory: Memory, t_s: float, by: str = "operator") -> tuple[Memory, Transition]:
    """Release of the latch (by the operator or a mission): magnet off, stiff springs, no
    re-latch until a new setpoint. The frozen torque fades out over the handover time."""
    fade = memory.task_torque_nm
    new = replace(
        memory,
        stage=Stage.APPROACH,
        t_stage_s=t_s,
        latch_allowed=False,
        constant_nm=np.zeros(NQ),
        fade_nm=fade,
        fade_start_s=t_s,
        integral=np.zeros(NQ),
        steady_since_s=None,
    )
    return new, Transition(stage=Stage.APPROACH, t_s=t_s, reason=f"{by} released the latch")


def _fade_torque(memory: Memory, t_s: float, handover_s: float = 0.5) -> FloatArray:
    k = max(0.0, 1.0 - (t_s - memory.fade_start_s) / handover_s)
    return memory.fade_nm * k


def _rotate_toward(y: FloatArray, target: FloatArray, max_angle: float) -> FloatArray:
    if float(y @ target) >= 1.0 - 1e-12:
        return target
    axis = cross(y, target)
    s = math.sqrt(float(axis @ axis))
    angle = math.atan2(s, max(-1.0, min(1.0, float(y @ target))))
    if angle <= max_angle or s < 1e-12:
        return target.copy() if angle <= max_angle else y.copy()
    return np.asarray(pin.exp3(axis / s * max_angle)) @ y


def _integral_torque(
    gains: Gains, stage_gains: StageGains, J: FloatArray, integral: FloatArray
) -> FloatArray:
    if gains.integral_space == "task":
        return np.asarray(J.T @ (stage_gains.integral * integral))
    return np.asarray(stage_gains.integral * integral)


def _task_error_rate(gains: Gains, J: FloatArray, y_ee: FloatArray, e: FloatArray) -> FloatArray:
    """What the integral integrates: ``e`` (task) or ``J⁺ e`` (joint, 5-DOF task rows)."""
    if gains.integral_space == "task":
        return e
    # 5-DOF task: drop the orientation component about the tool axis.
    P = np.eye(3) - np.outer(y_ee, y_ee)
    Jt = np.vstack([J[:3], P @ J[3:]])
    et = np.concatenate([e[:3], P @ e[3:]])
    return np.asarray(Jt.T @ np.linalg.solve(Jt @ Jt.T + 1e-4 * np.eye(6), et))


def _load_share_force(
    params: LoadSharing, J: FloatArray, g: FloatArray, n: FloatArray
) -> FloatArray:
    """The force of the wall on the tool, tank frame [N], that minimises the servos'
    copper loss ``Σ (g − J_vᵀ F)ᵢ² / nᵢ`` over the joints within the contact budget.

    The normal part (along the wall's inward normal ``n``) is solved first and clamped
    to ``[−pull_fraction·P, push_n]``; the tangential part is then re-solved with that
    normal part fixed and clamped to the friction budget ``μ (P + F_n)``; finally the
    force is scaled by the best factor in [0, 1] along it (a clamp can leave a force
    that costs more than it saves; scaling keeps it inside the budget, which is convex
    and contains 0). The result is the exact optimum whenever no clamp acts, and never
    costs more than carrying the whole weight (``F = 0``).
    """
    Jv = J[:3]
    w = 1.0 / np.asarray(params.servos_per_joint, dtype=np.float64)
    gj = g
    A = Jv * w
    F = np.linalg.solve(A @ Jv.T + 1e-9 * np.eye(3), A @ gj)
    P = params.holding_force_n
    f_n = min(max(float(F @ n), -params.pull_fraction * P), params.push_n)
    T = np.array(_tangent_basis(n)).reshape(2, 3)
    Jt = T @ Jv
    At = Jt * w
    rest = gj - f_n * (n @ Jv)
    t = np.linalg.solve(At @ Jt.T + 1e-9 * np.eye(2), At @ rest)
    budget = params.friction * (P + f_n)
    size = math.hypot(float(t[0]), float(t[1]))
    if size > budget:
        t = t * (budget / size)
    F = np.asarray(f_n * n + T.T @ t)
    # Best scale s of F: minimise Σ w (g − s JᵀF)², a parabola in s.
    jf = F @ Jv
    den = float((w * jf) @ jf)
    scale = min(max(float((w * jf) @ gj) / den, 0.0), 1.0) if den > 0.0 else 0.0
    return np.asarray(F * scale, dtype=np.float64)


def _inertia(arm: ArmModel, data: pin.Data, q: FloatArray) -> FloatArray:
    """M(q) [kg·m²]. Recent pinocchio fills both triangles in ``crba``; older ones only
    the upper one (then it is mirrored here)."""
    M = np.asarray(pin.crba(arm.model, data, q), dtype=np.float64)
    if M[1, 0] == 0.0 and M[0, 1] != 0.0:
        M = np.asarray(np.triu(M) + np.triu(M, 1).T, dtype=np.float64)
    return M


def _tangent_basis(n: FloatArray) -> list[float]:
    """Two orthonormal vectors ⟂ the unit vector ``n``, one flat list (Duff et al. 2017)."""
    x0, x1, x2 = (float(v) for v in n)
    sgn = math.copysign(1.0, x2)
    a = -1.0 / (sgn + x2)
    b = x0 * x1 * a
    return [1.0 + sgn * x0 * x0 * a, sgn * b, -sgn * x0, b, sgn + x1 * x1 * a, -x1]


def step(
    arm: ArmModel,
    data: pin.Data,
    state: ArmState,
    target: Target | None,
    gains: Gains,
    memory: Memory,
    obstacles: Obstacles | None = None,
) -> tuple[ControlCommand, Memory, Diagnostics]:
    """One tick of the controller.

    Args:
        arm: The nominal arm model.
        data: ``pin.Data`` of ``arm`` owned by the calling thread.
        state: Measured joint state and its time.
        target: The setpoint, or ``None`` to hold.
        gains: Controller gains (applied from this tick).
        memory: The memory returned by the previous tick (or :func:`initial_memory`).
        obstacles: The compartment the arm works in (built once, e.g.
            :meth:`Obstacles.from_tank`, with the arm mounted where it expects);
            avoidance acts only when it is given and ``gains.avoidance_enabled``.

    Returns:
        ``(command, memory, diagnostics)``.
    """
    q, dq, t = state.q_rad, state.dq_rad_s, state.t_s
    oMee = arm.forward(data, q)
    R_ee, p_ee = oMee.rotation, oMee.translation
    y_ee = R_ee[:, 1]
    transition: Transition | None = None
    mem = memory
    avoid = obstacles if gains.avoidance_enabled else None

    # A new setpoint (or none) restarts from the measured pose without a torque jump.
    if target is not mem.target:
        fade = mem.task_torque_nm
        stage = Stage.APPROACH if target is not None else Stage.HOLD
        waypoints: tuple[FloatArray, ...] = ()
        if target is not None and avoid is not None:
            waypoints = tuple(
                plan_waypoints(arm, data, q, p_ee, target.p_desired_world_m, avoid, gains.avoidance)
            )
        reason = (
            f"new setpoint on {target.wall} at ({target.u_m:.3f}, {target.v_m:.3f}) m"
            if target is not None
            else "setpoint cleared: holding the pose"
        )
        if waypoints:
            reason += f"; the straight path is blocked: via {len(waypoints)} intermediate points"
        mem = replace(
            mem,
            stage=stage,
            target=target,
            t_stage_s=t,
            integral=np.zeros(NQ),
            constant_nm=np.zeros(NQ),
            fade_nm=fade,
            fade_start_s=t,
            steady_since_s=None,
            p_virtual_m=p_ee.copy(),
            y_virtual=y_ee.copy(),
            hold_pose=oMee,
            latch_allowed=True,
            waypoints=waypoints,
            waypoint_index=0,
            waypoint_since_s=None,
            t_leg_s=t,
            share_anchor_m=None,
            share_force_n=None,
            share_lost=False,
            avoid_q_rad=None,
        )
        transition = Transition(stage=stage, t_s=t, reason=reason)

    # Obstacle avoidance (appendix C): repulsion at the links' closest points.
    tau_avoid = _ZERO
    min_clearance: float | None = None
    active_pairs: tuple[str, ...] = ()
    avoid_q, avoid_slack = mem.avoid_q_rad, mem.avoid_slack_m
    avoid_min = mem.avoid_min_clearance_m
    if avoid is not None:
        # Broad phase: while no link point can have moved by the last slack since the
        # last full evaluation (same setpoint, same parameters), no pair is active and
        # the field is exactly zero.
        skip = (
            avoid_q is not None
            and mem.avoid_key is not None
            and mem.avoid_key[0] is gains.avoidance
            and mem.avoid_key[1] is avoid
            and avoid_slack > motion_bound_m(arm, data, avoid, q - avoid_q)
        )
        if not skip:
            tgt0 = mem.target
            goal_scale = 1.0
            if tgt0 is not None:
                to_goal = tgt0.p_desired_world_m - p_ee
                goal_scale = min(
                    math.sqrt(float(to_goal @ to_goal)) / gains.avoidance.goal_fade_radius_m, 1.0
                )
            rep = repulsion_torque(
                arm,
                data,
                q,
                avoid,
                gains.avoidance,
                target_wall=None if tgt0 is None else tgt0.wall,
                target_point=None if tgt0 is None else tgt0.p_wall_world_m,
                released_scale=goal_scale,
            )
            tau_avoid = rep.tau_nm
            active_pairs = tuple(a.clearance.name for a in rep.active)
            avoid_q, avoid_slack, avoid_min = q.copy(), rep.slack_m, rep.min_clearance_m
        min_clearance = avoid_min
    J = arm.jacobian(data, q)

    dt = max(t - mem.last_t_s, 0.0)

    # The virtual setpoint walks from where the arm was toward the target, through the
    # intermediate setpoints if any (passed through: no stage logic on the way).
    waypoint_index = mem.waypoint_index
    waypoint_since = mem.waypoint_since_s
    t_leg = mem.t_leg_s
    p_goal: FloatArray | None = None
    if mem.target is not None:
        tgt = mem.target
        via = waypoint_index < len(mem.waypoints)
        p_goal = mem.waypoints[waypoint_index] if via else tgt.p_desired_world_m
        step_p = p_goal - mem.p_virtual_m
        dist = math.sqrt(float(step_p @ step_p))
        max_step = gains.ramp_speed_m_s * dt
        at_goal = dist <= max_step
        p_virtual = p_goal.copy() if at_goal else mem.p_virtual_m + step_p * (max_step / dist)
        leashed = False
        if avoid is not None:
            # Saturated attraction: the virtual setpoint stays on a leash ahead of the tool.
            lead = p_virtual - p_ee
            lead_m = math.sqrt(float(lead @ lead))
            if lead_m > gains.avoidance.max_lead_m:
                p_virtual = p_ee + lead * (gains.avoidance.max_lead_m / lead_m)
                at_goal = False
                leashed = True
        y_virtual = _rotate_toward(mem.y_virtual, tgt.y_desired_world, gains.ramp_rate_rad_s * dt)
        ramp_done = not via and at_goal and float(y_virtual @ tgt.y_desired_world) >= 1.0 - 1e-12
        if via and (at_goal or leashed):
            # Waiting for the tool (on the waypoint, or held back on the leash).
            waypoint_since = t if waypoint_since is None else waypoint_since
            off = p_ee - p_goal
            if (
                math.sqrt(float(off @ off)) <= gains.avoidance.waypoint_pass_radius_m
                or t - waypoint_since >= gains.avoidance.waypoint_timeout_s
            ):
                waypoint_index += 1
                waypoint_since = None
                t_leg = t
        elif via:
            waypoint_since = None
        e_target = tgt.p_desired_world_m - p_ee
        pos_err = math.sqrt(float(e_target @ e_target))
        ori_err = math.acos(max(-1.0, min(1.0, float(y_ee @ tgt.y_desired_world))))
        oMd = pin.SE3(swing_toward(R_ee, y_virtual), p_virtual)
    else:
        p_virtual, y_virtual, ramp_done = mem.p_virtual_m, mem.y_virtual, True
        e_target = mem.hold_pose.translation - p_ee
        pos_err = float(np.linalg.norm(e_target))
        ori_err = math.acos(float(np.clip(y_ee @ mem.hold_pose.rotation[:, 1], -1.0, 1.0)))
        oMd = mem.hold_pose
    within = pos_err <= gains.margin_position_m and ori_err <= gains.margin_orientation_rad

    # Steady-state detector (stage 1 → 2).
    rate_p = abs(pos_err - mem.last_errors[0]) / dt if dt > 0 else 0.0
    rate_o = abs(ori_err - mem.last_errors[1]) / dt if dt > 0 else 0.0
    calm = (
        ramp_done
        and float(np.max(np.abs(dq))) < gains.steady.speed_rad_s
        and rate_p < gains.steady.error_rate_m_s
        and rate_o < gains.steady.error_rate_rad_s
    )
    steady_since = (mem.steady_since_s if mem.steady_since_s is not None else t) if calm else None
    stage = mem.stage
    constant = mem.constant_nm
    integral = mem.integral
    J_task_integral = _integral_torque(gains, gains.free, J, integral)
    if transition is None or stage is not Stage.HOLD:
        if (
            stage in (Stage.APPROACH, Stage.INTEGRATE)
            and within
            and ramp_done
            and (mem.latch_allowed)
        ):
            frozen = J_task_integral if stage is Stage.INTEGRATE else np.zeros(NQ)
            constant = constant + frozen
            integral = np.zeros(NQ)
            reason = (
                f"within margin: {pos_err * 100:.1f} cm ≤ {gains.margin_position_m * 100:.0f} cm, "
                f"{math.degrees(ori_err):.1f}° ≤ {math.degrees(gains.margin_orientation_rad):.0f}°"
                "; integral frozen, springs softened, magnet on"
            )
            stage = Stage.COMPLIANT
            transition = Transition(stage=stage, t_s=t, reason=reason)
        elif stage is Stage.APPROACH and gains.integral_enabled and ramp_done and not within:
            # (Inside the margin after a release, no latch is allowed and no integral is
            # needed: it stays in approach instead of "integrating outside the margin".)
            settled = steady_since is not None and t - steady_since >= gains.steady.dwell_s
            # The stall timer runs from the start of the last leg (after the waypoints).
            stalled = t - max(mem.t_stage_s, t_leg) >= gains.steady.timeout_s
            if settled or stalled:
                why = (
                    f"steady for {gains.steady.dwell_s:.2f} s"
                    if settled
                    else f"still outside after {gains.steady.timeout_s:.0f} s"
                )
                reason = (
                    f"{why} at {pos_err * 100:.1f} cm, {math.degrees(ori_err):.1f}° "
                    "outside the margin: integral action on"
                )
                stage = Stage.INTEGRATE
                transition = Transition(stage=stage, t_s=t, reason=reason)
    stage_gains = gains.compliant if stage is Stage.COMPLIANT else gains.free

    # Spatial spring (eq. 2.5) → tank axes → joint torques (eq. 2.3).
    m_e, f_e = spring_wrench(relative_placement(oMee, oMd), stage_gains.spring)
    wrench_world = np.concatenate([R_ee @ f_e, R_ee @ m_e])
    tau_spring = J.T @ wrench_world
    tau_damping = -stage_gains.damping_nm_s_rad * dq
    tau_gravity = arm.gravity(data, q) if gains.gravity_compensation else np.zeros(NQ)

    # Null-space task (joint limits, joint 2's load) while a 5-DOF setpoint is pursued.
    tau_red = _ZERO
    g2 = 0.0
    if gains.redundancy_enabled and mem.target is not None:
        red = redundancy_torque(arm, data, q, dq, J, y_ee, gains.redundancy, _inertia(arm, data, q))
        tau_red = red.tau_nm
        g2 = red.joint2_load_nm

    # Load sharing: latched on the wall, the wall carries part of the weight.
    tau_share = _ZERO
    share_force = _ZERO3
    share_anchor = mem.share_anchor_m
    share_full = mem.share_force_n
    share_lost = mem.share_lost
    if (
        gains.load_sharing_enabled
        and stage is Stage.COMPLIANT
        and transition is None
        and mem.target is not None
        and not share_lost
        and gains.gravity_compensation  # nothing to relieve without it
    ):
        ls = gains.load_sharing
        k = min(max((t - mem.t_stage_s - ls.delay_s) / ls.ramp_s, 0.0), 1.0)
        if k > 0.0:
            if share_anchor is None or share_full is None:
                share_anchor = p_ee.copy()
                share_full = _load_share_force(ls, J, tau_gravity, mem.target.normal_world)
            slip = p_ee - share_anchor
            if math.sqrt(float(slip @ slip)) > ls.slip_limit_m:
                # The wall is not carrying it: take the weight back now (the arm sags).
                share_lost = True
            else:
                share_force = k * share_full
                tau_share = -(share_force @ J[:3])
    elif stage is not Stage.COMPLIANT:
        share_anchor = share_full = None
    if gains.gravity_compensation:
        g2 = float(tau_gravity[1])
    extra = gains.avoidance_enabled or gains.redundancy_enabled or gains.load_sharing_enabled
    tau_extra = tau_avoid + tau_red + tau_share if extra else _ZERO

    # Integral (eq. 2.7) in stage 2 only, with anti-windup.
    tau_integral = np.zeros(NQ)
    if stage is Stage.INTEGRATE and mem.target is not None:
        e = np.concatenate([p_virtual - p_ee, orientation_error(R_ee, oMd.rotation)])
        rate = _task_error_rate(gains, J, y_ee, e)
        if avoid is not None and tau_avoid is not _ZERO:
            # Conditional integration: the integral is for friction and model error, it
            # must not wind up against the repulsion and push a link into an obstacle.
            push = _integral_torque(gains, gains.free, J, rate)
            if float(push @ tau_avoid) < 0.0:
                rate = np.zeros(NQ)
        candidate = integral + rate * dt
        limit = gains.integral_limit / np.maximum(gains.free.integral, 1e-12)
        candidate = np.clip(candidate, -limit, limit)
        integral = candidate
        tau_integral = _integral_torque(gains, gains.free, J, integral)
    tau_constant = constant + _fade_torque(mem, t, gains.handover_s)
    if stage is Stage.INTEGRATE and gains.integral_space == "task":
        weighted = gains.free.integral * integral
        tau_i_pos = J[:3].T @ weighted[:3]
        tau_i_ori = J[3:].T @ weighted[3:]
    else:
        tau_i_pos = tau_i_ori = np.zeros(NQ)

    tau = tau_spring + tau_damping + tau_gravity + tau_integral + tau_constant
    if extra:
        tau = tau + tau_extra
    saturated = np.abs(tau) > gains.torque_limit_nm
    if saturated.any() and stage is Stage.INTEGRATE:
        # Anti-windup: do not grow the integral while the output saturates.
        integral = mem.integral if transition is None else integral
        tau_integral = _integral_torque(gains, gains.free, J, integral)
        tau = tau_spring + tau_damping + tau_gravity + tau_integral + tau_constant
        if extra:
            tau = tau + tau_extra
    tau = np.minimum(np.maximum(tau, -gains.torque_limit_nm), gains.torque_limit_nm)

    q6_goal = float(q[5] + gains.alpha_rad_per_nm * tau[5])  # eq. 2.1
    task_torque = tau - tau_damping - tau_gravity
    if extra:
        # Repulsion and null-space torque follow the state, not the setpoint: they must
        # not fade out into the next setpoint. Nor does the shared load: the magnet lets
        # go at once, so the wall stops carrying it at once, and the joints take the
        # weight back in that same tick (a torque step that matches a load step).
        task_torque = task_torque - tau_avoid - tau_red - tau_share
    # Built field by field: dataclasses.replace costs more than the rest of the bookkeeping.
    new_memory = Memory(
        stage=stage,
        target=mem.target,
        t_stage_s=t if transition is not None else mem.t_stage_s,
        integral=integral,
        constant_nm=constant,
        fade_nm=mem.fade_nm,
        fade_start_s=mem.fade_start_s,
        steady_since_s=steady_since if stage is Stage.APPROACH else None,
        last_t_s=t,
        last_errors=(pos_err, ori_err),
        p_virtual_m=p_virtual,
        y_virtual=y_virtual,
        hold_pose=mem.hold_pose,
        latch_allowed=mem.latch_allowed,
        task_torque_nm=task_torque,
        waypoints=mem.waypoints,
        waypoint_index=waypoint_index,
        waypoint_since_s=waypoint_since,
        t_leg_s=t_leg,
        share_anchor_m=share_anchor,
        share_force_n=share_full,
        share_lost=share_lost,
        avoid_q_rad=avoid_q,
        avoid_slack_m=avoid_slack,
        avoid_key=(gains.avoidance, avoid) if avoid is not None else None,
        avoid_min_clearance_m=avoid_min,
    )
    command = ControlCommand(torque_nm=tau, q6_goal_rad=q6_goal, magnet_on=new_memory.magnet_on)
    diagnostics = Diagnostics(
        stage=stage,
        transition=transition,
        position_error_m=pos_err,
        orientation_error_rad=ori_err,
        e_p_world_m=e_target,
        tau_spring_nm=tau_spring,
        tau_damping_nm=tau_damping,
        tau_gravity_nm=tau_gravity,
        tau_integral_nm=tau_integral,
        tau_integral_position_nm=tau_i_pos,
        tau_integral_orientation_nm=tau_i_ori,
        tau_constant_nm=tau_constant,
        tau_total_nm=tau,
        saturated=saturated,
        within_margin=within,
        ramp_done=ramp_done,
        p_ee_world_m=p_ee.copy(),
        R_world_ee=R_ee.copy(),
        tau_avoidance_nm=tau_avoid,
        tau_redundancy_nm=tau_red,
        tau_load_share_nm=tau_share,
        min_clearance_m=min_clearance,
        active_pairs=active_pairs,
        waypoint_index=waypoint_index,
        waypoint_count=len(mem.waypoints),
        p_goal_world_m=p_goal,
        joint2_gravity_nm=g2,
        load_share_force_n=share_force,
    )
    return command, new_memory, diagnostics
