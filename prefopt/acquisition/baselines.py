r"""Baseline query strategies: uniformly random pairs, EUBO on all pairs, qEUBO in a box.

- :class:`RandomQuery`: two distinct candidates uniformly at random (or two
  uniform points of a box).
- :class:`DiscreteEUBO`: BoTorch's ``AnalyticExpectedUtilityOfBestOption``
  [Lin2022bope]_ evaluated on every pair of a discrete candidate set, in chunks,
  from one joint posterior over the candidates (so each pair costs a lookup, not
  a model call).
- :class:`ContinuousQEUBO`: ``qExpectedUtilityOfBestOption`` [Astudillo2023qeubo]_
  maximized with ``optimize_acqf`` over a box.

.. [Lin2022bope] Z. J. Lin, R. Astudillo, P. Frazier, E. Bakshy. Preference
   exploration for efficient Bayesian optimization with multiple outcomes.
   AISTATS 2022.
.. [Astudillo2023qeubo] R. Astudillo, Z. J. Lin, E. Bakshy, P. Frazier. qEUBO:
   a decision-theoretic acquisition function for preferential Bayesian
   optimization. AISTATS 2023.
"""

from __future__ import annotations

from typing import Any

import torch
from botorch.acquisition.preference import (
    AnalyticExpectedUtilityOfBestOption,
    qExpectedUtilityOfBestOption,
)
from botorch.models.model import Model
from botorch.optim import optimize_acqf
from botorch.posteriors.gpytorch import GPyTorchPosterior
from botorch.sampling.normal import SobolQMCNormalSampler
from gpytorch.distributions import MultivariateNormal
from linear_operator import to_linear_operator
from torch import Tensor

from prefopt import random as prandom
from prefopt.acquisition.base import Query, QueryStrategy, check_candidates
from prefopt.acquisition.candidates import check_bounds
from prefopt.data import check_count
from prefopt.exceptions import InputDataError
from prefopt.random import GeneratorLike
from prefopt.validation import check_strategy_call

__all__ = ["ContinuousQEUBO", "DiscreteEUBO", "RandomQuery"]


def _pair_query(points: Tensor, idx: Tensor | None) -> Query:
    batch = points.shape[:-2]
    pairs = torch.tensor([[0, 1]]).expand(*batch, 1, 2)
    mask = (points[..., 0, :] != points[..., 1, :]).any(-1, keepdim=True)  # batch x 1
    return Query(points=points, candidate_indices=idx, items=points, pairs=pairs, pair_mask=mask)


class RandomQuery(QueryStrategy):
    """Two distinct candidates chosen uniformly at random (the model is not used)."""

    def __call__(
        self,
        candidates: Tensor,
        *,
        buffer: Tensor | None = None,
        buffer_mask: Tensor | None = None,
        generator: GeneratorLike = None,
    ) -> Query:
        """Pick the pair (`batch` from the model, candidates `N x d` or `batch x N x d`)."""
        candidates = check_candidates(candidates, self.model)
        generator = check_strategy_call(
            generator, buffer, buffer_mask, candidates=candidates, model=self.model
        )
        N = candidates.shape[-2]
        if N < 2:
            raise InputDataError(f"RandomQuery needs at least 2 candidates, got {N}")
        batch = self.model.batch_shape
        first = prandom.randint(0, N, batch, generator)
        second = (first + prandom.randint(1, N, batch, generator)) % N
        idx = torch.stack([first, second], dim=-1)  # batch x 2
        cand = candidates.expand(*batch, *candidates.shape[-2:])
        d = cand.shape[-1]
        points = cand.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, d))  # batch x 2 x d
        return _pair_query(points, idx)


class _LookupModel(Model):
    """A joint Gaussian over N discrete items, addressed by float indices `... x q x 1`."""

    def __init__(self, mean: Tensor, cov: Tensor) -> None:
        super().__init__()
        self._mean, self._cov = mean, cov  # batch x N, batch x N x N
        self.datapoints = mean.new_zeros(1, 1)  # for EUBO's dtype lookup

    @property
    def num_outputs(self) -> int:
        return 1

    @property
    def batch_shape(self) -> torch.Size:
        return self._mean.shape[:-1]

    def posterior(self, X: Tensor, *args: Any, **kwargs: Any) -> GPyTorchPosterior:
        idx = X.squeeze(-1).long()  # t x batch x q
        mean = self._mean.unsqueeze(0).expand(idx.shape[0], *self._mean.shape).gather(-1, idx)
        cov = self._cov.unsqueeze(0).expand(idx.shape[0], *self._cov.shape)
        q = idx.shape[-1]
        N = cov.shape[-1]
        rows = cov.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, N))  # t x batch x q x N
        sub = rows.gather(-1, idx.unsqueeze(-2).expand(*idx.shape[:-1], q, q))
        # lazy: a rank-deficient block (a linear utility) needs no Cholesky for EUBO
        return GPyTorchPosterior(MultivariateNormal(mean, to_linear_operator(sub)))


class DiscreteEUBO(QueryStrategy):
    """Analytic EUBO on every pair of a discrete candidate set (chunked)."""

    def __init__(self, model: Model, chunk_size: int = 65536) -> None:
        """Create the strategy.

        Args:
            model: A one-output preference model.
            chunk_size: Pairs evaluated per EUBO call (an int >= 1).
        """
        super().__init__(model)
        self.chunk_size = check_count(chunk_size, "chunk_size")

    def __call__(
        self,
        candidates: Tensor,
        *,
        buffer: Tensor | None = None,
        buffer_mask: Tensor | None = None,
        generator: GeneratorLike = None,
    ) -> Query:
        """The pair of candidates with the largest EUBO (ties: the first)."""
        candidates = check_candidates(candidates, self.model)
        check_strategy_call(generator, buffer, buffer_mask, candidates=candidates, model=self.model)
        N = candidates.shape[-2]
        if N < 2:
            raise InputDataError(f"DiscreteEUBO needs at least 2 candidates, got {N}")
        with torch.no_grad():
            post: Any = self.model.posterior(candidates)
            mean = post.mean.squeeze(-1)  # batch x N
            cov = post.covariance_matrix  # batch x N x N
            lookup = _LookupModel(mean, cov)
            acqf = AnalyticExpectedUtilityOfBestOption(pref_model=lookup)
            pairs = torch.combinations(torch.arange(N), 2)  # P x 2
            batch = mean.shape[:-1]
            best_val = torch.full(batch, -float("inf"), dtype=mean.dtype)
            best_idx = torch.zeros(*batch, 2, dtype=torch.long)
            for start in range(0, pairs.shape[0], self.chunk_size):
                chunk = pairs[start : start + self.chunk_size]  # c x 2
                Xc = chunk.to(mean).view(-1, *([1] * len(batch)), 2, 1)
                Xc = Xc.expand(-1, *batch, 2, 1)  # c x batch x 2 x 1
                vals = acqf(Xc)  # c x batch
                v, i = vals.max(0)
                better = v > best_val
                best_val = torch.where(better, v, best_val)
                best_idx = torch.where(better.unsqueeze(-1), chunk[i], best_idx)
        cand = candidates.expand(*best_idx.shape[:-1], *candidates.shape[-2:])
        d = cand.shape[-1]
        points = cand.gather(-2, best_idx.unsqueeze(-1).expand(*best_idx.shape, d))
        return _pair_query(points, best_idx)


class ContinuousQEUBO(QueryStrategy):
    """qEUBO (q = 2) maximized by ``optimize_acqf`` over a box (unbatched models)."""

    def __init__(
        self,
        model: Model,
        bounds: Tensor,
        *,
        num_restarts: int = 4,
        raw_samples: int = 64,
        mc_samples: int = 64,
    ) -> None:
        """Create the strategy.

        Args:
            model: A one-output preference model with an empty batch shape.
            bounds: `2 x d` box.
            num_restarts, raw_samples: ``optimize_acqf`` settings.
            mc_samples: QMC samples of qEUBO.
        """
        super().__init__(model)
        self.bounds = check_bounds(bounds)
        self.num_restarts, self.raw_samples, self.mc_samples = num_restarts, raw_samples, mc_samples

    def __call__(
        self,
        candidates: Tensor | None = None,
        *,
        buffer: Tensor | None = None,
        buffer_mask: Tensor | None = None,
        generator: GeneratorLike = None,
    ) -> Query:
        """Optimize qEUBO; seeds for BoTorch are drawn from ``generator``."""
        generator = check_strategy_call(generator, buffer, buffer_mask, model=self.model)
        if len(self.model.batch_shape) > 0:
            raise InputDataError("ContinuousQEUBO supports unbatched models only")
        seed = int(prandom.randint(0, 2**31 - 1, (2,), generator)[0])
        sampler = SobolQMCNormalSampler(torch.Size([self.mc_samples]), seed=seed)
        acqf = qExpectedUtilityOfBestOption(pref_model=self.model, sampler=sampler)
        # parts of optimize_acqf draw from torch's global RNG: run it on a forked,
        # seeded copy, so the caller's global state is untouched and the result
        # depends on ``generator`` only
        cuda = [self.bounds.device] if self.bounds.device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda):
            torch.manual_seed(seed + 2)
            points, _ = optimize_acqf(
                acqf,
                bounds=self.bounds,
                q=2,
                num_restarts=self.num_restarts,
                raw_samples=self.raw_samples,
                options={"seed": seed + 1},
            )
        return _pair_query(points.detach(), None)
