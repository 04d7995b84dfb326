r"""Live sessions with a person: a durable event log, an engine, and front ends.

- :mod:`prefopt.session.config`: the study config (TOML);
- :mod:`prefopt.session.store`: the SQLite append-only event log, the truth;
- :mod:`prefopt.session.engine`: the model and the next proposal as a pure
  function of the log;
- :mod:`prefopt.session.service`: :class:`SessionService`, the one API the
  CLI, the autopilot and the web app use;
- :mod:`prefopt.session.autopilot`: simulated subjects answering through it.
"""

from __future__ import annotations

from prefopt.session.config import Parameter, SessionConfig, load_config
from prefopt.session.errors import (
    SessionConflictError,
    SessionError,
    SessionNotFoundError,
    StoreError,
)
from prefopt.session.service import SessionService

__all__ = [
    "Parameter",
    "SessionConfig",
    "SessionConflictError",
    "SessionError",
    "SessionNotFoundError",
    "SessionService",
    "StoreError",
    "load_config",
]
