"""Folding the arm so that one joint-2 servo can carry it (issue 18).

Joint 2 is driven by two servos that share its torque. With one of them lost, the
other must carry the whole gravity torque of joint 2, ``G₂(q)``, which for the
stretched arm is about 11 N·m while one MX-106 gives about 7 N·m for a few seconds and
4.4 N·m for good (``hardware.servos``). ``G₂`` is the weight of everything beyond
joint 2 times its horizontal lever about joint 2's axis: J3 (the elbow) and J5 (the
wrist pitch) shorten that lever by folding the forearm and the tool back toward the
shoulder; J4 is the forearm's roll and does not (it turns the wrist about the
forearm's own axis). So a fold moves J3 and J5 only and leaves J1, J2, J4 and J6 where
they are — joint 2, the weak one, is never asked to move.

:func:`fold_goal` picks the smallest such fold (max-norm joint motion) that brings the
load under a bound, keeps the tool from going down, and whose straight joint-space
segment from the present pose is collision-free with the planner's certified check
(:meth:`controller.collision.CollisionModel.segment_clear`); :func:`fold_path` times it.
Pure functions: no threads, no hardware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.collision import CollisionData, CollisionModel
from controller.model import NQ, ArmModel
from controller.park import timed_path
from controller.path import JointPath

FloatArray = npt.NDArray[np.float64]

#: The joints a fold moves (0-based: J3 and J5).
FOLD_JOINTS: tuple[int, int] = (2, 4)
#: Poses of a fold's segment check done in one piece (:meth:`FoldSearch.run` checks a
#: long segment in chunks over several calls, so that a call's work stays bounded).
SEGMENT_CHUNK_POSES = 5
#: Standard gravity [m/s²].
_G = 9.81


@dataclass(frozen=True, kw_only=True)
class FoldParams:
    """How a fold is searched for.

    Attributes:
        payload_margin_kg: Mass assumed at the tool beyond the nominal model when judging
            the load [kg]: the real arm carries a payload the URDF does not (the
            simulator draws 0.05–0.20 kg), and the fold's bound must hold for it.
        steps: Grid points per fold joint over its range (J3 and J5).
        max_fold_rad: Largest motion of a fold joint considered [rad].
        clearance_m: Clearance the fold's straight segment keeps from every obstacle [m].
        resolution_rad: The segment check's resolution [rad].
        max_tool_drop_m: The tool may end at most this much lower than it started [m]
            (a fold lifts or keeps the tool; it must not throw it down).
        speed_rad_s: Top joint speed of the timed fold [rad/s].
        accel_rad_s2: Its acceleration [rad/s²].
        sag_rad: The load bound must hold with joint 2 this much lower too [rad]: a live
            servo short of the load lets joint 2 sag while the fold moves, and a sag
            toward the horizontal lengthens the lever (measured on the simulator: a fold
            judged at the pose of the loss alone ended with joint 2 fallen 1 rad).
        joint2_peak_nm: What joint 2's live servo gives at most [N·m]: a fold's
            acceleration is limited so that its reaction on joint 2 (the mass matrix's
            coupling ``M₂ⱼ q̈ⱼ`` of J3 and J5) keeps joint 2's demand under it
            (:func:`fold_accel_rad_s2`).
        min_accel_rad_s2: A fold that would need a slower start than this to keep that
            is refused [rad/s²] (one that loads an already short joint 2: the way a fold
            once made it fall 0.72 m).
        short_reaction_nm: What a fold's start may add to an already short joint 2's
            load [N·m] (a fold that relieves it soon is worth a little more sag now).
        refuse_adding_start: Refuse a fold that would need a start slower than
            ``min_accel_rad_s2`` to keep those bounds; False: start it at that (the last
            resort, when no other fold exists and joint 2 falls anyway).
    """

    payload_margin_kg: float = 0.2
    steps: int = 33
    max_fold_rad: float = 2.5
    clearance_m: float = 0.005
    resolution_rad: float = 0.05
    max_tool_drop_m: float = 0.02
    speed_rad_s: float = 2.0
    accel_rad_s2: float = 10.0
    sag_rad: float = 0.3
    joint2_peak_nm: float = 7.0
    min_accel_rad_s2: float = 2.0
    refuse_adding_start: bool = True
    short_reaction_nm: float = 0.5

    def __post_init__(self) -> None:
        for name in (
            "payload_margin_kg",
            "clearance_m",
            "max_tool_drop_m",
            "sag_rad",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"FoldParams.{name} must be finite and >= 0, got {value!r}")
        for name in (
            "max_fold_rad",
            "resolution_rad",
            "speed_rad_s",
            "accel_rad_s2",
            "joint2_peak_nm",
            "min_accel_rad_s2",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"FoldParams.{name} must be finite and > 0, got {value!r}")
        if self.steps < 3:
            raise ValueError(f"FoldParams.steps must be >= 3, got {self.steps}")


@dataclass(frozen=True, kw_only=True)
class FoldGoal:
    """A fold found by :func:`fold_goal`.

    Attributes:
        q_rad: The folded pose [rad] (J3 and J5 changed only).
        load_nm: Its joint-2 load bound, :func:`joint2_load_nm`, the larger of the pose's
            and the pose's with joint 2 sagged by ``sag_rad`` [N·m].
        load_from_nm: The same bound at the start pose [N·m].
        motion_rad: Largest joint motion of the fold [rad].
        tool_rise_m: How much higher the tool is than it started [m] at its lowest along
            the fold's straight segment (≥ −max drop).
        accel_rad_s2: The fold's acceleration [rad/s²] (:func:`fold_accel_rad_s2`; the
            params' where it is larger).
    """

    q_rad: FloatArray
    load_nm: float
    load_from_nm: float
    motion_rad: float
    tool_rise_m: float
    accel_rad_s2: float = math.inf


def joint2_load_nm(
    arm: ArmModel, data: pin.Data, q_rad: npt.ArrayLike, payload_kg: float = 0.0
) -> float:
    """A bound on joint 2's gravity torque at ``q_rad`` [N·m]: ``|G₂(q)|`` of the nominal
    model plus ``payload_kg`` at the tool, on the side that adds to it.

    The payload's share is ``m g`` at the tool point through the linear part of the tool
    Jacobian: ``(J_vᵀ [0, 0, m g])₂``.
    """
    q = np.asarray(q_rad, dtype=np.float64)
    g2 = float(arm.gravity(data, q)[1])
    if payload_kg <= 0.0:
        return abs(g2)
    J = arm.jacobian(data, q)
    extra = float(J[:3, 1] @ np.array([0.0, 0.0, payload_kg * _G]))
    return abs(g2) + abs(extra)


#: Poses along a fold's straight segment at which the tool's height is checked (the
#: end's alone misses a fold whose tool dips on the way: measured 6.7 cm mid-fold for one
#: ending 4.5 cm lower).
PATH_SAMPLES = 8


def lowest_rise_m(
    arm: ArmModel, data: pin.Data, q_from_rad: FloatArray, q_to_rad: FloatArray, z0_m: float
) -> float:
    """How much higher than ``z0_m`` the tool is at its lowest along the straight joint
    segment from ``q_from_rad`` to ``q_to_rad`` [m] (negative: lower), sampled at
    :data:`PATH_SAMPLES` poses and the end."""
    lowest = math.inf
    for s in np.linspace(1.0 / PATH_SAMPLES, 1.0, PATH_SAMPLES):
        q = q_from_rad + s * (q_to_rad - q_from_rad)
        lowest = min(lowest, float(arm.forward(data, q).translation[2]) - z0_m)
    return lowest


def fold_accel_rad_s2(
    arm: ArmModel,
    data: pin.Data,
    q_from_rad: FloatArray,
    q_to_rad: FloatArray,
    load_from_nm: float,
    load_to_nm: float,
    params: FoldParams,
) -> float | None:
    """The fastest start and stop of the straight fold ``q_from → q_to`` whose reaction
    on joint 2 keeps its demand under ``joint2_peak_nm`` [rad/s²], at most the params'
    ``accel_rad_s2``; ``None`` if that needs less than ``min_accel_rad_s2``.

    Moving J3 and J5 along ``d`` (max-norm 1) at ``s̈`` asks joint 2, held still, for
    ``G₂ + (M(q) d)₂ s̈`` (the rigid-body equation, speeds small): the start (``+s̈`` at
    ``q_from``) and the stop (``−s̈`` at ``q_to``) each add to joint 2's load or take
    from it by the sign of ``(M d)₂`` against ``G₂``. Where it adds, ``s̈`` is bounded
    so that the load bound plus the reaction stays under the peak; an already short
    joint 2 (load above the peak) takes no adding start at all.
    """
    q0 = np.asarray(q_from_rad, dtype=np.float64)
    q1 = np.asarray(q_to_rad, dtype=np.float64)
    d = q1 - q0
    length = float(np.max(np.abs(d)))
    if length == 0.0:
        return params.accel_rad_s2
    d /= length
    accel = params.accel_rad_s2
    sign = math.copysign(1.0, float(arm.gravity(data, q0)[1]))
    for q, load, phase in ((q0, load_from_nm, 1.0), (q1, load_to_nm, -1.0)):
        adds = sign * phase * float((arm.mass_matrix(data, q) @ d)[1])
        if adds <= 0.0:
            continue
        room = params.joint2_peak_nm - load
        if room <= 0.0:
            room = params.short_reaction_nm
        if room <= 0.0 and params.refuse_adding_start:
            return None
        accel = min(accel, max(room, 0.0) / adds)
    if accel < params.min_accel_rad_s2:
        return None if params.refuse_adding_start else params.min_accel_rad_s2
    return accel


def fold_load_nm(
    arm: ArmModel,
    data: pin.Data,
    q_rad: npt.ArrayLike,
    params: FoldParams,
    *,
    q_from_rad: npt.ArrayLike,
) -> float:
    """The load bound a fold is judged by at ``q_rad`` [N·m]: :func:`joint2_load_nm` with
    the payload margin, the larger of the pose's and the pose's with joint 2 sagged by
    ``sag_rad`` the way gravity pulls it at ``q_from_rad`` (where the fold starts)."""
    q = np.asarray(q_rad, dtype=np.float64)
    sag = -math.copysign(params.sag_rad, float(arm.gravity(data, np.asarray(q_from_rad))[1]))
    plain = joint2_load_nm(arm, data, q, params.payload_margin_kg)
    sagged = q.copy()
    sagged[1] = np.clip(q[1] + sag, arm.q_min_rad[1], arm.q_max_rad[1])
    return max(plain, joint2_load_nm(arm, data, sagged, params.payload_margin_kg))


def judge_fold(
    arm: ArmModel,
    data: pin.Data,
    q_rad: FloatArray,
    fold_rad: FloatArray,
    bound_nm: float,
    max_tool_drop_m: float,
    params: FoldParams,
) -> FoldGoal | None:
    """A known fold, judged from the pose ``q_rad`` by every rule but the collision check
    (the caller's one segment check, :meth:`CollisionModel.segment_clear`, with
    ``params.clearance_m`` and ``params.resolution_rad``): J3 and J5 as in ``fold_rad``
    (clipped to their limits), the other joints where they are; its load bound
    (:func:`fold_load_nm`) at most ``bound_nm`` and below the start's, the tool at most
    ``max_tool_drop_m`` lower anywhere along the way, a start and stop
    (:func:`fold_accel_rad_s2`) that keep joint 2 under the peak. ``None`` if it moves
    nothing or fails a rule.

    For a fold found at a nearby pose (the standby fold of :mod:`server.degraded`, the
    previous sample of :class:`controller.j2guard.LossGuard`): one check instead of a
    search.
    """
    q = np.asarray(q_rad, dtype=np.float64)
    goal_q = q.copy()
    for j in FOLD_JOINTS:
        goal_q[j] = float(np.clip(fold_rad[j], arm.q_min_rad[j], arm.q_max_rad[j]))
    motion = float(np.max(np.abs(goal_q - q)))
    if motion == 0.0:
        return None
    load0 = fold_load_nm(arm, data, q, params, q_from_rad=q)
    load = fold_load_nm(arm, data, goal_q, params, q_from_rad=q)
    if load > bound_nm or load >= load0:
        return None
    z0 = float(arm.forward(data, q).translation[2])
    rise = lowest_rise_m(arm, data, q, goal_q, z0)
    if rise < -max_tool_drop_m:
        return None
    accel = fold_accel_rad_s2(arm, data, q, goal_q, load0, load, params)
    if accel is None:
        return None
    return FoldGoal(
        q_rad=goal_q,
        load_nm=load,
        load_from_nm=load0,
        motion_rad=motion,
        tool_rise_m=rise,
        accel_rad_s2=accel,
    )


@dataclass(frozen=True, kw_only=True)
class FoldStage:
    """One acceptable outcome of a fold search, in preference order.

    Attributes:
        bound_nm: Joint 2's load bound at the folded pose [N·m].
        max_tool_drop_m: How much lower the tool may end [m].
    """

    bound_nm: float
    max_tool_drop_m: float


class FoldSearch:
    """The smallest collision-free fold of J3 and J5 from ``q_rad`` for the first of
    ``stages`` that has one, found in slices (:meth:`run`) so that the caller's control
    loop keeps its period: candidates are visited smallest motion first (max-norm), each
    judged by its load bound (the pose's and the pose sagged by ``sag_rad``) and its tool
    height; a candidate that would improve on the best stage so far gets the certified
    straight-segment check (or, with ``straight=False``, a clearance check of the pose
    only, for a planner to find the way). The work is counted in candidates, not in
    seconds, so a search is deterministic.

    Args:
        arm, data: The nominal model and the caller's ``pin.Data``.
        collision, collision_data: The compartment's collision model and the caller's data.
        q_rad: The pose to fold from [rad].
        stages: Acceptable outcomes, best first.
        params: The grid, margins and fold timing.
        straight: Check the straight segment (else only the folded pose).
        first_found: Stop at the first clear candidate of any stage (the smallest fold
            that helps at all), instead of looking on for one of a better stage: when
            joint 2 is already sagging, time counts more than the stage.
    """

    def __init__(
        self,
        arm: ArmModel,
        data: pin.Data,
        collision: CollisionModel,
        collision_data: CollisionData,
        q_rad: npt.ArrayLike,
        stages: tuple[FoldStage, ...],
        params: FoldParams | None = None,
        *,
        straight: bool = True,
        first_found: bool = False,
    ) -> None:
        if not stages:
            raise ValueError("a fold search needs at least one stage")
        self.arm, self.data = arm, data
        self.collision, self.collision_data = collision, collision_data
        self.params = p = params or FoldParams()
        self.stages = stages
        self.straight = straight
        self.first_found = first_found
        self.q0 = np.asarray(q_rad, dtype=np.float64).reshape(NQ).copy()
        # Joint 2 sags the way gravity pulls it: against the torque that holds it.
        self._sag = -math.copysign(p.sag_rad, float(arm.gravity(data, self.q0)[1]))
        self._ceiling = max(st.bound_nm for st in stages)
        self.load0 = self._load(self.q0)
        self.z0 = float(arm.forward(data, self.q0).translation[2])
        j3, j5 = FOLD_JOINTS
        axes = []
        for j in (j3, j5):
            lo = max(arm.q_min_rad[j], self.q0[j] - p.max_fold_rad)
            hi = min(arm.q_max_rad[j], self.q0[j] + p.max_fold_rad)
            axes.append(np.linspace(lo, hi, p.steps))
        a3, a5 = np.meshgrid(axes[0], axes[1], indexing="ij")
        grid = np.repeat(self.q0[None, :], a3.size, axis=0)
        grid[:, j3], grid[:, j5] = a3.ravel(), a5.ravel()
        motion = np.max(np.abs(grid - self.q0), axis=1)
        order = np.argsort(motion, kind="stable")
        self._grid, self._motion = grid[order], motion[order]
        self._next = 0
        self._best: tuple[int, FoldGoal] | None = None
        #: A candidate whose segment is being checked: (stage, goal, checked up to s).
        self._pending: tuple[int, FoldGoal, float] | None = None
        self.done = False
        if self.load0 <= stages[0].bound_nm:
            self._best = (
                0,
                FoldGoal(
                    q_rad=self.q0,
                    load_nm=self.load0,
                    load_from_nm=self.load0,
                    motion_rad=0.0,
                    tool_rise_m=0.0,
                ),
            )
            self.done = True

    def _load(self, q: FloatArray, ceiling_nm: float = math.inf) -> float:
        """The load bound at ``q`` and at ``q`` sagged (the plain one alone once it is
        above ``ceiling_nm``: the candidate is out either way)."""
        p = self.params
        plain = joint2_load_nm(self.arm, self.data, q, p.payload_margin_kg)
        if plain > ceiling_nm:
            return plain
        sagged = q.copy()
        sagged[1] = np.clip(q[1] + self._sag, self.arm.q_min_rad[1], self.arm.q_max_rad[1])
        return max(plain, joint2_load_nm(self.arm, self.data, sagged, p.payload_margin_kg))

    @property
    def visited(self) -> int:
        """Candidates visited so far."""
        return self._next

    @property
    def best(self) -> FoldGoal | None:
        """The best fold found so far (final once :attr:`done`)."""
        return None if self._best is None else self._best[1]

    @property
    def best_stage(self) -> int | None:
        """Index in ``stages`` of :attr:`best`."""
        return None if self._best is None else self._best[0]

    def _stage(self, load_nm: float, rise_m: float, limit: int) -> int | None:
        return next(
            (
                k
                for k, st in enumerate(self.stages[:limit])
                if load_nm <= st.bound_nm and rise_m >= -st.max_tool_drop_m
            ),
            None,
        )

    def run(self, work: int = 10**9) -> bool:
        """Do at most ``work`` units of the search, about one collision or load check each
        (a candidate's load bound 1, its tool heights along the way 2, its start and stop
        1, each :data:`SEGMENT_CHUNK_POSES` poses of its segment check 1 per pose — a long
        segment is checked in chunks over several calls); True once the search is done
        (:attr:`best` is then the answer, or ``None``)."""
        p = self.params
        spent = 0
        while not self.done and spent < work:
            if self._pending is not None:
                spent += self._check_chunk()
                continue
            if self._next >= len(self._grid):
                self.done = True
                break
            i = self._next
            self._next += 1
            spent += 1
            q = self._grid[i]
            limit = len(self.stages) if self._best is None else self._best[0]
            if limit == 0:
                self.done = True
                break
            load = self._load(q, self._ceiling)
            if load > self._ceiling:
                continue
            rise = float(self.arm.forward(self.data, q).translation[2]) - self.z0
            stage = self._stage(load, rise, limit)
            if stage is None:
                continue
            # The tool's height along the way, not only at the end.
            spent += 2
            rise = min(rise, lowest_rise_m(self.arm, self.data, self.q0, q, self.z0))
            stage = self._stage(load, rise, limit)
            if stage is None:
                continue
            # Its start and stop must not load joint 2 beyond the peak.
            spent += 1
            accel = fold_accel_rad_s2(self.arm, self.data, self.q0, q, self.load0, load, p)
            if accel is None:
                continue
            goal = FoldGoal(
                q_rad=q.copy(),
                load_nm=load,
                load_from_nm=self.load0,
                motion_rad=float(self._motion[i]),
                tool_rise_m=rise,
                accel_rad_s2=accel,
            )
            if self.straight:
                self._pending = (stage, goal, 0.0)
                continue
            spent += 1
            if self.collision.clearance(self.collision_data, q) >= p.clearance_m:
                self._found(stage, goal)
        return self.done

    def _check_chunk(self) -> int:
        """The next chunk of the pending candidate's segment check; the units spent."""
        assert self._pending is not None
        p = self.params
        stage, goal, s0 = self._pending
        poses = max(goal.motion_rad / p.resolution_rad, 1.0)
        s1 = min(1.0, s0 + SEGMENT_CHUNK_POSES / poses)
        d = goal.q_rad - self.q0
        clear = self.collision.segment_clear(
            self.collision_data, self.q0 + s0 * d, self.q0 + s1 * d, p.clearance_m, p.resolution_rad
        )
        spent = math.ceil((s1 - s0) * poses) + 1
        if not clear:
            self._pending = None
        elif s1 >= 1.0:
            self._pending = None
            self._found(stage, goal)
        else:
            self._pending = (stage, goal, s1)
        return spent

    def _found(self, stage: int, goal: FoldGoal) -> None:
        self._best = (stage, goal)
        if stage == 0 or self.first_found:
            self.done = True


def fold_goal(
    arm: ArmModel,
    data: pin.Data,
    collision: CollisionModel,
    collision_data: CollisionData,
    q_rad: npt.ArrayLike,
    bound_nm: float,
    params: FoldParams | None = None,
    *,
    straight: bool = True,
) -> FoldGoal | None:
    """The smallest fold of J3 and J5 from ``q_rad`` whose joint-2 load bound is at most
    ``bound_nm`` (at the pose and with joint 2 sagged by ``sag_rad``), with the tool not
    lower than ``max_tool_drop_m`` below where it is, and a collision-free straight
    segment to it (``straight=False``: a clear pose); ``None`` if the grid has none. A
    pose already under the bound is its own goal (no motion). :class:`FoldSearch` in
    one go.
    """
    p = params or FoldParams()
    search = FoldSearch(
        arm,
        data,
        collision,
        collision_data,
        q_rad,
        (FoldStage(bound_nm=bound_nm, max_tool_drop_m=p.max_tool_drop_m),),
        p,
        straight=straight,
    )
    search.run()
    return search.best


def fold_path(
    q_from_rad: npt.ArrayLike, goal: FoldGoal, params: FoldParams | None = None
) -> JointPath:
    """The fold as a timed straight joint-space path (trapezoidal, rest to rest)."""
    p = params or FoldParams()
    q0 = np.asarray(q_from_rad, dtype=np.float64).reshape(NQ)
    accel = min(p.accel_rad_s2, goal.accel_rad_s2)
    return timed_path(np.stack([q0, goal.q_rad]), p.speed_rad_s, accel)
