r"""Observation operators: the rows :math:`\tilde A = \mathrm{diag}(1/s) A` by index or dense.

Each operator applies :math:`\tilde A` and forms :math:`\tilde A K`,
:math:`\tilde A K \tilde A^\top` and :math:`\tilde A^\top v` without building
``A`` where the rows are pairs (:class:`PairObservations`).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["DenseObservations", "PairObservations", "RowObservations"]


def _bcast(*tensors: Tensor, core: tuple[int, ...]) -> list[Tensor]:
    """Broadcast the batch dims of tensors whose last ``core[i]`` dims are kept."""
    shapes = [t.shape[: t.dim() - c] for t, c in zip(tensors, core)]
    if all(sh == shapes[0] for sh in shapes):
        return list(tensors)
    batch = torch.broadcast_shapes(*shapes)
    return [t.expand(*batch, *t.shape[t.dim() - c :]) for t, c in zip(tensors, core)]


class PairObservations:
    r"""Pair observations :math:`a_k = (e_{w_k} - e_{l_k}) / s_k`, stored by index."""

    def __init__(self, comparisons: Tensor, scale: Tensor) -> None:
        r"""Create the operator.

        Args:
            comparisons: `batch_shape x m x 2` long ``[winner, loser]`` indices.
            scale: `batch_shape x m` positive scales :math:`s_k`.
        """
        self.winners = comparisons[..., 0]  # batch_shape x m
        self.losers = comparisons[..., 1]  # batch_shape x m
        self.inv_scale = 1.0 / scale  # batch_shape x m

    def remap(self, index: Tensor) -> PairObservations:
        """The same observations with item ``i`` renamed ``index[..., i]``.

        Args:
            index: `batch_shape x n` long, e.g. each datapoint's row in a candidate set.
        """
        out = PairObservations.__new__(PairObservations)
        w, idx = _bcast(self.winners, index, core=(1, 1))
        out.winners = idx.gather(-1, w)
        out.losers = idx.gather(-1, _bcast(self.losers, index, core=(1, 1))[0])
        out.inv_scale = self.inv_scale
        return out

    def cross(self, K_nq: Tensor) -> Tensor:
        r"""Rows of :math:`\tilde A K(X, X_*)`: `batch x n x q` -> `batch x m x q`."""
        if K_nq.dim() == 2:  # shared K: plain row indexing (fast path)
            diff = K_nq[self.winners] - K_nq[self.losers]  # batch x m x q
            return diff * self.inv_scale.unsqueeze(-1)
        w, K_b = _bcast(self.winners, K_nq, core=(1, 2))
        l, _ = _bcast(self.losers, K_nq, core=(1, 2))
        q = K_b.shape[-1]
        idx_w = w.unsqueeze(-1).expand(*w.shape, q)  # batch x m x q
        idx_l = l.unsqueeze(-1).expand(*l.shape, q)  # batch x m x q
        diff = K_b.gather(-2, idx_w) - K_b.gather(-2, idx_l)  # batch x m x q
        return diff * self.inv_scale.unsqueeze(-1)

    def gram(self, K: Tensor) -> Tensor:
        r""":math:`M = \tilde A K \tilde A^\top`: `batch x n x n` -> `batch x m x m`."""
        C = self.cross(K)  # batch x m x n
        w, C = _bcast(self.winners, C, core=(1, 2))
        l, _ = _bcast(self.losers, C, core=(1, 2))
        m = w.shape[-1]
        Cw = C.gather(-1, w.unsqueeze(-2).expand(*w.shape[:-1], m, m))  # batch x m x m
        Cl = C.gather(-1, l.unsqueeze(-2).expand(*l.shape[:-1], m, m))  # batch x m x m
        return (Cw - Cl) * self.inv_scale.unsqueeze(-2)

    def gram_from_shared(self, K: Tensor) -> Tensor:
        r""":math:`M` from a shared (unbatched) `n x n` ``K`` by four gathers."""
        w, l = self.winners, self.losers
        wr, wc, lr, lc = w.unsqueeze(-1), w.unsqueeze(-2), l.unsqueeze(-1), l.unsqueeze(-2)
        M = K[wr, wc] - K[wr, lc] - K[lr, wc] + K[lr, lc]  # batch x m x m
        return M * (self.inv_scale.unsqueeze(-1) * self.inv_scale.unsqueeze(-2))

    def adjoint(self, v: Tensor, size: int) -> Tensor:
        r""":math:`\tilde A^\top v`: `batch x m` -> `batch x size` (a scatter)."""
        vs = v * self.inv_scale
        w, vs = _bcast(self.winners, vs, core=(1, 1))
        l, _ = _bcast(self.losers, vs, core=(1, 1))
        out = vs.new_zeros(*vs.shape[:-1], size)
        return out.scatter_add_(-1, w, vs).scatter_add_(-1, l, -vs)

    def adjoint_times(self, v: Tensor, K: Tensor, num_cols: int | None = None) -> Tensor:
        r""":math:`(\tilde A^\top v)^\top K` for a shared symmetric `n x n` ``K``.

        Args:
            v: `... x batch x m`.
            K: `n x n` shared covariance.
            num_cols: Keep the first ``num_cols`` columns of ``K`` (default all).

        Returns:
            `... x batch x num_cols`. Uses the ``m`` rows of ``K`` the comparisons
            touch when that is cheaper than a dense product with all ``n`` rows.
        """
        Kc = K if num_cols is None else K[:, :num_cols]
        batch_m = self.winners.numel()
        if batch_m <= K.shape[0]:  # few comparisons: gather their rows
            rows = Kc[self.winners] - Kc[self.losers]  # batch x m x q
            vs = v * self.inv_scale  # ... x batch x m
            return (vs.unsqueeze(-2) @ rows).squeeze(-2)  # ... x batch x q
        return self.adjoint(v, K.shape[0]) @ Kc  # ... x batch x q

    def apply(self, f: Tensor) -> Tensor:
        r""":math:`\tilde A f`: `batch x n` -> `batch x m`."""
        w, f_b = _bcast(self.winners, f, core=(1, 1))
        l, _ = _bcast(self.losers, f, core=(1, 1))
        return (f_b.gather(-1, w) - f_b.gather(-1, l)) * self.inv_scale


class DenseObservations:
    r"""Dense observation rows :math:`a_k / s_k` (e.g. visit-count differences)."""

    def __init__(self, A: Tensor, scale: Tensor) -> None:
        r"""Create the operator.

        Args:
            A: `batch_shape x m x n` observation rows.
            scale: `batch_shape x m` positive scales :math:`s_k`.
        """
        self.A = A / scale.unsqueeze(-1)  # batch_shape x m x n

    def cross(self, K_nq: Tensor) -> Tensor:
        r"""Rows of :math:`\tilde A K(X, X_*)`: `batch x n x q` -> `batch x m x q`."""
        return self.A @ K_nq

    def gram(self, K: Tensor) -> Tensor:
        r""":math:`M = \tilde A K \tilde A^\top`: `batch x n x n` -> `batch x m x m`."""
        return self.A @ K @ self.A.transpose(-1, -2)

    def apply(self, f: Tensor) -> Tensor:
        r""":math:`\tilde A f`: `batch x n` -> `batch x m`."""
        return (self.A @ f.unsqueeze(-1)).squeeze(-1)


class RowObservations(PairObservations):
    r"""Pair rows :math:`(e_{w_k} - e_{l_k}) / s_k` and single-item rows :math:`e_{w_k} / s_k`.

    A single-item row (an ordinal label) observes one latent value; it is stored
    as ``[i, i]`` with ``paired`` 0, so every operator is the pair operator with
    the loser's term multiplied by ``paired``.
    """

    def __init__(self, comparisons: Tensor, scale: Tensor, paired: Tensor) -> None:
        r"""Create the operator.

        Args:
            comparisons: `batch_shape x m x 2` long rows (``[i, i]`` for single items).
            scale: `batch_shape x m` positive scales :math:`s_k`.
            paired: `batch_shape x m` bool, the rows that are pairs.
        """
        super().__init__(comparisons, scale)
        self.paired = paired.to(self.inv_scale.dtype)  # batch_shape x m
        self.loser_scale = self.inv_scale * self.paired  # batch_shape x m

    def remap(self, index: Tensor) -> RowObservations:
        out = RowObservations.__new__(RowObservations)
        pair = PairObservations.remap(self, index)
        out.winners, out.losers, out.inv_scale = pair.winners, pair.losers, pair.inv_scale
        out.paired, out.loser_scale = self.paired, self.loser_scale
        return out

    def _rows(self, K_nq: Tensor) -> tuple[Tensor, Tensor]:
        """``(K[w], K[l])`` rows: `batch x m x q` each."""
        if K_nq.dim() == 2:
            return K_nq[self.winners], K_nq[self.losers]
        w, K_b = _bcast(self.winners, K_nq, core=(1, 2))
        l, _ = _bcast(self.losers, K_nq, core=(1, 2))
        q = K_b.shape[-1]
        Kw = K_b.gather(-2, w.unsqueeze(-1).expand(*w.shape, q))
        Kl = K_b.gather(-2, l.unsqueeze(-1).expand(*l.shape, q))
        return Kw, Kl

    def cross(self, K_nq: Tensor) -> Tensor:
        r"""Rows of :math:`\tilde A K(X, X_*)`: `batch x n x q` -> `batch x m x q`."""
        Kw, Kl = self._rows(K_nq)
        return Kw * self.inv_scale.unsqueeze(-1) - Kl * self.loser_scale.unsqueeze(-1)

    def gram(self, K: Tensor) -> Tensor:
        r""":math:`M = \tilde A K \tilde A^\top`: `batch x n x n` -> `batch x m x m`."""
        C = self.cross(K)  # batch x m x n  (rows of A K; K symmetric)
        Cw, Cl = self._rows(C.mT)  # batch x m x m: (A K)[:, w]^T, (A K)[:, l]^T
        return (Cw * self.inv_scale.unsqueeze(-1) - Cl * self.loser_scale.unsqueeze(-1)).mT

    def gram_from_shared(self, K: Tensor) -> Tensor:
        r""":math:`M` from a shared (unbatched) `n x n` ``K`` by four gathers."""
        w, l = self.winners, self.losers
        wr, wc, lr, lc = w.unsqueeze(-1), w.unsqueeze(-2), l.unsqueeze(-1), l.unsqueeze(-2)
        a, b = self.inv_scale, self.loser_scale
        ar, ac, br, bc = a.unsqueeze(-1), a.unsqueeze(-2), b.unsqueeze(-1), b.unsqueeze(-2)
        return ar * ac * K[wr, wc] - ar * bc * K[wr, lc] - br * ac * K[lr, wc] + br * bc * K[lr, lc]

    def adjoint(self, v: Tensor, size: int) -> Tensor:
        r""":math:`\tilde A^\top v`: `batch x m` -> `batch x size` (a scatter)."""
        vw, vl = v * self.inv_scale, v * self.loser_scale
        w, vw = _bcast(self.winners, vw, core=(1, 1))
        l, vl = _bcast(self.losers, vl, core=(1, 1))
        out = vw.new_zeros(*vw.shape[:-1], size)
        return out.scatter_add_(-1, w, vw).scatter_add_(-1, l, -vl)

    def adjoint_times(self, v: Tensor, K: Tensor, num_cols: int | None = None) -> Tensor:
        r""":math:`(\tilde A^\top v)^\top K` for a shared symmetric `n x n` ``K``."""
        Kc = K if num_cols is None else K[:, :num_cols]
        return self.adjoint(v, K.shape[0]) @ Kc

    def apply(self, f: Tensor) -> Tensor:
        r""":math:`\tilde A f`: `batch x n` -> `batch x m`."""
        w, f_b = _bcast(self.winners, f, core=(1, 1))
        l, _ = _bcast(self.losers, f, core=(1, 1))
        return f_b.gather(-1, w) * self.inv_scale - f_b.gather(-1, l) * self.loser_scale
