from __future__ import annotations

import torch
from botorch.models.utils.assorted import consolidate_duplicates

from prefopt.models.consolidation import _any_close, consolidate

DT = torch.float64


def test_the_fast_duplicate_test_agrees_with_a_brute_force_one():
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        n = int(torch.randint(2, 30, (1,), generator=g))
        d = int(torch.randint(1, 4, (1,), generator=g))
        X = (torch.rand(n, d, generator=g, dtype=DT) * 6).round() / 6  # ties likely
        X = X + 3e-5 * torch.rand(n, d, generator=g, dtype=DT)
        gaps = (X[:, None] - X[None]).abs().amax(-1)  # n x n
        brute = bool(((gaps <= 1e-4) & ~torch.eye(n, dtype=torch.bool)).any())
        assert _any_close(X, 0.0, 1e-4) == brute


def test_consolidate_merges_as_botorch_and_drops_self_comparisons():
    X = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 5e-5], [2.0, 2.0]], dtype=DT)
    comps = torch.tensor([[0, 1], [2, 3], [0, 2]])
    merged = consolidate(X, comps, torch.ones(3, dtype=DT), 0.0, 1e-4)
    assert merged is not None
    X_b, comps_b, idx_b = consolidate_duplicates(X, comps, rtol=0.0, atol=1e-4)
    assert torch.equal(merged.datapoints, X_b) and torch.equal(merged.comparisons, comps_b)
    assert torch.equal(merged.indices, idx_b)
    assert merged.weights.tolist() == [1.0, 1.0, 0.0]  # [0, 2] became [0, 0]
    apart = torch.rand(40, 2, dtype=DT, generator=torch.Generator().manual_seed(1))
    assert consolidate(apart, comps, torch.ones(3, dtype=DT), 0.0, 1e-6) is None
