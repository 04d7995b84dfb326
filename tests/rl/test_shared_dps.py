"""Bandit and RL DPS draws via the shared strategy and posterior, against hand-written draws."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from prefopt.acquisition import DuelingPosteriorSampling
from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.models.linear import LinearPosterior
from prefopt.random import RunGenerators, make_run_generators
from prefopt.rl.bandits import (
    BANDIT_CREDITS,
    DuelingBandit,
    PosteriorLinearUtility,
    fit_bandit_credit,
    run_dueling_bandit,
)

D = torch.float64


def _posterior(runs: int, d: int, seed: int) -> LinearPosterior:
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(runs, d, generator=g, dtype=D)
    M = torch.randn(runs, d, d, generator=g, dtype=D)
    root = torch.linalg.cholesky(M @ M.transpose(-1, -2) + 0.1 * torch.eye(d, dtype=D))
    return LinearPosterior(mean, root)


def _reference_draw(post: LinearPosterior, actions: Tensor, z: Tensor) -> tuple:
    """Two weight draws by hand, their utilities on the actions and the argmax of each."""
    r = post.mean.unsqueeze(-2) + (post.scale_tril.unsqueeze(-3) @ z.unsqueeze(-1)).squeeze(-1)
    utilities = (r @ actions.transpose(-1, -2)).movedim(-2, 0)  # 2 x R x K
    return utilities, utilities.argmax(-1).movedim(0, -1)  # R x 2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shared_dps_equals_the_hand_written_draw(seed):
    R, K, d = 4, 50, 3
    actions = DuelingBandit.random(
        R, num_actions=K, dim=d, generator=torch.Generator().manual_seed(seed)
    ).actions
    post = _posterior(R, d, seed)
    z = torch.randn(R, 2, d, generator=torch.Generator().manual_seed(seed + 10), dtype=D)
    ref_u, ref_idx = _reference_draw(post, actions, z)
    dps = DuelingPosteriorSampling(PosteriorLinearUtility(actions, post))
    query = dps(actions, base_samples=z.movedim(-2, 0))
    assert torch.equal(query.candidate_indices, ref_idx)
    rows = torch.arange(R).unsqueeze(-1)
    assert torch.equal(query.points, actions[rows, ref_idx])
    assert query.pairs.shape == (R, 1, 2)
    # the utilities themselves, through the model's posterior (another rounding)
    u = PosteriorLinearUtility(actions, post).posterior(actions)
    shared = u.rsample_from_base_samples(torch.Size([2]), z.movedim(-2, 0)).squeeze(-1)
    assert torch.allclose(shared, ref_u, rtol=1e-12, atol=1e-12)


def test_the_bandit_loop_draws_what_the_hand_written_loop_draws():
    """run_dueling_bandit's DPS against a loop that draws and maximizes by hand."""
    problem = DuelingBandit.random(
        3, num_actions=40, feedback="logistic:2", generator=torch.Generator().manual_seed(4)
    )
    T, (R, _, d) = 12, problem.actions.shape
    for credit in BANDIT_CREDITS:
        res = run_dueling_bandit(
            problem, credit=credit, iterations=T, generator=torch.Generator().manual_seed(8)
        )
        gens = make_run_generators(R, torch.Generator().manual_seed(8))
        base = gens.randn(T, 2, d).transpose(0, 1)  # the draw order of run_dueling_bandit
        first = problem.actions[torch.arange(R).unsqueeze(-1), res.chosen[..., 0]]
        second = problem.actions[torch.arange(R).unsqueeze(-1), res.chosen[..., 1]]
        for t in range(T):
            post = res.posterior(t + 1)
            if t > 0:
                refit = fit_bandit_credit(
                    credit, first[:, :t], second[:, :t], res.first_wins[:, :t],
                    torch.where(res.first_wins[:, :t], 1.0, -1.0).to(D), problem.feedback,
                    init=res.posterior(t).mean,
                )  # fmt: skip
                assert torch.equal(refit.mean, post.mean) and torch.equal(
                    refit.scale_tril, post.scale_tril
                )
            _, idx = _reference_draw(post, problem.actions, base[t])
            assert torch.equal(res.chosen[:, t], idx), (credit, t)


def test_base_samples_of_the_wrong_shape_are_refused():
    R, K, d = 2, 10, 3
    actions = DuelingBandit.random(R, num_actions=K, dim=d).actions
    dps = DuelingPosteriorSampling(PosteriorLinearUtility(actions, _posterior(R, d, 0)))
    with pytest.raises(
        InputDataError, match=r"base_samples must be `n x base_sample_shape` = \(2, 2, 3\)"
    ):
        dps(actions, base_samples=torch.zeros(2, R, d + 1, dtype=D))
    with pytest.raises(InputDataError, match="finite"):
        dps(actions, base_samples=torch.full((2, R, d), float("nan"), dtype=D))
    with pytest.raises(InputDataError, match=r"posterior must be over `runs x d`"):
        PosteriorLinearUtility(actions, _posterior(R + 1, d, 0))


def test_rl_dps_utility_draws_are_the_posterior_samples():
    """LinearPosterior.sample with per-run generators against per-run hand-written draws."""
    R, k, p = 3, 2, 12
    post = _posterior(R, p, 5)
    rng = RunGenerators.from_seeds([1, 2, 3])
    shared = post.sample(k, generator=rng)  # k x R x p
    for r, seed in enumerate([1, 2, 3]):
        z = torch.randn(k, p, generator=torch.Generator().manual_seed(seed), dtype=D)
        hand = post.mean[r] + (post.scale_tril[r] @ z.unsqueeze(-1)).squeeze(-1)
        assert torch.allclose(shared[:, r], hand, rtol=1e-14, atol=1e-14)
    # the batched formula run_dps used, bit for bit
    z = RunGenerators.from_seeds([1, 2, 3]).randn(k, p)  # R x k x p
    old = post.mean.unsqueeze(1) + (post.scale_tril.unsqueeze(1) @ z.unsqueeze(-1)).squeeze(-1)
    assert torch.equal(shared.movedim(0, 1), old)
    one = post.sample(k, generator=torch.Generator().manual_seed(0))  # one generator: unchanged
    z = torch.randn(k, R, p, generator=torch.Generator().manual_seed(0), dtype=D)
    assert torch.equal(one, post.mean + (post.scale_tril @ z.unsqueeze(-1)).squeeze(-1))


def test_the_posterior_model_refuses_conditioning_and_foreign_posteriors():
    R, K, d = 2, 10, 3
    actions = DuelingBandit.random(R, num_actions=K, dim=d).actions
    model = PosteriorLinearUtility(actions, _posterior(R, d, 0))
    with pytest.raises(UnsupportedError, match="set_weight_posterior"):
        model.condition_on_observations(actions[:, :2], torch.zeros(R, 1, 2, dtype=D))
    with pytest.raises(UnsupportedError, match="set_weight_posterior"):
        model.fantasize(actions[:, :2], None)
    post32 = _posterior(R, d, 1)
    post32 = LinearPosterior(post32.mean.float(), post32.scale_tril.float())
    with pytest.raises(InputDataError, match=r"torch\.float64"):
        model.set_weight_posterior(post32)


def test_one_generator_per_run_needs_a_batch_of_runs():
    post = _posterior(1, 4, 0)
    flat = LinearPosterior(post.mean[0], post.scale_tril[0])  # unbatched, p = 4
    with pytest.raises(InputDataError, match="one generator per run"):
        flat.sample(2, generator=RunGenerators.from_seeds([1, 2, 3, 4]))
    assert flat.sample(2, generator=torch.Generator().manual_seed(0)).shape == (2, 4)
