r"""The next proposal of a session and its recommendation, as pure functions of its log.

The engine fits the model of the active responses (:class:`~prefopt.session.chain.ModelChain`)
and draws the next trial with prefopt's strategies:
:class:`~prefopt.acquisition.CoSpar` on the config's grid or
:class:`~prefopt.acquisition.LineCoSpar` in the box (its incumbent read from
the posterior mean on the visited actions that the recommendation uses too).

Purity: the proposal of trial ``t`` depends only on the config, the active
responses and ``t`` (the generator is seeded from the session seed and ``t``),
so a replay of the log reproduces every proposal bit for bit.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from prefopt import random as prandom
from prefopt.acquisition import CoSpar, LineCoSpar
from prefopt.acquisition.candidates import snap_to_grid
from prefopt.models.laplace import posterior_root
from prefopt.session.chain import _F64, ModelChain, _Link, _tail, coactive_target
from prefopt.session.log import Response

__all__ = ["Engine", "coactive_target", "trial_seed"]


def trial_seed(seed: int, trial: int) -> int:
    """The generator seed of a trial: a pure function of the session seed and the trial.

    Args:
        seed: The session's seed.
        trial: The trial number.

    Returns:
        A seed in ``[0, 2^63 - 1)``.
    """
    return (int(seed) * 1_000_003 + int(trial) * 7_919 + 17) % (2**63 - 1)


class Engine(ModelChain):
    """Proposals, recommendation and posterior slices of one session config."""

    @torch.no_grad()
    def visited_mean(self, link: _Link) -> Tensor:
        r"""Box: the posterior mean on the registry, :math:`K \tilde A^\top \beta` (`1 + V`)."""
        if link.mean is None:
            assert link.K is not None
            u = link.K.new_zeros(link.K.shape[-1])
            if link.comps:
                beta = self._state(link).beta  # m
                C = torch.tensor(link.comps, dtype=torch.long).view(-1, 2)
                kinds = torch.tensor(link.kinds, dtype=torch.long)
                v = beta / self.likelihood.scale(kinds).to(beta)
                u.index_add_(0, C[:, 0], v)
                u.index_add_(0, C[:, 1], -v)
            link.mean = link.K @ u
        return link.mean

    @torch.no_grad()
    def propose(self, responses: list[Response], trial: int) -> dict[str, Any]:
        """The proposal of ``trial`` after the active ``responses``.

        Args:
            responses: The active responses, in trial order (``LogState.active``).
            trial: The trial proposed (it seeds the generator).

        Returns:
            The payload of a ``proposal`` event: ``items`` (normalized, new ones
            first), ``pairs`` (``[[i, j]]`` or ``[]``), ``num_new``, ``seed``.
        """
        link = self.link(responses)
        cfg = self.config
        seed = trial_seed(cfg.seed, trial)
        g = torch.Generator().manual_seed(seed)
        b = cfg.buffer_size
        buf_rows = [list(x) for x in link.buffer[-b:]] if b > 0 else []
        buf = torch.tensor(buf_rows, dtype=_F64).view(-1, cfg.dim) if buf_rows else None
        if self.grid is not None:
            strategy = CoSpar(_tail(link), cfg.num_samples, b, prior=self.prior)
            query: Any = strategy(self.grid, buffer=buf, generator=g)
        else:
            strategy2 = _Line(
                self.visited_mean(link),
                _tail(link),
                self.bounds,
                self.steps,
                cfg.num_samples,
                b,
                coordinate_aligned=cfg.coordinate_aligned,
                snap=cfg.snap,
                max_redraws=cfg.max_redraws,
            )
            X = self._registry(link.points)
            mask = torch.ones(X.shape[0], dtype=torch.bool)
            mask[0] = False
            query = strategy2(X, buffer=buf, visited_mask=mask, generator=g)
        points = query.points.reshape(-1, cfg.dim)  # n x d
        items = points.tolist() + (buf_rows if buf is not None else [])
        pairs: list[list[int]] = []
        pm = query.pair_mask.reshape(-1)
        if pm.numel() > 0 and bool(pm[0]):  # asked (distinct actions, a buffer where needed)
            # with a buffer, A is the earlier (buffered) action and B the new one
            pairs = [[1, 0]] if cfg.num_samples == 1 else [[0, 1]]
        return {"items": items, "pairs": pairs, "num_new": cfg.num_samples, "seed": seed}

    # summaries ----------------------------------------------------------------------
    def candidates(self, responses: list[Response]) -> Tensor:
        """Where the recommendation is sought: the grid, or the visited actions."""
        if self.grid is not None:
            return self.grid
        pts = self.link(responses).points
        if not pts:
            return torch.full((1, self.config.dim), 0.5, dtype=_F64)
        return torch.tensor(pts, dtype=_F64)

    @torch.no_grad()
    def recommendation(self, responses: list[Response]) -> tuple[Tensor, float, float]:
        """Posterior-mean argmax over the candidates (grid, or visited actions).

        Args:
            responses: The active responses, in trial order.

        Returns:
            ``(x, mean, std)``: the `d` normalized action, its posterior mean and
            standard deviation.
        """
        link = self.link(responses)
        if link.recommendation is None:
            link.recommendation = self._recommend(link, responses)
        return link.recommendation

    def _recommend(self, link: _Link, responses: list[Response]) -> tuple[Tensor, float, float]:
        r"""Argmax of the posterior mean; its variance :math:`K_{kk} - \|V\|^2` (one column)."""
        X = self.candidates(responses)
        if self.grid is not None:
            mean = _tail(link).candidate_mean().reshape(-1)  # N
            K = self.prior.covariance if self.prior is not None else None
        elif link.points:
            mean = self.visited_mean(link)[1:]  # V (slot 0 is the placeholder)
            K = link.K
        else:
            mean = torch.zeros(1, dtype=_F64)
            K = None
        k = int(mean.argmax())
        if K is None:  # no data: the prior at the centre of the box
            var = float(self._probe.prior_covariance(X[:1], X[:1]).reshape(-1)[0])
            return X[k], 0.0, max(var, 0.0) ** 0.5
        col = k if self.grid is not None else k + 1
        prior_var = float(K[col, col])
        if not link.comps:
            return X[k], float(mean[k]), max(prior_var, 0.0) ** 0.5
        C = torch.tensor(link.comps, dtype=torch.long).view(-1, 2)
        inv = 1.0 / self.likelihood.scale(torch.tensor(link.kinds, dtype=torch.long)).to(K)
        cross = ((K[C[:, 0], col] - K[C[:, 1], col]) * inv).unsqueeze(-1)  # m x 1
        _, V = posterior_root(self._state(link), cross)
        var = prior_var - float(V.square().sum())
        return X[k], float(mean[k]), max(var, 0.0) ** 0.5

    @torch.no_grad()
    def slices(
        self, responses: list[Response], at: Tensor, points: int = 41
    ) -> list[dict[str, Any]]:
        """Posterior mean and std along each parameter through ``at`` (normalized)."""
        model = self.model(responses)
        out = []
        for j, p in enumerate(self.config.parameters):
            n = p.grid_size if p.grid_size <= points else points
            top = (p.grid_size - 1) * float(self.steps[j])
            xs = torch.linspace(0.0, top, n, dtype=_F64) if n > 1 else torch.zeros(1, dtype=_F64)
            if p.grid_size <= points:
                xs = torch.arange(p.grid_size, dtype=_F64) * self.steps[j]
            X = at.expand(xs.shape[0], -1).clone()
            X[:, j] = xs
            with torch.no_grad():
                post: Any = model.posterior(X)
                mean = post.mean.reshape(-1)
                std = post.variance.reshape(-1).clamp_min(0).sqrt()
            out.append({"j": j, "x": xs, "mean": mean, "std": std})
        return out


class _Line(LineCoSpar):
    """LineCoSpar whose incumbent reads a precomputed posterior mean on the visited actions.

    The mean on the registry is already at hand (it also gives the
    recommendation), so the incumbent costs an argmax instead of a posterior.
    The random draw of the no-data incumbent is made exactly as LineCoSpar's.
    """

    def __init__(self, mean: Tensor, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._mean = mean  # V

    def incumbent(
        self,
        visited: Tensor,
        visited_mask: Tensor | None = None,
        *,
        generator: prandom.GeneratorLike = None,
    ) -> Tensor:
        """Posterior-mean argmax over the visited actions (a random point before any)."""
        d = self.bounds.shape[-1]
        lb, ub = self.bounds
        rand = lb + (ub - lb) * prandom.rand((d,), generator)
        if self.snap:
            rand = snap_to_grid(rand, self.bounds, self.step)
        mask = (
            visited_mask
            if visited_mask is not None
            else torch.ones_like(self._mean, dtype=torch.bool)
        )
        if visited.shape[-2] == 0 or not bool(mask.any()):
            return rand
        best = int(self._mean.masked_fill(~mask, float("-inf")).argmax())
        return visited[best]
