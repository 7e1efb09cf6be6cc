"""Test options: ``--run-hardware`` enables the tests that need the real arm; every test
session keeps its data (missions, recordings) out of the user's data directory."""

from __future__ import annotations

import os
import tempfile
from collections import Counter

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


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    _unique_node_ids(items)
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(xdist_group_of(item.nodeid)))
    if config.getoption("--run-hardware"):
        return
    skip = pytest.mark.skip(reason="needs the real arm: pass --run-hardware")
    for item in items:
        if item.get_closest_marker("hardware") is not None:
            item.add_marker(skip)


def _unique_node_ids(items: list[pytest.Item]) -> None:
    """Give every test its own node id. Schemathesis names its tests by operation
    (``test_no_input_breaks_the_server[GET /api/health]``) but gives them all the
    function's node id; pytest-xdist schedules by node id, so under ``-n`` 42 of the 43
    operations ran not at all. Runs before xdist's own hook (which appends the group)."""
    seen = Counter(item.nodeid for item in items)
    for item in items:
        if seen[item.nodeid] > 1 and not item.nodeid.endswith(item.name):
            nodeid = f"{item.nodeid.rsplit('::', 1)[0]}::{item.name}"
            # Private either way: pytest 9 keeps a NodeId in ``_id``, pytest 8 a str.
            if hasattr(item, "_id"):
                item._id = type(item._id).parse(nodeid)
            else:
                item._nodeid = nodeid
    repeated = [node for node, n in Counter(item.nodeid for item in items).items() if n > 1]
    if repeated:
        raise pytest.UsageError(f"tests with the same node id (xdist would run one): {repeated}")


def xdist_group_of(nodeid: str) -> str:
    """The pytest-xdist group a test runs in (``--dist loadgroup``: a group runs whole on
    one worker, in order): its file, so a module's fixtures (a console, a campaign) are
    built once; every browser test in one group, so one Chromium (software WebGL, up to
    1.4 cores) runs at a time: with the browser tests in two groups the suite took 17 min
    on 3 workers, 15.5 min with one (2 cores; load 12 against 7)."""
    path = nodeid.split("::", 1)[0]
    return "browser" if path.startswith("tests/browser/") else path
