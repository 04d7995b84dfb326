r"""Validation and wording of answers, against a config and an open trial.

An answer is a small JSON object (see :mod:`prefopt.session.service`);
:func:`normalize_answer` checks its shape before the store is touched and
:func:`check_against_trial` checks it against the open proposal inside the
store's transaction. :func:`describe` words a response for history and export.
"""

from __future__ import annotations

import json
from typing import Any

from prefopt.exceptions import InputDataError
from prefopt.session.chain import coactive_target
from prefopt.session.config import ANSWER_KINDS, SessionConfig
from prefopt.session.log import Proposal
from prefopt.validation import check_number

__all__ = ["allowed_answers", "check_against_trial", "describe", "event_type", "normalize_answer"]

_KEYS = {
    "preference": {"kind", "winner"},
    "tie": {"kind"},
    "skip": {"kind", "reason"},
    "invalid": {"kind", "reason"},
    "continue": {"kind"},
    "coactive": {"kind", "parameter", "direction", "size", "value", "item"},
}


def event_type(kind: str) -> str:
    """The event type recording an answer of ``kind`` (``skip``, ``invalid`` or ``answer``)."""
    return kind if kind in ("skip", "invalid") else "answer"


def allowed_answers(config: SessionConfig, proposal: Proposal) -> list[str]:
    """Answer kinds the open trial accepts: with a question, the config's; without, no
    preference or tie but ``continue``."""
    if proposal.pairs:
        return [k for k in config.answers if k != "continue"]
    kinds = [k for k in config.answers if k in ("coactive", "skip", "invalid")]
    return ["continue", *kinds]


def normalize_answer(answer: object) -> dict[str, Any]:
    """Check an answer's shape; returns it as canonical JSON-ready data.

    Raises:
        InputDataError: On a non-dict, an unknown kind, unknown keys or bad values.
    """
    if not isinstance(answer, dict):
        raise InputDataError(f"an answer must be a JSON object, got {type(answer).__name__}")
    kind = answer.get("kind")
    if kind not in ANSWER_KINDS:
        raise InputDataError(f"answer 'kind' must be one of {list(ANSWER_KINDS)}, got {kind!r}")
    extra = sorted(set(answer) - _KEYS[kind])
    if extra:
        raise InputDataError(
            f"unknown keys {extra} in a {kind!r} answer; expected some of {sorted(_KEYS[kind])}"
        )
    if kind == "preference":
        winner = answer.get("winner")
        if isinstance(winner, bool) or not isinstance(winner, int) or winner not in (0, 1):
            raise InputDataError(f"a preference needs 'winner' 0 (A) or 1 (B), got {winner!r}")
    if kind == "coactive":
        if "value" in answer and ("direction" in answer or "size" in answer):
            raise InputDataError("a coactive answer gives either 'value' or 'direction'/'size'")
        item = answer.get("item", 0)
        if isinstance(item, bool) or not isinstance(item, int) or item < 0:
            raise InputDataError(f"coactive 'item' must be an int >= 0, got {item!r}")
        value = answer.get("value")
        if value is not None:
            if not isinstance(value, int | float):  # (what JSON gives)
                raise InputDataError(f"coactive 'value' must be a finite number, got {value!r}")
            check_number(value, "coactive 'value'")
    for key in ("reason",):
        if key in answer and (not isinstance(answer[key], str) or len(answer[key]) > 500):
            raise InputDataError(f"'{key}' must be a string of at most 500 characters")
    out: dict[str, Any] = json.loads(json.dumps(answer, sort_keys=True))
    return out


def check_against_trial(config: SessionConfig, proposal: Proposal, answer: dict[str, Any]) -> None:
    """Check an answer against the open proposal.

    Raises:
        InputDataError: If the trial does not accept this kind, or a coactive
            suggestion names an unknown parameter, leaves the bounds or the item
            does not exist.
    """
    kind = answer["kind"]
    allowed = allowed_answers(config, proposal)
    if kind not in allowed:
        why = " (this trial asks no question)" if not proposal.pairs else ""
        raise InputDataError(
            f"trial {proposal.trial} does not accept a {kind!r} answer{why}; allowed: {allowed}"
        )
    if kind == "coactive":
        item = int(answer.get("item", 0))
        if item >= proposal.num_new:
            raise InputDataError(
                f"coactive 'item' must name a new action of the trial (0..{proposal.num_new - 1}), "
                f"got {item}"
            )
        coactive_target(config, proposal.items[item], answer)


def describe(kind: str, answer: dict[str, Any]) -> str:
    """A short wording: ``A``, ``B``, ``no preference``, ``more step_length (little)``, ..."""
    if kind == "preference":
        return "A" if int(answer["winner"]) == 0 else "B"
    if kind == "tie":
        return "no preference"
    if kind == "coactive":
        if "value" in answer:
            return f"{answer['parameter']} = {answer['value']}"
        return f"{answer.get('direction')} {answer['parameter']} ({answer.get('size', 'little')})"
    return kind
