from __future__ import annotations

import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.rl import RunGenerators, riverswim, run_epmc, run_psrl
from prefopt.rl.baselines import _epmc_q


@pytest.mark.parametrize("algo", [run_psrl, run_epmc])
def test_batch_equals_loop(algo):
    env = riverswim(horizon=15)
    seeds = [4, 5]
    batched = algo(env, iterations=6, runs=2, generator=RunGenerators.from_seeds(seeds).generators)
    for r, s in enumerate(seeds):
        single = algo(
            env,
            iterations=6,
            runs=1,
            generator=RunGenerators.from_seeds([s]).generators,
        )
        torch.testing.assert_close(batched.returns[r], single.returns[0])
        torch.testing.assert_close(batched.values[r], single.values[0])


def test_psrl_learns_riverswim():
    tr = run_psrl(riverswim(), iterations=60, runs=3, generator=torch.Generator().manual_seed(0))
    assert tr.per_iteration == 1
    assert tr.values[:, -20:].mean().item() > 9.0
    assert (tr.regret() >= -1e-9).all()


def test_epmc_q_from_preferences():
    # two actions: Q(a) = 1 / (2 - 2 + 1 / P(a > other)) = P(a > other)
    P = torch.tensor([[[0.5, 0.0], [0.8, 0.5]]], dtype=torch.float64)  # P(1 > 0) = 0.8
    torch.testing.assert_close(_epmc_q(P), torch.tensor([[0.2, 0.8]], dtype=torch.float64))
    # three actions, all indifferent: 1 / (2 - 3 + 2 * 2) = 1/3
    P3 = 0.5 * torch.tril(torch.ones(1, 3, 3, dtype=torch.float64))
    torch.testing.assert_close(_epmc_q(P3), torch.full((1, 3), 1 / 3, dtype=torch.float64))


def test_epmc_values_and_bad_rates():
    tr = run_epmc(riverswim(), iterations=5, runs=2, generator=torch.Generator().manual_seed(0))
    assert tr.returns.shape == (2, 5, 2)
    assert (tr.values <= tr.optimal.reshape(-1, 1, 1) + 1e-9).all()
    with pytest.raises(InputDataError, match="alpha"):
        run_epmc(riverswim(), alpha=0.0)
