r"""The JSON API under ``/api/``: the same calls serve the page's scripts and other programs.

Routes (``ID`` is a session id)::

    GET  /api/sessions                      every session of the store
    GET  /api/sessions/ID/status            trials_answered, open_trial, ...
    GET  /api/sessions/ID/trial             the open trial (proposed when there is none)
    POST /api/sessions/ID/answers           {"trial", "answer": {...}, "token"}
    POST /api/sessions/ID/undo              {"version"?, "token"?}: undo the last answer
    POST /api/sessions/ID/restore           {"event", "version"?, "token"?}: restore an answer
    GET  /api/sessions/ID/history           every answer, with time and undone flag
    GET  /api/sessions/ID/recommendation    posterior-mean argmax with its uncertainty
    GET  /api/sessions/ID/posterior         the posterior along each parameter

Every answer carries a client ``token``: the service records an answer once
per token, so a double click or a retried request records it once. Undo and
restore may carry a token too, and the history ``version`` the client saw: a
request whose version is stale (the history changed since) is refused with
409, so a double click on undo undoes one answer. Bodies must be JSON (``Content-Type:
application/json``); their envelope (trial, token, types) is checked here, and
the service checks the answer itself (open trial, kind, parameter names,
bounds) before it writes.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from prefopt.exceptions import InputDataError
from prefopt.session.errors import SessionConflictError, SessionNotFoundError

__all__ = ["AnswerRequest", "Gateway", "history_version", "router"]

T = TypeVar("T")


class Gateway:
    """The service of one store behind a lock (one request at a time touches the store)."""

    def __init__(self, service: Any, *, session_id: int | None = None) -> None:
        """Wrap ``service``.

        Args:
            service: A :class:`~prefopt.session.service.SessionService`.
            session_id: The only session the server serves (None: every one).
        """
        self.service = service
        self.session_id = session_id
        self._lock = threading.RLock()

    def call(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Call ``fn(*args, **kwargs)`` while holding the lock."""
        with self._lock:
            return fn(*args, **kwargs)

    def locked(self) -> threading.RLock:
        """The lock, for a sequence of calls that must not interleave with others."""
        return self._lock

    def session(self, raw: str) -> int:
        """The session id of a path, refusing any other than the one the server serves.

        A server started for one session serves that session only, so the serve
        lease it holds on it is the only way to answer it over HTTP.

        Raises:
            SessionNotFoundError: If ``raw`` is not a session id, or names another
                session than the one the server was started for.
        """
        sid = session_id(raw)
        if self.session_id is not None and sid != self.session_id:
            raise SessionNotFoundError(
                f"this server serves session {self.session_id} only, got session {sid}; "
                "serve the store without --session to reach every session"
            )
        return sid

    def sessions(self) -> list[dict[str, Any]]:
        """The sessions this server serves (every one of the store, or its own)."""
        with self._lock:
            rows: list[dict[str, Any]] = self.service.sessions()
        if self.session_id is not None:
            rows = [r for r in rows if r.get("session") == self.session_id]
        return rows


def history_version(history: list[dict[str, Any]]) -> str:
    """A short fingerprint of a session's answer history (changes with every answer/undo/restore).

    Args:
        history: The entries of ``SessionService.history`` (``event`` and ``undone`` are used).

    Returns:
        16 hexadecimal characters.
    """
    text = ";".join(f"{e.get('event')}:{int(bool(e.get('undone')))}" for e in history)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _json(data: Any) -> JSONResponse:
    """The service's JSON-ready answer as it is (no response-model validation on the way)."""
    return JSONResponse(data)


def session_id(raw: str) -> int:
    """Parse a session id from a path (a non-integer is an unknown session, 404).

    Raises:
        SessionNotFoundError: If ``raw`` is not a non-negative integer.
    """
    if not raw.isdigit() or len(raw) > 18:
        raise SessionNotFoundError(f"unknown session {raw!r}: session ids are integers")
    return int(raw)


async def gateway(request: Request) -> Gateway:
    """The app's gateway (a FastAPI dependency; async: no worker thread for a lookup)."""
    return request.app.state.gateway  # type: ignore[no-any-return]


async def json_body(request: Request) -> None:
    """Refuse a body that is not declared as JSON (415 through the app's handler).

    Requiring ``application/json`` also keeps other web sites from posting to the
    local server: a cross-origin JSON request needs a CORS preflight, which this
    server never grants.

    Raises:
        UnsupportedMediaType: If the ``Content-Type`` is not ``application/json``.
    """
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind != "application/json":
        raise UnsupportedMediaType(
            f"the body must be JSON with Content-Type application/json, got {kind or 'none'!r}"
        )


class UnsupportedMediaType(InputDataError):
    """A request body of another content type than JSON (HTTP 415)."""


_TOKEN = r"^[A-Za-z0-9_-]{8,128}$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class AnswerRequest(_Strict):
    """An answer to the open ``trial``, recorded once per client ``token``.

    ``answer`` is one of the shapes of :mod:`prefopt.session.service`; the
    service checks it (kind, keys, parameter names, bounds) before it writes.
    """

    trial: int = Field(ge=0)
    answer: dict[str, Any]
    token: str = Field(pattern=_TOKEN)


class UndoRequest(_Strict):
    """Undo the last answer; ``version``: the history version the client saw; ``token``:
    recorded once per token (a retried request undoes once)."""

    version: str | None = Field(default=None, max_length=64)
    token: str | None = Field(default=None, pattern=_TOKEN)


class RestoreRequest(_Strict):
    """Restore the undone answer recorded as ``event`` (``version``, ``token``: as for undo)."""

    event: int = Field(ge=0)
    version: str | None = Field(default=None, max_length=64)
    token: str | None = Field(default=None, pattern=_TOKEN)


def _check_version(gw: Gateway, sid: int, version: str | None) -> None:
    """Refuse a stale history version (caller holds the lock).

    Raises:
        SessionConflictError: If ``version`` is given and differs from the current one.
    """
    if version is None:
        return
    current = history_version(gw.service.history(sid))
    if version != current:
        raise SessionConflictError(
            f"the answer history of session {sid} changed since it was shown "
            f"(version {version!r}, now {current!r}): reload and try again"
        )


router = APIRouter(prefix="/api")
GatewayDep = Annotated[Gateway, Depends(gateway)]


@router.get("/sessions")
def list_sessions(gw: GatewayDep) -> JSONResponse:
    """Every session of the store."""
    return _json(gw.sessions())


@router.get("/sessions/{sid}/status")
def get_status(sid: str, gw: GatewayDep) -> JSONResponse:
    """The session's status (``trials_answered``, ``open_trial``, ...)."""
    return _json(gw.call(gw.service.status, gw.session(sid)))


@router.get("/sessions/{sid}/trial")
def get_trial(sid: str, gw: GatewayDep) -> JSONResponse:
    """The open trial."""
    return _json(gw.call(gw.service.open_trial, gw.session(sid)))


@router.post("/sessions/{sid}/answers", dependencies=[Depends(json_body)])
def post_answer(sid: str, body: AnswerRequest, gw: GatewayDep) -> JSONResponse:
    """Record an answer to the open trial (once per token)."""
    return _json(gw.call(gw.service.answer, gw.session(sid), body.trial, body.answer, body.token))


@router.post("/sessions/{sid}/undo", dependencies=[Depends(json_body)])
def post_undo(sid: str, body: UndoRequest, gw: GatewayDep) -> JSONResponse:
    """Undo the last answer that is not undone."""
    s = gw.session(sid)
    with gw.locked():
        _check_version(gw, s, body.version)
        return _json(gw.service.undo(s, token=body.token))


@router.post("/sessions/{sid}/restore", dependencies=[Depends(json_body)])
def post_restore(sid: str, body: RestoreRequest, gw: GatewayDep) -> JSONResponse:
    """Restore an undone answer."""
    s = gw.session(sid)
    with gw.locked():
        _check_version(gw, s, body.version)
        return _json(gw.service.restore(s, body.event, token=body.token))


@router.get("/sessions/{sid}/history")
def get_history(sid: str, gw: GatewayDep) -> JSONResponse:
    """Every answer with its time and undone flag, and the history version."""
    s = gw.session(sid)
    history = gw.call(gw.service.history, s)
    return _json({"session": s, "version": history_version(history), "answers": history})


@router.get("/sessions/{sid}/recommendation")
def get_recommendation(sid: str, gw: GatewayDep) -> JSONResponse:
    """The posterior-mean argmax with its uncertainty."""
    return _json(gw.call(gw.service.recommendation, gw.session(sid)))


@router.get("/sessions/{sid}/posterior")
def get_posterior(sid: str, gw: GatewayDep) -> JSONResponse:
    """The posterior mean and std along each parameter through the recommendation."""
    return _json(gw.call(gw.service.posterior_slices, gw.session(sid)))
