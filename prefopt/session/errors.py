r"""Errors of live sessions.

Each is a :class:`~prefopt.exceptions.PrefoptError` and inherits the built-in
that says what went wrong, so that a front end can map it to a status:

- :class:`SessionNotFoundError` (``LookupError``): an unknown session, trial or
  event (HTTP 404);
- :class:`SessionConflictError` (``RuntimeError``): a request that contradicts
  the log's state: an answer to a trial that is not the open one, a token
  reused for another answer, nothing to undo, an answer already restored, a
  session already served by another process (HTTP 409);
- :class:`~prefopt.exceptions.InputDataError` (``ValueError``): a malformed
  answer, an unknown parameter or answer kind, a value outside the bounds, a
  path outside the permitted folder (HTTP 422);
- :class:`StoreError` (``RuntimeError``): a store that cannot be opened or has
  a schema this version does not know.
"""

from __future__ import annotations

from prefopt.exceptions import InputDataError, PrefoptError

__all__ = [
    "InputDataError",
    "SessionConflictError",
    "SessionError",
    "SessionNotFoundError",
    "StoreError",
]


class SessionError(PrefoptError):
    """Base class of the errors of live sessions."""


class SessionNotFoundError(SessionError, LookupError):
    """An unknown session, trial or event."""


class SessionConflictError(SessionError, RuntimeError):
    """A request that contradicts the state of the log (closed trial, stale token, ...)."""


class StoreError(SessionError, RuntimeError):
    """A store file that cannot be opened, or one of an unknown schema version."""
