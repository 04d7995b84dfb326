"""The answer-study loop: pathwise posterior draws, bands by evidence, a wide band."""

from __future__ import annotations

import torch

from prefopt.experiments import answer_loop as loop
from prefopt.models import laplace
from prefopt.models.ordinal import AnswerLikelihood

f64 = torch.float64


def _rows(R: int = 1):
    g = torch.Generator().manual_seed(0)
    X = torch.rand(5, 1, dtype=f64, generator=g)
    K = torch.exp(-0.5 * (X - X.T).square() / 0.3**2) + 1e-6 * torch.eye(5, dtype=f64)
    runs = loop._Runs(R, 1)
    runs.X = X.expand(R, 5, 1)
    for c, a, lv in (([0, 1], 1, 0), ([2, 1], 0, 0), ([3, 3], 4, 2), ([4, 0], 0, 0)):
        runs.add(
            torch.tensor([c]).expand(R, 2),
            torch.full((R,), a),
            torch.full((R,), lv),
            torch.ones(R, dtype=f64),
        )
    lik = AnswerLikelihood(
        "probit", noise=0.3, band=0.2, thresholds=[-0.5, 0.0, 0.5], label_noise=0.3
    ).fix()
    return runs, lik, K.expand(R, 5, 5)


def test_pathwise_draws_have_the_laplace_posterior_moments():
    R = 40000
    runs, lik, K = _rows(R)
    state, obs, _ = loop._mode(runs, lik, K, None)
    gen = torch.Generator().manual_seed(1)
    f0 = (torch.linalg.cholesky(K[0]) @ torch.randn(R, 5, 1, dtype=f64, generator=gen)).squeeze(-1)
    draws = loop._draw(state, obs, K, f0, f0, gen)  # R x 5
    mean, cov = laplace.posterior_moments(state, obs.cross(K), K)
    torch.testing.assert_close(draws.mean(0), mean[0], rtol=0, atol=0.02)
    torch.testing.assert_close(draws.T.cov(), cov[0], rtol=0, atol=0.02)


def test_the_band_chosen_by_evidence_is_the_grid_maximum():
    runs, lik, K = _rows(2)
    scale = float(lik.scale(torch.zeros(1, dtype=torch.long)))
    chosen = loop._select_band(runs, lik, K, scale)
    evidence = []
    for b in loop.BAND_GRID:
        state, _, link = loop._mode(runs, lik, K, torch.full((2,), b * scale, dtype=f64))
        evidence.append(laplace.log_evidence(state.gram, state, link, runs.weights))
    best = torch.tensor(loop.BAND_GRID, dtype=f64)[torch.stack(evidence).argmax(0)] * scale
    torch.testing.assert_close(chosen, best)


def test_a_wide_band_where_most_answers_are_ties_still_runs_with_ties_modelled():
    problem = loop._problems(2)["cospar-2d"]
    user = loop.SimulatedUser(lambda v: v, link="deterministic", band=0.5)
    # a wide band: most answers are ties, and "ties modelled" still runs
    values, normalized = loop.run_method(
        problem, user, runs=2, trials=5, model_ties=True, use_labels=False, seed=0
    )
    assert torch.isfinite(values).all() and normalized.shape == (2, 5)
