r"""The state of a session as a pure function of its event log.

:func:`fold` walks the events in order and returns what every front end needs:
the proposals, every response (answer, skip, invalid) with its undone flag, the
open trial, and the active responses the model is fitted on.

Semantics:

- a ``proposal`` of trial ``t`` opens ``t``; a response to ``t`` closes it;
- ``undo`` (of the last active response) re-opens that response's trial with
  the proposal that was answered; a proposal of a later trial that was open
  is dropped;
- ``restore`` makes an undone response active again; if its trial is the
  open one, it closes it;
- when no trial is open, the next trial is one more than the highest trial
  with an active response.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from prefopt.session.errors import StoreError
from prefopt.session.store import Event

__all__ = ["RESPONSE_TYPES", "LogState", "Proposal", "Response", "fold"]

#: Event types that close a trial.
RESPONSE_TYPES = ("answer", "skip", "invalid")


@dataclass(frozen=True)
class Proposal:
    """A proposed trial: ``items`` (normalized) and the question about them.

    Attributes:
        event: Id of the proposal event.
        trial: Trial number.
        items: `k x d` normalized actions as nested lists: the ``num_new`` new
            actions, then the buffered ones they are compared with.
        pairs: The question: ``[[i, j]]`` indices into ``items`` (``[]``: none).
        num_new: How many of ``items`` are executed in this trial.
        seed: Seed of the generator the proposal was drawn with.
    """

    event: int
    trial: int
    items: list[list[float]]
    pairs: list[list[int]]
    num_new: int
    seed: int

    @classmethod
    def from_event(cls, event: Event) -> Proposal:
        """Read a ``proposal`` event."""
        p = event.payload
        assert event.trial is not None
        return cls(event.id, event.trial, p["items"], p["pairs"], p["num_new"], p["seed"])


@dataclass
class Response:
    """A response (``answer``, ``skip`` or ``invalid`` event) to a proposal."""

    event: int
    trial: int
    kind: str
    answer: dict[str, Any]
    time: float
    token: str | None
    proposal: Proposal
    undone: bool = False
    undo_event: int | None = None


@dataclass
class LogState:
    """What :func:`fold` returns.

    Attributes:
        responses: Every response, in log order.
        open: The open proposal (None when a new one is due).
        proposals: The latest proposal of each trial number.
        last_event: Id of the last event folded (0 if none).
    """

    responses: list[Response] = field(default_factory=list)
    open: Proposal | None = None
    proposals: dict[int, Proposal] = field(default_factory=dict)
    last_event: int = 0
    _active: list[Response] | None = field(default=None, repr=False)
    _by_event: dict[int, Response] = field(default_factory=dict, repr=False)
    _answered: int | None = field(default=None, repr=False)

    @property
    def active(self) -> list[Response]:
        """Responses not undone, ordered by trial (then by event)."""
        if self._active is None:
            live = (r for r in self.responses if not r.undone)
            self._active = sorted(live, key=lambda r: (r.trial, r.event))
        return self._active

    @property
    def next_trial(self) -> int:
        """The open trial's number, or the number of the trial due next."""
        if self.open is not None:
            return self.open.trial
        return 1 + max((r.trial for r in self.responses if not r.undone), default=0)

    @property
    def trials_answered(self) -> int:
        """Active responses that are answers (not skip, invalid or continue)."""
        if self._answered is None:
            skipped = ("skip", "invalid", "continue")
            self._answered = sum(1 for r in self.active if r.kind not in skipped)
        return self._answered

    def response(self, event_id: int) -> Response | None:
        """The response recorded by event ``event_id`` (None if there is none)."""
        return self._by_event.get(event_id)

    def last_active(self) -> Response | None:
        """The response that ``undo`` removes: the active one of the highest trial."""
        active = self.active
        return active[-1] if active else None


def fold(events: Iterable[Event], state: LogState | None = None) -> LogState:
    """Fold events (in log order) into a :class:`LogState` (continuing ``state``).

    Args:
        events: Events of one session, in log order.
        state: A state to continue (None: a new one).

    Returns:
        The state after the events.

    Raises:
        StoreError: On a log no session can have written (a response to a trial
            that is not open, an undo or restore of no response).
    """
    state = state or LogState()
    for e in events:
        state.last_event = e.id
        state._active, state._answered = None, None
        if e.type == "proposal":
            prop = Proposal.from_event(e)
            state.proposals[prop.trial] = prop
            state.open = prop
        elif e.type in RESPONSE_TYPES:
            if state.open is None or e.trial != state.open.trial:
                open_trial = None if state.open is None else state.open.trial
                raise StoreError(
                    f"corrupt log: event {e.id} answers trial {e.trial}, but the open trial "
                    f"is {open_trial}"
                )
            prop = state.open
            kind = e.payload.get("kind", e.type)
            response = Response(e.id, e.trial, kind, e.payload, e.time, e.token, prop)
            state.responses.append(response)
            state._by_event[e.id] = response
            state.open = None
        elif e.type == "undo":
            target = _target(state, e)
            target.undone, target.undo_event = True, e.id
            state.open = target.proposal
            state.proposals[target.trial] = target.proposal
        elif e.type == "restore":
            target = _target(state, e)
            target.undone, target.undo_event = False, None
            if state.open is not None and state.open.trial == target.trial:
                state.open = None
    return state


def _target(state: LogState, e: Event) -> Response:
    target = state.response(int(e.payload.get("target", -1)))
    if target is None:
        raise StoreError(f"corrupt log: event {e.id} ({e.type}) names no response")
    return target
