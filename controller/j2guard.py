"""The planner's joint-2 guard: a path must be one that a lost J2 servo cannot drop (issue 18).

Joint 2 is driven by two servos sharing its torque. If one shuts down, the other gives
at most its peak (:data:`PEAK_NM`, ``hardware.servos.MX106_PEAK_NM``) and the degraded
mode (``server.degraded``) folds J3 and J5 (:mod:`controller.fold`) to bring joint 2's
load under it. At some poses no fold can: every fold that lightens joint 2 lowers the
tool, or its start loads joint 2 further, or it runs into the tank. A loss there drops
the arm (measured: from q = (0.402, 0.492, 0.353, −0.34, 0.594, −0.788) rad, joint 2
needing 8.9 N·m against 7.1, it fell 1.04 m onto the robot body). What the mode does in
the first hundred milliseconds cannot help there; the plan must not go there. So a plan
is proved before the loop acts on it, like its clearance:

A configuration ``q`` is **holdable** (:meth:`LossGuard.verdict`) if

1. ``"holds"``: joint 2's load bound at ``q`` (the nominal ``|G₂|`` plus the fold's
   payload margin at the tool, :func:`controller.fold.joint2_load_nm`) is at most the
   peak less ``direct_margin_nm``: the live servo holds joint 2 where it is, and the
   mode has all the time it needs to fold down to the holding value; or
2. ``"fold"``: the degraded mode's fold search finds a fold from ``q``: the guard runs
   that search (:class:`controller.fold.FoldSearch`, the mode's rules — load bound with
   joint 2 sagged, the tool's height along the way, the start's reaction on joint 2, a
   straight segment certified collision-free) for the mode's loosest stage
   (:func:`loss_stages`) on a coarser grid that lies on the mode's grid, so a fold the
   guard finds is one the mode's search would find too.

A **path** is holdable (:meth:`LossGuard.check_path`) if every sample of its straight
segments is, sampled at most ``sample_rad`` apart (max-norm; the distance after which
the mode searches its standby fold anew). Samples within ``free_radius_rad`` of the
start that do not hold are tolerated until the first one that does: the arm is there
already and the path is its way out; after that every sample must hold.

Cheap by construction: test 1 is one RNEA and one Jacobian (≈ 7 µs) and covers the
folded poses of a transit; test 2 first tries the previous sample's fold from here
(:func:`controller.fold.judge_fold` and one segment check) and searches only if that
fails. Pure functions and a class over the caller's data: no threads, no hardware.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.collision import CollisionData, CollisionModel
from controller.fold import (
    FoldGoal,
    FoldParams,
    FoldSearch,
    FoldStage,
    joint2_load_nm,
    judge_fold,
)
from controller.model import NQ, ArmModel

FloatArray = npt.NDArray[np.float64]

#: What one MX-106 gives for a few tens of seconds [N·m]: ``hardware.servos.MX106_PEAK_NM``
#: (95 % of Goal Torque 1023), which the controller may not import; a test checks that
#: the two agree.
PEAK_NM = 7.0646
#: What one MX-106 gives for good [N·m]: ``hardware.servos.MX106_HOLD_NM`` (the same test).
HOLD_NM = 4.4430
#: A fold after a loss aims this far under the holding value [N·m] (the degraded mode's
#: ``LOAD_MARGIN_NM``: the joint PD's and the model's error).
HOLD_MARGIN_NM = 0.3
#: ... and this far under the peak, when the holding value is out of reach [N·m] (the
#: live servo must also win back what joint 2 sagged while the fold moved).
PEAK_MARGIN_NM = 1.0
#: How much lower a fold after a loss may leave the tool [m], best first: 2 cm, else 3.5.
#: 3.5, not 4: the joint PD lags the fold and joint 2 sags a little meanwhile, and a fold
#: allowed 4 cm made a 5.09 cm fall on the bench (inner_hull 0.54, 0.55 at 70 %; 4.4 cm
#: with 3.5, the other cases unchanged).
LOSS_TOOL_DROPS_M: tuple[float, ...] = (0.02, 0.035)


def loss_stages(hold_nm: float, peak_nm: float) -> tuple[FoldStage, ...]:
    """What a fold after a loss may end at, best first (the degraded mode's stages): under
    the holding value, else under the peak; the tool kept within 2 cm, else 3.5 cm."""
    out: list[FoldStage] = []
    for drop in LOSS_TOOL_DROPS_M:
        out.append(FoldStage(bound_nm=hold_nm - HOLD_MARGIN_NM, max_tool_drop_m=drop))
        out.append(FoldStage(bound_nm=peak_nm - PEAK_MARGIN_NM, max_tool_drop_m=drop))
    return tuple(out)


@dataclass(frozen=True, kw_only=True)
class GuardParams:
    """What the guard proves and how finely. Validated at construction.

    Attributes:
        peak_nm: What the live servo gives at most [N·m], > 0.
        hold_nm: What it gives for good [N·m], in (0, ``peak_nm``].
        direct_margin_nm: A pose holds without a fold if joint 2's load bound is at most
            ``peak_nm`` less this [N·m], >= 0. 1 N·m: the same margin the mode keeps
            under the peak; it also covers the load's change between two samples (its
            gradient is at most ≈ 14 N·m/rad in max-norm over the joints, 0.35 N·m over
            half a sample) and the law's lag behind the plan (a few centimetres).
        grid_steps: Grid points per fold joint of the guard's search, >= 3, such that its
            grid lies on the mode's (``(FoldParams().steps − 1)`` a multiple of
            ``grid_steps − 1``). 33, the mode's own: a coarser grid misses folds the
            mode finds (9 points refused 3 of the bench's 4 transits that 33 passes
            farther along) and is not faster where a fold exists (the search stops at
            the first).
        sample_rad: Largest distance between two samples of a path (max-norm) [rad], > 0.
        free_radius_rad: Around the start, samples that do not hold are tolerated until
            the first that does (max-norm) [rad], >= 0; the planner's replanning also
            waives the direct bound within this of the start (:mod:`controller.planner`).
        goal_radius_rad: The planner's replanning waives the direct bound within this of
            the pre-pose too (max-norm) [rad], >= 0: the transit must arrive there, and a
            pre-pose is usually a stretched pose above the bound; the path check proves
            that part by folds like the rest.
        fold: The fold rules (the mode's, with ``joint2_peak_nm = peak_nm``); ``steps`` is
            replaced by ``grid_steps``.
    """

    peak_nm: float = PEAK_NM
    hold_nm: float = HOLD_NM
    direct_margin_nm: float = 1.0
    grid_steps: int = 33
    sample_rad: float = 0.05
    free_radius_rad: float = 0.3
    goal_radius_rad: float = 0.3
    fold: FoldParams = field(default_factory=FoldParams)

    def __post_init__(self) -> None:
        for name in ("peak_nm", "hold_nm", "sample_rad"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"GuardParams.{name} must be finite and > 0, got {value!r}")
        for name in ("direct_margin_nm", "free_radius_rad", "goal_radius_rad"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"GuardParams.{name} must be finite and >= 0, got {value!r}")
        if self.hold_nm > self.peak_nm:
            raise ValueError(
                f"GuardParams.hold_nm must be <= peak_nm, got {self.hold_nm} > {self.peak_nm}"
            )
        mode_steps = self.fold.steps
        if self.grid_steps < 3 or (mode_steps - 1) % (self.grid_steps - 1) != 0:
            raise ValueError(
                f"GuardParams.grid_steps must be >= 3 and lie on the mode's {mode_steps}-point "
                f"grid ({mode_steps - 1} a multiple of grid_steps - 1), got {self.grid_steps}"
            )

    @property
    def direct_bound_nm(self) -> float:
        """The load bound under which a pose holds without a fold [N·m]."""
        return self.peak_nm - self.direct_margin_nm

    @property
    def stage(self) -> FoldStage:
        """The mode's loosest stage: any fold of the mode's ends within it."""
        stages = loss_stages(self.hold_nm, self.peak_nm)
        return FoldStage(
            bound_nm=max(st.bound_nm for st in stages),
            max_tool_drop_m=max(st.max_tool_drop_m for st in stages),
        )


@dataclass(frozen=True, kw_only=True)
class HoldVerdict:
    """Whether one J2 servo can hold the arm at a configuration.

    Attributes:
        q_rad: The configuration [rad].
        how: ``"holds"`` (joint 2's load within the direct bound), ``"fold"`` (a fold of
            the mode's brings it under the peak), or ``"none"`` (neither: a loss there
            drops the arm).
        load_nm: Joint 2's load bound there [N·m] (:func:`controller.fold.joint2_load_nm`
            with the payload margin).
        fold: The fold that proves it (``"fold"``), else ``None``.
        searched: A fold search ran (the hint, if any, did not do).
    """

    q_rad: FloatArray
    how: Literal["holds", "fold", "none"]
    load_nm: float
    fold: FoldGoal | None = None
    searched: bool = False

    @property
    def ok(self) -> bool:
        """One servo holds it (directly or by the fold)."""
        return self.how != "none"


@dataclass(frozen=True, kw_only=True)
class PathVerdict:
    """What :meth:`LossGuard.check_path` found.

    Attributes:
        ok: Every sample holds (but a tolerated start).
        samples: Samples judged.
        folds: Samples proved by a fold (the rest held directly).
        searches: Of those, the ones that needed a search (the others reused the previous
            sample's fold).
        tolerated: Samples at the start tolerated without holding.
        max_load_nm: The largest load bound over the samples [N·m].
        bad: The first sample that does not hold (``ok`` False), else ``None``.
        bad_index: Its index among the samples (-1 if none).
    """

    ok: bool
    samples: int
    folds: int
    searches: int
    tolerated: int
    max_load_nm: float
    bad: HoldVerdict | None = None
    bad_index: int = -1

    def describe(self, peak_nm: float, direct_nm: float) -> str:
        """The failing sample in words (for a planner's refusal)."""
        if self.bad is None:
            return "every pose holds"
        q = ", ".join(f"{x:.3f}" for x in self.bad.q_rad)
        return (
            f"at q = ({q}) rad joint 2 needs {self.bad.load_nm:.1f} N·m (with the payload "
            f"margin), more than one servo holds there ({direct_nm:.1f} N·m: its "
            f"{peak_nm:.1f} N·m peak less the margin), and no collision-free fold of J3 and "
            "J5 that keeps the tool up brings it under"
        )


def sample_path(
    vertices: Sequence[npt.ArrayLike] | FloatArray, sample_rad: float
) -> list[FloatArray]:
    """The configurations along the straight segments between ``vertices``, at most
    ``sample_rad`` apart (max-norm), every vertex included, in order."""
    qs = [np.asarray(v, dtype=np.float64).reshape(NQ) for v in vertices]
    if not qs:
        return []
    out = [qs[0]]
    for qa, qb in itertools.pairwise(qs):
        span = float(np.max(np.abs(qb - qa)))
        n = max(1, math.ceil(span / sample_rad - 1e-9)) if span > 0.0 else 0
        for k in range(1, n + 1):
            out.append(qa + (k / n) * (qb - qa))
    return out


class LossGuard:
    """Judges configurations and paths for a lost J2 servo (see the module docstring).

    Args:
        arm: The nominal model, mounted where ``collision`` expects it.
        collision: The compartment's collision model.
        params: What is proved and how finely.
        data: The caller's ``pin.Data`` (a fresh one if None).
        collision_data: The caller's collision data (a fresh one if None).
    """

    def __init__(
        self,
        arm: ArmModel,
        collision: CollisionModel,
        params: GuardParams | None = None,
        *,
        data: pin.Data | None = None,
        collision_data: CollisionData | None = None,
    ) -> None:
        self.arm = arm
        self.collision = collision
        self.params = p = params or GuardParams()
        self.data = arm.create_data() if data is None else data
        self.cdata = collision.create_data() if collision_data is None else collision_data
        self.fold_params = replace(p.fold, joint2_peak_nm=p.peak_nm, steps=p.grid_steps)
        self._stage = p.stage

    def load_nm(self, q_rad: npt.ArrayLike) -> float:
        """Joint 2's load bound at ``q_rad`` [N·m] (with the fold's payload margin)."""
        return joint2_load_nm(self.arm, self.data, q_rad, self.fold_params.payload_margin_kg)

    def holds_directly(self, q_rad: npt.ArrayLike) -> bool:
        """Test 1 alone: the live servo holds joint 2 at ``q_rad`` without a fold (cheap)."""
        return self.load_nm(q_rad) <= self.params.direct_bound_nm

    def verdict(self, q_rad: npt.ArrayLike, hint: FoldGoal | None = None) -> HoldVerdict:
        """Whether one servo holds the arm at ``q_rad``: directly, by a fold (``hint``, a
        fold found near here, is tried first), or not at all."""
        q = np.array(q_rad, dtype=np.float64).reshape(NQ)
        load = self.load_nm(q)
        if load <= self.params.direct_bound_nm:
            return HoldVerdict(q_rad=q, how="holds", load_nm=load)
        fold = self._reuse(q, hint) if hint is not None else None
        searched = fold is None
        if fold is None:
            fold = self._search(q)
        if fold is None:
            return HoldVerdict(q_rad=q, how="none", load_nm=load, searched=True)
        return HoldVerdict(q_rad=q, how="fold", load_nm=load, fold=fold, searched=searched)

    def _reuse(self, q: FloatArray, hint: FoldGoal) -> FoldGoal | None:
        fp, st = self.fold_params, self._stage
        goal = judge_fold(self.arm, self.data, q, hint.q_rad, st.bound_nm, st.max_tool_drop_m, fp)
        if goal is None:
            return None
        clear = self.collision.segment_clear(
            self.cdata, q, goal.q_rad, fp.clearance_m, fp.resolution_rad
        )
        return goal if clear else None

    def _search(self, q: FloatArray) -> FoldGoal | None:
        search = FoldSearch(
            self.arm,
            self.data,
            self.collision,
            self.cdata,
            q,
            (self._stage,),
            self.fold_params,
            first_found=True,
        )
        search.run()
        best = search.best
        # A pose already under the stage's bound is "its own fold" to the search; here it
        # is above the direct bound, so it needs a real one (it sags meanwhile).
        return None if best is None or best.motion_rad == 0.0 else best

    def check_path(
        self, vertices: Sequence[npt.ArrayLike] | FloatArray, *, tolerate_start: bool = True
    ) -> PathVerdict:
        """Judge the straight segments through ``vertices`` (see the module docstring):
        stops at the first sample that does not hold. ``tolerate_start`` False: the
        start must hold too (a last leg, which the transit arrives at)."""
        p = self.params
        qs = sample_path(vertices, p.sample_rad)
        q0 = qs[0] if qs else None
        leaving = tolerate_start
        hint: FoldGoal | None = None
        folds = searches = tolerated = 0
        max_load = 0.0
        for i, q in enumerate(qs):
            v = self.verdict(q, hint)
            max_load = max(max_load, v.load_nm)
            searches += v.searched
            if v.fold is not None:
                folds += 1
                hint = v.fold
            if v.ok:
                leaving = False
                continue
            assert q0 is not None
            if leaving and float(np.max(np.abs(q - q0))) <= p.free_radius_rad:
                tolerated += 1
                continue
            return PathVerdict(
                ok=False,
                samples=i + 1,
                folds=folds,
                searches=searches,
                tolerated=tolerated,
                max_load_nm=max_load,
                bad=v,
                bad_index=i,
            )
        return PathVerdict(
            ok=True,
            samples=len(qs),
            folds=folds,
            searches=searches,
            tolerated=tolerated,
            max_load_nm=max_load,
        )
