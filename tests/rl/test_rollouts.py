from __future__ import annotations

import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.rl import (
    RunGenerators,
    random_mdp,
    riverswim,
    rollout,
    trajectory_returns,
    visit_counts,
)


def _env(runs: int = 2):
    return riverswim().expand(runs)


def test_visit_counts_sum_to_horizon_and_index():
    env = _env()
    g = RunGenerators.from_seeds([0, 1])
    policy = torch.ones(2, 3, 50, 6, dtype=torch.long)  # always right
    traj = rollout(policy, env.transitions, env.initial, g.rand(3, 101))
    x = visit_counts(traj, 6, 2)
    assert x.shape == (2, 3, 12)
    assert torch.equal(x.sum(-1), torch.full((2, 3), 50.0, dtype=torch.float64))
    # only "right" entries (index 2 s + 1) are visited
    assert x[..., 0::2].eq(0).all()
    manual = torch.zeros(12, dtype=torch.float64)
    for s, a in zip(traj.states[1, 2, :-1].tolist(), traj.actions[1, 2].tolist(), strict=True):
        manual[2 * s + a] += 1
    assert torch.equal(x[1, 2], manual)


def test_deterministic_chain_and_returns():
    env = _env(1)
    left = torch.zeros(1, 1, 50, 6, dtype=torch.long)
    traj = rollout(left, env.transitions, env.initial, torch.rand(1, 1, 101, dtype=torch.float64))
    assert traj.states.eq(0).all()
    G = trajectory_returns(traj, env.rewards)
    assert G.item() == pytest.approx(50 * 0.005)


def test_empirical_transitions_match_model():
    env = random_mdp(4, 2, horizon=200, generator=torch.Generator().manual_seed(0)).expand(1)
    g = RunGenerators.from_seeds([3])
    probs = torch.full((1, 4, 200, 4, 2), 0.5, dtype=torch.float64)
    traj = rollout(probs, env.transitions, env.initial, g.rand(4, 401))
    counts = torch.zeros(4, 2, 4, dtype=torch.float64)
    s, a, n = traj.states[0, :, :-1], traj.actions[0], traj.states[0, :, 1:]
    counts.index_put_(
        (s.reshape(-1), a.reshape(-1), n.reshape(-1)),
        torch.ones(800, dtype=torch.float64),
        accumulate=True,
    )
    freq = counts / counts.sum(-1, keepdim=True)
    assert (freq - env.transitions[0]).abs().max() < 0.12
    # actions drawn about evenly
    assert 0.4 < traj.actions.double().mean().item() < 0.6


def test_rollout_is_reproducible_and_checks_shapes():
    env = _env()
    policy = torch.ones(2, 2, 50, 6, dtype=torch.long)
    u = RunGenerators.from_seeds([0, 1]).rand(2, 101)
    a = rollout(policy, env.transitions, env.initial, u)
    b = rollout(policy, env.transitions, env.initial, u.clone())
    assert torch.equal(a.states, b.states)
    with pytest.raises(InputDataError, match="uniforms"):
        rollout(policy, env.transitions, env.initial, u[..., :-1])
