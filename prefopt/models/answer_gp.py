r"""AnswerGP: a preference GP whose rows are strict, tied, graded or ordinal-label answers.

Every answer observes the same latent utility through one batched Laplace
approximation (:mod:`prefopt.models.laplace`): a pair row through
:math:`(f_i - f_j) / s` and a label row ``[i, i]`` through :math:`f_i`, each with
the interval likelihood of its :class:`~prefopt.data.AnswerType`
(:class:`~prefopt.models.ordinal.AnswerLikelihood`). All of these likelihoods
are log-concave, so the mode is unique and the damped Newton solver converges.

The evidence is differentiated by autograd through one Newton step at the mode
(implicit function theorem), so the band, cut points, label thresholds and
label noise are fitted with the kernel by
``fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model))``.
"""

from __future__ import annotations

from typing import Any

import torch
from gpytorch.distributions import MultivariateNormal
from torch import Tensor

from prefopt.data import (
    AnswerType,
    PreferenceData,
    check_answers,
    check_new_observations,
    per_comparison,
)
from prefopt.exceptions import InputDataError
from prefopt.models import laplace
from prefopt.models.candidates import CandidateCache
from prefopt.models.intervals import RowLink
from prefopt.models.ordinal import AnswerLikelihood
from prefopt.models.posterior_covariance import LaplacePosteriorCovariance
from prefopt.models.preference_gp import PreferenceGP

__all__ = ["AnswerGP"]


class AnswerGP(PreferenceGP):
    r"""Laplace preference GP over strict, tie, graded and label rows.

    Example:
        >>> lik = AnswerLikelihood(band=0.3, thresholds=[-1.0, 0.0, 1.0])
        >>> data = PreferenceData(X).append_tie(0, 1).append_label(2, 3)
        >>> model = AnswerGP.from_data(data, likelihood=lik)
    """

    _answers: Tensor
    _levels: Tensor

    def __init__(
        self,
        datapoints: Tensor,
        comparisons: Tensor,
        *,
        answers: Tensor | None = None,
        levels: Tensor | None = None,
        weights: Tensor | None = None,
        likelihood: AnswerLikelihood | None = None,
        **kwargs: Any,
    ) -> None:
        r"""Create the model.

        Args:
            datapoints: `batch_shape x n x d` float64 points.
            comparisons: `batch_shape x m x 2` long rows (``[i, i]`` for a label).
            answers: `batch_shape x m` :class:`~prefopt.data.AnswerType` values
                (default all strict).
            levels: `batch_shape x m` label levels (read on label rows; default 0).
            weights: `batch_shape x m` weights (default 1; 0 = padding).
            likelihood: The :class:`~prefopt.models.ordinal.AnswerLikelihood`
                (default probit, unit noise, no band).
            **kwargs: As :class:`~prefopt.models.PreferenceGP` (kinds,
                covar_module, nugget, input_transform, newton_tol, ...), except
                a ``candidates`` cache's pair-only parts (``gram``, ``rows``).

        Raises:
            InputDataError: On bad rows (see :func:`~prefopt.data.check_answers`),
                levels outside the likelihood's scale, or graded rows without a cut.
        """
        cache = kwargs.get("candidates")
        if cache is not None and (cache.gram is not None or cache.rows is not None):
            raise InputDataError(
                "AnswerGP takes no precomputed pair Gram matrix or candidate rows "
                "(CandidateCache.gram, CandidateCache.rows): its rows are not all pairs"
            )
        # the datapoints are kept as given (no consolidation): label rows observe them
        kwargs["candidates"] = cache if cache is not None else CandidateCache()
        if comparisons.dim() < 2:
            raise InputDataError(
                f"comparisons must be `batch_shape x m x 2`, got {tuple(comparisons.shape)}"
            )
        shape = comparisons.shape[:-1]
        dev = comparisons.device
        answers = torch.zeros(shape, dtype=torch.long, device=dev) if answers is None else answers
        levels = torch.zeros(shape, dtype=torch.long, device=dev) if levels is None else levels
        answers = per_comparison(answers, shape, "answers")
        levels = per_comparison(levels, shape, "levels")
        if weights is None:
            weights = torch.ones(shape, dtype=torch.float64, device=dev)
        weights = per_comparison(weights, shape, "weights").to(torch.float64)
        check_answers(comparisons, answers, levels, weights)
        label = answers == AnswerType.LABEL
        # the pair checks of PreferenceGP see label rows ([i, i]) as padding
        super().__init__(
            datapoints,
            comparisons,
            weights=torch.where(label, 0.0, weights),
            likelihood=likelihood or AnswerLikelihood(),
            **kwargs,
        )
        if not isinstance(self.likelihood, AnswerLikelihood):
            raise InputDataError(
                f"AnswerGP needs an AnswerLikelihood, got {type(self.likelihood).__name__}"
            )
        batch = self.batch_shape
        m = self._data[1].shape[-2]
        self.__dict__.update(
            _weights=weights.to(self._data[0]).expand(*batch, m),
            _answers=answers.long().expand(*batch, m),
            _levels=levels.long().expand(*batch, m),
        )
        self._link()  # validates levels and graded rows against the likelihood

    @classmethod
    def from_data(cls, data: PreferenceData, **kwargs: Any) -> AnswerGP:
        """A model of one :class:`~prefopt.data.PreferenceData` (its rows, kinds, answers)."""
        return cls(
            data.datapoints,
            data.comparisons,
            answers=data.answers,
            levels=data.levels,
            weights=data.weights,
            kinds=data.kinds,
            **kwargs,
        )

    @property
    def answers(self) -> Tensor:
        """`batch_shape x m` answer types."""
        return self._answers

    @property
    def levels(self) -> Tensor:
        """`batch_shape x m` label levels."""
        return self._levels

    @property
    def _data(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(datapoints, comparisons, weights, kinds)`` (an AnswerGP always has data)."""
        return self._require_data("AnswerGP")

    # ------------------------------------------------------------ observations
    def _link(self) -> RowLink:
        lik = self.likelihood
        assert isinstance(lik, AnswerLikelihood)
        return lik.bind(self._answers, self._levels, self._data[3])

    def _observations(self) -> laplace.RowObservations:  # type: ignore[override]
        lik = self.likelihood
        assert isinstance(lik, AnswerLikelihood)
        scale = lik.row_scale(self._data[3], self._answers).to(self._data[0])
        return laplace.RowObservations(self._data[1], scale, self._answers != AnswerType.LABEL)

    def observation_rows(self) -> laplace.RowObservations:
        """The rows as observations of the latent values (pairs and labels), for samplers."""
        return self._observations()

    def _gram(self) -> tuple[Tensor, Tensor, laplace.RowObservations]:  # type: ignore[override]
        X = self._transform(self._data[0])
        obs = self._observations()
        if self._candidate_index is not None and not torch.is_grad_enabled():
            Kc = self._candidate_prior.covariance
            obs_c = obs.remap(self._candidate_index)
            return X, obs_c.gram_from_shared(Kc) if Kc.dim() == 2 else obs_c.gram(Kc), obs
        return X, obs.gram(self.prior_covariance(X, X)), obs

    def candidate_adjoint_times(self, v: Tensor) -> Tensor:
        r""":math:`K(X_*, X) \tilde A^\top v` on the attached candidates (`... x batch x N`)."""
        if self._candidate_index is None:
            raise InputDataError("no candidate prior is attached to this model")
        obs_c = self._observations().remap(self._candidate_index)
        Kc = self._candidate_prior.covariance
        u = obs_c.adjoint(v, Kc.shape[-1])
        return u @ Kc if Kc.dim() == 2 else (Kc @ u.unsqueeze(-1)).squeeze(-1)

    # ------------------------------------------------------------------- mode
    def mode_link(self) -> RowLink:
        """The rows' link (strict, tied, graded, label): what the Newton solve iterates with."""
        return self._link()

    def log_marginal_likelihood(self) -> Tensor:
        """Laplace log evidence (`batch_shape`), differentiable in every hyperparameter."""
        state, M = self.laplace_state_and_gram(torch.is_grad_enabled())
        if M is None:  # a cached mode: the Gram matrix of the evidence
            M = self._gram()[1]
        return laplace.log_evidence(M, state, self.mode_link(), self._data[2])

    def _apply(self, fn: Any, *args: Any, **kwargs: Any) -> AnswerGP:
        self = super()._apply(fn, *args, **kwargs)  # type: ignore[assignment]
        self._answers, self._levels = fn(self._answers), fn(self._levels)
        return self

    # -------------------------------------------------------------- prediction
    def forward(self, X: Tensor) -> MultivariateNormal:
        """The Laplace posterior at ``X`` (`batch x q x d`) as a MultivariateNormal."""
        Xt = self._transform(X)
        Xtrain = self._transform(self._data[0])
        state = self.laplace_state(differentiable=self.training)
        cross = self._observations().cross(self.prior_covariance(Xtrain, Xt))  # batch x m x q
        mean, V = laplace.posterior_root(state, cross)
        cov = LaplacePosteriorCovariance(self.covar_module(Xt, Xt), V, Xt, self.nugget)
        return MultivariateNormal(mean, cov)

    def condition_on_observations(self, X: Tensor, Y: Tensor, **kwargs: Any) -> AnswerGP:
        r"""A new model with ``X`` appended and strict comparisons ``Y`` among them added.

        As :meth:`PreferenceGP.condition_on_observations` (``Y`` indexes ``X``; a
        leading ``num_fantasies`` dim gives a batched model); optional keyword
        arguments ``weights``, ``kinds``, ``answers`` and ``levels`` give one value
        per new row (default 1, preference, strict, 0).
        """
        if Y.is_floating_point() or Y.dtype == torch.bool or Y.shape[-1] != 2:
            raise InputDataError(
                "AnswerGP.condition_on_observations expects `... x m x 2` long rows "
                f"into X, got {Y.dtype} of shape {tuple(Y.shape)}"
            )
        check_new_observations(X, Y, self._data[0].shape[-1])
        n = self._data[0].shape[-2]
        batch = torch.broadcast_shapes(Y.shape[:-2], X.shape[:-2], self.batch_shape)
        X_all = torch.cat(
            [
                self._data[0].expand(*batch, *self._data[0].shape[-2:]),
                X.to(self._data[0]).expand(*batch, *X.shape[-2:]),
            ],
            dim=-2,
        )
        shape = (*batch, Y.shape[-2])
        defaults = {"weights": 1.0, "kinds": 0, "answers": 0, "levels": 0}
        rows: dict[str, Tensor] = {}
        for name, value in defaults.items():
            old = getattr(self, f"_{name}")
            new = kwargs.get(name)
            new = (
                torch.full(shape, value, dtype=old.dtype, device=old.device) if new is None else new
            )
            new = per_comparison(new, shape, name).to(old.dtype)
            rows[name] = torch.cat([old.expand(*batch, -1), new], -1)
        comps = torch.cat(
            [self._data[1].expand(*batch, -1, 2), (Y.long() + n).expand(*shape, 2)], -2
        )
        new_model = AnswerGP(
            X_all,
            comps,
            likelihood=self._copy(self.likelihood),
            covar_module=self._copy(self.covar_module),
            nugget=self.nugget,
            newton_tol=self.newton_tol,
            max_newton_iter=self.max_newton_iter,
            **rows,
        )
        transform = self._copy(getattr(self, "input_transform", None))
        if transform is not None:
            new_model.input_transform = transform.eval()
        if self._state is not None:
            beta = self._state.beta.expand(*batch, -1)
            new_model._warm_beta = torch.cat([beta, beta.new_zeros(shape)], -1)
        new_model.train(self.training)
        return new_model
