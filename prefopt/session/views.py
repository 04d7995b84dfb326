r"""Read-only views of sessions, shared by :class:`~prefopt.session.service.SessionService`.

The trial as the page shows it (actions in units, the question, the allowed
answers, the recommendation), the status and history, the posterior slices,
the tidy export and the model at any trial. Nothing here writes to the store.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

from prefopt.exceptions import InputDataError
from prefopt.session.answers import allowed_answers, describe
from prefopt.session.config import SessionConfig
from prefopt.session.engine import Engine
from prefopt.session.log import LogState, Proposal
from prefopt.session.store import EventStore

__all__ = ["SessionViews"]


@dataclass
class _Session:
    id: int
    subject: str
    config: SessionConfig
    engine: Engine
    state: LogState


def _round(v: float) -> float:
    return float(f"{v:.12g}")


class SessionViews:
    """The read-only half of the session service (a mixin)."""

    store: EventStore
    _lock: threading.RLock
    _action_cache: dict[int, list[dict[str, float]]]

    def _get(self, session_id: int) -> _Session:  # provided by the service
        raise NotImplementedError

    def _action(self, s: _Session, point: list[float]) -> dict[str, float]:
        return {
            p.name: _round(p.lower + x * (p.upper - p.lower))
            for p, x in zip(s.config.parameters, point)
        }

    def _trial_dict(self, s: _Session, prop: Proposal) -> dict[str, Any]:
        cfg = s.config
        return {
            "session": s.id,
            "subject": s.subject,
            "trial": prop.trial,
            "event": prop.event,
            "actions": self._actions(s, prop),
            "points": prop.items,
            "num_new": prop.num_new,
            "pairs": prop.pairs,
            "labels": ["A", "B"] if prop.pairs else [],
            "answers": allowed_answers(cfg, prop),
            "parameters": [p.to_dict() for p in cfg.parameters],
            "units": {p.name: p.unit for p in cfg.parameters},
            "trials_answered": s.state.trials_answered,
            "recommendation": self._recommendation(s),
        }

    def _recommendation(self, s: _Session) -> dict[str, Any]:
        x, mean, std = s.engine.recommendation(s.state.active)
        return {
            "action": self._action(s, x.tolist()),
            "point": x.tolist(),
            "mean": mean,
            "std": std,
            "trials_answered": s.state.trials_answered,
        }

    def config(self, session_id: int) -> SessionConfig:
        """The config a session was created with.

        Args:
            session_id: The session.

        Returns:
            Its :class:`~prefopt.session.config.SessionConfig`.

        Raises:
            SessionNotFoundError: If there is no such session.
        """
        with self._lock:
            return self._get(session_id).config

    def sessions(self) -> list[dict[str, Any]]:
        """Every session of the store (the subject/session picker).

        Returns:
            ``[{"session", "subject", "config", "created", "trials_answered",
            "open_trial"}]`` in creation order.
        """
        with self._lock:
            out = []
            for row in self.store.sessions():
                s = self._get(row["id"])
                out.append(
                    {
                        "session": s.id,
                        "subject": s.subject,
                        "config": s.config.name,
                        "created": row["created"],
                        "trials_answered": s.state.trials_answered,
                        "open_trial": s.state.next_trial,
                    }
                )
            return out

    def status(self, session_id: int) -> dict[str, Any]:
        """Where a session stands.

        Args:
            session_id: The session.

        Returns:
            ``{"session", "subject", "config", "trials_answered" (answers not
            undone, skips and continues not counted), "open_trial", "responses",
            "undone", "skipped", "invalid", "last_event"}``.

        Raises:
            SessionNotFoundError: If there is no such session.
        """
        with self._lock:
            s = self._get(session_id)
            st = s.state
            active = st.active
            return {
                "session": s.id,
                "subject": s.subject,
                "config": s.config.name,
                "trials_answered": st.trials_answered,
                "open_trial": st.next_trial,
                "responses": len(active),
                "undone": sum(1 for r in st.responses if r.undone),
                "skipped": sum(1 for r in active if r.kind == "skip"),
                "invalid": sum(1 for r in active if r.kind == "invalid"),
                "last_event": st.last_event,
            }

    def history(self, session_id: int, last: int | None = None) -> list[dict[str, Any]]:
        """Every response (or the ``last`` ones) in log order.

        Args:
            session_id: The session.
            last: Only the newest ``last`` responses (None: all).

        Returns:
            ``[{"event", "trial", "time", "kind", "answer", "text", "undone",
            "token", "actions", "pairs", "num_new"}]``.

        Raises:
            SessionNotFoundError: If there is no such session.
            InputDataError: If ``last`` is negative.
        """
        if last is not None and (isinstance(last, bool) or not isinstance(last, int) or last < 0):
            raise InputDataError(f"last must be an int >= 0 or None, got {last!r}")
        with self._lock:
            s = self._get(session_id)
            responses = s.state.responses if last is None else s.state.responses[-last:]
            if last == 0:
                responses = []
            return [
                {
                    "event": r.event,
                    "trial": r.trial,
                    "time": r.time,
                    "kind": r.kind,
                    "answer": r.answer,
                    "text": describe(r.kind, r.answer),
                    "undone": r.undone,
                    "token": r.token,
                    "actions": self._actions(s, r.proposal),
                    "pairs": r.proposal.pairs,
                    "num_new": r.proposal.num_new,
                }
                for r in responses
            ]

    def _actions(self, s: _Session, prop: Proposal) -> list[dict[str, float]]:
        cached = self._action_cache.get(prop.event)
        if cached is None:
            cached = [self._action(s, it) for it in prop.items]
            self._action_cache[prop.event] = cached
        return [dict(a) for a in cached]

    def recommendation(self, session_id: int) -> dict[str, Any]:
        """The current recommendation: the posterior-mean argmax and its uncertainty.

        Args:
            session_id: The session.

        Returns:
            ``{"action": {name: value}, "point" (normalized), "mean", "std",
            "trials_answered"}``.

        Raises:
            SessionNotFoundError: If there is no such session.
        """
        with self._lock:
            return self._recommendation(self._get(session_id))

    def posterior_slices(self, session_id: int, points: int = 41) -> dict[str, Any]:
        """Posterior mean and std along each parameter through the recommendation.

        Args:
            session_id: The session.
            points: Points per slice (parameters with fewer grid values get those).

        Returns:
            ``{"session", "recommendation", "slices": [{"name", "unit", "lower",
            "upper", "x", "mean", "std", "at"}]}`` in physical units.

        Raises:
            SessionNotFoundError: If there is no such session.
            InputDataError: If ``points`` is not an int in [2, 500].
        """
        if isinstance(points, bool) or not isinstance(points, int) or not 2 <= points <= 500:
            raise InputDataError(f"points must be an int in [2, 500], got {points!r}")
        with self._lock:
            s = self._get(session_id)
            rec = self._recommendation(s)
            import torch

            at = torch.tensor(rec["point"], dtype=torch.float64)
            out = []
            for sl, p in zip(s.engine.slices(s.state.active, at, points), s.config.parameters):
                span = p.upper - p.lower
                out.append(
                    {
                        "name": p.name,
                        "unit": p.unit,
                        "lower": p.lower,
                        "upper": p.upper,
                        "x": [_round(p.lower + float(v) * span) for v in sl["x"]],
                        "mean": sl["mean"].tolist(),
                        "std": sl["std"].tolist(),
                        "at": rec["action"][p.name],
                    }
                )
            return {"session": s.id, "recommendation": rec, "slices": out}

    def export_frame(self, session_id: int | None = None) -> Any:
        """Tidy responses as a pandas DataFrame (one session or all).

        One row per response (undone ones too): ``subject, session, trial, event,
        time`` (UTC), the executed action's parameters, ``other_<name>`` for the
        action it was compared with, ``answer`` (A, B, no preference, ...),
        ``kind``, ``undone``.

        Args:
            session_id: One session, or None for every session of the store.

        Returns:
            The ``pandas.DataFrame``.

        Raises:
            SessionNotFoundError: If there is no such session.
        """
        from prefopt.session.export import export_frame

        with self._lock:
            ids = [r["id"] for r in self.store.sessions()] if session_id is None else [session_id]
            sessions = [self._get(i) for i in ids]
            return export_frame([(s.id, s.subject, s.config, self.history(s.id)) for s in sessions])

    def model_at(self, session_id: int, trial: int | None = None) -> Any:
        """The model of a session fitted on the active responses to trials before ``trial``.

        Args:
            session_id: The session.
            trial: The first trial left out (None: every active response).

        Returns:
            The :class:`~prefopt.models.preference_gp.PreferenceGP` (normalized actions).

        Raises:
            SessionNotFoundError: If there is no such session.
            InputDataError: If ``trial`` is not an int >= 1 or is past the session's
                open trial (or the trial due next).
        """
        with self._lock:
            s = self._get(session_id)
            active = s.state.active
            if trial is not None:
                if isinstance(trial, bool) or not isinstance(trial, int) or trial < 1:
                    raise InputDataError(f"trial must be an int >= 1, got {trial!r}")
                if trial > s.state.next_trial:
                    raise InputDataError(
                        f"session {s.id} has trials 1 to {s.state.next_trial} (the open "
                        f"trial or the one due next), got trial {trial}"
                    )
                active = [r for r in active if r.trial < trial]
            return Engine(s.config).model(active)
