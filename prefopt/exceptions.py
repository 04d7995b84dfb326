r"""Errors and warnings raised by prefopt.

Every error is a :class:`PrefoptError` and also inherits the matching built-in
exception, so ``except ValueError`` keeps working for callers that do not know
prefopt. Where BoTorch has an error or warning of the same meaning, prefopt's
class also inherits BoTorch's, so code written against BoTorch
(``except botorch.exceptions.UnsupportedError``, warning filters on
``botorch.exceptions.warnings.InputDataWarning``) keeps working unchanged.
Messages say what was expected and what was received, with shapes.
"""

from __future__ import annotations

from botorch.exceptions import errors as _botorch_errors
from botorch.exceptions import warnings as _botorch_warnings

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


class InputDataError(PrefoptError, _botorch_errors.InputDataError, ValueError):
    """Input of the wrong shape, dtype, range or content (NaN, inf, bad indices)."""


class UnsupportedError(PrefoptError, _botorch_errors.UnsupportedError, NotImplementedError):
    """A request that prefopt does not support (e.g. real-valued observations)."""


class ModelFittingError(PrefoptError, _botorch_errors.ModelFittingError, RuntimeError):
    """A numerical procedure (Newton, Cholesky) failed to produce a valid result."""


class PrefoptWarning(UserWarning):
    """Base class of every warning issued by prefopt."""


class InputDataWarning(PrefoptWarning, _botorch_warnings.InputDataWarning):
    """Input that is accepted but likely a mistake (e.g. float32 tensors)."""


class NumericsWarning(PrefoptWarning, _botorch_warnings.NumericsWarning):
    """A numerical fallback was taken (e.g. jitter added to a Cholesky)."""


class ConvergenceWarning(NumericsWarning):
    """An iterative solver stopped at its iteration limit before its tolerance.

    Deliberately not a BoTorch ``OptimizationWarning``: ``fit_gpytorch_mll``
    restarts a fit from sampled hyperparameters on those, while a Newton solve
    that stopped early is reported and carries on from its last iterate.
    """
