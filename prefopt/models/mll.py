r"""Laplace marginal log likelihood for hyperparameter fitting with BoTorch.

``fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model.likelihood, model))`` (or
``LaplaceMarginalLogLikelihood(model)``) maximizes the Laplace
evidence plus the log prior densities of the hyperparameters (type-II MAP). The
value is **summed** over comparisons and over the model's batch (as BoTorch's
``PairwiseLaplaceMarginalLogLikelihood``), so batched models with independent
hyperparameters are fitted in one optimizer run. BoTorch's
``PairwiseLaplaceMarginalLogLikelihood`` of a ``PreferenceGP`` is fitted as this
one (:func:`as_laplace_mll`, called by ``PreferenceGP.custom_fit``, which
``fit_gpytorch_mll`` dispatches to).

Each evaluation warm-starts Newton from the previous mode and differentiates
through one Newton step at the mode (implicit function theorem), so a closure
evaluation costs a few ``m x m`` Cholesky factorizations.
"""

from __future__ import annotations

from typing import Any

import torch
from gpytorch.mlls import MarginalLogLikelihood
from gpytorch.priors import GammaPrior
from torch import Tensor
from torch.nn import Module

from prefopt.exceptions import UnsupportedError

__all__ = ["LaplaceMarginalLogLikelihood", "as_laplace_mll"]


def _log_prior(prior: Any, x: Tensor) -> Tensor:
    r"""``prior.log_prob(x)``; a Gamma prior's density directly.

    :math:`\alpha \log\beta + (\alpha - 1)\log x - \beta x - \log\Gamma(\alpha)`
    in five operations instead of ``torch.distributions.Gamma.log_prob``'s
    broadcasting and checks, which cost as much as the rest of an evidence
    evaluation's bookkeeping (tested equal in ``tests/models/test_mll.py``).
    """
    if type(prior) is GammaPrior and getattr(prior, "transform", None) is None:
        a, b = prior.concentration, prior.rate
        return torch.xlogy(a, b) + torch.xlogy(a - 1.0, x) - b * x - torch.lgamma(a)
    return prior.log_prob(x)


class LaplaceMarginalLogLikelihood(MarginalLogLikelihood):
    r"""Laplace evidence :math:`\log q(y \mid \theta) + \log p(\theta)` of a model.

    Works with any model that has ``log_marginal_likelihood()`` returning a
    `batch_shape` tensor (:class:`~prefopt.models.preference_gp.PreferenceGP`).
    Built as every GPyTorch/BoTorch MLL, ``LaplaceMarginalLogLikelihood(model.likelihood,
    model)`` (also with keywords, as Ax does), or as ``LaplaceMarginalLogLikelihood(model)``.

    Example:
        >>> fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model.likelihood, model))
    """

    def __init__(self, likelihood: Any = None, model: Any = None) -> None:
        """Create the MLL.

        Args:
            likelihood: The model's likelihood (GPyTorch's argument order); the
                comparison likelihood used is always the model's own. The model may
                also be given here alone: ``LaplaceMarginalLogLikelihood(model)``.
            model: The model whose hyperparameters are fitted.

        Raises:
            UnsupportedError: If no model with a Laplace evidence is given.
        """
        if _has_evidence(likelihood) and not _has_evidence(model):
            likelihood, model = model, likelihood  # (model) or (model, likelihood)
        if not _has_evidence(model):
            raise UnsupportedError(
                "LaplaceMarginalLogLikelihood needs a model with log_marginal_likelihood() "
                f"(a PreferenceGP), got {type(model).__name__}"
            )
        super().__init__(model.likelihood, model)

    def forward(self, function_dist: Any = None, target: Any = None, **kwargs: Any) -> Tensor:
        """Evidence plus log priors, summed over the model's batch (a scalar)."""
        value = self.model.log_marginal_likelihood().sum()
        for _, module, prior, closure, _ in self.model.named_priors():
            value = value + _log_prior(prior, closure(module)).sum()
        return value

    def compute_custom_loss(self) -> Tensor:
        """The loss BoTorch's fitting closures minimize: the negated :meth:`forward`."""
        return -self.forward()


def _has_evidence(obj: Any) -> bool:
    return callable(getattr(obj, "log_marginal_likelihood", None)) and isinstance(obj, Module)


def as_laplace_mll(mll: Any) -> LaplaceMarginalLogLikelihood:
    """``mll`` as a :class:`LaplaceMarginalLogLikelihood` of the same model.

    BoTorch's ``PairwiseLaplaceMarginalLogLikelihood`` is the same Laplace evidence
    (Chu and Ghahramani 2005, eq. 12) written for ``PairwiseGP``'s internals; for
    a ``PreferenceGP`` it is replaced by prefopt's.

    Args:
        mll: A ``LaplaceMarginalLogLikelihood`` (returned as is) or a
            ``PairwiseLaplaceMarginalLogLikelihood`` of a ``PreferenceGP``.

    Returns:
        prefopt's MLL of ``mll.model``.

    Raises:
        UnsupportedError: For any other MLL (e.g. ``ExactMarginalLogLikelihood``,
            which needs Gaussian observations, not comparisons).
    """
    if isinstance(mll, LaplaceMarginalLogLikelihood):
        return mll
    from botorch.models.pairwise_gp import PairwiseLaplaceMarginalLogLikelihood

    if isinstance(mll, PairwiseLaplaceMarginalLogLikelihood) and _has_evidence(mll.model):
        return LaplaceMarginalLogLikelihood(mll.model.likelihood, mll.model)
    raise UnsupportedError(
        f"{type(mll).__name__} cannot fit a {type(getattr(mll, 'model', None)).__name__}: "
        "use prefopt.models.LaplaceMarginalLogLikelihood(model.likelihood, model) "
        "(or BoTorch's PairwiseLaplaceMarginalLogLikelihood, which is read as it)"
    )


def fit_laplace_scipy(mll: Any, closure: Any = None, max_restarts: int = 5, **kwargs: Any) -> Any:
    """BoTorch's ``fit_gpytorch_mll_scipy`` (L-BFGS-B), restarted where its line search stalls.

    With the exact Laplace evidence, the optimum of nearly noise-free data often
    sits on the edge of ``PairwiseGP``'s SmoothedBox(0.01, 100) outputscale prior,
    a kink where the log prior's curvature jumps by about ``1e4``. With SciPy's
    default of 20 line-search steps, L-BFGS-B stops there (``ABNORMAL``) before
    the other hyperparameters have converged; with up to 100 (``maxls``, the
    default here) it converges. A remaining ``ABNORMAL`` stop is restarted from
    its point with a fresh Hessian approximation, and one that no longer lowers
    the loss is taken as the optimum (the kink). Other outcomes are reported as
    ``fit_gpytorch_mll_scipy`` reports them (its ``OptimizationWarning`` s, which
    ``fit_gpytorch_mll`` acts on).

    Args:
        mll: The MLL to maximize.
        closure: As ``fit_gpytorch_mll_scipy``.
        max_restarts: Restarts after an ``ABNORMAL`` stop.
        **kwargs: Passed to ``fit_gpytorch_mll_scipy`` (``options`` are merged
            over ``{"maxls": 100}``).

    Returns:
        The ``OptimizationResult`` of the last run.
    """
    import warnings

    from botorch.optim.fit import fit_gpytorch_mll_scipy

    options = {"maxls": 100, **kwargs.pop("options", {})}
    best = None
    for _ in range(1 + max_restarts):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = fit_gpytorch_mll_scipy(mll, closure=closure, options=options, **kwargs)
        stalled = "ABNORMAL" in str(result.message)
        if not stalled:
            break
        if best is not None and result.fval >= best - 1e-9 * max(1.0, abs(best)):
            caught = [w for w in caught if "ABNORMAL" not in str(w.message)]
            break  # no progress from a fresh start: at the optimum (a kink)
        best = result.fval
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return result
