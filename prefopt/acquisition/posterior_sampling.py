r"""Posterior-sampling query strategies: CoSpar, Self-Sparring, Dueling Posterior Sampling.

CoSpar [Tucker2020cospar]_ (thesis Algorithm 13): draw ``n`` joint posterior
samples of the utility on the candidate set, execute the argmax of each, and
ask for a preference between every pair of the ``n`` new actions and between
each new action and each of the ``b`` most recently executed actions.

- ``n > 1, b = 0`` is Self-Sparring [Sui2017multi]_ (:meth:`CoSpar.self_sparring`).
- ``n = 1, b = 1`` asks "better or worse than last time?"
  (:meth:`CoSpar.better_or_worse`).
- :class:`DuelingPosteriorSampling` [Novoseller2020dps]_ is ``n = 2, b = 0``: two
  independent posterior draws (for a Bayesian linear utility, two weight draws),
  the argmax of each over the action set, one preference between them.

Duplicate actions are kept (as in the reference code); a pair of identical
actions is masked out of the questions. Joint sampling over ``N`` candidates
costs an ``N x N`` factorization of the prior, cached across iterations when the
candidate set and hyperparameters stay fixed (see
:mod:`prefopt.models.sampling`).

.. [Tucker2020cospar] M. Tucker*, E. Novoseller*, et al. Preference-based learning
   for exoskeleton gait optimization. ICRA 2020.
.. [Sui2017multi] Y. Sui, V. Zhuang, J. Burdick, Y. Yue. Multi-dueling bandits
   with dependent arms. UAI 2017.
.. [Novoseller2020dps] E. Novoseller, Y. Wei, Y. Sui, Y. Yue, J. Burdick. Dueling
   posterior sampling for preference-based reinforcement learning. UAI 2020.
"""

from __future__ import annotations

import itertools

import torch
from botorch.models.model import Model
from torch import Tensor

from prefopt.acquisition.base import Query, QueryStrategy, check_candidates
from prefopt.exceptions import InputDataError
from prefopt.models.sampling import CandidatePrior, joint_samples
from prefopt.random import GeneratorLike
from prefopt.validation import all_finite, check_strategy_call

__all__ = ["CoSpar", "DuelingPosteriorSampling", "cospar_pairs", "select_argmax"]


def cospar_pairs(num_new: int, buffer_size: int) -> Tensor:
    """The CoSpar question pattern: `p x 2` indices into ``[new..., buffer...]``.

    Every pair ``(i, j), i < j`` of new actions, then every ``(i, num_new + k)``.
    """
    new = list(itertools.combinations(range(num_new), 2))
    buf = [(i, num_new + k) for i in range(num_new) for k in range(buffer_size)]
    return torch.tensor(new + buf, dtype=torch.long).view(-1, 2)


def select_argmax(
    samples: Tensor,
    candidates: Tensor,
    *,
    buffer: Tensor | None = None,
    buffer_mask: Tensor | None = None,
    buffer_size: int = 0,
    candidate_mask: Tensor | None = None,
) -> Query:
    r"""CoSpar's selection from given samples (pure; used with hand-made samples in tests).

    Args:
        samples: `n x batch x N` joint samples on the candidates.
        candidates: `N x d` or `batch x N x d`.
        buffer: `batch x b' x d` recently executed actions, most recent last; the
            last ``buffer_size`` rows are used.
        buffer_mask: `batch x b'` bool (default all True).
        buffer_size: ``b``.
        candidate_mask: `batch x N` bool, False for padding candidates.

    Returns:
        The :class:`Query`.
    """
    n = samples.shape[0]
    batch = samples.shape[1:-1]
    if candidate_mask is not None:
        samples = samples.masked_fill(~candidate_mask, float("-inf"))
    idx = samples.argmax(-1).movedim(0, -1)  # batch x n
    cand = candidates.expand(*batch, *candidates.shape[-2:])
    d = cand.shape[-1]
    points = cand.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, d))  # batch x n x d
    b = buffer_size
    dtype, device = points.dtype, points.device
    if b > 0 and buffer is not None and buffer.shape[-2] > 0:
        buf = buffer[..., -b:, :].to(points).expand(*batch, -1, d)  # batch x b' x d
        mask = (
            torch.ones(buf.shape[:-1], dtype=torch.bool, device=device)
            if buffer_mask is None
            else buffer_mask[..., -b:].expand(*batch, -1)
        )
        pad = b - buf.shape[-2]
        if pad > 0:  # fewer than b actions executed so far
            buf = torch.cat([torch.zeros(*batch, pad, d, dtype=dtype, device=device), buf], -2)
            mask = torch.cat([torch.zeros(*batch, pad, dtype=torch.bool, device=device), mask], -1)
    else:
        buf = torch.zeros(*batch, b, d, dtype=dtype, device=device)
        mask = torch.zeros(*batch, b, dtype=torch.bool, device=device)
    items = torch.cat([points, buf], dim=-2)  # batch x (n + b) x d
    valid = torch.cat([torch.ones(*batch, n, dtype=torch.bool, device=device), mask], -1)
    pairs = cospar_pairs(n, b).to(device)  # p x 2
    first, second = items[..., pairs[:, 0], :], items[..., pairs[:, 1], :]  # batch x p x d
    distinct = (first != second).any(-1)  # batch x p
    pair_mask = distinct & valid[..., pairs[:, 0]] & valid[..., pairs[:, 1]]
    return Query(
        points=points,
        candidate_indices=idx,
        items=items,
        pairs=pairs.expand(*batch, -1, 2),
        pair_mask=pair_mask,
    )


class CoSpar(QueryStrategy):
    r"""CoSpar with ``n`` posterior samples per iteration and a buffer of ``b``.

    Example:
        >>> strategy = CoSpar(model, num_samples=1, buffer_size=1)
        >>> query = strategy(grid, buffer=last_action, generator=g)
    """

    def __init__(
        self,
        model: Model,
        num_samples: int = 1,
        buffer_size: int = 1,
        *,
        prior: CandidatePrior | None = None,
    ) -> None:
        r"""Create the strategy.

        Args:
            model: A one-output BoTorch model (PreferenceGP or a linear utility).
            num_samples: ``n >= 1`` actions per iteration.
            buffer_size: ``b >= 0`` recently executed actions to compare against.
            prior: A cached prior factor on a fixed candidate set (optional).
        """
        super().__init__(model)
        self.check_schedule(num_samples, buffer_size)
        self.num_samples = num_samples
        self.buffer_size = buffer_size
        self.prior = prior

    @staticmethod
    def check_schedule(num_samples: object, buffer_size: object) -> None:
        """Validate ``n >= 1`` and ``b >= 0`` (and that some question is asked)."""
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise InputDataError(f"num_samples (n) must be an int >= 1, got {num_samples!r}")
        if isinstance(buffer_size, bool) or not isinstance(buffer_size, int) or buffer_size < 0:
            raise InputDataError(f"buffer_size (b) must be an int >= 0, got {buffer_size!r}")
        if num_samples == 1 and buffer_size == 0:
            raise InputDataError("n = 1 with b = 0 asks no question: use b >= 1 or n >= 2")

    @staticmethod
    def check_buffer(buffer: Tensor, dim: int) -> None:
        """Validate the recently executed actions: a finite `batch x b' x d` tensor."""
        if not isinstance(buffer, Tensor) or buffer.dim() < 2 or buffer.shape[-1] != dim:
            shape = tuple(buffer.shape) if isinstance(buffer, Tensor) else type(buffer).__name__
            raise InputDataError(f"buffer must be `batch x b x {dim}`, got {shape}")
        if not all_finite(buffer):
            raise InputDataError("buffer must be finite (got NaN or inf)")

    @classmethod
    def self_sparring(cls, model: Model, num_samples: int = 2, **kwargs: object) -> CoSpar:
        """Self-Sparring: ``n >= 2`` samples, no buffer."""
        return cls(model, num_samples=num_samples, buffer_size=0, **kwargs)  # type: ignore[arg-type]

    @classmethod
    def better_or_worse(cls, model: Model, **kwargs: object) -> CoSpar:
        """``n = 1, b = 1``: "did you like this more or less than the last one?"."""
        return cls(model, num_samples=1, buffer_size=1, **kwargs)  # type: ignore[arg-type]

    def __call__(
        self,
        candidates: Tensor,
        *,
        buffer: Tensor | None = None,
        buffer_mask: Tensor | None = None,
        generator: GeneratorLike = None,
        candidate_mask: Tensor | None = None,
        base_samples: Tensor | None = None,
    ) -> Query:
        """Draw ``n`` joint samples on ``candidates`` and select (see :func:`select_argmax`).

        ``base_samples`` (optional): `n x base_sample_shape` standard normals of
        the model's posterior on ``candidates``, transformed instead of drawing
        from ``generator`` (then unused); for a linear utility they are
        `n x batch x p`, one weight draw per sample, so draws made ahead of time
        can be replayed.
        """
        candidates = check_candidates(candidates, self.model)
        generator = check_strategy_call(
            generator, buffer, buffer_mask, candidate_mask, candidates, self.model,
            num_samples=self.num_samples,
        )
        if buffer is not None:
            self.check_buffer(buffer, candidates.shape[-1])
        if base_samples is None:
            samples = joint_samples(
                self.model,
                candidates,
                self.num_samples,
                generator=generator,
                prior=self.prior,
                candidate_mask=candidate_mask,
            )  # n x batch x N
        else:
            samples = self._from_base_samples(candidates, base_samples)
        return select_argmax(
            samples,
            candidates,
            buffer=buffer,
            buffer_mask=buffer_mask,
            buffer_size=self.buffer_size,
            candidate_mask=candidate_mask,
        )

    def _from_base_samples(self, candidates: Tensor, base_samples: Tensor) -> Tensor:
        """`n x batch x N` posterior samples on ``candidates`` from given standard normals."""
        with torch.no_grad():
            post = self.model.posterior(candidates)
            shape = torch.Size([self.num_samples]) + post.base_sample_shape
            if not isinstance(base_samples, Tensor) or base_samples.shape != shape:
                got = (
                    tuple(base_samples.shape)
                    if isinstance(base_samples, Tensor)
                    else type(base_samples).__name__
                )
                raise InputDataError(
                    f"base_samples must be `n x base_sample_shape` = {tuple(shape)}, got {got}"
                )
            if not base_samples.is_floating_point() or not all_finite(base_samples):
                raise InputDataError(
                    "base_samples must be finite floating standard normals, got "
                    f"{base_samples.dtype}"
                    + ("" if not base_samples.is_floating_point() else " with NaN/inf")
                )
            base = base_samples.to(candidates)
            samples = post.rsample_from_base_samples(torch.Size([self.num_samples]), base)
        return samples.squeeze(-1)


class DuelingPosteriorSampling(CoSpar):
    r"""DPS for the (generalized linear) dueling bandit: two draws, their argmaxes, one duel."""

    def __init__(self, model: Model, *, prior: CandidatePrior | None = None) -> None:
        """Create the strategy (``n = 2, b = 0``)."""
        super().__init__(model, num_samples=2, buffer_size=0, prior=prior)
