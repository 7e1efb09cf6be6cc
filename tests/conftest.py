"""Test options: ``--run-hardware`` enables the tests that need the real arm."""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-hardware", action="store_true", help="run tests against the real arm")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--run-hardware"):
        return
    skip = pytest.mark.skip(reason="needs the real arm: pass --run-hardware")
    for item in items:
        if item.get_closest_marker("hardware") is not None:
            item.add_marker(skip)
