r"""The one service layer of live sessions, used by the CLI, the autopilot and the web app.

Every front end talks to :class:`SessionService`; it owns the store (the event
log, the source of truth) and the engine (the model and the next proposal as a
pure function of that log). Every method returns plain JSON-ready ``dict`` or
``list`` values; every error is a :class:`~prefopt.exceptions.PrefoptError`
subclass (:class:`~prefopt.session.errors.SessionError` and its children) that a
web layer maps to a 4xx status.

Answer shapes accepted by :meth:`SessionService.answer`::

    {"kind": "preference", "winner": 0 | 1}      # index into the open trial's pair
    {"kind": "tie"}                              # "no preference"
    {"kind": "skip"}                             # recorded, not modelled
    {"kind": "invalid"}                          # recorded, not modelled
    {"kind": "coactive", "parameter": NAME, "direction": "more" | "less",
     "size": "little" | "lot"}
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefopt.session.config import SessionConfig

__all__ = ["SessionService"]


class SessionService:
    """Sessions of one store file: create, propose, answer, undo, restore, export."""

    def __init__(self, store_path: str | Path, *, controller_dir: str | Path | None = None) -> None:
        """Open (or create) the store at ``store_path``.

        Args:
            store_path: SQLite file of the event log (created when missing).
            controller_dir: Folder where the action of each trial is written as
                JSON for the device's controller (None: no controller files).
        """
        raise NotImplementedError

    def new_session(self, config: str | Path | SessionConfig, subject: str) -> dict[str, Any]:
        """Create a session; returns ``{"session": id, "subject", "config", "open_trial"}``."""
        raise NotImplementedError

    def sessions(self) -> list[dict[str, Any]]:
        """Every session of the store: ``session, subject, config, created, trials_answered``."""
        raise NotImplementedError

    def open_trial(self, session_id: int) -> dict[str, Any]:
        """The open trial (proposed when there is none yet).

        Returns:
            ``{"session", "trial", "actions": [{name: value}, ...], "units": {name: unit},
            "pairs": [[i, j], ...], "answers": [allowed kinds], "parameters": [...],
            "recommendation": {...}}``.
        """
        raise NotImplementedError

    def answer(
        self, session_id: int, trial: int, answer: dict[str, Any], token: str
    ) -> dict[str, Any]:
        """Record ``answer`` to the open ``trial`` once per ``token`` (idempotent).

        Returns:
            ``{"session", "trial", "event", "recorded": bool (False for a repeated
            token), "open_trial": the next trial number}``, after a durable commit.
        """
        raise NotImplementedError

    def undo(self, session_id: int) -> dict[str, Any]:
        """Undo the last answer that is not undone; returns its event and the new open trial."""
        raise NotImplementedError

    def restore(self, session_id: int, event_id: int) -> dict[str, Any]:
        """Restore an undone answer (event ``event_id``)."""
        raise NotImplementedError

    def status(self, session_id: int) -> dict[str, Any]:
        """``{"session", "subject", "trials_answered", "open_trial", ...}``."""
        raise NotImplementedError

    def history(self, session_id: int) -> list[dict[str, Any]]:
        """Every answer: ``event, trial, time, kind, answer, undone``."""
        raise NotImplementedError

    def recommendation(self, session_id: int) -> dict[str, Any]:
        """Posterior-mean argmax: ``{"action": {name: value}, "mean", "std"}``."""
        raise NotImplementedError

    def posterior_slices(self, session_id: int, points: int = 50) -> dict[str, Any]:
        """Posterior mean and std along each parameter through the recommendation."""
        raise NotImplementedError

    def export_frame(self, session_id: int | None = None) -> Any:
        """Tidy answers as a pandas DataFrame (one session or all)."""
        raise NotImplementedError

    def model_at(self, session_id: int, trial: int | None = None) -> Any:
        """The model of ``session_id`` fitted on the answers before ``trial`` (None: all)."""
        raise NotImplementedError

    def serving(self, session_id: int | None = None) -> Any:
        """A context manager holding the serve lease of ``session_id`` (None: the store).

        Raises:
            SessionConflictError: If another live process holds the lease.
        """
        raise NotImplementedError

    def close(self) -> None:
        """Close the store connection."""
        raise NotImplementedError
