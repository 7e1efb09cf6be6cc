"""Planned motion, as values: a time-parametrised joint path, a goal configuration, a plan.

The planner (:mod:`controller.planner`) produces a :class:`Plan` for a wall setpoint; the
impedance law (:func:`controller.impedance.step`) makes its virtual setpoint follow the
plan's :attr:`Plan.transit` path (forward kinematics of ``q(t)``), then approaches the
wall in a straight line along its normal from the pre-pose, then runs the report's three
stages; the park move (:mod:`controller.park`) follows :attr:`Plan.park` on an e-stop.

Pure data and interpolation: no pinocchio, no planner, no threads. Units: s, rad, rad/s, m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_NQ = 6


def _ro(a: npt.ArrayLike, shape: tuple[int | None, ...], name: str) -> FloatArray:
    out = np.array(a, dtype=np.float64)
    wrong = out.ndim != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, out.shape, strict=False)
    )
    if wrong:
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be finite")
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class JointPath:
    """``q(t)`` for ``t`` in ``[0, duration_s]``, sampled densely, linear in between.

    Attributes:
        t_s: Sample times [s], strictly increasing, ``t_s[0] == 0`` (shape ``(N,)``).
        q_rad: Joint angles at those times [rad] (shape ``(N, 6)``).
        dq_rad_s: Joint speeds at those times [rad/s] (shape ``(N, 6)``).

    Before ``0`` the path is at its first sample, after its end at its last, with zero
    speed. A path of one sample is a pose to hold.
    """

    t_s: FloatArray
    q_rad: FloatArray
    dq_rad_s: FloatArray

    def __post_init__(self) -> None:
        t = _ro(self.t_s, (None,), "t_s")
        q = _ro(self.q_rad, (t.shape[0], _NQ), "q_rad")
        dq = _ro(self.dq_rad_s, (t.shape[0], _NQ), "dq_rad_s")
        if t.shape[0] < 1:
            raise ValueError("a path needs at least one sample")
        if t[0] != 0.0:
            raise ValueError(f"t_s must start at 0, got {t[0]}")
        if t.shape[0] > 1 and not np.all(np.diff(t) > 0.0):
            raise ValueError("t_s must be strictly increasing")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "q_rad", q)
        object.__setattr__(self, "dq_rad_s", dq)

    @classmethod
    def hold(cls, q_rad: npt.ArrayLike) -> JointPath:
        """A path that stays at ``q_rad``."""
        q = np.asarray(q_rad, dtype=np.float64).reshape(1, _NQ)
        return cls(t_s=np.zeros(1), q_rad=q, dq_rad_s=np.zeros((1, _NQ)))

    @property
    def duration_s(self) -> float:
        """Time from the first sample to the last [s]."""
        return float(self.t_s[-1])

    @property
    def q_start_rad(self) -> FloatArray:
        return self.q_rad[0]

    @property
    def q_end_rad(self) -> FloatArray:
        return self.q_rad[-1]

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """``(q, dq)`` at time ``t_s`` (clamped to the path; zero speed outside it)."""
        t = self.t_s
        if t.shape[0] == 1 or not t_s > 0.0:  # before the start, or NaN: the first sample
            return self.q_rad[0].copy(), np.zeros(_NQ)
        if t_s >= t[-1]:
            return self.q_rad[-1].copy(), np.zeros(_NQ)
        i = int(np.searchsorted(t, t_s, side="right")) - 1
        w = (t_s - t[i]) / (t[i + 1] - t[i])
        q = (1.0 - w) * self.q_rad[i] + w * self.q_rad[i + 1]
        dq = (1.0 - w) * self.dq_rad_s[i] + w * self.dq_rad_s[i + 1]
        return q, dq

    def reversed(self) -> JointPath:
        """The same path backwards in time: ``q(T − t)``, speeds negated."""
        return JointPath(
            t_s=self.duration_s - self.t_s[::-1],
            q_rad=self.q_rad[::-1],
            dq_rad_s=-self.dq_rad_s[::-1],
        )

    def then(self, other: JointPath, *, tolerance_rad: float = 1e-6) -> JointPath:
        """This path followed by ``other``, which must start where this one ends."""
        gap = float(np.max(np.abs(other.q_start_rad - self.q_end_rad)))
        if gap > tolerance_rad:
            raise ValueError(f"paths do not join: {gap:.3g} rad apart")
        return JointPath(
            t_s=np.concatenate([self.t_s, self.duration_s + other.t_s[1:]]),
            q_rad=np.vstack([self.q_rad, other.q_rad[1:]]),
            dq_rad_s=np.vstack([self.dq_rad_s, other.dq_rad_s[1:]]),
        )

    def nearest_time_s(self, q_rad: npt.ArrayLike) -> float:
        """The sample time whose configuration is nearest ``q_rad`` (max-norm) [s]."""
        d = np.max(np.abs(self.q_rad - np.asarray(q_rad, dtype=np.float64)), axis=1)
        return float(self.t_s[int(np.argmin(d))])


@dataclass(frozen=True, kw_only=True)
class GoalConfiguration:
    """One IK branch of a wall setpoint, with what it was ranked by.

    Attributes:
        q_rad: Joint angles with the tool at the setpoint [rad].
        branch: Its name, e.g. ``"J1+ elbow-up wrist-flip"``.
        cost: The ranking cost (lower is better; see :func:`controller.goals.goal_cost`).
        clearance_m: Smallest surface distance of any pair of table C.1, the setpoint
            wall released around the setpoint [m].
        limit_margin_rad: Smallest distance of a joint from its limit [rad].
        j2_gravity_nm: Gravity torque on joint 2 held for the dwell [N·m].
        travel_rad: Joint-space distance from the start (max-norm) [rad].
    """

    q_rad: FloatArray
    branch: str
    cost: float
    clearance_m: float
    limit_margin_rad: float
    j2_gravity_nm: float
    travel_rad: float


@dataclass(frozen=True, kw_only=True)
class Plan:
    """How the arm gets from where it is to a wall setpoint, and back to the park pose.

    Attributes:
        goal: The chosen goal configuration (tool at the setpoint).
        q_pre_rad: The pre-pose: tool ``pre_distance_m`` out along the wall normal from the
            setpoint, same branch as ``goal`` [rad].
        pre_distance_m: Length of the straight last leg along the wall normal [m].
        transit: Collision-free, time-parametrised path from the start to the pre-pose.
        park: Collision-free path from the pre-pose to the park pose, or ``None`` if none
            was found (then an e-stop at the wall holds instead of parking).
        min_clearance_m: Smallest clearance along ``transit`` and the last leg [m].
        plan_time_s: Wall-clock time the planning took [s].
        estimated_time_s: Transit duration plus the last leg at the law's ramp speed [s].
        tool_path_world_m: The tool point along the transit and the last leg, tank frame
            [m] (shape ``(M, 3)``), for the preview.
        alternatives: The other collision-free goal branches, best first (for a replan).
        planner: What produced the path (e.g. ``"ompl:RRTConnect"``, ``"direct"``).
        j2_guard: What the joint-2 guard (:mod:`controller.j2guard`) made of the transit:
            ``"held"`` (the first path found holds on one J2 servo), ``"replanned"`` (it
            did not; this one, planned within the guard's direct bound, does), or ``""``
            (the guard is off).
    """

    goal: GoalConfiguration
    q_pre_rad: FloatArray
    pre_distance_m: float
    transit: JointPath
    park: JointPath | None
    min_clearance_m: float
    plan_time_s: float
    estimated_time_s: float
    tool_path_world_m: FloatArray
    alternatives: tuple[GoalConfiguration, ...] = field(default=())
    planner: str = "ompl:RRTConnect"
    j2_guard: str = ""

    def summary(self) -> dict[str, object]:
        """JSON-ready figures (CLI ``--json``, ``GET /api/plan``, simulate/campaign)."""
        return {
            "planned": True,
            "planner": self.planner,
            "branch": self.goal.branch,
            "goal_q_rad": [round(float(x), 6) for x in self.goal.q_rad],
            "pre_q_rad": [round(float(x), 6) for x in self.q_pre_rad],
            "pre_distance_m": self.pre_distance_m,
            "min_clearance_m": round(self.min_clearance_m, 5),
            "plan_time_s": round(self.plan_time_s, 4),
            "estimated_time_s": round(self.estimated_time_s, 3),
            "transit_duration_s": round(self.transit.duration_s, 3),
            "path_length_rad": round(path_length_rad(self.transit), 4),
            "park_path": self.park is not None,
            "alternatives": [a.branch for a in self.alternatives],
        }


def path_length_rad(path: JointPath) -> float:
    """Euclidean joint-space length of a path [rad]."""
    if path.q_rad.shape[0] < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(path.q_rad, axis=0), axis=1)))
