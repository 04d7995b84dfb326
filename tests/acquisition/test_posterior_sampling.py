from __future__ import annotations

import pytest
import torch

from prefopt.acquisition import (
    CoSpar,
    DuelingPosteriorSampling,
    cospar_pairs,
    grid_candidates,
    select_argmax,
)
from prefopt.exceptions import InputDataError
from prefopt.models.candidates import CandidateCache, CandidatePrior
from prefopt.models.presets import COSPAR_2D
from prefopt.models.sampling import joint_samples
from prefopt.random import RunGenerators

DT = torch.float64
GRID = grid_candidates(torch.tensor([[0.0, 0.0], [1.0, 1.0]]), 6)  # 36 x 2


def _model(batch=()):
    X = GRID[torch.tensor([0, 7, 14, 21, 28, 35])]
    comps = torch.tensor([[5, 0], [4, 1], [3, 2]])
    return COSPAR_2D.make_model(X.expand(*batch, 6, 2), comps.expand(*batch, 3, 2))


def test_cospar_pairs_pattern():
    assert cospar_pairs(3, 0).tolist() == [[0, 1], [0, 2], [1, 2]]
    assert cospar_pairs(1, 2).tolist() == [[0, 1], [0, 2]]
    assert cospar_pairs(2, 1).tolist() == [[0, 1], [0, 2], [1, 2]]


def test_select_argmax_with_hand_made_samples():
    cand = torch.arange(5, dtype=DT).unsqueeze(-1)  # 5 x 1
    samples = torch.tensor(
        [
            [[0.0, 9.0, 1.0, 2.0, 3.0], [5.0, 0.0, 0.0, 0.0, 0.0]],  # sample 1 of runs 0 and 1
            [[0.0, 0.0, 0.0, 7.0, 1.0], [6.0, 0.0, 0.0, 0.0, 0.0]],  # sample 2
        ],
        dtype=DT,
    )  # n=2 x batch=2 x N=5
    buffer = torch.tensor([[[3.0]], [[2.0]]], dtype=DT)  # runs' last executed actions
    q = select_argmax(samples, cand, buffer=buffer, buffer_size=1)
    assert q.candidate_indices.tolist() == [[1, 3], [0, 0]]
    assert q.points.squeeze(-1).tolist() == [[1.0, 3.0], [0.0, 0.0]]
    assert q.items.squeeze(-1).tolist() == [[1.0, 3.0, 3.0], [0.0, 0.0, 2.0]]
    assert q.pairs[0].tolist() == [[0, 1], [0, 2], [1, 2]]
    # run 0: the second new action equals the buffer; run 1: the two new actions coincide
    assert q.pair_mask.tolist() == [[True, True, False], [False, True, True]]


def test_select_argmax_empty_and_partial_buffer_and_masked_candidates():
    cand = torch.arange(4, dtype=DT).unsqueeze(-1)
    samples = torch.tensor([[[1.0, 5.0, 2.0, 9.0]]], dtype=DT)  # n=1, batch=1
    q = select_argmax(samples, cand, buffer=torch.zeros(1, 0, 1, dtype=DT), buffer_size=2)
    assert q.pair_mask.tolist() == [[False, False]]
    q = select_argmax(samples, cand, buffer=torch.tensor([[[1.0]]], dtype=DT), buffer_size=2)
    assert q.pair_mask.tolist() == [[False, True]]  # one empty slot, then the executed action
    mask = torch.tensor([[True, True, True, False]])
    q = select_argmax(samples, cand, buffer_size=0, candidate_mask=mask)
    assert q.candidate_indices.tolist() == [[1]]


def test_cospar_draws_argmaxes_of_joint_samples():
    model = _model()
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    q = CoSpar(model, num_samples=3, buffer_size=0)(GRID, generator=g1)
    samples = joint_samples(model, GRID, 3, generator=g2)
    assert q.candidate_indices.tolist() == samples.argmax(-1).tolist()


def test_pathwise_samples_match_the_posterior():
    model = _model()
    s = joint_samples(model, GRID, 40000, generator=torch.Generator().manual_seed(0))
    post = model.posterior(GRID)
    mean, cov = post.mean.squeeze(-1).detach(), post.covariance_matrix.detach()
    sd = cov.diagonal().sqrt()
    assert ((s.mean(0) - mean).abs() / sd).max() < 0.05
    emp = torch.cov(s.T)
    assert ((emp - cov).abs() / (sd.unsqueeze(0) * sd.unsqueeze(1))).max() < 0.05


def test_cached_prior_gives_identical_samples():
    model = _model()
    prior = CandidatePrior.compute(model, GRID)
    a = joint_samples(model, GRID, 4, generator=torch.Generator().manual_seed(1), prior=prior)
    b = joint_samples(model, GRID, 4, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(a, b, atol=1e-12)


def test_batched_samples_with_run_generators_equal_single_runs():
    batched = _model(batch=(3,))
    gens = RunGenerators.from_seeds([1, 2, 3])
    s = joint_samples(batched, GRID, 2, generator=gens)
    for r in range(3):
        single = joint_samples(_model(), GRID, 2, generator=torch.Generator().manual_seed(r + 1))
        assert torch.allclose(s[:, r], single, atol=1e-12)


def test_dps_works_with_the_gp_and_linear_models():
    q = DuelingPosteriorSampling(_model())(GRID, generator=torch.Generator().manual_seed(0))
    assert q.points.shape == (2, 2) and q.pairs.tolist() == [[0, 1]]
    from prefopt.models.linear.utility import BayesianLinearRegressionUtility

    X = torch.randn(8, 3, dtype=DT, generator=torch.Generator().manual_seed(0))
    comps = torch.tensor([[0, 1], [2, 3], [4, 5]])
    lin = BayesianLinearRegressionUtility(X, comps)
    actions = torch.randn(20, 3, dtype=DT, generator=torch.Generator().manual_seed(1))
    q = DuelingPosteriorSampling(lin)(actions, generator=torch.Generator().manual_seed(2))
    assert q.points.shape == (2, 3)


@pytest.mark.parametrize(
    ("n", "b"), [(0, 1), (-1, 0), (2, -1), (1, 0), (1.5, 1), (True, 1), (2, False)]
)
def test_bad_n_and_b(n, b):
    with pytest.raises(InputDataError):
        CoSpar(_model(), num_samples=n, buffer_size=b)


def test_bad_candidates():
    strategy = CoSpar(_model(), 2, 0)
    with pytest.raises(InputDataError, match="empty"):
        strategy(torch.zeros(0, 2, dtype=DT))
    with pytest.raises(InputDataError, match="dimension"):
        strategy(torch.rand(5, 3, dtype=DT))
    with pytest.raises(InputDataError, match="NaN"):
        strategy(torch.full((5, 2), float("nan"), dtype=DT))
    buffered = CoSpar(_model(), 1, 1)
    with pytest.raises(InputDataError, match="buffer must be finite"):
        buffered(GRID, buffer=torch.full((1, 2), float("nan"), dtype=DT))
    with pytest.raises(InputDataError, match="buffer must be `batch x b x 2`"):
        buffered(GRID, buffer=torch.rand(1, 3, dtype=DT))


def test_precomputed_candidate_rows_give_the_same_means_and_samples():
    X = GRID[torch.tensor([0, 7, 14, 21, 28, 35])]
    comps = torch.tensor([[5, 0], [4, 1], [3, 2]])
    base = COSPAR_2D.make_model(X, comps)
    prior = CandidatePrior.compute(base, GRID)
    index = torch.tensor([0, 7, 14, 21, 28, 35])
    plain = COSPAR_2D.make_model(X, comps, candidates=CandidateCache(prior, index))
    inv_s = 1.0 / plain.likelihood.scale(plain.kinds)
    rows = (prior.covariance[index[comps[:, 0]]] - prior.covariance[index[comps[:, 1]]]) * inv_s[
        :, None
    ]
    fast = COSPAR_2D.make_model(X, comps, candidates=CandidateCache(prior, index, rows=rows))
    assert torch.allclose(fast.candidate_mean(), plain.candidate_mean(), atol=1e-14)
    a = joint_samples(fast, GRID, 3, generator=torch.Generator().manual_seed(4), prior=prior)
    b = joint_samples(plain, GRID, 3, generator=torch.Generator().manual_seed(4), prior=prior)
    assert torch.allclose(a, b, atol=1e-14)
    with pytest.raises(InputDataError, match="candidate rows"):
        COSPAR_2D.make_model(X, comps, candidates=CandidateCache(prior, rows=rows[:2]))
