r"""The browser front end of live sessions: a FastAPI app with server-rendered pages.

:func:`create_app` builds the application for one store; ``prefopt session
serve`` runs it on uvicorn, bound to ``127.0.0.1`` unless told otherwise.
"""

from __future__ import annotations

from prefopt.session.web.app import create_app

__all__ = ["create_app"]
