r"""Bayesian linear utility models behind BoTorch's ``Model`` API.

The utility is :math:`u(x) = \phi(x)^\top r` with a Gaussian posterior over the
``p`` weights :math:`r` from :mod:`prefopt.models.linear.posterior`. ``posterior(X)``
returns a ``GPyTorchPosterior`` whose covariance is
``RootLinearOperator(Phi(X) @ scale_tril)``: its ``base_sample_shape`` ends in
``p``, so one base sample is one weight draw and gives one consistent linear
function on any candidate set (what DPS and CoSpar-style sampling need), with
no Cholesky of a rank-deficient ``q x q`` matrix.

Data follow BoTorch's ``PairwiseGP``: ``datapoints`` (`batch_shape x n x d`)
and ``comparisons`` (`batch_shape x m x 2` long, row ``[w, l]`` means
``w ≻ l``), plus per-comparison ``weights`` (0 = padding) and ``kinds``.
Hence ``AnalyticExpectedUtilityOfBestOption``, ``qExpectedUtilityOfBestOption``,
``MaxPosteriorSampling`` and ``optimize_acqf`` work unchanged.

- :class:`BayesianLinearRegressionUtility` (DPS "BLR"): rows
  :math:`\phi(x_w) - \phi(x_l)`, target :math:`+0.5`.
- :class:`BayesianLogisticUtility`: logistic or probit likelihood of the
  rows :math:`\phi(x_w) - \phi(x_l)`, Laplace in weight space.
- :class:`GPRegressionCreditUtility` (DPS "GP regression"): see its label
  convention.

Noise and prior scale are fixed hyperparameters: for a linear utility seen
only through comparisons, the scale of :math:`r` and the noise are not jointly
identifiable, so nothing here is fitted by ``fit_gpytorch_mll``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from botorch.models.deterministic import GenericDeterministicModel
from botorch.models.model import FantasizeMixin, Model
from botorch.posteriors.gpytorch import GPyTorchPosterior
from linear_operator.operators import RootLinearOperator
from torch import Tensor

from prefopt.data import (
    check_new_observations,
    check_weights_and_kinds,
    per_comparison,
    validate_comparisons,
    validate_points,
)
from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.models.likelihoods import ComparisonLikelihood, LogisticLikelihood
from prefopt.models.linear.posterior import (
    LinearPosterior,
    RootMultivariateNormal,
    bayesian_linear_regression,
    bayesian_logistic_regression,
    gp_regression_credit,
)
from prefopt.validation import as_index_tensor, as_tensor, broadcast_batch

__all__ = [
    "BayesianLinearRegressionUtility",
    "BayesianLinearUtility",
    "BayesianLogisticUtility",
    "GPRegressionCreditUtility",
]

FeatureMap = Callable[[Tensor], Tensor]


def _identity(X: Tensor) -> Tensor:
    return X


class BayesianLinearUtility(Model, FantasizeMixin):
    r"""Base class: a linear utility with a Gaussian posterior over its weights.

    Subclasses implement :meth:`_fit`. The fitted posterior is kept in buffers
    (so ``.to()`` moves it) and exposed as :attr:`weight_posterior`.
    """

    likelihood: ComparisonLikelihood | None = None
    datapoints: Tensor
    comparisons: Tensor
    weights: Tensor
    kinds: Tensor
    weight_mean: Tensor
    weight_scale_tril: Tensor
    feature_map: FeatureMap

    def __init__(
        self,
        datapoints: Tensor,
        comparisons: Tensor | None = None,
        weights: Tensor | None = None,
        kinds: Tensor | None = None,
        *,
        feature_map: FeatureMap | None = None,
    ) -> None:
        r"""Validate the data and fit the weight posterior.

        Args:
            datapoints: `batch_shape x n x d` actions (``n`` may be 0).
            comparisons: `batch_shape x m x 2` long ``[winner, loser]`` indices
                into ``datapoints`` (default: none, giving the prior).
            weights: `batch_shape x m` non-negative weights (0 = padding).
            kinds: `batch_shape x m` long ``ComparisonKind`` values.
            feature_map: Batched callable (or ``Module``) from `... x d` inputs
                to `... x p` features; identity by default.

        Raises:
            InputDataError: On bad points, indices, weights or kinds.
        """
        super().__init__()
        X = validate_points(datapoints, min_points=0).to(torch.float64)
        if comparisons is None:
            comparisons = torch.zeros(*X.shape[:-2], 0, 2, dtype=torch.long)
        comparisons = as_index_tensor(comparisons, "comparisons")
        weights = None if weights is None else as_tensor(weights, "weights")
        comparisons = comparisons.to(X.device)
        shape = comparisons.shape[:-1] if comparisons.dim() >= 2 else comparisons.shape
        if weights is None:
            weights = torch.ones(shape, dtype=torch.float64, device=X.device)
        if kinds is None:
            kinds = torch.zeros(shape, dtype=torch.long, device=X.device)
        if not isinstance(weights, Tensor) or not weights.is_floating_point():
            raise InputDataError("weights must be a floating tensor, one per comparison")
        if comparisons.dim() < 2 or comparisons.shape[-1] != 2:
            validate_comparisons(comparisons, X.shape[-2])  # raises the shape error
        kinds = per_comparison(kinds, comparisons.shape[:-1], "kinds")
        check_weights_and_kinds(weights, kinds, comparisons.shape[:-1])
        comparisons = validate_comparisons(comparisons, X.shape[-2], weights)
        batch = broadcast_batch(datapoints=X.shape[:-2], comparisons=comparisons.shape[:-2])
        self.feature_map = _identity if feature_map is None else feature_map
        self.register_buffer("datapoints", X.expand(*batch, *X.shape[-2:]))
        self.register_buffer("comparisons", comparisons.expand(*batch, *shape[-1:], 2))
        self.register_buffer("weights", weights.to(X).expand(*batch, *shape[-1:]))
        self.register_buffer("kinds", kinds.long().expand(*batch, *shape[-1:]))
        self._fit_kwargs: dict[str, Any] = {}

    def _set_posterior(self, post: LinearPosterior) -> None:
        self.register_buffer("weight_mean", post.mean)
        self.register_buffer("weight_scale_tril", post.scale_tril)

    # ------------------------------------------------------------------ data

    def features(self, X: Tensor) -> Tensor:
        """`... x q x p` features of `... x q x d` inputs."""
        if X.shape[-1] != self.datapoints.shape[-1]:
            raise InputDataError(
                f"X must be `batch_shape x q x {self.datapoints.shape[-1]}`, got {tuple(X.shape)}"
            )
        Phi = self.feature_map(X.to(self.datapoints))
        if Phi.shape[:-1] != X.shape[:-1]:
            raise InputDataError(
                f"feature_map must map `... x d` to `... x p`; {tuple(X.shape)} gave "
                f"{tuple(Phi.shape)}"
            )
        return Phi

    def _pair_features(self) -> tuple[Tensor, Tensor]:
        """`batch_shape x m x p` features of each comparison's winner and loser."""
        Phi = self.features(self.datapoints)  # batch x n x p
        idx = self.comparisons.unsqueeze(-1).expand(*self.comparisons.shape, Phi.shape[-1])
        # batch x m x 2 x p, via batch x (2m) x p
        flat = idx.reshape(*idx.shape[:-3], -1, idx.shape[-1])
        both = Phi.gather(-2, flat).reshape(idx.shape)
        return both[..., 0, :], both[..., 1, :]

    @property
    def train_inputs(self) -> tuple[Tensor]:
        """``(datapoints,)``, as BoTorch utilities expect."""
        return (self.datapoints,)

    @property
    def train_targets(self) -> Tensor:
        """The comparisons."""
        return self.comparisons

    @property
    def weight_posterior(self) -> LinearPosterior:
        """The Gaussian posterior over the `batch_shape x p` weights."""
        return LinearPosterior(mean=self.weight_mean, scale_tril=self.weight_scale_tril)

    @property
    def batch_shape(self) -> torch.Size:
        """The model batch shape (of the data and the weight posterior)."""
        return self.weight_mean.shape[:-1]

    @property
    def num_outputs(self) -> int:
        """One utility output."""
        return 1

    # ---------------------------------------------------------- posterior

    def posterior(  # type: ignore[override]
        self,
        X: Tensor,
        output_indices: list[int] | None = None,
        observation_noise: bool | Tensor = False,
        posterior_transform: Any = None,
        **kwargs: Any,
    ) -> GPyTorchPosterior:
        r"""Posterior of the utility at ``X``.

        Args:
            X: `batch_shape x q x d` inputs (broadcast against the model batch).
            output_indices: Must be ``None`` or ``[0]``.
            observation_noise: Ignored: the utility has no observation noise.
            posterior_transform: Optional ``PosteriorTransform``.

        Returns:
            A ``GPyTorchPosterior`` of shape `batch_shape x q x 1` whose
            covariance is ``RootLinearOperator(Phi(X) @ scale_tril)``.
        """
        if output_indices is not None and list(output_indices) != [0]:
            raise UnsupportedError(f"one output only; got output_indices={output_indices}")
        Phi = self.features(validate_points(X, "X"))  # batch x q x p
        mean = (Phi @ self.weight_mean.unsqueeze(-1)).squeeze(-1)  # batch x q
        root = Phi @ self.weight_scale_tril  # batch x q x p
        mean = mean.expand(root.shape[:-1])
        post = GPyTorchPosterior(RootMultivariateNormal(mean, RootLinearOperator(root)))
        return post if posterior_transform is None else posterior_transform(post)

    def sample_utility(self, generator: torch.Generator | None = None) -> GenericDeterministicModel:
        r"""One posterior draw of the utility as a deterministic BoTorch model.

        Args:
            generator: Random number generator for the weight draw.

        Returns:
            A ``GenericDeterministicModel`` mapping `batch_shape x q x d` to
            `batch_shape x q x 1` with the drawn weights (one draw per model batch).
        """
        r = self.weight_posterior.sample(1, generator=generator)[0]  # batch x p
        feature = self.features

        def f(X: Tensor) -> Tensor:
            return feature(X) @ r.unsqueeze(-1)

        return GenericDeterministicModel(f, num_outputs=1, batch_shape=self.batch_shape)

    # --------------------------------------------------------- conditioning

    def _warm_start(self) -> dict[str, Any]:
        return {}

    def condition_on_observations(self, X: Tensor, Y: Tensor, **kwargs: Any) -> Any:
        r"""A new model with ``X`` appended and comparisons ``Y`` added.

        Follows ``PairwiseGP``: ``Y`` holds comparisons with local indices into
        ``X``; they are shifted by ``n``. Only comparisons (e.g. from BoTorch's
        pairwise samplers for ``fantasize``) are accepted. ``Y`` may carry extra
        leading (fantasy) batch dimensions; the result is a batched model. The
        original model is left untouched.

        Args:
            X: `batch_shape x n' x d` new points.
            Y: `batch_shape' x m' x 2` long comparisons indexing ``X``.
            weights, kinds: Optional `m'` (broadcastable) weights and kinds of the
                new comparisons (default 1 and preference).

        Returns:
            A new model of the same class and hyperparameters.

        Raises:
            UnsupportedError: If ``Y`` is real-valued or not `... x 2`.
        """
        X, Y = validate_points(X, "X", min_points=0), as_tensor(Y, "Y", dtype=torch.long)
        if Y.is_floating_point() or Y.dtype == torch.bool or Y.dim() < 2 or Y.shape[-1] != 2:
            raise UnsupportedError(
                f"{type(self).__name__}.condition_on_observations expects "
                f"`... x m x 2` long comparison indices, got {Y.dtype} of shape "
                f"{tuple(Y.shape)}"
            )
        check_new_observations(X, Y, self.datapoints.shape[-1])
        X = X.to(self.datapoints)
        batch = broadcast_batch(model=self.batch_shape, X=X.shape[:-2], Y=Y.shape[:-2])
        n, m_new = self.datapoints.shape[-2], Y.shape[-2]
        data = torch.cat(
            [self.datapoints.expand(*batch, n, -1), X.expand(*batch, *X.shape[-2:])], -2
        )
        comps = torch.cat(
            [
                self.comparisons.expand(*batch, -1, 2),
                Y.long().to(self.comparisons.device).expand(*batch, m_new, 2) + n,
            ],
            -2,
        )
        ones = torch.ones(*batch, m_new, dtype=self.weights.dtype, device=X.device)
        new_w, new_k = kwargs.get("weights"), kwargs.get("kinds")
        new_w = ones if new_w is None else per_comparison(new_w, ones.shape, "weights").to(ones)
        new_k = (
            torch.zeros_like(ones, dtype=torch.long)
            if new_k is None
            else per_comparison(new_k, ones.shape, "kinds").long()
        )
        weights = torch.cat([self.weights.expand(*batch, -1), new_w], -1)
        kinds = torch.cat([self.kinds.expand(*batch, -1), new_k], -1)
        return type(self)(
            data,
            comps,
            weights,
            kinds,
            feature_map=self.feature_map,
            **self._fit_kwargs,
            **self._warm_start(),
        )


class BayesianLinearRegressionUtility(BayesianLinearUtility):
    r"""DPS "BLR" credit assignment: regression of :math:`+0.5` on
    :math:`\phi(x_w) - \phi(x_l)`
    (:func:`~prefopt.models.linear.posterior.bayesian_linear_regression`).

    ``kinds`` are stored but do not change the fit.
    """

    def __init__(
        self,
        datapoints: Tensor,
        comparisons: Tensor | None = None,
        weights: Tensor | None = None,
        kinds: Tensor | None = None,
        *,
        feature_map: FeatureMap | None = None,
        noise_std: float = 0.5,
        prior_precision: float = 0.1,
    ) -> None:
        r"""Fit the model (see :class:`BayesianLinearUtility` for the data args).

        Args:
            noise_std: Regression noise :math:`\sigma` (DPS: 0.5).
            prior_precision: Prior precision :math:`\lambda` (DPS: 0.1).
        """
        super().__init__(datapoints, comparisons, weights, kinds, feature_map=feature_map)
        self._fit_kwargs = {"noise_std": noise_std, "prior_precision": prior_precision}
        win, lose = self._pair_features()
        rows = win - lose  # batch x m x p
        y = torch.full(rows.shape[:-1], 0.5, dtype=rows.dtype, device=rows.device)
        self._set_posterior(bayesian_linear_regression(rows, y, self.weights, **self._fit_kwargs))


class BayesianLogisticUtility(BayesianLinearUtility):
    r"""Logistic or probit preference likelihood of :math:`\phi(x_w) - \phi(x_l)`,
    Laplace approximation in weight space
    (:func:`~prefopt.models.linear.posterior.bayesian_logistic_regression`).

    Each comparison's noise comes from its kind through the likelihood.
    """

    def __init__(
        self,
        datapoints: Tensor,
        comparisons: Tensor | None = None,
        weights: Tensor | None = None,
        kinds: Tensor | None = None,
        *,
        feature_map: FeatureMap | None = None,
        likelihood: ComparisonLikelihood | None = None,
        prior_cov: float | Tensor = 1.0,
        init: Tensor | None = None,
        tol: float = 1e-10,
        max_iter: int = 100,
    ) -> None:
        r"""Fit the model (see :class:`BayesianLinearUtility` for the data args).

        Args:
            likelihood: Default ``LogisticLikelihood(noise=1.0)``.
            prior_cov: Prior covariance of the weights, float or `p x p`.
            init: `batch_shape x p` warm start for Newton.
            tol: Newton gradient tolerance.
            max_iter: Newton iteration limit.
        """
        super().__init__(datapoints, comparisons, weights, kinds, feature_map=feature_map)
        likelihood = LogisticLikelihood(noise=1.0) if likelihood is None else likelihood
        self.likelihood = likelihood
        self._fit_kwargs = {
            "likelihood": likelihood,
            "prior_cov": prior_cov,
            "tol": tol,
            "max_iter": max_iter,
        }
        win, lose = self._pair_features()
        post = bayesian_logistic_regression(
            win - lose, self.weights, kinds=self.kinds, init=init, **self._fit_kwargs
        )
        self._set_posterior(post)

    def _warm_start(self) -> dict[str, Any]:
        return {"init": self.weight_mean}


class GPRegressionCreditUtility(BayesianLinearUtility):
    r"""DPS "GP regression" credit assignment
    (:func:`~prefopt.models.linear.posterior.gp_regression_credit`).

    Label convention: every comparison ``[w, l]`` adds two regression rows,
    :math:`\phi(x_w)` with label :math:`+0.5` and :math:`\phi(x_l)` with label
    :math:`-0.5`, each with the comparison's weight. This is the reference
    code's convention (labels ``pref - 0.5`` for the two trajectories), kept
    because (a) its default hyperparameters (kernel variance 0.1, noise 1e-5)
    were tuned for this label scale, so results stay comparable with the
    published numbers, and (b) labels symmetric about 0 make the fit
    invariant to which trajectory is listed first and centre the utility
    of a never-compared item at the prior mean 0. Only the sign of the
    difference matters for DPS's argmax, but the scale sets how fast the
    posterior concentrates relative to the prior. ``kinds`` do not change the
    fit.
    """

    def __init__(
        self,
        datapoints: Tensor,
        comparisons: Tensor | None = None,
        weights: Tensor | None = None,
        kinds: Tensor | None = None,
        *,
        feature_map: FeatureMap | None = None,
        prior_cov: float | Tensor = 0.1 + 1e-3,
        noise_var: float = 1e-5,
        jitter: float = 1e-7,
        label: float = 0.5,
    ) -> None:
        r"""Fit the model (see :class:`BayesianLinearUtility` for the data args).

        Args:
            prior_cov: :math:`K` over features (DPS: variance 0.1 + noise 1e-3).
            noise_var: Label noise variance (DPS: 1e-5).
            jitter: Added to the posterior covariance diagonal (DPS: 1e-7).
            label: Winner label ``+label``, loser ``-label`` (DPS: 0.5).
        """
        super().__init__(datapoints, comparisons, weights, kinds, feature_map=feature_map)
        self._fit_kwargs = {
            "prior_cov": prior_cov,
            "noise_var": noise_var,
            "jitter": jitter,
            "label": label,
        }
        win, lose = self._pair_features()
        rows = torch.cat([win, lose], -2)  # batch x 2m x p
        y = torch.cat([torch.ones_like(self.weights), -torch.ones_like(self.weights)], -1)
        post = gp_regression_credit(
            rows,
            label * y,
            torch.cat([self.weights, self.weights], -1),
            prior_cov=prior_cov,
            noise_var=noise_var,
            jitter=jitter,
        )
        self._set_posterior(post)
