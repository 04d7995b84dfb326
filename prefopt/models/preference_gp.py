r"""PreferenceGP: a Laplace preference Gaussian process as a BoTorch model.

The latent utility :math:`f \sim GP(0, k)` with
:math:`k(x, x') = k_\theta(x, x') + \sigma_n^2 \mathbb{1}[x = x']` (a kernel such
as ``ScaleKernel(RBFKernel)`` plus a constant nugget, as in the reference
CoSpar prior) is observed through comparisons ``[w, l]`` with likelihood
:math:`g((f_w - f_l) / s)` (:mod:`prefopt.models.likelihoods`). The posterior
is the Laplace approximation computed by :mod:`prefopt.models.laplace`, whose
Newton iterations run on the ``m x m`` comparison space and are batched over
``batch_shape``.

Differences from BoTorch's ``PairwiseGP`` (same conventions otherwise):
torch Newton on any device instead of scipy on CPU, comparisons stored by
index instead of a dense ``m x n`` matrix, a batched solve instead of a loop,
per-comparison weights (0 = padding) and kinds (preference / coactive, with
their own noise), no consolidation of near-duplicate points, warm starts in
``condition_on_observations`` and during hyperparameter fitting.

.. [Chu2005preference] W. Chu and Z. Ghahramani. Preference learning with
   Gaussian processes. ICML 2005.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import torch
from botorch.acquisition.objective import PosteriorTransform
from botorch.exceptions.errors import UnsupportedError as BotorchUnsupportedError
from botorch.models.model import FantasizeMixin, Model
from botorch.models.transforms.input import InputTransform
from botorch.posteriors.gpytorch import GPyTorchPosterior
from gpytorch.constraints import Positive
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import Kernel, RBFKernel, ScaleKernel
from gpytorch.models import GP
from gpytorch.priors import GammaPrior
from torch import Tensor

from prefopt.data import (
    check_new_observations,
    check_weights_and_kinds,
    equal_points,
    per_comparison,
    validate_comparisons,
    validate_points,
)
from prefopt.exceptions import InputDataError, InputDataWarning, UnsupportedError
from prefopt.models import laplace
from prefopt.models.likelihoods import ComparisonLikelihood, ProbitLikelihood
from prefopt.models.posterior_covariance import LaplacePosteriorCovariance
from prefopt.models.rbf_gram import fused_pair_gram, fused_posterior_root, rbf_laplace_evidence
from prefopt.validation import as_index_tensor, as_tensor, broadcast_batch, check_model_options

__all__ = ["PreferenceGP", "default_covar_module"]


_MAX_LOG = 690.0  # exp(690) ~ 1e300: far past any sensible hyperparameter, still finite


def _clamped_exp(raw: Tensor) -> Tensor:
    """``exp(raw)``, finite for any raw value (an optimizer's wild line-search step)."""
    return torch.exp(raw.clamp(max=_MAX_LOG))


def _log_positive() -> Positive:
    """A positivity constraint whose raw parameter is the log of the value."""
    return Positive(transform=_clamped_exp, inv_transform=torch.log)


def default_covar_module(dim: int, batch_shape: torch.Size = torch.Size()) -> ScaleKernel:
    r"""The default kernel: ``ScaleKernel(RBFKernel(ard))`` with robust priors.

    Inputs are expected on (roughly) the unit cube (use a ``Normalize`` input
    transform otherwise). Lengthscale prior Gamma(2.4, 2.7) (as BoTorch's
    ``PairwiseGP``), outputscale prior Gamma(2, 0.2) (mean 10): with probit
    noise (BoTorch's link) this keeps nearly noise-free data from driving the
    latent scale to infinity, where it is identified only by the prior.

    Both hyperparameters are optimized on the log scale (raw value = log of the
    value; GPyTorch's default is the inverse softplus): the fitted values are the
    same, but the outputscale, which often ends an order of magnitude above its
    initial value, is reached in about half the evidence evaluations
    (``benchmarks/bench_preference_gp.py``).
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


def _to(module: Any, like: Tensor) -> Any:
    """``module.to(like)`` unless its floating tensors already match (cheap check)."""
    for t in (*module.parameters(), *module.buffers()):
        if t.is_floating_point() and (t.dtype != like.dtype or t.device != like.device):
            return module.to(like)
    return module


class PreferenceGP(Model, GP, FantasizeMixin):
    r"""Laplace preference GP over ``batch_shape`` independent problems.

    Example:
        >>> X = torch.rand(10, 2, dtype=torch.float64)
        >>> comps = torch.tensor([[0, 1], [2, 3]])
        >>> model = PreferenceGP(X, comps)
        >>> post = model.posterior(torch.rand(5, 2, dtype=torch.float64))
        >>> post.mean.shape
        torch.Size([5, 1])
    """

    # GP is a base only because gpytorch's MarginalLogLikelihood asserts
    # isinstance(model, GP); fitting goes through LaplaceMarginalLogLikelihood.

    _datapoints: Tensor
    _comparisons: Tensor
    _weights: Tensor
    _kinds: Tensor
    nugget: float
    newton_tol: float
    max_newton_iter: int
    _cache_key: Tensor | None
    _state: laplace.LaplaceState | None
    _warm_beta: Tensor | None
    _warm_state: laplace.LaplaceState | None
    _prior_gram: Tensor | None
    _candidate_prior: Any
    _candidate_index: Tensor | None
    _rows_cache: Tensor | None
    _fixed_key: Tensor | None

    def __init__(
        self,
        datapoints: Tensor,
        comparisons: Tensor,
        *,
        weights: Tensor | None = None,
        kinds: Tensor | None = None,
        likelihood: ComparisonLikelihood | None = None,
        covar_module: Kernel | None = None,
        nugget: float = 1e-6,
        input_transform: InputTransform | None = None,
        newton_tol: float = 1e-10,
        max_newton_iter: int = 100,
        candidate_prior: Any = None,
        candidate_index: Tensor | None = None,
        warm_start: Tensor | None = None,
        warm_state: laplace.LaplaceState | None = None,
        prior_gram: Tensor | None = None,
        candidate_rows: Tensor | None = None,
    ) -> None:
        r"""Create the model.

        Args:
            datapoints: `batch_shape x n x d` float64 points.
            comparisons: `batch_shape x m x 2` long, row ``[w, l]`` means ``w ≻ l``.
            weights: `batch_shape x m` log-likelihood weights (default 1; 0 = padding).
            kinds: `batch_shape x m` :class:`~prefopt.data.ComparisonKind` values
                (default all preferences).
            likelihood: Comparison likelihood (default probit with unit noise,
                :math:`\Phi((f_w - f_l) / \sqrt 2)`: BoTorch's ``PairwiseGP`` link).
            covar_module: Kernel of the latent utility (default
                :func:`default_covar_module`).
            nugget: Constant variance :math:`\sigma_n^2 \ge 0` added where two
                inputs are equal (the reference prior's jitter term).
            input_transform: A BoTorch input transform (e.g. ``Normalize``), applied
                to the datapoints and to every ``X`` given to :meth:`posterior`.
            newton_tol: Tolerance of the Newton solver (see
                :func:`~prefopt.models.laplace.find_mode`).
            max_newton_iter: Newton iteration limit.
            candidate_prior: A :class:`~prefopt.models.sampling.CandidatePrior` of
                this kernel on a fixed candidate set containing every datapoint
                (e.g. CoSpar's grid); prior covariances are then read from it
                instead of evaluating the kernel.
            candidate_index: `batch_shape x n` indices of the datapoints in
                ``candidate_prior.candidates`` (located by exact match if omitted).
            warm_start: `batch_shape x m` dual variable to start Newton from
                (see :mod:`prefopt.models.laplace`).
            warm_state: The Laplace state of a model of the leading comparisons of
                these (e.g. the previous iteration's model of a loop that appends
                answers) under the same hyperparameters; its factor, bordered with
                the new rows, drives cheap chord steps from ``warm_start`` (see
                :func:`~prefopt.models.laplace.find_mode`). Only the work differs.
            prior_gram: `batch_shape x m x m` precomputed
                :math:`\tilde A K \tilde A^\top` for exactly these comparisons, kinds
                and (fixed) hyperparameters, e.g. updated incrementally by a loop;
                used whenever gradients are off. Rows of weight 0 may be stale.
            candidate_rows: `batch_shape x m x N` precomputed
                :math:`\tilde A K(X, X_c)` on the attached candidate set for exactly
                these comparisons and hyperparameters (e.g. kept up to date by a
                loop), used for posterior means and samples on the candidates.
        """
        super().__init__()
        datapoints = validate_points(datapoints)
        comparisons = as_index_tensor(comparisons, "comparisons")
        check_model_options(datapoints, comparisons, covar_module, newton_tol, max_newton_iter)
        if comparisons.dim() < 2:
            raise InputDataError(
                f"comparisons must be `batch_shape x m x 2`, got {tuple(comparisons.shape)}"
            )
        if not (isinstance(nugget, int | float) and 0 <= nugget < math.inf):
            raise InputDataError(f"nugget must be a finite float >= 0, got {nugget!r}")
        batch_shape = torch.broadcast_shapes(datapoints.shape[:-2], comparisons.shape[:-2])
        m = comparisons.shape[-2]
        if weights is None:
            weights = torch.ones(*batch_shape, m, dtype=datapoints.dtype, device=datapoints.device)
        if kinds is None:
            kinds = torch.zeros(*batch_shape, m, dtype=torch.long, device=datapoints.device)
        weights = per_comparison(weights, (*batch_shape, m), "weights")
        kinds = per_comparison(kinds, (*batch_shape, m), "kinds")
        comparisons = validate_comparisons(comparisons, datapoints.shape[-2], weights)
        # plain attributes (no parameters, buffers or modules) set in one go:
        # nn.Module.__setattr__ is slow, and loops build a model every iteration
        self.__dict__.update(
            _datapoints=datapoints.expand(*batch_shape, *datapoints.shape[-2:]),
            _comparisons=comparisons.expand(*batch_shape, m, 2),
            _weights=weights.to(datapoints).expand(*batch_shape, m),
            _kinds=kinds.long().expand(*batch_shape, m),
            nugget=float(nugget),
            newton_tol=newton_tol,
            max_newton_iter=max_newton_iter,
            _cache_key=None,
            _state=None,
            _warm_beta=warm_start,
            _warm_state=warm_state,
            _prior_gram=prior_gram,
            _candidate_prior=None,
            _candidate_index=None,
            _rows_cache=None,
            _fixed_key=None,
        )
        check_weights_and_kinds(self._weights, self._kinds, self._comparisons.shape[:-1])
        self.likelihood = _to(likelihood or ProbitLikelihood(noise=1.0), datapoints)
        d = datapoints.shape[-1]
        self.covar_module = _to(covar_module or default_covar_module(d), datapoints)
        if input_transform is not None:
            input_transform.to(datapoints)
            input_transform.train()
            input_transform(self._datapoints)  # learn coefficients (e.g. Normalize bounds)
            input_transform.eval()
            self.input_transform = input_transform
        if candidate_prior is not None:
            self._attach(candidate_prior, candidate_index)
        if candidate_rows is not None:
            expected = (*self.batch_shape, m, -1)
            if self._candidate_prior is None or candidate_rows.shape[:-1] != expected[:-1]:
                raise InputDataError(
                    "candidate_rows needs a candidate_prior and shape `batch_shape x m x N` "
                    f"= {expected[:-1]} x N, got {tuple(candidate_rows.shape)}"
                )
            self._rows_cache = candidate_rows
        if prior_gram is not None or candidate_rows is not None or candidate_prior is not None:
            self._fixed_key = self._key()  # the values those were given for

    def attach_candidate_prior(self, prior: Any, index: Tensor | None = None) -> None:
        """Read prior covariances from ``prior`` (a ``CandidatePrior``) from now on.

        Raises:
            InputDataError: If a datapoint is not among the prior's candidates or
                the prior was computed for other hyperparameters.
        """
        self._attach(prior, index)
        self._fixed_key = self._key()

    def _attach(self, prior: Any, index: Tensor | None) -> None:
        from prefopt.models.sampling import locate

        if not prior.matches_hyperparameters(self):
            raise InputDataError("candidate_prior was computed for other hyperparameters")
        if index is None:
            index = locate(self._datapoints, prior.candidates)
        index = index.expand(self.batch_shape + index.shape[-1:])
        if index.shape[-1] != self._datapoints.shape[-2] or bool((index < 0).any()):
            raise InputDataError(
                "candidate_index must give, for every datapoint, its row in the "
                f"candidate set; got shape {tuple(index.shape)} for "
                f"{self._datapoints.shape[-2]} datapoints"
            )
        self._candidate_prior, self._candidate_index = prior, index
        self._rows_cache = None

    def _drop_stale_fixed(self, key: Tensor) -> None:
        """Stop using what was given for fixed hyperparameters once they changed.

        ``prior_gram``, ``candidate_rows`` and an attached candidate prior hold
        kernel values of the hyperparameters at the time they were given; after a
        fit or an assignment they would be silently wrong, so they are dropped (with
        an :class:`~prefopt.exceptions.InputDataWarning`) and the kernel is used.
        """
        if self._fixed_key is None or torch.equal(key, self._fixed_key):
            return
        warnings.warn(
            "the model's hyperparameters changed after prior_gram, candidate_rows or a "
            "candidate prior was given for them; those are no longer used (attach a "
            "CandidatePrior computed for the new values to read covariances from it again)",
            InputDataWarning,
            stacklevel=3,
        )
        self._prior_gram, self._rows_cache, self._fixed_key = None, None, None
        self._candidate_prior, self._candidate_index = None, None

    # ----------------------------------------------------------------- data API
    @property
    def datapoints(self) -> Tensor:
        """`batch_shape x n x d` datapoints (untransformed)."""
        return self._datapoints

    @property
    def comparisons(self) -> Tensor:
        """`batch_shape x m x 2` long comparisons."""
        return self._comparisons

    @property
    def weights(self) -> Tensor:
        """`batch_shape x m` comparison weights."""
        return self._weights

    @property
    def kinds(self) -> Tensor:
        """`batch_shape x m` comparison kinds."""
        return self._kinds

    @property
    def train_inputs(self) -> tuple[Tensor]:
        """``(datapoints,)``, as BoTorch's fitting code expects."""
        return (self._datapoints,)

    @property
    def train_targets(self) -> Tensor:
        """The comparisons, as BoTorch's fitting code expects."""
        return self._comparisons

    @property
    def batch_shape(self) -> torch.Size:
        """The batch shape of the model."""
        return self._datapoints.shape[:-2]

    @property
    def num_outputs(self) -> int:
        """One latent utility."""
        return 1

    # Input transforms are applied inside the model; Model's train/eval swapping of
    # train_inputs is not used.
    def _set_transformed_inputs(self) -> None:
        pass

    def _revert_to_original_inputs(self) -> None:
        pass

    def _transform(self, X: Tensor) -> Tensor:
        tf = getattr(self, "input_transform", None)
        return X if tf is None else tf.preprocess_transform(X)

    # ------------------------------------------------------------------ kernels
    def prior_covariance(self, X1: Tensor, X2: Tensor) -> Tensor:
        r"""Dense prior covariance :math:`k(X_1, X_2)` of transformed inputs.

        Args:
            X1: `batch x n1 x d`; X2: `batch x n2 x d`.

        Returns:
            `batch x n1 x n2` (batch dims broadcast).
        """
        K = self.covar_module(X1, X2).to_dense()
        if self.nugget > 0:
            same = equal_points(X1, X2)  # batch x n1 x n2
            K = K + self.nugget * same.to(K)
        return K

    def _observations(self) -> laplace.PairObservations:
        scale = self.likelihood.scale(self._kinds).to(self._datapoints)
        return laplace.PairObservations(self._comparisons, scale)

    def _gram(self) -> tuple[Tensor, Tensor, laplace.PairObservations]:
        X = self._transform(self._datapoints)
        obs = self._observations()
        if self._prior_gram is not None and not torch.is_grad_enabled():
            return X, self._prior_gram, obs
        if self._candidate_index is not None and not torch.is_grad_enabled():
            # M read from the cached candidate covariance (no kernel evaluation)
            obs_c = obs.remap(self._candidate_index)
            Kc = self._candidate_prior.covariance
            if Kc.dim() == 2:
                return X, obs_c.gram_from_shared(Kc), obs
            return X, obs_c.gram(Kc), obs
        M = fused_pair_gram(self.covar_module, X, obs, self.nugget)
        if M is None:  # any kernel: GPyTorch and autograd
            M = obs.gram(self.prior_covariance(X, X))  # batch x m x m
        return X, M, obs

    def candidate_mean(self) -> Tensor:
        r"""Posterior mean on the attached candidate set (`batch x N`)."""
        if self._candidate_index is None:
            raise InputDataError("no candidate prior is attached to this model")
        return self.candidate_adjoint_times(self.laplace_state().beta)

    def candidate_adjoint_times(self, v: Tensor) -> Tensor:
        r""":math:`K(X_*, X) \tilde A^\top v` on the attached candidates (`... x batch x N`).

        With few comparisons the ``m`` rows of the candidate covariance they touch
        are gathered once per model and reused (posterior mean and every sample).
        A low-level helper: call :meth:`laplace_state` first (as
        :meth:`candidate_mean` does), which drops a candidate prior whose
        hyperparameters are no longer the model's.
        """
        if self._candidate_index is None:
            raise InputDataError("no candidate prior is attached to this model")
        obs_c = self._observations().remap(self._candidate_index)
        Kc = self._candidate_prior.covariance
        if Kc.dim() == 2 and obs_c.winners.numel() <= Kc.shape[0]:
            if self._rows_cache is None:
                rows = Kc[obs_c.winners] - Kc[obs_c.losers]  # batch x m x N
                self._rows_cache = rows * obs_c.inv_scale.unsqueeze(-1)
            return (v.unsqueeze(-2) @ self._rows_cache).squeeze(-2)
        if Kc.dim() == 2:
            return obs_c.adjoint(v, Kc.shape[-1]) @ Kc
        u = obs_c.adjoint(v, Kc.shape[-1])  # ... x batch x N
        return (Kc @ u.unsqueeze(-1)).squeeze(-1)

    def _key(self) -> Tensor:
        """The values of every parameter and buffer (small), to detect any change.

        Values, not version counters: writes through ``.data`` (GPyTorch setters,
        BoTorch's ``sample_all_priors``) do not bump a parameter's version.
        """
        f64 = torch.float64
        flat = [torch.tensor([self.nugget], dtype=f64, device=self._datapoints.device)]
        stack: list[torch.nn.Module] = [self]
        with torch.no_grad():  # values only: no autograd views of the parameters
            while stack:  # a plain walk: nn.Module.parameters() is slow for this hot path
                module = stack.pop()
                for tensors in (module._parameters, module._buffers):
                    flat += [
                        t.reshape(-1) if t.dtype == f64 else t.reshape(-1).to(f64)
                        for t in tensors.values()
                        if t is not None
                    ]
                stack += [c for c in module._modules.values() if c is not None]
            return torch.cat(flat).cpu()

    def _cache_valid(self, key: Tensor) -> bool:
        return (
            self._state is not None
            and self._cache_key is not None
            and self._cache_key.shape == key.shape
            and torch.equal(self._cache_key, key)
        )

    def laplace_state(self, differentiable: bool = False) -> laplace.LaplaceState:
        """The Laplace mode, warm-started and cached while hyperparameters are unchanged.

        Args:
            differentiable: Re-attach the mode to the hyperparameters' graph with
                one Newton step (for evidence gradients).
        """
        key = self._key()
        self._drop_stale_fixed(key)
        valid = self._cache_valid(key)
        if not valid or differentiable:
            _, M, _ = self._gram()
            if not valid:
                self._state = laplace.find_mode(
                    M,
                    self.likelihood,
                    self._weights,
                    init=self._warm_beta,
                    tol=self.newton_tol,
                    max_iter=self.max_newton_iter,
                    previous=self._state if self._state is not None else self._warm_state,
                )
                self._warm_beta = self._state.beta
                self._cache_key = key
        assert self._state is not None
        if differentiable:
            return laplace.differentiable_state(M, self._state, self.likelihood, self._weights)
        return self._state

    def log_marginal_likelihood(self) -> Tensor:
        """Laplace log evidence (`batch_shape`), differentiable in the hyperparameters.

        Newton is warm-started from the last mode; the gradient is analytic
        (:func:`~prefopt.models.laplace.laplace_evidence`).
        """
        key = self._key()
        self._drop_stale_fixed(key)
        options: dict[str, Any] = dict(
            init=self._state.beta if self._state is not None else self._warm_beta,
            tol=self.newton_tol,
            max_iter=self.max_newton_iter,
            previous=self._state,
        )
        fused = None
        if torch.is_grad_enabled():  # the default kernel: kernel and evidence in one node
            X = self._transform(self._datapoints)
            fused = rbf_laplace_evidence(
                self.covar_module,
                X,
                self._observations(),
                self.nugget,
                self.likelihood,
                self._weights,
                **options,
            )
        if fused is None:
            _, M, _ = self._gram()
            fused = laplace.laplace_evidence(M, self.likelihood, self._weights, **options)
        value, state = fused
        self._state, self._cache_key, self._warm_beta = state, key, state.beta
        return value

    def _apply(self, fn: Any, *args: Any, **kwargs: Any) -> PreferenceGP:
        self = super()._apply(fn, *args, **kwargs)
        for name in ("_datapoints", "_weights"):
            setattr(self, name, fn(getattr(self, name)))
        self._comparisons = fn(self._comparisons)
        self._kinds = fn(self._kinds)
        self._state, self._cache_key, self._warm_beta = None, None, None
        self._warm_state = None
        self._prior_gram = None
        self._candidate_prior, self._candidate_index = None, None
        self._rows_cache, self._fixed_key = None, None
        return self

    # -------------------------------------------------------------- prediction
    def forward(self, X: Tensor) -> MultivariateNormal:
        """The Laplace posterior at ``X`` (`batch x q x d`) as a MultivariateNormal."""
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
        if X.shape[-1] != self._datapoints.shape[-1]:
            raise InputDataError(
                f"X must be `... x q x {self._datapoints.shape[-1]}`, got {tuple(X.shape)}"
            )
        mvn = self.forward(X.to(self._datapoints.dtype))  # (the model's dtype, as BoTorch)
        post = GPyTorchPosterior(mvn)
        return post if posterior_transform is None else posterior_transform(post)

    # ------------------------------------------------------------- conditioning
    def condition_on_observations(self, X: Tensor, Y: Tensor, **kwargs: Any) -> PreferenceGP:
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
        check_new_observations(X, Y, self._datapoints.shape[-1])
        weights = kwargs.get("weights")
        kinds = kwargs.get("kinds")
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
        ones = torch.ones(*batch, m_new, dtype=self._weights.dtype, device=Y.device)
        comps = torch.cat(
            [self._comparisons.expand(*batch, -1, 2), (Y.long() + n).expand(*batch, m_new, 2)],
            dim=-2,
        )  # batch x (m + m') x 2
        w = torch.cat(
            [
                self._weights.expand(*batch, -1),
                ones
                if weights is None
                else per_comparison(weights, ones.shape, "weights").to(ones),
            ],
            dim=-1,
        )
        k = torch.cat(
            [
                self._kinds.expand(*batch, -1),
                torch.zeros_like(ones, dtype=torch.long)
                if kinds is None
                else per_comparison(kinds, ones.shape, "kinds").long(),
            ],
            dim=-1,
        )
        new = self.__class__(
            X_all,
            comps,
            weights=w,
            kinds=k,
            likelihood=self._copy(self.likelihood),
            covar_module=self._copy(self.covar_module),
            nugget=self.nugget,
            newton_tol=self.newton_tol,
            max_newton_iter=self.max_newton_iter,
        )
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

    @staticmethod
    def _copy(module: Any) -> Any:
        import copy

        return None if module is None else copy.deepcopy(module)

    def transform_inputs(self, X: Tensor, input_transform: Any = None) -> Tensor:
        """Identity: PreferenceGP applies its input transform inside ``posterior``."""
        return X

    def fantasize(
        self, X: Tensor, sampler: Any, observation_noise: Any = None, **kwargs: Any
    ) -> PreferenceGP:
        """Fantasy model from a BoTorch pairwise sampler (e.g. ``PairwiseSobolQMCNormalSampler``).

        Only pairwise samplers (which return comparisons) are supported.
        """
        from botorch.sampling.pairwise_samplers import PairwiseMCSampler

        if not isinstance(sampler, PairwiseMCSampler):
            raise BotorchUnsupportedError(
                "PreferenceGP.fantasize needs a pairwise sampler such as "
                "PairwiseSobolQMCNormalSampler (it must return comparisons)"
            )
        return super().fantasize(X, sampler, observation_noise=None, **kwargs)
