"""Test options: ``--run-hardware`` enables the tests that need the real arm; every test
session keeps its data (missions, recordings) out of the user's data directory."""

from __future__ import annotations

import os
import tempfile

import pytest

# A console built without an explicit data_dir writes to $XDG_DATA_HOME/roboship: in
# tests that is a throwaway directory, never the developer's own (set before any test
# module builds settings; subprocesses inherit it).
os.environ["XDG_DATA_HOME"] = tempfile.mkdtemp(prefix="roboship-tests-xdg-")
os.environ.pop("ROBOSHIP_DATA_DIR", None)
# The consoles the tests start run in real time on a shared 2-core machine whose
# neighbours (or hypervisor) take the CPU for a second at a time: a CI run saw 30 % of
# ticks overrun and a 4.1 s gap. The simulator waits for a late loop (PacedClock), so
# that costs the simulated arm nothing; a protective stop after 5 overruns in a row
# would fail the test for the machine's sake. The watchdog itself is tested with its
# limit set explicitly (tests/server/test_loop.py).
os.environ.setdefault("ROBOSHIP_OVERRUN_LIMIT", "50")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-hardware", action="store_true", help="run tests against the real arm")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--run-hardware"):
        return
    skip = pytest.mark.skip(reason="needs the real arm: pass --run-hardware")
    for item in items:
        if item.get_closest_marker("hardware") is not None:
            item.add_marker(skip)
