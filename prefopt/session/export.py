r"""Tidy export of session responses (pandas), one row per response."""

from __future__ import annotations

import datetime as dt
from typing import Any

import pandas as pd

from prefopt.session.config import SessionConfig

__all__ = ["EXPORT_COLUMNS", "export_frame"]

#: The leading columns; the parameters (and ``other_<name>``) follow ``time``.
EXPORT_COLUMNS = ("subject", "session", "trial", "event", "time")


def export_frame(
    sessions: list[tuple[int, str, SessionConfig, list[dict[str, Any]]]],
) -> pd.DataFrame:
    """Tidy rows of responses, one per response (undone ones too).

    Args:
        sessions: ``(session id, subject, config, history)`` per session, the
            history as :meth:`SessionService.history` returns it.

    Returns:
        A DataFrame with columns ``subject, session, trial, event, time`` (UTC),
        the parameters of the trial's (first) new action, ``other_<name>`` of the
        action it was compared with (NaN when none), ``answer``, ``kind``,
        ``undone``.
    """
    rows: list[dict[str, Any]] = []
    names: list[str] = []
    for sid, subject, config, history in sessions:
        for name in config.parameter_names:
            if name not in names:
                names.append(name)
        for h in history:
            row: dict[str, Any] = {
                "subject": subject,
                "session": sid,
                "trial": h["trial"],
                "event": h["event"],
                "time": dt.datetime.fromtimestamp(h["time"], tz=dt.UTC),
            }
            new = h["actions"][0]
            other: dict[str, float] = {}
            if h["pairs"] and len(h["actions"]) > 1:
                other = h["actions"][1]  # the buffered action (n = 1) or the second new one
            row.update(new)
            row.update({f"other_{k}": v for k, v in other.items()})
            row.update(answer=h["text"], kind=h["kind"], undone=bool(h["undone"]))
            rows.append(row)
    columns = [*EXPORT_COLUMNS, *names, *(f"other_{n}" for n in names), "answer", "kind", "undone"]
    frame = pd.DataFrame(rows, columns=columns)
    if frame.empty:
        frame["time"] = pd.to_datetime(frame["time"], utc=True)
    return frame
