"""Named unit conversions of the Dynamixel registers."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hardware.servos import (
    DIRECTION_BIT,
    MX_28,
    MX_106,
    RAD_PER_COUNT,
    counts_to_rad,
    decode_sign_magnitude,
    encode_sign_magnitude,
    nm_to_torque_units,
    rad_s_to_speed_units,
    rad_to_counts,
    speed_units_to_rad_s,
    torque_units_to_nm,
)


@given(st.integers(0, 4095), st.floats(1500, 2600), st.sampled_from([1, -1]))
def test_counts_and_radians_round_trip(counts: int, offset: float, direction: int) -> None:
    q = counts_to_rad(counts, offset_counts=offset, direction=direction)
    assert rad_to_counts(q, offset_counts=offset, direction=direction) == counts


def test_eq_b1_and_the_direction() -> None:
    # One revolution is 4096 counts; the offset is the count at q = 0.
    assert counts_to_rad(2048 + 1024, offset_counts=2048) == pytest.approx(math.pi / 2)
    assert counts_to_rad(2048 + 1024, offset_counts=2048, direction=-1) == pytest.approx(
        -math.pi / 2
    )
    assert pytest.approx(math.radians(0.088), rel=2e-3) == RAD_PER_COUNT  # "0.088°"


@given(st.integers(-1023, 1023))
def test_bit10_sign_magnitude_round_trip(value: int) -> None:
    raw = encode_sign_magnitude(value)
    assert 0 <= raw <= 2047
    assert bool(raw & DIRECTION_BIT) == (value < 0)
    assert decode_sign_magnitude(raw) == value


def test_sign_magnitude_examples_from_the_manual() -> None:
    assert decode_sign_magnitude(300) == 300  # 300 → CCW
    assert decode_sign_magnitude(1024 + 300) == -300  # bit 10: CW
    assert decode_sign_magnitude(1024) == 0  # "0 and 1024 = stop"
    assert encode_sign_magnitude(-5000) == 1024 + 1023  # clipped to 1023
    assert speed_units_to_rad_s(300) == pytest.approx(34.2 * 2 * math.pi / 60, rel=1e-3)


@given(st.floats(-20.0, 20.0))
def test_goal_torque_units(torque_nm: float) -> None:
    units = nm_to_torque_units(torque_nm)
    assert -1023 <= units <= 1023
    if abs(torque_nm) < MX_106.goal_torque_max_nm:
        assert abs(torque_units_to_nm(units) - torque_nm) <= MX_106.nm_per_torque_unit / 2 + 1e-12


def test_torque_unit_is_about_7_3_mnm_and_full_scale_7_4_nm() -> None:
    assert MX_106.nm_per_torque_unit == pytest.approx(0.00727, abs=5e-5)
    assert MX_106.goal_torque_max_nm == pytest.approx(7.43, abs=0.02)
    assert not MX_28.torque_mode and MX_106.torque_mode
    assert rad_s_to_speed_units(1e6) == 1023
