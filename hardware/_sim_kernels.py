"""Compiled inner loop of the simulator (numba): everything in a physics step but pinocchio.

Why numba: the 1 kHz step is ~25 small-vector operations besides the ABA call; as
numpy calls they cost ~20 µs, more than the dynamics, and held the simulator
below 50× real time. Compiled, they cost ~1 µs. The physics is the same; the
reference for what these kernels compute is the docstring of
:class:`hardware.sim.SimulatedArm`.

Packed parameters, to keep the call overhead low:

``servo`` (8 × 7, per servo in bus order):
    0 goal sign, 1 goal magnitude [N·m], 2 static cap (Torque Limit · max) [N·m],
    3 stall torque at the present voltage [N·m], 4 back-EMF slope [N·m·s/rad],
    5 back-EMF slope × goal sign, 6 effective Torque Limit fraction, 7 joint index.
``joint`` (8 × 6, per joint):
    0 lower stop [rad], 1 upper stop [rad], 2 Coulomb [N·m], 3 static [N·m],
    4 viscous [N·m·s/rad], 5 static − Coulomb [N·m], 6 (unused), 7 (unused).
``scalars`` (8,):
    0 torque enabled (0/1), 1 J6 goal [rad], 2 J6 full-PWM error [rad],
    3 1 / Stribeck speed [s/rad], 4 stick speed [rad/s], 5 stop stiffness [N·m/rad],
    6 stop damping [N·m·s/rad], 7 friction on (0/1).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

N_SERVO_ROWS = 8
N_JOINT_ROWS = 8
N_SCALARS = 8
_J6_SERVO = 6

# The simulator's state and parameters that the physics steps read and write, packed in
# one float array (``hardware.sim.SimulatedArm`` holds views of it) so that a call of
# :func:`run_steps` passes one array, not twenty: where each part starts (6 joints,
# 7 servos, at most ``DYN_MAX_LINK_CONTACTS`` link contacts).
DYN_NQ, DYN_NS, DYN_MAX_LINK_CONTACTS = 6, 7, 32
D_Q = 0  # joint angles [rad] (6)
D_V = D_Q + DYN_NQ  # joint speeds [rad/s] (6)
D_TAU_EXT = D_V + DYN_NQ  # tool-wall contact and magnet torque [N·m] (6)
D_TAU_LINKS = D_TAU_EXT + DYN_NQ  # link contact torque [N·m] (6)
D_TAU_SERVO = D_TAU_LINKS + DYN_NQ  # delivered torque per servo [N·m] (7)
D_ANCHOR = D_TAU_SERVO + DYN_NS  # the tangential spring's stick point [m] (3)
D_CONTACT = D_ANCHOR + 3  # anchor valid, normal force [N], magnet pull [N] (3)
D_CONTACT_PARAMS = D_CONTACT + 3  # :func:`wall_contact`'s params (8)
D_LIN_Q0 = D_CONTACT_PARAMS + 8  # the tool linearised at the wall: at q0 (6),
D_LIN_P0 = D_LIN_Q0 + DYN_NQ  # tool point [m] (3),
D_LIN_Y = D_LIN_P0 + 3  # tool y axis (3),
D_LIN_N = D_LIN_Y + 3  # wall normal (3),
D_LIN_J = D_LIN_N + 3  # linear Jacobian rows (3 × 6)
D_LC_Q0 = D_LIN_J + 3 * DYN_NQ  # link contacts linearised at q0 (6),
D_LC_GAP0 = D_LC_Q0 + DYN_NQ  # clearances [m] (32),
D_LC_JN = D_LC_GAP0 + DYN_MAX_LINK_CONTACTS  # normal rows (32 × 6)
D_LINK_PARAMS = D_LC_JN + DYN_MAX_LINK_CONTACTS * DYN_NQ  # link stiffness, damping (2)
D_SCALARS = D_LINK_PARAMS + 2  # ``scalars`` of the module doc (8)
D_SERVO = D_SCALARS + N_SCALARS  # ``servo`` (8 × 7)
D_JOINT = D_SERVO + N_SERVO_ROWS * DYN_NS  # ``joint`` (8 × 6)
D_STATIC = D_JOINT + N_JOINT_ROWS * DYN_NQ  # static friction per joint [N·m] (6)
D_SKIP_REPEATS = D_STATIC + DYN_NQ  # 1: skip a step that repeats a fixed point (see run_steps)
D_REPEATS_SKIPPED = D_SKIP_REPEATS + 1  # how many steps were so skipped (a count)
D_SIZE = D_REPEATS_SKIPPED + 1


@njit(cache=True)
def prepare_step(
    q: FloatArray,
    v: FloatArray,
    tau_ext: FloatArray,
    servo: FloatArray,
    joint: FloatArray,
    scalars: FloatArray,
    tau_servo_out: FloatArray,
    tau_out: FloatArray,
    stuck_out: BoolArray,
) -> int:
    """Servo torques, hard stops and friction for one step.

    Writes each servo's delivered torque, the joint torque for ABA (applied plus
    kinetic friction of the moving joints), and the joints slow enough to stick.
    Returns the number of such joints.
    """
    n = q.shape[0]
    for i in range(n):
        tau_out[i] = tau_ext[i]
    if scalars[0] > 0.5:
        for s in range(tau_servo_out.shape[0]):
            j = int(servo[7, s])
            if s == _J6_SERVO:
                stall = servo[3, s]
                err = (scalars[1] - q[j]) / scalars[2]
                pwm = max(-1.0, min(1.0, err)) * servo[6, s]
                t = stall * pwm - servo[4, s] * v[j]
                t = max(-stall, min(stall, t))
            else:
                available = max(servo[3, s] - servo[5, s] * v[j], 0.0)
                t = servo[0, s] * min(servo[1, s], min(available, servo[2, s]))
            tau_servo_out[s] = t
            tau_out[j] += t
    else:
        for s in range(tau_servo_out.shape[0]):
            tau_servo_out[s] = 0.0
    k_stop, c_stop = scalars[5], scalars[6]
    for i in range(n):
        if q[i] < joint[0, i]:
            tau_out[i] += k_stop * (joint[0, i] - q[i]) - c_stop * v[i]
        elif q[i] > joint[1, i]:
            tau_out[i] += k_stop * (joint[1, i] - q[i]) - c_stop * v[i]
    n_stuck = 0
    if scalars[7] > 0.5:
        inv_vs, stick = scalars[3], scalars[4]
        for i in range(n):
            vi = v[i]
            if abs(vi) <= stick:
                stuck_out[i] = True
                n_stuck += 1
            else:
                stuck_out[i] = False
                x = vi * inv_vs
                level = joint[2, i] + joint[5, i] * math.exp(-x * x)
                tau_out[i] -= math.copysign(level, vi) + joint[4, i] * vi
    else:
        for i in range(n):
            stuck_out[i] = False
    return n_stuck


@njit(cache=True)
def _solve_spd(A: FloatArray, b: FloatArray, m: int, L: FloatArray, y: FloatArray) -> None:
    """Solve ``A[:m, :m] y = b[:m]`` (SPD) by Cholesky into ``y[:m]``; ``L`` is scratch."""
    for i in range(m):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(max(acc, 1e-300))
            else:
                L[i, j] = acc / L[j, j]
    for i in range(m):
        y[i] = b[i]
    for i in range(m):
        for k in range(i):
            y[i] -= L[i, k] * y[k]
        y[i] /= L[i, i]
    for i in range(m - 1, -1, -1):
        for k in range(i + 1, m):
            y[i] -= L[k, i] * y[k]
        y[i] /= L[i, i]


@njit(cache=True)
def finish_step(
    q: FloatArray,
    v: FloatArray,
    a: FloatArray,
    Minv: FloatArray,
    stuck: BoolArray,
    static: FloatArray,
    n_stuck: int,
    dt: float,
) -> None:
    """Stick-slip projection and semi-implicit Euler, in place on ``q`` and ``v``.

    With joints stuck, ``a`` is the unconstrained acceleration and ``Minv`` the
    inverse mass matrix (upper triangle filled): the holding torques ``λ`` with
    ``Minv_SS λ = −a_S`` keep the stuck joints at rest if each stays within static
    friction; a joint whose ``λ`` exceeds it breaks away, with friction at the
    static level against its holding torque, and the rest is solved again.
    """
    n = q.shape[0]
    idx = np.empty(n, dtype=np.int64)
    _finish_step(q, v, a, Minv, stuck, static, n_stuck, dt, idx, np.empty((2 * n + 2, n)))


@njit(cache=True)
def _finish_step(
    q: FloatArray,
    v: FloatArray,
    a: FloatArray,
    Minv: FloatArray,
    stuck: BoolArray,
    static: FloatArray,
    n_stuck: int,
    dt: float,
    idx: npt.NDArray[np.int64],
    work: FloatArray,
) -> None:
    """:func:`finish_step` with its scratch space passed in (``idx``: n; ``work``:
    ``(2 n + 2) × n``)."""
    n = q.shape[0]
    if n_stuck > 0:
        for i in range(n):
            for j in range(i):
                Minv[i, j] = Minv[j, i]
        A = work[0:n]
        L = work[n : 2 * n]
        rhs = work[2 * n]
        lam = work[2 * n + 1]
        for _ in range(n):
            m = 0
            for i in range(n):
                if stuck[i]:
                    idx[m] = i
                    m += 1
            if m == 0:
                break
            for r in range(m):
                rhs[r] = -a[idx[r]]
                for c in range(m):
                    A[r, c] = Minv[idx[r], idx[c]]
            _solve_spd(A, rhs, m, L, lam)
            released = False
            for r in range(m):
                i = idx[r]
                if abs(lam[r]) > static[i]:
                    breakaway = math.copysign(static[i], lam[r])
                    for k in range(n):
                        a[k] += Minv[k, i] * breakaway
                    stuck[i] = False
                    released = True
            if not released:
                for r in range(m):
                    for k in range(n):
                        a[k] += Minv[k, idx[r]] * lam[r]
                for r in range(m):
                    a[idx[r]] = 0.0
                break
    for i in range(n):
        if n_stuck > 0 and stuck[i]:
            v[i] = 0.0  # held by static friction
            continue
        vi = v[i]
        vn = vi + dt * a[i]
        if vi * vn < 0.0 and static[i] > 0.0 and abs(vi) > 0.0:
            vn = 0.0  # friction cannot reverse a joint within one step: it stops it
        v[i] = vn
        q[i] += dt * vn


@njit(cache=True)
def wall_contact(
    q: FloatArray,
    v: FloatArray,
    q0: FloatArray,
    p0: FloatArray,
    J: FloatArray,
    y_tool: FloatArray,
    n: FloatArray,
    offset: float,
    anchor: FloatArray,
    contact: FloatArray,
    params: FloatArray,
    tau_out: FloatArray,
) -> None:
    """Tool–wall contact and magnet pull, as joint torques ``Jᵀ F``.

    The tool point is ``p0 + J (q − q0)``: the kinematics linearised at the last
    servo tick (``J`` = rows 0–2 of the tool Jacobian there). Over one servo period
    the tool moves millimetres, so the error is micrometres, and the step needs
    no pinocchio call. The wall plane is ``n · p = offset``.

    ``params``: 0 normal stiffness [N/m], 1 normal damping [N·s/m], 2 Coulomb
    coefficient, 3 tangential stick stiffness [N/m], 4 magnet pull at zero gap [N],
    5 magnet decay length [m], 6 magnet range [m], 7 magnet on (0/1).
    ``contact`` (in/out): 0 anchor valid (0/1), 1 normal force [N], 2 magnet pull [N].
    ``anchor`` (in/out): stick point of the tangential spring on the wall [m].
    """
    _wall_contact(
        q, v, q0, p0, J, y_tool, n, offset, anchor, contact, params, tau_out, np.empty(15)
    )


@njit(cache=True)
def _wall_contact(
    q: FloatArray,
    v: FloatArray,
    q0: FloatArray,
    p0: FloatArray,
    J: FloatArray,
    y_tool: FloatArray,
    n: FloatArray,
    offset: float,
    anchor: FloatArray,
    contact: FloatArray,
    params: FloatArray,
    tau_out: FloatArray,
    work: FloatArray,
) -> None:
    """:func:`wall_contact` with its scratch space (15 floats) passed in."""
    p = work[0:3]
    f = work[3:6]
    vel = work[6:9]
    slip = work[9:12]
    f_t = work[12:15]
    for k in range(3):
        acc = p0[k]
        for j in range(q.shape[0]):
            acc += J[k, j] * (q[j] - q0[j])
        p[k] = acc
    gap = p[0] * n[0] + p[1] * n[1] + p[2] * n[2] - offset
    f[:] = 0.0
    contact[1] = 0.0
    contact[2] = 0.0
    if not (gap < 0.0 or (params[7] > 0.5 and gap < params[6])):
        contact[0] = 0.0
        for j in range(tau_out.shape[0]):
            tau_out[j] = 0.0
        return
    if params[7] > 0.5 and gap < params[6]:
        # Pull toward the wall, weaker when the magnet face is tilted away from it.
        align = max(0.0, -(y_tool[0] * n[0] + y_tool[1] * n[1] + y_tool[2] * n[2]))
        pull = params[4] * math.exp(-max(gap, 0.0) / params[5]) * align
        for k in range(3):
            f[k] -= pull * n[k]
        contact[2] = pull
    if gap < 0.0:
        vel[:] = 0.0
        for k in range(3):
            for j in range(v.shape[0]):
                vel[k] += J[k, j] * v[j]
        v_n = vel[0] * n[0] + vel[1] * n[1] + vel[2] * n[2]
        f_n = max(0.0, -params[0] * gap - params[1] * v_n)
        if contact[0] < 0.5:
            for k in range(3):
                anchor[k] = p[k] - gap * n[k]
            contact[0] = 1.0
        for k in range(3):
            slip[k] = p[k] - anchor[k]
        s_n = slip[0] * n[0] + slip[1] * n[1] + slip[2] * n[2]
        for k in range(3):
            f_t[k] = -params[3] * (slip[k] - s_n * n[k])
        norm_t = math.sqrt(f_t[0] ** 2 + f_t[1] ** 2 + f_t[2] ** 2)
        limit = params[2] * f_n
        if norm_t > limit:
            # Sliding: the anchor follows so the spring sits at the Coulomb limit.
            for k in range(3):
                f_t[k] *= limit / norm_t
                anchor[k] = p[k] - gap * n[k] + f_t[k] / params[3]
        for k in range(3):
            f[k] += f_n * n[k] + f_t[k]
        contact[1] = f_n
    else:
        contact[0] = 0.0
    for j in range(tau_out.shape[0]):
        acc = 0.0
        for k in range(3):
            acc += J[k, j] * f[k]
        tau_out[j] = acc


# Rows of the per-servo constants passed to :func:`servo_tick`.
C_KT, C_I_STANDBY, C_R_WIND, C_HEAT_C, C_HEAT_R, C_STALL12, C_WNL12, C_VNOM, C_GOAL_MAX = range(9)
C_T_LIMIT, C_MX106, N_CONST_ROWS = 9, 10, 11
# Entries of the scalars passed to :func:`servo_tick`.
(
    H_PERIOD,
    H_SUPPLY_V,
    H_R_SUPPLY,
    H_AMBIENT,
    H_MIN_V,
    H_MAX_V,
    H_HYSTERESIS,
    H_DWELL,
    H_MASK,
    H_ENABLED,
    H_PAIR,
    H_Q6_GOAL,
    H_FULL_PWM,
    N_H,
) = range(14)
_OVERHEAT, _OVERLOAD, _VOLTAGE = 0x04, 0x20, 0x01


@njit(cache=True)
def pack_servo(
    servo: FloatArray,
    const: FloatArray,
    goal: FloatArray,
    limit: FloatArray,
    voltage_v: float,
    enabled: bool,
    pair: bool,
) -> None:
    """Fill the packed servo parameters of :func:`prepare_step` (see the module doc)."""
    n = goal.shape[0]
    for s in range(n):
        volt = voltage_v / const[C_VNOM, s]
        stall = const[C_STALL12, s] * volt
        bemf = stall / max(const[C_WNL12, s] * volt, 1e-9)
        lim = limit[s]
        if pair and s == 2:
            lim = min(limit[2], limit[1])  # the J2 slave follows its master's output
        g = goal[s] if enabled else 0.0
        sign = 1.0 if g > 0.0 else (-1.0 if g < 0.0 else 0.0)
        servo[0, s] = sign
        servo[1, s] = abs(g)
        servo[2, s] = lim * (const[C_GOAL_MAX, s] if const[C_MX106, s] > 0.5 else stall)
        servo[3, s] = stall
        servo[4, s] = bemf
        servo[5, s] = bemf * sign
        servo[6, s] = lim


@njit(cache=True)
def servo_goals(
    torque_nm: FloatArray,
    master_share: float,
    unit_nm: FloatArray,
    quantize: bool,
    magnitude_max: float,
    servo_joint: npt.NDArray[np.int64],
    goal_out: FloatArray,
) -> None:
    """The output torque each servo is asked for [N·m], as its Goal Torque register holds
    it: joint torques (J1..J5) split per servo as
    :meth:`hardware.backend.JointCommand.servo_torques_nm` (servo 1, the J2 master,
    ``master_share`` of joint 2's; servo 2, the slave, the rest), in register units
    (rounded half to even if ``quantize``), clipped to ±``magnitude_max``; 0 for J6 (the
    position servo, the last)."""
    n = goal_out.shape[0]
    for s in range(n - 1):
        t = torque_nm[servo_joint[s]]
        if s == 1:
            t *= master_share
        elif s == 2:
            t *= 1.0 - master_share
        units = t / unit_nm[s]
        if quantize:
            units = np.rint(units)
        units = min(max(units, -magnitude_max), magnitude_max)
        goal_out[s] = units * unit_nm[s]
    goal_out[n - 1] = 0.0 * unit_nm[n - 1]


@njit(cache=True)
def servo_tick(
    servo: FloatArray,
    const: FloatArray,
    temp_c: FloatArray,
    limit: FloatArray,
    sat_time_s: FloatArray,
    errors: npt.NDArray[np.int64],
    tau_servo: FloatArray,
    goal: FloatArray,
    q: FloatArray,
    v: FloatArray,
    sj: npt.NDArray[np.int64],
    h: FloatArray,
) -> float:
    """One servo housekeeping period: supply sag, I²R heating, overload timers, error
    bits and Protocol 1.0 shutdowns (Torque Limit → 0). Returns the supply voltage [V]."""
    n = temp_c.shape[0]
    period = h[H_PERIOD]
    total = 0.0
    for s in range(n):
        total += abs(tau_servo[s]) / const[C_KT, s] + const[C_I_STANDBY, s]
    voltage = max(0.0, h[H_SUPPLY_V] - h[H_R_SUPPLY] * total)
    enabled = h[H_ENABLED] > 0.5
    mask = int(h[H_MASK])
    bad_v = voltage < h[H_MIN_V] or voltage > h[H_MAX_V]
    for s in range(n):
        current = abs(tau_servo[s]) / const[C_KT, s] + const[C_I_STANDBY, s]
        heat_w = current * current * const[C_R_WIND, s]
        temp_c[s] += (
            period
            * (heat_w - (temp_c[s] - h[H_AMBIENT]) / const[C_HEAT_R, s])
            / (const[C_HEAT_C, s])
        )
        saturated = False
        if enabled:
            if const[C_MX106, s] > 0.5:
                demand = abs(goal[s])
                sign = 1.0 if goal[s] > 0.0 else -1.0
                available = max(servo[3, s] - servo[4, s] * sign * v[sj[s]], 0.0)
                cap = min(available, servo[2, s])
                saturated = demand > 0.05 and demand >= 0.995 * cap and limit[s] > 0.0
            else:
                saturated = abs(h[H_Q6_GOAL] - q[sj[s]]) > 4.0 * h[H_FULL_PWM]
        sat_time_s[s] = sat_time_s[s] + period if saturated else 0.0
        e = errors[s]
        if temp_c[s] >= const[C_T_LIMIT, s]:
            e |= _OVERHEAT
        elif temp_c[s] < const[C_T_LIMIT, s] - h[H_HYSTERESIS]:
            e &= ~_OVERHEAT
        if sat_time_s[s] >= h[H_DWELL]:
            e |= _OVERLOAD
        if bad_v:
            e |= _VOLTAGE
        else:
            e &= ~_VOLTAGE
        errors[s] = e
        if e & mask:
            limit[s] = 0.0
    pack_servo(servo, const, goal, limit, voltage, enabled, h[H_PAIR] > 0.5)
    return voltage


@njit(cache=True)
def segment_distances(
    p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray, out: FloatArray
) -> None:
    """Distance between segment pairs ``[p0[i], p1[i]]`` and ``[q0[i], q1[i]]`` [m].

    The clamping algorithm of :func:`controller.geometry.segment_segment_closest`
    (Ericson), compiled for the simulator's collision checks; tested against it.
    """
    s_out = np.empty(out.shape[0])
    t_out = np.empty(out.shape[0])
    segment_closest(p0, p1, q0, q1, out, s_out, t_out)


@njit(cache=True)
def segment_closest(
    p0: FloatArray,
    p1: FloatArray,
    q0: FloatArray,
    q1: FloatArray,
    out: FloatArray,
    s_out: FloatArray,
    t_out: FloatArray,
) -> None:
    """:func:`segment_distances` with the closest points' parameters: the closest point
    on ``P`` is ``p0 + s (p1 − p0)``, on ``Q`` ``q0 + t (q1 − q0)``."""
    for i in range(out.shape[0]):
        # The segments' directions d1, d2 and r = p0 − q0 as scalars (as arrays they were
        # three heap allocations a pair).
        d10, d11, d12 = p1[i, 0] - p0[i, 0], p1[i, 1] - p0[i, 1], p1[i, 2] - p0[i, 2]
        d20, d21, d22 = q1[i, 0] - q0[i, 0], q1[i, 1] - q0[i, 1], q1[i, 2] - q0[i, 2]
        r0, r1, r2 = p0[i, 0] - q0[i, 0], p0[i, 1] - q0[i, 1], p0[i, 2] - q0[i, 2]
        a = d10 * d10 + d11 * d11 + d12 * d12
        e = d20 * d20 + d21 * d21 + d22 * d22
        f = d20 * r0 + d21 * r1 + d22 * r2
        if a <= 1e-24 and e <= 1e-24:
            s, t = 0.0, 0.0
        elif a <= 1e-24:
            s, t = 0.0, min(max(f / e, 0.0), 1.0)
        else:
            c = d10 * r0 + d11 * r1 + d12 * r2
            if e <= 1e-24:
                t, s = 0.0, min(max(-c / a, 0.0), 1.0)
            else:
                b = d10 * d20 + d11 * d21 + d12 * d22
                denom = a * e - b * b
                s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 1e-14 * a * e else 0.0
                t = (b * s + f) / e
                if t < 0.0:
                    t, s = 0.0, min(max(-c / a, 0.0), 1.0)
                elif t > 1.0:
                    t, s = 1.0, min(max((b - c) / a, 0.0), 1.0)
        dx = r0 + s * d10 - t * d20
        dy = r1 + s * d11 - t * d21
        dz = r2 + s * d12 - t * d22
        out[i] = math.sqrt(dx * dx + dy * dy + dz * dz)
        s_out[i] = s
        t_out[i] = t


@njit(cache=True)
def link_contacts(
    q: FloatArray,
    v: FloatArray,
    q0: FloatArray,
    jn: FloatArray,
    gap0: FloatArray,
    n_active: int,
    params: FloatArray,
    tau_out: FloatArray,
) -> None:
    """Link–obstacle contact (rail, pipes, robot body, walls, turret), as joint torques.

    Each candidate contact ``i`` is linearised at the last servo tick: the clearance
    along its normal is ``gap0[i] + jn[i] · (q − q0)``, with ``jn[i] = nᵀ J_p`` the
    normal row of the contact point's (relative) Jacobian. A negative clearance is a
    penetration and pushes back with a unilateral spring-damper along the normal
    (``params``: 0 stiffness [N/m], 1 damping [N·s/m]); the contact is frictionless.
    Writes the total torque ``Σ jn[i]ᵀ f_i`` into ``tau_out``.
    """
    for j in range(tau_out.shape[0]):
        tau_out[j] = 0.0
    for i in range(n_active):
        gap = gap0[i]
        vn = 0.0
        for j in range(q.shape[0]):
            gap += jn[i, j] * (q[j] - q0[j])
            vn += jn[i, j] * v[j]
        if gap >= 0.0:
            continue
        f = -params[0] * gap - params[1] * vn
        if f <= 0.0:
            continue  # separating faster than the spring pushes: no pull
        for j in range(tau_out.shape[0]):
            tau_out[j] += jn[i, j] * f


# --- rigid-body dynamics and kinematics of the serial 6-DOF arm (numba) ----------------------
#
# The true arm's pinocchio model, packed by :func:`hardware.sim._pack_chain`: per joint
# ``i`` (chain order, parent ``i − 1``, the first on the universe) its placement in the
# parent at q = 0 (``R0[i]``, ``t0[i]``: p_parent = R0 p_i + t0), its unit rotation axis in
# its own frame (``axis[i]``), and its body's inertia ``inertia[i]`` = (mass [kg], centre
# of mass in the joint frame [m] ×3, rotational inertia about the centre of mass [kg·m²]
# as xx, xy, yy, xz, yz, zz). Spatial vectors are (linear, angular), as pinocchio's.


@njit(cache=True)
def _cross(a: FloatArray, b: FloatArray, out: FloatArray) -> None:
    x = a[1] * b[2] - a[2] * b[1]
    y = a[2] * b[0] - a[0] * b[2]
    z = a[0] * b[1] - a[1] * b[0]
    out[0], out[1], out[2] = x, y, z


@njit(cache=True)
def joint_transforms(
    q: FloatArray, R0: FloatArray, t0: FloatArray, axis: FloatArray, R_out: FloatArray
) -> None:
    """Each joint's rotation in its parent at ``q``: ``R_out[i] = R0[i] · exp(axis[i] q[i])``
    (the translation is ``t0[i]``: a revolute joint turns about its origin)."""
    for i in range(q.shape[0]):
        x, y, z = axis[i, 0], axis[i, 1], axis[i, 2]
        c, s = math.cos(q[i]), math.sin(q[i])
        C = 1.0 - c
        # exp(axis q) as scalars (a 3 × 3 temporary per joint was a heap allocation).
        j00, j01, j02 = c + x * x * C, x * y * C - z * s, x * z * C + y * s
        j10, j11, j12 = y * x * C + z * s, c + y * y * C, y * z * C - x * s
        j20, j21, j22 = z * x * C - y * s, z * y * C + x * s, c + z * z * C
        for r in range(3):
            a0, a1, a2 = R0[i, r, 0], R0[i, r, 1], R0[i, r, 2]
            R_out[i, r, 0] = a0 * j00 + a1 * j10 + a2 * j20
            R_out[i, r, 1] = a0 * j01 + a1 * j11 + a2 * j21
            R_out[i, r, 2] = a0 * j02 + a1 * j12 + a2 * j22


@njit(cache=True)
def bias_torque(
    q: FloatArray,
    v: FloatArray,
    R: FloatArray,
    t0: FloatArray,
    axis: FloatArray,
    inertia: FloatArray,
    gravity: FloatArray,
    out: FloatArray,
) -> None:
    """``C(q, v) v + g(q)`` (pinocchio's ``nonLinearEffects``) by the recursive
    Newton–Euler algorithm, with ``R`` from :func:`joint_transforms` at ``q``."""
    _bias_torque(q, v, R, t0, axis, inertia, gravity, out, np.empty((6 * q.shape[0] + 13, 3)))


@njit(cache=True)
def _bias_torque(
    q: FloatArray,
    v: FloatArray,
    R: FloatArray,
    t0: FloatArray,
    axis: FloatArray,
    inertia: FloatArray,
    gravity: FloatArray,
    out: FloatArray,
    work: FloatArray,
) -> None:
    """:func:`bias_torque` with its scratch space (``6 n + 13`` rows of 3) passed in."""
    n = q.shape[0]
    vl = work[0:n]
    vw = work[n : 2 * n]
    al = work[2 * n : 3 * n]
    aw = work[3 * n : 4 * n]
    fl = work[4 * n : 5 * n]
    fw = work[5 * n : 6 * n]
    tmp, tmp2 = work[6 * n], work[6 * n + 1]
    pvl, pvw, pal, paw = work[6 * n + 2], work[6 * n + 3], work[6 * n + 4], work[6 * n + 5]
    h, kk, ha = work[6 * n + 6], work[6 * n + 7], work[6 * n + 8]
    Ic = work[6 * n + 9 : 6 * n + 12]
    s = work[6 * n + 12]
    pvl[:] = 0.0
    pvw[:] = 0.0
    paw[:] = 0.0
    for k in range(3):
        pal[k] = -gravity[k]  # the universe accelerates up at g
    for i in range(n):
        Ri = R[i]
        # Parent velocity at this joint's origin: v_p + w_p × t
        _cross(pvw, t0[i], tmp)
        for k in range(3):
            tmp[k] += pvl[k]
        _cross(paw, t0[i], tmp2)
        for k in range(3):
            tmp2[k] += pal[k]
        qd = v[i]
        for k in range(3):
            vl[i, k] = Ri[0, k] * tmp[0] + Ri[1, k] * tmp[1] + Ri[2, k] * tmp[2]
            vw[i, k] = Ri[0, k] * pvw[0] + Ri[1, k] * pvw[1] + Ri[2, k] * pvw[2] + axis[i, k] * qd
            al[i, k] = Ri[0, k] * tmp2[0] + Ri[1, k] * tmp2[1] + Ri[2, k] * tmp2[2]
            aw[i, k] = Ri[0, k] * paw[0] + Ri[1, k] * paw[1] + Ri[2, k] * paw[2]
        # + v_i × S qd
        for k in range(3):
            s[k] = axis[i, k] * qd
        _cross(vl[i], s, tmp)
        _cross(vw[i], s, tmp2)
        for k in range(3):
            al[i, k] += tmp[k]
            aw[i, k] += tmp2[k]
        # f = I a + v ×* I v
        m = inertia[i, 0]
        c = inertia[i, 1:4]
        Ic[0, 0], Ic[0, 1], Ic[1, 1] = inertia[i, 4], inertia[i, 5], inertia[i, 6]
        Ic[0, 2], Ic[1, 2], Ic[2, 2] = inertia[i, 7], inertia[i, 8], inertia[i, 9]
        Ic[1, 0], Ic[2, 0], Ic[2, 1] = Ic[0, 1], Ic[0, 2], Ic[1, 2]
        # momentum of v: h = m (v − c × w), k = Ic w + c × h
        _cross(c, vw[i], tmp)
        for k in range(3):
            h[k] = m * (vl[i, k] - tmp[k])
        _cross(c, h, tmp)
        for k in range(3):
            kk[k] = Ic[k, 0] * vw[i, 0] + Ic[k, 1] * vw[i, 1] + Ic[k, 2] * vw[i, 2] + tmp[k]
        # I a
        _cross(c, aw[i], tmp)
        for k in range(3):
            ha[k] = m * (al[i, k] - tmp[k])
        _cross(c, ha, tmp)
        for k in range(3):
            fl[i, k] = ha[k]
            fw[i, k] = Ic[k, 0] * aw[i, 0] + Ic[k, 1] * aw[i, 1] + Ic[k, 2] * aw[i, 2] + tmp[k]
        # v ×* (h, k) = (w × h, w × k + v × h)
        _cross(vw[i], h, tmp)
        for k in range(3):
            fl[i, k] += tmp[k]
        _cross(vw[i], kk, tmp)
        _cross(vl[i], h, tmp2)
        for k in range(3):
            fw[i, k] += tmp[k] + tmp2[k]
        for k in range(3):
            pvl[k], pvw[k], pal[k], paw[k] = vl[i, k], vw[i, k], al[i, k], aw[i, k]
    for i in range(n - 1, -1, -1):
        out[i] = axis[i, 0] * fw[i, 0] + axis[i, 1] * fw[i, 1] + axis[i, 2] * fw[i, 2]
        if i > 0:
            Ri = R[i]
            for k in range(3):
                tmp[k] = Ri[k, 0] * fl[i, 0] + Ri[k, 1] * fl[i, 1] + Ri[k, 2] * fl[i, 2]
                tmp2[k] = Ri[k, 0] * fw[i, 0] + Ri[k, 1] * fw[i, 1] + Ri[k, 2] * fw[i, 2]
            for k in range(3):
                fl[i - 1, k] += tmp[k]
                fw[i - 1, k] += tmp2[k]
            _cross(t0[i], tmp, tmp2)
            for k in range(3):
                fw[i - 1, k] += tmp2[k]


@njit(cache=True)
def mass_matrix(
    R: FloatArray,
    t0: FloatArray,
    axis: FloatArray,
    inertia: FloatArray,
    armature: FloatArray,
    M: FloatArray,
) -> None:
    """The joint-space mass matrix (both triangles, armature on the diagonal) by the
    composite-rigid-body algorithm, with ``R`` from :func:`joint_transforms`."""
    n = axis.shape[0]
    _mass_matrix(R, t0, axis, inertia, armature, M, np.empty((n + 3, 13)))


@njit(cache=True)
def _mass_matrix(
    R: FloatArray,
    t0: FloatArray,
    axis: FloatArray,
    inertia: FloatArray,
    armature: FloatArray,
    M: FloatArray,
    comp: FloatArray,
) -> None:
    """:func:`mass_matrix` with its scratch space passed in: per joint the composite
    body's mass, first moment ``h = m c`` and rotational inertia about the joint origin
    (rows ``0 … n − 1`` of ``comp``, ``(n + 3) × 13``), kept in 3-vector form rather than
    as 6 × 6 spatial matrices; the last three rows are the recursion's temporaries."""
    n = axis.shape[0]
    for i in range(n):
        m = inertia[i, 0]
        cx, cy, cz = inertia[i, 1], inertia[i, 2], inertia[i, 3]
        c2 = cx * cx + cy * cy + cz * cz
        comp[i, 0] = m
        comp[i, 1], comp[i, 2], comp[i, 3] = m * cx, m * cy, m * cz
        # I_o = I_c + m (|c|² E − c cᵀ)
        ixx, ixy, iyy, ixz, iyz, izz = (
            inertia[i, 4],
            inertia[i, 5],
            inertia[i, 6],
            inertia[i, 7],
            inertia[i, 8],
            inertia[i, 9],
        )
        comp[i, 4] = ixx + m * (c2 - cx * cx)
        comp[i, 5] = comp[i, 7] = ixy - m * cx * cy
        comp[i, 6] = comp[i, 10] = ixz - m * cx * cz
        comp[i, 8] = iyy + m * (c2 - cy * cy)
        comp[i, 9] = comp[i, 11] = iyz - m * cy * cz
        comp[i, 12] = izz + m * (c2 - cz * cz)
    fl = comp[n, 0:3]
    fw = comp[n, 3:6]
    hr = comp[n + 1, 0:3]
    Ir = comp[n + 1, 4:13].reshape((3, 3))
    RI = comp[n + 2, 4:13].reshape((3, 3))
    for i in range(n - 1, -1, -1):
        m = comp[i, 0]
        h = comp[i, 1:4]
        Io = comp[i, 4:13].reshape((3, 3))
        a = axis[i]
        # Ic S for S = (0, a): (a × h, I_o a)
        _cross(a, h, fl)
        for r in range(3):
            fw[r] = Io[r, 0] * a[0] + Io[r, 1] * a[1] + Io[r, 2] * a[2]
        M[i, i] = a[0] * fw[0] + a[1] * fw[1] + a[2] * fw[2] + armature[i]
        # The force (f, n) carried down the chain in scalars (registers, not memory).
        f0, f1, f2, n0, n1, n2 = fl[0], fl[1], fl[2], fw[0], fw[1], fw[2]
        j = i
        while j > 0:
            # (f, n) to the parent's frame: (R f, R n + t × R f)
            g0 = R[j, 0, 0] * f0 + R[j, 0, 1] * f1 + R[j, 0, 2] * f2
            g1 = R[j, 1, 0] * f0 + R[j, 1, 1] * f1 + R[j, 1, 2] * f2
            g2 = R[j, 2, 0] * f0 + R[j, 2, 1] * f1 + R[j, 2, 2] * f2
            w0 = R[j, 0, 0] * n0 + R[j, 0, 1] * n1 + R[j, 0, 2] * n2
            w1 = R[j, 1, 0] * n0 + R[j, 1, 1] * n1 + R[j, 1, 2] * n2
            w2 = R[j, 2, 0] * n0 + R[j, 2, 1] * n1 + R[j, 2, 2] * n2
            tx, ty, tz = t0[j, 0], t0[j, 1], t0[j, 2]
            n0 = (ty * g2 - tz * g1) + w0
            n1 = (tz * g0 - tx * g2) + w1
            n2 = (tx * g1 - ty * g0) + w2
            f0, f1, f2 = g0, g1, g2
            j -= 1
            M[i, j] = M[j, i] = axis[j, 0] * n0 + axis[j, 1] * n1 + axis[j, 2] * n2
        if i > 0:
            # The composite body in the parent's frame and about its origin.
            Ri = R[i]
            t = t0[i]
            for r in range(3):
                hr[r] = Ri[r, 0] * h[0] + Ri[r, 1] * h[1] + Ri[r, 2] * h[2]
                for k in range(3):
                    RI[r, k] = Ri[r, 0] * Io[0, k] + Ri[r, 1] * Io[1, k] + Ri[r, 2] * Io[2, k]
            for r in range(3):
                for k in range(3):
                    Ir[r, k] = RI[r, 0] * Ri[k, 0] + RI[r, 1] * Ri[k, 1] + RI[r, 2] * Ri[k, 2]
            # I_o' = R I_o Rᵀ − (h tᵀ + t hᵀ) − m t tᵀ + (2 t·h + m |t|²) E
            th = t[0] * hr[0] + t[1] * hr[1] + t[2] * hr[2]
            tt = t[0] * t[0] + t[1] * t[1] + t[2] * t[2]
            p = i - 1
            comp[p, 0] += m
            for r in range(3):
                comp[p, 1 + r] += hr[r] + m * t[r]
                for k in range(3):
                    extra = -(hr[r] * t[k] + t[r] * hr[k]) - m * t[r] * t[k]
                    if r == k:
                        extra += 2.0 * th + m * tt
                    comp[p, 4 + 3 * r + k] += Ir[r, k] + extra


@njit(cache=True)
def _cholesky(A: FloatArray, L: FloatArray) -> None:
    n = A.shape[0]
    for i in range(n):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
        for j in range(i + 1, n):
            L[i, j] = 0.0


@njit(cache=True)
def _cholesky_solve(L: FloatArray, b: FloatArray, x: FloatArray) -> None:
    n = b.shape[0]
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * x[k]
        x[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]


@njit(cache=True)
def forward_dynamics(
    q: FloatArray,
    v: FloatArray,
    tau: FloatArray,
    chain: FloatArray,
    a_out: FloatArray,
    Minv_out: FloatArray,
    want_minv: bool,
) -> None:
    """``a = M⁻¹ (τ − C v − g)`` (what pinocchio's ``aba`` returns) and, if asked, the
    whole ``M⁻¹`` (pinocchio's ``computeMinverse``), for the packed ``chain`` of
    :func:`hardware.sim._pack_chain`."""
    n = q.shape[0]
    R0, t0, axis, inertia, armature, gravity = unpack_chain(chain, n)
    _forward_dynamics(
        q,
        v,
        tau,
        R0,
        t0,
        axis,
        inertia,
        armature,
        gravity,
        _Workspace(n),
        a_out,
        Minv_out,
        want_minv,
    )


@njit(cache=True)
def _Workspace(n: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Scratch space of :func:`_forward_dynamics`: (R, RNEA rows, CRBA bodies, M, L)."""
    return (
        np.empty((n, 3, 3)),
        np.empty((6 * n + 13, 3)),
        np.empty((n + 3, 13)),
        np.empty((n, n)),
        np.empty((n, n)),
    )


@njit(cache=True)
def _forward_dynamics(
    q: FloatArray,
    v: FloatArray,
    tau: FloatArray,
    R0: FloatArray,
    t0: FloatArray,
    axis: FloatArray,
    inertia: FloatArray,
    armature: FloatArray,
    gravity: FloatArray,
    ws: tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray],
    a_out: FloatArray,
    Minv_out: FloatArray,
    want_minv: bool,
) -> None:
    n = q.shape[0]
    R, rows, blocks, M, L = ws
    joint_transforms(q, R0, t0, axis, R)
    _bias_torque(q, v, R, t0, axis, inertia, gravity, a_out, rows)  # a_out ← b for now
    _mass_matrix(R, t0, axis, inertia, armature, M, blocks)
    _cholesky(M, L)
    for i in range(n):
        a_out[i] = tau[i] - a_out[i]
    _cholesky_solve(L, a_out, a_out)
    if want_minv:
        _cholesky_inverse(L, Minv_out, M[0])  # M's first row as scratch


@njit(cache=True)
def _cholesky_inverse(L: FloatArray, Minv_out: FloatArray, x: FloatArray) -> None:
    """``M⁻¹`` from ``M``'s Cholesky factor ``L``: column ``j`` is
    :func:`_cholesky_solve` of the unit vector ``e_j``, to the bit. The forward pass
    starts at row ``j``: above it ``x`` is exactly +0 (and so are the products with it
    that the full solve subtracts, from +0 or 1: nothing changes), at it ``1 / L_jj``."""
    n = L.shape[0]
    for j in range(n):
        for i in range(j):
            x[i] = 0.0
        x[j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            acc = 0.0
            for k in range(j, i):
                acc -= L[i, k] * x[k]
            x[i] = acc / L[i, i]
        for i in range(n - 1, -1, -1):
            acc = x[i]
            for k in range(i + 1, n):
                acc -= L[k, i] * x[k]
            x[i] = acc / L[i, i]
        for i in range(n):
            Minv_out[i, j] = x[i]


#: Floats per joint in the packed chain: R0 (9), t0 (3), axis (3), inertia (10), armature (1).
CHAIN_STRIDE = 26
#: Where each field of the packed chain starts, in floats per joint (field-major: all
#: joints' R0, then all t0, …, so that each field is one contiguous block, viewed in place).
CHAIN_R0, CHAIN_T0, CHAIN_AXIS, CHAIN_INERTIA, CHAIN_ARMATURE = 0, 9, 12, 15, 25


@njit(cache=True)
def unpack_chain(
    chain: FloatArray, n: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Views of the packed chain (no copies): (R0, t0, axis, inertia, armature, gravity)."""
    R0 = chain[CHAIN_R0 * n : CHAIN_T0 * n].reshape((n, 3, 3))
    t0 = chain[CHAIN_T0 * n : CHAIN_AXIS * n].reshape((n, 3))
    axis = chain[CHAIN_AXIS * n : CHAIN_INERTIA * n].reshape((n, 3))
    inertia = chain[CHAIN_INERTIA * n : CHAIN_ARMATURE * n].reshape((n, 10))
    armature = chain[CHAIN_ARMATURE * n : CHAIN_STRIDE * n]
    gravity = chain[CHAIN_STRIDE * n : CHAIN_STRIDE * n + 3]
    return R0, t0, axis, inertia, armature, gravity


@njit(cache=True)
def run_steps(
    n_steps: int,
    dt: float,
    near_wall: bool,
    lin_offset: float,
    lc_n: int,
    dyn: FloatArray,
    chain: FloatArray,
    broad: Any,
) -> int:
    """``n_steps`` physics steps in one call (:func:`_run_steps`), on the packed state
    ``dyn`` (``D_*`` offsets), the tool near a wall (``near_wall``, its plane's offset
    ``lin_offset`` [m]) and ``lc_n`` link contacts linearised. While there are link
    contacts they are linearised again after every step (``broad``: the arguments of
    :func:`link_broad_phase` between ``chain`` and its outputs), and the call returns
    how many there are at its end.

    Within one call nothing but the arm's state changes: a step is a function of the
    joint angles and speeds and the tool's stick anchor and contact state alone, the
    rest (servo goals and caps, the tool's linearisation at the wall, the torque of a
    wall not near) held since the last servo tick and the link contacts' linearisation
    a function of the joint angles. So once a step leaves that state bit for bit
    as it found it (an arm at rest, every joint stuck or stopped), each further step of
    the call would compute the same again, and with ``dyn[D_SKIP_REPEATS]`` set they
    are not computed: the result is the same to the last bit. ``dyn[D_REPEATS_SKIPPED]``
    counts them."""
    nq, ns, nc = DYN_NQ, DYN_NS, DYN_MAX_LINK_CONTACTS
    done, lc_n = _run_steps(
        n_steps,
        dt,
        dyn[D_Q : D_Q + nq],
        dyn[D_V : D_V + nq],
        chain,
        near_wall,
        dyn[D_LIN_Q0 : D_LIN_Q0 + nq],
        dyn[D_LIN_P0 : D_LIN_P0 + 3],
        dyn[D_LIN_J : D_LIN_J + 3 * nq].reshape((3, nq)),
        dyn[D_LIN_Y : D_LIN_Y + 3],
        dyn[D_LIN_N : D_LIN_N + 3],
        lin_offset,
        dyn[D_ANCHOR : D_ANCHOR + 3],
        dyn[D_CONTACT : D_CONTACT + 3],
        dyn[D_CONTACT_PARAMS : D_CONTACT_PARAMS + 8],
        dyn[D_TAU_EXT : D_TAU_EXT + nq],
        lc_n,
        dyn[D_LC_Q0 : D_LC_Q0 + nq],
        dyn[D_LC_JN : D_LC_JN + nc * nq].reshape((nc, nq)),
        dyn[D_LC_GAP0 : D_LC_GAP0 + nc],
        dyn[D_LINK_PARAMS : D_LINK_PARAMS + 2],
        dyn[D_TAU_LINKS : D_TAU_LINKS + nq],
        dyn[D_SERVO : D_SERVO + N_SERVO_ROWS * ns].reshape((N_SERVO_ROWS, ns)),
        dyn[D_JOINT : D_JOINT + N_JOINT_ROWS * nq].reshape((N_JOINT_ROWS, nq)),
        dyn[D_SCALARS : D_SCALARS + N_SCALARS],
        dyn[D_TAU_SERVO : D_TAU_SERVO + ns],
        dyn[D_STATIC : D_STATIC + nq],
        dyn[D_SKIP_REPEATS] > 0.5,
        broad,
    )
    dyn[D_REPEATS_SKIPPED] += n_steps - done
    return lc_n


@njit(cache=True)
def relinearise_links(
    q: FloatArray,
    chain: FloatArray,
    broad: Any,
    lc_q0: FloatArray,
    lc_jn: FloatArray,
    lc_gap0: FloatArray,
) -> int:
    """The link contacts linearised at ``q`` (:func:`link_broad_phase` with the
    arguments ``broad``), ``lc_q0`` set to ``q``; returns how many."""
    b = broad
    n = link_broad_phase(
        q, chain, b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7], b[8], b[9], b[10], b[11],
        b[12], b[13], b[14], b[15], b[16], b[17], b[18], b[19], b[20], lc_jn, lc_gap0,
    )  # fmt: skip
    for j in range(q.shape[0]):
        lc_q0[j] = q[j]
    return n


@njit(cache=True)
def _same_bits(x: float, y: float) -> bool:
    """``x`` and ``y`` are the same float to the bit (a zero's sign too; NaN is never)."""
    return x == y and math.copysign(1.0, x) == math.copysign(1.0, y)


@njit(cache=True)
def _run_steps(
    n_steps: int,
    dt: float,
    q: FloatArray,
    v: FloatArray,
    chain: FloatArray,
    near_wall: bool,
    lin_q0: FloatArray,
    lin_p0: FloatArray,
    lin_J: FloatArray,
    lin_y: FloatArray,
    lin_n: FloatArray,
    lin_offset: float,
    anchor: FloatArray,
    contact_state: FloatArray,
    contact_params: FloatArray,
    tau_ext: FloatArray,
    lc_n: int,
    lc_q0: FloatArray,
    lc_jn: FloatArray,
    lc_gap0: FloatArray,
    link_params: FloatArray,
    tau_links: FloatArray,
    servo: FloatArray,
    joint: FloatArray,
    scalars: FloatArray,
    tau_servo: FloatArray,
    static: FloatArray,
    skip_repeats: bool,
    broad: Any,
) -> tuple[int, int]:
    """``n_steps`` physics steps in one call: per step the tool-wall and link contacts,
    :func:`prepare_step`, the forward dynamics and :func:`finish_step`, exactly the
    sequence of :meth:`hardware.sim.SimulatedArm._physics_step` (whose ``pin.aba`` and
    ``pin.computeMinverse`` are :func:`forward_dynamics` here). With ``skip_repeats``,
    stops once a step left (q, v, anchor, contact state) unchanged to the bit (see
    :func:`run_steps`). Returns how many steps it computed, and how many link contacts
    are linearised at its end."""
    n = q.shape[0]
    before = np.empty(2 * n + 6)
    tau = np.empty(n)
    tau_sum = np.empty(n)
    stuck = np.zeros(n, dtype=np.bool_)
    a = np.empty(n)
    Minv = np.zeros((n, n))
    R0, t0, axis, inertia, armature, gravity = unpack_chain(chain, n)
    ws = _Workspace(n)
    idx = np.empty(n, dtype=np.int64)
    work = np.empty((2 * n + 2, n))
    contact_work = np.empty(15)
    for step in range(n_steps):
        if skip_repeats:
            if step > 0:
                repeat = True
                for i in range(n):
                    repeat = repeat and _same_bits(q[i], before[i])
                    repeat = repeat and _same_bits(v[i], before[n + i])
                for k in range(3):
                    repeat = repeat and _same_bits(anchor[k], before[2 * n + k])
                    repeat = repeat and _same_bits(contact_state[k], before[2 * n + 3 + k])
                if repeat:
                    return step, lc_n  # every further step would be this one again
            for i in range(n):
                before[i], before[n + i] = q[i], v[i]
            for k in range(3):
                before[2 * n + k], before[2 * n + 3 + k] = anchor[k], contact_state[k]
        if near_wall:
            _wall_contact(
                q,
                v,
                lin_q0,
                lin_p0,
                lin_J,
                lin_y,
                lin_n,
                lin_offset,
                anchor,
                contact_state,
                contact_params,
                tau_ext,
                contact_work,
            )
        total = tau_ext
        if lc_n:
            link_contacts(q, v, lc_q0, lc_jn, lc_gap0, lc_n, link_params, tau_links)
            for j in range(n):
                tau_sum[j] = tau_ext[j] + tau_links[j]
            total = tau_sum
        n_stuck = prepare_step(q, v, total, servo, joint, scalars, tau_servo, tau, stuck)
        _forward_dynamics(
            q, v, tau, R0, t0, axis, inertia, armature, gravity, ws, a, Minv, n_stuck > 0
        )
        _finish_step(q, v, a, Minv, stuck, static, n_stuck, dt, idx, work)
        if lc_n:
            # In contact, the linearisation is renewed at every step: held for a whole
            # servo period, its jumps at each renewal fed a limit cycle (a limp arm on
            # the rail swung J5 by ±2 mrad at up to 0.17 rad/s for ever).
            lc_n = relinearise_links(q, chain, broad, lc_q0, lc_jn, lc_gap0)
    return n_steps, lc_n


@njit(cache=True)
def forward_kinematics(q: FloatArray, chain: FloatArray, oR: FloatArray, op: FloatArray) -> None:
    """Each joint's placement in the world at ``q`` (pinocchio's ``data.oMi[1:]``):
    rotation ``oR[i]`` and origin ``op[i]`` [m]."""
    n = q.shape[0]
    R0, t0, axis, _, _, _ = unpack_chain(chain, n)
    R = np.empty((n, 3, 3))
    joint_transforms(q, R0, t0, axis, R)
    for i in range(n):
        if i == 0:
            for r in range(3):
                op[0, r] = t0[0, r]
                for k in range(3):
                    oR[0, r, k] = R[0, r, k]
            continue
        for r in range(3):
            op[i, r] = (
                op[i - 1, r]
                + oR[i - 1, r, 0] * t0[i, 0]
                + oR[i - 1, r, 1] * t0[i, 1]
                + oR[i - 1, r, 2] * t0[i, 2]
            )
            for k in range(3):
                oR[i, r, k] = (
                    oR[i - 1, r, 0] * R[i, 0, k]
                    + oR[i - 1, r, 1] * R[i, 1, k]
                    + oR[i - 1, r, 2] * R[i, 2, k]
                )


@njit(cache=True)
def link_segments(
    q: FloatArray,
    chain: FloatArray,
    ee_t: FloatArray,
    trim_m: float,
    oR: FloatArray,
    op: FloatArray,
    a_out: FloatArray,
    b_out: FloatArray,
) -> None:
    """The link capsules' axes (J2→J3, …, J5→J6, J6→tool trimmed by ``trim_m``) at ``q``
    [m], with the joints' world placements in ``oR``, ``op`` (:func:`forward_kinematics`);
    ``ee_t`` is the tool point in the last joint's frame [m]."""
    forward_kinematics(q, chain, oR, op)
    n = q.shape[0]
    for k in range(5):
        for r in range(3):
            a_out[k, r] = op[k + 1, r]
            if k < 4:
                b_out[k, r] = op[k + 2, r]
    axis = np.empty(3)
    for r in range(3):
        p_ee = op[n - 1, r] + oR[n - 1, r, 0] * ee_t[0] + oR[n - 1, r, 1] * ee_t[1]
        p_ee += oR[n - 1, r, 2] * ee_t[2]
        axis[r] = p_ee - op[5, r]
    length = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
    scale = max(length - trim_m, 0.0) / max(length, 1e-9)
    for r in range(3):
        b_out[4, r] = op[5, r] + axis[r] * scale


@njit(cache=True)
def _normal_row(
    chain: FloatArray,
    oR: FloatArray,
    op: FloatArray,
    joint: int,
    point: FloatArray,
    normal: FloatArray,
    sign: float,
    row: FloatArray,
) -> None:
    """``row += sign · nᵀ J_p``: the normal velocity per joint rate of a point moving
    rigidly with ``joint`` (1-based, pinocchio's numbering): column ``j ≤ joint`` is
    ``n · (ω_j × (p − o_j))`` with ``ω_j`` the joint's world axis."""
    n = oR.shape[0]
    ax = chain[CHAIN_AXIS * n : CHAIN_INERTIA * n].reshape((n, 3))
    for j in range(joint):
        a0, a1, a2 = ax[j, 0], ax[j, 1], ax[j, 2]
        w0 = oR[j, 0, 0] * a0 + oR[j, 0, 1] * a1 + oR[j, 0, 2] * a2
        w1 = oR[j, 1, 0] * a0 + oR[j, 1, 1] * a1 + oR[j, 1, 2] * a2
        w2 = oR[j, 2, 0] * a0 + oR[j, 2, 1] * a1 + oR[j, 2, 2] * a2
        r0, r1, r2 = point[0] - op[j, 0], point[1] - op[j, 1], point[2] - op[j, 2]
        c0 = w1 * r2 - w2 * r1
        c1 = w2 * r0 - w0 * r2
        c2 = w0 * r1 - w1 * r0
        row[j] += sign * (c0 * normal[0] + c1 * normal[1] + c2 * normal[2])


@njit(cache=True)
def _pair_segments(
    a: FloatArray,
    b: FloatArray,
    op: FloatArray,
    pair_link: npt.NDArray[np.int64],
    pair_q0: FloatArray,
    pair_q1: FloatArray,
    pair_turret: BoolArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The two segments of each capsule pair at the present pose, as (p0, p1, q0, q1):
    the link's axis (``a[k]``, ``b[k]`` of :func:`link_segments`, ``k = pair_link[i]``)
    and the obstacle's, its own (``pair_q0``, ``pair_q1``) or, for a turret pair, the
    turret's axis J1→J2 (``op[0]``, ``op[1]`` of :func:`forward_kinematics`)."""
    n_pairs = pair_link.shape[0]
    p0 = np.empty((n_pairs, 3))
    p1 = np.empty((n_pairs, 3))
    q0 = pair_q0.copy()
    q1 = pair_q1.copy()
    for i in range(n_pairs):
        k = pair_link[i]
        for r in range(3):
            p0[i, r] = a[k, r]
            p1[i, r] = b[k, r]
        if pair_turret[i]:
            for r in range(3):
                q0[i, r] = op[0, r]
                q1[i, r] = op[1, r]
    return p0, p1, q0, q1


@njit(cache=True)
def link_broad_phase(
    q: FloatArray,
    chain: FloatArray,
    ee_t: FloatArray,
    trim_m: float,
    link_radius: FloatArray,
    link_joint: npt.NDArray[np.int64],
    pair_link: npt.NDArray[np.int64],
    pair_q0: FloatArray,
    pair_q1: FloatArray,
    pair_radius: FloatArray,
    pair_turret: BoolArray,
    w_n: FloatArray,
    w_offset: FloatArray,
    w_frames: FloatArray,
    w_b: FloatArray,
    w_size: FloatArray,
    op_wall: npt.NDArray[np.int64],
    op_box: FloatArray,
    body_center: FloatArray,
    body_half: FloatArray,
    samples: FloatArray,
    margin_m: float,
    extent_tol_m: float,
    jn_out: FloatArray,
    gap_out: FloatArray,
) -> int:
    """:meth:`hardware.sim.SimulatedArm._link_broad_phase` compiled: the link-obstacle
    contacts within ``margin_m``, nearest first (at most ``len(gap_out)``), each as its
    clearance and normal Jacobian row. Returns how many."""
    nq = q.shape[0]
    oR = np.empty((nq, 3, 3))
    op = np.empty((nq, 3))
    n_links = link_radius.shape[0]
    a = np.empty((n_links, 3))
    b = np.empty((n_links, 3))
    link_segments(q, chain, ee_t, trim_m, oR, op, a, b)
    n_pairs = pair_link.shape[0]
    n_samples = samples.shape[0]
    n_pts = n_links * n_samples
    n_walls = w_n.shape[0]
    cap = n_pairs + n_pts * (n_walls + 1)
    c_link = np.empty(cap, dtype=np.int64)
    c_point = np.empty((cap, 3))
    c_normal = np.empty((cap, 3))
    c_gap = np.empty(cap)
    c_turret = np.zeros(cap, dtype=np.bool_)
    m = 0
    # Capsule obstacles (rail, posts, pipes) and the turret: exact closest points.
    if n_pairs:
        p0, p1, q0, q1 = _pair_segments(a, b, op, pair_link, pair_q0, pair_q1, pair_turret)
        dist = np.empty(n_pairs)
        sp = np.empty(n_pairs)
        tq = np.empty(n_pairs)
        segment_closest(p0, p1, q0, q1, dist, sp, tq)
        for i in range(n_pairs):
            if not dist[i] < pair_radius[i] + margin_m:
                continue
            k = pair_link[i]
            length = 0.0
            for r in range(3):
                c_point[m, r] = a[k, r] + sp[i] * (b[k, r] - a[k, r])
                c_normal[m, r] = c_point[m, r] - (q0[i, r] + tq[i] * (q1[i, r] - q0[i, r]))
                length += c_normal[m, r] ** 2
            length = math.sqrt(length)
            if length < 1e-9:
                continue  # axes cross: no defined direction this tick
            for r in range(3):
                c_normal[m, r] /= length
            c_link[m] = k
            c_gap[m] = dist[i] - pair_radius[i]
            c_turret[m] = pair_turret[i]
            m += 1
    # Points along each link: against the walls' solid parts and the robot body.
    pts = np.empty((n_pts, 3))
    r_pts = np.empty(n_pts)
    ee_link = n_links - 1
    for k in range(n_links):
        for s in range(n_samples):
            x = samples[s]
            for r in range(3):
                pts[k * n_samples + s, r] = a[k, r] * (1.0 - x) + b[k, r] * x
            r_pts[k * n_samples + s] = link_radius[k]
    for idx in range(n_pts):
        if idx // n_samples == ee_link:
            continue  # the tool on a wall is the tool-wall contact's (friction, magnet)
        for w in range(n_walls):
            d = 0.0
            for r in range(3):
                d += pts[idx, r] * w_n[w, r]
            d -= w_offset[w]
            if not d < r_pts[idx] + margin_m:
                continue
            u = -w_b[w, 1]
            vv = -w_b[w, 2]
            for r in range(3):
                u += w_frames[w, 1, r] * pts[idx, r]
                vv += w_frames[w, 2, r] * pts[idx, r]
            solid = -extent_tol_m <= u <= w_size[w, 0] + extent_tol_m and (
                -extent_tol_m <= vv <= w_size[w, 1] + extent_tol_m
            )
            if solid:
                for o in range(op_wall.shape[0]):
                    inside = op_box[o, 0] < u < op_box[o, 1] and op_box[o, 2] < vv < op_box[o, 3]
                    if op_wall[o] == w and inside:
                        solid = False
                        break
            if solid:
                c_link[m] = idx // n_samples
                for r in range(3):
                    c_point[m, r] = pts[idx, r]
                    c_normal[m, r] = w_n[w, r]
                c_gap[m] = d - r_pts[idx]
                c_turret[m] = False
                m += 1
    rel = np.empty(3)
    g = np.empty(3)
    for idx in range(n_pts):
        if idx // n_samples == 0 and idx % n_samples == 0:
            continue  # the shoulder sits on the body by design
        outside_sq = 0.0
        gmax = -np.inf
        for r in range(3):
            rel[r] = pts[idx, r] - body_center[r]
            g[r] = abs(rel[r]) - body_half[r]
            outside_sq += max(g[r], 0.0) ** 2
            gmax = max(gmax, g[r])
        outside = math.sqrt(outside_sq) + min(gmax, 0.0)
        if not outside < r_pts[idx] + margin_m:
            continue
        if outside > 0.0:
            for r in range(3):
                closest = body_center[r] + min(max(rel[r], -body_half[r]), body_half[r])
                c_normal[m, r] = (pts[idx, r] - closest) / max(outside, 1e-12)
        else:  # inside: out through the nearest face
            axis = 0
            for r in range(1, 3):
                if g[r] > g[axis]:
                    axis = r
            for r in range(3):
                c_normal[m, r] = 0.0
            c_normal[m, axis] = 1.0 if rel[axis] >= 0.0 else -1.0
        c_link[m] = idx // n_samples
        for r in range(3):
            c_point[m, r] = pts[idx, r]
        c_gap[m] = outside - r_pts[idx]
        c_turret[m] = False
        m += 1
    if m == 0:
        return 0
    order = np.argsort(c_gap[:m], kind="mergesort")  # stable, as list.sort
    count = min(m, gap_out.shape[0])
    for i in range(count):
        c = order[i]
        row = jn_out[i]
        row[:] = 0.0
        _normal_row(chain, oR, op, link_joint[c_link[c]], c_point[c], c_normal[c], 1.0, row)
        if c_turret[c]:  # the turret moves too: the relative velocity counts
            _normal_row(chain, oR, op, 1, c_point[c], c_normal[c], -1.0, row)
        gap_out[i] = c_gap[c]
    return count


@njit(cache=True)
def collision_depths(
    q: FloatArray,
    chain: FloatArray,
    ee_t: FloatArray,
    trim_m: float,
    link_radius: FloatArray,
    pair_link: npt.NDArray[np.int64],
    pair_q0: FloatArray,
    pair_q1: FloatArray,
    pair_radius: FloatArray,
    pair_turret: BoolArray,
    w_n: FloatArray,
    w_offset: FloatArray,
    w_origin: FloatArray,
    w_u: FloatArray,
    w_v: FloatArray,
    w_size: FloatArray,
    body_center: FloatArray,
    body_half: FloatArray,
    samples: FloatArray,
    pair_depth: FloatArray,
    wall_depth: FloatArray,
    body_depth: FloatArray,
    hit_index: npt.NDArray[np.int64],
    hit_depth: FloatArray,
) -> tuple[float, int]:
    """:meth:`hardware.sim.SimulatedArm._check_collisions` compiled: the penetration
    depth of each capsule pair (``pair_depth``), of each link in each wall's rectangle
    (``wall_depth``, links × walls) and in the robot body (``body_depth``) [m]; −inf
    where there is none. Returns the clearance of the nearest pair [m] (walls taken as
    whole planes, the tool's samples left out of the walls', the shoulder's first
    sample out of the body's) and how many depths were found: their flat indices into
    (pairs, links × walls, links), in that order, in ``hit_index`` and the depths in
    ``hit_depth``."""
    nq = q.shape[0]
    oR = np.empty((nq, 3, 3))
    op = np.empty((nq, 3))
    n_links = link_radius.shape[0]
    a = np.empty((n_links, 3))
    b = np.empty((n_links, 3))
    link_segments(q, chain, ee_t, trim_m, oR, op, a, b)
    nearest = np.inf
    hits = 0
    n_pairs = pair_link.shape[0]
    if n_pairs:
        p0, p1, q0, q1 = _pair_segments(a, b, op, pair_link, pair_q0, pair_q1, pair_turret)
        dist = np.empty(n_pairs)
        segment_distances(p0, p1, q0, q1, dist)
        for i in range(n_pairs):
            if dist[i] < pair_radius[i]:
                hits += 1
        for i in range(n_pairs):
            nearest = min(nearest, dist[i] - pair_radius[i])
            pair_depth[i] = pair_radius[i] - dist[i] if dist[i] < pair_radius[i] else -np.inf
    n_samples = samples.shape[0]
    n_walls = w_n.shape[0]
    ee_link = n_links - 1
    wall_depth[:, :] = -np.inf
    body_depth[:] = -np.inf
    p = np.empty(3)
    for idx in range(n_links * n_samples):
        k = idx // n_samples
        x = samples[idx % n_samples]
        rk = link_radius[k]
        for r in range(3):
            p[r] = a[k, r] * (1.0 - x) + b[k, r] * x
        for w in range(n_walls):
            d = p[0] * w_n[w, 0] + p[1] * w_n[w, 1] + p[2] * w_n[w, 2] - w_offset[w]
            if k != ee_link:
                nearest = min(nearest, d - rk)
            if d < rk:
                u = 0.0
                v = 0.0
                for r in range(3):
                    u += (p[r] - w_origin[w, r]) * w_u[w, r]
                    v += (p[r] - w_origin[w, r]) * w_v[w, r]
                if w_size[w, 0] >= u >= 0.0 and w_size[w, 1] >= v >= 0.0:
                    wall_depth[k, w] = max(wall_depth[k, w], rk - d)
                    hits += 1
        outside_sq = 0.0
        gmax = -np.inf
        for r in range(3):
            g = abs(p[r] - body_center[r]) - body_half[r]
            outside_sq += max(g, 0.0) ** 2
            gmax = max(gmax, g)
        outside = math.sqrt(outside_sq) + min(gmax, 0.0)
        if idx > 0:
            nearest = min(nearest, outside - rk)
        if outside < rk and not (k == 0 and idx % n_samples == 0):
            body_depth[k] = max(body_depth[k], rk - outside)
            hits += 1
    if hits == 0:
        return nearest, 0
    m = 0
    for i in range(n_pairs):
        if pair_depth[i] > -np.inf:
            hit_index[m] = i
            hit_depth[m] = pair_depth[i]
            m += 1
    for k in range(n_links):
        for w in range(n_walls):
            if wall_depth[k, w] > -np.inf:
                hit_index[m] = n_pairs + k * n_walls + w
                hit_depth[m] = wall_depth[k, w]
                m += 1
    for k in range(n_links):
        if body_depth[k] > -np.inf:
            hit_index[m] = n_pairs + n_links * n_walls + k
            hit_depth[m] = body_depth[k]
            m += 1
    return nearest, m


@njit(cache=True)
def tool_broad_phase(
    q: FloatArray,
    chain: FloatArray,
    ee_R: FloatArray,
    ee_t: FloatArray,
    w_frames: FloatArray,
    w_b: FloatArray,
    w_size: FloatArray,
    op_wall: npt.NDArray[np.int64],
    op_box: FloatArray,
    extent_tol_m: float,
    near_m: float,
    p_out: FloatArray,
    J_out: FloatArray,
    y_out: FloatArray,
) -> int:
    """:meth:`hardware.sim.SimulatedArm._broad_phase` compiled: the wall whose solid face
    the tool point is over, the nearest such (ties: the first), if it is closer than
    ``near_m`` [m]; then the tool point ``p_out`` [m], the linear rows of its world-aligned
    Jacobian ``J_out`` and the tool's y axis ``y_out`` at ``q``. Returns the wall's
    index, or −1."""
    nq = q.shape[0]
    oR = np.empty((nq, 3, 3))
    op = np.empty((nq, 3))
    forward_kinematics(q, chain, oR, op)
    last = nq - 1
    for r in range(3):
        p_out[r] = op[last, r]
        for k in range(3):
            p_out[r] += oR[last, r, k] * ee_t[k]
    best = -1
    best_d = np.inf
    for w in range(w_frames.shape[0]):
        d = -w_b[w, 0]
        u = -w_b[w, 1]
        v = -w_b[w, 2]
        for r in range(3):
            d += w_frames[w, 0, r] * p_out[r]
            u += w_frames[w, 1, r] * p_out[r]
            v += w_frames[w, 2, r] * p_out[r]
        if not (u >= 0.0 and v >= 0.0 and u <= w_size[w, 0] and v <= w_size[w, 1]):
            continue
        solid = -extent_tol_m <= u <= w_size[w, 0] + extent_tol_m and (
            -extent_tol_m <= v <= w_size[w, 1] + extent_tol_m
        )
        for o in range(op_wall.shape[0]):
            inside = op_box[o, 0] < u < op_box[o, 1] and op_box[o, 2] < v < op_box[o, 3]
            if op_wall[o] == w and inside:
                solid = False
                break
        if solid and d < best_d:
            best, best_d = w, d
    if best < 0 or not best_d < near_m:
        return -1
    ax = chain[CHAIN_AXIS * nq : CHAIN_INERTIA * nq].reshape((nq, 3))
    wj = np.empty(3)
    rj = np.empty(3)
    c = np.empty(3)
    for j in range(nq):
        for k in range(3):
            wj[k] = oR[j, k, 0] * ax[j, 0] + oR[j, k, 1] * ax[j, 1]
            wj[k] += oR[j, k, 2] * ax[j, 2]
            rj[k] = p_out[k] - op[j, k]
        _cross(wj, rj, c)
        for k in range(3):
            J_out[k, j] = c[k]
    for r in range(3):
        y_out[r] = oR[last, r, 0] * ee_R[0, 1] + oR[last, r, 1] * ee_R[1, 1]
        y_out[r] += oR[last, r, 2] * ee_R[2, 1]
    return best


#: Layout of :func:`quantised_reading`'s output: encoder angle (6), speed (6), Present
#: Load (7), temperature (7), Torque Limit (7).
READ_Q, READ_DQ, READ_LOAD, READ_TEMP, READ_LIMIT, READ_SIZE = 0, 6, 12, 19, 26, 33


@njit(cache=True)
def quantised_reading(
    q: FloatArray,
    v: FloatArray,
    offset_counts: npt.NDArray[np.int64],
    tau_servo: FloatArray,
    goal_max: FloatArray,
    temp_c: FloatArray,
    limit: FloatArray,
    rad_per_count: float,
    rad_s_per_unit: float,
    magnitude_max: float,
    out: FloatArray,
) -> None:
    """What the servos report, quantised as theirs (round half to even, as ``np.round``),
    into ``out`` (``READ_*`` offsets): encoder angle [rad], speed [rad/s], Present Load,
    temperature [°C], Torque Limit."""
    for i in range(q.shape[0]):
        out[READ_Q + i] = np.rint(q[i] / rad_per_count + offset_counts[i]) * rad_per_count
        speed = min(max(np.rint(v[i] / rad_s_per_unit), -magnitude_max), magnitude_max)
        out[READ_DQ + i] = speed * rad_s_per_unit
    for s in range(tau_servo.shape[0]):
        out[READ_LOAD + s] = np.rint(tau_servo[s] / goal_max[s] * 1000.0) / 1000.0
        out[READ_TEMP + s] = np.rint(temp_c[s])
        out[READ_LIMIT + s] = np.rint(limit[s] * magnitude_max) / magnitude_max
