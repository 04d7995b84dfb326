"""Folding the event log: open trials, undo and restore, corrupt logs."""

from __future__ import annotations

import pytest

from prefopt.session.errors import StoreError
from prefopt.session.log import fold
from prefopt.session.store import Event


def _prop(i: int, trial: int) -> Event:
    payload = {"items": [[0.1 * trial]], "pairs": [], "num_new": 1, "seed": trial}
    return Event(i, 1, trial, "proposal", payload, float(i))


def _ans(i: int, trial: int, kind: str = "tie") -> Event:
    return Event(i, 1, trial, "answer", {"kind": kind}, float(i), f"t{i}")


def test_undo_reopens_and_restore_closes_the_trial():
    events = [_prop(1, 1), _ans(2, 1), _prop(3, 2), _ans(4, 2), _prop(5, 3)]
    state = fold(events)
    assert state.open is not None and state.open.trial == 3 and state.trials_answered == 2
    state = fold([Event(6, 1, 2, "undo", {"target": 4}, 6.0)], state)
    assert state.open is not None and state.open.event == 3  # the answered proposal again
    assert [r.undone for r in state.responses] == [False, True] and state.trials_answered == 1
    state = fold([Event(7, 1, 2, "restore", {"target": 4}, 7.0)], state)
    assert state.open is None and state.next_trial == 3 and state.trials_answered == 2


def test_skips_and_continues_are_not_answered_trials():
    events = [
        _prop(1, 1),
        _ans(2, 1, "continue"),
        _prop(3, 2),
        Event(4, 1, 2, "skip", {"kind": "skip"}, 4.0),
    ]
    state = fold(events)
    assert state.trials_answered == 0 and len(state.active) == 2 and state.next_trial == 3


@pytest.mark.parametrize(
    "events",
    [
        [_ans(1, 1)],  # an answer without a proposal
        [_prop(1, 1), _ans(2, 2)],  # an answer to a trial that is not open
        [_prop(1, 1), Event(2, 1, 1, "undo", {"target": 99}, 2.0)],
    ],
)
def test_corrupt_logs_raise_store_error(events):
    with pytest.raises(StoreError, match="corrupt log"):
        fold(events)
