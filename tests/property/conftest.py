"""Hypothesis profiles and a per-call time limit for the property-based tests.

Profiles (``PREFOPT_HYPOTHESIS_PROFILE``): ``ci`` (the default: 25 inputs per
test and 5 per kind of invalid input, derandomized, under a minute for the
folder) and ``long`` (500 and 100: over 10,000 inputs in all; run by hand).
Every call under test runs inside :func:`time_limit`, so a hang fails the test
instead of stalling the suite, and every generated input is counted (the count
is printed at the end of the session).
"""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, settings

_COMMON = dict(
    deadline=None,  # (time is bounded per call by time_limit)
    database=None,  # nothing written into the working tree
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile("ci", max_examples=25, derandomize=True, **_COMMON)  # type: ignore[arg-type]
settings.register_profile("long", max_examples=500, **_COMMON)  # type: ignore[arg-type]
PROFILE = os.environ.get("PREFOPT_HYPOTHESIS_PROFILE", "ci")
settings.load_profile(PROFILE)

CALL_SECONDS = 20.0 if PROFILE == "long" else 10.0
"""Longest a single call under test may take before it counts as a hang."""

COUNTS = {"inputs": 0}


class Hang(Exception):
    """A call under test ran past :data:`CALL_SECONDS` (not a ``PrefoptError``)."""


@contextlib.contextmanager
def time_limit(seconds: float = CALL_SECONDS) -> Iterator[None]:
    """Raise :class:`Hang` in the main thread if the block runs longer than ``seconds``."""
    COUNTS["inputs"] += 1

    def _raise(signum: int, frame: object) -> None:
        raise Hang(f"call ran past {seconds} s")

    previous = signal.signal(signal.SIGALRM, _raise)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if COUNTS["inputs"]:
        terminalreporter.write_line(
            f"property tests: {COUNTS['inputs']} generated inputs (profile {PROFILE!r})"
        )


@pytest.fixture(scope="session")
def bounded():
    """:func:`time_limit`, for the tests (``with bounded(): ...``)."""
    return time_limit
