"""Signals for the consoles the tests start as subprocesses."""

from __future__ import annotations

import signal


def default_sigint() -> None:
    """``preexec_fn`` of a child the test will Ctrl-C: SIGINT with its default action,
    whatever the test runner inherited. A suite started in the background by a script
    ignores SIGINT, and a child keeps an ignored SIGINT ignored (roboship too, on
    purpose: ``nohup``), so the child would never see the test's Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
