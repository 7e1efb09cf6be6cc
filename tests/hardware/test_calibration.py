"""Actuator-offset calibration (appendix B): recovery, uncertainty, identifiability, files."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from controller.errors import ModelFileError
from controller.model import ArmModel
from hardware.calibration import (
    TABLE_B1_AREAS_CM2,
    AreaCheck,
    CalibrationResult,
    MocapLog,
    _Problem,
    _State,
    calibrate,
    format_report,
    load_mocap_log,
    marker_area_check,
    result_to_dict,
    save_mocap_log,
    synthesize_log,
    write_offsets,
)
from hardware.config import HardwareConfig, load_hardware_config
from hardware.servos import RAD_PER_COUNT

PIVOT_M = (0.13, 0.02, 0.03)
# True offsets differ from the configured 2048 by up to ±40 counts.
ERRORS_COUNTS = np.array([37.0, -22.0, 15.0, -40.0, 28.0, -33.0])


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    # A base placement that is not the identity: positions must stay in the base frame.
    base = pin.SE3(pin.utils.rpyToMatrix(0.0, 0.0, 0.4), np.array([1.0, 0.6, 0.65]))
    return ArmModel.load(T_world_base=base)


@pytest.fixture(scope="module")
def config() -> HardwareConfig:
    """The packaged configuration (read only), with J3's servo mounted reversed."""
    cfg = load_hardware_config()
    servos = tuple(replace(s, direction=-1) if s.name == "J3" else s for s in cfg.servos)
    return replace(cfg, servos=servos, path=None)


def configured(config: HardwareConfig) -> np.ndarray:
    return np.array([config.joint_servo(j).offset_counts for j in range(6)])


@pytest.fixture(scope="module")
def true_offsets(config: HardwareConfig) -> np.ndarray:
    return configured(config) + ERRORS_COUNTS


@pytest.fixture(scope="module")
def good_log(arm: ArmModel, config: HardwareConfig, true_offsets: np.ndarray) -> MocapLog:
    return synthesize_log(
        arm, config, true_offsets, n=800, seed=7, pivot_in_j6_m=PIVOT_M, noise_m=1e-3,
        gap_fraction=0.1,
    )  # fmt: skip


@pytest.fixture(scope="module")
def good_result(
    arm: ArmModel,
    config: HardwareConfig,
    good_log: MocapLog,
    tmp_path_factory: pytest.TempPathFactory,
) -> CalibrationResult:
    path = tmp_path_factory.mktemp("log") / "mocap.csv"
    save_mocap_log(good_log, path)  # through the CSV, as a real log would come
    return calibrate(load_mocap_log(path), config, arm, pivot_in_j6_m=PIVOT_M)


def new_offsets(result: CalibrationResult) -> np.ndarray:
    return np.array([j.new_offset_counts for j in result.joints])


def test_offsets_are_recovered_within_one_count_with_consistent_sigma(
    good_result: CalibrationResult, true_offsets: np.ndarray
) -> None:
    error = new_offsets(good_result) - true_offsets
    assert np.all(np.abs(error) < 1.0), error
    std = np.array([j.std_counts for j in good_result.joints])
    assert np.all(np.abs(error) < 4.0 * std + 0.5), (error, std)
    assert np.all(std < 1.0)
    assert good_result.identifiable and good_result.converged
    assert all(j.identifiable for j in good_result.joints)
    assert good_result.warnings == ()


def test_fit_explains_the_log_down_to_the_noise(
    good_result: CalibrationResult, good_log: MocapLog
) -> None:
    before, after = good_result.before, good_result.after
    assert after.rms_m < before.rms_m / 10.0
    assert after.cost_b2_m < before.cost_b2_m / 10.0
    assert after.max_m < before.max_m
    assert all(a < b for a, b in zip(after.rms_xyz_m, before.rms_xyz_m, strict=True))
    # 1 mm per axis of noise, plus a little from the integer counts.
    assert 0.9e-3 < good_result.sigma_m < 1.2e-3
    assert after.rms_m == pytest.approx(math.sqrt(3.0) * good_result.sigma_m, rel=0.05)
    # Samples with the markers lost are skipped, not fitted.
    assert good_result.n_samples_skipped == round(0.1 * good_log.n_samples)
    assert after.n_samples == good_result.n_samples_used == good_log.tracked.sum()


def test_b2_cost_is_the_norm_of_per_axis_sums_of_absolute_errors(
    arm: ArmModel, config: HardwareConfig, good_log: MocapLog
) -> None:
    """At the configured offsets, B.2 recomputed by hand from forward kinematics."""
    result = calibrate(good_log, config, arm, pivot_in_j6_m=PIVOT_M, max_iterations=0)
    data = arm.create_data()
    T_base_world = arm.T_world_base.inverse()
    sums = np.zeros(3)
    for counts, p in zip(good_log.counts, good_log.p_pivot_base_m, strict=True):
        if not np.all(np.isfinite(p)):
            continue
        q = np.array(
            [config.joint_servo(j).direction * (counts[j] - 2048) * RAD_PER_COUNT for j in range(6)]
        )
        pin.forwardKinematics(arm.model, data, q)
        sums += np.abs(p - (T_base_world * data.oMi[6]).act(np.array(PIVOT_M)))
    assert result.before.cost_b2_m == pytest.approx(float(np.linalg.norm(sums)), rel=1e-9)


def test_jacobian_matches_finite_differences(
    arm: ArmModel, config: HardwareConfig, good_log: MocapLog
) -> None:
    """Offsets, pivot and the left base increment, at a state away from the identity."""
    n = 20
    problem = _Problem(
        arm, good_log.counts[:n], good_log.p_pivot_base_m[:n].copy(),
        np.array([float(config.joint_servo(j).direction) for j in range(6)]),
        estimate_offsets=np.ones(6, dtype=bool), estimate_pivot=True, estimate_base=True,
    )  # fmt: skip
    state = _State(
        offsets_counts=np.full(6, 2030.0),
        pivot_in_j6_m=np.array([0.1, -0.03, 0.05]),
        T_correction=pin.exp6(np.array([0.01, -0.02, 0.005, 0.05, -0.1, 0.2])),
    )
    _, J = problem.evaluate(state, jacobian=True)
    assert J is not None and J.shape == (3 * n, 15)
    for k in range(15):
        eps = 1e-3 if k < 6 else 1e-6  # counts, or m / rad
        step = np.zeros(15)
        step[k] = eps
        up, _ = problem.evaluate(problem.update(state, step), jacobian=False)
        down, _ = problem.evaluate(problem.update(state, -step), jacobian=False)
        np.testing.assert_allclose(J[:, k], (up - down) / (2 * eps), atol=1e-8, rtol=1e-6)


def test_a_pivot_one_centimetre_off_is_recovered(arm: ArmModel, config: HardwareConfig) -> None:
    """J6's offset and the pivot's angle about J6 are one unknown, so J6 is held (and
    flagged); here J6's configured offset is the true one, so the pivot is absolute.
    A free pivot also trades against J5 (1-σ ≈ 1 count), hence the longer log."""
    true = configured(config) + np.append(ERRORS_COUNTS[:5], 0.0)
    log = synthesize_log(
        arm, config, true, n=2000, seed=11, pivot_in_j6_m=PIVOT_M, noise_m=1e-3, gap_fraction=0.1
    )
    initial = np.array(PIVOT_M) + np.array([0.006, -0.006, 0.0053])  # 1.0 cm off
    fixed = calibrate(log, config, arm, pivot_in_j6_m=initial)
    result = calibrate(log, config, arm, pivot_in_j6_m=initial, estimate_pivot=True)
    assert np.linalg.norm(np.array(result.pivot_in_j6_m) - PIVOT_M) < 1e-3
    error = new_offsets(result)[:5] - true[:5]
    std = np.array([j.std_counts for j in result.joints[:5]])
    assert np.all(np.abs(error[:4]) < 1.0) and np.all(np.abs(error) < 4.0 * std + 0.5)
    pivot_std = [p.std for p in result.parameters if p.name.startswith("pivot")]
    assert len(pivot_std) == 3 and max(pivot_std) < 1e-3
    assert result.after.rms_m < fixed.after.rms_m / 3.0
    j6 = result.joints[5]
    assert not j6.estimated and not j6.identifiable and j6.new_offset_counts == true[5]
    assert not result.identifiable
    assert any("J6" in w and "pivot" in w for w in result.warnings)


def test_a_base_pose_correction_is_recovered(
    arm: ArmModel, config: HardwareConfig, true_offsets: np.ndarray
) -> None:
    """The origin marker set off by millimetres and a few mrad; J1 is held (its offset is
    the base yaw about the J1 axis), with J1's configured offset the true one."""
    true = true_offsets.copy()
    true[0] = configured(config)[0]
    log = synthesize_log(
        arm, config, true, n=2000, seed=5, pivot_in_j6_m=PIVOT_M, noise_m=1e-3, gap_fraction=0.1
    )
    twist = np.array([0.004, -0.003, 0.002, 0.006, -0.004, 0.008])
    T = pin.exp6(twist)
    moved = replace(log, p_pivot_base_m=log.p_pivot_base_m @ T.rotation.T + T.translation)
    result = calibrate(moved, config, arm, pivot_in_j6_m=PIVOT_M, estimate_base=True)
    error = new_offsets(result)[1:] - true[1:]
    std = np.array([j.std_counts for j in result.joints[1:]])
    assert np.all(np.abs(error) < 1.0) and np.all(np.abs(error) < 4.0 * std + 0.5)
    np.testing.assert_allclose(result.base_twist[:3], twist[:3], atol=1e-3)  # [m]
    np.testing.assert_allclose(result.base_twist[3:], twist[3:], atol=1e-3)  # [rad]
    assert result.after.rms_m < 2.5e-3
    assert not result.joints[0].estimated and not result.identifiable


def test_a_joint_that_never_moves_is_flagged_and_not_written(
    arm: ArmModel, config: HardwareConfig, true_offsets: np.ndarray, tmp_path: Path
) -> None:
    log = synthesize_log(
        arm, config, true_offsets, n=800, seed=3, pivot_in_j6_m=PIVOT_M, noise_m=1e-3,
        gap_fraction=0.1, frozen_joints=(3,),
    )  # fmt: skip
    result = calibrate(log, config, arm, pivot_in_j6_m=PIVOT_M)
    flags = [j.identifiable for j in result.joints]
    assert flags == [True, True, True, False, True, True]
    assert result.joints[3].range_counts == 0
    assert not result.identifiable
    assert any(w.startswith("J4 barely moved") and "30°" in w for w in result.warnings)
    path = tmp_path / "arm.toml"
    with pytest.raises(ValueError, match=r"not identifiable.*J4"):
        write_offsets(result, config, path)
    assert not path.exists()
    write_offsets(result, config, path, force=True)
    assert load_hardware_config(path).joint_servo(3).offset_counts == pytest.approx(
        result.joints[3].new_offset_counts
    )


def test_a_joint_axis_through_the_pivot_is_flagged(
    arm: ArmModel, config: HardwareConfig, true_offsets: np.ndarray
) -> None:
    """A pivot on J6's axis does not move when J6 turns: J6's offset has no effect."""
    on_axis = (0.0, 0.0, 0.05)
    log = synthesize_log(
        arm, config, true_offsets, n=400, seed=2, pivot_in_j6_m=on_axis, noise_m=1e-3,
        gap_fraction=0.0,
    )  # fmt: skip
    result = calibrate(log, config, arm, pivot_in_j6_m=on_axis)
    assert [j.identifiable for j in result.joints] == [True] * 5 + [False]
    assert math.isinf(result.joints[5].std_counts) and math.isinf(result.condition_number)
    assert any(w.startswith("J6 offset has (almost) no effect") for w in result.warnings)
    std = np.array([j.std_counts for j in result.joints[:5]])
    assert np.all(np.abs(new_offsets(result)[:5] - true_offsets[:5]) < 4.0 * std + 0.5)


def test_write_offsets_round_trip(
    good_result: CalibrationResult, config: HardwareConfig, tmp_path: Path
) -> None:
    path = tmp_path / "arm.toml"
    written = write_offsets(good_result, config, path)
    loaded = load_hardware_config(path)
    assert loaded.servos == replace(written, path=path).servos
    for j in good_result.joints:
        servo = loaded.joint_servo(j.joint)
        assert servo.offset_counts == pytest.approx(j.new_offset_counts, abs=1e-9)
        assert servo.offset_std_counts == pytest.approx(j.std_counts, abs=1e-9)
    # The J2 slave (direction −1) moves its offset by the same joint angle.
    shift = good_result.joints[1].change_counts
    slave = next(s for s in loaded.servos if s.name == "J2 slave")
    assert slave.offset_counts == pytest.approx(2048.0 - shift)


def test_write_offsets_refuses_a_config_with_other_directions(
    good_result: CalibrationResult, config: HardwareConfig, tmp_path: Path
) -> None:
    with pytest.raises(ValueError, match="J3: the config's direction"):
        write_offsets(good_result, load_hardware_config(), tmp_path / "arm.toml")


def test_report_and_dict(good_result: CalibrationResult) -> None:
    text = json.dumps(result_to_dict(good_result), allow_nan=False)
    back = json.loads(text)
    assert back["identifiable"] is True
    assert [j["new_offset_counts"] for j in back["joints"]] == list(new_offsets(good_result))
    report = format_report(good_result)
    for j in good_result.joints:
        line = next(x for x in report.splitlines() if x.startswith(j.name + " "))
        assert f"{j.new_offset_counts:.2f} ± {j.std_counts:.2f}" in line and "yes" in line
    assert "safe to write" in report


def test_non_finite_values_become_null_in_the_dict(
    arm: ArmModel, config: HardwareConfig, good_log: MocapLog
) -> None:
    result = calibrate(good_log, config, arm, pivot_in_j6_m=PIVOT_M, estimate_pivot=True)
    d = result_to_dict(result)
    json.dumps(d, allow_nan=False)
    assert d["joints"][5]["std_counts"] is None  # held: nan


# --- the CSV ---------------------------------------------------------------------------


@pytest.fixture
def small_csv(arm: ArmModel, config: HardwareConfig, tmp_path: Path) -> Path:
    log = synthesize_log(
        arm, config, configured(config), n=6, seed=1, pivot_in_j6_m=PIVOT_M, noise_m=1e-3,
        gap_fraction=0.0,
    )  # fmt: skip
    path = tmp_path / "log.csv"
    save_mocap_log(log, path)
    return path


def edit_cell(path: Path, line: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[line - 1].split(",")
    cells[header.index(column)] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def test_csv_round_trip_keeps_lost_samples(
    arm: ArmModel, config: HardwareConfig, tmp_path: Path
) -> None:
    log = synthesize_log(
        arm, config, configured(config), n=300, seed=4, pivot_in_j6_m=PIVOT_M, noise_m=1e-3,
        gap_fraction=0.2,
    )  # fmt: skip
    path = tmp_path / "log.csv"
    save_mocap_log(log, path)
    back = load_mocap_log(path)
    assert back.path == path
    np.testing.assert_array_equal(back.t_s, log.t_s)
    np.testing.assert_array_equal(back.counts, log.counts)
    np.testing.assert_array_equal(back.p_pivot_base_m, log.p_pivot_base_m)  # NaN == NaN here
    assert back.p_markers_base_m is not None and log.p_markers_base_m is not None
    np.testing.assert_array_equal(back.p_markers_base_m, log.p_markers_base_m)
    assert (~back.tracked).sum() == 60


def test_lost_cells_may_be_empty_or_nan(small_csv: Path) -> None:
    edit_cell(small_csv, 3, "pivot_y_m", "nan")
    edit_cell(small_csv, 4, "pivot_x_m", "")
    edit_cell(small_csv, 4, "m2_z_m", " NaN ")
    log = load_mocap_log(small_csv)
    assert list(log.tracked) == [True, False, False, True, True, True]
    assert log.p_markers_base_m is not None and math.isnan(log.p_markers_base_m[2, 1, 2])


def test_optional_marker_columns_may_be_absent(small_csv: Path) -> None:
    lines = [",".join(x.split(",")[:10]) for x in small_csv.read_text().splitlines()]
    small_csv.write_text("\n".join(lines) + "\n\n")  # a trailing blank line is fine
    log = load_mocap_log(small_csv)
    assert log.p_markers_base_m is None and log.n_samples == 6
    with pytest.raises(ValueError, match="no marker columns"):
        marker_area_check(log)


@pytest.mark.parametrize(
    ("line", "column", "value", "field", "reason"),
    [
        (3, "j3_counts", "abc", "line 3: column j3_counts", "integer"),
        (4, "j1_counts", "5000", "line 4: column j1_counts", "0–4095"),
        (2, "j5_counts", "-1", "line 2: column j5_counts", "0–4095"),
        (5, "j2_counts", "2048.5", "line 5: column j2_counts", "integer"),
        (6, "pivot_z_m", "1,2", "line 6", "fields"),
        (6, "pivot_x_m", "inf", "line 6: column pivot_x_m", "finite"),
        (3, "m4_y_m", "lost", "line 3: column m4_y_m", "not a number"),
        (4, "t_s", "0.0", "line 4: column t_s", "does not increase"),
        (2, "t_s", "", "line 2: column t_s", "not a number"),
    ],
)
def test_malformed_rows_name_line_and_column(
    small_csv: Path, line: int, column: str, value: str, field: str, reason: str
) -> None:
    edit_cell(small_csv, line, column, value)
    with pytest.raises(ModelFileError) as info:
        load_mocap_log(small_csv)
    assert info.value.path == small_csv
    assert info.value.field == field
    assert reason in info.value.reason
    assert field in str(info.value)


def test_a_row_with_a_missing_field_names_its_line(small_csv: Path) -> None:
    lines = small_csv.read_text().splitlines()
    lines[4] = lines[4].rsplit(",", 1)[0]
    small_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(ModelFileError) as info:
        load_mocap_log(small_csv)
    assert info.value.field == "line 5"
    assert "the header has 22" in info.value.reason


@pytest.mark.parametrize("column", ["pivot_z_m", "j6_counts", "t_s", "m3_x_m"])
def test_a_missing_column_names_it(small_csv: Path, column: str) -> None:
    rows = [x.split(",") for x in small_csv.read_text().splitlines()]
    k = rows[0].index(column)
    small_csv.write_text("\n".join(",".join(r[:k] + r[k + 1 :]) for r in rows) + "\n")
    with pytest.raises(ModelFileError) as info:
        load_mocap_log(small_csv)
    assert info.value.field == f"line 1: column {column}"


def test_empty_and_missing_files(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="file not found"):
        load_mocap_log(tmp_path / "none.csv")
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(ModelFileError, match="line 1: empty file"):
        load_mocap_log(empty)
    header_only = tmp_path / "header.csv"
    header_only.write_text("t_s,j1_counts,j2_counts,j3_counts,j4_counts,j5_counts,j6_counts,"
                           "pivot_x_m,pivot_y_m,pivot_z_m\n")  # fmt: skip
    with pytest.raises(ModelFileError, match="line 2: no data rows"):
        load_mocap_log(header_only)


# --- B.3 and the synthetic logs ---------------------------------------------------------


def test_rigid_markers_keep_their_areas(arm: ArmModel, config: HardwareConfig) -> None:
    def areas(noise_m: float) -> AreaCheck:
        log = synthesize_log(
            arm, config, configured(config), n=500, seed=9, pivot_in_j6_m=PIVOT_M,
            noise_m=noise_m, gap_fraction=0.1,
        )  # fmt: skip
        return marker_area_check(log)

    exact, noisy = areas(0.0), areas(1e-3)
    assert exact.n_samples == noisy.n_samples == 450
    for t0, t1 in zip(exact.triangles, noisy.triangles, strict=True):
        assert t0.mean_cm2 > 5.0 and t0.std_cm2 < 1e-9 and t0.max_deviation_cm2 < 1e-9
        # 1 mm noise on the 9–16 cm sides of Table B.1's set: a spread of about 1 cm².
        assert 0.3 < t1.std_cm2 < 2.0 and t1.max_deviation_cm2 < 6.0
        assert t1.mean_cm2 == pytest.approx(t0.mean_cm2, abs=0.2)


def test_a_drifting_marker_shows_in_its_triangles(arm: ArmModel, config: HardwareConfig) -> None:
    log = synthesize_log(
        arm, config, configured(config), n=500, seed=9, pivot_in_j6_m=PIVOT_M, noise_m=1e-3,
        gap_fraction=0.1,
    )  # fmt: skip
    assert log.p_markers_base_m is not None
    markers = log.p_markers_base_m.copy()
    # Marker 4 comes loose and slides 5 cm away from marker 1 over the log.
    away = markers[:, 3] - markers[:, 0]
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    markers[:, 3] += np.linspace(0.0, 0.05, log.n_samples)[:, None] * away
    rigid = {t.name: t for t in marker_area_check(log).triangles}
    loose = {t.name: t for t in marker_area_check(replace(log, p_markers_base_m=markers)).triangles}
    assert loose["m1-m2-m3"] == rigid["m1-m2-m3"]
    for name in ("m1-m2-m4", "m1-m3-m4", "m2-m3-m4"):
        assert loose[name].std_cm2 > 3.0 * rigid[name].std_cm2, (name, loose[name])
        assert loose[name].max_deviation_cm2 > 2.0 * rigid[name].max_deviation_cm2


def test_table_b1_is_a_planar_marker_set_and_the_synthetic_set_is_it(
    arm: ArmModel, config: HardwareConfig
) -> None:
    """Table B.1's four areas, in the order of the check's triangles, satisfy the identity
    of four coplanar markers in convex order m1-m2-m4-m3; the synthetic logs' marker set
    has exactly those areas, so their check against the report's reference is clean."""
    a123, a124, a134, a234 = TABLE_B1_AREAS_CM2
    assert a124 + a134 == pytest.approx(a123 + a234, abs=1e-9)  # 112.5 cm²
    log = synthesize_log(
        arm, config, configured(config), n=300, seed=4, pivot_in_j6_m=PIVOT_M, noise_m=0.0,
        gap_fraction=0.0,
    )  # fmt: skip
    check = marker_area_check(log)
    for t, ref in zip(check.triangles, TABLE_B1_AREAS_CM2, strict=True):
        assert t.reference_cm2 == ref and t.mean_cm2 == pytest.approx(ref, abs=0.01)
        assert not t.biased
    assert check.warnings == ()


def test_a_constant_scale_error_is_seen_against_the_reference_not_in_the_spread(
    arm: ArmModel, config: HardwareConfig
) -> None:
    """A tracker whose lengths are 3 % long (a bad wand calibration) keeps every area
    constant: the spread (the check's only test before) looks rigid, the reference shows
    the 6 % bias on all four triangles; 1 % (2 % in area, the threshold) is not flagged."""
    log = synthesize_log(
        arm, config, configured(config), n=500, seed=9, pivot_in_j6_m=PIVOT_M, noise_m=1e-3,
        gap_fraction=0.1,
    )  # fmt: skip
    assert log.p_markers_base_m is not None

    def scaled(k: float) -> MocapLog:
        assert log.p_markers_base_m is not None
        return replace(log, p_markers_base_m=k * log.p_markers_base_m)

    rigid, long = marker_area_check(log), marker_area_check(scaled(1.03))
    for t0, t1 in zip(rigid.triangles, long.triangles, strict=True):
        assert t1.std_cm2 < 1.1 * t0.std_cm2  # the spread cannot tell
        assert not t0.biased and t1.biased
        assert t1.bias_cm2 == pytest.approx(0.0609 * t1.reference_cm2, rel=0.05)  # type: ignore[operator]
    (warning,) = long.warnings
    assert "4 of 4" in warning and "scale" in warning and "+6." in warning
    assert not any(t.biased for t in marker_area_check(scaled(1.009)).triangles)
    # Without a reference only the spread is checked.
    bare = marker_area_check(scaled(1.03), None)
    assert all(t.reference_cm2 is None and not t.biased for t in bare.triangles)
    with pytest.raises(ValueError, match="4 positive numbers"):
        marker_area_check(log, (45.5, 50.9, 61.6))
    with pytest.raises(ValueError, match="4 positive numbers"):
        marker_area_check(log, (45.5, 50.9, 61.6, math.nan))
    report = format_report(calibrate(log, config, arm, pivot_in_j6_m=PIVOT_M), long)
    assert "BIASED" in report and "constant scale error" in report


def test_synthetic_log_is_what_it_says(arm: ArmModel, config: HardwareConfig) -> None:
    true = configured(config) + ERRORS_COUNTS
    log = synthesize_log(
        arm, config, true, n=1000, seed=1, pivot_in_j6_m=PIVOT_M, noise_m=0.0, gap_fraction=0.1,
        frozen_joints=(1,),
    )  # fmt: skip
    assert np.ptp(log.counts[:, 1]) == 0 and np.all(
        np.ptp(log.counts, axis=0)[[0, 2, 3, 4, 5]] > 500
    )
    lost = ~log.tracked
    assert lost.sum() == 100
    runs = np.count_nonzero(np.diff(lost.astype(int)) == 1) + int(lost[0])
    assert 1 <= runs <= 10  # a few contiguous gaps, not scattered samples
    assert log.p_markers_base_m is not None
    np.testing.assert_array_equal(log.p_markers_base_m[:, 0], log.p_pivot_base_m)
    # Positions are forward kinematics at the true angles, in the base frame.
    data = arm.create_data()
    k = int(np.flatnonzero(log.tracked)[0])
    q = np.array([
        config.joint_servo(j).direction * (log.counts[k, j] - true[j]) * RAD_PER_COUNT
        for j in range(6)
    ])  # fmt: skip
    pin.forwardKinematics(arm.model, data, q)
    p = (arm.T_world_base.inverse() * data.oMi[6]).act(np.array(PIVOT_M))
    # The counts are rounded: each angle is within half a count, on a lever under 0.9 m.
    assert 0.0 < np.linalg.norm(log.p_pivot_base_m[k] - p) < 6 * 0.9 * 0.5 * RAD_PER_COUNT
