r"""The ``prefopt session`` commands: new, next, answer, skip, undo, restore, status,
history, export, run (interactive), autopilot, serve.

Every command opens the store through :class:`~prefopt.session.service.SessionService`
(the one code path of every front end). An error is printed with its message
and exits with status 2, leaving the store unchanged; ``--json`` prints
machine-readable output for scripts.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.table import Table

session_app = typer.Typer(
    help="Live sessions with a person: a durable store, answers, undo, export.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()
err_console = Console(stderr=True)

STORE = typer.Option(..., "--store", help="The session store (SQLite file).")
SESSION = typer.Option(..., "--session", help="Session id.")
JSON = typer.Option(False, "--json", help="Print JSON.")
CONTROLLER = typer.Option(
    None, "--controller-dir", help="Write each trial's action as JSON into this folder."
)


def _require_store(store: Path) -> None:
    """Exit with status 2 and a message when ``store`` does not exist."""
    if not Path(store).exists():
        err_console.print(
            f"[red]error:[/red] no session store at {str(store)!r}; create one with "
            f"'prefopt session new CONFIG --store {store} --subject NAME'",
            highlight=False,
        )
        raise typer.Exit(2)


@contextmanager
def _service(
    store: Path, controller_dir: Path | None = None, *, create: bool = False
) -> Iterator[Any]:
    """Open the service; a PrefoptError becomes a message and exit status 2.

    Only ``new`` (``create=True``) makes a missing store: for every other
    command a mistyped ``--store`` is an error, not a new empty file.
    """
    import os

    from prefopt.exceptions import PrefoptError

    if not create:
        _require_store(store)
    if "OMP_NUM_THREADS" not in os.environ:
        import torch

        torch.set_num_threads(1)
    try:
        from prefopt.session.service import SessionService

        svc = SessionService(store, controller_dir=controller_dir)
    except PrefoptError as err:
        err_console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from err
    try:
        yield svc
    except PrefoptError as err:
        err_console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from err
    finally:
        svc.close()


def _emit(data: Any, as_json: bool, render: Callable[[Any], None] | None = None) -> None:
    if as_json:
        print(json.dumps(data, default=str))
    elif render is not None:
        render(data)
    else:
        console.print(data)


def render_trial(t: dict[str, Any]) -> None:
    """Print a trial (``SessionService.open_trial``) as a table: each parameter with its
    unit, one column per action shown, then the recommendation and the answers allowed.

    Args:
        t: The open trial.
    """
    table = Table(title=f"session {t['session']} ({t['subject']}) · trial {t['trial']}")
    table.add_column("parameter")
    labels = t["labels"] or ["new"]
    order = [t["pairs"][0][0], t["pairs"][0][1]] if t["pairs"] else [0]
    for label in labels:
        table.add_column(label, justify="right")
    for p in t["parameters"]:
        unit = f" [{p['unit']}]" if p["unit"] else ""
        table.add_row(p["name"] + unit, *(f"{t['actions'][i][p['name']]:.6g}" for i in order))
    console.print(table)
    rec = t["recommendation"]
    best = ", ".join(f"{k}={v:.6g}" for k, v in rec["action"].items())
    console.print(f"recommendation: {best} (mean {rec['mean']:.4g} ± {rec['std']:.3g})")
    console.print(f"answers: {', '.join(t['answers'])}")


def parse_choice(choice: str) -> dict[str, Any]:
    """An answer from its command-line spelling.

    ``A``/``B``, ``tie`` (or ``none``: no preference), ``skip``, ``invalid``,
    ``continue``, ``more:PARAM[:lot]``, ``less:PARAM[:lot]``, ``PARAM=VALUE``, or
    a JSON object.

    Raises:
        InputDataError: On anything else.
    """
    from prefopt.exceptions import InputDataError

    c = choice.strip()
    low = c.lower()
    if c.startswith("{"):
        try:
            out = json.loads(c)
        except json.JSONDecodeError as err:
            raise InputDataError(f"malformed JSON answer {c!r}: {err}") from err
        return out if isinstance(out, dict) else {"kind": out}
    if low in ("a", "b"):
        return {"kind": "preference", "winner": 0 if low == "a" else 1}
    if low in ("tie", "none", "no-preference"):
        return {"kind": "tie"}
    if low in ("skip", "invalid", "continue"):
        return {"kind": low}
    parts = c.split(":")
    if parts[0].lower() in ("more", "less") and len(parts) in (2, 3):
        size = parts[2].lower() if len(parts) == 3 else "little"
        return {
            "kind": "coactive",
            "parameter": parts[1],
            "direction": parts[0].lower(),
            "size": size,
        }
    if "=" in c:
        name, _, value = c.partition("=")
        try:
            number = float(value)
        except ValueError:
            raise InputDataError(f"PARAM=VALUE needs a number, got {value!r}") from None
        return {"kind": "coactive", "parameter": name.strip(), "value": number}
    raise InputDataError(
        f"unknown answer {choice!r}; expected A, B, tie, skip, invalid, continue, "
        "more:PARAM[:lot], less:PARAM[:lot], PARAM=VALUE or a JSON object"
    )


@session_app.command()
def new(
    config: str = typer.Argument(..., help="A TOML file or a shipped name (exo-gait, cospar-2d)."),
    store: Path = STORE,
    subject: str = typer.Option(..., "--subject", help="Subject name, e.g. S01."),
    controller_dir: Path = CONTROLLER,
    as_json: bool = JSON,
) -> None:
    """Create a session and print its id."""
    with _service(store, controller_dir, create=True) as svc:
        out = svc.new_session(config, subject)
    _emit(out, as_json, lambda o: console.print(f"session {o['session']}"))


@session_app.command("next")
def next_(
    store: Path = STORE,
    session: int = SESSION,
    controller_dir: Path = CONTROLLER,
    as_json: bool = JSON,
) -> None:
    """Show the open trial (proposed when due; written for the controller)."""
    with _service(store, controller_dir) as svc:
        _emit(svc.open_trial(session), as_json, render_trial)


@session_app.command()
def answer(
    choice: str = typer.Argument(
        ...,
        help="A, B, tie, skip, invalid, continue, more:PARAM[:lot], "
        "less:PARAM[:lot], PARAM=VALUE or JSON.",
    ),
    store: Path = STORE,
    session: int = SESSION,
    trial: int = typer.Option(None, "--trial", help="Trial answered (default: the open one)."),
    token: str = typer.Option(None, "--token", help="Client token (retries record once)."),
    controller_dir: Path = CONTROLLER,
    as_json: bool = JSON,
) -> None:
    """Record an answer to the open trial."""
    with _service(store, controller_dir) as svc:
        ans = parse_choice(choice)
        t = svc.open_trial(session)["trial"] if trial is None else trial
        out = svc.answer(session, t, ans, token or uuid.uuid4().hex)
        if controller_dir is not None:
            svc.open_trial(session)
    _emit(
        out,
        as_json,
        lambda o: console.print(
            f"recorded {o['kind']} for trial {o['trial']} (event {o['event']}); "
            f"open trial {o['open_trial']}"
        ),
    )


@session_app.command()
def skip(
    store: Path = STORE,
    session: int = SESSION,
    trial: int = typer.Option(None, "--trial", help="Trial skipped (default: the open one)."),
    invalid: bool = typer.Option(False, "--invalid", help="Mark invalid instead of skipped."),
    as_json: bool = JSON,
) -> None:
    """Skip the open trial (recorded, not modelled)."""
    with _service(store) as svc:
        t = svc.open_trial(session)["trial"] if trial is None else trial
        out = svc.answer(session, t, {"kind": "invalid" if invalid else "skip"}, uuid.uuid4().hex)
    _emit(out, as_json)


@session_app.command()
def undo(store: Path = STORE, session: int = SESSION, as_json: bool = JSON) -> None:
    """Undo the last answer (its trial is open again)."""
    with _service(store) as svc:
        out = svc.undo(session)
    _emit(
        out,
        as_json,
        lambda o: console.print(
            f"undid event {o['undone']} (trial {o['trial']}); open trial {o['open_trial']}"
        ),
    )


@session_app.command()
def restore(
    event: int = typer.Argument(..., help="Event id of an undone answer (see history)."),
    store: Path = STORE,
    session: int = SESSION,
    as_json: bool = JSON,
) -> None:
    """Restore an undone answer."""
    with _service(store) as svc:
        out = svc.restore(session, event)
    _emit(out, as_json)


@session_app.command()
def status(store: Path = STORE, session: int = SESSION, as_json: bool = JSON) -> None:
    """Answered trials, the open trial and counts."""
    with _service(store) as svc:
        _emit(svc.status(session), as_json)


@session_app.command()
def sessions(store: Path = STORE, as_json: bool = JSON) -> None:
    """Every session of the store."""
    with _service(store) as svc:
        _emit(svc.sessions(), as_json)


@session_app.command()
def history(store: Path = STORE, session: int = SESSION, as_json: bool = JSON) -> None:
    """Every answer with its time and undone flag."""

    def render(rows: list[dict[str, Any]]) -> None:
        import datetime as dt

        table = Table(title=f"session {session}")
        for col in ("event", "trial", "time", "answer", "undone"):
            table.add_column(col)
        for r in rows:
            when = dt.datetime.fromtimestamp(r["time"]).strftime("%H:%M:%S")
            table.add_row(
                str(r["event"]), str(r["trial"]), when, r["text"], "undone" if r["undone"] else ""
            )
        console.print(table)

    with _service(store) as svc:
        _emit(svc.history(session), as_json, render)


@session_app.command()
def export(
    store: Path = STORE,
    out: Path = typer.Option(..., "--out", help="CSV file to write."),
    session: int = typer.Option(None, "--session", help="One session (default: all)."),
    root: Path = typer.Option(None, "--root", help="Refuse --out outside this folder."),
    as_json: bool = JSON,
) -> None:
    """Tidy CSV: subject, session, trial, time, parameters, answer, kind, undone."""
    with _service(store) as svc:
        from prefopt.exceptions import InputDataError
        from prefopt.session.controller import inside

        target = inside(root, out) if root is not None else out
        if target.suffix.lower() != ".csv":
            raise InputDataError(f"--out must be a .csv file, got {str(out)!r}")
        if not target.parent.is_dir():
            raise InputDataError(f"the folder of --out {str(out)!r} does not exist")
        frame = svc.export_frame(session)
        frame.to_csv(target, index=False)
    out_info = {"rows": len(frame), "out": str(target)}
    _emit(out_info, as_json, lambda o: console.print(f"wrote {o['rows']} rows to {o['out']}"))


@session_app.command()
def autopilot(
    store: Path = STORE,
    session: int = SESSION,
    trials: int = typer.Option(..., "--trials", help="Answered trials to reach."),
    subject: str = typer.Option(..., "--subject", help="exo:SEED or cospar-2d:FUNCTION."),
    controller_dir: Path = CONTROLLER,
    as_json: bool = JSON,
) -> None:
    """Answer with a simulated subject until the session has N answered trials."""
    from prefopt.session.autopilot import run_autopilot

    def ack(a: dict[str, Any]) -> None:
        if as_json:
            print(
                json.dumps(
                    {
                        "ack": a["event"],
                        "trial": a["trial"],
                        "token": a["token"],
                        "kind": a["kind"],
                        "recorded": a["recorded"],
                    }
                ),
                flush=True,
            )

    with _service(store, controller_dir) as svc:
        final = run_autopilot(svc, session, subject, trials, on_ack=ack)
    _emit({"done": final}, as_json, lambda o: console.print(o["done"]))


@session_app.command()
def run(
    store: Path = STORE,
    session: int = SESSION,
    controller_dir: Path = CONTROLLER,
) -> None:
    """Interactive loop: a / b / n (no preference) / s (skip) / i (invalid) / u (undo) /
    c (coactive) / h (history) / q (quit). Resumable: the store holds everything."""
    from prefopt.session.interactive import interactive_loop

    with _service(store, controller_dir) as svc:
        interactive_loop(svc, session, console)


@session_app.command()
def serve(
    store: Path = STORE,
    session: int = typer.Option(
        None, "--session", help="Serve this session only (default: every one, with the picker)."
    ),
    host: str = typer.Option("127.0.0.1", "--host", help="Bind address."),
    port: int = typer.Option(8000, "--port", help="Port."),
    controller_dir: Path = CONTROLLER,
) -> None:
    """Serve the session page on http://HOST:PORT (a token is printed off loopback)."""
    from prefopt.exceptions import PrefoptError
    from prefopt.session.web.server import serve as serve_page  # FastAPI only when serving

    _require_store(store)
    try:
        serve_page(
            store,
            host=host,
            port=port,
            session_id=session,
            controller_dir=controller_dir,
            echo=typer.echo,
        )
    except (PrefoptError, OSError) as err:
        err_console.print(f"[red]error:[/red] {err}", markup=True, highlight=False)
        raise typer.Exit(2) from err
