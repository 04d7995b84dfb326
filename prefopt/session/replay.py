r"""Replay: recompute every proposal of a session from its log and compare.

Walks the log in order and, at each ``proposal`` event, asks a fresh
:class:`~prefopt.session.engine.Engine` for the proposal of that trial given the
log before it. Because a proposal is a pure function of the log, every
recomputed proposal equals the stored one bit for bit (floats compared
exactly, through their JSON representation, which round-trips float64).
"""

from __future__ import annotations

from typing import Any

from prefopt.session.engine import Engine
from prefopt.session.log import LogState, fold

__all__ = ["replay_session"]


def replay_session(service: Any, session_id: int) -> dict[str, Any]:
    """Recompute the proposals of ``session_id`` and compare them with the log.

    Args:
        service: A :class:`~prefopt.session.service.SessionService` on the store.
        session_id: The session.

    Returns:
        ``{"session", "proposals": count, "identical": bool, "mismatches": [event ids]}``.
    """
    config = service.config(session_id)
    events = service.store.events(session_id)
    engine = Engine(config)
    state = LogState()
    mismatches = []
    count = 0
    for e in events:
        if e.type == "proposal":
            assert e.trial is not None
            again = engine.propose(state.active, e.trial)
            count += 1
            if again != e.payload:
                mismatches.append(e.id)
        fold([e], state)
    return {
        "session": session_id,
        "proposals": count,
        "identical": not mismatches,
        "mismatches": mismatches,
    }
