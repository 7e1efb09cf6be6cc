"""Goal configurations of a wall setpoint: the IK branches of the 5-DOF task, checked and ranked.

The task puts the tool point at ``target.p_desired_world_m`` with the tool y-axis along
``target.y_desired_world``; the rotation about the tool axis is free, so the 6-joint arm
keeps a one-dimensional family of solutions in each branch. Branches are found by
solving from a fixed set of initial guesses (:func:`seed_configurations`: J1 toward the
point and turned by π, shoulder low/middle/high, elbow up/down, wrist up/down, wrist
rolled, and a few seeded random ones) with :func:`controller.ik.solve_tool_pose`,
each guess on its own (no restarts), so the set of goals depends on the point only,
never on the pose the arm happens to be in. That is the cure of a known bug: the
reachability check of :func:`controller.target.wall_target` starts its IK from the
present pose (``q_hint_rad``) and restarts from random guesses only if that first
guess fails, so the same point could be judged reachable from one pose and out of
reach (or "reachable only through a collision") from another; here the start pose only
enters the ranking (travel).

A goal is kept if it converged, lies :attr:`GoalParams.limit_margin_rad` inside the
joint limits, and has clearance (surface distance minus the class margin of
:class:`~controller.avoidance.AvoidanceParams`) at least :attr:`GoalParams.goal_margin_m`
with the setpoint wall released around the setpoint (C.2). Where the solutions as found
give no goal, the colliding ones are moved along their task's null space toward more
clearance and tried again (:func:`clearer_goal`: the IK lands on one pose of a
one-parameter family, and low on the side walls, below the rail, the pose it lands on
may graze the carriage body where a neighbour keeps the margins); a point that has
goals without the move keeps exactly those. Each kept goal also needs a
pre-pose: the tool :attr:`GoalParams.pre_distance_m` out along the wall normal (else one
of :attr:`GoalParams.pre_distances_m`), reached by following the straight line out from
the goal in steps of at most 2 cm (IK seeded from the previous step, so the pre-pose is
on the goal's branch; a step whose IK does not converge or turns a joint more than
:attr:`GoalParams.leg_branch_rad` is halved down to :attr:`GoalParams.leg_min_step_m`,
since near a wrist singularity the joints turn fast along a straight line without
leaving the branch), every step and the joint-space segment between steps clear (wall
released), and the pre-pose itself clear of everything with the setpoint wall *not*
released (the transit arrives there): by :attr:`GoalParams.pre_margin_m`, the transit's
margin, if a leg of some length has such a pre-pose; else by at least
:attr:`GoalParams.goal_margin_m`, the margin of the goal and the leg (near a wall with a
pipe the arm must come that close to reach the wall at all; the planner then relaxes
the transit's margin around that pre-pose, as around a start inside it, see
:mod:`controller.planner`). Goals are ranked
by :func:`goal_cost`, best first; duplicates (same branch name, or within
:attr:`GoalParams.duplicate_rad` of a better goal) are dropped.

A refusal (:meth:`GoalSearch.refusal`) names the check that failed with its own numbers:
no IK branch (the best residual), every goal inside a clearance (the pair, its distance
from contact against the distance the check needed), or no last leg, where each goal's
nearest attempt is a :class:`LegFailure` (``"ik"``: reach or a joint limit on the way
out, with the residual; ``"branch"``: the joint and its step; ``"segment"`` /
``"pre_pose"``: the pair against what that check needed).

No fallback shorter than 6 cm is tried: at 6 cm the tool body (capsule end 6 cm behind
the face, 4 cm radius) is 9 cm from the setpoint wall, just the repulsion's 8 cm critical
distance plus its 1 cm margin (the argument of ``pre_distance_m``, at its limit); and on
points drawn within 0.5 m of the shoulder on every wall (800, seed 2) a
4 cm or 3 cm fallback accepted none more (the two legs still refused there have their
pre-pose too near a pipe, which a shorter leg only brings nearer the wall).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.collision import CollisionData, CollisionModel, PairClearance, Release
from controller.errors import UnreachableTargetError
from controller.ik import IKResult, solve_tool_pose
from controller.model import NQ, ArmModel
from controller.path import GoalConfiguration
from controller.target import Target

FloatArray = npt.NDArray[np.float64]

#: The joint whose servos (two MX-106) hold the arm against gravity and overheat.
J2 = 1
#: IK tolerances for goals and the last leg [m], [rad] (tighter than the report's 2 cm /
#: 10° margins: a goal is where the law will be pulled).
IK_TOLERANCE_M = 1e-3
IK_TOLERANCE_RAD = math.radians(0.5)


@dataclass(frozen=True, kw_only=True)
class GoalParams:
    """How goals are searched, checked and ranked. Validated at construction.

    Attributes:
        goal_margin_m: Clearance kept at the goal and along the last leg, beyond the
            class margins, the setpoint wall released [m], >= 0.
        pre_margin_m: Clearance wanted at the pre-pose, beyond the class margins, nothing
            released (the transit's margin) [m], >= 0. A pre-pose below it but at least
            ``goal_margin_m`` (plus the slack) is accepted when no leg length has one
            that keeps it (:attr:`GoalCandidate.pre_clearance_m` tells).
        limit_margin_rad: Distance kept from the joint limits [rad], >= 0.
        pre_distance_m: Length of the straight last leg along the wall normal [m], > 0.
            0.08 m: at the pre-pose the tool body (capsule end 6 cm behind the face, 4 cm
            radius) is 11 cm from the setpoint wall with the 1 cm standoff, beyond the
            repulsion's 8 cm critical distance plus its 1 cm margin, so the law starts its
            last leg with no force from that wall; and the leg stays short (it is flown
            by the law's straight ramp, unplanned) and within the small stroke's 10 cm.
        pre_distances_m: Fallback lengths tried, in order, if ``pre_distance_m`` fails
            (a setpoint in a corner may not have room for the full leg) [m].
        leg_step_m: Step of the last leg's IK continuation [m], > 0 (each step's joint
            segment is checked in full; the step only has to keep the IK on its branch).
        leg_min_step_m: Finest step of that continuation [m], in (0, ``leg_step_m``]. A
            step whose IK does not converge or turns a joint by more than
            ``leg_branch_rad`` is halved down to this before the leg is refused: near a
            wrist singularity the joints turn fast along a straight tool line (J5 turns
            about 0.5 rad over the first 2 cm out of shell (1.924, 1.315), under 0.08 rad
            per 2 mm step: one branch followed continuously, which the fixed 2 cm step
            took for a jump).
            2.5 mm: a joint still turning more than 0.25 rad there (100 rad/m) has left
            its branch.
        max_goals: Goal branches kept at most (the best by cost; the planner tries them in
            order, a replan takes the next), >= 1.
        leg_branch_rad: Largest joint step between two continuation steps (max-norm);
            larger means the IK jumped to another branch [rad], > 0.
        resolution_rad: Finest step of the segment checks (:meth:`CollisionModel.segment_clear`)
            [rad], > 0.
        random_seeds: Seeded random initial guesses beside the structured ones.
        seed: Seed of those.
        duplicate_rad: Two goals closer than this (max-norm) are one [rad].
        iterations: IK iterations per initial guess in the first round (most guesses
            that converge at all do so within 30).
        refine_iterations: Further iterations for the guesses that ended within
            ``refine_within_m`` of the point.
        refine_within_m: See ``refine_iterations`` [m].
        j2_torque_ref_nm: J2 gravity torque that costs 1 [N·m]: a third of the MX-106
            pair's stall torque, about what the pair holds for a dwell of minutes without
            reaching its 80 °C limit.
        clearance_ref_m: Clearance below which a goal pays, linearly up to 1 at 0 [m].
        limit_ref_rad: Joint-limit margin below which a goal pays, linearly up to 1 [rad].
        travel_weight: Cost of π rad of travel (max-norm) from the start.
        clear_goals: Where the solutions as found give no goal, the colliding ones
            moved along their task's null space toward more clearance (the best first;
            0: none) and tried again (see :func:`clearer_goal`): a solution is one pose
            of a one-parameter family (the rotation about the tool axis is free), and
            the one an initial guess lands on may graze the carriage body where a
            neighbour of it does not.
        clear_from_m: Only solutions at most this far inside the goal margin are moved
            [m], >= 0 (deeper ones are another branch's business; the null space moves
            a link a few cm).
        clear_iterations: Gradient steps at most per moved solution, >= 0.
        clear_step_rad: First step of each line search (max-norm) [rad], > 0.
    """

    goal_margin_m: float = 0.005
    pre_margin_m: float = 0.02
    limit_margin_rad: float = 0.05
    pre_distance_m: float = 0.08
    pre_distances_m: tuple[float, ...] = (0.10, 0.06)
    leg_step_m: float = 0.02
    leg_min_step_m: float = 0.0025
    leg_branch_rad: float = 0.25
    resolution_rad: float = 0.002
    random_seeds: int = 8
    max_goals: int = 5
    seed: int = 0
    duplicate_rad: float = 0.3
    iterations: int = 30
    refine_iterations: int = 120
    refine_within_m: float = 0.05
    j2_torque_ref_nm: float = 5.0
    clearance_ref_m: float = 0.05
    limit_ref_rad: float = 0.3
    travel_weight: float = 0.5
    clear_goals: int = 3
    clear_from_m: float = 0.05
    clear_iterations: int = 25
    clear_step_rad: float = 0.1
    _weights: tuple[float, float, float] = field(default=(1.0, 1.0, 0.5), repr=False)

    def __post_init__(self) -> None:
        for name in (
            "goal_margin_m",
            "pre_margin_m",
            "limit_margin_rad",
            "travel_weight",
            "clear_from_m",
        ):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        for name in (
            "pre_distance_m",
            "leg_step_m",
            "leg_min_step_m",
            "leg_branch_rad",
            "resolution_rad",
            "duplicate_rad",
            "j2_torque_ref_nm",
            "clearance_ref_m",
            "limit_ref_rad",
            "clear_step_rad",
        ):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if any(not (math.isfinite(d) and d > 0.0) for d in self.pre_distances_m):
            raise ValueError(f"pre_distances_m must be finite and > 0, got {self.pre_distances_m}")
        if self.leg_min_step_m > self.leg_step_m:
            raise ValueError(
                f"leg_min_step_m must be <= leg_step_m, got {self.leg_min_step_m} > "
                f"{self.leg_step_m}"
            )
        if self.max_goals < 1:
            raise ValueError(f"max_goals must be >= 1, got {self.max_goals}")
        if self.random_seeds < 0 or self.iterations < 1 or self.refine_iterations < 0:
            raise ValueError("random_seeds and refine_iterations must be >= 0, iterations >= 1")
        if self.clear_goals < 0 or self.clear_iterations < 0:
            raise ValueError("clear_goals and clear_iterations must be >= 0")


@dataclass(frozen=True, kw_only=True, eq=False)
class GoalCandidate:
    """A goal with its pre-pose and the last leg between them.

    Attributes:
        goal: The goal configuration (tool at the setpoint).
        q_pre_rad: The pre-pose [rad], shape (6,).
        pre_distance_m: The tool's distance out along the normal at the pre-pose [m].
        leg_q_rad: Configurations along the straight last leg, pre-pose first, goal
            last [rad], shape (K, 6); consecutive ones joined by checked segments.
        leg_clearance_m: Smallest clearance along the leg (wall released) [m].
        pre_clearance_m: Clearance of the pre-pose, nothing released [m]: at least
            ``pre_margin_m`` plus the slack where a leg length allowed it, else at least
            ``goal_margin_m`` plus the slack (the planner relaxes the transit's margin
            around it).
    """

    goal: GoalConfiguration
    q_pre_rad: FloatArray
    pre_distance_m: float
    leg_q_rad: FloatArray
    leg_clearance_m: float
    pre_clearance_m: float


def goal_cost(
    *,
    clearance_m: float,
    limit_margin_rad: float,
    j2_gravity_nm: float,
    travel_rad: float,
    params: GoalParams | None = None,
) -> float:
    """The ranking cost of a goal (lower is better), a sum of four dimensionless terms:

    * ``|τ_J2| / j2_torque_ref_nm``: the gravity torque J2's two servos hold for the
      whole dwell at the wall (they are the ones that overheat, report sec. 7);
    * ``max(0, 1 − clearance / clearance_ref_m)``: a goal that leaves the links less
      than 5 cm from anything pays, up to 1 at the margin (the law's repulsion acts
      within 8 cm; the nearer, the more it fights the spring at the wall);
    * ``0.5 · max(0, 1 − limit_margin / limit_ref_rad)``: a joint within 0.3 rad of a
      limit pays, up to 0.5 at the limit margin (joint-limit avoidance works against the
      wall task there);
    * ``travel_weight · travel / π``: joint-space distance (max-norm) from the start,
      0.5 per π rad (a shorter path, less to go wrong).
    """
    p = GoalParams() if params is None else params
    w_j2, w_clear, w_limit = p._weights
    return float(
        w_j2 * abs(j2_gravity_nm) / p.j2_torque_ref_nm
        + w_clear * max(0.0, 1.0 - clearance_m / p.clearance_ref_m)
        + w_limit * max(0.0, 1.0 - limit_margin_rad / p.limit_ref_rad)
        + p.travel_weight * travel_rad / math.pi
    )


def branch_name(arm: ArmModel, q_rad: FloatArray, p_target_world_m: FloatArray) -> str:
    """The branch of a goal: J1 ``front`` (the arm turned toward the point, within π/2)
    or ``back`` (turned away by about π, reaching over the shoulder), ``elbow-up`` /
    ``elbow-down`` (sign of J3; positive lifts), ``wrist-up`` / ``wrist-down`` (sign of
    J5), and ``rolled`` when the forearm roll J4 is beyond ±π/2."""
    p_base = arm.T_world_base.actInv(np.asarray(p_target_world_m, dtype=np.float64))
    heading = math.atan2(float(p_base[1]), float(p_base[0]))
    d1 = math.remainder(float(q_rad[0]) - heading, 2.0 * math.pi)
    parts = [
        "front" if abs(d1) <= math.pi / 2 else "back",
        "elbow-up" if q_rad[2] >= 0.0 else "elbow-down",
        "wrist-up" if q_rad[4] >= 0.0 else "wrist-down",
    ]
    if abs(float(q_rad[3])) > math.pi / 2:
        parts.append("rolled")
    return " ".join(parts)


def seed_configurations(
    arm: ArmModel, p_target_world_m: npt.ArrayLike, *, random_seeds: int, seed: int
) -> FloatArray:
    """The initial guesses of the branch search, shape (N, 6): J1 toward the point and
    turned by π; J2 low, middle and high; J3 up and down; J5 up and down; J4 at 0, and a
    rolled pair (J4 = π/2) at a middle shoulder; then ``random_seeds`` uniform guesses
    from ``seed``. All within the limits. Depends on the point only."""
    p_base = arm.T_world_base.actInv(np.asarray(p_target_world_m, dtype=np.float64))
    heading = math.atan2(float(p_base[1]), float(p_base[0]))
    lo, hi = arm.q_min_rad, arm.q_max_rad
    guesses: list[FloatArray] = []
    for j1 in (heading, math.remainder(heading + math.pi, 2.0 * math.pi)):
        for j2 in (0.0, 1.1):
            for j3 in (-1.4, 1.4):
                for j5 in (-1.0, 1.0):
                    guesses.append(np.array([j1, j2, j3, 0.0, j5, 0.0]))
        for j3 in (-1.4, 1.4):
            guesses.append(np.array([j1, 0.5, j3, math.pi / 2, 1.0, 0.0]))
    rng = np.random.default_rng(seed)
    guesses += [rng.uniform(lo, hi) for _ in range(random_seeds)]
    return np.clip(np.array(guesses), lo, hi)


#: Which check of a last leg failed (see :class:`LegFailure`).
LegFailureKind = Literal["ik", "branch", "segment", "pre_pose"]
#: The kinds of :class:`LegFailure`, in the order the checks of a leg run.
LEG_FAILURE_KINDS: tuple[LegFailureKind, ...] = ("ik", "branch", "segment", "pre_pose")


@dataclass(frozen=True, kw_only=True, eq=False)
class LegFailure:
    """Why one attempt at the straight last leg failed: the first check that did.

    Attributes:
        kind: Which check: ``"ik"`` (the IK continuation out along the normal did not
            converge: beyond the arm's reach, a joint at its limit, or no solution near
            the previous step), ``"branch"`` (it converged only with a joint step larger
            than ``leg_branch_rad`` even at ``leg_min_step_m``: another branch),
            ``"segment"`` (the joint segment between two steps comes within the goal
            margin, wall released) or ``"pre_pose"`` (the pre-pose is not clear of
            everything, wall not released, by the goal margin plus the slack: the least a
            pre-pose may keep).
        leg_m: Length of the leg tried [m].
        out_m: How far out along the normal the leg got: the last good step [m] (the
            failing step ends ``step_m`` farther; for ``"pre_pose"`` it is ``leg_m``).
        step_m: Length of the failing step [m] (0 for ``"pre_pose"``).
        q_rad: The configuration at ``out_m``: the last good step, the pre-pose for
            ``"pre_pose"`` [rad], shape (6,), read-only.
        residual_m: ``"ik"``: position residual at the failing step's point [m].
        residual_rad: ``"ik"``: tool-axis residual there [rad].
        reach_m: ``"ik"``: how far that point lies beyond the arm's chain [m] (0 within).
        joints_at_limit: ``"ik"``, ``"branch"``: joints (0-based) the IK left on their
            limit (``limit_margin_rad`` inside the range).
        joint: ``"branch"``: the joint that turned most (0-based), else -1.
        joint_step_rad: ``"branch"``: how far it turned in the failing step [rad].
        pair: ``"segment"``, ``"pre_pose"``: the pair with the smallest clearance where
            the check refused (the segment's sample below the margin; the pre-pose).
        needed_m: ``"segment"``, ``"pre_pose"``: the clearance the check needs beyond
            the pair's margin [m] (``goal_margin_m`` plus the slack).
        slack_m: Of ``needed_m``, the slack of the check's resolution [m]
            (:meth:`CollisionModel.resolution_slack_m`).
    """

    kind: LegFailureKind
    leg_m: float
    out_m: float
    step_m: float = 0.0
    q_rad: FloatArray
    residual_m: float = 0.0
    residual_rad: float = 0.0
    reach_m: float = 0.0
    joints_at_limit: tuple[int, ...] = ()
    joint: int = -1
    joint_step_rad: float = 0.0
    pair: PairClearance | None = None
    needed_m: float = 0.0
    slack_m: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in LEG_FAILURE_KINDS:
            raise ValueError(f"kind must be one of {LEG_FAILURE_KINDS}, got {self.kind!r}")
        if self.kind in ("segment", "pre_pose") and self.pair is None:
            raise ValueError(f"a {self.kind!r} failure needs its pair")
        if self.kind == "branch" and self.joint < 0:
            raise ValueError("a 'branch' failure needs its joint")

    def progress(self) -> tuple[bool, float, int, float]:
        """Sort key: how near this attempt came to a leg (larger is nearer). A pre-pose
        failure (the whole leg was fine) beats any other; then how far out the leg got,
        the later check, and the smaller shortfall (clearance, residual, joint step)."""
        if self.pair is not None:
            short = self.needed_m - self.pair.clearance_m
        else:
            short = self.residual_m + self.reach_m + self.joint_step_rad
        done = self.kind == "pre_pose"
        return (done, 0.0 if done else self.out_m, LEG_FAILURE_KINDS.index(self.kind), -short)

    def describe(self, leg_branch_rad: float) -> str:
        """The cause in words, with the numbers of the check that failed."""
        if self.kind == "pre_pose":
            assert self.pair is not None
            return (
                f"at the pre-pose {self.leg_m * 100:.1f} cm out, where the transit arrives "
                "with the setpoint wall not released, "
                f"{_pair_text(self.pair, self.needed_m, self.slack_m)}"
            )
        start = f"{self.out_m * 100:.1f} cm out" if self.out_m > 0.0 else "the goal"
        end = f"{(self.out_m + self.step_m) * 100:.1f} cm out"
        if self.kind == "segment":
            assert self.pair is not None
            return (
                f"between {start} and {end} along the wall normal (wall released), "
                f"{_pair_text(self.pair, self.needed_m, self.slack_m)}"
            )
        limits = _joint_list(self.joints_at_limit)
        its = "its" if len(self.joints_at_limit) == 1 else "their"
        if self.kind == "branch":
            turned, most = _pair_of_numbers(
                self.joint_step_rad, leg_branch_rad, scale=1.0, decimals=2
            )
            return (
                f"the IK backing the tool out along the wall normal leaves its branch: the "
                f"{self.step_m * 1000:.1f} mm step from {start} to {end} turns "
                f"J{self.joint + 1} by {turned} rad (at most {most} rad per step)"
                + (f", {limits} at {its} limit" if limits else "")
            )
        miss = (
            f"misses it by {self.residual_m * 100:.1f} cm and "
            f"{math.degrees(self.residual_rad):.1f}°"
        )
        if self.reach_m > 0.0:
            why = f"that point is {self.reach_m * 100:.1f} cm beyond the arm's reach"
        elif limits:
            why = f"with {limits} at {its} limit the IK {miss}"
        else:
            why = f"the IK from the previous step {miss}"
        return f"the tool cannot back out along the wall normal beyond {start}: at {end} {why}"

    def advice(self) -> str:
        """What the operator can do about it."""
        if self.pair is not None:
            return (
                f"pick a point farther from the {self.pair.obstacle.replace('_', ' ')} or "
                "move the carriage along the rail"
            )
        if self.kind == "ik" and self.reach_m > 0.0:
            return (
                "move the carriage along the rail toward the point or pick a point nearer the arm"
            )
        return "move the carriage along the rail or pick a point a few cm away"


@dataclass(frozen=True, kw_only=True)
class GoalSearch:
    """What the branch search found, kept and refused (for the reason of a refusal).

    Attributes:
        candidates: The kept goals with their pre-poses, best first.
        converged: Configurations that solved the task (within the limits), any clearance.
        best_miss_m: Position residual of the best unconverged solution [m].
        best_miss_rad: Its axis residual [rad].
        colliding: For each converged goal dropped for a collision, its nearest pair.
        goal_margin_m: The clearance a goal needed beyond the pairs' margins [m].
        leg_blocked: For each clear goal dropped for its last leg, the failure of its
            attempt that came nearest (:meth:`LegFailure.progress`).
        leg_branch_rad: The continuation's largest joint step (for the reason) [rad].
    """

    candidates: tuple[GoalCandidate, ...]
    converged: int
    best_miss_m: float
    best_miss_rad: float
    colliding: tuple[PairClearance, ...]
    goal_margin_m: float
    leg_blocked: tuple[LegFailure, ...]
    leg_branch_rad: float

    def refusal(self, target: Target) -> UnreachableTargetError:
        """Why there is no goal, as an error the user can act on."""
        where = f"{target.wall} at u={target.u_m:.3f} m, v={target.v_m:.3f} m"
        if not self.converged:
            return UnreachableTargetError(
                f"{where}: no IK branch within the joint limits reaches it (the best misses "
                f"by {self.best_miss_m * 100:.1f} cm and {math.degrees(self.best_miss_rad):.1f}°); "
                "move the carriage along the rail or pick a point nearer the arm",
                residual_m=self.best_miss_m,
                residual_rad=self.best_miss_rad,
            )
        if not self.leg_blocked:
            worst = max(self.colliding, key=lambda p: p.clearance_m)
            return UnreachableTargetError(
                f"{where}: every branch collides ({self.converged} IK solutions): in the best "
                f"of them {_pair_text(worst, self.goal_margin_m)}; move the carriage along the "
                f"rail or pick a point farther from the {worst.obstacle.replace('_', ' ')}",
                residual_m=0.0,
                residual_rad=0.0,
            )
        best = max(self.leg_blocked, key=LegFailure.progress)
        counts = [
            (kind, sum(f.kind == kind for f in self.leg_blocked)) for kind in LEG_FAILURE_KINDS
        ]
        tally = ", ".join(f"{n} {_KIND_WORDS[kind][n != 1]}" for kind, n in counts if n)
        return UnreachableTargetError(
            f"{where}: the goal poses are clear but there is no straight approach along the "
            f"wall normal ({len(self.leg_blocked)} goal poses tried: {tally}); the nearest: "
            f"{best.describe(self.leg_branch_rad)}; {best.advice()}",
            residual_m=0.0,
            residual_rad=0.0,
        )


#: How the refusal counts the failures of each kind.
_KIND_WORDS = {
    "ik": ("IK failure", "IK failures"),
    "branch": ("IK branch jump", "IK branch jumps"),
    "segment": ("leg too close", "legs too close"),
    "pre_pose": ("pre-pose too close", "pre-poses too close"),
}


def _pair_text(p: PairClearance, needed_m: float, slack_m: float = 0.0) -> str:
    """``"<pair> is X cm from contact, needs Y cm from contact (its M cm margin + N cm)"``:
    the surface distance against the distance the check needed, printed fine enough
    that X < Y shows whenever it holds (the check failed). ``needed_m`` is beyond the
    pair's margin and includes ``slack_m``, the check's resolution slack, named apart."""
    margin_m = p.distance_m - p.clearance_m
    distance, need = _pair_of_numbers(p.distance_m, margin_m + needed_m, scale=100.0)
    parts = f"its {margin_m * 100:.1f} cm margin + {(needed_m - slack_m) * 100:.1f} cm"
    if slack_m > 0.0:
        parts += f" + {slack_m * 100:.1f} cm for the check's resolution"
    needs = f"needs {need} cm from contact ({parts})"
    if p.distance_m < 0.0:
        return f"{p.name} overlaps by {-p.distance_m * 100:.1f} cm, {needs}"
    return f"{p.name} is {distance} cm from contact, {needs}"


def _pair_of_numbers(a: float, b: float, *, scale: float, decimals: int = 1) -> tuple[str, str]:
    """``a·scale`` and ``b·scale`` with ``decimals`` or up to 3 more: the fewest that keep
    ``a < b`` (or ``a > b``) visible after rounding, so a sentence never says "0.25 rad,
    more than 0.25"."""
    for d in range(decimals, decimals + 4):
        sa, sb = f"{a * scale:.{d}f}", f"{b * scale:.{d}f}"
        if (float(sa) < float(sb)) == (a < b) and (float(sa) > float(sb)) == (a > b):
            break
    return sa, sb


def _joint_list(joints: tuple[int, ...]) -> str:
    return " and ".join(f"J{j + 1}" for j in joints)


def find_goals(
    arm: ArmModel,
    collision: CollisionModel,
    target: Target,
    q_start_rad: npt.ArrayLike,
    *,
    data: pin.Data | None = None,
    collision_data: CollisionData | None = None,
    params: GoalParams | None = None,
) -> GoalSearch:
    """Every collision-free goal branch of ``target`` with its pre-pose, best first.

    Deterministic: the same point gives the same goals whatever ``q_start_rad`` (which
    only enters the ranking, as the travel term).

    Args:
        arm: The arm model (mounted where ``collision`` expects it).
        collision: The compartment's collision model.
        target: The validated wall setpoint.
        q_start_rad: Where the arm starts [rad], shape (6,).
        data: The caller's ``pin.Data`` for IK (a fresh one if None).
        collision_data: The caller's collision data (a fresh one if None).
        params: Search, checks and ranking.
    """
    p = GoalParams() if params is None else params
    data = arm.create_data() if data is None else data
    cdata = collision.create_data() if collision_data is None else collision_data
    q_start = np.asarray(q_start_rad, dtype=np.float64).reshape(NQ)
    release = collision.release_for(target.wall, target.p_wall_world_m)
    lo = arm.q_min_rad + p.limit_margin_rad
    hi = arm.q_max_rad - p.limit_margin_rad
    solutions: list[FloatArray] = []
    best_miss = (math.inf, math.inf)
    reach_miss = _reach_miss_m(arm, data, target.p_desired_world_m, target.y_desired_world)
    guesses = seed_configurations(
        arm, target.p_desired_world_m, random_seeds=p.random_seeds, seed=p.seed
    )
    if reach_miss > 0.0:
        guesses = guesses[:0]  # beyond the arm's reach: no IK to try
        best_miss = (reach_miss, math.nan)

    def solve(q_init: FloatArray, iterations: int) -> IKResult:
        return solve_tool_pose(
            arm,
            data,
            target.p_desired_world_m,
            target.y_desired_world,
            q_init_rad=q_init,
            restarts=0,
            iterations=iterations,
            tolerance_m=IK_TOLERANCE_M,
            tolerance_rad=IK_TOLERANCE_RAD,
            margin_rad=p.limit_margin_rad,
        )

    for guess in guesses:
        ik = solve(guess, p.iterations)
        if not ik.converged and ik.position_error_m < p.refine_within_m:
            ik = solve(ik.q_rad, p.refine_iterations)
        if not ik.converged:
            miss = (ik.position_error_m, ik.axis_error_rad)
            if miss[0] + 0.1 * miss[1] < best_miss[0] + 0.1 * best_miss[1]:
                best_miss = miss
            continue
        q = np.clip(ik.q_rad, lo, hi)
        if any(float(np.max(np.abs(q - s))) < 1e-3 for s in solutions):
            continue
        solutions.append(q)
    clear: list[tuple[FloatArray, float]] = []
    grazing: list[tuple[float, FloatArray]] = []
    for q in solutions:
        clearance = collision.clearance(cdata, q, release=release)
        if clearance >= p.goal_margin_m:
            clear.append((q, clearance))
        else:
            grazing.append((clearance, q))
    candidates: list[GoalCandidate] = []
    leg_blocked: list[LegFailure] = []
    names: set[str] = set()

    def keep(pool: list[tuple[FloatArray, float]]) -> None:
        """Rank the clear solutions of ``pool`` and keep the best with a last leg."""
        scored: list[GoalConfiguration] = []
        for q, clearance in pool:
            limit_margin = float(np.min(np.minimum(q - arm.q_min_rad, arm.q_max_rad - q)))
            j2 = float(arm.gravity(data, q)[J2])
            travel = float(np.max(np.abs(q - q_start)))
            cost = goal_cost(
                clearance_m=clearance,
                limit_margin_rad=limit_margin,
                j2_gravity_nm=j2,
                travel_rad=travel,
                params=p,
            )
            scored.append(
                GoalConfiguration(
                    q_rad=_readonly(q),
                    branch=branch_name(arm, q, target.p_desired_world_m),
                    cost=cost,
                    clearance_m=clearance,
                    limit_margin_rad=limit_margin,
                    j2_gravity_nm=j2,
                    travel_rad=travel,
                )
            )
        scored.sort(key=lambda g: (g.cost, g.q_rad.tolist()))
        for goal in scored:
            if len(candidates) >= p.max_goals:
                break
            if goal.branch in names:
                continue
            if any(
                float(np.max(np.abs(goal.q_rad - c.goal.q_rad))) < p.duplicate_rad
                for c in candidates
            ):
                continue
            leg = _last_leg(arm, collision, data, cdata, target, goal.q_rad, release, p)
            if isinstance(leg, LegFailure):
                leg_blocked.append(leg)
                continue
            names.add(goal.branch)
            leg_q, pre_distance, leg_clearance, pre_clearance = leg
            candidates.append(
                GoalCandidate(
                    goal=goal,
                    q_pre_rad=_readonly(leg_q[0]),
                    pre_distance_m=pre_distance,
                    leg_q_rad=_readonly(leg_q),
                    leg_clearance_m=leg_clearance,
                    pre_clearance_m=pre_clearance,
                )
            )

    keep(clear)
    # Only where the solutions as found give no goal: the colliding ones, moved along
    # their null space (the goals of a point that has some are the same as before).
    grazing.sort(key=lambda cq: (-cq[0], cq[1].tolist()))
    moved: list[tuple[FloatArray, float]] = []
    colliding: list[PairClearance] = []
    for rank, (clearance, q) in enumerate(grazing):
        if (
            not candidates
            and rank < p.clear_goals
            and clearance >= p.goal_margin_m - p.clear_from_m
        ):
            q_moved, c_moved = clearer_goal(
                arm, collision, target, q, release, data=data, collision_data=cdata, params=p
            )
            if c_moved >= p.goal_margin_m:
                if not any(float(np.max(np.abs(q_moved - m))) < 1e-3 for m, _ in moved):
                    moved.append((q_moved, c_moved))
                continue
            if c_moved > clearance:  # the refusal names the nearer miss
                q = q_moved
        colliding.append(collision.nearest(cdata, q, release=release))
    keep(moved)
    return GoalSearch(
        candidates=tuple(candidates),
        converged=len(solutions),
        best_miss_m=best_miss[0] if not solutions else 0.0,
        best_miss_rad=best_miss[1] if not solutions else 0.0,
        colliding=tuple(colliding),
        goal_margin_m=p.goal_margin_m,
        leg_blocked=tuple(leg_blocked),
        leg_branch_rad=p.leg_branch_rad,
    )


#: Finest step of :func:`clearer_goal`'s line search (max-norm) [rad].
_CLEAR_MIN_STEP_RAD = 2e-3
#: Joint step of its finite-difference gradient [rad].
_CLEAR_FD_RAD = 1e-3


def clearer_goal(
    arm: ArmModel,
    collision: CollisionModel,
    target: Target,
    q_rad: npt.ArrayLike,
    release: Release | None,
    *,
    data: pin.Data,
    collision_data: CollisionData,
    params: GoalParams | None = None,
) -> tuple[FloatArray, float]:
    """A solution of ``target``'s goal task moved along the task's null space toward more
    clearance: ``(q, clearance)`` [rad], [m], the clearance with ``release``.

    The 5-DOF task (tool point and tool axis) leaves the 6-joint arm one degree of
    freedom, so every IK solution is one pose of a one-parameter family; the one an
    initial guess lands on may put the upper arm 1.3 cm from the carriage body where the
    goal needs 1.5 cm (its 1 cm margin + ``goal_margin_m``), while another pose of the
    same family (the wrist turned about the tool axis, the elbow lifted) keeps 2.4 cm
    (shell (2.0, 0.28) at carriage 0.95 m). Each step follows
    the clearance's gradient (finite differences) projected onto the null space of the
    task Jacobian, then puts the tool back on the task with the IK (a few iterations from
    there, so the pose stays on its family); a step is taken only if the clearance grows,
    else halved down to 2 mrad. It stops at ``goal_margin_m + pre_margin_m`` (clear
    enough: the margin the transit keeps), after ``clear_iterations`` steps, or where no
    step helps. The margins are the collision model's own: nothing is relaxed, the pose
    is only moved.

    Args:
        arm: The arm model.
        collision: The compartment's collision model.
        target: The setpoint (its desired tool point and axis).
        q_rad: A solution of the task [rad], shape (6,).
        release: The setpoint wall's hole, or None.
        data: The caller's ``pin.Data``.
        collision_data: The caller's collision data.
        params: ``clear_iterations``, ``clear_step_rad``, the margins and joint limits.
    """
    p = GoalParams() if params is None else params
    lo = arm.q_min_rad + p.limit_margin_rad
    hi = arm.q_max_rad - p.limit_margin_rad
    y_target = np.asarray(target.y_desired_world, dtype=np.float64)
    y_target = y_target / np.linalg.norm(y_target)
    q = np.clip(np.asarray(q_rad, dtype=np.float64), lo, hi)
    c = collision.clearance(collision_data, q, release=release)
    want = p.goal_margin_m + p.pre_margin_m
    step = p.clear_step_rad
    for _ in range(p.clear_iterations):
        if c >= want:
            break
        grad = np.empty(NQ)
        for j in range(NQ):
            h = _CLEAR_FD_RAD if q[j] + _CLEAR_FD_RAD <= hi[j] else -_CLEAR_FD_RAD
            qh = q.copy()
            qh[j] += h
            grad[j] = (collision.clearance(collision_data, qh, release=release) - c) / h
        y_ee = arm.forward(data, q).rotation[:, 1]
        J = arm.jacobian(data, q).copy()
        J[3:] = pin.skew(y_target) @ pin.skew(y_ee) @ J[3:]  # as solve_tool_pose
        d = grad - np.linalg.pinv(J, rcond=1e-4) @ (J @ grad)
        size = float(np.max(np.abs(d)))
        if size < 1e-9:
            break
        d /= size
        moved = False
        while step >= _CLEAR_MIN_STEP_RAD:
            ik = solve_tool_pose(
                arm,
                data,
                target.p_desired_world_m,
                y_target,
                q_init_rad=np.clip(q + step * d, lo, hi),
                restarts=0,
                iterations=40,
                tolerance_m=IK_TOLERANCE_M,
                tolerance_rad=IK_TOLERANCE_RAD,
                margin_rad=p.limit_margin_rad,
            )
            if ik.converged:
                c_new = collision.clearance(collision_data, ik.q_rad, release=release)
                if c_new > c:
                    q, c = np.clip(ik.q_rad, lo, hi), c_new
                    step = min(2.0 * step, p.clear_step_rad)
                    moved = True
                    break
            step *= 0.5
        if not moved:
            break
    return q, float(c)


def goal_configurations(
    arm: ArmModel,
    collision: CollisionModel,
    target: Target,
    q_start_rad: npt.ArrayLike,
    *,
    data: pin.Data | None = None,
    collision_data: CollisionData | None = None,
    params: GoalParams | None = None,
) -> tuple[GoalConfiguration, ...]:
    """The collision-free goal branches of ``target``, best first (see :func:`find_goals`).

    Raises:
        UnreachableTargetError: No branch: none within the joint limits, every one
            collides (naming the nearest pair), or none has a clear straight approach.
    """
    search = find_goals(
        arm, collision, target, q_start_rad, data=data, collision_data=collision_data, params=params
    )
    if not search.candidates:
        raise search.refusal(target)
    return tuple(c.goal for c in search.candidates)


def _last_leg(
    arm: ArmModel,
    collision: CollisionModel,
    data: pin.Data,
    cdata: CollisionData,
    target: Target,
    q_goal: FloatArray,
    release: Release,
    p: GoalParams,
) -> tuple[FloatArray, float, float, float] | LegFailure:
    """The straight last leg out of ``q_goal`` along the wall normal: its configurations
    (pre-pose first), its length, its smallest clearance and its pre-pose's clearance
    (nothing released); or, if no length of ``pre_distance_m`` and ``pre_distances_m``
    has one, the failure of the attempt that came nearest (:meth:`LegFailure.progress`).

    The lengths are tried in order and the first whose pre-pose keeps ``pre_margin_m``
    (the transit's margin) is taken; if none does, the leg whose pre-pose has the most
    clearance (at least ``goal_margin_m``; the first length on a tie)."""
    best: LegFailure | None = None
    relaxed: tuple[FloatArray, float, float, float] | None = None
    slack = collision.resolution_slack_m(p.resolution_rad)
    for distance in (p.pre_distance_m, *p.pre_distances_m):
        leg = _leg_attempt(arm, collision, data, cdata, target, q_goal, release, p, distance)
        if not isinstance(leg, LegFailure):
            if leg[3] >= p.pre_margin_m + slack:
                return leg
            if relaxed is None or leg[3] > relaxed[3]:
                relaxed = leg
            continue
        if best is None or leg.progress() > best.progress():
            best = leg
    if relaxed is not None:
        return relaxed
    assert best is not None
    return best


def _leg_attempt(
    arm: ArmModel,
    collision: CollisionModel,
    data: pin.Data,
    cdata: CollisionData,
    target: Target,
    q_goal: FloatArray,
    release: Release,
    p: GoalParams,
    distance: float,
) -> tuple[FloatArray, float, float, float] | LegFailure:
    """One attempt at a last leg of ``distance`` [m]: the IK continuation out along the
    normal (steps of at most ``leg_step_m``, halved down to ``leg_min_step_m`` where
    the IK does not converge or a joint turns more than ``leg_branch_rad``), each joint
    segment clear by ``goal_margin_m`` (wall released), then the pre-pose clear by
    ``goal_margin_m`` plus the resolution slack (nothing released; whether it keeps
    ``pre_margin_m`` is :func:`_last_leg`'s choice). Returns what
    :func:`_last_leg` does, or the first check that failed."""
    n = np.asarray(target.normal_world, dtype=np.float64)
    lo = arm.q_min_rad + p.limit_margin_rad
    hi = arm.q_max_rad - p.limit_margin_rad
    nominal = distance / max(1, math.ceil(distance / p.leg_step_m - 1e-9))
    qs = [q_goal]
    clearance = collision.clearance(cdata, q_goal, release=release)
    out, step = 0.0, nominal
    while out < distance:
        end = out + step if distance - (out + step) > 1e-9 else distance
        point = target.p_desired_world_m + end * n
        ik = solve_tool_pose(
            arm,
            data,
            point,
            target.y_desired_world,
            q_init_rad=qs[-1],
            restarts=0,
            iterations=60,
            tolerance_m=IK_TOLERANCE_M,
            tolerance_rad=IK_TOLERANCE_RAD,
            margin_rad=p.limit_margin_rad,
        )
        q = ik.q_rad
        dq = np.abs(q - qs[-1])
        if not ik.converged or float(np.max(dq)) > p.leg_branch_rad:
            if end - out > p.leg_min_step_m * (1.0 + 1e-9):
                step = max(0.5 * (end - out), p.leg_min_step_m)
                continue
            at_limit = tuple(j for j in range(NQ) if q[j] <= lo[j] + 1e-9 or q[j] >= hi[j] - 1e-9)
            if not ik.converged:
                return LegFailure(
                    kind="ik",
                    leg_m=distance,
                    out_m=out,
                    q_rad=_readonly(qs[-1]),
                    step_m=end - out,
                    residual_m=ik.position_error_m,
                    residual_rad=ik.axis_error_rad,
                    reach_m=_reach_miss_m(arm, data, point, target.y_desired_world),
                    joints_at_limit=at_limit,
                )
            joint = int(np.argmax(dq))
            return LegFailure(
                kind="branch",
                leg_m=distance,
                out_m=out,
                q_rad=_readonly(qs[-1]),
                step_m=end - out,
                joints_at_limit=at_limit,
                joint=joint,
                joint_step_rad=float(dq[joint]),
            )
        if not collision.segment_clear(
            cdata, qs[-1], q, p.goal_margin_m, p.resolution_rad, release=release
        ):
            q_near, slack = _segment_witness(
                collision, cdata, qs[-1], q, p.goal_margin_m, p.resolution_rad, release
            )
            return LegFailure(
                kind="segment",
                leg_m=distance,
                out_m=out,
                q_rad=_readonly(qs[-1]),
                step_m=end - out,
                pair=collision.nearest(cdata, q_near, release=release),
                needed_m=p.goal_margin_m + slack,
                slack_m=slack,
            )
        clearance = min(clearance, collision.clearance(cdata, q, release=release))
        qs.append(q)
        step = min(2.0 * (end - out), nominal)  # back up to the full step after a halving
        out = end
    slack = collision.resolution_slack_m(p.resolution_rad)
    pre_clearance = collision.clearance(cdata, qs[-1])
    if pre_clearance < p.goal_margin_m + slack:
        return LegFailure(
            kind="pre_pose",
            leg_m=distance,
            out_m=distance,
            q_rad=_readonly(qs[-1]),
            pair=collision.nearest(cdata, qs[-1]),
            needed_m=p.goal_margin_m + slack,
            slack_m=slack,
        )
    return np.array(qs[::-1]), float(distance), float(clearance), float(pre_clearance)


def _segment_witness(
    collision: CollisionModel,
    cdata: CollisionData,
    q_a: FloatArray,
    q_b: FloatArray,
    margin_m: float,
    resolution_rad: float,
    release: Release,
) -> tuple[FloatArray, float]:
    """Where :meth:`CollisionModel.segment_clear` refused the segment: the sample whose
    clearance was below ``margin_m`` plus its slack, and that slack [m]. The same
    conservative advancement (deterministic, so the same samples), returning the
    sample instead of a bool: the refusal's numbers are then the check's own."""
    dq = q_b - q_a
    span = float(np.max(np.abs(dq)))
    bound = collision.motion_bound_m(dq)
    if span == 0.0 or bound == 0.0:
        return q_a, 0.0
    min_dt = min(1.0, resolution_rad / span)
    slack = 0.5 * bound * min_dt
    lo, hi = 0.0, 1.0
    c_lo = collision.clearance(cdata, q_a, release=release)
    c_hi = collision.clearance(cdata, q_b, release=release)
    while True:
        if c_lo < margin_m + slack or c_hi < margin_m + slack:
            return (q_a + lo * dq if c_lo <= c_hi else q_a + hi * dq), slack
        step_lo = max((c_lo - margin_m) / bound, min_dt)
        step_hi = max((c_hi - margin_m) / bound, min_dt)
        if lo + step_lo >= hi - step_hi or hi - lo <= min_dt:
            # segment_clear accepts here; not reached after it refused. The nearer end.
            return (q_a + lo * dq if c_lo <= c_hi else q_a + hi * dq), slack
        if step_lo <= step_hi:
            lo += step_lo
            c_lo = collision.clearance(cdata, q_a + lo * dq, release=release)
        else:
            hi -= step_hi
            c_hi = collision.clearance(cdata, q_a + hi * dq, release=release)


def _reach_miss_m(
    arm: ArmModel, data: pin.Data, p_tool_world_m: npt.ArrayLike, y_tool_world: npt.ArrayLike
) -> float:
    """How far the wrist would have to reach beyond the arm's chain [m] to put the tool
    point at ``p_tool_world_m`` with its y-axis along ``y_tool_world`` (0 if it may
    reach; a quick refusal before any IK).

    With the tool axis given, the J6 origin must sit at the tool point minus the J6→tool
    offset along the tool axis (for this arm: 0.13 m straight back along the tool y-axis),
    and it is at most the chain length J2→J6 from the J2 origin, which the turret keeps
    on the J1 axis. For an arm of another shape (offsets not along those axes) the
    check is skipped (returns 0)."""
    q = arm.neutral()
    oMee = arm.forward(data, q)
    j2 = np.array(data.oMi[2].translation)
    offset_tool = oMee.actInv(np.array(data.oMi[6].translation))  # J6 origin, tool frame
    along = float(offset_tool[1])
    q[0] = 1.0
    arm.forward(data, q)
    j2_turned = np.array(data.oMi[2].translation)
    if (
        abs(float(offset_tool[0])) > 1e-9
        or abs(float(offset_tool[2])) > 1e-9
        or float(np.max(np.abs(j2_turned - j2))) > 1e-9
    ):
        return 0.0
    arm.forward(data, arm.neutral())
    chain = sum(
        float(np.linalg.norm(data.oMi[j + 1].translation - data.oMi[j].translation))
        for j in range(2, 6)
    )
    y = np.asarray(y_tool_world, dtype=np.float64)
    j6 = np.asarray(p_tool_world_m, dtype=np.float64) + along * y / np.linalg.norm(y)
    return max(0.0, float(np.linalg.norm(j6 - j2)) - chain - IK_TOLERANCE_M)


def _readonly(a: npt.ArrayLike) -> FloatArray:
    out = np.array(a, dtype=np.float64)
    out.flags.writeable = False
    return out
