"""CoSpar and DPS in BoTorch's generation style, on prefopt's and BoTorch's models."""

from __future__ import annotations

import torch
from botorch.models.pairwise_gp import PairwiseGP

from prefopt.acquisition import CoSpar, CoSparSampling, DPSSampling, grid_candidates
from prefopt.models import PreferenceGP

DT = torch.float64
GRID = grid_candidates(torch.tensor([[0.0, 0.0], [1.0, 1.0]]), 6)  # 36 x 2


def _data():
    X = GRID[torch.arange(0, 36, 3)]  # 12 x 2
    comps = torch.tensor([[0, 1], [2, 3], [4, 5], [6, 7], [8, 9], [10, 11]])
    return X, comps


def test_cospar_sampling_chooses_what_the_cospar_strategy_executes():
    X, comps = _data()
    model = PreferenceGP(X, comps).eval()
    points = CoSparSampling(model, generator=torch.Generator().manual_seed(3))(GRID, 2)
    query = CoSpar(model, 2, 0)(GRID, generator=torch.Generator().manual_seed(3))
    assert torch.equal(points, query.points)


def test_dps_sampling_returns_pairs_of_candidates_on_a_botorch_pairwise_gp():
    X, comps = _data()
    model = PairwiseGP(X, comps).eval()
    pair = DPSSampling(model, generator=torch.Generator().manual_seed(0))(GRID.unsqueeze(0))
    assert pair.shape == (1, 2, 2)
    assert (pair.unsqueeze(-2) == GRID).all(-1).any(-1).all()
    duels = DPSSampling(model, generator=torch.Generator().manual_seed(0))(GRID, num_samples=3)
    assert duels.shape == (6, 2)


def test_generation_leaves_the_global_rng_alone_and_follows_its_generator():
    X, comps = _data()
    model = PairwiseGP(X, comps).eval()
    torch.manual_seed(5)
    before = torch.random.get_rng_state()
    a = CoSparSampling(model, generator=torch.Generator().manual_seed(1))(GRID, 4)
    assert torch.equal(torch.random.get_rng_state(), before)
    b = CoSparSampling(model, generator=torch.Generator().manual_seed(1))(GRID, 4)
    assert torch.equal(a, b)
    draws = torch.stack(
        [CoSparSampling(model, generator=torch.Generator().manual_seed(s))(GRID) for s in range(30)]
    )
    assert len(torch.unique(draws.reshape(30, -1), dim=0)) > 1  # a sampler, not an argmax


def test_generation_refuses_a_two_output_model() -> None:
    import pytest
    from botorch.models import SingleTaskGP

    from prefopt.exceptions import UnsupportedError

    g = torch.Generator().manual_seed(0)
    X = torch.rand(6, 2, dtype=torch.float64, generator=g)
    Y = torch.rand(6, 2, dtype=torch.float64, generator=g)
    model = SingleTaskGP(X, Y)
    assert model.num_outputs == 2
    for cls in (CoSparSampling, DPSSampling):
        with pytest.raises(UnsupportedError, match="num_outputs = 2"):
            cls(model, generator=g)
