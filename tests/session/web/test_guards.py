"""The ASGI guards: the body size limit (413) and the access token (401, cookie hand-off)."""

from __future__ import annotations

import pytest
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.routing import Route
from starlette.testclient import TestClient

from prefopt.session.web.guards import (
    TOKEN_COOKIE,
    AccessTokenGuard,
    BodySizeLimit,
    HostGuard,
    host_name,
)

TOKEN = "t" * 8 + "0123456789abcdef"


def _echo_app() -> Starlette:
    """An app that counts the calls that reach it and echoes the body length."""
    calls: list[int] = []

    async def echo(request: Request) -> JSONResponse:
        body = await request.body()
        calls.append(len(body))
        return JSONResponse({"length": len(body)})

    app = Starlette(routes=[Route("/echo", echo, methods=["GET", "POST"])])
    app.state.calls = calls
    return app


def test_body_at_the_limit_reaches_the_app_unchanged():
    inner = _echo_app()
    client = TestClient(BodySizeLimit(inner, max_bytes=100))
    response = client.post("/echo", content=b"x" * 100)
    assert response.status_code == 200
    assert response.json() == {"length": 100}
    assert inner.state.calls == [100]


def test_declared_oversized_body_is_refused_with_413_before_the_app():
    inner = _echo_app()
    client = TestClient(BodySizeLimit(inner, max_bytes=100))
    response = client.post("/echo", content=b"x" * 101)
    assert response.status_code == 413
    assert "at most 100 bytes" in response.json()["message"]
    assert inner.state.calls == []


def test_chunked_oversized_body_is_refused_with_413_before_the_app():
    inner = _echo_app()
    client = TestClient(BodySizeLimit(inner, max_bytes=100))

    def chunks():
        for _ in range(5):
            yield b"y" * 30

    response = client.post("/echo", content=chunks())
    assert response.status_code == 413
    assert inner.state.calls == []


def test_body_limit_rejects_a_non_positive_limit():
    with pytest.raises(ValueError, match="positive"):
        BodySizeLimit(_echo_app(), max_bytes=0)


def test_request_without_token_is_refused_with_401_before_the_app():
    inner = _echo_app()
    client = TestClient(AccessTokenGuard(inner, TOKEN))
    for response in (
        client.get("/echo"),
        client.post("/echo", content=b"{}"),
        client.get("/echo", headers={"X-Prefopt-Token": "wrong" * 4}),
    ):
        assert response.status_code == 401
        assert "access token" in response.json()["message"]
    assert inner.state.calls == []


def test_token_in_header_bearer_or_cookie_is_accepted():
    inner = _echo_app()
    client = TestClient(AccessTokenGuard(inner, TOKEN))
    assert client.get("/echo", headers={"X-Prefopt-Token": TOKEN}).status_code == 200
    assert client.get("/echo", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
    assert client.get("/echo", headers={"Cookie": f"{TOKEN_COOKIE}={TOKEN}"}).status_code == 200
    assert len(inner.state.calls) == 3


def test_token_in_query_sets_the_cookie_and_redirects_without_it():
    client = TestClient(AccessTokenGuard(_echo_app(), TOKEN))
    response = client.get(f"/echo?a=1&token={TOKEN}", follow_redirects=False)
    assert response.status_code == 303
    assert response.headers["location"] == "/echo?a=1"
    cookie = response.headers["set-cookie"]
    assert f"{TOKEN_COOKIE}={TOKEN}" in cookie and "HttpOnly" in cookie
    assert "SameSite=Strict" in cookie
    assert client.get("/echo").status_code == 200  # the client kept the cookie


def test_token_guard_rejects_a_short_token():
    with pytest.raises(ValueError, match="16 characters"):
        AccessTokenGuard(_echo_app(), "short")


@pytest.mark.parametrize(
    ("header", "name"),
    [
        ("127.0.0.1:8000", "127.0.0.1"),
        ("LOCALHOST", "localhost"),
        ("[::1]:8000", "[::1]"),
        ("[::1]", "[::1]"),
        ("evil.example:80", "evil.example"),
    ],
)
def test_host_name_drops_the_port(header, name):
    assert host_name(header) == name


def test_host_guard_refuses_other_hosts_before_the_app():
    inner = _echo_app()
    client = TestClient(HostGuard(inner, ["127.0.0.1", "localhost"]), base_url="http://127.0.0.1")
    assert client.get("/echo").status_code == 200
    refused = client.post("/echo", content=b"{}", headers={"Host": "rebound.example:8000"})
    assert refused.status_code == 400 and "rebound.example" in refused.json()["message"]
    assert inner.state.calls == [0]
