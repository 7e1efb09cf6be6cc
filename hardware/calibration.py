"""Actuator-offset calibration from a motion-capture log (appendix B of the report).

The arm moves through a trajectory while OptiTrack tracks a marker set fixed to the
link after joint 6 and the driver logs every joint's encoder counts. The actuator
offsets are the unknowns of eq. B.1, ``q = direction · (counts − offset) · 2π / 4096``;
this module finds them by nonlinear least squares (Levenberg–Marquardt with an
analytic pinocchio Jacobian) on the position residuals of the tracked point (the
*pivot*, one of the markers), instead of the report's one-joint-at-a-time grid search
on the cost of eq. B.2. It also reports how well the log determines each offset, and
checks the marker set's rigidity (B.3: the four triangles between the four markers
must keep their areas).

Frames: every position in a log is in the **arm base frame** [m]; the OptiTrack
origin marker set sits at the base, so the motion-capture frame is the base frame
up to the small correction that ``estimate_base`` can fit. ``docs/calibration.md``
describes the method, the CSV format and how to record a good trajectory.
"""

from __future__ import annotations

import csv
import math
import sysconfig
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from controller.errors import ModelFileError
from controller.model import JOINT_NAMES, NQ, ArmModel
from hardware.config import HardwareConfig, save_hardware_config
from hardware.servos import COUNTS_PER_REV, RAD_PER_COUNT

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Encoder-count columns of a log, one per joint (the master servo's on J2).
COUNT_COLUMNS: tuple[str, ...] = tuple(f"j{i}_counts" for i in range(1, NQ + 1))
#: Pivot (tracked point) position columns, arm base frame [m].
PIVOT_COLUMNS: tuple[str, ...] = ("pivot_x_m", "pivot_y_m", "pivot_z_m")
#: Optional columns of the four markers (for the B.3 area check), arm base frame [m].
MARKER_COLUMNS: tuple[str, ...] = tuple(f"m{k}_{a}_m" for k in range(1, 5) for a in "xyz")
#: Columns a log must have.
REQUIRED_COLUMNS: tuple[str, ...] = ("t_s", *COUNT_COLUMNS, *PIVOT_COLUMNS)
#: The four triangles between the four markers (0-based marker indices).
TRIANGLES: tuple[tuple[int, int, int], ...] = ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))
#: Joint motion below which an offset is flagged as not identifiable [deg].
MIN_RANGE_DEG = 10.0
#: Joint motion a good calibration trajectory has on every joint [deg].
GOOD_RANGE_DEG = 30.0
#: A singular value of the column-scaled Jacobian below this fraction of the largest
#: spans a near-null direction: the log cannot tell the parameters in it apart.
NULL_RATIO = 1e-3
#: A parameter whose squared share of the near-null directions exceeds this is flagged.
NULL_SHARE_MAX = 0.1
#: Index of joint 6 in pinocchio's model (0 is the universe).
_J6 = NQ
#: The report's Table B.1: the areas of the end-effector marker set's four triangles
#: [cm²], taken here in the order of :data:`TRIANGLES` (the report numbers its triangles
#: but does not name their markers). In that order they satisfy the identity of four
#: coplanar markers in convex order m1-m2-m4-m3, A(m1m2m4) + A(m1m3m4) = A(m1m2m3) +
#: A(m2m3m4) (50.9 + 61.6 = 45.5 + 67.0 = 112.5 cm², the quadrilateral's area), which no
#: other pairing of the four numbers with a planar set does as well.
TABLE_B1_AREAS_CM2: tuple[float, float, float, float] = (45.5, 50.9, 61.6, 67.0)
#: A triangle's mean area is *biased* against its reference when it is off by more than
#: this fraction of it (and more than 3 standard errors of the mean): 2 % of an area is a
#: 1 % length scale, e.g. a motion-capture calibration off by 5 mm in 0.5 m.
AREA_BIAS_FRACTION = 0.02
#: Markers fixed in joint 6's frame relative to the pivot [m] (synthetic logs only): a
#: planar set whose triangles have exactly the areas of Table B.1 (m1 the pivot, as in the
#: report; no three collinear, all six distances different, as a tracker needs).
_MARKERS_FROM_PIVOT_M = np.array(
    [[0.0, 0.0, 0.0], [0.10, 0.0, 0.0], [-0.01375, 0.091, 0.0], [0.12, 0.1018, 0.0]]
)


def _readonly(a: npt.ArrayLike, dtype: npt.DTypeLike) -> Any:
    out: npt.NDArray[Any] = np.array(a, dtype=dtype)
    out.flags.writeable = False
    return out


# --- the log ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class MocapLog:
    """A motion-capture log: joint encoder counts and tracked positions over time.

    Arrays are read-only copies, validated at construction (``ValueError``).
    """

    t_s: FloatArray
    """Sample times [s], shape (N,), finite and strictly increasing."""
    counts: IntArray
    """Encoder counts of each joint's servo (J2: the master), shape (N, 6), 0–4095."""
    p_pivot_base_m: FloatArray
    """Position of the pivot marker in the arm base frame [m], shape (N, 3); a sample
    with any NaN coordinate is one where tracking was lost."""
    p_markers_base_m: FloatArray | None = None
    """Positions of the four markers in the arm base frame [m], shape (N, 4, 3), NaN
    where lost; ``None`` if the log has no marker columns."""
    path: Path | None = None
    """The file the log was read from, if any."""

    def __post_init__(self) -> None:
        t = _readonly(self.t_s, np.float64)
        counts = _readonly(self.counts, np.int64)
        pivot = _readonly(self.p_pivot_base_m, np.float64)
        n = t.shape[0] if t.ndim == 1 else -1
        if n < 1:
            raise ValueError(f"t_s must be a non-empty 1-D array, got shape {t.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0.0)):
            raise ValueError("t_s must be finite and strictly increasing")
        if counts.shape != (n, NQ):
            raise ValueError(f"counts must have shape ({n}, {NQ}), got {counts.shape}")
        if counts.min() < 0 or counts.max() >= COUNTS_PER_REV:
            raise ValueError(f"counts must lie in 0..{COUNTS_PER_REV - 1}")
        if pivot.shape != (n, 3):
            raise ValueError(f"p_pivot_base_m must have shape ({n}, 3), got {pivot.shape}")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "counts", counts)
        object.__setattr__(self, "p_pivot_base_m", pivot)
        if self.p_markers_base_m is not None:
            markers = _readonly(self.p_markers_base_m, np.float64)
            if markers.shape != (n, 4, 3):
                raise ValueError(f"p_markers_base_m must have shape ({n}, 4, 3)")
            object.__setattr__(self, "p_markers_base_m", markers)

    @property
    def n_samples(self) -> int:
        """Number of samples, tracked or not."""
        return int(self.t_s.shape[0])

    @property
    def tracked(self) -> npt.NDArray[np.bool_]:
        """Mask of the samples whose pivot position is finite, shape (N,)."""
        return np.asarray(np.all(np.isfinite(self.p_pivot_base_m), axis=1))


def _parse_float(path: Path, line: int, column: str, raw: str, *, lost_ok: bool) -> float:
    text = raw.strip()
    if lost_ok and text.lower() in ("", "nan"):
        return math.nan
    where = f"line {line}: column {column}"
    try:
        value = float(text)
    except ValueError:
        raise ModelFileError(path, where, f"not a number: {raw!r}") from None
    if not math.isfinite(value):
        what = "a finite number or empty/nan (lost)" if lost_ok else "a finite number"
        raise ModelFileError(path, where, f"must be {what}, got {raw!r}")
    return value


def _parse_counts(path: Path, line: int, column: str, raw: str) -> int:
    where = f"line {line}: column {column}"
    text = raw.strip()
    try:
        value = float(text)
    except ValueError:
        raise ModelFileError(
            path, where, f"encoder counts must be an integer, got {raw!r}"
        ) from None
    if not (math.isfinite(value) and value == round(value)):
        raise ModelFileError(path, where, f"encoder counts must be an integer, got {raw!r}")
    counts = round(value)
    if not 0 <= counts < COUNTS_PER_REV:
        raise ModelFileError(
            path, where, f"encoder counts must be 0–{COUNTS_PER_REV - 1}, got {counts}"
        )
    return counts


def load_mocap_log(path: str | Path) -> MocapLog:
    """Read a motion-capture log from a CSV file with a header row.

    Required columns (any order; other columns are ignored): ``t_s`` (strictly
    increasing, [s]), ``j1_counts`` … ``j6_counts`` (integer encoder counts 0–4095 of
    each joint's servo, the master on J2) and ``pivot_x_m``, ``pivot_y_m``,
    ``pivot_z_m``. Optional, all twelve or none: ``m1_x_m`` … ``m4_z_m``, the four
    markers for the B.3 area check. Positions are in the **arm base frame** [m] (the
    OptiTrack origin marker set sits at the base). Position cells may be empty or
    ``nan`` where the markers were lost; such samples are skipped by the calibration.
    Blank lines are ignored.

    Args:
        path: The CSV file.

    Returns:
        The log, with ``path`` set.

    Raises:
        ModelFileError: The file is missing or malformed. ``field`` names the line
            (1-based, the header is line 1) and, where one is to blame, the column:
            ``line 17: column j3_counts``.
    """
    path = Path(path)
    try:
        with path.open(newline="") as f:
            text = f.read()
    except FileNotFoundError:
        raise ModelFileError(path, "", "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelFileError(path, "", f"cannot read the file: {exc}") from None
    reader = csv.reader(text.splitlines(keepends=True))
    header: list[str] | None = None
    for row in reader:
        if any(cell.strip() for cell in row):
            header = [cell.strip() for cell in row]
            break
    if header is None:
        raise ModelFileError(path, "line 1", "empty file; expected a header row")
    header_line = reader.line_num
    seen: set[str] = set()
    for name in header:
        if name in seen:
            raise ModelFileError(path, f"line {header_line}: column {name}", "duplicate column")
        seen.add(name)
    for name in REQUIRED_COLUMNS:
        if name not in seen:
            raise ModelFileError(
                path,
                f"line {header_line}: column {name}",
                f"missing required column; need {', '.join(REQUIRED_COLUMNS)}",
            )
    present = [name for name in MARKER_COLUMNS if name in seen]
    if present and len(present) != len(MARKER_COLUMNS):
        missing = next(name for name in MARKER_COLUMNS if name not in seen)
        raise ModelFileError(
            path,
            f"line {header_line}: column {missing}",
            "marker columns must be all twelve (m1_x_m … m4_z_m) or none",
        )
    index = {name: i for i, name in enumerate(header)}
    t_s: list[float] = []
    counts: list[list[int]] = []
    pivot: list[list[float]] = []
    markers: list[list[float]] = []
    for row in reader:
        line = reader.line_num
        if not any(cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise ModelFileError(
                path, f"line {line}", f"{len(row)} fields, the header has {len(header)}"
            )
        t = _parse_float(path, line, "t_s", row[index["t_s"]], lost_ok=False)
        if t_s and not t > t_s[-1]:
            raise ModelFileError(
                path, f"line {line}: column t_s", f"time {t} does not increase (previous {t_s[-1]})"
            )
        t_s.append(t)
        counts.append([_parse_counts(path, line, c, row[index[c]]) for c in COUNT_COLUMNS])
        pivot.append(
            [_parse_float(path, line, c, row[index[c]], lost_ok=True) for c in PIVOT_COLUMNS]
        )
        if present:
            markers.append(
                [_parse_float(path, line, c, row[index[c]], lost_ok=True) for c in MARKER_COLUMNS]
            )
    if not t_s:
        raise ModelFileError(path, f"line {header_line + 1}", "no data rows after the header")
    return MocapLog(
        t_s=np.array(t_s),
        counts=np.array(counts, dtype=np.int64),
        p_pivot_base_m=np.array(pivot),
        p_markers_base_m=np.array(markers).reshape(-1, 4, 3) if present else None,
        path=path,
    )


def _cell(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ""


def save_mocap_log(log: MocapLog, path: str | Path) -> None:
    """Write a log as CSV in the format :func:`load_mocap_log` reads.

    Lost positions are written as empty cells; floats as ``repr`` (exact round trip).

    Args:
        log: The log.
        path: The file to write (overwritten).
    """
    header = list(REQUIRED_COLUMNS)
    if log.p_markers_base_m is not None:
        header += MARKER_COLUMNS
    with Path(path).open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(header)
        for k in range(log.n_samples):
            row = [repr(float(log.t_s[k]))]
            row += [str(int(c)) for c in log.counts[k]]
            row += [_cell(x) for x in log.p_pivot_base_m[k]]
            if log.p_markers_base_m is not None:
                row += [_cell(x) for x in log.p_markers_base_m[k].ravel()]
            writer.writerow(row)


# --- results ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class ResidualStats:
    """Position residuals ``p_measured − p_model`` over the tracked samples."""

    n_samples: int
    """Samples the statistics are over."""
    rms_m: float
    """Root mean square of the residual's length [m]."""
    max_m: float
    """Largest residual length [m]."""
    rms_xyz_m: tuple[float, float, float]
    """Per-axis RMS in the base frame [m]."""
    max_abs_xyz_m: tuple[float, float, float]
    """Per-axis largest absolute residual [m]."""
    cost_b2_m: float
    """The report's cost (eq. B.2): ``sqrt(x_e² + y_e² + z_e²)`` with ``x_e`` the sum
    of the absolute x errors over the trajectory (likewise y, z) [m]. It grows with the
    number of samples, so compare it only between fits of the same log."""


@dataclass(frozen=True, kw_only=True)
class JointOffset:
    """The calibrated actuator offset of one joint."""

    joint: int
    """Joint index (0 = J1)."""
    name: str
    """Joint name, ``"J1"`` … ``"J6"``."""
    servo: str
    """The servo whose counts the offset is in (the master on J2)."""
    direction: int
    """That servo's direction (+1 or −1) in eq. B.1."""
    old_offset_counts: float
    """Offset in the configuration the fit started from [counts]."""
    new_offset_counts: float
    """Calibrated offset [counts] (the old one if not estimated)."""
    std_counts: float
    """1-σ uncertainty of the new offset [counts]; ``inf`` if the log does not determine
    it, ``nan`` if it was not estimated."""
    range_counts: int
    """How far the joint moved over the tracked samples (max − min counts)."""
    estimated: bool
    """Whether the offset was a free parameter (see the warnings when not)."""
    identifiable: bool
    """Whether the log determines it well enough to be written."""

    @property
    def change_counts(self) -> float:
        """New minus old offset [counts]."""
        return self.new_offset_counts - self.old_offset_counts

    @property
    def range_deg(self) -> float:
        """How far the joint moved [deg]."""
        return math.degrees(self.range_counts * RAD_PER_COUNT)


@dataclass(frozen=True, kw_only=True)
class ParameterEstimate:
    """One free parameter of the fit."""

    name: str
    """``"J3 offset"``, ``"pivot x"``, ``"base wz"`` …"""
    unit: str
    """``"counts"``, ``"m"`` or ``"rad"``."""
    initial: float
    """Value the fit started from [unit]."""
    value: float
    """Estimated value [unit]."""
    std: float
    """1-σ uncertainty from ``σ² (JᵀJ)⁻¹`` [unit]; ``inf`` in an exact null direction."""
    null_share: float
    """Squared share of the parameter in the near-null singular directions of the
    column-scaled Jacobian (0: none, 1: entirely); large means that the log cannot
    tell it apart from other parameters."""
    identifiable: bool
    """``std`` below its threshold and ``null_share`` at most :data:`NULL_SHARE_MAX`."""


@dataclass(frozen=True, kw_only=True)
class CalibrationResult:
    """Outcome of :func:`calibrate`."""

    joints: tuple[JointOffset, ...]
    """The six offsets, J1 first."""
    parameters: tuple[ParameterEstimate, ...]
    """Every free parameter: estimated offsets, then pivot, then base correction."""
    pivot_initial_in_j6_m: tuple[float, float, float]
    """Pivot position in joint 6's frame the fit started from [m]."""
    pivot_in_j6_m: tuple[float, float, float]
    """Pivot position in joint 6's frame after the fit [m] (the initial one if not
    estimated)."""
    pivot_estimated: bool
    """Whether the pivot position was a free parameter."""
    base_twist: tuple[float, float, float, float, float, float]
    """Base correction as a twist ``(vx, vy, vz [m], wx, wy, wz [rad])`` in the base
    frame: measured positions are ``exp(twist) · p_model`` (zero if not estimated)."""
    base_estimated: bool
    """Whether the base correction was a free parameter."""
    before: ResidualStats
    """Residuals with the configuration's offsets, the initial pivot, no base correction."""
    after: ResidualStats
    """Residuals with the calibrated parameters."""
    sigma_m: float
    """Noise estimate ``sqrt(RSS / (3N − n_parameters))`` per coordinate [m]."""
    singular_values: tuple[float, ...]
    """Singular values of the column-scaled Jacobian at the solution (columns scaled
    to unit length), largest first."""
    condition_number: float
    """Largest over smallest singular value (``inf`` if singular)."""
    identifiable: bool
    """Every offset and every free parameter is identifiable: safe to write."""
    warnings: tuple[str, ...]
    """What is wrong with the log or the fit, and how to do better."""
    iterations: int
    """Levenberg–Marquardt iterations."""
    converged: bool
    """Whether the fit met its convergence test (the residual orthogonal to every
    Jacobian column)."""
    n_samples_used: int
    """Tracked samples used."""
    n_samples_skipped: int
    """Samples skipped because the markers were lost."""

    @property
    def offsets_counts(self) -> dict[int, float]:
        """New offset per joint index [counts of the joint's servo]."""
        return {j.joint: j.new_offset_counts for j in self.joints}

    @property
    def T_base_correction(self) -> pin.SE3:
        """The base correction as a placement: ``p_measured = T · p_model``."""
        return pin.exp6(np.array(self.base_twist))


@dataclass(frozen=True, kw_only=True)
class TriangleArea:
    """Area statistics of one triangle between three markers (B.3)."""

    markers: tuple[int, int, int]
    """The three markers (1-based, as in the column names ``m1`` … ``m4``)."""
    mean_cm2: float
    """Mean area [cm²]."""
    std_cm2: float
    """Standard deviation of the area [cm²]."""
    max_deviation_cm2: float
    """Largest absolute deviation from the mean [cm²]."""
    reference_cm2: float | None = None
    """The marker set's own area [cm²] (e.g. Table B.1), if one was given."""
    bias_cm2: float | None = None
    """``mean_cm2 − reference_cm2`` [cm²]: a constant error the spread cannot show."""
    biased: bool = False
    """The bias exceeds :data:`AREA_BIAS_FRACTION` of the reference and 3 standard errors
    of the mean: the tracker's positions are off by a constant scale or the reference
    is not this marker set's."""

    @property
    def name(self) -> str:
        """``"m1-m2-m3"``."""
        return "-".join(f"m{k}" for k in self.markers)


@dataclass(frozen=True, kw_only=True)
class AreaCheck:
    """The B.3 rigidity check: the four triangles' areas ``A = ½|u × v|`` over the log."""

    n_samples: int
    """Samples where all four markers were tracked."""
    triangles: tuple[TriangleArea, ...]
    """The four triangles, in the order of :data:`TRIANGLES`."""

    @property
    def warnings(self) -> tuple[str, ...]:
        """What the check found wrong, one sentence per finding."""
        biased = [t for t in self.triangles if t.biased]
        if not biased:
            return ()
        worst = max(biased, key=lambda t: abs(t.bias_cm2 or 0.0) / (t.reference_cm2 or 1.0))
        assert worst.bias_cm2 is not None and worst.reference_cm2 is not None
        return (
            f"{len(biased)} of 4 marker triangles differ from their reference areas (worst "
            f"{worst.name}: {worst.mean_cm2:.2f} cm² measured, {worst.reference_cm2:.2f} "
            f"cm² reference, {100.0 * worst.bias_cm2 / worst.reference_cm2:+.1f} %): the "
            "tracked positions have a constant scale error (recalibrate the motion-capture "
            "system) or the reference is not this marker set's (give its areas)",
        )


# --- the fit ---------------------------------------------------------------------------


def _skew(p: FloatArray) -> FloatArray:
    """Cross-product matrices of vectors (..., 3) → (..., 3, 3)."""
    out = np.zeros((*p.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -p[..., 2], p[..., 1]
    out[..., 1, 0], out[..., 1, 2] = p[..., 2], -p[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -p[..., 1], p[..., 0]
    return out


@dataclass(frozen=True, kw_only=True)
class _State:
    """A point in parameter space."""

    offsets_counts: FloatArray
    """All six offsets [counts], estimated or held."""
    pivot_in_j6_m: FloatArray
    """Pivot in joint 6's frame [m]."""
    T_correction: pin.SE3
    """Base correction, applied on the left in the base frame."""


class _Problem:
    """Residuals and Jacobian of the pivot positions with respect to the free parameters.

    Parameters, in order: the estimated offsets [counts], the pivot in joint 6's frame
    (3, [m]) and a left increment ``δ = (v [m], ω [rad])`` of the base correction
    (``T ← exp(δ) · T``).
    """

    def __init__(
        self,
        arm: ArmModel,
        counts: IntArray,
        p_measured_m: FloatArray,
        directions: FloatArray,
        *,
        estimate_offsets: npt.NDArray[np.bool_],
        estimate_pivot: bool,
        estimate_base: bool,
    ) -> None:
        self.model = arm.model
        self.data = arm.model.createData()
        self.T_base_world = arm.T_world_base.inverse()
        self.counts = counts.astype(np.float64)
        self.p_measured_m = p_measured_m
        self.directions = directions
        self.estimate_offsets = estimate_offsets
        self.estimate_pivot = estimate_pivot
        self.estimate_base = estimate_base

    @property
    def n_params(self) -> int:
        return int(self.estimate_offsets.sum()) + 3 * self.estimate_pivot + 6 * self.estimate_base

    def names(self) -> list[tuple[str, str]]:
        out = [
            (f"{JOINT_NAMES[j]} offset", "counts") for j in np.flatnonzero(self.estimate_offsets)
        ]
        if self.estimate_pivot:
            out += [(f"pivot {a}", "m") for a in "xyz"]
        if self.estimate_base:
            out += [(f"base v{a}", "m") for a in "xyz"] + [(f"base w{a}", "rad") for a in "xyz"]
        return out

    def values(self, state: _State) -> FloatArray:
        parts = [state.offsets_counts[self.estimate_offsets]]
        if self.estimate_pivot:
            parts.append(state.pivot_in_j6_m)
        if self.estimate_base:
            parts.append(np.asarray(pin.log6(state.T_correction).vector))
        return np.concatenate(parts)

    def update(self, state: _State, step: FloatArray) -> _State:
        k = int(self.estimate_offsets.sum())
        offsets = state.offsets_counts.copy()
        offsets[self.estimate_offsets] += step[:k]
        pivot = state.pivot_in_j6_m
        if self.estimate_pivot:
            pivot = pivot + step[k : k + 3]
            k += 3
        T = state.T_correction
        if self.estimate_base:
            T = pin.exp6(step[k : k + 6]) * T
        return _State(offsets_counts=offsets, pivot_in_j6_m=pivot, T_correction=T)

    def q_rad(self, offsets_counts: FloatArray) -> FloatArray:
        """Eq. B.1 for every sample, shape (N, 6)."""
        return np.asarray(self.directions * (self.counts - offsets_counts) * RAD_PER_COUNT)

    def evaluate(self, state: _State, *, jacobian: bool) -> tuple[FloatArray, FloatArray | None]:
        """Residuals ``p_model − p_measured``, flattened (3N,), and their Jacobian (3N, n)."""
        qs = self.q_rad(state.offsets_counts)
        n = qs.shape[0]
        R_w6 = np.empty((n, 3, 3))
        t_w6 = np.empty((n, 3))
        J_w = np.empty((n, 6, NQ)) if jacobian else None
        for i in range(n):
            if J_w is not None:
                pin.computeJointJacobians(self.model, self.data, qs[i])
                J_w[i] = pin.getJointJacobian(self.model, self.data, _J6, pin.WORLD)
            else:
                pin.forwardKinematics(self.model, self.data, qs[i])
            oM6 = self.data.oMi[_J6]
            R_w6[i] = oM6.rotation
            t_w6[i] = oM6.translation
        pivot = state.pivot_in_j6_m
        p_world = np.einsum("nab,b->na", R_w6, pivot) + t_w6
        T = state.T_correction * self.T_base_world
        R, t = T.rotation, T.translation
        p_model = p_world @ R.T + t
        residual = (p_model - self.p_measured_m).ravel()
        if J_w is None:
            return residual, None
        # Velocity of the pivot point per unit joint rate, world axes: v + ω × p.
        v, w = J_w[:, :3, :], J_w[:, 3:, :]
        dp_dq_world = v + np.cross(w.transpose(0, 2, 1), p_world[:, None, :]).transpose(0, 2, 1)
        dp_dq = np.einsum("ab,nbj->naj", R, dp_dq_world)
        blocks = [(dp_dq * (-self.directions * RAD_PER_COUNT))[:, :, self.estimate_offsets]]
        if self.estimate_pivot:
            blocks.append(np.einsum("ab,nbc->nac", R, R_w6))
        if self.estimate_base:
            blocks.append(
                np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), -_skew(p_model)], 2)
            )
        return residual, np.concatenate(blocks, axis=2).reshape(3 * n, -1)


def _scaled_gradient(r: FloatArray, J: FloatArray) -> float:
    """Largest cosine between the residual and a Jacobian column (0 at the optimum)."""
    norms = np.linalg.norm(J, axis=0)
    rn = float(np.linalg.norm(r))
    if rn == 0.0:
        return 0.0
    ok = norms > 0.0
    return float(np.max(np.abs(J[:, ok].T @ r) / (norms[ok] * rn), initial=0.0))


def _levenberg_marquardt(
    problem: _Problem, state: _State, *, max_iterations: int
) -> tuple[_State, FloatArray, FloatArray, int, bool]:
    """Minimise the squared residuals; Marquardt's scaling by ``diag(JᵀJ)``."""
    r, J = problem.evaluate(state, jacobian=True)
    assert J is not None
    cost = float(r @ r)
    lam = 1e-3
    iterations = 0
    converged = _scaled_gradient(r, J) < 1e-9
    while not converged and iterations < max_iterations:
        iterations += 1
        d = np.sum(J * J, axis=0)
        d = np.maximum(d, 1e-12 * max(float(d.max()), 1e-300))
        JtJ, Jtr = J.T @ J, J.T @ r
        while True:
            step = np.asarray(np.linalg.solve(JtJ + lam * np.diag(d), -Jtr), dtype=np.float64)
            trial = problem.update(state, step)
            r_trial, _ = problem.evaluate(trial, jacobian=False)
            cost_trial = float(r_trial @ r_trial)
            if cost_trial <= cost:
                break
            lam *= 4.0
            if lam > 1e12:
                return state, r, J, iterations, _scaled_gradient(r, J) < 1e-6
        decrease = cost - cost_trial
        state, cost = trial, cost_trial
        lam = max(lam / 3.0, 1e-12)
        r, J_new = problem.evaluate(state, jacobian=True)
        assert J_new is not None
        J = J_new
        converged = _scaled_gradient(r, J) < 1e-9 or decrease <= 1e-15 * max(cost, 1e-300)
    return state, r, J, iterations, converged


def _stats(residual: FloatArray) -> ResidualStats:
    """Statistics of ``p_measured − p_model`` (N, 3)."""
    e = residual.reshape(-1, 3)
    length = np.linalg.norm(e, axis=1)
    rms = np.sqrt(np.mean(e * e, axis=0))
    mx = np.max(np.abs(e), axis=0)
    sums = np.sum(np.abs(e), axis=0)
    return ResidualStats(
        n_samples=int(e.shape[0]),
        rms_m=float(np.sqrt(np.mean(length * length))),
        max_m=float(length.max()),
        rms_xyz_m=(float(rms[0]), float(rms[1]), float(rms[2])),
        max_abs_xyz_m=(float(mx[0]), float(mx[1]), float(mx[2])),
        cost_b2_m=float(np.linalg.norm(sums)),
    )


def _identifiability(
    J: FloatArray, sigma: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Identifiability of the parameters from the Jacobian at the solution.

    The columns are scaled to unit length (a column of zeros stays zero), so the
    singular values compare directions, not units.

    Returns:
        Singular values of the scaled Jacobian (largest first); per-parameter 1-σ from
        ``σ² (JᵀJ)⁺`` [unit] (``inf`` for a parameter in an exact null direction);
        per-parameter squared share of the near-null directions; the right singular
        vectors (rows of ``Vᵀ``).
    """
    norms = np.linalg.norm(J, axis=0)
    zero = norms <= 1e-10 * max(float(norms.max()), 1e-300)
    scale = np.where(zero, 1.0, norms)
    Js = np.where(zero, 0.0, J / scale)
    _, s, Vt = np.linalg.svd(Js, full_matrices=False)
    s_max = max(float(s[0]), 1e-300)
    exact = s <= 1e-10 * s_max
    near = s < NULL_RATIO * s_max
    inv_s2 = np.where(exact, 0.0, 1.0 / np.where(exact, 1.0, s) ** 2)
    V2 = Vt * Vt
    std = sigma * np.sqrt(V2.T @ inv_s2) / scale
    # A parameter in an exact null direction can take any value: its variance is
    # infinite. The pseudo-inverse's std of the others assumes the minimum-norm gauge.
    std = np.where(np.sum(V2[exact], axis=0) > NULL_SHARE_MAX, np.inf, std)
    share = np.sum(V2[near], axis=0)
    return s, std, share, Vt


def calibrate(
    log: MocapLog,
    config: HardwareConfig,
    arm: ArmModel,
    *,
    pivot_in_j6_m: npt.ArrayLike,
    estimate_pivot: bool = False,
    estimate_base: bool = False,
    max_std_counts: float = 2.0,
    max_std_m: float = 1e-3,
    min_range_deg: float = MIN_RANGE_DEG,
    max_iterations: int = 100,
) -> CalibrationResult:
    """Fit the six actuator offsets to a motion-capture log.

    Minimises ``Σ |p_measured − p_model|²`` over the tracked samples, where ``p_model``
    is the pivot point fixed in joint 6's frame, ``data.oMi[6] · pivot_in_j6_m``,
    expressed in the base frame, with joint angles from eq. B.1 and the servo
    directions of ``config``. Levenberg–Marquardt with the analytic Jacobian from
    pinocchio's joint Jacobian (``∂q_j/∂offset_j = −direction_j · 2π/4096``).

    Two pairs of unknowns are the same unknown and are never fitted together: with
    ``estimate_pivot`` the pivot's angle about the J6 axis *is* J6's offset, so J6's
    offset is held at its configured value; with ``estimate_base`` the base yaw about
    the J1 axis *is* J1's offset, so J1's is held. A held offset is reported as not
    identifiable, with a warning.

    Args:
        log: The motion-capture log (positions in the base frame).
        config: Hardware configuration: initial offsets and servo directions.
        arm: The arm model; its ``T_world_base`` is undone, so positions stay in the
            base frame whatever the model's world frame.
        pivot_in_j6_m: Tracked point in joint 6's frame [m] (initial guess if
            estimated).
        estimate_pivot: Also fit the pivot position (3 parameters).
        estimate_base: Also fit a small base pose correction (6 parameters, a twist
            applied on the left in the base frame).
        max_std_counts: An offset whose 1-σ exceeds this is not identifiable [counts];
            also the threshold for base rotations, converted to radians.
        max_std_m: A pivot or base translation whose 1-σ exceeds this is not
            identifiable [m].
        min_range_deg: A joint that moved less than this is not identifiable [deg].
        max_iterations: Levenberg–Marquardt iteration limit.

    Returns:
        Offsets with uncertainties, residuals before/after, identifiability.

    Raises:
        ValueError: Fewer tracked samples than parameters, or a bad pivot.
    """
    pivot0 = np.array(pivot_in_j6_m, dtype=np.float64)
    if pivot0.shape != (3,) or not np.all(np.isfinite(pivot0)):
        raise ValueError(f"pivot_in_j6_m must be 3 finite numbers [m], got {pivot_in_j6_m!r}")
    servos = [config.joint_servo(j) for j in range(NQ)]
    directions = np.array([float(s.direction) for s in servos])
    old_offsets = np.array([float(s.offset_counts) for s in servos])
    tracked = log.tracked
    counts = log.counts[tracked]
    p_measured = log.p_pivot_base_m[tracked]
    estimate_offsets = np.ones(NQ, dtype=bool)
    warnings: list[str] = []
    if estimate_base:
        estimate_offsets[0] = False
        warnings.append(
            "J1's offset was not estimated: with estimate_base the base yaw about the J1 "
            "axis is the same unknown. Calibrate with estimate_base=False (trusting the "
            "OptiTrack origin set's yaw) to get J1."
        )
    if estimate_pivot:
        estimate_offsets[NQ - 1] = False
        warnings.append(
            "J6's offset was not estimated: with estimate_pivot the pivot's angle about the "
            "J6 axis is the same unknown. Measure the pivot on the link and calibrate with "
            "estimate_pivot=False to get J6."
        )
    problem = _Problem(
        arm,
        counts,
        p_measured,
        directions,
        estimate_offsets=estimate_offsets,
        estimate_pivot=estimate_pivot,
        estimate_base=estimate_base,
    )
    n_used = int(counts.shape[0])
    if 3 * n_used <= problem.n_params:
        raise ValueError(
            f"{n_used} tracked samples cannot determine {problem.n_params} parameters; "
            "record a longer log or check that the pivot columns are filled"
        )
    state0 = _State(
        offsets_counts=old_offsets.copy(), pivot_in_j6_m=pivot0, T_correction=pin.SE3.Identity()
    )
    r0, _ = problem.evaluate(state0, jacobian=False)
    state, r, J, iterations, converged = _levenberg_marquardt(
        problem, state0, max_iterations=max_iterations
    )
    dof = 3 * n_used - problem.n_params
    sigma = float(np.sqrt(r @ r / dof))
    s, std, share, Vt = _identifiability(J, sigma)
    names = problem.names()
    values = problem.values(state)
    initial = problem.values(state0)
    thresholds = {"counts": max_std_counts, "m": max_std_m, "rad": max_std_counts * RAD_PER_COUNT}
    parameters = tuple(
        ParameterEstimate(
            name=name,
            unit=unit,
            initial=float(initial[k]),
            value=float(values[k]),
            std=float(std[k]),
            null_share=float(share[k]),
            identifiable=bool(std[k] <= thresholds[unit] and share[k] <= NULL_SHARE_MAX),
        )
        for k, (name, unit) in enumerate(names)
    )
    by_name = {p.name: p for p in parameters}
    ranges = (counts.max(axis=0) - counts.min(axis=0)).astype(int)
    joints = []
    for j, servo in enumerate(servos):
        range_deg = math.degrees(ranges[j] * RAD_PER_COUNT)
        name = JOINT_NAMES[j]
        p = by_name.get(f"{name} offset")
        moved = range_deg >= min_range_deg
        if not moved:
            warnings.append(
                f"{name} barely moved (range {ranges[j]} counts, {range_deg:.1f}°): its offset "
                "is not identifiable (seen at one angle it absorbs every geometric error "
                "next to the joint); record a trajectory that moves every joint over at "
                f"least {GOOD_RANGE_DEG:.0f}°"
            )
        elif range_deg < GOOD_RANGE_DEG:
            warnings.append(
                f"{name} moved only {range_deg:.0f}° (range {ranges[j]} counts): its offset is "
                f"weakly determined; move every joint over at least {GOOD_RANGE_DEG:.0f}°"
            )
        joints.append(
            JointOffset(
                joint=j,
                name=name,
                servo=servo.name,
                direction=servo.direction,
                old_offset_counts=float(old_offsets[j]),
                new_offset_counts=float(state.offsets_counts[j]),
                std_counts=p.std if p is not None else math.nan,
                range_counts=int(ranges[j]),
                estimated=p is not None,
                identifiable=p is not None and p.identifiable and moved,
            )
        )
    s_max = float(s[0])
    for i in np.flatnonzero(s < NULL_RATIO * s_max):
        involved = [names[k][0] for k in np.flatnonzero(Vt[i] ** 2 > NULL_SHARE_MAX)]
        ratio = f"singular value {float(s[i]) / s_max:.1e} of the largest"
        if len(involved) == 1:
            warnings.append(
                f"{involved[0]} has (almost) no effect on the tracked positions ({ratio}), "
                "e.g. the joint's axis passes through the pivot: track a point off the axis"
            )
        else:
            warnings.append(
                f"{' and '.join(involved)} lie in a near-null direction of the Jacobian "
                f"({ratio}): this log cannot tell them apart; move the joints that change "
                "them independently"
            )
    uncertain = [
        f"{p.name} ±{p.std:.3g} {p.unit}"
        for p in parameters
        if p.std > thresholds[p.unit] and p.null_share <= NULL_SHARE_MAX
    ]
    if uncertain:
        warnings.append(
            f"uncertain (1-σ above {max_std_counts:g} counts, {max_std_m * 1e3:g} mm or "
            f"{max_std_counts * RAD_PER_COUNT * 1e3:.2g} mrad): {', '.join(uncertain)}; "
            "record a longer trajectory that moves every joint widely"
        )
    if sigma > 5e-3:
        warnings.append(
            f"residuals of {sigma * 1e3:.1f} mm per axis after the fit are far above motion-"
            "capture noise: the model has other errors (pivot, base pose, link lengths); try "
            "estimate_pivot / estimate_base, or check the URDF"
        )
    if not converged:
        warnings.append(f"the fit did not converge in {iterations} iterations")
    identifiable = converged and all(j.identifiable for j in joints)
    identifiable = identifiable and all(p.identifiable for p in parameters)
    pivot = state.pivot_in_j6_m
    vx, vy, vz, wx, wy, wz = (float(x) for x in pin.log6(state.T_correction).vector)
    cond = float(s[0] / s[-1]) if s[-1] > 0.0 else math.inf
    return CalibrationResult(
        joints=tuple(joints),
        parameters=parameters,
        pivot_initial_in_j6_m=(float(pivot0[0]), float(pivot0[1]), float(pivot0[2])),
        pivot_in_j6_m=(float(pivot[0]), float(pivot[1]), float(pivot[2])),
        pivot_estimated=estimate_pivot,
        base_twist=(vx, vy, vz, wx, wy, wz),
        base_estimated=estimate_base,
        before=_stats(-r0),
        after=_stats(-r),
        sigma_m=sigma,
        singular_values=tuple(float(x) for x in s),
        condition_number=cond,
        identifiable=bool(identifiable),
        warnings=tuple(warnings),
        iterations=iterations,
        converged=converged,
        n_samples_used=n_used,
        n_samples_skipped=log.n_samples - n_used,
    )


# --- B.3 -------------------------------------------------------------------------------


def marker_area_check(
    log: MocapLog, reference_cm2: Sequence[float] | None = TABLE_B1_AREAS_CM2
) -> AreaCheck:
    """Areas of the four triangles between the four markers over the log (B.3).

    A rigid marker set keeps every area ``A = ½|u × v|`` constant; a spread well above
    what the tracking noise explains points at a loose marker (it shows in the three
    triangles that contain it) or a swapped marker label. A spread says nothing of a
    *constant* error (a tracker whose scale is off keeps every area constant, and wrong):
    that shows only against the marker set's own areas, ``reference_cm2`` — the report's
    Table B.1 unless told (the report compared with those, figure B.5).

    Args:
        log: A log with marker columns.
        reference_cm2: The marker set's four triangle areas [cm²] in the order of
            :data:`TRIANGLES`; ``None``: no reference (spread only).

    Returns:
        Mean, standard deviation and largest deviation of each triangle's area over the
        samples where all four markers were tracked, and the bias against the reference.

    Raises:
        ValueError: The log has no marker columns or no sample with all four markers,
            or the reference is not four positive finite areas.
    """
    if reference_cm2 is not None:
        ref = [float(a) for a in reference_cm2]
        if len(ref) != len(TRIANGLES) or not all(math.isfinite(a) and a > 0.0 for a in ref):
            raise ValueError(
                f"reference areas must be {len(TRIANGLES)} positive numbers [cm²], got "
                f"{list(reference_cm2)!r}"
            )
    if log.p_markers_base_m is None:
        raise ValueError("the log has no marker columns (m1_x_m … m4_z_m)")
    m = log.p_markers_base_m
    m = m[np.all(np.isfinite(m), axis=(1, 2))]
    if m.shape[0] == 0:
        raise ValueError("no sample has all four markers tracked")
    triangles = []
    for k, (a, b, c) in enumerate(TRIANGLES):
        u, v = m[:, b] - m[:, a], m[:, c] - m[:, a]
        area_cm2 = 0.5 * np.linalg.norm(np.cross(u, v), axis=1) * 1e4
        mean = float(area_cm2.mean())
        std = float(area_cm2.std())
        reference = None if reference_cm2 is None else float(reference_cm2[k])
        bias = None if reference is None else mean - reference
        biased = (
            bias is not None
            and reference is not None
            and (
                abs(bias) > AREA_BIAS_FRACTION * reference
                and abs(bias) > 3.0 * std / math.sqrt(m.shape[0])
            )
        )
        triangles.append(
            TriangleArea(
                markers=(a + 1, b + 1, c + 1),
                mean_cm2=mean,
                std_cm2=std,
                max_deviation_cm2=float(np.max(np.abs(area_cm2 - mean))),
                reference_cm2=reference,
                bias_cm2=bias,
                biased=bool(biased),
            )
        )
    return AreaCheck(n_samples=int(m.shape[0]), triangles=tuple(triangles))


# --- output ----------------------------------------------------------------------------


def _jsonable(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot convert {type(value).__name__} to JSON")


def result_to_dict(result: CalibrationResult | AreaCheck) -> dict[str, Any]:
    """The result (or an area check) as plain JSON types; non-finite numbers (``inf``,
    ``nan``) become ``None``.

    Args:
        result: A calibration result.

    Returns:
        Nested dicts and lists that ``json.dumps(..., allow_nan=False)`` accepts.
    """
    out: dict[str, Any] = _jsonable(result)
    return out


def _mm(x: float) -> str:
    return f"{x * 1e3:.2f}"


def format_report(result: CalibrationResult, area: AreaCheck | None = None) -> str:
    """A human summary: one line per joint, residuals, cost, identifiability, warnings.

    Args:
        result: A calibration result.
        area: An optional B.3 area check to append.

    Returns:
        Multi-line text.
    """
    b, a = result.before, result.after
    lines = [
        "Actuator-offset calibration (appendix B)",
        f"samples: {result.n_samples_used} used, {result.n_samples_skipped} skipped "
        f"(markers lost); {result.iterations} iterations, "
        f"{'converged' if result.converged else 'NOT converged'}",
        "",
        "joint  servo       old [counts] → new [counts] ± 1σ     change  range   identifiable",
    ]
    for j in result.joints:
        if j.estimated:
            new = f"{j.new_offset_counts:9.2f} ± {j.std_counts:<6.2f}"
            verdict = "yes" if j.identifiable else "NO"
        else:
            new = f"{j.new_offset_counts:9.2f} (held) "
            verdict = "NO (not estimated)"
        lines.append(
            f"{j.name:<6} {j.servo:<11} {j.old_offset_counts:9.2f}    → {new} "
            f"{j.change_counts:+8.2f} {j.range_deg:5.0f}°   {verdict}"
        )
    lines += [
        "",
        f"residual RMS  [mm]: {_mm(b.rms_m)} → {_mm(a.rms_m)}   "
        f"max: {_mm(b.max_m)} → {_mm(a.max_m)}",
        "per-axis RMS  [mm]: "
        + " ".join(
            f"{ax} {_mm(x0)} → {_mm(x1)}"
            for ax, x0, x1 in zip("xyz", b.rms_xyz_m, a.rms_xyz_m, strict=True)
        ),
        f"cost B.2       [m]: {b.cost_b2_m:.4g} → {a.cost_b2_m:.4g}   "
        f"noise estimate σ = {_mm(result.sigma_m)} mm per axis",
    ]
    if result.pivot_estimated:
        p0 = ", ".join(_mm(x) for x in result.pivot_initial_in_j6_m)
        p1 = ", ".join(_mm(x) for x in result.pivot_in_j6_m)
        lines.append(f"pivot in J6 frame [mm]: ({p0}) → ({p1})")
    if result.base_estimated:
        v = ", ".join(_mm(x) for x in result.base_twist[:3])
        w = ", ".join(f"{math.degrees(x):.3f}" for x in result.base_twist[3:])
        lines.append(f"base correction: translation ({v}) mm, rotation ({w})°")
    sv = ", ".join(f"{x:.3g}" for x in result.singular_values)
    lines.append(
        f"identifiability: condition number {result.condition_number:.3g} of the "
        f"column-scaled Jacobian (singular values {sv})"
    )
    if area is not None:
        lines += ["", f"B.3 marker triangle areas ({area.n_samples} samples):"]
        lines += [
            f"  {t.name}: {t.mean_cm2:.2f} cm², std {t.std_cm2:.3f} cm², "
            f"max deviation {t.max_deviation_cm2:.3f} cm²"
            + (
                ""
                if t.reference_cm2 is None or t.bias_cm2 is None
                else f", reference {t.reference_cm2:.2f} cm² (bias {t.bias_cm2:+.2f} cm²"
                f"{', BIASED' if t.biased else ''})"
            )
            for t in area.triangles
        ]
    warnings = [*result.warnings, *(area.warnings if area is not None else ())]
    if warnings:
        lines += ["", "warnings:"] + [f"  - {w}" for w in warnings]
    lines += [
        "",
        "verdict: identifiable, safe to write"
        if result.identifiable
        else "verdict: NOT identifiable; write_offsets refuses without force=True",
    ]
    return "\n".join(lines)


def write_offsets(
    result: CalibrationResult, config: HardwareConfig, path: str | Path, *, force: bool = False
) -> HardwareConfig:
    """Write the calibrated offsets (with their 1-σ) into a hardware configuration file.

    Only estimated offsets are written; a held one keeps its configured value. The J2
    slave follows its master (:meth:`HardwareConfig.with_offsets`).

    Args:
        result: A calibration result.
        config: The configuration to update (the one calibrated against).
        path: The TOML file to write (atomically).
        force: Write even if the result is not identifiable.

    Returns:
        The configuration that was written.

    Raises:
        ValueError: The result is not identifiable and ``force`` is false, the servo
            directions in ``config`` differ from the ones the fit used, or ``path`` is
            inside an installed package (site-packages: replaced by the next install,
            often read-only); ``roboship calibrate --write`` writes to the data
            directory instead.
    """
    _refuse_installed_location(Path(path))
    if not result.identifiable and not force:
        bad = [j.name for j in result.joints if not j.identifiable]
        bad += [p.name for p in result.parameters if not p.identifiable and "offset" not in p.name]
        raise ValueError(
            "refusing to write offsets: the calibration is not identifiable "
            f"({', '.join(bad) or 'fit not converged'}); see its warnings, record a better "
            "trajectory, or pass force=True"
        )
    for j in result.joints:
        servo = config.joint_servo(j.joint)
        if servo.direction != j.direction:
            raise ValueError(
                f"{j.name}: the config's direction {servo.direction} differs from the "
                f"{j.direction} the calibration used; recalibrate with this config"
            )
    estimated = [j for j in result.joints if j.estimated]
    new = config.with_offsets(
        {j.joint: j.new_offset_counts for j in estimated},
        {j.joint: j.std_counts for j in estimated},
    )
    save_hardware_config(new, path)
    return new


def _refuse_installed_location(path: Path) -> None:
    target = path.expanduser().absolute().resolve()
    installed = {Path(sysconfig.get_path(key)).resolve() for key in ("purelib", "platlib")}
    if any(target.is_relative_to(root) for root in installed) or {
        "site-packages",
        "dist-packages",
    } & set(target.parts):
        raise ValueError(
            f"refusing to write {path}: it is inside an installed package (site-packages); "
            "write a copy outside it (--hardware FILE) or leave --hardware out to write "
            "arm.toml in the data directory"
        )


# --- synthetic logs --------------------------------------------------------------------


def _gap_mask(n: int, fraction: float, rng: np.random.Generator) -> npt.NDArray[np.bool_]:
    """``True`` on about ``fraction · n`` samples in a few contiguous gaps."""
    lost = np.zeros(n, dtype=bool)
    total = round(fraction * n)
    if total <= 0:
        return lost
    n_gaps = max(1, min(total, n // 100, n - total + 1))
    cuts = np.sort(rng.choice(np.arange(1, total), size=n_gaps - 1, replace=False))
    lengths = np.diff(np.concatenate([[0], cuts, [total]]))
    kept = n - total
    starts = np.sort(rng.choice(kept + 1, size=n_gaps, replace=False))
    position = 0
    for start, length in zip(starts, lengths, strict=True):
        begin = start + position
        lost[begin : begin + length] = True
        position += int(length)
    return lost


def synthesize_log(
    arm: ArmModel,
    config: HardwareConfig,
    true_offsets_counts: npt.ArrayLike,
    *,
    n: int,
    seed: int,
    pivot_in_j6_m: npt.ArrayLike,
    noise_m: float,
    gap_fraction: float,
    frozen_joints: Iterable[int] = (),
    dt_s: float = 0.01,
) -> MocapLog:
    """A synthetic log of the model arm, for tests and demos.

    Each joint follows a sum of three sines within 60 % of its limits (a frozen joint is
    held at one angle); counts are what the servos would read with the *true* offsets
    (rounded to integers); positions are the model's, in the base frame, plus Gaussian
    noise. About ``gap_fraction`` of the samples are lost (NaN) in a few contiguous
    gaps. Four markers are rigidly attached near the pivot; marker 1 is the pivot.

    Args:
        arm: The arm model.
        config: Servo directions (offsets are ignored).
        true_offsets_counts: The true offset of each joint [counts of its servo].
        n: Number of samples.
        seed: Random seed.
        pivot_in_j6_m: The pivot in joint 6's frame [m].
        noise_m: Standard deviation of the position noise per coordinate [m].
        gap_fraction: Fraction of samples with the markers lost.
        frozen_joints: Joint indices (0 = J1) that do not move.
        dt_s: Sample period [s].

    Returns:
        The log.

    Raises:
        ValueError: Bad arguments, or a count falls outside 0–4095 (offsets too close
            to the ends).
    """
    rng = np.random.default_rng(seed)
    offsets = np.array(true_offsets_counts, dtype=np.float64)
    if offsets.shape != (NQ,):
        raise ValueError(f"true_offsets_counts needs {NQ} values")
    if n < 1 or not 0.0 <= gap_fraction < 1.0 or not noise_m >= 0.0 or not dt_s > 0.0:
        raise ValueError("need n ≥ 1, 0 ≤ gap_fraction < 1, noise_m ≥ 0 and dt_s > 0")
    directions = np.array([float(config.joint_servo(j).direction) for j in range(NQ)])
    frozen = set(frozen_joints)
    centre = 0.5 * (arm.q_min_rad + arm.q_max_rad)
    half = 0.5 * (arm.q_max_rad - arm.q_min_rad)
    s = np.arange(n) / n
    q = np.empty((n, NQ))
    for j in range(NQ):
        if j in frozen:
            q[:, j] = centre[j] + 0.3 * half[j] * rng.uniform(-1.0, 1.0)
            continue
        amplitudes = rng.uniform(0.3, 1.0, 3)
        cycles = rng.uniform(0.7, 3.5, 3)
        phases = rng.uniform(0.0, 2.0 * np.pi, 3)
        wave = np.sin(2.0 * np.pi * np.outer(s, cycles) + phases) @ amplitudes
        q[:, j] = centre[j] + 0.6 * half[j] * wave / amplitudes.sum()
    counts = np.rint(offsets + directions * q / RAD_PER_COUNT).astype(np.int64)
    if counts.min() < 0 or counts.max() >= COUNTS_PER_REV:
        raise ValueError("synthetic counts leave 0–4095; use offsets nearer 2048")
    data = arm.create_data()
    T_base_world = arm.T_world_base.inverse()
    local = np.array(pivot_in_j6_m, dtype=np.float64) + _MARKERS_FROM_PIVOT_M
    markers = np.empty((n, 4, 3))
    for i in range(n):
        pin.forwardKinematics(arm.model, data, q[i])
        T = T_base_world * data.oMi[_J6]
        markers[i] = local @ T.rotation.T + T.translation
    markers += rng.normal(0.0, noise_m, markers.shape)
    markers[_gap_mask(n, gap_fraction, rng)] = np.nan
    return MocapLog(
        t_s=np.asarray(np.arange(n) * dt_s, dtype=np.float64),
        counts=counts,
        p_pivot_base_m=markers[:, 0, :].copy(),
        p_markers_base_m=markers,
    )
