r"""PreferenceGP: a Laplace preference Gaussian process as a BoTorch model.

The latent utility :math:`f \sim GP(0, k)` with
:math:`k(x, x') = k_\theta(x, x') + \sigma_n^2 \mathbb{1}[x = x']` (a kernel such
as ``ScaleKernel(RBFKernel)`` plus an optional constant nugget, as in the
reference CoSpar prior) is observed through comparisons ``[w, l]`` with
likelihood :math:`g((f_w - f_l) / s)` (:mod:`prefopt.models.likelihoods`). The
posterior is the Laplace approximation computed by :mod:`prefopt.models.laplace`,
whose Newton iterations run on the ``m x m`` comparison space and are batched
over ``batch_shape``.

``PreferenceGP`` keeps BoTorch ``PairwiseGP``'s contract: the same constructor
arguments in the same order, ``PreferenceGP(None, None)`` for a prior-only model,
``set_train_data``, ``construct_inputs`` from a ``RankingDataset``, the
``utility``, ``datapoints`` and ``comparisons`` attributes, consolidation of
near-duplicate datapoints, ``state_dict`` layout and, by default, exactly
``PairwiseGP``'s model (kernel, priors, initial values, probit link with its clamp
at :math:`|z| \le 3`): the same mode, posterior, evidence, evidence gradient and
fitted hyperparameters. Code written against ``PairwiseGP`` runs unchanged.
Differences: torch Newton on any device instead of scipy on CPU, comparisons
stored by index instead of a dense ``m x n`` matrix, a batched solve instead of
a loop, per-comparison weights (0 = padding) and kinds (preference / coactive,
with their own noise), warm starts in ``condition_on_observations`` and during
hyperparameter fitting, and a lazy mode (computed on first use and cached while
the hyperparameters are unchanged).

.. [Chu2005preference] W. Chu and Z. Ghahramani. Preference learning with
   Gaussian processes. ICML 2005.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, cast

import torch
from botorch.acquisition.objective import PosteriorTransform
from botorch.exceptions.errors import UnsupportedError as BotorchUnsupportedError
from botorch.models.model import FantasizeMixin, Model
from botorch.models.transforms.input import InputTransform
from botorch.posteriors.gpytorch import GPyTorchPosterior
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import Kernel
from gpytorch.means import ConstantMean
from gpytorch.models import GP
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
from prefopt.models.botorch_likelihoods import as_comparison_likelihood
from prefopt.models.candidates import CandidateCache, CandidatePrior, locate
from prefopt.models.consolidation import consolidate
from prefopt.models.kernels import default_covar_module
from prefopt.models.pairwise_contract import PairwiseGPContract
from prefopt.models.posterior_covariance import LaplacePosteriorCovariance
from prefopt.models.rbf_gram import fused_pair_gram, fused_posterior_root, rbf_laplace_evidence
from prefopt.validation import (
    as_index_tensor,
    as_tensor,
    broadcast_batch,
    check_count,
    check_kernel_dims,
    check_number,
)

__all__ = ["PreferenceGP", "default_covar_module"]


def _to(module: Any, like: Tensor) -> Any:
    """``module.to(like)`` unless its floating tensors already match (cheap check)."""
    for t in (*module.parameters(), *module.buffers()):
        if t.is_floating_point() and (t.dtype != like.dtype or t.device != like.device):
            return module.to(like)
    return module


def _build_frozen_zero_mean() -> ConstantMean:
    """``PairwiseGP``'s frozen constant mean 0, its constant a buffer, not a parameter.

    The state-dict key (``mean_module.raw_constant``) is ``PairwiseGP``'s, and
    ``model.parameters()`` holds only what can be fitted.
    """
    mean = ConstantMean()
    raw = mean._parameters.pop("raw_constant")
    assert raw is not None
    mean.register_buffer("raw_constant", raw.detach().clone())
    return mean


_ZERO_MEAN = _build_frozen_zero_mean()


def _frozen_zero_mean(like: Tensor | None = None) -> ConstantMean:
    """A new frozen zero mean: a clone of one template with its own containers.

    Building a GPyTorch ``ConstantMean`` costs about as much as the rest of a
    model's construction, and loops build a model every iteration; the clone
    copies the template's dictionaries and sets (parameters, buffers, hooks,
    priors) and gets its own zero, so no state is shared.
    """
    mean = ConstantMean.__new__(ConstantMean)
    mean.__dict__.update(
        {k: v.copy() if isinstance(v, dict | set) else v for k, v in _ZERO_MEAN.__dict__.items()}
    )
    dtype, device = (torch.float64, None) if like is None else (like.dtype, like.device)
    mean._buffers["raw_constant"] = torch.zeros((), dtype=dtype, device=device)
    return mean


def _expanded(t: Tensor, shape: tuple[int, ...]) -> Tensor:
    """``t`` itself where it has ``shape`` already (so ``model.datapoints is X``), else expanded."""
    return t if t.shape == shape else t.expand(shape)


def _nonnegative(name: str, value: Any) -> float:
    if not (isinstance(value, int | float) and 0 <= value < math.inf):
        raise InputDataError(f"{name} must be a finite float >= 0, got {value!r}")
    return float(value)


class PreferenceGP(PairwiseGPContract, Model, GP, FantasizeMixin):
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

    _datapoints: Tensor | None
    _comparisons: Tensor | None
    _weights: Tensor | None
    _kinds: Tensor | None
    unconsolidated_datapoints: Tensor | None
    unconsolidated_comparisons: Tensor | None
    consolidated_indices: Tensor | None
    nugget: float
    _jitter: float
    _xtol: float | None
    _maxfev: int | None
    _consolidate_rtol: float
    _consolidate_atol: float
    _consolidate: bool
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
        datapoints: Tensor | None,
        comparisons: Tensor | None,
        likelihood: Any = None,
        covar_module: Kernel | None = None,
        input_transform: InputTransform | None = None,
        *,
        jitter: float = 1e-6,
        xtol: float | None = None,
        consolidate_rtol: float = 0.0,
        consolidate_atol: float = 1e-4,
        maxfev: int | None = None,
        weights: Tensor | None = None,
        kinds: Tensor | None = None,
        nugget: float = 0.0,
        newton_tol: float = 1e-10,
        max_newton_iter: int = 100,
        warm_start: Tensor | None = None,
        candidates: CandidateCache | None = None,
    ) -> None:
        r"""Create the model.

        The first five arguments and ``jitter`` to ``maxfev`` are BoTorch
        ``PairwiseGP``'s, in its order and with its defaults.

        Args:
            datapoints: `batch_shape x n x d` float64 points, or ``None`` (with
                ``comparisons``) for a prior-only model; add data later with
                :meth:`set_train_data` or :meth:`condition_on_observations`.
            comparisons: `batch_shape x m x 2` long, row ``[w, l]`` means ``w ≻ l``,
                or ``None``.
            likelihood: Comparison likelihood: a prefopt
                :class:`~prefopt.models.likelihoods.ComparisonLikelihood`, or BoTorch's
                ``PairwiseProbitLikelihood`` / ``PairwiseLogitLikelihood`` (read with
                their meaning, clamps included, :mod:`prefopt.models.botorch_likelihoods`).
                Default: ``PairwiseGP``'s, BoTorch's probit link with unit noise,
                :math:`\Phi((f_w - f_l) / \sqrt 2)`, with its clamp of the
                standardized difference to :math:`|z| \le 3`
                (:class:`~prefopt.models.botorch_likelihoods.PairwiseProbit`): the
                mode, posterior, evidence and its gradient are ``PairwiseGP``'s.
                ``ProbitLikelihood(noise=1)`` is the same link evaluated exactly (no
                clamp; prefopt's recommended option with
                :func:`~prefopt.models.kernels.prefopt_kernel`).
            covar_module: Kernel of the latent utility (default
                :func:`~prefopt.models.kernels.default_covar_module`, exactly
                ``PairwiseGP``'s; prefopt's recommended option is
                :func:`~prefopt.models.kernels.prefopt_kernel`). Any GPyTorch kernel.
            input_transform: A BoTorch input transform (e.g. ``Normalize``), applied
                to the datapoints and to every ``X`` given to :meth:`posterior`.
            jitter: ``PairwiseGP`` adds it to the diagonal where a Cholesky
                factorization of the prior or posterior covariance fails. The
                Laplace solve here never factors the prior covariance (its matrix
                has eigenvalues >= 1) and posterior samples use GPyTorch's jitter
                fallback, so it is only stored (``_jitter``); for a constant diagonal
                term in the model use ``nugget``.
            xtol: Tolerance of the mode (``PairwiseGP``'s ``fsolve`` tolerance): if
                given it replaces ``newton_tol``.
            consolidate_rtol: Relative tolerance under which two datapoints are one
                (:mod:`prefopt.models.consolidation`, as ``PairwiseGP``; as there,
                batched data is not consolidated, nor data given with candidate-set
                caches, whose rows index the datapoints as given).
            consolidate_atol: Absolute tolerance of the same.
            maxfev: Iteration limit of the mode (``PairwiseGP``'s ``fsolve`` limit):
                if given it replaces ``max_newton_iter``.
            weights: `batch_shape x m` log-likelihood weights (default 1; 0 = padding).
            kinds: `batch_shape x m` :class:`~prefopt.data.ComparisonKind` values
                (default all preferences).
            nugget: Constant variance :math:`\sigma_n^2 \ge 0` added where two
                inputs are equal (the reference prior's jitter term; 0 as in
                ``PairwiseGP``'s model).
            newton_tol: Tolerance of the Newton solver (see
                :func:`~prefopt.models.laplace.find_mode`).
            max_newton_iter: Newton iteration limit.
            warm_start: `batch_shape x m` dual variable to start Newton from
                (see :mod:`prefopt.models.laplace`).
            candidates: A :class:`~prefopt.models.candidates.CandidateCache` kept by
                a loop: a prior factor on a fixed candidate set containing every
                datapoint (prior covariances are then read from it instead of
                evaluating the kernel), the datapoints' rows in it, a precomputed
                Gram matrix and candidate rows for exactly these comparisons, and
                the previous model's Laplace state. Only the work differs.

        Raises:
            InputDataError: On malformed data or options (shapes, NaN, indices).
            UnsupportedError: On a likelihood of unknown meaning.
        """
        super().__init__()
        nugget = _nonnegative("nugget", nugget)
        check_number(newton_tol, "newton_tol", low=0.0, low_inclusive=False)
        check_count(max_newton_iter, "max_newton_iter")
        # plain attributes (no parameters, buffers or modules) set in one go:
        # nn.Module.__setattr__ is slow, and loops build a model every iteration
        self.__dict__.update(
            _jitter=_nonnegative("jitter", jitter),
            _xtol=xtol,
            _maxfev=maxfev,
            _consolidate_rtol=_nonnegative("consolidate_rtol", consolidate_rtol),
            _consolidate_atol=_nonnegative("consolidate_atol", consolidate_atol),
            _consolidate=candidates is None,
            nugget=nugget,
            newton_tol=newton_tol if xtol is None else float(xtol),
            max_newton_iter=max_newton_iter if maxfev is None else int(maxfev),
        )
        self._set_data(datapoints, comparisons, weights, kinds)
        self.__dict__.update(
            _warm_beta=warm_start,
            _warm_state=None if candidates is None else candidates.warm_state,
            _prior_gram=None if candidates is None else candidates.gram,
        )
        like = self._datapoints
        self.likelihood = as_comparison_likelihood(likelihood)
        self.mean_module = _frozen_zero_mean(like)  # in the data's dtype and device
        if covar_module is not None and like is not None:
            check_kernel_dims(covar_module, like.shape[-1])
        if covar_module is None:
            d = None if like is None else like.shape[-1]
            covar_module = default_covar_module(d, self.batch_shape)
        self.covar_module = covar_module
        if like is not None:
            self.likelihood = _to(self.likelihood, like)
            self.covar_module = _to(self.covar_module, like)
        if input_transform is not None:
            self.input_transform = input_transform
            self._learn_input_transform()
        cache = candidates or CandidateCache()
        candidate_rows = cache.rows
        if cache.prior is not None:
            self._attach(cache.prior, cache.index)
        if candidate_rows is not None:
            m = 0 if self._comparisons is None else self._comparisons.shape[-2]
            expected = (*self.batch_shape, m, -1)
            if self._candidate_prior is None or candidate_rows.shape[:-1] != expected[:-1]:
                raise InputDataError(
                    "candidate rows need a candidate prior and shape `batch_shape x m x N` "
                    f"= {expected[:-1]} x N, got {tuple(candidate_rows.shape)}"
                )
            self._rows_cache = candidate_rows
        if cache.gram is not None or candidate_rows is not None or cache.prior is not None:
            self._fixed_key = self._key()  # the values those were given for

    # ------------------------------------------------------------ data setting
    @classmethod
    def from_data(cls, data: Any, **options: Any) -> PreferenceGP:
        r"""A model of a :class:`~prefopt.data.PreferenceData` record.

        Equivalent to ``PreferenceGP(data.datapoints, data.comparisons,
        weights=data.weights, kinds=data.kinds, **options)``.

        Args:
            data: Any record with ``datapoints`` (`n x d`), ``comparisons``
                (`m x 2`), and optional ``weights`` and ``kinds`` (`m`).
            **options: Further constructor arguments (``likelihood``,
                ``covar_module``, ...).

        Returns:
            The model.

        Raises:
            InputDataError: If ``data`` has no datapoints or comparisons, or
                ``options`` repeat the data's fields.
        """
        fields = ("datapoints", "comparisons", "weights", "kinds")
        repeated = sorted(set(fields) & set(options))
        if repeated:
            raise InputDataError(f"from_data takes the data from the record; got {repeated} too")
        if getattr(data, "datapoints", None) is None or getattr(data, "comparisons", None) is None:
            raise InputDataError(
                "from_data needs a record with datapoints and comparisons (a PreferenceData), "
                f"got {type(data).__name__}"
            )
        weights, kinds = getattr(data, "weights", None), getattr(data, "kinds", None)
        return cls(data.datapoints, data.comparisons, weights=weights, kinds=kinds, **options)

    def _set_data(
        self,
        datapoints: Tensor | None,
        comparisons: Tensor | None,
        weights: Tensor | None,
        kinds: Tensor | None,
    ) -> None:
        """Validate, consolidate and store the data; forget every cached result."""
        reset = dict(
            _cache_key=None,
            _state=None,
            _warm_beta=None,
            _warm_state=None,
            _prior_gram=None,
            _candidate_prior=None,
            _candidate_index=None,
            _rows_cache=None,
            _fixed_key=None,
        )
        if datapoints is None or comparisons is None:
            self.__dict__.update(
                reset,
                _datapoints=None,
                _comparisons=None,
                _weights=None,
                _kinds=None,
                unconsolidated_datapoints=None,
                unconsolidated_comparisons=None,
                consolidated_indices=None,
            )
            return
        datapoints = validate_points(datapoints)
        comparisons = as_index_tensor(comparisons, "comparisons")
        if comparisons.dim() < 2:
            raise InputDataError(
                f"comparisons must be `batch_shape x m x 2`, got {tuple(comparisons.shape)}"
            )
        batch_shape = broadcast_batch(
            datapoints=datapoints.shape[:-2], comparisons=comparisons.shape[:-2]
        )
        m = comparisons.shape[-2]
        if weights is None:
            weights = torch.ones(*batch_shape, m, dtype=datapoints.dtype, device=datapoints.device)
        if kinds is None:
            kinds = torch.zeros(*batch_shape, m, dtype=torch.long, device=datapoints.device)
        weights = per_comparison(weights, (*batch_shape, m), "weights")
        kinds = per_comparison(kinds, (*batch_shape, m), "kinds")
        comparisons = validate_comparisons(comparisons, datapoints.shape[-2], weights)
        raw_X, raw_comps = datapoints, comparisons
        indices = None
        merged = None
        if self._consolidate and not batch_shape:
            merged = consolidate(
                datapoints,
                comparisons,
                weights.to(datapoints),
                self._consolidate_rtol,
                self._consolidate_atol,
            )
        if merged is not None:
            datapoints, comparisons, indices = merged.datapoints, merged.comparisons, merged.indices
            weights = merged.weights
        weights = weights.to(datapoints).expand(*batch_shape, m)
        kinds = kinds.long().expand(*batch_shape, m)
        self.__dict__.update(
            reset,
            _datapoints=_expanded(datapoints, (*batch_shape, *datapoints.shape[-2:])),
            _comparisons=_expanded(comparisons, (*batch_shape, m, 2)),
            _weights=weights,
            _kinds=kinds,
            unconsolidated_datapoints=raw_X,
            unconsolidated_comparisons=raw_comps,
            consolidated_indices=indices,
        )
        check_weights_and_kinds(weights, kinds, comparisons.shape[:-1])

    def _learn_input_transform(self) -> None:
        """Fit the input transform's coefficients (e.g. ``Normalize`` bounds) to the data."""
        tf = self.input_transform
        if self._datapoints is None:
            return
        tf.to(self._datapoints)
        tf.train()
        tf(self._datapoints)  # learn coefficients (e.g. Normalize bounds)
        tf.eval()

    @property
    def candidate_prior(self) -> CandidatePrior | None:
        """The attached :class:`~prefopt.models.candidates.CandidatePrior` (None if none)."""
        return self._candidate_prior

    @property
    def candidate_index(self) -> Tensor | None:
        """`batch_shape x n` rows of the datapoints in the attached candidate set."""
        return self._candidate_index

    def attach_candidate_prior(self, prior: Any, index: Tensor | None = None) -> None:
        """Read prior covariances from ``prior`` (a ``CandidatePrior``) from now on.

        Raises:
            InputDataError: If a datapoint is not among the prior's candidates or
                the prior was computed for other hyperparameters.
        """
        self._attach(prior, index)
        self._fixed_key = self._key()

    def _attach(self, prior: Any, index: Tensor | None) -> None:
        if not prior.matches_hyperparameters(self):
            raise InputDataError("candidate_prior was computed for other hyperparameters")
        X = self._require_data("a candidate prior")[0]
        if index is None:
            index = locate(X, prior.candidates)
        index = index.expand(self.batch_shape + index.shape[-1:])
        if index.shape[-1] != X.shape[-2] or bool((index < 0).any()):
            raise InputDataError(
                "candidate_index must give, for every datapoint, its row in the "
                f"candidate set; got shape {tuple(index.shape)} for "
                f"{X.shape[-2]} datapoints"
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
    def _has_no_data(self) -> bool:
        """True for a prior-only model (``PreferenceGP(None, None)``)."""
        return self._datapoints is None

    def _require_data(self, what: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        if (
            self._datapoints is None
            or self._comparisons is None
            or self._weights is None
            or self._kinds is None
        ):
            raise InputDataError(
                f"{what} needs data: this PreferenceGP was built without datapoints and "
                "comparisons (add them with set_train_data or condition_on_observations)"
            )
        return self._datapoints, self._comparisons, self._weights, self._kinds

    @property
    def datapoints(self) -> Tensor:
        """`batch_shape x n x d` datapoints (untransformed, consolidated); ``None`` without data."""
        return cast(Tensor, self._datapoints)  # None only for a prior-only model

    @property
    def comparisons(self) -> Tensor:
        """`batch_shape x m x 2` long comparisons into :attr:`datapoints`; ``None`` without data."""
        return cast(Tensor, self._comparisons)  # None only for a prior-only model

    @property
    def weights(self) -> Tensor:
        """`batch_shape x m` comparison weights; ``None`` without data."""
        return cast(Tensor, self._weights)  # None only for a prior-only model

    @property
    def kinds(self) -> Tensor:
        """`batch_shape x m` comparison kinds; ``None`` without data."""
        return cast(Tensor, self._kinds)  # None only for a prior-only model

    @property
    def train_inputs(self) -> tuple[Tensor, ...]:
        """``(datapoints,)`` as given (``()`` without data), as BoTorch's code expects."""
        X = self.unconsolidated_datapoints
        return () if X is None else (X,)

    @property
    def train_targets(self) -> Tensor | None:
        """The comparisons as given, as BoTorch's code expects."""
        return self.unconsolidated_comparisons

    @property
    def batch_shape(self) -> torch.Size:
        """The batch shape of the model (empty without data)."""
        return torch.Size() if self._datapoints is None else self._datapoints.shape[:-2]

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
        X, comps, _, kinds = self._require_data("the Laplace posterior")
        scale = self.likelihood.scale(kinds).to(X)
        return laplace.PairObservations(comps, scale)

    def _gram(self) -> tuple[Tensor, Tensor, laplace.PairObservations]:
        X = self._transform(self._require_data("the Laplace posterior")[0])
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
        flat = [torch.tensor([self.nugget], dtype=f64)]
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
            return torch.cat([t.cpu() for t in flat])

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
        _, _, weights, _ = self._require_data("the Laplace mode")
        key = self._key()
        self._drop_stale_fixed(key)
        valid = self._cache_valid(key)
        if not valid or differentiable:
            _, M, _ = self._gram()
            if not valid:
                self._state = laplace.find_mode(
                    M,
                    self.likelihood,
                    weights,
                    init=self._warm_beta,
                    tol=self.newton_tol,
                    max_iter=self.max_newton_iter,
                    previous=self._state if self._state is not None else self._warm_state,
                )
                self._warm_beta = self._state.beta
                self._cache_key = key
        assert self._state is not None
        if differentiable:
            return laplace.differentiable_state(M, self._state, self.likelihood, weights)
        return self._state

    def replace_laplace_state(self, state: laplace.LaplaceState) -> None:
        """Use ``state`` as the Laplace state of the current data and hyperparameters.

        For reproducing another code's numerics (e.g. a solver that stopped early):
        posteriors, samples and the evidence then read ``state`` until the data or
        the hyperparameters change, when the mode is found again.

        Raises:
            InputDataError: If ``state``'s dual variable does not have the model's
                `batch_shape x m` shape.
        """
        _, comparisons, _, _ = self._require_data("a Laplace state")
        expected = (*self.batch_shape, comparisons.shape[-2])
        if tuple(state.beta.shape) != expected:
            raise InputDataError(
                f"the state's dual variable must be `batch_shape x m` = {expected}, got "
                f"{tuple(state.beta.shape)}"
            )
        self.laplace_state()  # computes the cache key of the current values
        self._state = state
        self._warm_beta = state.beta

    def log_marginal_likelihood(self) -> Tensor:
        """Laplace log evidence (`batch_shape`), differentiable in the hyperparameters.

        Newton is warm-started from the last mode; the gradient is analytic
        (:func:`~prefopt.models.laplace.laplace_evidence`). With the default
        (clamped) likelihood this is ``PairwiseGP``'s evidence and gradient, also
        where the clamp binds (:func:`~prefopt.models.laplace.evidence_gradient`).
        """
        X, _, weights, _ = self._require_data("the evidence")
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
            fused = rbf_laplace_evidence(
                self.covar_module,
                self._transform(X),
                self._observations(),
                self.nugget,
                self.likelihood,
                weights,
                **options,
            )
        if fused is None:
            _, M, _ = self._gram()
            fused = laplace.laplace_evidence(M, self.likelihood, weights, **options)
        value, state = fused
        self._state, self._cache_key, self._warm_beta = state, key, state.beta
        return value

    def _apply(self, fn: Any, *args: Any, **kwargs: Any) -> PreferenceGP:
        self = super()._apply(fn, *args, **kwargs)
        for name in (
            "_datapoints",
            "_weights",
            "_comparisons",
            "_kinds",
            "unconsolidated_datapoints",
            "unconsolidated_comparisons",
            "consolidated_indices",
        ):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, fn(value))
        self._state, self._cache_key, self._warm_beta = None, None, None
        self._warm_state = None
        self._prior_gram = None
        self._candidate_prior, self._candidate_index = None, None
        self._rows_cache, self._fixed_key = None, None
        return self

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
