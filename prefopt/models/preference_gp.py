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

The class is assembled from its jobs: this module has the constructor;
:mod:`~prefopt.models.preference_gp_data` the data and its attributes,
:mod:`~prefopt.models.preference_gp_laplace` the prior covariances, the cached
Laplace mode and the evidence, :mod:`~prefopt.models.preference_gp_posterior`
the posterior, conditioning and fantasies, and
:mod:`~prefopt.models.pairwise_contract` ``PairwiseGP``'s attributes, state
dicts and fitting hook.

.. [Chu2005preference] W. Chu and Z. Ghahramani. Preference learning with
   Gaussian processes. ICML 2005.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from botorch.models.model import FantasizeMixin, Model
from botorch.models.transforms.input import InputTransform
from gpytorch.kernels import Kernel
from gpytorch.means import ConstantMean
from gpytorch.models import GP
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.models.botorch_likelihoods import as_comparison_likelihood
from prefopt.models.candidates import CandidateCache
from prefopt.models.kernels import default_covar_module
from prefopt.models.pairwise_contract import PairwiseGPContract
from prefopt.models.preference_gp_data import PreferenceGPData
from prefopt.models.preference_gp_laplace import PreferenceGPLaplace
from prefopt.models.preference_gp_posterior import PreferenceGPPosterior
from prefopt.validation import check_count, check_kernel_dims, check_number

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


def _nonnegative(name: str, value: Any) -> float:
    if not (isinstance(value, int | float) and 0 <= value < math.inf):
        raise InputDataError(f"{name} must be a finite float >= 0, got {value!r}")
    return float(value)


# (mypy: ``posterior`` takes BoTorch's arguments plus keywords, as Model's subclasses do)
class PreferenceGP(  # type: ignore[misc]
    PairwiseGPContract,
    PreferenceGPPosterior,
    PreferenceGPLaplace,
    PreferenceGPData,
    Model,
    GP,
    FantasizeMixin,
):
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

    _jitter: float
    _xtol: float | None
    _maxfev: int | None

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
        self.__dict__.update(self._cleared_caches())
        return self
