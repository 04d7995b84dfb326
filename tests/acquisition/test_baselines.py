from __future__ import annotations

import pytest
import torch
from botorch.acquisition.preference import AnalyticExpectedUtilityOfBestOption

from prefopt.acquisition import ContinuousQEUBO, DiscreteEUBO, RandomQuery
from prefopt.exceptions import InputDataError
from prefopt.models import PreferenceGP

DT = torch.float64


def _model():
    g = torch.Generator().manual_seed(0)
    X = torch.rand(10, 2, generator=g, dtype=DT)
    return PreferenceGP(X, torch.tensor([[0, 1], [2, 3], [4, 5], [6, 7]])).eval()


def test_random_query_picks_distinct_candidates():
    cand = torch.rand(7, 2, dtype=DT)
    for seed in range(20):
        q = RandomQuery(_model())(cand, generator=torch.Generator().manual_seed(seed))
        i, j = q.candidate_indices.tolist()
        assert i != j and q.pair_mask.all()


def test_discrete_eubo_matches_brute_force_botorch_eubo():
    model = _model()
    cand = torch.rand(9, 2, dtype=DT, generator=torch.Generator().manual_seed(3))
    q = DiscreteEUBO(model, chunk_size=7)(cand)
    pairs = torch.combinations(torch.arange(9), 2)
    with torch.no_grad():
        vals = AnalyticExpectedUtilityOfBestOption(pref_model=model)(cand[pairs])
    best = pairs[vals.argmax()]
    assert sorted(q.candidate_indices.tolist()) == sorted(best.tolist())


def test_continuous_qeubo_returns_two_points_in_the_box():
    bounds = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=DT)
    q = ContinuousQEUBO(_model(), bounds, num_restarts=2, raw_samples=16, mc_samples=16)(
        generator=torch.Generator().manual_seed(0)
    )
    assert q.points.shape == (2, 2) and ((q.points >= 0) & (q.points <= 1)).all()


def test_continuous_qeubo_leaves_the_global_rng_alone_and_follows_the_generator():
    bounds = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=DT)
    strategy = ContinuousQEUBO(_model(), bounds, num_restarts=2, raw_samples=16, mc_samples=16)
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    first = strategy(generator=torch.Generator().manual_seed(5)).points
    assert torch.equal(torch.random.get_rng_state(), before)
    torch.manual_seed(999)  # another global state: the same answer
    assert torch.equal(strategy(generator=torch.Generator().manual_seed(5)).points, first)


@pytest.mark.parametrize("chunk_size", [0, -3, 2.5, True])
def test_discrete_eubo_refuses_a_bad_chunk_size(chunk_size):
    with pytest.raises(InputDataError, match="chunk_size"):
        DiscreteEUBO(_model(), chunk_size=chunk_size)


def test_discrete_eubo_never_chooses_masked_candidates_and_handles_equal_points():
    model = _model()
    cand = torch.rand(2, 9, 2, dtype=DT, generator=torch.Generator().manual_seed(3))
    cand[:, 5] = cand[:, 4]  # identical candidates: a zero-variance difference
    full = DiscreteEUBO(model)(cand)
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[0, full.candidate_indices[0]] = False
    masked = DiscreteEUBO(model, chunk_size=5)(cand, candidate_mask=mask)
    assert not set(masked.candidate_indices[0].tolist()) & set(full.candidate_indices[0].tolist())
    assert torch.equal(masked.candidate_indices[1], full.candidate_indices[1])
    assert torch.isfinite(masked.points).all()
