r"""PreferenceGP's Laplace state: prior covariances, the cached mode and the evidence.

A base of :class:`~prefopt.models.preference_gp.PreferenceGP`. The mode is found
by :func:`~prefopt.models.laplace.find_mode` once per data and hyperparameter
values (told apart by the values of every parameter and buffer, :meth:`_key`),
warm-started from the last one and cached; candidate-set caches
(:mod:`prefopt.models.candidates`) replace kernel evaluations while the
hyperparameters they were computed for are the model's. :meth:`mode_link` is the
link the Newton solve iterates with (a hook for
:class:`~prefopt.models.answer_gp.AnswerGP`'s rows), so that every model finds
its mode in :meth:`laplace_state_and_gram`.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor

from prefopt.data import equal_points
from prefopt.exceptions import InputDataError, InputDataWarning
from prefopt.models import laplace
from prefopt.models.candidates import CandidatePrior, locate
from prefopt.models.rbf_gram import fused_pair_gram, rbf_laplace_evidence

__all__ = ["PreferenceGPLaplace"]


class PreferenceGPLaplace:
    """The Laplace state of a :class:`~prefopt.models.preference_gp.PreferenceGP`.

    A base class (not a model on its own): it reads the model's data through
    :meth:`_require_data` and its modules (``covar_module``, ``likelihood``).
    """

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

    if TYPE_CHECKING:  # the model's
        likelihood: Any
        covar_module: Any
        batch_shape: torch.Size

        def _require_data(self, what: str) -> tuple[Tensor, Tensor, Tensor, Tensor]: ...
        def _transform(self, X: Tensor) -> Tensor: ...

    def _cleared_caches(self) -> dict[str, Any]:
        """The cached results, all unset (for ``__dict__.update`` when the data change)."""
        return dict(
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

    # ---------------------------------------------------------------- kernels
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
        stack: list[torch.nn.Module] = [cast(torch.nn.Module, self)]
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

    def mode_link(self) -> Any:
        """The link the Newton solve of the mode iterates with: the model's likelihood.

        A hook: :class:`~prefopt.models.answer_gp.AnswerGP` gives its rows' link
        (strict, tied, graded and label rows), so that both models find their
        mode in :meth:`laplace_state_and_gram`. The evidence
        (:meth:`log_marginal_likelihood`) and the posterior's curvature read
        ``self.likelihood``: a subclass whose rows have another link overrides
        those as well, as ``AnswerGP`` does.
        """
        return self.likelihood

    def laplace_state(self, differentiable: bool = False) -> laplace.LaplaceState:
        """The Laplace mode, warm-started and cached while hyperparameters are unchanged.

        Args:
            differentiable: Re-attach the mode to the hyperparameters' graph with
                one Newton step (for evidence gradients).
        """
        return self.laplace_state_and_gram(differentiable)[0]

    def laplace_state_and_gram(
        self, differentiable: bool = False
    ) -> tuple[laplace.LaplaceState, Tensor | None]:
        """:meth:`laplace_state` and the Gram matrix `batch x m x m` it was found for.

        The Gram matrix is ``None`` where it was not needed (a cached mode, not
        re-attached).
        """
        weights = self._require_data("the Laplace mode")[2]
        key = self._key()
        self._drop_stale_fixed(key)
        valid = self._cache_valid(key)
        M = None
        if not valid or differentiable:
            _, M, _ = self._gram()
            if not valid:
                self._state = laplace.find_mode(
                    M,
                    self.mode_link(),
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
            assert M is not None
            link = self.mode_link()
            return laplace.differentiable_state(M, self._state, link, weights), M
        return self._state, M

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
