"""Benchmark: simulator real-time factor at 1 kHz physics, beside MuJoCo. Prints JSON.

Measured in one run so ratios are comparable on a noisy machine, 20 s simulated each:

* ``limp_fall``: a limp arm falling from the stretched pose onto the rail and
  resting there (friction, stick-slip, link contact the whole time; at rest from
  about 5 s, where steps repeating a fixed point are skipped, and
  ``limp_fall_every_step_computed`` without that);
* ``wall_hold``: the arm held on the inner hull by the magnet under gravity
  compensation and a 30 N push (tool contact every step, servo loop, thermal);
  ``wall_hold_every_step_computed`` the same with the simulator's skipping of steps that
  repeat a fixed point turned off (``repeats_skipped``: the fraction of physics steps
  so skipped, the result the same to the bit; see hardware/_sim_kernels.run_steps);
* ``approach``: a whole approach and latch under the improved controller at 100 Hz,
  the simulator's share of the time reported separately from the controller's;
* ``mujoco``: the same true arm (the seed's perturbed masses, centres of mass,
  armature, friction) as an MJCF, its link capsules (table C.1's radii) against the
  rail, pipes, robot body and walls as MuJoCo geoms, 1 ms steps, the same limp fall
  and wall hold; and the limp fall without contacts. MuJoCo is the limit beside us:
  a C engine, with none of our servo, stick-slip or magnet models.

Real-time factors are simulated time over wall time (``perf_counter``), and also
over the process's CPU time (``process_time``), which other load on a shared
machine disturbs less.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from controller.avoidance import ARM_CAPSULES, TURRET_CAPSULE
from controller.impedance import gains_for
from controller.model import ArmModel
from controller.tank import Tank, load_tank
from controller.target import wall_target
from hardware import _sim_kernels as kernels
from hardware.backend import JointCommand
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from hardware.sim_poses import pose_facing_wall
from server.loop import ControlLoop, SetTarget

SIM_S = 20.0
#: The held pose: the tool 5 mm off the inner hull at (u, v) = (0.9, 0.75) m.
WALL, WALL_U_M, WALL_V_M, HOLD_GAP_M, PUSH_N = "inner_hull", 0.9, 0.75, 0.005, 30.0


def _rates(run: Callable[[], None]) -> dict[str, float]:
    """Simulated time over wall time and over CPU time for ``run`` (SIM_S simulated)."""
    t0, c0 = time.perf_counter(), time.process_time()
    run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"real_time_factor": round(SIM_S / wall, 1), "cpu_time_factor": round(SIM_S / cpu, 1)}


def _skipped(sim: SimulatedArm) -> float:
    """The fraction of physics steps not computed because they repeated a fixed point."""
    return round(float(sim._dyn[kernels.D_REPEATS_SKIPPED]) / max(sim._step_count, 1), 3)


def limp_fall(skip_repeats: bool = True) -> dict[str, float]:
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=load_tank(), config=SimConfig(initial_q_rad=(0, 0, 0, 0, 0, 0)))
    sim._dyn[kernels.D_SKIP_REPEATS] = 1.0 if skip_repeats else 0.0
    sim.open()

    def run() -> None:
        for k in range(int(SIM_S * 100)):
            clock.sleep_until((k + 1) * 0.01)
            sim.read()

    out = _rates(run)
    assert sim.collisions, "the limp arm should lie on the rail"
    out["repeats_skipped"] = _skipped(sim)
    return out


def facing_wall(tank: Tank, arm: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    """A pose with the tool HOLD_GAP_M off the wall, every link clear (as the sim tests)."""
    return pose_facing_wall(tank, arm, WALL, WALL_U_M, WALL_V_M, HOLD_GAP_M)


def wall_hold(skip_repeats: bool = True) -> dict[str, float]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    q, n = facing_wall(tank, arm)
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(initial_q_rad=tuple(q)))
    sim._dyn[kernels.D_SKIP_REPEATS] = 1.0 if skip_repeats else 0.0
    sim.open()
    sim.enable_torque()
    sim.set_magnet(True)
    data = arm.create_data()

    def run() -> None:
        for k in range(int(SIM_S * 100)):
            r = sim.read()
            push = arm.jacobian(data, r.q_rad)[:3].T @ (-PUSH_N * n)
            tau = sim.gravity_torque()[:5] + push[:5]
            sim.write(JointCommand(torque_nm=tau, q6_goal_rad=float(q[5])))
            clock.sleep_until((k + 1) * 0.01)

    out = _rates(run)
    assert sim.truth().contact_wall == WALL, "the tool should be held on the wall"
    out["repeats_skipped"] = _skipped(sim)
    return out


# --- MuJoCo on the same arm and scene ---------------------------------------------------------


def _vec(x: npt.ArrayLike) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.asarray(x).reshape(-1))


def _quat(R: np.ndarray) -> str:
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(R, dtype=np.float64).reshape(-1))
    return _vec(quat)


def mjcf(sim: SimulatedArm) -> str:
    """The simulator's true arm and tank as MJCF: nested bodies from the pinocchio model
    (placements, axes, masses, centres of mass, inertias, armature, the seed's viscous
    and Coulomb friction as damping and frictionloss, the URDF's limits), the link
    capsules of table C.1, and the tank's obstacle capsules, robot body and walls (thin
    boxes; openings left out). Arm geoms collide with the scene only."""
    model = sim.model
    tank = sim.tank
    assert tank is not None
    arm_geom = 'contype="1" conaffinity="2" condim="3" friction="0.5"'
    scene_geom = 'contype="2" conaffinity="1" condim="3" friction="0.5"'
    world = []
    for cap in tank.obstacle_capsules():
        world.append(
            f'<geom name="{cap.name}" type="capsule" size="{cap.radius_m:.9g}" '
            f'fromto="{_vec(cap.start_m)} {_vec(cap.end_m)}" {scene_geom}/>'
        )
    body = tank.robot_body(sim.carriage_m)
    world.append(
        f'<geom name="robot_body" type="box" pos="{_vec(body.center_m)}" '
        f'size="{_vec(body.half_extents_m)}" {scene_geom}/>'
    )
    thick = 0.02
    for w in tank.walls:
        r = w.rect
        R = np.column_stack([r.u_axis, r.v_axis, r.normal])
        centre = r.origin_m + 0.5 * (r.size_u_m * r.u_axis + r.size_v_m * r.v_axis)
        centre = centre - 0.5 * thick * r.normal
        world.append(
            f'<geom name="{w.name}" type="box" pos="{_vec(centre)}" quat="{_quat(R)}" '
            f'size="{0.5 * r.size_u_m:.9g} {0.5 * r.size_v_m:.9g} {0.5 * thick}" {scene_geom}/>'
        )
    capsules = {c.start_joint: c for c in ARM_CAPSULES}
    ee = model.frames[sim.nominal.ee_frame_id].placement.translation
    nested = ""
    for i in range(model.njoints - 1, 0, -1):
        placement = model.jointPlacements[i]
        inertia = model.inertias[i]
        I_c = inertia.inertia
        kind = model.joints[i].shortname()
        axis = (
            model.joints[i].extract().axis
            if kind == "JointModelRevoluteUnaligned"
            else {"JointModelRX": (1, 0, 0), "JointModelRY": (0, 1, 0)}.get(kind, (0, 0, 1))
        )
        j = i - 1
        joint = (
            f'<joint name="J{i}" axis="{_vec(axis)}" range="{sim._lo[j]:.9g} {sim._hi[j]:.9g}" '
            f'limited="true" armature="{model.armature[j]:.9g}" '
            f'damping="{sim.true_arm.viscous_nm_s_rad[j]:.9g}" '
            f'frictionloss="{sim.true_arm.coulomb_nm[j]:.9g}"/>'
        )
        inertial = (
            f'<inertial pos="{_vec(inertia.lever)}" mass="{inertia.mass:.9g}" fullinertia="'
            f"{I_c[0, 0]:.9g} {I_c[1, 1]:.9g} {I_c[2, 2]:.9g} "
            f'{I_c[0, 1]:.9g} {I_c[0, 2]:.9g} {I_c[1, 2]:.9g}"/>'
        )
        geom = ""
        cap = capsules.get(i)
        if cap is not None:
            if cap.end_joint is not None:
                end = model.jointPlacements[cap.end_joint].translation
            else:
                end = ee * max(np.linalg.norm(ee) - cap.end_trim_m, 0.0) / np.linalg.norm(ee)
            geom = (
                f'<geom type="capsule" size="{cap.radius_m:.9g}" fromto="0 0 0 {_vec(end)}" '
                f"{arm_geom}/>"
            )
        elif i == 1:  # the turret
            geom = (
                f'<geom type="capsule" size="{TURRET_CAPSULE.radius_m:.9g}" '
                f'fromto="0 0 0 {_vec(model.jointPlacements[2].translation)}" {arm_geom}/>'
            )
        nested = (
            f'<body name="link{i}" pos="{_vec(placement.translation)}" '
            f'quat="{_quat(placement.rotation)}">{joint}{inertial}{geom}{nested}</body>'
        )
    return (
        '<mujoco model="roboship"><compiler angle="radian" autolimits="true"/>'
        f'<option timestep="{sim.config.physics_dt_s}" gravity="0 0 -9.81"/>'
        f"<worldbody>{''.join(world)}{nested}</worldbody></mujoco>"
    )


def mujoco_runs() -> dict[str, object]:
    """MuJoCo's real-time factors: limp fall onto the rail with and without contacts,
    wall hold (gravity compensation plus the push, written every 10 ms as we do)."""
    import mujoco

    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    sim = SimulatedArm(LockstepClock(), tank=tank, nominal=arm, config=SimConfig())
    model = mujoco.MjModel.from_xml_string(mjcf(sim))
    steps = round(0.01 / model.opt.timestep)

    def limp(contacts: bool) -> dict[str, float]:
        m = mujoco.MjModel.from_xml_string(mjcf(sim))
        if not contacts:
            m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        d = mujoco.MjData(m)
        d.qpos[:] = 0.0

        def run() -> None:
            for _ in range(int(SIM_S * 100)):
                mujoco.mj_step(m, d, nstep=steps)
                _ = d.qpos.copy(), d.qvel.copy()  # what a read takes

        out = _rates(run)
        out["contacts_at_rest"] = int(d.ncon)
        return out

    q, n = facing_wall(tank, arm)
    d = mujoco.MjData(model)
    d.qpos[:] = q
    mujoco.mj_forward(model, d)
    tool = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "link6")
    ee = arm.model.frames[arm.ee_frame_id].placement.translation
    jacp = np.zeros((3, model.nv))

    def hold() -> None:
        for _ in range(int(SIM_S * 100)):
            # Gravity compensation (qfrc_bias at zero speed ≈ gravity) plus the push.
            p = d.xpos[tool] + d.xmat[tool].reshape(3, 3) @ ee
            mujoco.mj_jac(model, d, jacp, None, p, tool)
            d.qfrc_applied[:] = d.qfrc_bias + jacp.T @ (-PUSH_N * n)
            mujoco.mj_step(model, d, nstep=steps)
            _ = d.qpos.copy(), d.qvel.copy()

    held = _rates(hold)
    held["contacts_at_end"] = int(d.ncon)
    return {
        "version": mujoco.__version__,
        "limp_fall": limp(True),
        "limp_fall_no_contacts": limp(False),
        "wall_hold": held,
    }


def approach() -> dict[str, float]:
    tank = load_tank()
    arm = ArmModel.load(T_world_base=tank.T_world_base())
    clock = LockstepClock()
    sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=1))
    sim.open()
    loop = ControlLoop(sim, arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False)
    loop.open_lockstep()
    target = wall_target(tank, arm, arm.create_data(), "inner_hull", 0.9, 0.75)
    loop.submit(SetTarget(target=target, setpoint_id="bench"))
    sim_time = [0.0]
    read, write = sim.read, sim.write

    def timed_read():  # type: ignore[no-untyped-def]
        t = time.perf_counter()
        out = read()
        sim_time[0] += time.perf_counter() - t
        return out

    def timed_write(cmd: JointCommand) -> JointCommand:
        t = time.perf_counter()
        out = write(cmd)
        sim_time[0] += time.perf_counter() - t
        return out

    sim.read, sim.write = timed_read, timed_write  # type: ignore[method-assign]
    t0 = time.perf_counter()
    loop.run_lockstep(SIM_S)
    wall = time.perf_counter() - t0
    return {
        "loop_real_time_factor": round(SIM_S / wall, 1),
        "sim_real_time_factor": round(SIM_S / sim_time[0], 1),
        "latched": bool(sim.truth().latched),
    }


def main() -> None:
    limp_fall()  # compile the kernels outside the timing
    results = {
        "limp_fall": limp_fall(),
        "limp_fall_every_step_computed": limp_fall(skip_repeats=False),
        "wall_hold": wall_hold(),
        "wall_hold_every_step_computed": wall_hold(skip_repeats=False),
        **approach(),
    }
    mj = mujoco_runs()
    print(
        json.dumps(
            {
                "benchmark": "simulator",
                "physics_hz": 1000,
                "control_hz": 100,
                "simulated_s": SIM_S,
                "machine": f"{platform.machine()} {_cpu()} ({os.cpu_count()} cores), "
                f"{platform.system()} {platform.release()}, python {platform.python_version()}",
                "results": results,
                "mujoco": mj,
                "ours_over_mujoco": {
                    "limp_fall": round(
                        results["limp_fall"]["cpu_time_factor"]
                        / mj["limp_fall"]["cpu_time_factor"],  # type: ignore[index]
                        2,
                    ),
                    "limp_fall_every_step_computed": round(
                        results["limp_fall_every_step_computed"]["cpu_time_factor"]
                        / mj["limp_fall"]["cpu_time_factor"],  # type: ignore[index]
                        2,
                    ),
                    "wall_hold": round(
                        results["wall_hold"]["cpu_time_factor"]
                        / mj["wall_hold"]["cpu_time_factor"],  # type: ignore[index]
                        2,
                    ),
                    "wall_hold_every_step_computed": round(
                        results["wall_hold_every_step_computed"]["cpu_time_factor"]
                        / mj["wall_hold"]["cpu_time_factor"],  # type: ignore[index]
                        2,
                    ),
                },
            },
            indent=2,
        )
    )


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


if __name__ == "__main__":
    np.seterr(all="raise")
    main()
