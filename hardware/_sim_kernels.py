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

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

N_SERVO_ROWS = 8
N_JOINT_ROWS = 8
N_SCALARS = 8
_J6_SERVO = 6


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
def _solve_spd(A: FloatArray, b: FloatArray) -> FloatArray:
    n = b.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(max(acc, 1e-300))
            else:
                L[i, j] = acc / L[j, j]
    y = b.copy()
    for i in range(n):
        for k in range(i):
            y[i] -= L[i, k] * y[k]
        y[i] /= L[i, i]
    for i in range(n - 1, -1, -1):
        for k in range(i + 1, n):
            y[i] -= L[k, i] * y[k]
        y[i] /= L[i, i]
    return y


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
    if n_stuck > 0:
        for i in range(n):
            for j in range(i):
                Minv[i, j] = Minv[j, i]
        for _ in range(n):
            idx = np.nonzero(stuck)[0]
            m = idx.shape[0]
            if m == 0:
                break
            A = np.empty((m, m))
            rhs = np.empty(m)
            for r in range(m):
                rhs[r] = -a[idx[r]]
                for c in range(m):
                    A[r, c] = Minv[idx[r], idx[c]]
            lam = _solve_spd(A, rhs)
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
