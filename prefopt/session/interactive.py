r"""The interactive terminal loop of ``prefopt session run`` (rich).

Keys, one per line: ``a`` / ``b`` (preference), ``n`` (no preference), ``s``
(skip), ``i`` (invalid), ``c`` (coactive: then the parameter, ``+`` or ``-``,
and ``1`` a little or ``2`` a lot), ``u`` (undo), ``h`` (history), ``q``
(quit). Everything is recorded in the store as it is answered, so a session
quit or crashed is resumed by running the command again.
"""

from __future__ import annotations

import uuid
from typing import Any

from rich.console import Console

from prefopt.exceptions import PrefoptError

__all__ = ["interactive_loop"]

_KEYS: dict[str, dict[str, object]] = {
    "a": {"kind": "preference", "winner": 0},
    "b": {"kind": "preference", "winner": 1},
    "n": {"kind": "tie"},
    "s": {"kind": "skip"},
    "i": {"kind": "invalid"},
    "": {"kind": "continue"},
}


def interactive_loop(service: Any, session_id: int, console: Console) -> None:
    """Ask and record answers until ``q`` (or end of input)."""
    from prefopt.session.cli import render_trial

    while True:
        trial = service.open_trial(session_id)
        render_trial(trial)
        hint = "[a/b/n/s/i/c/u/h/q]" if trial["pairs"] else "[enter=continue/c/s/i/u/h/q]"
        try:
            key = console.input(f"answer {hint}: ").strip().lower()
        except EOFError:
            return
        try:
            if key == "q":
                return
            if key == "u":
                out = service.undo(session_id)
                console.print(f"undid trial {out['trial']}")
                continue
            if key == "h":
                for h in service.history(session_id):
                    flag = " (undone)" if h["undone"] else ""
                    console.print(f"{h['event']:>5} trial {h['trial']:>4}: {h['text']}{flag}")
                continue
            if key == "c":
                name = console.input("parameter: ").strip()
                sign = console.input("more (+) or less (-): ").strip()
                size = console.input("a little (1) or a lot (2): ").strip()
                answer: dict[str, Any] = {
                    "kind": "coactive",
                    "parameter": name,
                    "direction": "more" if sign == "+" else "less",
                    "size": "lot" if size == "2" else "little",
                }
            elif key in _KEYS:
                answer = dict(_KEYS[key])
            else:
                console.print(f"[yellow]unknown key {key!r}")
                continue
            out = service.answer(session_id, trial["trial"], answer, uuid.uuid4().hex)
            console.print(f"[green]recorded[/green] {out['kind']} (event {out['event']})")
        except PrefoptError as err:
            console.print(f"[red]{err}")
