"""Running the page: loopback detection and the server in a background thread."""

from __future__ import annotations

import socket
import urllib.request

import pytest
from starlette.applications import Starlette
from starlette.responses import PlainTextResponse
from starlette.routing import Route

from prefopt.session.web.server import _bind, is_loopback, serve_in_thread


@pytest.mark.parametrize(
    ("host", "expected"),
    [
        ("127.0.0.1", True),
        ("127.0.0.2", True),
        ("localhost", True),
        ("::1", True),
        ("[::1]", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.1.10", False),
        ("example.org", False),
    ],
)
def test_is_loopback(host, expected):
    assert is_loopback(host) is expected


def _hello() -> Starlette:
    async def hello(request):
        return PlainTextResponse("hello")

    return Starlette(routes=[Route("/", hello)])


def test_serve_in_thread_answers_on_loopback_then_frees_its_port():
    with serve_in_thread(_hello()) as url:
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url + "/", timeout=10) as response:
            assert response.read() == b"hello"
        port = int(url.rsplit(":", 1)[1])
    with socket.socket() as probe:
        probe.settimeout(2)
        assert probe.connect_ex(("127.0.0.1", port)) != 0


def test_listening_socket_is_tcp_so_asyncio_disables_nagle_on_connections():
    # asyncio sets TCP_NODELAY on accepted sockets only when their protocol is
    # IPPROTO_TCP; without it every response waits for the peer's delayed ACK.
    sock = _bind("127.0.0.1", 0)
    try:
        assert sock.proto == socket.IPPROTO_TCP
        client = socket.create_connection(sock.getsockname(), timeout=5)
        accepted, _ = sock.accept()
        with client, accepted:
            assert accepted.proto == socket.IPPROTO_TCP
    finally:
        sock.close()


def test_serve_command_refuses_an_unknown_session_with_exit_status_2(store_path):
    from typer.testing import CliRunner

    from prefopt.cli import app

    args = ["session", "serve", "--store", str(store_path), "--session", "99", "--port", "0"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert "99" in result.output


def test_serve_command_prints_the_address_and_runs_the_server(store_path, monkeypatch):
    import uvicorn
    from typer.testing import CliRunner

    from prefopt.cli import app

    ran = []
    monkeypatch.setattr(uvicorn.Server, "run", lambda self, sockets=None: ran.append(sockets))
    args = ["session", "serve", "--store", str(store_path), "--session", "1", "--port", "0"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "serving" in result.output and "http://127.0.0.1:" in result.output
    assert len(ran) == 1 and len(ran[0]) == 1
