"""The row operator (pairs and single-item rows) against its dense matrix."""

from __future__ import annotations

import torch

from prefopt.models import laplace

f64 = torch.float64


def _problem(batch: tuple[int, ...] = ()):
    g = torch.Generator().manual_seed(0)
    n, m = 7, 9
    comps = torch.randint(0, n, (*batch, m, 2), generator=g)
    paired = torch.rand(*batch, m, generator=g) < 0.6
    comps[..., 1] = torch.where(paired, comps[..., 1], comps[..., 0])
    scale = 0.5 + torch.rand(*batch, m, dtype=f64, generator=g)
    A = torch.zeros(*batch, m, n, dtype=f64)
    A.scatter_add_(-1, comps[..., :1], torch.ones(*batch, m, 1, dtype=f64))
    A.scatter_add_(-1, comps[..., 1:], -paired.to(f64).unsqueeze(-1))
    A = A / scale.unsqueeze(-1)
    Z = torch.randn(n, n, dtype=f64, generator=g)
    K = Z @ Z.T + torch.eye(n, dtype=f64)
    return laplace.RowObservations(comps, scale, paired), A, K, g


def test_row_operators_equal_the_dense_matrix():
    for batch in ((), (3,)):
        obs, A, K, g = _problem(batch)
        n = K.shape[0]
        f = torch.randn(*batch, n, dtype=f64, generator=g)
        v = torch.randn(*batch, A.shape[-2], dtype=f64, generator=g)
        Kq = torch.randn(n, 4, dtype=f64, generator=g)
        torch.testing.assert_close(obs.apply(f), (A @ f.unsqueeze(-1)).squeeze(-1))
        torch.testing.assert_close(obs.cross(Kq), A @ Kq)
        torch.testing.assert_close(obs.cross(Kq.expand(*batch, n, 4)), A @ Kq)
        torch.testing.assert_close(obs.gram(K.expand(*batch, n, n)), A @ K @ A.mT)
        torch.testing.assert_close(obs.gram_from_shared(K), A @ K @ A.mT)
        torch.testing.assert_close(obs.adjoint(v, n), (A.mT @ v.unsqueeze(-1)).squeeze(-1))
        torch.testing.assert_close(obs.adjoint_times(v, K), (v.unsqueeze(-2) @ A @ K).squeeze(-2))


def test_remapped_rows_read_a_larger_covariance():
    obs, A, K, _ = _problem()
    n = K.shape[0]
    index = torch.arange(n) * 2  # datapoint i is candidate 2 i
    big = torch.zeros(2 * n, 2 * n, dtype=f64)
    big[::2, ::2] = K
    big[1::2, 1::2] = torch.eye(n, dtype=f64)
    torch.testing.assert_close(obs.remap(index).gram_from_shared(big), A @ K @ A.mT)


def test_pair_rows_match_the_pair_operator():
    obs, _, K, _ = _problem()
    pairs = obs.paired.bool()
    comps = torch.stack([obs.winners, obs.losers], -1)[pairs]
    scale = (1.0 / obs.inv_scale)[pairs]
    plain = laplace.PairObservations(comps, scale)
    ours = laplace.RowObservations(comps, scale, torch.ones(len(comps), dtype=torch.bool))
    torch.testing.assert_close(
        plain.gram_from_shared(K), ours.gram_from_shared(K), rtol=1e-14, atol=1e-14
    )
