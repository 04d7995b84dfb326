r"""Credit assignment for DPS: from trajectory preferences to a utility posterior.

A thin adapter over the kernels of :mod:`prefopt.models.linear` and
:mod:`prefopt.models.laplace`, with the reference defaults (docs/algorithms.md §5.3).
Observations are stored as `runs x m x p` visit-count features of the
preferred (``winners``) and the other (``losers``) trajectory with a weight per
row (0: padding or a tie).

=================  ==========================================================
name               model
=================  ==========================================================
``blr``            Bayesian linear regression on rows :math:`x_w - x_l` with
                   :math:`y = 0.5`; :math:`\sigma = 0.5`, :math:`\lambda = 0.1`.
``logistic``       Bayesian logistic regression (Laplace, weight-space Newton)
                   on :math:`x_w - x_l`, :math:`P = \sigma(x^\top r / 2)` (the
                   likelihood the reference code fits with its labels
                   :math:`\pm 0.5`) with the matching Hessian, so without the
                   reference's 4x overstated curvature; prior :math:`N(0, I)`.
``gpr``            GP regression on the single trajectories, labels +0.5
                   (preferred) / -0.5; :math:`K = (0.1 + 10^{-3}) I`,
                   :math:`\sigma_\epsilon^2 = 10^{-5}`.
``gp-preference``  Preference GP (Laplace core, dense rows :math:`x_w - x_l`),
                   :math:`P = \sigma(x^\top r / 2)`, :math:`K = (1 + 10^{-3}) I`
                   (kernel lengthscale 0).
=================  ==========================================================

With the RiverSwim kernel (lengthscale 0) ``gp-preference`` is the same model
as ``logistic`` up to the prior variance (1.001 vs 1), computed in the dual
(`m x m`) instead of weight space (`p x p`), as the reference README says.

**The logistic link scale.** With :math:`u = r / c` the model
:math:`\sigma(x^\top r / c)`, :math:`r \sim N(0, v I)` is
:math:`\sigma(x^\top u)`, :math:`u \sim N(0, v / c^2\, I)`: only
:math:`\sqrt{v} / c` matters, so the reference docstring's reading (labels
:math:`\pm 1`, ``CreditModel("logistic", logistic_noise=1.0)``) is the default
with prior variance 4. It looks correctly specified for a ``logistic:1`` user,
:math:`P = \sigma(R_w - R_l)`, but the user compares *realized* returns, and
given the visit counts the return still varies (RiverSwim's reward at the far
right is a coin flip per step): for the optimal policy its standard deviation
given :math:`x` is about 2.0 per trajectory, so the difference of two has
variance :math:`s^2 \approx 8`. Matching the variance of the logistic-plus-
Gaussian noise with a single logistic gives the effective scale
:math:`c \approx \sqrt{1/\beta^2 + 3 s^2 / \pi^2} \approx 1.8` for slope
:math:`\beta = 1` (1.5 for slope 1000, 2.5 for slope 0.5), so :math:`c = 2` is
the (approximately) well specified scale and :math:`c = 1` is overconfident
(the RiverSwim regrets of both are in ``benchmarks/bench_dps.py``).

**Imitating the reference.** The reference code fits the default's likelihood
and prior (so the same posterior mean) but with the Hessian of labels
:math:`\pm 1`, 4x the likelihood's curvature: ``curvature_scale=4`` reproduces
its covariance :math:`(\Sigma_0^{-1} + 4 X^\top W X / c^2)^{-1}` exactly (and
its posterior to the tolerance of its L-BFGS-B); ``cov_scale=0.25`` (the whole
covariance divided by 4) is the cruder version (docs/algorithms.md §5.3). Both
sample from an overconfident posterior, which in RiverSwim exploits sooner and,
for moderate noise, has less regret (``benchmarks/bench_dps.py``). Neither is a
default: the narrower spread is a bug, not a model of the user.

The defaults are the reference presets of :mod:`prefopt.models.presets`
(``DPS_BLR``, ``DPS_LOGISTIC``, ``DPS_GPR``, ``DPS_GP_PREFERENCE``), read from there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError, ModelFittingError
from prefopt.models.laplace import DenseObservations, find_mode, posterior_moments
from prefopt.models.likelihoods import LogisticLikelihood
from prefopt.models.linear import (
    LinearPosterior,
    bayesian_linear_regression,
    bayesian_logistic_regression,
    gp_regression_credit,
)
from prefopt.models.presets import DPS_BLR, DPS_GP_PREFERENCE, DPS_GPR, DPS_LOGISTIC

__all__ = ["CREDIT_MODELS", "CreditModel", "make_credit"]

CREDIT_MODELS = ("blr", "logistic", "gpr", "gp-preference")


@dataclass(frozen=True)
class CreditModel:
    r"""A credit-assignment model with its hyperparameters (reference defaults).

    Attributes:
        name: One of :data:`CREDIT_MODELS`.
        noise_std: BLR observation noise :math:`\sigma`.
        prior_precision: BLR prior precision :math:`\lambda`.
        logistic_prior_cov: Logistic-regression prior variance :math:`\Sigma_0 = c I`.
        logistic_noise: Logistic-regression link scale :math:`c` in
            :math:`\sigma(x^\top r / c)` (2: the reference's labels ±0.5).
        gpr_prior_cov: GP-regression prior variance (kernel variance + kernel noise).
        gpr_noise_var: GP-regression label noise :math:`\sigma_\epsilon^2`.
        gp_prior_cov: GP-preference prior variance (kernel variance + kernel noise).
        gp_noise: GP-preference link scale :math:`c`.
        cov_scale: Multiplier of the posterior covariance used for sampling (the
            reference logistic model's ``cov_scale``; 1 is the Bayesian
            posterior, 0.25 mimics the reference's 4x overstated Hessian).
        curvature_scale: ``logistic`` only: multiplier of the likelihood's
            curvature in the Laplace precision (1: the Laplace approximation; 4:
            the reference code's label-scale bug, reproduced exactly).
    """

    name: str = "blr"
    noise_std: float = DPS_BLR.params["noise_std"]
    prior_precision: float = DPS_BLR.params["prior_precision"]
    logistic_prior_cov: float = DPS_LOGISTIC.params["prior_cov"]
    logistic_noise: float = 2.0  # the reference's labels ±0.5 (as DPS_GP_PREFERENCE's noise)
    gpr_prior_cov: float = DPS_GPR.params["kernel_variance"] + DPS_GPR.params["kernel_noise"]
    gpr_noise_var: float = DPS_GPR.params["noise_var"]
    gp_prior_cov: float = DPS_GP_PREFERENCE.outputscale + DPS_GP_PREFERENCE.nugget
    gp_noise: float = DPS_GP_PREFERENCE.noise
    cov_scale: float = 1.0
    curvature_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.name not in CREDIT_MODELS:
            raise InputDataError(
                f"unknown credit model {self.name!r}; expected one of {CREDIT_MODELS}"
            )
        if not (math.isfinite(self.cov_scale) and self.cov_scale > 0):
            raise InputDataError(f"cov_scale must be positive, got {self.cov_scale}")
        if not (math.isfinite(self.curvature_scale) and self.curvature_scale > 0):
            raise InputDataError(f"curvature_scale must be positive, got {self.curvature_scale}")
        if self.curvature_scale != 1.0 and self.name != "logistic":
            raise InputDataError(
                f"curvature_scale applies to the 'logistic' model only, got {self.name!r}"
            )

    def prior(self, runs: int, p: int) -> LinearPosterior:
        """The prior over `runs x p` utilities (before any preference)."""
        var = {
            "blr": 1.0 / self.prior_precision,
            "logistic": self.logistic_prior_cov,
            "gpr": self.gpr_prior_cov + 1e-7,
            "gp-preference": self.gp_prior_cov,
        }[self.name]
        eye = torch.eye(p, dtype=torch.float64).expand(runs, p, p)
        return LinearPosterior(torch.zeros(runs, p, dtype=torch.float64), math.sqrt(var) * eye)

    def fit(
        self,
        winners: Tensor,
        losers: Tensor,
        weights: Tensor,
        *,
        warm_start: Tensor | None = None,
    ) -> tuple[LinearPosterior, Tensor | None]:
        r"""Posterior over utilities given all preferences so far (refit from scratch).

        Args:
            winners: `runs x m x p` features of the preferred trajectories.
            losers: `runs x m x p` features of the other trajectories.
            weights: `runs x m` row weights (0: padding or tie).
            warm_start: The state returned by the previous call (Newton warm start
                for ``logistic`` and ``gp-preference``), or ``None``.

        Returns:
            ``(posterior, state)``: the `runs x p` posterior (covariance times
            ``cov_scale``) and a warm-start state to pass to the next call.
        """
        post, state = self._fit(winners, losers, weights, warm_start)
        if self.cov_scale != 1.0:
            root = math.sqrt(self.cov_scale) * post.scale_tril
            post = LinearPosterior(post.mean, root)
        return post, state

    def _fit(
        self,
        winners: Tensor,
        losers: Tensor,
        weights: Tensor,
        warm_start: Tensor | None,
    ) -> tuple[LinearPosterior, Tensor | None]:
        runs, m, p = winners.shape
        if losers.shape != winners.shape or weights.shape != (runs, m):
            raise InputDataError(
                f"expected winners/losers `runs x m x p` and weights `runs x m`, got "
                f"{tuple(winners.shape)}, {tuple(losers.shape)}, {tuple(weights.shape)}"
            )
        if m == 0:
            return self.prior(runs, p), None
        diff = winners - losers  # runs x m x p
        if self.name == "blr":
            y = torch.full((runs, m), 0.5, dtype=torch.float64)
            post = bayesian_linear_regression(
                diff,
                y,
                weights,
                noise_std=self.noise_std,
                prior_precision=self.prior_precision,
            )
            return post, None
        if self.name == "logistic":
            post = bayesian_logistic_regression(
                diff,
                weights,
                likelihood=LogisticLikelihood(noise=self.logistic_noise),
                prior_cov=self.logistic_prior_cov,
                init=warm_start,
            )
            if self.curvature_scale != 1.0:
                post = self._rescaled_curvature(diff, weights, post.mean)
            return post, post.mean
        if self.name == "gpr":
            X = torch.cat([winners, losers], dim=-2)  # runs x 2m x p
            y = torch.cat([torch.full((runs, m), 0.5), torch.full((runs, m), -0.5)], dim=-1).to(
                torch.float64
            )
            w = torch.cat([weights, weights], dim=-1)
            post = gp_regression_credit(
                X, y, w, prior_cov=self.gpr_prior_cov, noise_var=self.gpr_noise_var
            )
            return post, None
        return self._fit_gp_preference(diff, weights, warm_start)

    def _rescaled_curvature(self, diff: Tensor, weights: Tensor, mean: Tensor) -> LinearPosterior:
        r"""Laplace posterior at the mode with the likelihood curvature times ``curvature_scale``.

        :math:`H = I / v + s\, X^\top \mathrm{diag}(w \kappa) X / c^2` with
        :math:`\kappa = \sigma(z) \sigma(-z)`, :math:`z = x^\top \mu / c`.

        Args:
            diff: `runs x m x p` rows :math:`x_w - x_l`.
            weights: `runs x m` row weights.
            mean: `runs x p` posterior mode :math:`\mu`.

        Returns:
            The `runs x p` posterior :math:`N(\mu, H^{-1})`.
        """
        c = self.logistic_noise
        z = (diff @ mean.unsqueeze(-1)).squeeze(-1) / c  # runs x m
        kappa = weights * torch.sigmoid(z) * torch.sigmoid(-z)
        p = diff.shape[-1]
        eye = torch.eye(p, dtype=torch.float64)
        H = eye / self.logistic_prior_cov + (self.curvature_scale / c**2) * (
            diff.transpose(-1, -2) @ (kappa.unsqueeze(-1) * diff)
        )
        root = _safe_cholesky(H)
        cov = torch.cholesky_inverse(root)
        return LinearPosterior(mean, _safe_cholesky(cov))

    def _fit_gp_preference(
        self, diff: Tensor, weights: Tensor, warm_start: Tensor | None
    ) -> tuple[LinearPosterior, Tensor]:
        runs, m, p = diff.shape
        K = self.gp_prior_cov * torch.eye(p, dtype=torch.float64).expand(runs, p, p)
        obs = DenseObservations(diff, torch.full((runs, m), self.gp_noise, dtype=torch.float64))
        init = None
        if warm_start is not None and warm_start.shape[-1] <= m:
            init = torch.nn.functional.pad(warm_start, (0, m - warm_start.shape[-1]))
        state = find_mode(obs.gram(K), LogisticLikelihood(noise=1.0), weights, init=init)
        mean, cov = posterior_moments(state, obs.cross(K), K)
        return LinearPosterior(mean, _safe_cholesky(cov)), state.beta


def _safe_cholesky(cov: Tensor) -> Tensor:
    """Lower Cholesky factor with a growing jitter if needed."""
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    L, info = torch.linalg.cholesky_ex(cov)
    jitter = 1e-12
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype)
    while bool((info > 0).any()):
        if jitter > 1e-6:
            raise ModelFittingError("posterior covariance is not positive definite")
        L, info = torch.linalg.cholesky_ex(cov + jitter * eye)
        jitter *= 10.0
    return L


def make_credit(spec: str | CreditModel) -> CreditModel:
    """A credit model by name: ``blr``, ``logistic``, ``gpr`` or ``gp-preference``.

    Raises:
        InputDataError: On an unknown name.
    """
    if isinstance(spec, CreditModel):
        return spec
    if not isinstance(spec, str):
        raise InputDataError(f"credit model must be a name, got {type(spec).__name__}")
    name = spec.strip().lower().replace("_", "-")
    aliases = {"linear": "blr", "gp": "gp-preference", "gp-pref": "gp-preference"}
    return CreditModel(aliases.get(name, name))
