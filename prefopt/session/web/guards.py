r"""ASGI guards in front of the session page: a request-body size limit and an access token.

Both are plain ASGI middleware so that they act before FastAPI parses anything:
an oversized body is refused with 413 without being read to the end, and a
request without the access token never reaches a route (so it cannot change
the store).

A server bound to the loopback interface without a token also checks the
``Host`` header (:class:`HostGuard`): a page of another site that rebinds its
own name to ``127.0.0.1`` would otherwise be same-origin with this server.

The access token is required only when the server is exposed beyond the
loopback interface. A browser presents it once as ``?token=...`` on any page;
the server answers with an ``HttpOnly``, ``SameSite=Strict`` cookie and a
redirect to the same address without the token, so that the page's scripts
authenticate through the cookie. Scripts may send the header
``X-Prefopt-Token`` (or ``Authorization: Bearer ...``) instead.
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import parse_qsl, urlencode

__all__ = [
    "TOKEN_COOKIE",
    "TOKEN_HEADER",
    "AccessTokenGuard",
    "BodySizeLimit",
    "HostGuard",
    "host_name",
]

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

TOKEN_COOKIE = "prefopt_token"
TOKEN_HEADER = "x-prefopt-token"
_BODY_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


async def _send_json(send: Send, status: int, payload: dict[str, Any]) -> None:
    """Send a complete JSON response (used before any route has run)."""
    body = json.dumps(payload).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def _headers(scope: Scope) -> dict[str, str]:
    """The request headers as a lower-case ``dict`` (the last value wins)."""
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}


class BodySizeLimit:
    """Refuse request bodies over ``max_bytes`` with 413, before the application sees them.

    A declared ``Content-Length`` over the limit is refused at once; a body sent
    without one (chunked) is buffered up to the limit and refused as soon as it
    exceeds it. Accepted bodies are replayed to the application unchanged.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        """Wrap ``app``.

        Args:
            app: The ASGI application to protect.
            max_bytes: Largest accepted request body, in bytes.

        Raises:
            ValueError: If ``max_bytes`` is not positive.
        """
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        self.app = app
        self.max_bytes = max_bytes

    def _too_large(self, size: int | str) -> dict[str, Any]:
        return {
            "error": "PayloadTooLarge",
            "message": f"request body must be at most {self.max_bytes} bytes, got {size}",
            "status": 413,
        }

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in _BODY_METHODS:
            await self.app(scope, receive, send)
            return
        declared = _headers(scope).get("content-length")
        if declared is not None:
            if not declared.isdigit():
                await _send_json(
                    send,
                    400,
                    {
                        "error": "BadRequest",
                        "message": f"Content-Length must be a number of bytes, got {declared!r}",
                        "status": 400,
                    },
                )
                return
            if int(declared) > self.max_bytes:
                await _send_json(send, 413, self._too_large(int(declared)))
                return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await _send_json(send, 413, self._too_large(f"more than {self.max_bytes}"))
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


class AccessTokenGuard:
    """Require an access token (compared in constant time) on every request but static files."""

    def __init__(self, app: ASGIApp, token: str) -> None:
        """Wrap ``app``.

        Args:
            app: The ASGI application to protect.
            token: The access token clients must present.

        Raises:
            ValueError: If ``token`` is shorter than 16 characters.
        """
        if len(token) < 16:
            raise ValueError(f"the access token must have at least 16 characters, got {len(token)}")
        self.app = app
        self.token = token

    def _valid(self, candidate: str | None) -> bool:
        return candidate is not None and secrets.compare_digest(
            candidate.encode(), self.token.encode()
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"].startswith("/static/"):
            await self.app(scope, receive, send)
            return
        headers = _headers(scope)
        bearer = headers.get("authorization", "")
        presented = [
            headers.get(TOKEN_HEADER),
            bearer[7:] if bearer.lower().startswith("bearer ") else None,
            _cookie(headers.get("cookie", ""), TOKEN_COOKIE),
        ]
        if any(self._valid(c) for c in presented):
            await self.app(scope, receive, send)
            return
        query = parse_qsl(scope.get("query_string", b"").decode("latin-1"))
        if scope["method"] == "GET" and any(k == "token" and self._valid(v) for k, v in query):
            rest = urlencode([(k, v) for k, v in query if k != "token"])
            location = scope["path"] + (f"?{rest}" if rest else "")
            cookie = f"{TOKEN_COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/"
            await send(
                {
                    "type": "http.response.start",
                    "status": 303,
                    "headers": [
                        (b"location", location.encode("latin-1")),
                        (b"set-cookie", cookie.encode("latin-1")),
                        (b"content-length", b"0"),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": b""})
            return
        await _send_json(
            send,
            401,
            {
                "error": "Unauthorized",
                "message": "this server requires its access token: open the address it printed "
                "(with ?token=...) or send the header X-Prefopt-Token",
                "status": 401,
            },
        )


def _cookie(header: str, name: str) -> str | None:
    """The value of cookie ``name`` in a ``Cookie`` header, or None."""
    for part in header.split(";"):
        key, sep, value = part.strip().partition("=")
        if sep and key == name:
            return value
    return None


def host_name(header: str) -> str:
    """The host of a ``Host`` header without its port (IPv6 literals keep their brackets)."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[: header.find("]") + 1] if "]" in header else header
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


class HostGuard:
    """Refuse requests whose ``Host`` header names another host than ``allowed`` (400)."""

    def __init__(self, app: ASGIApp, allowed: list[str] | tuple[str, ...]) -> None:
        """Wrap ``app``.

        Args:
            app: The ASGI application to protect.
            allowed: Host names accepted (e.g. ``127.0.0.1``, ``localhost``, ``[::1]``).
        """
        self.app = app
        self.allowed = frozenset(h.lower() for h in allowed)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        host = host_name(_headers(scope).get("host", ""))
        if host in self.allowed:
            await self.app(scope, receive, send)
            return
        await _send_json(
            send,
            400,
            {
                "error": "BadHost",
                "message": f"this server answers for {sorted(self.allowed)}, got Host {host!r}",
                "status": 400,
            },
        )
