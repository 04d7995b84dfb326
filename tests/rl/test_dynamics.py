from __future__ import annotations

import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.rl import (
    RunGenerators,
    add_transition_counts,
    riverswim,
    sample_dirichlet_dynamics,
)


def test_posterior_concentrates_on_true_dynamics():
    P = riverswim().transitions.unsqueeze(0)  # 1 x S x A x S
    g = torch.Generator().manual_seed(0)
    few = sample_dirichlet_dynamics(10 * P, 200, generator=g)[0]
    many = sample_dirichlet_dynamics(1e5 * P, 200, generator=g)[0]
    err_few = (few - P).abs().amax(-1).mean()
    err_many = (many - P).abs().amax(-1).mean()
    assert err_many < 0.01 < err_few
    # posterior mean (1 + n) / (S + N)
    expected = (1 + 10 * P[0]) / (6 + 10)
    torch.testing.assert_close(few.mean(0), expected, atol=0.045, rtol=0)  # ~5 SE


def test_rows_sum_to_one_and_per_run_streams():
    counts = torch.zeros(3, 4, 2, 4, dtype=torch.float64)
    rng = RunGenerators.from_seeds([5, 6, 7])
    s = sample_dirichlet_dynamics(counts, 2, generator=rng)
    assert s.shape == (3, 2, 4, 2, 4)
    torch.testing.assert_close(s.sum(-1), torch.ones(3, 2, 4, 2, dtype=torch.float64))
    single = sample_dirichlet_dynamics(counts[1:2], 2, generator=RunGenerators.from_seeds([6]))
    torch.testing.assert_close(s[1:2], single)


def test_add_counts_matches_loop():
    counts = torch.zeros(2, 3, 2, 3, dtype=torch.float64)
    s = torch.tensor([[0, 1, 1], [2, 2, 0]])
    a = torch.tensor([[1, 0, 0], [1, 1, 0]])
    n = torch.tensor([[1, 2, 2], [2, 0, 1]])
    out = add_transition_counts(counts, s, a, n)
    ref = torch.zeros_like(counts)
    for r in range(2):
        for t in range(3):
            ref[r, s[r, t], a[r, t], n[r, t]] += 1
    assert torch.equal(out, ref)
    assert counts.sum() == 0  # input untouched


def test_bad_counts():
    with pytest.raises(InputDataError, match="non-negative"):
        sample_dirichlet_dynamics(-torch.ones(1, 2, 1, 2, dtype=torch.float64), 1)
    with pytest.raises(InputDataError, match="runs x S x A x S"):
        sample_dirichlet_dynamics(torch.ones(2, 1, 2, dtype=torch.float64), 1)
