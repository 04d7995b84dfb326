"""Fixtures of the session page's tests: a real store, the app, a store dump, the browser."""

from __future__ import annotations

import os
import shutil
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from prefopt.session.service import SessionService

CHROMIUM_HINT = "install it: apt-get install -y chromium"


def find_chromium() -> str | None:
    """The system Chromium (``PREFOPT_CHROMIUM`` overrides the search), or None."""
    explicit = os.environ.get("PREFOPT_CHROMIUM")
    if explicit:
        return explicit if Path(explicit).exists() else None
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def chromium_or_skip() -> str:
    """The system Chromium's path; skips the test without one, but fails when ``CI`` is set.

    Raises:
        pytest.skip.Exception: No Chromium and no ``CI``.
        pytest.fail.Exception: No Chromium under ``CI`` (a CI run never passes without
            the browser tests).
    """
    executable = find_chromium()
    if executable is None:
        if os.environ.get("CI"):
            pytest.fail(f"no Chromium found for the browser tests: {CHROMIUM_HINT}")
        pytest.skip(f"no Chromium found: {CHROMIUM_HINT}")
    return executable


@pytest.fixture(scope="session")
def browser_type_launch_args(browser_type_launch_args: dict[str, Any]) -> dict[str, Any]:
    """Launch the system Chromium (Playwright cannot download its own browsers here)."""
    executable = chromium_or_skip()
    return {**browser_type_launch_args, "executable_path": executable, "headless": True}


@pytest.fixture
def store_path(tmp_path: Path) -> Path:
    """A fresh store with one exo-gait session of subject S01 (session id in the file name)."""
    path = tmp_path / "store.db"
    with SessionService(path) as service:
        service.new_session("exo-gait", "S01")
    return path


@pytest.fixture
def service(store_path: Path) -> Iterator[SessionService]:
    """The service the app under test uses."""
    with SessionService(store_path) as svc:
        yield svc


def dump_store(path: Path) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of every table of a store, read through a separate read-only connection."""
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as conn:
        tables = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        return {t: conn.execute(f'SELECT * FROM "{t}" ORDER BY rowid').fetchall() for t in tables}
