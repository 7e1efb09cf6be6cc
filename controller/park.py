"""A slow joint-space move to a rest pose, for stops that end with torque off.

A brakeless arm falls when its torque is removed, so an emergency stop first
holds, then walks the joints to a folded pose at low speed with gravity
compensation, and only then lets the caller remove torque (stop category 1).
Pure function, like the impedance law.

Two ways to walk, one law (joint PD toward a moving reference + gravity, at least
critically damped):

* **direct** (:func:`start_park`): each joint's reference walks straight to
  :data:`PARK_Q_RAD` on its own trapezoidal profile. The joints arrive at different
  times, so the arm does not move along the joint-space straight line, let alone a
  checked one: in the tank this ran into the rail.
* **along a route** (:func:`start_route`): the reference follows a
  :class:`~controller.path.JointPath` (a collision-free path of the planner, or an
  escape route of :func:`escape_route`), all joints on the path's one clock
  (synchronised: the arm stays on the path, whatever joint is slowest), slowed uniformly
  so that no joint is faster than ``speed_rad_s`` nor accelerates harder than
  ``accel_rad_s2``, and waiting while the arm lags (``route_slow_lag_rad`` /
  ``route_max_lag_rad``) instead of leaving it behind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.impedance import ArmState, ControlCommand, Memory
from controller.model import NQ, ArmModel
from controller.path import JointPath, Plan
from controller.terms import blend_time_s, blended_reference

FloatArray = npt.NDArray[np.float64]

#: The rest pose an e-stop parks in: upper arm up, forearm folded down beside it [rad]
#: (also where the simulated arm starts).
PARK_Q_RAD: tuple[float, ...] = (0.0, 1.35, -2.45, 0.0, 1.0, 0.0)
#: Route time over which a route's accelerations are measured (:func:`route_time_scale`) [s].
ACCEL_WINDOW_S = 0.1


@dataclass(frozen=True, kw_only=True)
class ParkGains:
    """Gains of the park move.

    Attributes:
        stiffness_nm_rad: Joint stiffness toward the moving reference [N·m/rad].
        damping_nm_s_rad: Joint damping [N·m·s/rad].
        speed_rad_s: Top speed of the reference [rad/s] (slow: the tank is cluttered).
        accel_rad_s2: Its acceleration and deceleration [rad/s²]: a trapezoidal profile,
            so the joints do not overshoot the top speed when the walk starts (a step in
            the reference speed made them reach 1.5× it).
        tolerance_rad: Parked when every joint is this close (and slower than
            ``settle_speed_rad_s``) [rad]. 0.1 rad: the park's joint PD has no integral, so
            friction and the model's error leave a joint short of its reference; measured
            on the simulator, J5 stops 0.07–0.09 rad short (direct walk and route alike),
            and with 0.05 rad such a park was called overdue ("blocked?") and held with
            torque on instead of finishing. At the rest pose 0.1 rad (6°) changes nothing:
            with the torque off the brakeless arm settles onto the rail anyway.
        settle_speed_rad_s: ... and slower than this [rad/s].
        route_slow_lag_rad: Along a route, the route's clock slows once a joint lags
            its reference by more than this [rad] ...
        route_max_lag_rad: ... and stops at this lag [rad] (the reference waits on the
            path for the arm instead of running away from it).
        route_blend_s: The offset of the measured pose from the route's first sample
            fades out over this much route time [s] (longer for a large offset, at most
            ``speed_rad_s``).
    """

    stiffness_nm_rad: FloatArray = field(
        default_factory=lambda: np.array([15.0, 30.0, 15.0, 6.0, 6.0, 2.0])
    )
    damping_nm_s_rad: FloatArray = field(
        default_factory=lambda: np.array([2.0, 3.0, 1.5, 0.6, 0.6, 0.2])
    )
    speed_rad_s: float = 0.25
    accel_rad_s2: float = 0.5
    tolerance_rad: float = 0.1
    settle_speed_rad_s: float = 0.05
    route_slow_lag_rad: float = 0.05
    route_max_lag_rad: float = 0.15
    route_blend_s: float = 0.5

    def __post_init__(self) -> None:
        for name in (
            "speed_rad_s",
            "accel_rad_s2",
            "tolerance_rad",
            "settle_speed_rad_s",
            "route_slow_lag_rad",
            "route_max_lag_rad",
            "route_blend_s",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"ParkGains.{name} must be finite and > 0, got {value!r}")
        if not self.route_slow_lag_rad < self.route_max_lag_rad:
            raise ValueError("ParkGains.route_slow_lag_rad must be below route_max_lag_rad")


@dataclass(frozen=True, kw_only=True)
class ParkMemory:
    """The moving reference, its speed, and when it was last advanced.

    Attributes:
        q_ref_rad: The reference [rad].
        t_s: When it was last advanced [s].
        v_ref_rad_s: Its speed [rad/s].
        route: The path followed (:func:`start_route`), or ``None`` (direct walk).
        route_t_s: The route's own clock: time along ``route`` reached [s].
        route_scale: Route time per second at full rate (≤ 1: the route slowed to the
            park's speed and acceleration) [-].
        route_offset_rad: Measured pose minus the route's first sample at the start
            [rad] (blended out), or ``None``.
        route_blend_s: Route time over which that offset fades out [s].
        route_rate: The clock's rate at the last tick, 0..1 (0: waiting for the arm).
    """

    q_ref_rad: FloatArray
    t_s: float
    v_ref_rad_s: FloatArray = field(default_factory=lambda: np.zeros(NQ))
    route: JointPath | None = None
    route_t_s: float = 0.0
    route_scale: float = 1.0
    route_offset_rad: FloatArray | None = None
    route_blend_s: float = 0.0
    route_rate: float = 1.0

    @property
    def route_end_s(self) -> float:
        """Route time at which the reference arrives (the route's end, or the end of
        the start blend if later) [s]; 0 without a route."""
        if self.route is None:
            return 0.0
        return max(self.route.duration_s, self.route_blend_s)

    @property
    def route_progress(self) -> float:
        """Fraction of the route done, 0..1 (1 without a route)."""
        end = self.route_end_s
        return 1.0 if end <= 0.0 else min(self.route_t_s / end, 1.0)

    @property
    def route_remaining_s(self) -> float:
        """Time left to the route's end at full rate [s] (for a deadline)."""
        return max(self.route_end_s - self.route_t_s, 0.0) / self.route_scale


def start_park(state: ArmState) -> ParkMemory:
    """Begin a direct park move from the measured pose (no torque jump)."""
    return ParkMemory(q_ref_rad=np.array(state.q_rad, dtype=np.float64), t_s=state.t_s)


def route_time_scale(route: JointPath, speed_rad_s: float, accel_rad_s2: float) -> float:
    """The largest uniform slow-down ``s ≤ 1`` (route time per second) that keeps every
    joint of ``route`` within ``speed_rad_s`` [rad/s] and ``accel_rad_s2`` [rad/s²]
    (speeds scale by ``s``, accelerations by ``s²``). The accelerations are the finite
    differences of the speeds over ``ACCEL_WINDOW_S`` of route time: a polyline's corner
    (a step of the speed's direction between two samples) is not an acceleration to slow
    the whole route for; the joint PD rounds it."""
    scale = 1.0
    dq = route.dq_rad_s
    top = float(np.max(np.abs(dq))) if dq.size else 0.0
    if top > speed_rad_s:
        scale = speed_rad_s / top
    if route.duration_s > 0.0:
        n = max(math.ceil(route.duration_s / ACCEL_WINDOW_S), 1)
        t = np.linspace(0.0, route.duration_s, n + 1)
        v = np.array([route.sample(float(x))[1] for x in t[:-1]] + [route.dq_rad_s[-1]])
        peak = float(np.max(np.abs(np.diff(v, axis=0)))) / (t[1] - t[0])
        if peak * scale * scale > accel_rad_s2:
            scale = math.sqrt(accel_rad_s2 / peak)
    return scale


def start_route(state: ArmState, route: JointPath, gains: ParkGains) -> ParkMemory:
    """Begin a park move along ``route`` from the measured pose.

    The route should start where the arm is (an escape route does, to the law's
    tracking error); the offset of the measured pose from its first sample fades out
    over ``route_blend_s``, so the reference starts on the arm (no torque jump) and is on
    the route from then on.
    """
    q = np.array(state.q_rad, dtype=np.float64)
    offset = q - route.q_start_rad
    scale = route_time_scale(route, gains.speed_rad_s, gains.accel_rad_s2)
    if not np.any(offset):
        return ParkMemory(q_ref_rad=q, t_s=state.t_s, route=route, route_scale=scale)
    return ParkMemory(
        q_ref_rad=q,
        t_s=state.t_s,
        route=route,
        route_t_s=0.0,
        route_scale=scale,
        route_offset_rad=offset,
        # In route time: the fade moves no joint faster than the park's speed.
        route_blend_s=blend_time_s(offset, gains.route_blend_s, gains.speed_rad_s * scale),
    )


def park_step(
    arm: ArmModel,
    data: pin.Data,
    state: ArmState,
    q_park_rad: FloatArray,
    gains: ParkGains,
    memory: ParkMemory,
    torque_limit_nm: FloatArray,
    feedforward_nm: FloatArray | None = None,
) -> tuple[ControlCommand, ParkMemory, bool]:
    """One tick of the park move: ``τ = K (q_ref − q) + D (q̇_ref − q̇) + G(q) + τ_ff``.

    Direct walk (:func:`start_park`): each joint's reference follows a trapezoidal speed
    profile toward ``q_park_rad`` (top speed ``speed_rad_s``, acceleration
    ``accel_rad_s2``). Along a route (:func:`start_route`): the reference is the route at
    its clock, which runs at ``route_scale`` and slows to a stop while a joint lags more
    than ``route_slow_lag_rad`` .. ``route_max_lag_rad``; ``q_park_rad`` is then not used:
    the route's end is the goal, and ``parked`` means arrived there. Either way the
    damping acts on the speed error, so the joint tracks the reference's speed without a
    lag to make up.

    ``feedforward_nm`` (default none) carries what the controller had learned about the
    real arm — its frozen integral, which balances the payload and friction the nominal
    ``G(q)`` misses — into the first seconds of a park from a latch.

    Returns ``(command, memory, parked)``.
    """
    dt = max(state.t_s - memory.t_s, 0.0)
    q, dq = state.q_rad, state.dq_rad_s
    if memory.route is not None:
        return _route_step(arm, data, state, gains, memory, torque_limit_nm, feedforward_nm, dt)
    q_ref, v_ref = _advance(memory, np.asarray(q_park_rad, dtype=np.float64), gains, dt)
    command = _pd_command(arm, data, q, dq, q_ref, v_ref, gains, torque_limit_nm, feedforward_nm)
    parked = bool(
        np.all(np.abs(q - q_park_rad) < gains.tolerance_rad)
        and np.all(np.abs(dq) < gains.settle_speed_rad_s)
    )
    return command, ParkMemory(q_ref_rad=q_ref, t_s=state.t_s, v_ref_rad_s=v_ref), parked


def _route_step(
    arm: ArmModel,
    data: pin.Data,
    state: ArmState,
    gains: ParkGains,
    memory: ParkMemory,
    torque_limit_nm: FloatArray,
    feedforward_nm: FloatArray | None,
    dt: float,
) -> tuple[ControlCommand, ParkMemory, bool]:
    route = memory.route
    assert route is not None
    q, dq = state.q_rad, state.dq_rad_s
    lag = float(np.max(np.abs(memory.q_ref_rad - q)))
    span = gains.route_max_lag_rad - gains.route_slow_lag_rad
    rate = min(max((gains.route_max_lag_rad - lag) / span, 0.0), 1.0)
    blend = memory.route_blend_s
    end = memory.route_end_s
    tau = min(memory.route_t_s + rate * memory.route_scale * dt, end)
    q_path, dq_path = route.sample(tau)
    # Speeds in route time, scaled to wall-clock time by the clock's rate.
    q_ref, v_ref = blended_reference(
        q_path, dq_path, memory.route_offset_rad, tau, blend, rate * memory.route_scale
    )
    command = _pd_command(arm, data, q, dq, q_ref, v_ref, gains, torque_limit_nm, feedforward_nm)
    parked = bool(
        tau >= end
        and np.all(np.abs(q - route.q_end_rad) < gains.tolerance_rad)
        and np.all(np.abs(dq) < gains.settle_speed_rad_s)
    )
    new = ParkMemory(
        q_ref_rad=q_ref,
        t_s=state.t_s,
        v_ref_rad_s=v_ref,
        route=route,
        route_t_s=tau,
        route_scale=memory.route_scale,
        route_offset_rad=memory.route_offset_rad,
        route_blend_s=blend,
        route_rate=rate,
    )
    return command, new, parked


def _pd_command(
    arm: ArmModel,
    data: pin.Data,
    q: FloatArray,
    dq: FloatArray,
    q_ref: FloatArray,
    v_ref: FloatArray,
    gains: ParkGains,
    torque_limit_nm: FloatArray,
    feedforward_nm: FloatArray | None,
) -> ControlCommand:
    """The park's joint PD toward ``(q_ref, v_ref)`` with gravity, clipped."""
    # At least critical damping of each joint's own inertia (the diagonal of M(q), the
    # reflected rotor inertia included): an underdamped joint overshoots the reference
    # speed when the walk starts or when it brakes from a motion.
    inertia = np.diag(arm.mass_matrix(data, q))
    damping = np.maximum(
        gains.damping_nm_s_rad, 2.0 * np.sqrt(gains.stiffness_nm_rad * np.maximum(inertia, 0.0))
    )
    tau = gains.stiffness_nm_rad * (q_ref - q) + damping * (v_ref - dq) + arm.gravity(data, q)
    if feedforward_nm is not None:
        tau = tau + feedforward_nm
    tau = np.clip(tau, -torque_limit_nm, torque_limit_nm)
    return ControlCommand(torque_nm=tau, q6_goal_rad=float(q_ref[NQ - 1]), magnet_on=False)


def _advance(
    memory: ParkMemory, q_goal_rad: FloatArray, gains: ParkGains, dt: float
) -> tuple[FloatArray, FloatArray]:
    """The reference ``dt`` later: per joint, accelerate toward the top speed, and brake
    so as to stop on the goal (``|v| ≤ √(2 a d)``)."""
    remaining = q_goal_rad - memory.q_ref_rad
    direction = np.sign(remaining)
    distance = np.abs(remaining)
    v = memory.v_ref_rad_s * direction  # speed along the way to the goal
    a = gains.accel_rad_s2
    v_cap = np.minimum(gains.speed_rad_s, np.sqrt(2.0 * a * distance))
    v_new = np.clip(np.minimum(v + a * dt, v_cap), 0.0, None)
    step = np.minimum(0.5 * (v + v_new) * dt, distance)
    q_ref = memory.q_ref_rad + direction * step
    arrived = step >= distance
    v_out = np.where(arrived, 0.0, direction * v_new)
    return np.where(arrived, q_goal_rad, q_ref), v_out


# --- routes ----------------------------------------------------------------------------------


def timed_path(
    q_rad: npt.ArrayLike, speed_rad_s: float, accel_rad_s2: float, *, dt_s: float = 0.02
) -> JointPath:
    """A polyline of joint configurations as a time-parametrised path: one path
    parameter ``s`` (the max-norm arc length, so no joint moves faster than ``ṡ``) on a
    trapezoidal profile (top ``speed_rad_s`` [rad/s], ``accel_rad_s2`` [rad/s²]), from rest
    to rest, sampled every ``dt_s`` [s] and at every vertex. All joints move together
    along each straight piece (synchronised); at a vertex the direction turns (keep the
    vertices dense and the polyline smooth, as recorded configurations are).

    Args:
        q_rad: The configurations, shape ``(N, 6)``, ``N ≥ 1`` [rad].
    """
    q = np.asarray(q_rad, dtype=np.float64).reshape(-1, NQ)
    if q.shape[0] > 1:
        keep = np.concatenate([[True], np.max(np.abs(np.diff(q, axis=0)), axis=1) > 1e-12])
        q = q[keep]
    if q.shape[0] == 1:
        return JointPath.hold(q[0])
    seg = np.max(np.abs(np.diff(q, axis=0)), axis=1)
    s_vertex = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(s_vertex[-1])
    t_acc = speed_rad_s / accel_rad_s2
    if accel_rad_s2 * t_acc * t_acc > length:
        t_acc = math.sqrt(length / accel_rad_s2)
        top = accel_rad_s2 * t_acc
        total = 2.0 * t_acc
    else:
        top = speed_rad_s
        total = 2.0 * t_acc + (length - accel_rad_s2 * t_acc * t_acc) / top

    def profile(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        up, down = t < t_acc, t > total - t_acc
        s = np.where(
            up,
            0.5 * accel_rad_s2 * t * t,
            np.where(
                down,
                length - 0.5 * accel_rad_s2 * (total - t) ** 2,
                0.5 * accel_rad_s2 * t_acc * t_acc + top * (t - t_acc),
            ),
        )
        ds = np.where(up, accel_rad_s2 * t, np.where(down, accel_rad_s2 * (total - t), top))
        return np.clip(s, 0.0, length), np.clip(ds, 0.0, None)

    # The vertices' own times (the profile inverted), so that the path passes through
    # every configuration exactly (they are samples, snapped onto the vertex).
    s_acc = 0.5 * accel_rad_s2 * t_acc * t_acc
    t_vertex = np.where(
        s_vertex < s_acc,
        np.sqrt(2.0 * s_vertex / accel_rad_s2),
        np.where(
            s_vertex > length - s_acc,
            total - np.sqrt(np.maximum(2.0 * (length - s_vertex) / accel_rad_s2, 0.0)),
            t_acc + (s_vertex - s_acc) / top,
        ),
    )
    t_vertex[0], t_vertex[-1] = 0.0, total
    t_grid = np.linspace(0.0, total, max(math.ceil(total / dt_s), 1) + 1)
    # Grid times within 1 ms of a vertex are dropped (no near-duplicate samples).
    gap = np.min(np.abs(t_grid[:, None] - t_vertex[None, :]), axis=1)
    t = np.union1d(t_grid[gap > 1e-3], t_vertex)
    s, ds = profile(t)
    piece = np.clip(np.searchsorted(s_vertex, s, side="right") - 1, 0, len(seg) - 1)
    w = (s - s_vertex[piece]) / seg[piece]
    direction = (q[piece + 1] - q[piece]) / seg[piece][:, None]
    q_t = q[piece] + w[:, None] * (q[piece + 1] - q[piece])
    at_vertex = np.searchsorted(t, t_vertex)
    q_t[at_vertex] = q
    ds[-1] = 0.0
    return JointPath(t_s=t, q_rad=q_t, dq_rad_s=direction * ds[:, None])


def back_along(path: JointPath, t_s: float) -> JointPath:
    """``path`` from its time ``t_s`` [s] back to its start, with the path's own timing
    reversed: ``q(t_s − t)``, speeds negated."""
    q_here, dq_here = path.sample(t_s)
    earlier = path.t_s < t_s
    t_desc = np.concatenate([[min(max(t_s, 0.0), path.duration_s)], path.t_s[earlier][::-1]])
    return JointPath(
        t_s=t_desc[0] - t_desc,
        q_rad=np.vstack([q_here, path.q_rad[earlier][::-1]]),
        dq_rad_s=-np.vstack([dq_here, path.dq_rad_s[earlier][::-1]]),
    )


@dataclass(frozen=True, kw_only=True)
class EscapeRoute:
    """Where an e-stop can take the arm along checked or travelled ground.

    Attributes:
        path: The route, from (about) the measured pose; follow it with
            :func:`start_route` and :func:`park_step`.
        kind: ``"retreat"``: back along the last leg to the pre-pose (then ``plan.park``
            when there is one); ``"park"``: ``plan.park`` from the pre-pose;
            ``"transit_back"``: the transit backwards to where it started.
        parks: The route ends at the park pose (the caller may then remove torque);
            ``False``: it ends elsewhere (the pre-pose without a park path, the start
            of the transit) and the caller decides what follows (hold, or plan).
    """

    path: JointPath
    kind: Literal["retreat", "park", "transit_back"]
    parks: bool


def escape_route(
    q_rad: npt.ArrayLike,
    plan: Plan,
    memory: Memory | None = None,
    *,
    gains: ParkGains | None = None,
    q_park_rad: npt.ArrayLike = PARK_Q_RAD,
    tolerance_rad: float = 0.1,
) -> EscapeRoute | None:
    """The route an e-stop takes from the measured pose ``q_rad`` for a setpoint pursued
    with ``plan``, or ``None`` where there is no safe one (then hold). No IK, no planner:
    only what was checked (the plan's paths) or travelled (the configurations the law
    recorded along the last leg, ``memory.leg_q_rad``).

    In this order:

    1. **Mid-transit** (``memory.transit`` for this plan): the transit backwards from the
       law's path clock ``memory.path_t_s`` to its start (``transit_back``) — the ground
       the arm just covered; nothing more (``parks`` only if the transit began parked).
    2. **At the pre-pose** (every joint within ``tolerance_rad / 2``): ``plan.park``, or
       ``None`` if the plan has none.
    3. **On the last leg or latched** (a recorded leg whose nearest configuration is within
       ``tolerance_rad``): back along the recorded configurations, from the nearest to
       the first (taken at the end of the transit, ≈ the pre-pose: a straight retreat
       along the wall normal, as the leg was), to the pre-pose itself, then ``plan.park``
       if there is one (``retreat``).
    4. **Without the law's memory** (or it is another plan's, or the arm is off the
       transit's reference): the nearest sample of the transit within ``tolerance_rad``
       → ``transit_back`` from there.

    Anywhere else (the arm pushed off every known path): ``None``.

    Args:
        q_rad: Measured joint angles [rad].
        plan: The plan of the setpoint being pursued.
        memory: The law's memory (:class:`~controller.impedance.Memory`), for its path
            clock and recorded leg.
        gains: Park speed and acceleration of the retreat's timing (default
            :class:`ParkGains`).
        q_park_rad: The park pose (to tell whether a route ends there) [rad].
        tolerance_rad: How far (max-norm) the arm may be from a route's start [rad].
    """
    g = gains if gains is not None else ParkGains()
    q = np.asarray(q_rad, dtype=np.float64)
    park_q = np.asarray(q_park_rad, dtype=np.float64)

    def ends_parked(path: JointPath) -> bool:
        return bool(np.max(np.abs(path.q_end_rad - park_q)) < g.tolerance_rad)

    def near(a: FloatArray) -> bool:
        return bool(np.max(np.abs(a - q)) <= tolerance_rad)

    ours = memory is not None and memory.target is not None and memory.target.plan is plan
    transit = plan.transit
    if ours and memory is not None and memory.transit:
        back = back_along(transit, memory.path_t_s)
        if near(back.q_start_rad):
            return EscapeRoute(path=back, kind="transit_back", parks=ends_parked(back))
    if np.max(np.abs(plan.q_pre_rad - q)) <= 0.5 * tolerance_rad:
        if plan.park is None:
            return None
        return EscapeRoute(path=plan.park, kind="park", parks=ends_parked(plan.park))
    if ours and memory is not None and memory.leg_q_rad:
        leg = np.array(memory.leg_q_rad)
        i = int(np.argmin(np.max(np.abs(leg - q), axis=1)))
        if near(leg[i]):
            retreat = timed_path(
                np.vstack([leg[i::-1], plan.q_pre_rad]), g.speed_rad_s, g.accel_rad_s2
            )
            if plan.park is None:
                return EscapeRoute(path=retreat, kind="retreat", parks=False)
            route = retreat.then(plan.park)
            return EscapeRoute(path=route, kind="retreat", parks=ends_parked(route))
    if not ours or memory is None or memory.transit:
        t_near = transit.nearest_time_s(q)
        back = back_along(transit, t_near)
        if near(back.q_start_rad) and t_near < transit.duration_s:
            return EscapeRoute(path=back, kind="transit_back", parks=ends_parked(back))
    return None
