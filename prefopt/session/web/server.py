r"""Running the session page: ``prefopt session serve`` and a server in a background thread.

:func:`serve` binds ``127.0.0.1`` by default. Bound to any other address it
requires an access token (generated unless given) and prints the address with
the token, which the experimenter opens once; the page then keeps it in a
cookie. It holds the service's lease on the session (or on the store) while it
runs, so a second server of the same session is refused; a server started
for one session serves that session only.

:func:`serve_in_thread` runs the app on a free loopback port in a daemon
thread for tests, notebooks and screenshots, and stops it on exit.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = ["is_loopback", "serve", "serve_in_thread"]


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only the loopback interface (``127.0.0.0/8``, ``::1``, localhost).

    Args:
        host: A host name or IP address (``0.0.0.0`` and ``::`` are every interface).

    Returns:
        True for loopback addresses and ``localhost``.
    """
    if host.strip().lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def serve(
    store: str | Path,
    *,
    host: str = "127.0.0.1",
    port: int = 8000,
    session_id: int | None = None,
    controller_dir: str | Path | None = None,
    token: str | None = None,
    echo: Callable[[str], None] = print,
) -> None:
    """Serve the session page of ``store`` on uvicorn until interrupted.

    Args:
        store: SQLite store of the sessions.
        host: Address to bind; anything but loopback requires an access token.
        port: TCP port (0: any free port).
        session_id: The only session served, which the root page opens (None:
            every session of the store, the root page is the picker).
        controller_dir: Folder for the per-trial controller files (None: none).
        token: Access token (None: generated when ``host`` is not loopback).
        echo: Where the address (with the token) is printed.

    Raises:
        SessionNotFoundError: If ``session_id`` is not a session of the store.
        SessionConflictError: If another process already serves the session.
    """
    import uvicorn

    from prefopt.session.service import SessionService
    from prefopt.session.web.app import create_app

    if "OMP_NUM_THREADS" not in os.environ:
        import torch

        torch.set_num_threads(1)  # small models: more threads only oversubscribe the cores
    if token is None and not is_loopback(host):
        token = secrets.token_urlsafe(24)
    service = SessionService(store, controller_dir=controller_dir)
    try:
        if session_id is not None:
            service.status(session_id)  # an unknown session fails before binding
        lease = service.serving(session_id) if hasattr(service, "serving") else None
        with lease if lease is not None else contextlib.nullcontext():
            hosts = None if token is not None else _loopback_names(host)
            app = create_app(
                store, token=token, session_id=session_id, service=service, allowed_hosts=hosts
            )
            sock = _bind(host, port)
            shown = socket.gethostname() if host in ("0.0.0.0", "::") else host
            shown = f"[{shown}]" if ":" in shown else shown
            where = f"http://{shown}:{sock.getsockname()[1]}/"
            if token is not None:
                echo(f"serving {store} at {where}?token={token}")
                echo("open that address once (the token is required by the page and the API)")
            else:
                echo(f"serving {store} at {where} (loopback only)")
            config = uvicorn.Config(app, log_level="warning", access_log=False)
            uvicorn.Server(config).run(sockets=[sock])
    finally:
        service.close()


def _loopback_names(host: str) -> list[str]:
    """The ``Host`` names a loopback server answers for."""
    bracketed = f"[{host.strip('[]')}]" if ":" in host else host
    return sorted({"localhost", "127.0.0.1", "[::1]", bracketed.lower()})


def _bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` (IPv6 when ``host`` is an IPv6 address)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto=IPPROTO_TCP: asyncio then disables Nagle on each accepted connection
    # (it checks the protocol number); with proto 0 a response's head and body
    # wait for the peer's delayed ACK (tens of ms per request).
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host.strip("[]"), port))
    sock.listen(64)
    sock.set_inheritable(True)
    return sock


@contextlib.contextmanager
def serve_in_thread(app: Any, *, host: str = "127.0.0.1", timeout: float = 20.0) -> Iterator[str]:
    """Run ``app`` on uvicorn in a daemon thread on a free port; stop it on exit.

    Args:
        app: An ASGI application (e.g. from :func:`~prefopt.session.web.create_app`).
        host: Loopback address to bind.
        timeout: Seconds to wait for the server to start and to stop.

    Yields:
        The server's base address, e.g. ``"http://127.0.0.1:43121"``.

    Raises:
        RuntimeError: If the server does not start within ``timeout`` seconds.
    """
    import uvicorn

    sock = _bind(host, 0)
    port = sock.getsockname()[1]
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            sock.close()
            raise RuntimeError(f"the session server did not start within {timeout} s")
        time.sleep(0.02)
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout)
        sock.close()
