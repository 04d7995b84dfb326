r"""Server-rendered pages: the session picker, the session page and its refreshable panel.

The session page is rendered entirely on the server from the service's
answers (trial, gaits, history, recommendation, posterior plots); its script
only posts answers to the JSON API and swaps in a freshly rendered panel, so a
reload always shows exactly what the store holds.
"""

from __future__ import annotations

import datetime as dt
import math
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response
from fastapi.templating import Jinja2Templates

from prefopt.session.web.api import Gateway, history_version
from prefopt.session.web.plots import slice_svg

__all__ = [
    "HISTORY_SHOWN",
    "add_filters",
    "describe_answer",
    "page_context",
    "pages",
    "posterior_plots",
]

pages = APIRouter(include_in_schema=False)

#: Answers listed on the page, newest first (the API's history has all of them).
HISTORY_SHOWN = 25


def _number(value: Any) -> str:
    """A parameter value for display (at most 4 significant digits)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return str(value)
    return f"{value:.4g}"


def _clock(value: Any, fmt: str = "%H:%M:%S") -> str:
    """A time (ISO text or seconds since the epoch) in UTC, as ``HH:MM:SS`` by default."""
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int | float):
        return dt.datetime.fromtimestamp(value, tz=dt.UTC).strftime(fmt)
    if isinstance(value, str):
        try:
            return dt.datetime.fromisoformat(value).strftime(fmt)
        except ValueError:
            return value
    return ""


def describe_answer(answer: dict[str, Any], labels: tuple[str, str] = ("A", "B")) -> str:
    """A short human description of an answer dict (as the service stores it).

    Args:
        answer: ``{"kind": ..., ...}`` as accepted by ``SessionService.answer``.
        labels: The names of the pair's two gaits.

    Returns:
        E.g. ``"A better"``, ``"no preference"``, ``"more step_length (a lot)"``.
    """
    kind = answer.get("kind")
    if kind == "preference":
        winner = answer.get("winner")
        return f"{labels[winner]} better" if winner in (0, 1) else "preference"
    if kind == "tie":
        return "no preference"
    if kind == "coactive" and "value" in answer:
        return f"{answer.get('parameter', '?')} = {_number(answer['value'])}"
    if kind == "coactive":
        size = "a lot" if answer.get("size") == "lot" else "a little"
        return f"{answer.get('direction', '?')} {answer.get('parameter', '?')} ({size})"
    if kind == "continue":
        return "walked"
    return str(kind)


def add_filters(templates: Jinja2Templates) -> None:
    """Register the page's Jinja2 filters (``number``, ``clock``, ``answer``)."""
    templates.env.filters["number"] = _number
    templates.env.filters["clock"] = _clock
    templates.env.filters["answer"] = describe_answer


def _gaits(trial: dict[str, Any]) -> list[dict[str, Any]]:
    """The gaits to show side by side: label, values, position in the pair, and whether new.

    With a pair, its two actions in pair order (labelled A and B); without one
    (nothing to compare yet), the new actions alone.
    """
    actions = trial.get("actions", [])
    pairs = trial.get("pairs") or []
    num_new = max(1, int(trial.get("num_new", 1)))
    if pairs:
        labels = trial.get("labels") or ["A", "B"]
        return [
            {"label": label, "values": actions[i], "new": i < num_new, "position": pos}
            for pos, (label, i) in enumerate(zip(labels, pairs[0]))
        ]
    return [
        {"label": "to walk", "values": a, "new": True, "position": i}
        for i, a in enumerate(actions[:num_new])
    ]


def _coactive_limits(trial: dict[str, Any]) -> dict[str, dict[str, bool]]:
    """Per parameter, whether the new action can move ``more`` / ``less`` on its grid.

    A suggestion past a bound is refused by the service; the page disables its
    button instead of offering it.
    """
    actions = trial.get("actions") or [{}]
    out = {}
    for p in trial.get("parameters", []):
        value = actions[0].get(p["name"])
        lower, upper, step = float(p["lower"]), float(p["upper"]), float(p["step"])
        top = lower + math.floor((upper - lower) / step + 1e-6) * step
        tol = 1e-9 * max(1.0, abs(upper - lower))
        ok = isinstance(value, int | float)
        out[p["name"]] = {
            "more": ok and float(value) < top - tol,
            "less": ok and float(value) > lower + tol,
        }
    return out


def page_context(gw: Gateway, sid: int, *, with_plots: bool = True) -> dict[str, Any]:
    """Everything the session page shows, read from the service in one locked sequence.

    Args:
        gw: The app's gateway.
        sid: The session id.
        with_plots: Compute the posterior plots (False: the page's script fetches
            them after showing the next trial, which then appears sooner).

    Returns:
        The template context: ``session, status, trial, answers, gaits, parameters,
        coactive, history (newest first), history_hidden, labels, version,
        can_undo, recommendation, plots (None without), sessions``.

    Raises:
        SessionNotFoundError: If the session does not exist.
    """
    with gw.locked():
        svc = gw.service
        trial = svc.open_trial(sid)  # first: it may propose the next trial
        status = svc.status(sid)
        history = svc.history(sid)
        recommendation = trial.get("recommendation") or svc.recommendation(sid)
        sessions = gw.sessions()
    plots = posterior_plots(gw, sid) if with_plots else None
    active = [e for e in history if not e.get("undone")]
    labels = tuple(trial.get("labels") or ("A", "B"))
    return {
        "session": sid,
        "status": status,
        "trial": trial,
        "answers": set(trial.get("answers", [])),
        "gaits": _gaits(trial),
        "parameters": trial.get("parameters", []),
        "coactive": _coactive_limits(trial),
        "history": list(reversed(history[-HISTORY_SHOWN:])),
        "history_hidden": max(0, len(history) - HISTORY_SHOWN),
        "labels": labels,
        "version": history_version(history),
        "can_undo": bool(active),
        "recommendation": recommendation,
        "plots": plots,
        "sessions": sessions,
    }


def posterior_plots(gw: Gateway, sid: int) -> list[Any]:
    """The SVG plots of the posterior along each parameter, through the recommendation."""
    slices = gw.call(gw.service.posterior_slices, sid).get("slices", [])
    return [
        slice_svg(s["name"], s["x"], s["mean"], s["std"], at=s.get("at"), unit=s.get("unit", ""))
        for s in slices
    ]


@pages.get("/")
def root(request: Request) -> Response:
    """The session the server was started for, or the picker."""
    gw: Gateway = request.app.state.gateway
    if gw.session_id is not None:
        return RedirectResponse(f"/sessions/{gw.session_id}", status_code=303)
    return picker(request)


@pages.get("/sessions")
def picker(request: Request) -> Response:
    """Every subject and session of the store, newest first."""
    gw: Gateway = request.app.state.gateway
    sessions = gw.sessions()
    subjects: dict[str, list[dict[str, Any]]] = {}
    for s in sorted(sessions, key=lambda s: s["session"], reverse=True):
        subjects.setdefault(str(s.get("subject", "")), []).append(s)
    templates: Jinja2Templates = request.app.state.templates
    return templates.TemplateResponse(
        request, "picker.html", {"subjects": dict(sorted(subjects.items()))}
    )


@pages.get("/sessions/{sid}")
def session_page(sid: str, request: Request) -> Response:
    """The full session page."""
    gw: Gateway = request.app.state.gateway
    context = page_context(gw, gw.session(sid))
    templates: Jinja2Templates = request.app.state.templates
    return templates.TemplateResponse(request, "session.html", context)


@pages.get("/sessions/{sid}/panel")
def session_panel(sid: str, request: Request) -> Response:
    """The page's panel alone, without its plots (the script swaps it in after each action)."""
    gw: Gateway = request.app.state.gateway
    context = page_context(gw, gw.session(sid), with_plots=False)
    templates: Jinja2Templates = request.app.state.templates
    return templates.TemplateResponse(request, "_panel.html", context)


@pages.get("/sessions/{sid}/plots")
def session_plots(sid: str, request: Request) -> Response:
    """The posterior plots alone (the script fetches them after swapping in the panel)."""
    gw: Gateway = request.app.state.gateway
    plots = posterior_plots(gw, gw.session(sid))
    templates: Jinja2Templates = request.app.state.templates
    return templates.TemplateResponse(request, "_plots.html", {"plots": plots})
