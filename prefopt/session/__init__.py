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

from typing import Any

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

_WHERE = {
    "Parameter": "config",
    "SessionConfig": "config",
    "load_config": "config",
    "SessionConflictError": "errors",
    "SessionError": "errors",
    "SessionNotFoundError": "errors",
    "StoreError": "errors",
    "SessionService": "service",
}


def __getattr__(name: str) -> Any:
    # lazy, so that ``prefopt session --help`` does not import torch
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"prefopt.session.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'prefopt.session' has no attribute {name!r}")
