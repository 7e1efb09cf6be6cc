"""Inspection records from a real mission run on the simulator (lock-step): every field
with the value the run had, kept by the store across a reopen; the CSV parses back to
the records; the 3D view draws one marker per point, coloured by result, and a click on a
marker shows its record."""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from controller.impedance import gains_for
from controller.model import ArmModel
from controller.tank import Tank
from controller.target import MARGIN_POSITION_M
from hardware.clock import LockstepClock
from hardware.sim import SimConfig, SimulatedArm
from server.commands import EmergencyStop
from server.inspection import (
    FINDING_COLOURS,
    InspectionRecord,
    build_record,
    carriage_now_m,
    records_from_dicts,
)
from server.inspection_report import CSV_COLUMNS, render_csv
from server.loop import ControlLoop, Snapshot
from server.mission_run import MissionRun, PlannedPoint, PointStarted
from server.missions import MissionPoint, MissionStore, PointResult, PointState
from server.scene import INSPECTION_MARKER_LIFT_M, SceneView
from server.simulate import Scenario, build
from server.verdicts import STAGE_KEYS, Finding, PointOutcome
from tests.net import free_port

STEP_S = 0.05  # the runner is stepped at 20 Hz, as the console does
DWELL_S = 0.3


class _Run:
    """A mission run on the lock-step loop: the runner's progress and the snapshot at each
    verdict (the one the console builds the record from)."""

    def __init__(self) -> None:
        self.tank, self.arm, self.target = build(Scenario(wall="inner_hull", u_m=0.9, v_m=0.75))
        clock = LockstepClock()
        sim = SimulatedArm(clock, tank=self.tank, nominal=self.arm, config=SimConfig(seed=0))
        self.loop = ControlLoop(
            sim, self.arm, gains_for("improved"), clock, 0.01, park_on_shutdown=False
        )
        self.loop.open_lockstep()
        self.outcomes: list[tuple[PointOutcome, Snapshot]] = []

    def drive(self, run: MissionRun, seconds: float, *, estop_point: int | None = None) -> None:
        mark = self.loop.events_since(0)[0]
        next_step = 0.0
        started: dict[int, float] = {}
        for _ in range(int(seconds / 0.01)):
            t = self.loop.clock.now()
            snap = self.loop.tick_once()
            mark, events = self.loop.events_since(mark)
            if estop_point in started and snap.t_s - started[estop_point] > 1.0:
                self.loop.submit(EmergencyStop(reason="operator"))
                estop_point = None
            if snap.t_s >= next_step:
                next_step = snap.t_s + STEP_S
                for command in run.step(snap, events):
                    self.loop.submit(command)
                for p in run.take_progress():
                    if isinstance(p, PointStarted):
                        started[p.index] = p.t_s
                    else:
                        self.outcomes.append((p, snap))
            if run.done:
                return
            self.loop.clock.sleep_until(t + 0.01)
        raise AssertionError("the mission did not end in time")


@pytest.fixture(scope="module")
def mission_run() -> Iterator[tuple[_Run, list[PlannedPoint]]]:
    r = _Run()
    points = [
        PlannedPoint(wall="ceiling", u_m=0.1, v_m=2.9, dwell_s=0.0, target=None, error="far"),
        PlannedPoint(wall="inner_hull", u_m=0.9, v_m=0.75, dwell_s=DWELL_S, target=r.target),
        PlannedPoint(wall="inner_hull", u_m=0.9, v_m=0.75, dwell_s=DWELL_S, target=r.target),
    ]
    run = MissionRun(points)
    # The first point cannot be resolved, the second latches, the third is e-stopped 1 s
    # into its approach (after a release the arm is near the wall again, so an e-stop
    # that came later would find it latched already).
    try:
        r.drive(run, 30.0, estop_point=2)
        yield r, points
    finally:
        r.loop.close_lockstep()


def _records(r: _Run, points: list[PlannedPoint]) -> list[InspectionRecord]:
    return [
        build_record(
            MissionPoint(
                wall=points[o.index].wall, u_m=points[o.index].u_m, v_m=points[o.index].v_m
            ),
            o,
            tank=r.tank,
            carriage_m=carriage_now_m(snap, None, r.tank),
        )
        for o, snap in r.outcomes
    ]


def _tool_point(arm: ArmModel, q_rad: tuple[float, ...]) -> np.ndarray:
    data = arm.create_data()
    pin.framesForwardKinematics(arm.model, data, np.asarray(q_rad))
    return np.array(data.oMf[arm.ee_frame_id].translation)


def test_every_point_with_a_verdict_has_its_record_with_the_runs_values(
    mission_run: tuple[_Run, list[PlannedPoint]],
) -> None:
    r, points = mission_run
    refused, latched, faulted = _records(r, points)
    assert [x.result for x in (refused, latched, faulted)] == [
        Finding.REFUSED,
        Finding.LATCHED,
        Finding.FAULTED,
    ]
    tank, target = r.tank, r.target
    for rec, p in zip((refused, latched, faulted), points, strict=True):
        assert (rec.wall, rec.u_m, rec.v_m) == (p.wall, p.u_m, p.v_m)
        # The carriage where the loop (or the configuration) says; today the tank default.
        assert rec.carriage_m == pytest.approx(tank.carriage.position_m)
        assert rec.q_rad is not None and len(rec.q_rad) == 6
        # Time per stage: the buckets add up to the point's duration.
        assert set(rec.stage_s) <= set(STAGE_KEYS)
        assert sum(rec.stage_s.values()) == pytest.approx(rec.duration_s, abs=1e-9)
        assert rec.duration_s == pytest.approx(rec.t_end_s - rec.t_start_s)
    # The refused point: its tank-frame point is still where the wall says (for the map).
    p_ceiling, n_ceiling = tank.point_on_wall("ceiling", 0.1, 2.9)
    assert np.allclose(refused.p_world_m, p_ceiling) and np.allclose(
        refused.normal_world, n_ceiling
    )
    assert refused.detail == "far" and refused.q_at == "verdict" and refused.duration_s == 0.0
    assert refused.residual_m is None and refused.latch_offset_m is None
    # The latched point: where it is, the joints at the latch, the errors then.
    assert np.allclose(latched.p_world_m, target.p_wall_world_m, atol=1e-12)
    assert np.allclose(latched.normal_world, tank.wall("inner_hull").normal)
    assert latched.q_at == "latch" and latched.verdict == "reached" and latched.detail == ""
    p_tool = _tool_point(r.arm, latched.q_rad)  # type: ignore[arg-type]
    assert np.allclose(p_tool, latched.p_tool_world_m, atol=1e-9)
    # The residual is the distance from the joints' tool point to the setpoint: the
    # record's joints and its error are the same instant's.
    assert latched.residual_m == pytest.approx(
        float(np.linalg.norm(p_tool - target.p_desired_world_m)), abs=1e-9
    )
    assert 0.0 <= latched.residual_m <= MARGIN_POSITION_M
    assert latched.orientation_error_deg is not None and latched.orientation_error_deg <= 10.0
    assert latched.latch_offset_m is not None and latched.within_small_stroke is True
    assert latched.time_to_latch_s is not None and latched.time_to_margin_s is not None
    assert latched.time_to_margin_s <= latched.time_to_latch_s <= latched.duration_s
    # Latched for the dwell: the runner sees its end at its next step (20 Hz).
    assert DWELL_S - 1e-9 <= latched.stage_s["dwell"] <= DWELL_S + STEP_S + 0.011
    assert latched.stage_s["approach"] > 0.5  # the arm went there
    # The faulted point: the e-stop's reason, the joints where the arm was then.
    assert faulted.verdict == "failed" and faulted.detail.startswith("loop estop")
    assert faulted.q_at == "verdict" and faulted.residual_m is None
    assert faulted.duration_s == pytest.approx(1.0, abs=2 * STEP_S + 0.011)
    assert faulted.alarms  # the e-stop is an alarm raised during the point
    assert not latched.alarms


def test_records_survive_a_reopen_of_the_store_and_the_csv_parses_back(
    mission_run: tuple[_Run, list[PlannedPoint]], tmp_path: Path
) -> None:
    r, points = mission_run
    records = _records(r, points)
    path = tmp_path / "missions.sqlite"
    with MissionStore(path) as store:
        mission = store.create(
            "three", [MissionPoint(wall=p.wall, u_m=p.u_m, v_m=p.v_m) for p in points]
        )
        store.start(mission.id)
        for rec in records:
            store.point_started(mission.id, rec.index)
            state = PointState.REACHED if rec.result is Finding.LATCHED else PointState.FAILED
            store.record_result(
                mission.id, rec.index, PointResult(state=state), inspection=rec.to_dict()
            )
        store.finish(mission.id, "failed")
    with MissionStore(path) as store:  # a new process would see the same
        again = records_from_dicts(store.inspections(mission.id))
    assert again == records
    rows = list(csv.DictReader(io.StringIO(render_csv(records))))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == len(records)
    for row, rec in zip(rows, records, strict=True):
        assert int(row["index"]) == rec.index and row["result"] == rec.result
        assert row["wall"] == rec.wall and float(row["u_m"]) == rec.u_m
        assert rec.p_world_m is not None
        assert [float(row[k]) for k in ("x_m", "y_m", "z_m")] == list(rec.p_world_m)
        assert float(row["carriage_m"]) == rec.carriage_m
        assert rec.q_rad is not None
        assert [float(row[f"q{j}_rad"]) for j in range(1, 7)] == list(rec.q_rad)
        assert (float(row["residual_m"]) if row["residual_m"] else None) == rec.residual_m
        assert float(row["duration_s"]) == rec.duration_s
        for k in STAGE_KEYS:
            assert float(row[f"{k}_s"]) == rec.stage_s.get(k, 0.0)
        assert row["alarms"].split(" | ") == (list(rec.alarms) or [""])


def test_a_record_with_a_non_finite_number_is_refused_by_the_store(tmp_path: Path) -> None:
    with MissionStore(tmp_path / "m.sqlite") as store:
        mission = store.create("one", [MissionPoint(wall="floor", u_m=1.0, v_m=0.5)])
        store.start(mission.id)
        store.point_started(mission.id, 0)
        with pytest.raises(ValueError, match="finite JSON"):
            store.record_result(
                mission.id, 0, PointResult(state=PointState.FAILED), inspection={"x": math.nan}
            )
        assert store.inspections(mission.id) == []
        assert store.get(mission.id).results[0].state is PointState.RUNNING  # type: ignore[union-attr]


# ------------------------------------------------------------------ the 3D view


def _four(tank: Tank) -> list[InspectionRecord]:
    out = []
    spots = [
        ("inner_hull", 0.9, 0.75),
        ("floor", 1.2, 0.3),
        ("shell", 2.0, 0.6),
        ("ceiling", 0.6, 0.9),
    ]
    for i, (finding, (wall, u, v)) in enumerate(zip(Finding, spots, strict=True)):
        p, n = tank.point_on_wall(wall, u, v)
        out.append(
            InspectionRecord(
                index=i,
                wall=wall,
                u_m=u,
                v_m=v,
                p_world_m=tuple(p),
                normal_world=tuple(n),
                carriage_m=tank.carriage.position_m,
                result=finding,
                verdict="reached" if finding is Finding.LATCHED else "failed",
                detail="" if finding is Finding.LATCHED else f"why {finding}",
                residual_m=0.012 if finding is Finding.LATCHED else None,
            )
        )
    return out


class _Event:
    """What viser hands a node's click callback (the view does not read it)."""


class _Click:
    """The two fields of viser's ``SceneClickEvent`` that the view reads."""

    def __init__(self, origin: np.ndarray, direction: np.ndarray) -> None:
        self.ray_origin = tuple(origin)
        self.ray_direction = tuple(direction)


def test_the_view_puts_a_marker_on_the_wall_for_each_point_and_a_click_shows_its_record(
    mission_run: tuple[_Run, list[PlannedPoint]],
) -> None:
    r, _ = mission_run
    tank, arm = r.tank, r.arm
    latest: list[Snapshot | None] = [None]
    view = SceneView(arm, tank, lambda: latest[0], port=free_port(), rate_hz=50.0)
    view.start()
    try:
        records = _four(tank)
        view.show_inspections("m-1", records[:3])
        _wait(lambda: len(view.inspection_markers) == 3)
        view.add_inspection("m-1", records[3])
        _wait(lambda: len(view.inspection_markers) == 4)
        for rec in records:
            shown, handle = view.inspection_markers[rec.index]
            assert shown is rec
            expected = np.asarray(rec.p_world_m) + INSPECTION_MARKER_LIFT_M * np.asarray(
                rec.normal_world
            )
            assert np.allclose(handle.position, expected)
            # On its wall: within the lift of the wall's plane, inside the tank.
            assert tank.wall(rec.wall).to_uv(handle.position)[2] == pytest.approx(
                INSPECTION_MARKER_LIFT_M
            )
            assert tuple(int(c) for c in handle.color) == FINDING_COLOURS[rec.result]
        assert len({FINDING_COLOURS[f] for f in Finding}) == 4  # four results, four colours
        # A click on the stalled point's marker shows its record.
        _, handle = view.inspection_markers[2]
        callbacks = handle._impl.click_cb
        assert len(callbacks) == 1
        callbacks[0].callback(_Event())
        assert view.shown_inspection is records[2]
        label = view._handles["inspection_label"]
        assert "point 3" in label.text and "stalled" in label.text
        assert "why stalled" in view._handles["inspection_md"].content
        # A click through a marker is for its record, not a setpoint proposal; one beside
        # the marker proposes the wall point as before.
        marker = np.asarray(view.inspection_markers[0][1].position)
        normal = np.asarray(records[0].normal_world)
        assert view.marker_on_ray(marker + 0.5 * normal, -normal) == 0
        view._on_click(_Click(marker + 0.5 * normal, -normal))
        time.sleep(0.3)
        assert view.proposals.latest() is None
        beside = marker + np.array([0.1, 0.0, 0.0])
        assert view.marker_on_ray(beside + 0.5 * normal, -normal) is None
        time.sleep(0.25)  # the view takes one click per 0.2 s from a browser
        view._on_click(_Click(beside + 0.5 * normal, -normal))
        _wait(lambda: view.proposals.latest() is not None)
        proposal = view.proposals.latest()
        assert proposal is not None and proposal.wall == "inner_hull"
        # A replaced record replaces its marker; another mission's records start afresh.
        view.add_inspection("m-1", replace(records[0], detail="again"))
        _wait(lambda: view.inspection_markers[0][0].detail == "again")
        view.add_inspection("m-2", records[1])
        _wait(lambda: set(view.inspection_markers) == {1})
    finally:
        view.stop()


def _wait(predicate: object, timeout_s: float = 10.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.02)
    raise AssertionError("condition not met in time")
