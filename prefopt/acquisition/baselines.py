r"""Baseline query strategies: uniformly random pairs, EUBO on all pairs, qEUBO in a box.

- :class:`RandomQuery`: two distinct candidates uniformly at random (or two
  uniform points of a box).
- :class:`DiscreteEUBO`: the value of BoTorch's ``AnalyticExpectedUtilityOfBestOption``
  [Lin2022bope]_ on every pair of a discrete candidate set, in chunks, in closed
  form from one joint posterior over the candidates (so each pair costs a
  lookup, not a model call).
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

import math
from typing import Any

import torch
from botorch.acquisition.preference import SIGMA_JITTER, qExpectedUtilityOfBestOption
from botorch.models.model import Model
from botorch.optim import optimize_acqf
from botorch.sampling.normal import SobolQMCNormalSampler
from torch import Tensor

from prefopt import random as prandom
from prefopt.acquisition.base import Query, QueryStrategy, check_candidates
from prefopt.acquisition.candidates import check_bounds
from prefopt.data import check_count
from prefopt.exceptions import InputDataError
from prefopt.random import GeneratorLike
from prefopt.validation import check_strategy_call

__all__ = ["ContinuousQEUBO", "DiscreteEUBO", "RandomQuery", "pair_query"]


def pair_query(points: Tensor, idx: Tensor | None) -> Query:
    """A query executing two actions (`batch x 2 x d`) and asking which is better.

    Args:
        points: `batch x 2 x d` the pair.
        idx: `batch x 2` their candidate rows, or None (box points).

    Returns:
        The :class:`Query` (the pair is not asked where both actions are equal).
    """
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
        return pair_query(points, idx)


def pair_eubo(mean: Tensor, cov: Tensor, pairs: Tensor) -> Tensor:
    r"""Analytic EUBO :math:`E[\max(f_i, f_j)]` of pairs under a joint Gaussian.

    With :math:`\delta = \mu_i - \mu_j` and :math:`s^2 = \Sigma_{ii} + \Sigma_{jj}
    - 2 \Sigma_{ij}` (clamped below at BoTorch's ``SIGMA_JITTER``, as BoTorch's
    ``AnalyticExpectedUtilityOfBestOption`` does),
    :math:`E[\max] = \mu_j + s\,(\varphi(u) + u\,\Phi(u))`, :math:`u = \delta / s`:
    the same value as BoTorch's acquisition function, read from one joint
    posterior instead of one model call per pair.

    Args:
        mean: `batch x N` posterior means; cov: `batch x N x N` covariance.
        pairs: `P x 2` long candidate indices.

    Returns:
        `P x batch` values.
    """
    i, j = pairs[:, 0], pairs[:, 1]
    mi, mj = mean[..., i], mean[..., j]  # batch x P
    diag = cov.diagonal(dim1=-2, dim2=-1)  # batch x N
    cij = cov[..., i, j]  # batch x P
    var = diag[..., i] + diag[..., j] - 2 * cij
    sigma = var.clamp_min(SIGMA_JITTER).sqrt()
    u = (mi - mj) / sigma
    pdf = torch.exp(-0.5 * u * u) / math.sqrt(2 * math.pi)
    val = mj + sigma * (pdf + u * torch.special.ndtr(u))
    return val.movedim(-1, 0)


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
        candidate_mask: Tensor | None = None,
    ) -> Query:
        """The pair of candidates with the largest EUBO (ties: the first).

        Args:
            candidates: `N x d` or `batch x N x d`.
            buffer, buffer_mask, generator: Unused (EUBO is deterministic).
            candidate_mask: `batch x N` bool, False for padding candidates, which
                are never chosen.
        """
        candidates = check_candidates(candidates, self.model)
        check_strategy_call(generator, buffer, buffer_mask, candidates=candidates, model=self.model)
        N = candidates.shape[-2]
        if N < 2:
            raise InputDataError(f"DiscreteEUBO needs at least 2 candidates, got {N}")
        with torch.no_grad():
            post: Any = self.model.posterior(candidates)
            mean = post.mean.squeeze(-1)  # batch x N
            cov = post.covariance_matrix  # batch x N x N
            pairs = torch.combinations(torch.arange(N), 2)  # P x 2
            batch = mean.shape[:-1]
            best_val = torch.full(batch, -float("inf"), dtype=mean.dtype)
            best_idx = torch.zeros(*batch, 2, dtype=torch.long)
            for start in range(0, pairs.shape[0], self.chunk_size):
                chunk = pairs[start : start + self.chunk_size]  # c x 2
                vals = pair_eubo(mean, cov, chunk)  # c x batch
                if candidate_mask is not None:
                    ok = candidate_mask[..., chunk[:, 0]] & candidate_mask[..., chunk[:, 1]]
                    vals = vals.masked_fill(~ok.movedim(-1, 0), -float("inf"))  # c x batch
                v, i = vals.max(0)
                better = v > best_val
                best_val = torch.where(better, v, best_val)
                best_idx = torch.where(better.unsqueeze(-1), chunk[i], best_idx)
        cand = candidates.expand(*best_idx.shape[:-1], *candidates.shape[-2:])
        d = cand.shape[-1]
        points = cand.gather(-2, best_idx.unsqueeze(-1).expand(*best_idx.shape, d))
        return pair_query(points, best_idx)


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
        return pair_query(points.detach(), None)
