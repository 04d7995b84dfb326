r"""BoTorch ``PairwiseGP``'s contract beyond the ``Model`` API, for ``PreferenceGP``.

``set_train_data``, ``construct_inputs`` (from a ``RankingDataset``, the path Ax
uses), ``PairwiseGP``'s public attributes, state dicts that load from and into a
``PairwiseGP`` with the same kernel (recomputing the Laplace mode), and
``custom_fit``, the hook through which ``botorch.fit.fit_gpytorch_mll`` fits the
model with prefopt's or BoTorch's Laplace marginal likelihood.

``PairwiseGP``'s attributes that BoTorch's ``PairwiseLaplaceMarginalLogLikelihood``
reads (``covar``, ``covar_chol``, ``likelihood_hess``, ``D``, the consolidated
data) are read-only properties computed from the model's Laplace mode, so that
MLL also works called directly in a hand-written loop,
``-mll(model(*model.train_inputs), model.train_targets)``: its value is
prefopt's :class:`~prefopt.models.mll.LaplaceMarginalLogLikelihood`'s (the same
evidence, with no constant terms in either) and equals ``PairwiseGP``'s at
equal hyperparameters.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor
from torch.nn import Module

from prefopt.exceptions import InputDataError, UnsupportedError

__all__ = ["PairwiseGPContract"]


# PairwiseGP's data-dependent buffers: a state dict saved from a PairwiseGP holds
# them; they are not hyperparameters and are skipped when loading one.
_PAIRWISE_GP_BUFFERS = frozenset(
    (
        "consolidated_datapoints",
        "consolidated_comparisons",
        "D",
        "DT",
        "utility",
        "covar_chol",
        "likelihood_hess",
        "hlcov_eye",
        "covar",
        "covar_inv",
        "unconsolidated_datapoints",
        "unconsolidated_comparisons",
        "consolidated_indices",
    )
)


class PairwiseGPContract(Module):
    """What BoTorch ``PairwiseGP``'s users call beyond BoTorch's ``Model`` API.

    A mixin of :class:`~prefopt.models.preference_gp.PreferenceGP`: data
    replacement, construction from a ``RankingDataset``, ``PairwiseGP``'s
    attributes (``utility``, ``n``, ``m``, ``D``, ...), state dicts that load
    across, and the fitting hook of ``fit_gpytorch_mll``. It reads the model's
    data and Laplace state through the model's own methods.
    """

    # the model's, set by PreferenceGP
    _datapoints: Tensor | None
    _comparisons: Tensor | None
    _weights: Tensor | None
    consolidated_indices: Tensor | None
    unconsolidated_datapoints: Tensor | None
    unconsolidated_comparisons: Tensor | None
    _cache_key: Tensor | None

    if TYPE_CHECKING:  # the model's methods used here

        def _set_data(self, *args: Any) -> None: ...
        def _learn_input_transform(self) -> None: ...
        def _transform(self, X: Tensor) -> Tensor: ...
        def _observations(self) -> Any: ...
        def prior_covariance(self, X1: Tensor, X2: Tensor) -> Tensor: ...
        def laplace_state(self, differentiable: bool = False) -> Any: ...

    def set_train_data(
        self,
        datapoints: Tensor | None = None,
        comparisons: Tensor | None = None,
        strict: bool = False,
        update_model: bool = True,
        *,
        weights: Tensor | None = None,
        kinds: Tensor | None = None,
    ) -> None:
        r"""Replace the data (``PairwiseGP.set_train_data``).

        Cached modes and any candidate-set caches are dropped; an input transform
        re-learns its coefficients on the new datapoints.

        Args:
            datapoints: `batch_shape x n x d` points (untransformed). If this or
                ``comparisons`` is ``None``, nothing changes (as ``PairwiseGP``).
            comparisons: `batch_shape x m x 2` long comparisons.
            strict: Require the shapes, dtypes and devices of the current data.
            update_model: Compute the Laplace mode now; otherwise on first use.
            weights: `batch_shape x m` comparison weights (default 1).
            kinds: `batch_shape x m` comparison kinds (default preferences).

        Raises:
            InputDataError: On malformed data, or with ``strict`` on data of another
                shape, dtype or device.
        """
        if datapoints is None or comparisons is None:
            return
        if strict:
            for new, old, name in (
                (datapoints, self.unconsolidated_datapoints, "datapoints"),
                (comparisons, self.unconsolidated_comparisons, "comparisons"),
            ):
                same = old is not None and all(
                    getattr(new, a) == getattr(old, a) for a in ("shape", "dtype", "device")
                )
                if not same:
                    got = (tuple(new.shape), new.dtype, new.device)
                    want = None if old is None else (tuple(old.shape), old.dtype, old.device)
                    raise InputDataError(
                        f"strict: {name} must keep shape, dtype and device {want}, got {got}"
                    )
        self._set_data(datapoints, comparisons, weights, kinds)
        if getattr(self, "input_transform", None) is not None:
            self._learn_input_transform()
        if update_model:
            with torch.no_grad():
                self.laplace_state()

    @classmethod
    def construct_inputs(cls, training_data: Any, **kwargs: Any) -> dict[str, Any]:
        r"""Constructor arguments from a BoTorch ``RankingDataset`` (the path Ax uses).

        As ``PairwiseGP.construct_inputs``: the datapoints are the dataset's
        values; each ranking row ``Y`` orders the pair of indices ``X.indices``
        (``Y = [1, 0]`` means the second item won).

        Args:
            training_data: A ``botorch.utils.datasets.RankingDataset``.
            **kwargs: Further constructor keyword arguments (e.g. ``xtol``),
                passed through.

        Returns:
            ``{"datapoints": n x d, "comparisons": m x 2, **kwargs}``.

        Raises:
            UnsupportedError: If ``training_data`` is not a ``RankingDataset``.
        """
        from botorch.utils.datasets import RankingDataset

        if "ax" in sys.modules:  # Ax is driving: register the fitting routine with it
            import prefopt.integrations.ax  # noqa: F401

        if not isinstance(training_data, RankingDataset):
            raise UnsupportedError(
                f"{cls.__name__}.construct_inputs needs a RankingDataset, got "
                f"{type(training_data).__name__}"
            )
        # the public ``X`` of a RankingDataset is the dense `m x 2 x d` points of each
        # pair; the SliceContainer (values and index pairs) has no public accessor
        container: Any = training_data._X
        order = cast(Tensor, training_data.Y).long()  # m x 2: positions, winner first
        comparisons = torch.gather(container.indices, -1, order)  # m x 2
        return {"datapoints": container.values, "comparisons": comparisons, **kwargs}

    # --------------------------------------------------------------- state dict
    def load_state_dict(  # type: ignore[override]
        self, state_dict: Any, strict: bool = False, assign: bool = False
    ) -> Any:
        """Load hyperparameters (e.g. from a ``PairwiseGP``) and recompute the mode.

        ``PairwiseGP``'s data-dependent buffers (``utility``, ``covar_chol``, ``D``,
        ...) are skipped: they are results, not state. Non-strict by default, as
        ``PairwiseGP``.

        Args:
            state_dict: A state dict of this model, or of a ``PairwiseGP`` with the
                same kernel (same keys and shapes).
            strict: Require exactly this model's keys (after skipping those buffers).
            assign: As ``torch.nn.Module.load_state_dict``.

        Returns:
            ``torch``'s ``_IncompatibleKeys`` (missing and unexpected keys).
        """
        result = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self._cache_key = None
        if self._datapoints is not None:
            with torch.no_grad():
                self.laplace_state()
        return result

    def _load_from_state_dict(
        self,
        state_dict: Any,
        prefix: str,
        local_metadata: Any,
        strict: bool,
        missing_keys: list[str],
        unexpected_keys: list[str],
        error_msgs: list[str],
    ) -> None:
        skipped = {prefix + name for name in _PAIRWISE_GP_BUFFERS}
        for key in [k for k in state_dict if k in skipped]:
            state_dict.pop(key)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    # ---------------------------------------------------------------- fitting
    def custom_fit(
        self,
        mll: Any,
        closure: Any = None,
        closure_kwargs: dict[str, Any] | None = None,
        optimizer_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> Any:
        """What ``botorch.fit.fit_gpytorch_mll`` calls for this model.

        Accepts prefopt's :class:`~prefopt.models.mll.LaplaceMarginalLogLikelihood`
        and BoTorch's ``PairwiseLaplaceMarginalLogLikelihood`` (the same Laplace
        evidence; it is fitted through prefopt's), then runs BoTorch's own fitting
        routine (L-BFGS-B with retries from prior samples), by default with
        :func:`~prefopt.models.mll.fit_laplace_scipy` as the optimizer (restarts
        where the line search stalls on a prior's edge).

        Returns:
            The fitted MLL (prefopt's; ``mll`` itself is set to eval mode too).

        Raises:
            UnsupportedError: For any other MLL (e.g. an exact Gaussian MLL).
        """
        from botorch.fit import _fit_fallback

        from prefopt.models.mll import as_laplace_mll, fit_laplace_scipy

        ours = as_laplace_mll(mll)
        kwargs.setdefault("optimizer", fit_laplace_scipy)
        fitted = _fit_fallback(
            ours,
            closure=closure,
            closure_kwargs=closure_kwargs,
            optimizer_kwargs=optimizer_kwargs,
            **kwargs,
        )
        if ours is not mll:
            mll.train(fitted.training)
        return fitted

    @property
    def n(self) -> int:
        """Number of (consolidated) datapoints (0 without data)."""
        return 0 if self._datapoints is None else self._datapoints.shape[-2]

    @property
    def m(self) -> int:
        """Number of comparisons (0 without data)."""
        return 0 if self._comparisons is None else self._comparisons.shape[-2]

    @property
    def dim(self) -> int | None:
        """Input dimension ``d`` (``None`` without data)."""
        return None if self._datapoints is None else self._datapoints.shape[-1]

    @property
    def D(self) -> Tensor | None:
        r"""`batch_shape x m x n` dense comparison matrix (``+1`` winner, ``-1`` loser).

        ``PairwiseGP`` stores it; here it is built on request from the indices
        (rows of weight 0 are zero).
        """
        if self._comparisons is None or self._datapoints is None or self._weights is None:
            return None
        X, comps = self._datapoints, self._comparisons
        D = X.new_zeros(*comps.shape[:-1], X.shape[-2])  # batch x m x n
        live = (self._weights > 0).to(X)  # batch x m
        D.scatter_add_(-1, comps[..., :1], live.unsqueeze(-1))
        D.scatter_add_(-1, comps[..., 1:], -live.unsqueeze(-1))
        return D

    @property
    def utility(self) -> Tensor | None:
        r"""`batch_shape x n` the posterior mode :math:`\hat f` at :attr:`datapoints`.

        Differentiable in the hyperparameters in training mode (as ``PairwiseGP``'s).
        """
        if self._datapoints is None:
            return None
        state = self.laplace_state(differentiable=self.training)
        X = self._transform(self._datapoints)
        cross = self._observations().cross(self.prior_covariance(X, X))  # batch x m x n
        return (state.beta.unsqueeze(-1) * cross).sum(-2)  # batch x n

    @property
    def unconsolidated_utility(self) -> Tensor | None:
        """`batch_shape x n0` the mode at every datapoint as given (before consolidation)."""
        utility = self.utility
        if utility is None or self.consolidated_indices is None:
            return utility
        return utility[..., self.consolidated_indices]

    # ------------------------------------- what BoTorch's Laplace MLL reads
    @property
    def consolidated_datapoints(self) -> Tensor | None:
        """`batch_shape x n x d` the datapoints after consolidation (:attr:`datapoints`)."""
        return self._datapoints

    @property
    def consolidated_comparisons(self) -> Tensor | None:
        """`batch_shape x m x 2` the comparisons into :attr:`consolidated_datapoints`."""
        return self._comparisons

    @property
    def DT(self) -> Tensor | None:
        """`batch_shape x n x m` the transpose of :attr:`D`."""
        D = self.D
        return None if D is None else D.transpose(-1, -2)

    @property
    def covar(self) -> Tensor | None:
        r"""`batch_shape x n x n` prior covariance :math:`K` at :attr:`datapoints` (transformed).

        Differentiable in the hyperparameters, as ``PairwiseGP``'s.
        """
        if self._datapoints is None:
            return None
        X = self._transform(self._datapoints)
        return self.prior_covariance(X, X)

    @property
    def covar_chol(self) -> Tensor | None:
        """`batch_shape x n x n` lower Cholesky factor of :attr:`covar` (jittered if needed)."""
        from linear_operator.utils.cholesky import psd_safe_cholesky

        K = self.covar
        return None if K is None else psd_safe_cholesky(K)

    @property
    def covar_inv(self) -> Tensor | None:
        """`batch_shape x n x n` the inverse of :attr:`covar`."""
        L = self.covar_chol
        if L is None:
            return None
        return torch.cholesky_inverse(L)

    @property
    def likelihood_hess(self) -> Tensor | None:
        r"""`batch_shape x n x n` Hessian of the negative log likelihood at the mode.

        :math:`D^\top \Lambda D / s^2` with the Laplace state's curvature. In
        training mode, with a clamp binding at the mode, it is taken where
        ``PairwiseGP`` takes it, after the first of its two Newton steps
        (:func:`~prefopt.models.laplace.pairwise_gp_state`), so that its gradient is
        ``PairwiseGP``'s. ``PairwiseGP``'s ``likelihood_hess``, read by BoTorch's
        ``PairwiseLaplaceMarginalLogLikelihood``; that MLL's formula knows neither
        comparison weights nor kinds of other noise, so both are refused here.

        Raises:
            UnsupportedError: With weights other than one or kinds of a noise other
                than that of answered preferences (fit with prefopt's
                ``LaplaceMarginalLogLikelihood``, which handles both).
        """
        if self._datapoints is None or self._weights is None:
            return None
        kinds = cast(Tensor, getattr(self, "_kinds", None))
        likelihood: Any = self.likelihood
        noise = likelihood.noise
        if not bool((self._weights == 1).all()) or (
            kinds is not None and not bool((noise[kinds] == noise[0]).all())
        ):
            raise UnsupportedError(
                "BoTorch's PairwiseLaplaceMarginalLogLikelihood has no comparison weights "
                "or kinds: got weights other than 1 or kinds of another noise; use "
                "prefopt.models.LaplaceMarginalLogLikelihood(model.likelihood, model)"
            )
        # the curvature of the Laplace state: at the mode in eval mode; in training
        # mode at PairwiseGP's first Newton step (differentiable, as PairwiseGP's)
        state = self.laplace_state(differentiable=self.training)
        D = cast(Tensor, self.D)
        scale = likelihood.scale(torch.zeros((), dtype=torch.long)).to(D)
        lam = (state.sqrt_lam * state.sqrt_lam / (scale * scale)).to(D)  # batch x m
        return D.transpose(-1, -2) @ (lam.unsqueeze(-1) * D)
