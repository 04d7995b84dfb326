r"""PreferenceGP's posterior, conditioning and fantasies (BoTorch's ``Model`` API).

A base of :class:`~prefopt.models.preference_gp.PreferenceGP`. The posterior at
``q`` points is the Laplace approximation of the cached mode
(:mod:`prefopt.models.laplace`): mean :math:`C^\top \beta` and the lazy
covariance :math:`K_{**} - V^\top V`
(:class:`~prefopt.models.posterior_covariance.LaplacePosteriorCovariance`), with
the fused ``ScaleKernel(RBFKernel)`` path of :mod:`prefopt.models.rbf_gram`.
Conditioning builds a new model of the same class, warm-started from this one's
mode.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any, Self

import torch
from botorch.acquisition.objective import PosteriorTransform
from botorch.exceptions.errors import UnsupportedError as BotorchUnsupportedError
from botorch.posteriors.gpytorch import GPyTorchPosterior
from gpytorch.distributions import MultivariateNormal
from torch import Tensor

from prefopt.data import check_new_observations, per_comparison, validate_points
from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.models import laplace
from prefopt.models.posterior_covariance import LaplacePosteriorCovariance
from prefopt.models.rbf_gram import fused_posterior_root
from prefopt.validation import as_tensor, broadcast_batch

__all__ = ["PreferenceGPPosterior"]


class PreferenceGPPosterior:
    """``forward``, ``posterior``, ``condition_on_observations`` and ``fantasize``.

    A base class of :class:`~prefopt.models.preference_gp.PreferenceGP` (not a
    model on its own).
    """

    if TYPE_CHECKING:  # the model's
        _datapoints: Tensor | None
        _state: laplace.LaplaceState | None
        _warm_beta: Tensor | None
        _warm_state: laplace.LaplaceState | None
        _jitter: float
        _consolidate_rtol: float
        _consolidate_atol: float
        unconsolidated_datapoints: Tensor | None
        nugget: float
        newton_tol: float
        max_newton_iter: int
        training: bool
        likelihood: Any
        covar_module: Any
        input_transform: Any
        batch_shape: torch.Size

        def _require_data(self, what: str) -> tuple[Tensor, Tensor, Tensor, Tensor]: ...
        def _transform(self, X: Tensor) -> Tensor: ...
        def _observations(self) -> Any: ...
        def prior_covariance(self, X1: Tensor, X2: Tensor) -> Tensor: ...
        def laplace_state(self, differentiable: bool = False) -> laplace.LaplaceState: ...
        def train(self, mode: bool = True) -> Self: ...
        def __init__(self, *args: Any, **kwargs: Any) -> None: ...

    # -------------------------------------------------------------- prediction
    def forward(self, X: Tensor) -> MultivariateNormal:
        """The Laplace posterior at ``X`` (`batch x q x d`) as a MultivariateNormal.

        Without data (``PreferenceGP(None, None)``), the prior (in eval mode: in
        training mode there is nothing to fit, as ``PairwiseGP``).
        """
        if self._datapoints is None:
            if self.training:
                self._require_data("a training-mode forward pass")
            return self._prior(X)
        if self.training and X is self.unconsolidated_datapoints:
            X = self._datapoints  # m(*m.train_inputs): at the consolidated points, as PairwiseGP
        Xt = self._transform(X)
        Xtrain = self._transform(self._datapoints)
        state = self.laplace_state(differentiable=self.training)
        obs = self._observations()
        root = fused_posterior_root(self.covar_module, Xtrain, Xt, obs, self.nugget, state)
        prior_diag = None
        if root is None:  # any kernel: GPyTorch
            cross = obs.cross(self.prior_covariance(Xtrain, Xt))  # batch x m x q
            empty = cross.shape[-2] == 0  # no comparisons: the prior, nothing to whiten
            root = (cross.sum(-2), cross) if empty else laplace.posterior_root(state, cross)
        else:  # ScaleKernel(RBFKernel): k(x, x) is the outputscale
            prior_diag = self.covar_module.outputscale.unsqueeze(-1).expand(root[0].shape)
        mean, V = root
        # lazy K** - V^T V: the variance costs O(mq); samples use its exact Cholesky
        cov = LaplacePosteriorCovariance(
            self.covar_module(Xt, Xt), V, Xt, self.nugget, prior_diag=prior_diag
        )
        return MultivariateNormal(mean, cov)

    def _prior(self, X: Tensor) -> MultivariateNormal:
        """The prior at ``X`` (`batch x q x d`): mean 0, covariance :math:`k(X, X)`."""
        Xt = self._transform(X)
        V = Xt.new_zeros(*Xt.shape[:-2], 0, Xt.shape[-2])  # batch x 0 x q
        prior = LaplacePosteriorCovariance(self.covar_module(Xt, Xt), V, Xt, self.nugget)
        return MultivariateNormal(Xt.new_zeros(Xt.shape[:-1]), prior)

    def posterior(  # type: ignore[override]
        self,
        X: Tensor,
        output_indices: list[int] | None = None,
        observation_noise: bool | Tensor = False,
        posterior_transform: PosteriorTransform | None = None,
        **kwargs: Any,
    ) -> GPyTorchPosterior:
        r"""Posterior of the latent utility at ``X``.

        Args:
            X: `batch_shape' x q x d` points; batch dims broadcast with the model's.
            output_indices: Not supported (single output).
            observation_noise: Ignored: the comparison noise is a property of pairs,
                not of a single point.
            posterior_transform: Optional BoTorch posterior transform.

        Returns:
            A ``GPyTorchPosterior`` of shape `broadcast(batch_shape', batch_shape) x q x 1`.
        """
        if output_indices is not None and list(output_indices) != [0]:
            raise UnsupportedError("PreferenceGP has one output; output_indices must be None")
        X = validate_points(X, "X")
        like = self._datapoints
        if like is not None and X.shape[-1] != like.shape[-1]:
            raise InputDataError(f"X must be `... x q x {like.shape[-1]}`, got {tuple(X.shape)}")
        dtype = X.dtype if like is None else like.dtype  # (the model's dtype, as BoTorch)
        X = X.to(dtype)
        mvn = self._prior(X) if like is None else self.forward(X)
        post = GPyTorchPosterior(mvn)
        return post if posterior_transform is None else posterior_transform(post)

    # ------------------------------------------------------------- conditioning
    def condition_on_observations(self, X: Tensor, Y: Tensor, **kwargs: Any) -> Self:
        r"""A new model with ``X`` appended and comparisons ``Y`` among them added.

        Follows BoTorch's ``PairwiseGP``: ``Y`` holds long comparisons with indices
        into ``X``; they are shifted by ``n``. A leading ``num_fantasies`` dim in
        ``Y`` gives a batched model. The new model shares hyperparameters (a deep
        copy), is warm-started from this model's mode (new points start at the
        current posterior mean), and this model is left untouched.

        Args:
            X: `batch_shape x q x d` new points.
            Y: `[num_fantasies x] batch_shape x m' x 2` long comparisons into ``X``.

        Raises:
            UnsupportedError: If ``Y`` is not an integer comparison tensor.
            InputDataError: If ``Y`` indexes outside ``X``, ``X`` has another
                dimension, or ``weights``/``kinds`` (keyword arguments) do not
                give one value per new comparison.
        """
        X, Y = validate_points(X, "X", min_points=0), as_tensor(Y, "Y", dtype=torch.long)
        if Y.is_floating_point() or Y.dtype == torch.bool or Y.shape[-1] != 2:
            raise UnsupportedError(
                "PreferenceGP.condition_on_observations expects `... x m x 2` long "
                f"comparison indices into X, got {Y.dtype} of shape {tuple(Y.shape)}"
            )
        weights = kwargs.get("weights")
        kinds = kwargs.get("kinds")
        if self._datapoints is None:  # a prior-only model: X and Y become the data
            check_new_observations(X, Y, X.shape[-1])
            first = self.__class__(
                X,
                Y.long(),
                input_transform=self._copy(getattr(self, "input_transform", None)),
                weights=weights,
                kinds=kinds,
                **self._options(),
            )
            return first.train(self.training)
        _, own_comps, own_weights, own_kinds = self._require_data("conditioning")
        check_new_observations(X, Y, self._datapoints.shape[-1])
        n = self._datapoints.shape[-2]
        batch = broadcast_batch(Y=Y.shape[:-2], X=X.shape[:-2], model=self.batch_shape)
        X_all = torch.cat(
            [
                self._datapoints.expand(*batch, *self._datapoints.shape[-2:]),
                X.to(self._datapoints).expand(*batch, *X.shape[-2:]),
            ],
            dim=-2,
        )  # batch x (n + q) x d
        m_new = Y.shape[-2]
        ones = torch.ones(*batch, m_new, dtype=own_weights.dtype, device=Y.device)
        comps = torch.cat(
            [own_comps.expand(*batch, -1, 2), (Y.long() + n).expand(*batch, m_new, 2)],
            dim=-2,
        )  # batch x (m + m') x 2
        w = torch.cat(
            [
                own_weights.expand(*batch, -1),
                ones
                if weights is None
                else per_comparison(weights, ones.shape, "weights").to(ones),
            ],
            dim=-1,
        )
        k = torch.cat(
            [
                own_kinds.expand(*batch, -1),
                torch.zeros_like(ones, dtype=torch.long)
                if kinds is None
                else per_comparison(kinds, ones.shape, "kinds").long(),
            ],
            dim=-1,
        )
        new = self.__class__(X_all, comps, weights=w, kinds=k, **self._options())
        transform = self._copy(getattr(self, "input_transform", None))
        if transform is not None:  # as learned on this model's data: not refitted to X
            new.input_transform = transform.eval()
        if self._state is not None or self._warm_beta is not None:
            state = self.laplace_state()
            beta = state.beta.expand(*batch, -1)
            new._warm_beta = torch.cat([beta, torch.zeros_like(ones)], dim=-1)
            if state.chol.shape[:-2] == beta.shape[:-1]:  # its factor, bordered (find_mode)
                new._warm_state = state
        new.train(self.training)
        return new

    def _options(self) -> dict[str, Any]:
        """Constructor options of a model like this one (copies of its modules)."""
        return dict(
            likelihood=self._copy(self.likelihood),
            covar_module=self._copy(self.covar_module),
            jitter=self._jitter,
            consolidate_rtol=self._consolidate_rtol,
            consolidate_atol=self._consolidate_atol,
            nugget=self.nugget,
            newton_tol=self.newton_tol,
            max_newton_iter=self.max_newton_iter,
        )

    @staticmethod
    def _copy(module: Any) -> Any:
        return None if module is None else copy.deepcopy(module)

    def transform_inputs(self, X: Tensor, input_transform: Any = None) -> Tensor:
        """Identity: PreferenceGP applies its input transform inside ``posterior``."""
        return X

    def fantasize(
        self, X: Tensor, sampler: Any, observation_noise: Any = None, **kwargs: Any
    ) -> Self:
        """Fantasy model from a BoTorch pairwise sampler (e.g. ``PairwiseSobolQMCNormalSampler``).

        Only pairwise samplers (which return comparisons) are supported.
        """
        from botorch.sampling.pairwise_samplers import PairwiseMCSampler

        if not isinstance(sampler, PairwiseMCSampler):
            raise BotorchUnsupportedError(
                "PreferenceGP.fantasize needs a pairwise sampler such as "
                "PairwiseSobolQMCNormalSampler (it must return comparisons)"
            )
        # FantasizeMixin's, next in the model's method resolution order
        return super().fantasize(  # type: ignore[misc]
            X, sampler, observation_noise=None, **kwargs
        )
