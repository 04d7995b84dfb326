r"""The comparison slots of a batched loop, with an incrementally updated Gram matrix."""

from __future__ import annotations

import torch
from torch import Tensor

from prefopt.data import ComparisonKind

__all__ = ["ComparisonSlots"]


class ComparisonSlots:
    r"""Comparison slots of all runs: `R x m x 2` indices, weights, kinds.

    New answers fill each run's free (weight-0) slots before ``m`` grows, so
    ``m`` tracks the largest number of answered comparisons over runs. With a
    shared prior covariance ``K`` of the index space (a grid), the Gram matrix
    :math:`\tilde A K \tilde A^\top` is updated row by row as slots change.
    """

    def __init__(self, R: int, likelihood: object, K: Tensor | None = None) -> None:
        """Empty slots for ``R`` runs (with ``K``: `N x N` prior covariance of a grid)."""
        self.R, self.likelihood, self.K = R, likelihood, K
        self.comps = torch.zeros(R, 0, 2, dtype=torch.long)
        self.weights = torch.zeros(R, 0, dtype=torch.float64)
        self.kinds = torch.zeros(R, 0, dtype=torch.long)
        self.gram = torch.zeros(R, 0, 0, dtype=torch.float64) if K is not None else None
        # K rows of the comparisons (R x m x N), kept while R m <= N: then the model
        # reads posterior means and samples from them instead of the full K
        self.rows = torch.zeros(R, 0, K.shape[-1], dtype=torch.float64) if K is not None else None
        self.version = 0  # bumped whenever a slot is written

    def add(self, comps: Tensor, weights: Tensor, kind: ComparisonKind) -> None:
        """Write the rows with positive weight into free slots (`R x k` new rows)."""
        active = weights > 0  # R x k
        if not bool(active.any()):
            return
        free = self.weights <= 0  # R x m
        need = int((active.sum(1) - free.sum(1)).clamp_min(0).max())
        if need:
            self._grow(need)
            free = self.weights <= 0
        k = comps.shape[1]
        slots = torch.argsort((~free).to(torch.int8), dim=1, stable=True)[:, :k]  # R x k
        rank = (active.cumsum(1) - 1).clamp_min(0)  # R x k
        target = slots.gather(1, rank)  # R x k, slot of each new row
        rows = torch.arange(self.R).unsqueeze(-1).expand(-1, k)[active]
        cols = target[active]
        self.comps[rows, cols] = comps[active]
        self.weights[rows, cols] = weights[active].to(torch.float64)
        self.kinds[rows, cols] = int(kind)
        self.version += 1
        if self.gram is not None:
            self._update_gram(rows, cols)

    def _grow(self, extra: int) -> None:
        R = self.R
        self.comps = torch.cat([self.comps, torch.zeros(R, extra, 2, dtype=torch.long)], 1)
        self.weights = torch.cat([self.weights, torch.zeros(R, extra, dtype=torch.float64)], 1)
        self.kinds = torch.cat([self.kinds, torch.zeros(R, extra, dtype=torch.long)], 1)
        if self.gram is not None:
            m = self.gram.shape[-1]
            g = torch.zeros(R, m + extra, m + extra, dtype=torch.float64)
            g[:, :m, :m] = self.gram
            self.gram = g
        if self.rows is not None:
            if R * (self.rows.shape[1] + extra) > self.rows.shape[2]:
                self.rows = None  # too many comparisons: the model uses K itself
            else:
                pad = self.rows.new_zeros(R, extra, self.rows.shape[2])
                self.rows = torch.cat([self.rows, pad], 1)

    def _update_gram(self, rows: Tensor, cols: Tensor) -> None:
        assert self.K is not None and self.gram is not None
        inv_s = 1.0 / self.likelihood.scale(self.kinds)  # type: ignore[attr-defined]
        w, l = self.comps[..., 0], self.comps[..., 1]  # R x m
        cw, cl = w[rows, cols], l[rows, cols]  # c changed slots
        # K rows of the changed comparisons against every slot of their run
        Kw, Kl = self.K[cw], self.K[cl]  # c x N
        aw, al = w[rows], l[rows]  # c x m
        new = Kw.gather(1, aw) - Kw.gather(1, al) - Kl.gather(1, aw) + Kl.gather(1, al)
        new = new * inv_s[rows] * inv_s[rows, cols].unsqueeze(-1)  # c x m
        self.gram[rows, cols, :] = new
        self.gram[rows, :, cols] = new
        if self.rows is not None:
            self.rows[rows, cols] = (Kw - Kl) * inv_s[rows, cols].unsqueeze(-1)
