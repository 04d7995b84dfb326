r"""Errors and warnings raised by prefopt.

Every error is a :class:`PrefoptError` and also inherits the matching built-in
exception, so ``except ValueError`` keeps working for callers that do not know
prefopt. Messages say what was expected and what was received, with shapes.
"""

from __future__ import annotations

__all__ = [
    "ConvergenceWarning",
    "InputDataError",
    "InputDataWarning",
    "ModelFittingError",
    "NumericsWarning",
    "PrefoptError",
    "PrefoptWarning",
    "UnsupportedError",
]


class PrefoptError(Exception):
    """Base class of every error raised by prefopt."""


class InputDataError(PrefoptError, ValueError):
    """Input of the wrong shape, dtype, range or content (NaN, inf, bad indices)."""


class UnsupportedError(PrefoptError, NotImplementedError):
    """A request that prefopt does not support (e.g. real-valued observations)."""


class ModelFittingError(PrefoptError, RuntimeError):
    """A numerical procedure (Newton, Cholesky) failed to produce a valid result."""


class PrefoptWarning(UserWarning):
    """Base class of every warning issued by prefopt."""


class InputDataWarning(PrefoptWarning):
    """Input that is accepted but likely a mistake (e.g. float32 tensors)."""


class NumericsWarning(PrefoptWarning):
    """A numerical fallback was taken (e.g. jitter added to a Cholesky)."""


class ConvergenceWarning(NumericsWarning):
    """An iterative solver stopped at its iteration limit before its tolerance."""
