r"""Kernels of the latent utility: BoTorch's default, prefopt's option, and a delta kernel.

- :func:`default_covar_module`: exactly BoTorch ``PairwiseGP``'s default kernel
  (kernel, priors, constraints, initial values), the default of
  :class:`~prefopt.models.PreferenceGP`, so that swapping the model class changes
  nothing but the solver.
- :func:`prefopt_kernel`: prefopt's recommended option, the same
  ``ScaleKernel(RBFKernel(ard))`` with a Gamma(2, 0.2) outputscale prior instead
  of SmoothedBox(0.01, 100), both hyperparameters on the log scale, and one
  outputscale per batch member (``benchmarks/bench_kernel_choice.py`` compares
  the two; the README has the figures).
- :class:`KroneckerDeltaKernel` is the :math:`\ell \to 0` limit of an RBF kernel,
  :math:`k(x, x') = \mathbb 1[x = x']`: every distinct point is an independent
  utility. The DPS credit models use it over state-action features
  (``docs/algorithms.md`` §5.3: "lengthscale 0"), where it turns a preference GP
  into Bayesian logistic regression on one weight per feature vector.
"""

from __future__ import annotations

from typing import Any

import torch
from gpytorch.constraints import GreaterThan, Interval, Positive
from gpytorch.kernels import Kernel, RBFKernel, ScaleKernel
from gpytorch.priors import GammaPrior, SmoothedBoxPrior
from torch import Tensor

from prefopt.data import equal_points

__all__ = ["KroneckerDeltaKernel", "default_covar_module", "prefopt_kernel"]

_MAX_LOG = 690.0  # exp(690) ~ 1e300: far past any sensible hyperparameter, still finite


def _clamped_exp(raw: Tensor) -> Tensor:
    """``exp(raw)``, finite for any raw value (an optimizer's wild line-search step)."""
    return torch.exp(raw.clamp(max=_MAX_LOG))


def _log_positive() -> Positive:
    """A positivity constraint whose raw parameter is the log of the value."""
    return Positive(transform=_clamped_exp, inv_transform=torch.log)


def default_covar_module(dim: int | None, batch_shape: torch.Size = torch.Size()) -> ScaleKernel:
    r"""BoTorch ``PairwiseGP``'s default kernel, the default of ``PreferenceGP``.

    ``ScaleKernel(RBFKernel(ard))`` with a Gamma(2.4, 2.7) lengthscale prior, the
    lengthscale constrained to be at least ``1e-4`` (raw value = value) and
    initialized at the prior's mode ``1.4 / 2.7``, and a SmoothedBox(0.01, 100)
    outputscale prior with the outputscale in ``[0.005, 200]`` (sigmoid
    parametrization) initialized at 1. As in ``PairwiseGP``, a batched model
    gets one lengthscale per batch member and one shared outputscale. The raw
    parameters are the same as ``PairwiseGP``'s, so state dicts load across.

    Args:
        dim: Input dimension (one lengthscale per dimension), or ``None`` for one
            lengthscale (``PairwiseGP`` built without data).
        batch_shape: The model's batch shape (of the lengthscale).

    Returns:
        A float64 ``ScaleKernel``.
    """
    ls_prior = GammaPrior(concentration=2.4, rate=2.7)
    ls_mode = (ls_prior.concentration - 1) / ls_prior.rate  # in float32, as PairwiseGP
    base = RBFKernel(
        batch_shape=batch_shape,
        ard_num_dims=dim,
        lengthscale_prior=ls_prior,
        lengthscale_constraint=GreaterThan(lower_bound=1e-4, transform=None, initial_value=ls_mode),
    )
    kernel = ScaleKernel(
        base,
        outputscale_prior=SmoothedBoxPrior(a=1e-2, b=1e2),
        outputscale_constraint=Interval(lower_bound=5e-3, upper_bound=2e2, initial_value=1.0),
    )
    # initial values set in the default dtype and then cast, as PairwiseGP does:
    # the same float64 raw values to the last bit
    return kernel.to(torch.float64)


def prefopt_kernel(dim: int | None, batch_shape: torch.Size = torch.Size()) -> ScaleKernel:
    r"""prefopt's kernel option: ``ScaleKernel(RBFKernel(ard))`` with Gamma priors.

    Inputs are expected on (roughly) the unit cube (use a ``Normalize`` input
    transform otherwise). Lengthscale prior Gamma(2.4, 2.7) (as BoTorch's
    ``PairwiseGP``), outputscale prior Gamma(2, 0.2) (mean 10) in place of
    SmoothedBox(0.01, 100): with probit noise (BoTorch's link) it keeps nearly
    noise-free data from driving the latent scale to infinity, where it is
    identified only by the prior, and it has no steep edge on which L-BFGS-B's
    line search can fail. Initial values: lengthscale 0.5, outputscale 4. One
    lengthscale and one outputscale per batch member.

    Both hyperparameters are optimized on the log scale (raw value = log of the
    value; GPyTorch's default is the inverse softplus): the fitted values are the
    same, but the outputscale, which often ends an order of magnitude above its
    initial value, is reached in about half the evidence evaluations
    (``benchmarks/bench_preference_gp.py``).

    prefopt's recommended option is this kernel with the exact probit link
    (``ProbitLikelihood()``: no clamp, so the gradient of the evidence is its
    derivative and nearly noise-free comparisons are not truncated at
    :math:`|z| = 3`), rather than the default's BoTorch clamp.

    Example:
        >>> model = PreferenceGP(
        ...     X, comps, ProbitLikelihood(), covar_module=prefopt_kernel(X.shape[-1])
        ... )

    Args:
        dim: Input dimension (one lengthscale per dimension), or ``None`` for one.
        batch_shape: The model's batch shape.

    Returns:
        A float64 ``ScaleKernel``.
    """
    base = RBFKernel(
        ard_num_dims=dim,
        batch_shape=batch_shape,
        lengthscale_prior=GammaPrior(2.4, 2.7),
        lengthscale_constraint=_log_positive(),
    )
    kernel = ScaleKernel(
        base,
        batch_shape=batch_shape,
        outputscale_prior=GammaPrior(2.0, 0.2),
        outputscale_constraint=_log_positive(),
    )
    kernel = kernel.to(torch.float64)  # first: the setters round Python floats to the dtype
    kernel.base_kernel.lengthscale = torch.tensor(0.5, dtype=torch.float64)
    kernel.outputscale = torch.tensor(4.0, dtype=torch.float64)
    return kernel


class KroneckerDeltaKernel(Kernel):
    r""":math:`k(x, x') = 1` where the points are equal (all coordinates), else 0.

    No hyperparameters; wrap it in a ``ScaleKernel`` for a variance. Points
    compare exactly, as the nugget of :class:`~prefopt.models.PreferenceGP`.

    Example:
        >>> from gpytorch.kernels import ScaleKernel
        >>> kernel = ScaleKernel(KroneckerDeltaKernel())
    """

    has_lengthscale = False

    def forward(  # type: ignore[override]
        self, x1: Tensor, x2: Tensor, diag: bool = False, **params: Any
    ) -> Tensor:
        """`batch x n1 x n2` (or `batch x n` with ``diag``) of 0/1 in ``x1``'s dtype."""
        if params.get("last_dim_is_batch", False):
            x1, x2 = x1.mT.unsqueeze(-1), x2.mT.unsqueeze(-1)
        if diag:
            return (x1 == x2).all(-1).to(x1.dtype)
        return equal_points(x1, x2).to(x1.dtype)
