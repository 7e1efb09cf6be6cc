"""The hardware file: round trip, offsets per joint, errors that name the field."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from controller.errors import ModelFileError
from hardware.config import (
    DEFAULT_HARDWARE_PATH,
    dump_hardware_config,
    load_hardware_config,
    save_hardware_config,
)
from hardware.servos import RAD_PER_COUNT, counts_to_rad


def test_round_trip(tmp_path: Path) -> None:
    config = load_hardware_config()
    path = tmp_path / "arm.toml"
    save_hardware_config(config, path)
    again = load_hardware_config(path)
    assert dump_hardware_config(again) == dump_hardware_config(config)
    assert [s.bus_id for s in again.servos] == [1, 2, 3, 4, 5, 6, 7]
    assert again.joint_servo(1).name == "J2 master"
    assert again.bus.scheme == "bulk"
    report = replace(config, bus=replace(config.bus, scheme="per_servo"), path=None)
    save_hardware_config(report, path)
    assert load_hardware_config(path).bus.scheme == "per_servo"


def test_new_offsets_move_the_slave_by_the_same_joint_angle() -> None:
    config = load_hardware_config()
    master, slave = config.servos[1], config.servos[2]
    assert slave.direction == -master.direction
    new = config.with_offsets({1: master.offset_counts + 10.0}, {1: 0.4})
    m2, s2 = new.servos[1], new.servos[2]
    # A reading that meant q on the master means the same q on the slave.
    q = 0.3
    counts_m = m2.offset_counts + m2.direction * q / RAD_PER_COUNT
    counts_s = s2.offset_counts + s2.direction * q / RAD_PER_COUNT
    assert counts_to_rad(counts_m, offset_counts=m2.offset_counts, direction=m2.direction) == (
        pytest.approx(q)
    )
    assert counts_to_rad(counts_s, offset_counts=s2.offset_counts, direction=s2.direction) == (
        pytest.approx(q)
    )
    assert s2.offset_counts == slave.offset_counts - 10.0
    assert m2.offset_std_counts == 0.4 and math.isnan(new.servos[0].offset_std_counts)


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("baud = 1000000", "baud = -5", "bus.baud"),
        ("bus_id = 4", "bus_id = 2", "servos"),
        ('name = "J3"', 'name = "J9"', "servos[3].name"),
        ("direction = -1", "direction = 2", "servos[2].direction"),
        (
            'offset_counts = 2048.0\ndirection = 1\n\n[[servos]]\nname = "J2 master"',
            'offset_counts = "x"\ndirection = 1\n\n[[servos]]\nname = "J2 master"',
            "servos[0].offset_counts",
        ),
        ("retries = 3", "retries = 3\nspeed = 4", "bus.speed"),
        ('joint2_pairing = "commanded"', 'joint2_pairing = "glued"', "bus.joint2_pairing"),
        ('scheme = "bulk"', 'scheme = "matlab"', "bus.scheme"),
    ],
)
def test_bad_file_names_the_field(tmp_path: Path, old: str, new: str, field: str) -> None:
    text = DEFAULT_HARDWARE_PATH.read_text()
    assert old in text
    path = tmp_path / "arm.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(ModelFileError) as info:
        load_hardware_config(path)
    assert info.value.field == field
    assert str(path) in str(info.value)


def test_missing_and_broken_file(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="file not found"):
        load_hardware_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus\n")
    with pytest.raises(ModelFileError, match="not valid TOML"):
        load_hardware_config(bad)
