r"""The one service layer of live sessions, used by the CLI, the autopilot and the web app.

Every front end talks to :class:`SessionService`; it owns the store (the event
log, the source of truth) and the engine (the model and the next proposal as a
pure function of that log). Its methods return plain JSON-ready ``dict`` or
``list`` values (but for the DataFrame of :meth:`SessionService.export_frame`
and the model of :meth:`SessionService.model_at`); every error is a
:class:`~prefopt.exceptions.PrefoptError` subclass
(:class:`~prefopt.session.errors.SessionError` and its children) that a web
layer maps to a 4xx status.

Answer shapes accepted by :meth:`SessionService.answer`::

    {"kind": "preference", "winner": 0 | 1}      # index into the open trial's pair
    {"kind": "tie"}                              # "no preference"
    {"kind": "skip"}                             # recorded, not modelled
    {"kind": "invalid"}                          # recorded, not modelled
    {"kind": "coactive", "parameter": NAME, "direction": "more" | "less",
     "size": "little" | "lot"}                   # or "value": a value of NAME
    {"kind": "continue"}                         # a trial that asks no question

A trial asks at most one question: ``open_trial()["pairs"]`` is ``[[i, j]]``
(``winner`` 0 is ``actions[i]``, shown as A) or ``[]`` (the first trial of an
``n = 1, b = 1`` config, or a proposal that repeats the last action).
"""

from __future__ import annotations

import contextlib
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from prefopt.exceptions import InputDataError
from prefopt.session.answers import (
    check_against_trial,
    event_type,
    normalize_answer,
)
from prefopt.session.config import SessionConfig, load_config
from prefopt.session.controller import write_json_atomic
from prefopt.session.engine import Engine
from prefopt.session.errors import SessionConflictError, SessionNotFoundError
from prefopt.session.log import LogState, Proposal, fold
from prefopt.session.store import Event, EventStore
from prefopt.session.views import SessionViews, _Session

__all__ = ["SessionService"]

_LEASE_TTL = 30.0


class SessionService(SessionViews):
    """Sessions of one store file: create, propose, answer, undo, restore, export."""

    def __init__(self, store_path: str | Path, *, controller_dir: str | Path | None = None) -> None:
        """Open (or create) the store at ``store_path``.

        Args:
            store_path: SQLite file of the event log (created when missing).
            controller_dir: Folder where the action of each trial is written as
                JSON for the device's controller (None: no controller files).

        Raises:
            StoreError: If the file is not a session store.
            InputDataError: If ``controller_dir`` is not an existing folder.
        """
        if controller_dir is not None and not Path(controller_dir).is_dir():
            raise InputDataError(f"controller folder {str(controller_dir)!r} does not exist")
        self.store = EventStore(store_path)
        self.controller_dir = Path(controller_dir) if controller_dir is not None else None
        self._sessions: dict[int, _Session] = {}
        self._written: set[tuple[int, int]] = set()
        self._action_cache: dict[int, list[dict[str, float]]] = {}  # proposal event -> actions
        self._lock = threading.RLock()

    # internals ----------------------------------------------------------------------
    def _get(self, session_id: int) -> _Session:
        s = self._sessions.get(session_id) if isinstance(session_id, int) else None
        if s is None:
            row = self.store.session(session_id)
            config = SessionConfig.from_dict(row["config"])
            s = _Session(row["id"], row["subject"], config, Engine(config), LogState())
            self._sessions[session_id] = s
        fold(self.store.events(session_id, s.state.last_event), s.state)
        return s

    def _catch_up(self, s: _Session, events: list[Event]) -> None:
        fold(events, s.state)

    def _ensure_open(self, s: _Session) -> Proposal:
        for _ in range(5):
            if s.state.open is not None:
                return s.state.open
            trial = s.state.next_trial
            basis = [r.event for r in s.state.active]
            payload = s.engine.propose(s.state.active, trial)

            def check(new: list[Event], trial: int = trial, basis: list[int] = basis) -> bool:
                self._catch_up(s, new)
                if s.state.open is not None:
                    return True  # another process proposed it meanwhile
                if s.state.next_trial != trial or [r.event for r in s.state.active] != basis:
                    raise _Retry  # the log moved on while the proposal was computed
                return False

            try:
                event, _ = self.store.append(
                    s.id,
                    "proposal",
                    trial,
                    payload,
                    check=check,
                    after=s.state.last_event,
                    durable=False,  # a proposal is recomputed from the log if lost
                )
            except _Retry:
                continue
            if event is not None:
                fold([event], s.state)
        if s.state.open is None:
            raise SessionConflictError(
                f"session {s.id} keeps changing under this process (another client is "
                "answering); try again"
            )
        return s.state.open

    def _write_controller(self, s: _Session, trial: dict[str, Any]) -> None:
        if self.controller_dir is None or (s.id, trial["event"]) in self._written:
            return
        payload = {k: trial[k] for k in ("session", "subject", "trial", "actions", "num_new")}
        payload["execute"] = trial["actions"][: trial["num_new"]]
        write_json_atomic(
            self.controller_dir, f"session-{s.id}-trial-{trial['trial']:04d}.json", payload
        )
        self._written.add((s.id, trial["event"]))

    # API ----------------------------------------------------------------------------
    def new_session(self, config: str | Path | SessionConfig, subject: str) -> dict[str, Any]:
        """Create a session, record its first proposal, and write it for the controller.

        Args:
            config: A TOML file, the name of a shipped config or a :class:`SessionConfig`.
            subject: The subject's name (e.g. ``S01``).

        Returns:
            ``{"session": id, "subject", "config": name, "open_trial": 1}``.

        Raises:
            InputDataError: On a bad config or an empty subject.
        """
        cfg = load_config(config)
        if not isinstance(subject, str) or not subject.strip() or len(subject) > 200:
            raise InputDataError(
                f"subject must be a non-empty name (<= 200 chars), got {subject!r}"
            )
        with self._lock:
            sid, _ = self.store.create_session(subject.strip(), cfg.to_dict())
            s = self._get(sid)
            prop = self._ensure_open(s)
            self._write_controller(s, self._trial_dict(s, prop))
        return {"session": sid, "subject": s.subject, "config": cfg.name, "open_trial": prop.trial}

    def open_trial(self, session_id: int) -> dict[str, Any]:
        """The open trial (proposed, recorded and written for the controller when due).

        Args:
            session_id: The session.

        Returns:
            ``{"session", "subject", "trial", "event", "actions": [{name: value}, ...],
            "points" (normalized), "num_new", "pairs": [[i, j]] or [], "labels",
            "answers": [allowed kinds], "parameters": [{name, unit, lower, upper, step}],
            "units", "trials_answered", "recommendation"}``.

        Raises:
            SessionNotFoundError: If there is no such session.
        """
        with self._lock:
            s = self._get(session_id)
            trial = self._trial_dict(s, self._ensure_open(s))
            self._write_controller(s, trial)
            return trial

    def answer(
        self, session_id: int, trial: int, answer: dict[str, Any], token: str
    ) -> dict[str, Any]:
        """Record ``answer`` to the open ``trial`` once per ``token`` (idempotent).

        The answer is acknowledged (this returns) only after its commit is
        durable; the next trial is then proposed.

        Args:
            session_id: The session.
            trial: The trial answered (must be the open one).
            answer: See the module docstring.
            token: Client token: a retry with the same token and answer records nothing.

        Returns:
            ``{"session", "trial", "event", "recorded": bool (False for a repeated
            token), "kind", "open_trial": the next trial number, "trials_answered"}``.

        Raises:
            SessionNotFoundError: Unknown session, or a trial never proposed.
            SessionConflictError: A trial that is not the open one; a token used
                for another answer.
            InputDataError: A malformed answer, an answer kind the trial does not
                accept, an unknown parameter or a value outside the bounds.
        """
        ans = normalize_answer(answer)
        if not isinstance(token, str) or not 1 <= len(token) <= 200:
            raise InputDataError(f"token must be a string of 1..200 characters, got {token!r}")
        if isinstance(trial, bool) or not isinstance(trial, int):
            raise InputDataError(f"trial must be an int, got {trial!r}")
        with self._lock:
            s = self._get(session_id)
            self._ensure_open(s)

            def check(new: list[Event]) -> bool:
                self._catch_up(s, new)
                open_ = s.state.open
                current = s.state.next_trial
                if trial < 1 or trial > current:
                    raise SessionNotFoundError(
                        f"session {s.id} has no trial {trial}; the open trial is {current}"
                    )
                if open_ is None or open_.trial != trial:
                    raise SessionConflictError(
                        f"trial {trial} of session {s.id} is closed; the open trial is {current}"
                    )
                check_against_trial(s.config, open_, ans)
                return False

            event, written = self.store.append(
                s.id,
                event_type(ans["kind"]),
                trial,
                ans,
                token=token,
                check=check,
                after=s.state.last_event,
            )
            assert event is not None
            self._get(session_id)
            nxt = self._ensure_open(s)
            return {
                "session": s.id,
                "trial": trial,
                "event": event.id,
                "recorded": written,
                "kind": ans["kind"],
                "open_trial": nxt.trial,
                "trials_answered": s.state.trials_answered,
            }

    def undo(self, session_id: int, token: str | None = None) -> dict[str, Any]:
        """Undo the last active response; its trial is open again, with the same proposal.

        Args:
            session_id: The session.
            token: Optional client token (a double click undoes once).

        Returns:
            ``{"session", "event", "undone": event id of the response, "trial",
            "recorded", "open_trial"}``.

        Raises:
            SessionNotFoundError: If there is no such session.
            SessionConflictError: If there is nothing to undo, or the last answer
                changed meanwhile.
        """
        with self._lock:
            s = self._get(session_id)
            last = s.state.last_active()
            if last is None:
                raise SessionConflictError(f"session {s.id} has no answer to undo")

            def check(new: list[Event]) -> bool:
                self._catch_up(s, new)
                now = s.state.last_active()
                if now is None or now.event != last.event:
                    raise SessionConflictError(
                        f"the last answer of session {s.id} changed meanwhile; undo again"
                    )
                return False

            event, written = self.store.append(
                s.id,
                "undo",
                last.trial,
                {"target": last.event},
                token=token,
                check=check,
                after=s.state.last_event,
            )
            assert event is not None
            self._get(session_id)
            return {
                "session": s.id,
                "event": event.id,
                "undone": event.payload["target"],
                "trial": event.trial,
                "recorded": written,
                "open_trial": s.state.next_trial,
            }

    def restore(self, session_id: int, event_id: int, token: str | None = None) -> dict[str, Any]:
        """Restore an undone response.

        Args:
            session_id: The session.
            event_id: The event of the undone response (see :meth:`history`).
            token: Optional client token.

        Returns:
            ``{"session", "event", "restored": event_id, "recorded", "open_trial"}``.

        Raises:
            SessionNotFoundError: If the event is not a response of the session.
            SessionConflictError: If it is not undone, or its trial has another
                active response.
        """
        if isinstance(event_id, bool) or not isinstance(event_id, int):
            raise InputDataError(f"event must be an int, got {event_id!r}")
        with self._lock:
            s = self._get(session_id)

            def check(new: list[Event]) -> bool:
                self._catch_up(s, new)
                r = s.state.response(event_id)
                if r is None:
                    raise SessionNotFoundError(f"session {s.id} has no answer event {event_id}")
                if not r.undone:
                    raise SessionConflictError(f"answer event {event_id} is not undone")
                if any(o.trial == r.trial and not o.undone for o in s.state.responses):
                    raise SessionConflictError(
                        f"trial {r.trial} has another answer; undo it before restoring {event_id}"
                    )
                return False

            r0 = s.state.response(event_id)
            trial = r0.trial if r0 is not None else None
            event, written = self.store.append(
                s.id,
                "restore",
                trial,
                {"target": event_id},
                token=token,
                check=check,
                after=s.state.last_event,
            )
            self._get(session_id)
            assert event is not None
            nxt = self._ensure_open(s)
            return {
                "session": s.id,
                "event": event.id,
                "restored": event_id,
                "recorded": written,
                "open_trial": nxt.trial,
            }

    @contextlib.contextmanager
    def serving(self, session_id: int | None = None) -> Iterator[None]:
        """Hold the serve lease of ``session_id`` (None: the whole store) while inside.

        The lease is renewed in the background and given back on exit; a
        holder that died is taken over once its lease expires (at once on the
        same host).

        Args:
            session_id: The session served, or None for the store.

        Returns:
            A context manager.

        Raises:
            SessionConflictError: If another live process holds the lease.
        """
        key = 0 if session_id is None else int(self.store.session(session_id)["id"])
        owner = uuid.uuid4().hex
        self.store.acquire_lease(key, owner, _LEASE_TTL)
        stop = threading.Event()

        def renew() -> None:
            while not stop.wait(_LEASE_TTL / 3):
                with contextlib.suppress(Exception):
                    self.store.acquire_lease(key, owner, _LEASE_TTL)

        thread = threading.Thread(target=renew, daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join(timeout=5)
            self.store.release_lease(key, owner)

    def close(self) -> None:
        """Close the store connection."""
        self.store.close()

    def __enter__(self) -> SessionService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Retry(Exception):
    """The log moved on while a proposal was computed: compute it again."""
