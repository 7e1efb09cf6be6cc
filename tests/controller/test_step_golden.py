"""Golden ticks of :func:`controller.impedance.step`: recorded lock-step runs, replayed.

The ticks in ``data/step_golden.npz`` were recorded from real lock-step runs of the
console's loop on the simulator (``python -m tests.controller.test_step_golden
--record``) with the 370-line ``step`` of commit de5e528, before it became a
composition of named terms (issue 15, step 7). Each recorded tick holds what went
in (state, memory, target, the scenario's gains and obstacles) and what came out
(command, memory, diagnostics). The test feeds every tick's inputs to today's
``step`` and asserts every output array equal, bit for bit
(``np.testing.assert_array_equal``), field by field.

Scenarios (each its own arm, gains and obstacles, as the loop had them):

* ``improved_all``: improved mode with avoidance, null space and load sharing, inner
  hull (0.9, 0.75), to the latch and 3 s latched (the shared load ramps in);
* ``seed_pid``: seed mode with the integral, ceiling (0.922, 0.635), sim seed 2002:
  approach, the integral stage, its clamp and anti-windup, the frozen constant;
* ``seed_pd``: seed mode without the integral, ceiling (0.9, 0.6);
* ``rail_crossing``: latched low on the shell (1.8, 0.4), a new setpoint low on the
  inner hull (1.2, 0.4) *while latched* (the fade of the latch's torque and shared
  load), C.4 waypoints over the rail, the latch;
* ``release``: latched on the inner hull, an operator release (approach inside the
  margin, no re-latch), then the setpoint cleared (hold);
* ``stall_hold``: ceiling (0.6, 0.9), improved: the stall verdict and the hold after it;
* ``near_shell``: campaign seed 40931's ceiling point 7.5 cm from the shell, improved:
  the joint-space integral beside the repulsion (conditional integration);
* ``j2_limit``: campaign seed 1's ceiling miss, improved: integrating against J2's limit;
* ``seed_pid_no_gravity``: seed PID without gravity compensation: the integral's clamp;
* ``seed_pid_saturated``: seed PID with J2 limited to 10 N·m on a far inner-hull point:
  integrating while saturated (anti-windup), from the very tick the integral starts.

Identity is part of the input: a new :class:`~controller.target.Target` object is a
new setpoint (``target is not memory.target``), and the avoidance broad phase reuses
its last evaluation only for the very same parameters and obstacles objects. The
replay rebuilds one object per recorded object, so identities match the recording.

Not every tick is stored: every tick within a few ticks of an event (stage change,
new target, waypoint passed, saturation change, load sharing start, memory changed
by the loop between ticks) and every 5th tick otherwise.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from controller.avoidance import Obstacles
from controller.impedance import (
    ArmState,
    ControlCommand,
    Diagnostics,
    Gains,
    Memory,
    Stage,
    gains_for,
    seed_gains,
    step,
)
from controller.model import ArmModel
from controller.tank import load_tank
from controller.target import Target

DATA = Path(__file__).parent / "data" / "step_golden.npz"
STAGES = list(Stage)
MAX_WAYPOINTS = 8
STRIDE = 5
WINDOW = 3

# --- the codec: one fixed-shape array per field ----------------------------------------------
#
# Kinds: "f" float, "f?" optional float, "i" int, "b" bool, ("v", n) n floats,
# ("v?", n) optional n floats, ("m", r, c) matrix, ("bv", n) n bools, "stage", "target",
# "se3", "waypoints", "avoid_key", "transition", "strs".

MEMORY_SPEC: dict[str, Any] = {
    "stage": "stage",
    "target": "target",
    "t_stage_s": "f",
    "integral": ("v", 6),
    "constant_nm": ("v", 6),
    "fade_nm": ("v", 6),
    "fade_start_s": "f",
    "steady_since_s": "f?",
    "last_t_s": "f",
    "last_errors": ("v", 2),
    "p_virtual_m": ("v", 3),
    "y_virtual": ("v", 3),
    "hold_pose": "se3",
    "latch_allowed": "b",
    "task_torque_nm": ("v", 6),
    "waypoints": "waypoints",
    "waypoint_index": "i",
    "waypoint_since_s": "f?",
    "t_leg_s": "f",
    "share_anchor_m": ("v?", 3),
    "share_force_n": ("v?", 3),
    "share_lost": "b",
    "avoid_q_rad": ("v?", 6),
    "avoid_slack_m": "f",
    "avoid_key": "avoid_key",
    "avoid_min_clearance_m": "f?",
}
DIAGNOSTICS_SPEC: dict[str, Any] = {
    "stage": "stage",
    "transition": "transition",
    "position_error_m": "f",
    "orientation_error_rad": "f",
    "e_p_world_m": ("v", 3),
    "tau_spring_nm": ("v", 6),
    "tau_damping_nm": ("v", 6),
    "tau_gravity_nm": ("v", 6),
    "tau_integral_nm": ("v", 6),
    "tau_integral_position_nm": ("v", 6),
    "tau_integral_orientation_nm": ("v", 6),
    "tau_constant_nm": ("v", 6),
    "tau_total_nm": ("v", 6),
    "saturated": ("bv", 6),
    "within_margin": "b",
    "ramp_done": "b",
    "p_ee_world_m": ("v", 3),
    "R_world_ee": ("m", 3, 3),
    "tau_avoidance_nm": ("v", 6),
    "tau_redundancy_nm": ("v", 6),
    "tau_load_share_nm": ("v", 6),
    "min_clearance_m": "f?",
    "active_pairs": "strs",
    "waypoint_index": "i",
    "waypoint_count": "i",
    "p_goal_world_m": ("v?", 3),
    "joint2_gravity_nm": "f",
    "load_share_force_n": ("v", 3),
}
COMMAND_SPEC: dict[str, Any] = {
    "torque_nm": ("v", 6),
    "q6_goal_rad": "f",
    "magnet_on": "b",
}
STATE_SPEC: dict[str, Any] = {"t_s": "f", "q_rad": ("v", 6), "dq_rad_s": ("v", 6)}
#: Fields added after the recording, for a planned path (``Target.plan``): no recorded
#: target has a plan, so each must hold exactly its no-plan value, in and out.
UNRECORDED: dict[str, dict[str, Callable[[Any], bool]]] = {
    "Memory": {
        "transit": lambda v: v is False,
        "path_t_s": lambda v: v == 0.0,
        "path_offset_rad": lambda v: v is None,
        "t_transit_end_s": lambda v: v is None,
        "leg_q_rad": lambda v: v == (),
    },
    "Diagnostics": {
        "transit": lambda v: v is False,
        "path_progress": lambda v: v is None,
        "path_time_s": lambda v: v is None,
        "path_rate": lambda v: v is None,
        "tau_path_nm": lambda v: np.array_equal(v, np.zeros(6)),
    },
}


@dataclass
class Context:
    """The objects of one scenario, for identity: targets by index, the gains'
    avoidance parameters and the obstacles."""

    targets: list[Target]
    gains: Gains
    obstacles: Obstacles | None

    def target_index(self, target: Target | None) -> int:
        if target is None:
            return -1
        for i, t in enumerate(self.targets):
            if t is target:
                return i
        self.targets.append(target)
        return len(self.targets) - 1


def _encode_value(kind: Any, value: Any, ctx: Context) -> dict[str, Any]:
    """Encode one field as named scalars/arrays (suffixes for the extra parts)."""
    if kind == "f":
        return {"": float(value)}
    if kind == "f?":
        return {"": math.nan if value is None else float(value), "__none": value is None}
    if kind == "i":
        return {"": int(value)}
    if kind == "b":
        return {"": bool(value)}
    if kind == "stage":
        return {"": STAGES.index(value)}
    if kind == "target":
        return {"": ctx.target_index(value)}
    if kind == "se3":
        return {"": np.asarray(value.homogeneous, dtype=np.float64)}
    if kind == "waypoints":
        assert len(value) <= MAX_WAYPOINTS
        out = np.full((MAX_WAYPOINTS, 3), math.nan)
        for k, w in enumerate(value):
            out[k] = w
        return {"": out, "__count": len(value)}
    if kind == "avoid_key":
        if value is None:
            return {"": 0}
        params, obstacles = value
        assert params is ctx.gains.avoidance and obstacles is ctx.obstacles, (
            "avoid_key holds other objects than the scenario's"
        )
        return {"": 1}
    if kind == "transition":
        if value is None:
            return {"": -1, "__t_s": math.nan, "__reason": ""}
        return {"": STAGES.index(value.stage), "__t_s": float(value.t_s), "__reason": value.reason}
    if kind == "strs":
        return {"": ",".join(value)}
    if kind[0] == "v":
        return {"": np.asarray(value, dtype=np.float64).reshape(kind[1])}
    if kind[0] == "v?":
        none = value is None
        arr = np.full(kind[1], math.nan) if none else np.asarray(value, np.float64)
        return {"": arr.reshape(kind[1]), "__none": none}
    if kind[0] == "bv":
        return {"": np.asarray(value, dtype=np.bool_).reshape(kind[1])}
    if kind[0] == "m":
        return {"": np.asarray(value, dtype=np.float64).reshape(kind[1], kind[2])}
    raise AssertionError(f"unknown kind {kind!r}")


def encode(prefix: str, spec: dict[str, Any], obj: Any, ctx: Context) -> dict[str, Any]:
    """Every field of ``obj`` (a dataclass whose fields are exactly ``spec``'s, then the
    :data:`UNRECORDED` ones, which must hold their no-plan values)."""
    names = [f.name for f in fields(obj)]
    later = UNRECORDED.get(type(obj).__name__, {})
    assert names == list(spec) + list(later), f"{type(obj).__name__} fields changed: {names}"
    for name, is_default in later.items():
        assert is_default(getattr(obj, name)), f"{prefix}.{name} = {getattr(obj, name)!r}"
    out: dict[str, Any] = {}
    for name, kind in spec.items():
        for suffix, v in _encode_value(kind, getattr(obj, name), ctx).items():
            out[f"{prefix}.{name}{suffix}"] = v
    return out


def _opt(row: dict[str, Any], key: str) -> Any:
    return None if bool(row[key + "__none"]) else row[key]


def decode_memory(row: dict[str, Any], ctx: Context) -> Memory:
    """The memory that went into a recorded tick, with the scenario's objects."""
    p = "mem_in."
    n_wp = int(row[p + "waypoints__count"])
    key = int(row[p + "avoid_key"])
    assert ctx.obstacles is not None or key == 0
    target = int(row[p + "target"])
    H = np.array(row[p + "hold_pose"])
    return Memory(
        stage=STAGES[int(row[p + "stage"])],
        target=None if target < 0 else ctx.targets[target],
        t_stage_s=float(row[p + "t_stage_s"]),
        integral=np.array(row[p + "integral"]),
        constant_nm=np.array(row[p + "constant_nm"]),
        fade_nm=np.array(row[p + "fade_nm"]),
        fade_start_s=float(row[p + "fade_start_s"]),
        steady_since_s=_float_or_none(_opt(row, p + "steady_since_s")),
        last_t_s=float(row[p + "last_t_s"]),
        last_errors=(float(row[p + "last_errors"][0]), float(row[p + "last_errors"][1])),
        p_virtual_m=np.array(row[p + "p_virtual_m"]),
        y_virtual=np.array(row[p + "y_virtual"]),
        hold_pose=pin.SE3(H[:3, :3].copy(), H[:3, 3].copy()),
        latch_allowed=bool(row[p + "latch_allowed"]),
        task_torque_nm=np.array(row[p + "task_torque_nm"]),
        waypoints=tuple(np.array(w) for w in row[p + "waypoints"][:n_wp]),
        waypoint_index=int(row[p + "waypoint_index"]),
        waypoint_since_s=_float_or_none(_opt(row, p + "waypoint_since_s")),
        t_leg_s=float(row[p + "t_leg_s"]),
        share_anchor_m=_array_or_none(_opt(row, p + "share_anchor_m")),
        share_force_n=_array_or_none(_opt(row, p + "share_force_n")),
        share_lost=bool(row[p + "share_lost"]),
        avoid_q_rad=_array_or_none(_opt(row, p + "avoid_q_rad")),
        avoid_slack_m=float(row[p + "avoid_slack_m"]),
        avoid_key=None if key == 0 else (ctx.gains.avoidance, ctx.obstacles),  # type: ignore[arg-type]
        avoid_min_clearance_m=_float_or_none(_opt(row, p + "avoid_min_clearance_m")),
    )


def _float_or_none(v: Any) -> float | None:
    return None if v is None else float(v)


def _array_or_none(v: Any) -> np.ndarray | None:
    return None if v is None else np.array(v)


def encode_tick_inputs(
    state: ArmState, target: Target | None, memory: Memory, ctx: Context
) -> dict[str, Any]:
    return {
        **encode("state", STATE_SPEC, state, ctx),
        "target": ctx.target_index(target),
        **encode("mem_in", MEMORY_SPEC, memory, ctx),
    }


def encode_tick_outputs(
    command: ControlCommand, memory: Memory, diagnostics: Diagnostics, ctx: Context
) -> dict[str, Any]:
    return {
        **encode("command", COMMAND_SPEC, command, ctx),
        **encode("mem_out", MEMORY_SPEC, memory, ctx),
        **encode("diag", DIAGNOSTICS_SPEC, diagnostics, ctx),
    }


# --- scenario worlds ---------------------------------------------------------------------------


#: The seed mode's scale when the ticks were recorded (Tables 1-2 x 20, damping x 2; the
#: seed mode's own is x 10 since issue 21): the recorded runs' gains are their inputs.
RECORDED_SEED_SCALE = {"spring": 20.0, "integral": 20.0, "damping": 2.0}


def recorded_gains(mode: str, **flags: Any) -> Gains:
    """The gains a scenario was recorded with."""
    if mode == "seed":
        return seed_gains(scale=RECORDED_SEED_SCALE, **flags)
    return gains_for(mode, **flags)


def world_of(meta: dict[str, Any]) -> tuple[ArmModel, Gains, Obstacles | None, Any]:
    """The arm, gains and obstacles a scenario ran with (built as the loop had them)."""
    tank = load_tank()
    carriage = meta["carriage_m"]
    arm = ArmModel.load(T_world_base=tank.T_world_base(carriage))
    gains = recorded_gains(meta["mode"], **meta["flags"])
    if "torque_limit_nm" in meta:
        gains = replace(gains, torque_limit_nm=np.array(meta["torque_limit_nm"]))
    obstacles = Obstacles.from_tank(tank, carriage) if meta["obstacles"] else None
    return arm, gains, obstacles, tank


def _target_fields(t: Target) -> dict[str, Any]:
    return {f.name: getattr(t, f.name) for f in fields(t)}


def decode_targets(z: Any, name: str) -> list[Target]:
    out = []
    n = int(z[f"{name}::targets.count"])
    for k in range(n):
        p = f"{name}::targets.{k}."
        out.append(
            Target(
                wall=str(z[p + "wall"]),
                u_m=float(z[p + "u_m"]),
                v_m=float(z[p + "v_m"]),
                p_wall_world_m=np.array(z[p + "p_wall_world_m"]),
                normal_world=np.array(z[p + "normal_world"]),
                p_desired_world_m=np.array(z[p + "p_desired_world_m"]),
                y_desired_world=np.array(z[p + "y_desired_world"]),
                standoff_m=float(z[p + "standoff_m"]),
                q_ik_rad=np.array(z[p + "q_ik_rad"]),
            )
        )
    return out


def _scenarios() -> list[str]:
    if not DATA.exists():
        return []
    with np.load(DATA) as z:
        return list(json.loads(str(z["scenarios"])))


@pytest.fixture(scope="module")
def golden() -> Iterator[Any]:
    with np.load(DATA) as z:
        yield {k: z[k] for k in z.files}


@pytest.mark.parametrize("name", _scenarios())
def test_step_reproduces_the_recorded_ticks_bit_for_bit(golden: Any, name: str) -> None:
    meta = json.loads(str(golden[f"{name}::meta"]))
    arm, gains, obstacles, _ = world_of(meta)
    data = arm.create_data()
    ctx = Context(targets=decode_targets(golden, name), gains=gains, obstacles=obstacles)
    n_targets = len(ctx.targets)
    prefix = f"{name}::"
    keys = [k[len(prefix) :] for k in golden if k.startswith(prefix) and "targets." not in k]
    keys = [k for k in keys if k != "meta"]
    n = golden[prefix + "state.t_s"].shape[0]
    assert n > 0
    outputs = [k for k in keys if k.split(".")[0] in ("command", "mem_out", "diag")]
    for i in range(n):
        row = {k: golden[prefix + k][i] for k in keys}
        state = ArmState(
            t_s=float(row["state.t_s"]),
            q_rad=np.array(row["state.q_rad"]),
            dq_rad_s=np.array(row["state.dq_rad_s"]),
        )
        t_index = int(row["target"])
        target = None if t_index < 0 else ctx.targets[t_index]
        memory = decode_memory(row, ctx)
        command, new_memory, diag = step(arm, data, state, target, gains, memory, obstacles)
        got = encode_tick_outputs(command, new_memory, diag, ctx)
        assert len(ctx.targets) == n_targets, "step returned a target it was not given"
        assert set(got) == set(outputs)
        for k in outputs:
            np.testing.assert_array_equal(
                got[k], row[k], err_msg=f"{name}: tick {i} (t = {state.t_s:.2f} s), {k}"
            )


def test_the_recording_covers_the_stages_and_terms(golden: Any) -> None:
    """What the recording must exercise for the replay to mean anything."""
    names = _scenarios()
    assert set(names) >= {
        "improved_all",
        "seed_pid",
        "seed_pd",
        "rail_crossing",
        "release",
        "stall_hold",
    }

    def col(name: str, key: str) -> np.ndarray:
        return np.asarray(golden[f"{name}::{key}"])

    stage = {s: STAGES.index(s) for s in STAGES}
    assert (col("seed_pid", "diag.stage") == stage[Stage.INTEGRATE]).any()
    assert (col("seed_pid", "diag.tau_integral_position_nm") != 0).any()
    assert (col("seed_pd", "diag.tau_integral_nm") == 0).all()
    assert (col("improved_all", "diag.tau_load_share_nm") != 0).any()
    assert (col("improved_all", "diag.tau_redundancy_nm") != 0).any()
    assert col("rail_crossing", "diag.waypoint_count").max() >= 2
    assert (col("rail_crossing", "diag.tau_avoidance_nm") != 0).any()
    # A new setpoint while latched: the fade carries the latch's torque.
    fading = col("rail_crossing", "mem_in.fade_nm")
    assert (np.abs(fading).sum(axis=1) > 0).any()
    assert (col("release", "mem_in.latch_allowed") == 0).any()
    assert (col("stall_hold", "diag.stage") == stage[Stage.HOLD]).any()
    integrating = col("seed_pid_saturated", "diag.stage") == stage[Stage.INTEGRATE]
    assert (col("seed_pid_saturated", "diag.saturated").any(axis=1) & integrating).any()
    # Conditional integration: integrating while the repulsion acts.
    integrating = col("near_shell", "diag.stage") == stage[Stage.INTEGRATE]
    assert ((col("near_shell", "diag.tau_avoidance_nm") != 0).any(axis=1) & integrating).any()
    # The integral's clamp (no gravity compensation: the integral carries the weight).
    gains = recorded_gains("seed", gravity=False)
    xi_limit = gains.integral_limit / gains.free.integral
    assert (np.abs(col("seed_pid_no_gravity", "mem_out.integral")) == xi_limit).any()
    assert (col("seed_pid_no_gravity", "diag.tau_gravity_nm") == 0).all()


# --- the recorder (run once, before a refactor of step) ----------------------------------------


def record(out: Path = DATA) -> None:  # pragma: no cover - run by hand
    """Run the scenarios in lock-step through the console's loop and store the ticks."""
    import server.loop as loop_module
    from controller.target import wall_target
    from hardware.clock import LockstepClock
    from hardware.sim import SimConfig, SimulatedArm
    from server.loop import ClearTarget, ControlLoop, ReleaseLatch, SetTarget

    store: dict[str, Any] = {}
    names: list[str] = []
    real_step = step

    def run(
        name: str,
        *,
        mode: str,
        flags: dict[str, Any],
        seed: int,
        script: Callable[[Any, Any, Callable[..., Target]], None],
        **extra: Any,
    ) -> None:
        meta = {"mode": mode, "flags": flags, "carriage_m": None, "obstacles": True, **extra}
        arm, gains, obstacles, tank = world_of(meta)
        data = arm.create_data()
        clock = LockstepClock()
        sim = SimulatedArm(clock, tank=tank, nominal=arm, config=SimConfig(seed=seed))
        ctx = Context(targets=[], gains=gains, obstacles=obstacles)
        rows: list[dict[str, Any]] = []
        previous: list[Any] = []

        def recording_step(*args: Any) -> tuple[ControlCommand, Memory, Diagnostics]:
            _, _, state, target, gains_, memory, obstacles_ = args
            assert gains_ is gains and obstacles_ is obstacles
            row = encode_tick_inputs(state, target, memory, ctx)
            command, new_memory, diag = real_step(*args)
            row.update(encode_tick_outputs(command, new_memory, diag, ctx))
            # Did the loop change the memory between ticks (release, stall hold)?
            row["_touched"] = not (previous and previous[-1] is memory)
            previous[:] = [new_memory]
            rows.append(row)
            return command, new_memory, diag

        def make_target(wall: str, u: float, v: float) -> Target:
            return wall_target(tank, arm, data, wall, u, v, obstacles=obstacles)

        loop_module.step = recording_step  # type: ignore[assignment]
        loop = ControlLoop(
            sim, arm, gains, clock, 0.01, park_on_shutdown=False, obstacles=obstacles
        )
        loop.open_lockstep()
        try:
            script(loop, sim, make_target)
        finally:
            loop.close_lockstep()
            loop_module.step = real_step
        keep = _keep(rows)
        print(f"{name}: {len(rows)} ticks, {int(keep.sum())} kept", file=sys.stderr)
        kept = [r for r, k in zip(rows, keep, strict=True) if k]
        for key in kept[0]:
            if key.startswith("_"):
                continue
            store[f"{name}::{key}"] = np.array([r[key] for r in kept])
        store[f"{name}::meta"] = np.array(json.dumps(meta))
        store[f"{name}::targets.count"] = np.array(len(ctx.targets))
        for k, t in enumerate(ctx.targets):
            for fname, v in _target_fields(t).items():
                store[f"{name}::targets.{k}.{fname}"] = np.array(v)
        names.append(name)

    def until_latched(loop: Any, sim: Any, limit_s: float) -> None:
        loop.run_lockstep(
            limit_s, on_tick=lambda s: s.stage is Stage.COMPLIANT and sim.truth().latched
        )
        assert sim.truth().latched

    def improved_all(loop: Any, sim: Any, tgt: Callable[..., Target]) -> None:
        loop.submit(SetTarget(target=tgt("inner_hull", 0.9, 0.75), setpoint_id="a"))
        until_latched(loop, sim, 15.0)
        loop.run_lockstep(3.0)

    def seed_pid(loop: Any, sim: Any, tgt: Callable[..., Target]) -> None:
        loop.submit(SetTarget(target=tgt("ceiling", 0.922, 0.635), setpoint_id="a"))
        until_latched(loop, sim, 40.0)
        loop.run_lockstep(1.0)

    def seed_pd(loop: Any, sim: Any, tgt: Callable[..., Target]) -> None:
        loop.submit(SetTarget(target=tgt("ceiling", 0.9, 0.6), setpoint_id="a"))
        loop.run_lockstep(12.0)

    def rail_crossing(loop: Any, sim: Any, tgt: Callable[..., Target]) -> None:
        loop.submit(SetTarget(target=tgt("shell", 1.8, 0.4), setpoint_id="shell"))
        until_latched(loop, sim, 15.0)
        loop.run_lockstep(1.2)  # the shared load is ramping in
        loop.submit(SetTarget(target=tgt("inner_hull", 1.2, 0.4), setpoint_id="hull"))
        until_latched(loop, sim, 20.0)
        loop.run_lockstep(0.5)

    def release(loop: Any, sim: Any, tgt: Callable[..., Target]) -> None:
        loop.submit(SetTarget(target=tgt("inner_hull", 0.9, 0.75), setpoint_id="a"))
        until_latched(loop, sim, 15.0)
        loop.run_lockstep(2.0)
        loop.submit(ReleaseLatch())
        loop.run_lockstep(1.5)
        loop.submit(ClearTarget())
        loop.run_lockstep(1.0)

    def stall_hold(loop: Any, sim: Any, tgt: Callable[..., Target]) -> None:
        loop.submit(SetTarget(target=tgt("ceiling", 0.6, 0.9), setpoint_id="a"))
        last = loop.run_lockstep(30.0, on_tick=lambda s: s.stalled is not None)
        assert last is not None and last.stalled is not None, "no stall verdict"
        loop.run_lockstep(1.5)

    def one_point(wall: str, u: float, v: float, duration_s: float) -> Callable[..., None]:
        def script(loop: Any, sim: Any, tgt: Callable[..., Target]) -> None:
            loop.submit(SetTarget(target=tgt(wall, u, v), setpoint_id="a"))
            loop.run_lockstep(duration_s, on_tick=lambda s: s.stalled is not None)
            loop.run_lockstep(0.5)

        return script

    everything = {"avoidance": True, "redundancy": True, "load_sharing": True}
    run("improved_all", mode="improved", flags=everything, seed=0, script=improved_all)
    run("seed_pid", mode="seed", flags={}, seed=2002, script=seed_pid)
    run("seed_pd", mode="seed", flags={"integral": False}, seed=0, script=seed_pd)
    run("rail_crossing", mode="improved", flags={}, seed=2, script=rail_crossing)
    run("release", mode="improved", flags={}, seed=0, script=release)
    run("stall_hold", mode="improved", flags={}, seed=0, script=stall_hold)
    # Campaign seed 40931, point 2: integrates next to the shell (conditional integration).
    near_shell = one_point("ceiling", 0.07457518008274486, 0.9189095180904492, 14.0)
    run("near_shell", mode="improved", flags={}, seed=40931 * 1000 + 2, script=near_shell)
    # Campaign seed 1, point 7: the joint-space integral against J2's upper limit.
    j2_limit = one_point("ceiling", 0.5380755712133811, 1.1030987090700197, 16.0)
    run("j2_limit", mode="improved", flags={}, seed=1007, script=j2_limit)
    # Seed PID without gravity compensation (figures 12-13): the integral's clamp.
    no_gravity = one_point("inner_hull", 0.9, 0.75, 14.0)
    run("seed_pid_no_gravity", mode="seed", flags={"gravity": False}, seed=0, script=no_gravity)
    # Seed PID with J2 limited to 10 N·m on a far point: it integrates saturated
    # (anti-windup), until the stall verdict (torque saturated).
    far = one_point("inner_hull", 1.39, 0.63, 12.0)
    limit = [7.4, 10.0, 7.4, 7.4, 7.4, 2.5]
    run("seed_pid_saturated", mode="seed", flags={}, seed=0, script=far, torque_limit_nm=limit)
    store["scenarios"] = np.array(json.dumps(names))
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **store)
    print(f"{out}: {out.stat().st_size / 1e6:.2f} MB", file=sys.stderr)


def _keep(rows: list[dict[str, Any]]) -> np.ndarray:
    """Ticks to store: every event's neighbourhood, and every STRIDE-th tick."""
    n = len(rows)
    event = np.zeros(n, dtype=bool)
    watched = (
        "diag.stage",
        "diag.waypoint_index",
        "target",
        "mem_out.share_anchor_m__none",
        "mem_out.share_lost",
        "mem_out.avoid_key",
        "diag.active_pairs",
    )
    for i, r in enumerate(rows):
        if r["diag.transition"] >= 0 or r["_touched"]:
            event[i] = True
        if i > 0:
            prev = rows[i - 1]
            if any(np.any(r[k] != prev[k]) for k in watched):
                event[i] = True
            if np.any(r["diag.saturated"] != prev["diag.saturated"]):
                event[i] = True
    keep = np.zeros(n, dtype=bool)
    keep[::STRIDE] = True
    for e in np.flatnonzero(event).tolist():
        keep[max(e - WINDOW, 0) : e + WINDOW + 1] = True
    return keep


if __name__ == "__main__":  # pragma: no cover
    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: python -m tests.controller.test_step_golden --record")
    record()
