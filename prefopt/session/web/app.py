r"""The session page's FastAPI application: :func:`create_app`.

The app serves server-rendered pages (Jinja2 templates, a small plain script,
no front-end build step and no network access at run time) and the JSON API of
:mod:`prefopt.session.web.api`. Every request goes through the guards of
:mod:`prefopt.session.web.guards`: a body size limit (413), an access token
when the server is exposed beyond the loopback interface (401), and otherwise
a check of the ``Host`` header (400).

Errors map to statuses with a JSON body ``{"error", "message", "status"}`` on
the API (an HTML page elsewhere):

- 404: an unknown session, trial or event;
- 409: an answer to a closed trial, a token reused for another answer, an
  undo of a history that changed since it was shown, nothing to undo;
- 422: a bad answer, an unknown parameter, a value outside the bounds, a
  request envelope of the wrong shape;
- 400: malformed JSON; 415: a body that is not JSON; 413: an oversized body.

A refused request never changes the store: the envelope is checked before the
service is called, and the service checks the answer before it writes.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from importlib import resources
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.exceptions import HTTPException as StarletteHTTPException

from prefopt.exceptions import InputDataError, PrefoptError, UnsupportedError
from prefopt.session.errors import SessionConflictError, SessionNotFoundError, StoreError
from prefopt.session.web.api import Gateway, UnsupportedMediaType, router
from prefopt.session.web.guards import AccessTokenGuard, BodySizeLimit, HostGuard
from prefopt.session.web.pages import add_filters, pages

__all__ = ["DEFAULT_MAX_BODY_BYTES", "create_app", "status_for"]

#: Largest request body accepted (an answer is a few hundred bytes).
DEFAULT_MAX_BODY_BYTES = 16 * 1024


def status_for(error: BaseException) -> int:
    """The HTTP status of a service error.

    Args:
        error: An exception raised by the service or a route.

    Returns:
        404, 409, 415, 422 or 500 (400 for any other :class:`PrefoptError`).
    """
    if isinstance(error, UnsupportedMediaType):
        return 415
    if isinstance(error, SessionNotFoundError):
        return 404
    if isinstance(error, SessionConflictError):
        return 409
    if isinstance(error, InputDataError | UnsupportedError):
        return 422
    if isinstance(error, StoreError):
        return 500
    return 400


def _wants_json(request: Request) -> bool:
    return request.url.path.startswith("/api/")


def _error_response(request: Request, status: int, name: str, message: str) -> Response:
    if _wants_json(request):
        return JSONResponse(
            {"error": name, "message": message, "status": status}, status_code=status
        )
    templates: Jinja2Templates = request.app.state.templates
    return templates.TemplateResponse(
        request,
        "error.html",
        {"status": status, "name": name, "message": message},
        status_code=status,
    )


async def _prefopt_error(request: Request, error: Exception) -> Response:
    return _error_response(request, status_for(error), type(error).__name__, str(error))


async def _http_error(request: Request, error: Exception) -> Response:
    """Routing errors (no such route, method not allowed) in the same shape as the rest."""
    assert isinstance(error, StarletteHTTPException)
    name = {400: "MalformedJSON", 404: "NotFound", 405: "MethodNotAllowed"}.get(
        error.status_code, "HTTPError"
    )
    message = str(error.detail)
    if error.status_code == 400:  # FastAPI could not parse the body (e.g. nested too deep)
        message = f"the body must be valid JSON of a reasonable depth: {error.detail}"
    elif error.status_code == 404:
        message = f"no page or API route at {request.url.path!r}"
    elif error.status_code == 405:
        message = f"{request.method} is not allowed on {request.url.path!r}"
    response = _error_response(request, error.status_code, name, message)
    for key, value in (error.headers or {}).items():
        response.headers[key] = value
    return response


def _location(loc: tuple[Any, ...] | list[Any]) -> str:
    parts = [str(p) for p in loc if p != "body"]
    return ".".join(parts) or "body"


async def _validation_error(request: Request, error: Exception) -> Response:
    assert isinstance(error, RequestValidationError)
    problems = error.errors()
    if any(p.get("type") == "json_invalid" for p in problems):
        detail = next(p for p in problems if p.get("type") == "json_invalid")
        reason = detail.get("ctx", {}).get("error", "invalid JSON")
        return _error_response(
            request, 400, "MalformedJSON", f"the body must be valid JSON: {reason}"
        )
    lines = []
    for p in problems[:10]:
        got = p.get("input")
        shown = repr(got) if got is not None and len(repr(got)) <= 80 else type(got).__name__
        lines.append(f"{_location(p.get('loc', ()))}: {p.get('msg')} (got {shown})")
    return _error_response(request, 422, "InvalidRequest", "; ".join(lines))


def create_app(
    store_path: str | Path,
    *,
    token: str | None = None,
    session_id: int | None = None,
    controller_dir: str | Path | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    allowed_hosts: Sequence[str] | None = None,
    service: Any = None,
) -> FastAPI:
    """The session page and its JSON API for one store.

    Args:
        store_path: SQLite store of the sessions (created when missing).
        token: Access token every request must present (None: no token, for a
            server bound to the loopback interface only).
        session_id: The only session served, which the root page opens (None:
            every session, the root page is the session picker).
        controller_dir: Folder for the per-trial controller files (None: none).
        max_body_bytes: Largest accepted request body, in bytes.
        allowed_hosts: Host names the ``Host`` header may carry (None: any); a
            loopback server without a token passes its loopback names, so that
            no other site can reach it by rebinding its name to 127.0.0.1.
        service: A ready :class:`~prefopt.session.service.SessionService` to use
            instead of opening ``store_path`` (its owner closes it).

    Returns:
        The ASGI application (``app.state.gateway.service`` is the service).

    Raises:
        ValueError: If ``token`` is shorter than 16 characters or
            ``max_body_bytes`` is not positive.
    """
    owns_service = service is None
    if service is None:
        from prefopt.session.service import SessionService

        service = SessionService(store_path, controller_dir=controller_dir)
    package = resources.files("prefopt.session.web")

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        yield
        if owns_service:
            gw.call(service.close)

    gw = Gateway(service, session_id=session_id)
    app = FastAPI(
        lifespan=lifespan,
        title="prefopt session",
        docs_url=None,
        redoc_url=None,
        openapi_url="/api/openapi.json",
    )
    app.state.gateway = gw
    templates = Jinja2Templates(directory=str(package / "templates"))
    add_filters(templates)
    app.state.templates = templates
    app.state.token_required = token is not None
    app.add_exception_handler(PrefoptError, _prefopt_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.include_router(router)
    app.include_router(pages)
    app.mount("/static", StaticFiles(directory=str(package / "static")), name="static")

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> Response:
        return Response(status_code=204)

    app.add_middleware(BodySizeLimit, max_bytes=max_body_bytes)
    if token is not None:
        app.add_middleware(AccessTokenGuard, token=token)
    if allowed_hosts is not None:
        app.add_middleware(HostGuard, allowed=tuple(allowed_hosts))
    return app

