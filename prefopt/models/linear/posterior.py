r"""Batched Gaussian posteriors over the weights of linear utility models.

A linear utility is :math:`u(x) = x^\top r` over features :math:`x \in R^p`
(in DPS the features are a bandit action or a trajectory's state-action visit
counts). Each function here returns a :class:`LinearPosterior`, the Gaussian
:math:`N(\mu, L L^\top)` over :math:`r`, for any ``batch_shape``; rows of
weight 0 are padding, so runs with different numbers of observations batch
together.

- :func:`bayesian_linear_regression`: the DPS "BLR" credit assignment
  (closed form).
- :func:`bayesian_logistic_regression`: logistic or probit likelihood of
  comparison rows, Laplace approximation in weight space (batched Newton).
- :func:`gp_regression_credit`: DPS "GP regression" credit assignment, each
  trajectory's total utility observed with a label (closed form).

Numerics: the prior is whitened, :math:`r = L_0 v` with :math:`L_0 L_0^\top =
\Sigma_0`, so every posterior precision has the form :math:`H = I + \dots`
(eigenvalues :math:`\ge 1`); its Cholesky factor gives the lower factor of
:math:`H^{-1}` through a reversal permutation (:func:`_root_of_inverse`), so no
matrix is ever inverted explicitly.

.. [Novoseller2020dps] E. Novoseller, Y. Wei, Y. Sui, Y. Yue and J. Burdick.
   Dueling posterior sampling for preference-based reinforcement learning.
   UAI 2020.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from gpytorch.distributions import MultivariateNormal
from torch import Tensor

from prefopt.data import NUM_KINDS
from prefopt.exceptions import (
    ConvergenceWarning,
    InputDataError,
    InputDataWarning,
    ModelFittingError,
    NumericsWarning,
)
from prefopt.models.likelihoods import ComparisonLikelihood, LogisticLikelihood
from prefopt.random import GeneratorLike, RunGenerators, randn
from prefopt.validation import (
    as_tensor,
    broadcast_batch,
    check_count,
    check_number,
    validate_points,
)

__all__ = [
    "LinearPosterior",
    "RootMultivariateNormal",
    "bayesian_linear_regression",
    "bayesian_logistic_regression",
    "gp_regression_credit",
]


@dataclass(frozen=True)
class LinearPosterior:
    r"""A Gaussian :math:`N(\mu, L L^\top)` over linear weights, batched.

    Attributes:
        mean: `batch_shape x p` posterior mean of the weights.
        scale_tril: `batch_shape x p x p` lower Cholesky factor of the
            posterior covariance.
    """

    mean: Tensor
    scale_tril: Tensor

    @property
    def batch_shape(self) -> torch.Size:
        """The batch shape of the posterior."""
        return self.mean.shape[:-1]

    @property
    def num_features(self) -> int:
        """The feature dimension ``p``."""
        return self.mean.shape[-1]

    @property
    def covariance(self) -> Tensor:
        """`batch_shape x p x p` posterior covariance ``L L^T``."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    def sample(self, num_samples: int, *, generator: GeneratorLike = None) -> Tensor:
        r"""Draw weight vectors.

        Base normals are drawn on CPU with ``generator`` and moved to the
        posterior's device, so draws are reproducible across devices.

        Args:
            num_samples: Number of draws.
            generator: Random number generator (``None``: torch's global one),
                or one per run of a `runs` batch (:class:`~prefopt.random.RunGenerators`:
                run ``r`` draws its `num_samples x p` normals from generator ``r``).

        Returns:
            `num_samples x batch_shape x p` weight draws.
        """
        if isinstance(generator, RunGenerators) and self.mean.dim() < 2:
            raise InputDataError(
                "one generator per run needs a `runs x p` posterior, got an unbatched "
                f"mean of shape {tuple(self.mean.shape)}; pass a single torch.Generator"
            )
        shape = torch.Size([num_samples]) + self.mean.shape
        base = randn(shape, generator, run_dim=1)
        base = base.to(self.mean)  # num_samples x batch_shape x p
        return self.mean + (self.scale_tril @ base.unsqueeze(-1)).squeeze(-1)

    def utility(self, X: Tensor) -> tuple[Tensor, Tensor]:
        r"""Mean and covariance root of :math:`u = X r` at feature rows.

        Args:
            X: `batch_shape x q x p` feature rows.

        Returns:
            ``(mean, root)``: `batch_shape x q` and `batch_shape x q x p`, with
            covariance ``root @ root^T``.
        """
        mean = (X @ self.mean.unsqueeze(-1)).squeeze(-1)
        return mean, X @ self.scale_tril


class RootMultivariateNormal(MultivariateNormal):
    r"""A ``MultivariateNormal`` whose covariance is ``root @ root^T`` (a linear utility's).

    Its variance, a sum of squares, is never negative, but it is exactly 0 where
    the feature row is 0 (or tiny there): GPyTorch's ``variance`` would then warn of
    "negative variance ... rounding" and raise it to ``min_variance``. Here the
    variance is the diagonal clamped at 0 (only rounding can take it below), with
    no warning, so a zero variance stays 0.
    """

    @property
    def variance(self) -> Tensor:
        """`batch_shape x q` variances, clamped at 0."""
        diag = self.lazy_covariance_matrix.diagonal(dim1=-1, dim2=-2)
        diag = diag.view(diag.shape[:-1] + self._event_shape)
        return diag.expand(self._batch_shape + self._event_shape).clamp_min(0.0)


# --------------------------------------------------------------------------- checks


def _check_features(X: Tensor, name: str = "X") -> Tensor:
    """Validate ``batch_shape x m x p`` finite floating rows (array-likes converted); float64."""
    return validate_points(X, name, min_points=0).to(torch.float64)


def _check_rows(v: Tensor | None, shape: torch.Size, name: str, default: float) -> Tensor:
    """Validate a per-row tensor (targets or weights) of the given shape."""
    if v is None:
        return torch.full(shape, default, dtype=torch.float64)
    v = as_tensor(v, name)
    if not v.is_floating_point():
        raise InputDataError(f"{name} must be a floating tensor, got {v.dtype}")
    if v.shape != shape:
        raise InputDataError(
            f"{name} must have shape {tuple(shape)} (one per row of X), got {tuple(v.shape)}"
        )
    if not torch.isfinite(v).all():
        raise InputDataError(f"{name} contains NaN or inf values")
    if name == "weights" and (v < 0).any():
        raise InputDataError("weights must be non-negative (0 marks padding rows)")
    if v.dtype != torch.float64:
        warnings.warn(
            f"{name} has dtype {v.dtype}; prefopt computes in float64 (converted).",
            InputDataWarning,
            stacklevel=3,
        )
    return v.to(torch.float64)


def _positive(value: float, name: str) -> float:
    return check_number(value, name, low=0.0, low_inclusive=False)


def _prior_root(prior_cov: float | Tensor, p: int, X: Tensor) -> Tensor:
    """Lower Cholesky factor of the prior covariance: `(batch) x p x p`."""
    if not isinstance(prior_cov, Tensor):
        c = _positive(prior_cov, "prior_cov")
        return math.sqrt(c) * torch.eye(p, dtype=torch.float64, device=X.device)
    cov = prior_cov.to(X)
    if cov.dim() < 2 or cov.shape[-2:] != (p, p):
        raise InputDataError(
            f"prior_cov must be a positive float or `p x p` = {p} x {p}, got shape "
            f"{tuple(cov.shape)}"
        )
    if not torch.isfinite(cov).all() or not torch.allclose(cov, cov.transpose(-1, -2)):
        raise InputDataError("prior_cov must be finite and symmetric")
    L, info = torch.linalg.cholesky_ex(cov)
    if (info != 0).any():
        raise InputDataError("prior_cov must be positive definite (Cholesky failed)")
    return L


# jitter tried, relative to the mean diagonal, when a Cholesky factorization fails
_JITTERS = (1e-12, 1e-10, 1e-8, 1e-6)


def _safe_cholesky(H: Tensor, what: str) -> Tensor:
    r"""Lower Cholesky factor of a symmetric positive definite ``H`` (`batch x p x p`).

    Where the factorization fails in floating point (a precision whose
    eigenvalues span more than about :math:`10^{16}`, e.g. hundreds of repeated
    comparisons at tiny noise), jitter :math:`\delta \bar h I` is added, with
    :math:`\bar h` the mean diagonal and :math:`\delta` from 1e-12 to 1e-6 in
    steps of 100 (as BoTorch's ``psd_safe_cholesky``), and a
    :class:`~prefopt.exceptions.NumericsWarning` says which.

    Raises:
        ModelFittingError: If ``H`` is not finite or every jitter fails.
    """
    C, info = torch.linalg.cholesky_ex(H)
    if not bool((info != 0).any()):
        return C
    if not torch.isfinite(H).all():
        raise ModelFittingError(f"Cholesky of {what} failed: it has NaN or inf entries")
    scale = H.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1.0)[..., None, None]
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    for jitter in _JITTERS:
        C, info = torch.linalg.cholesky_ex(H + jitter * scale * eye)
        if not bool((info != 0).any()):
            warnings.warn(
                f"Cholesky of {what} needed a jitter of {jitter:.0e} times its mean "
                "diagonal (numerically singular: e.g. many repeated comparisons at tiny noise)",
                NumericsWarning,
                stacklevel=3,
            )
            return C
    raise ModelFittingError(
        f"Cholesky of {what} failed even with a jitter of {_JITTERS[-1]:.0e} times its mean "
        "diagonal; the data or prior are numerically degenerate (raise the noise or the "
        "prior precision)"
    )


def _root_of_inverse(H: Tensor) -> Tensor:
    r"""Lower-triangular :math:`R` with :math:`R R^\top = H^{-1}`, no inverse formed.

    With :math:`J` the reversal permutation and :math:`J H J = C C^\top`,
    :math:`R = J C^{-\top} J` is lower triangular and :math:`R R^\top = H^{-1}`.

    Args:
        H: `batch_shape x p x p` symmetric positive definite.

    Returns:
        `batch_shape x p x p` lower-triangular root of the inverse.

    Raises:
        ModelFittingError: If the Cholesky factorization fails.
    """
    flipped = H.flip(-1, -2)
    C = _safe_cholesky(flipped, "the posterior precision")
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device).expand_as(H)
    C_inv_T = torch.linalg.solve_triangular(C.transpose(-1, -2), eye, upper=True)
    return C_inv_T.flip(-1, -2)


def _gaussian_whitened(Xw: Tensor, b: Tensor, curvature: Tensor) -> tuple[Tensor, Tensor]:
    r"""Posterior of :math:`v \sim N(0, I)` with precision :math:`I + X_w^\top D X_w`.

    Args:
        Xw: `batch_shape x m x p` whitened rows.
        b: `batch_shape x p` right-hand side (the precision-weighted mean).
        curvature: `batch_shape x m` non-negative diagonal ``D``.

    Returns:
        ``(mean, root)``: `batch_shape x p` and the lower root of the covariance.
    """
    p = Xw.shape[-1]
    eye = torch.eye(p, dtype=Xw.dtype, device=Xw.device)
    H = eye + Xw.transpose(-1, -2) @ (curvature.unsqueeze(-1) * Xw)  # batch x p x p
    R = _root_of_inverse(H)
    mean = (R @ (R.transpose(-1, -2) @ b.unsqueeze(-1))).squeeze(-1)
    return mean, R


# --------------------------------------------------------------------- posteriors


def bayesian_linear_regression(
    X: Tensor,
    y: Tensor,
    weights: Tensor | None = None,
    *,
    noise_std: float = 0.5,
    prior_precision: float = 0.1,
) -> LinearPosterior:
    r"""Bayesian linear regression :math:`y = X r + N(0, \sigma^2)`, :math:`r \sim
    N(0, \lambda^{-1} I)`.

    :math:`\Sigma = \sigma^2 (X^\top W X + \sigma^2 \lambda I)^{-1}`,
    :math:`\mu = (X^\top W X + \sigma^2 \lambda I)^{-1} X^\top W y` (weights
    :math:`W` scale each row's precision; 0 removes the row). DPS "BLR" uses
    rows :math:`x(\tau_w) - x(\tau_l)` with :math:`y = +0.5`, equivalent to the
    reference's :math:`x(\tau_2) - x(\tau_1)`, :math:`y = pref - 0.5`.

    Args:
        X: `batch_shape x m x p` rows (``m`` may be 0: the prior).
        y: `batch_shape x m` targets.
        weights: `batch_shape x m` non-negative row weights (default 1).
        noise_std: Observation noise :math:`\sigma` (DPS default 0.5).
        prior_precision: Prior precision :math:`\lambda` (DPS default 0.1).

    Returns:
        The posterior over `batch_shape x p` weights.

    Raises:
        InputDataError: On non-finite values, wrong shapes or dtypes, negative
            weights or non-positive hyperparameters.
    """
    X = _check_features(X)
    y = _check_rows(y, X.shape[:-1], "y", 0.0).to(X.device)
    w = _check_rows(weights, X.shape[:-1], "weights", 1.0).to(X.device)
    sigma = _positive(noise_std, "noise_std")
    lam = _positive(prior_precision, "prior_precision")
    prior_sd = 1.0 / math.sqrt(lam)
    Xw = X * prior_sd  # batch x m x p, whitened rows
    b = (Xw.transpose(-1, -2) @ (w * y).unsqueeze(-1)).squeeze(-1) / sigma**2
    v_mean, R = _gaussian_whitened(Xw, b, w / sigma**2)
    return LinearPosterior(mean=prior_sd * v_mean, scale_tril=prior_sd * R)


def _logistic_objective(
    v: Tensor, Xs: Tensor, w: Tensor, likelihood: ComparisonLikelihood
) -> tuple[Tensor, Tensor, Tensor]:
    """Negative log posterior in whitened space, its gradient and curvature terms."""
    z = (Xs @ v.unsqueeze(-1)).squeeze(-1)  # batch x m
    log_g, d1, curv = likelihood.link_terms(z)
    f = 0.5 * (v * v).sum(-1) - (w * log_g).sum(-1)
    grad = v - (Xs.transpose(-1, -2) @ (w * d1).unsqueeze(-1)).squeeze(-1)
    return f, grad, w * curv


def _gradient_done(
    grad: Tensor, v: Tensor, Xs: Tensor, w: Tensor, likelihood: ComparisonLikelihood, tol: float
) -> bool:
    """Below ``tol``, or at the rounding floor of the gradient's own terms (huge scales)."""
    z = (Xs @ v.unsqueeze(-1)).squeeze(-1)
    d1 = likelihood.link_terms(z)[1]
    terms = v.abs() + (Xs.abs().transpose(-1, -2) @ (w * d1.abs()).unsqueeze(-1)).squeeze(-1)
    floor = 64 * torch.finfo(torch.float64).eps * terms
    return bool(((grad.abs() < tol) | (grad.abs() <= floor)).all())


def bayesian_logistic_regression(
    X: Tensor,
    weights: Tensor | None = None,
    *,
    likelihood: ComparisonLikelihood | None = None,
    kinds: Tensor | None = None,
    prior_cov: float | Tensor = 1.0,
    init: Tensor | None = None,
    tol: float = 1e-10,
    max_iter: int = 100,
) -> LinearPosterior:
    r"""Laplace approximation to :math:`r` with :math:`P(\text{row}) = g(x^\top r / s)`.

    Rows are oriented winner minus loser. The mode of
    :math:`\tfrac12 r^\top \Sigma_0^{-1} r - \sum_k w_k \log g(x_k^\top r / s_k)`
    is found by batched Newton with step halving (in whitened coordinates
    :math:`r = L_0 v`); the covariance is :math:`H^{-1}` with
    :math:`H = \Sigma_0^{-1} + X^\top \mathrm{diag}(w\, \kappa / s^2) X` at the
    mode, :math:`\kappa = -(\log g)''`. The labels and the curvature use the
    same scale, so the reference's label-scale bug (docs/algorithms.md §5.3) is not
    reproduced.

    Args:
        X: `batch_shape x m x p` rows ``x(winner) - x(loser)``.
        weights: `batch_shape x m` non-negative row weights (0: padding).
        likelihood: The link and noise (default ``LogisticLikelihood(noise=1.0)``;
            a ``ProbitLikelihood`` gives probit regression).
        kinds: `batch_shape x m` long ``ComparisonKind`` of each row (default 0).
        prior_cov: Prior covariance :math:`\Sigma_0`: a float (times ``I``) or
            `(batch_shape) x p x p`.
        init: `batch_shape x p` starting weights (warm start; default 0).
        tol: Stop when every gradient entry (whitened) is below it in absolute
            value, or at the rounding floor of its terms (64 eps times the sum of
            their absolute values; reached only for extreme scales).
        max_iter: Newton iteration limit (a ``ConvergenceWarning`` if reached).

    Returns:
        The Laplace posterior over `batch_shape x p` weights.

    Raises:
        InputDataError: On bad shapes, dtypes, values or hyperparameters.
        ModelFittingError: If Newton produces a non-finite iterate.
    """
    X = _check_features(X)
    rows = X.shape[:-1]
    w = _check_rows(weights, rows, "weights", 1.0).to(X.device)
    likelihood = LogisticLikelihood(noise=1.0) if likelihood is None else likelihood
    if not isinstance(likelihood, ComparisonLikelihood):
        raise InputDataError(
            f"likelihood must be a ComparisonLikelihood, got {type(likelihood).__name__}"
        )
    if kinds is None:
        kinds = torch.zeros(rows, dtype=torch.long, device=X.device)
    if not isinstance(kinds, Tensor) or kinds.dtype not in (torch.int64, torch.int32):
        raise InputDataError("kinds must be a long tensor of ComparisonKind values")
    if kinds.shape != rows:
        raise InputDataError(f"kinds must have shape {tuple(rows)}, got {tuple(kinds.shape)}")
    if kinds.numel() and (int(kinds.min()) < 0 or int(kinds.max()) >= NUM_KINDS):
        raise InputDataError(f"kinds must be ComparisonKind values in [0, {NUM_KINDS})")
    max_iter = check_count(max_iter, "max_iter")
    tol = _positive(tol, "tol")
    p = X.shape[-1]
    L0 = _prior_root(prior_cov, p, X)
    scale = likelihood.scale(kinds.long()).to(X)  # batch x m
    Xs = (X @ L0) / scale.unsqueeze(-1)  # batch x m x p, whitened and scaled rows
    batch = broadcast_batch(X=Xs.shape[:-2], prior_cov=L0.shape[:-2])
    if init is None:
        v = torch.zeros((*batch, p), dtype=torch.float64, device=X.device)
    else:
        init = _check_features(init.unsqueeze(-2), "init").squeeze(-2)
        try:
            fits = torch.broadcast_shapes(init.shape[:-1], batch) == batch
        except RuntimeError:
            fits = False
        if not fits:
            raise InputDataError(
                f"init must be `batch_shape x p` with batch_shape {tuple(batch)}, got "
                f"{tuple(init.shape)}"
            )
        if init.shape[-1] != p:
            raise InputDataError(f"init must be `batch_shape x {p}`, got {tuple(init.shape)}")
        L0b = L0.expand((*batch, p, p))
        v = torch.linalg.solve_triangular(
            L0b, init.expand((*batch, p)).unsqueeze(-1), upper=False
        ).squeeze(-1)
    Xs = Xs.expand(batch + Xs.shape[-2:])
    w = w.expand(batch + w.shape[-1:])
    eye = torch.eye(p, dtype=torch.float64, device=X.device)
    f, grad, curv = _logistic_objective(v, Xs, w, likelihood)
    converged = False
    for _ in range(max_iter):
        if _gradient_done(grad, v, Xs, w, likelihood, tol):
            converged = True
            break
        H = eye + Xs.transpose(-1, -2) @ (curv.unsqueeze(-1) * Xs)  # batch x p x p
        L = _safe_cholesky(H, "the Newton Hessian")
        step = torch.cholesky_solve(grad.unsqueeze(-1), L).squeeze(-1)  # batch x p
        t = torch.ones(batch, dtype=torch.float64, device=X.device)
        slack = 64 * torch.finfo(torch.float64).eps * (1.0 + f.abs())
        for _ in range(50):  # step halving, per batch element
            v_new = v - t.unsqueeze(-1) * step
            f_new, grad_new, curv_new = _logistic_objective(v_new, Xs, w, likelihood)
            bad = ~(f_new <= f + slack)
            if not bad.any():
                break
            t = torch.where(bad, 0.5 * t, t)
        if not torch.isfinite(v_new).all():
            raise ModelFittingError("Newton produced non-finite weights")
        v, f, grad, curv = v_new, f_new, grad_new, curv_new
    if not converged and not _gradient_done(grad, v, Xs, w, likelihood, tol):
        warnings.warn(
            f"bayesian_logistic_regression: Newton stopped after {max_iter} iterations "
            f"with max |gradient| {float(grad.abs().amax()):.2e} > tol {tol:.1e}",
            ConvergenceWarning,
            stacklevel=2,
        )
    H = eye + Xs.transpose(-1, -2) @ (curv.unsqueeze(-1) * Xs)
    R = _root_of_inverse(H)
    return LinearPosterior(mean=(L0 @ v.unsqueeze(-1)).squeeze(-1), scale_tril=L0 @ R)


def gp_regression_credit(
    X: Tensor,
    y: Tensor,
    weights: Tensor | None = None,
    *,
    prior_cov: Tensor | float = 0.1 + 1e-3,
    noise_var: float = 1e-5,
    jitter: float = 1e-7,
) -> LinearPosterior:
    r"""DPS "GP regression" credit assignment over the utility vector :math:`r`.

    Each row is one trajectory's features (visit counts) and ``y`` its label;
    the model is :math:`y = x^\top r + N(0, \sigma_\epsilon^2 / w)` with prior
    :math:`r \sim N(0, K)`. The posterior equals the reference's
    :math:`\mu = K X^\top (X K X^\top + \sigma_\epsilon^2 I)^{-1} y`,
    :math:`\Sigma = K - K X^\top (X K X^\top + \sigma_\epsilon^2 I)^{-1} X K +
    \text{jitter}\, I`; it is computed in weight space (`p x p`), where rows of
    weight 0 drop out exactly. Labels are the caller's; DPS uses +0.5 for the
    preferred and -0.5 for the other trajectory (see
    ``GPRegressionCreditUtility``).

    Args:
        X: `batch_shape x m x p` trajectory features.
        y: `batch_shape x m` labels.
        weights: `batch_shape x m` non-negative row weights (default 1).
        prior_cov: :math:`K` over features, float (times ``I``) or `p x p`
            (DPS default: kernel variance 0.1 plus kernel noise 1e-3).
        noise_var: Label noise :math:`\sigma_\epsilon^2` (DPS default 1e-5).
        jitter: Added to the posterior covariance diagonal (DPS: 1e-7; 0 allowed).

    Returns:
        The posterior over `batch_shape x p` weights.

    Raises:
        InputDataError: On bad shapes, dtypes, values or hyperparameters.
    """
    X = _check_features(X)
    y = _check_rows(y, X.shape[:-1], "y", 0.0).to(X.device)
    w = _check_rows(weights, X.shape[:-1], "weights", 1.0).to(X.device)
    s2 = _positive(noise_var, "noise_var")
    if not (isinstance(jitter, int | float) and math.isfinite(jitter) and jitter >= 0):
        raise InputDataError(f"jitter must be a finite float >= 0, got {jitter!r}")
    p = X.shape[-1]
    L0 = _prior_root(prior_cov, p, X)
    Xw = X @ L0  # batch x m x p
    b = (Xw.transpose(-1, -2) @ (w * y).unsqueeze(-1)).squeeze(-1) / s2
    v_mean, R = _gaussian_whitened(Xw, b, w / s2)
    mean = (L0 @ v_mean.unsqueeze(-1)).squeeze(-1)
    root = L0 @ R
    if jitter > 0:
        eye = torch.eye(p, dtype=torch.float64, device=X.device)
        cov = root @ root.transpose(-1, -2) + jitter * eye
        root, info = torch.linalg.cholesky_ex(cov)
        if (info != 0).any():
            raise ModelFittingError("Cholesky of the GP-regression covariance failed")
    return LinearPosterior(mean=mean, scale_tril=root)
