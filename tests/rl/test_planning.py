from __future__ import annotations

import itertools

import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.rl import evaluate_policy, random_mdp, value_iteration


def _forward_value(policy: list[list[int]], r, P, mu) -> float:
    """Expected return by propagating the state distribution forward (second path)."""
    d, total = mu.clone(), 0.0
    for t in range(len(policy)):
        a = torch.tensor(policy[t])
        S = d.shape[0]
        total += float((d * r[torch.arange(S), a]).sum())
        d = d @ P[torch.arange(S), a]
    return total


def test_value_iteration_matches_brute_force():
    env = random_mdp(3, 2, horizon=3, generator=torch.Generator().manual_seed(1))
    r, P, mu = env.expected_rewards, env.transitions, env.initial
    res = value_iteration(r, P, 3)
    v_star = float((res.values[0] * mu).sum())
    best = max(
        _forward_value([list(p[3 * t : 3 * t + 3]) for t in range(3)], r, P, mu)
        for p in itertools.product(range(2), repeat=9)
    )
    assert v_star == pytest.approx(best, abs=1e-12)
    greedy = _forward_value(res.policy.tolist(), r, P, mu)
    assert greedy == pytest.approx(v_star, abs=1e-12)
    # exact evaluation of the greedy policy agrees, as probabilities or actions
    probs = torch.nn.functional.one_hot(res.policy, 2).double()
    torch.testing.assert_close(evaluate_policy(probs, r, P), res.values)
    torch.testing.assert_close(evaluate_policy(res.policy, r, P), res.values)


def test_stochastic_policy_evaluation_matches_mixture():
    env = random_mdp(4, 3, horizon=5, generator=torch.Generator().manual_seed(2))
    r, P, mu = env.expected_rewards, env.transitions, env.initial
    g = torch.Generator().manual_seed(0)
    probs = torch.rand(5, 4, 3, generator=g, dtype=torch.float64)
    probs = probs / probs.sum(-1, keepdim=True)
    V = evaluate_policy(probs, r, P)
    # second path: forward propagation of the state-action distribution
    d, total = mu.clone(), 0.0
    for t in range(5):
        da = d.unsqueeze(-1) * probs[t]  # S x A
        total += float((da * r).sum())
        d = torch.einsum("sa,san->n", da, P)
    assert float((V[0] * mu).sum()) == pytest.approx(total, abs=1e-12)


def test_batch_equals_loop():
    envs = [random_mdp(5, 3, 4, generator=torch.Generator().manual_seed(s)) for s in range(3)]
    r = torch.stack([e.expected_rewards for e in envs])
    P = torch.stack([e.transitions for e in envs])
    batched = value_iteration(r, P, 4)
    for i, e in enumerate(envs):
        single = value_iteration(e.expected_rewards, e.transitions, 4)
        torch.testing.assert_close(batched.values[i], single.values)
        assert torch.equal(batched.policy[i], single.policy)


def test_bad_horizon_and_shapes():
    env = random_mdp(3, 2, 3, generator=torch.Generator().manual_seed(0))
    with pytest.raises(InputDataError, match="horizon"):
        value_iteration(env.expected_rewards, env.transitions, -1)
    with pytest.raises(InputDataError, match=r"shape|expected"):
        value_iteration(env.expected_rewards[:, :1], env.transitions, 3)


def test_shared_mdp_evaluation_equals_copies():
    env = random_mdp(5, 3, 6, generator=torch.Generator().manual_seed(4))
    g = torch.Generator().manual_seed(1)
    policy = torch.randint(0, 3, (2, 4, 6, 5), generator=g)  # runs x k x h x S
    P = torch.stack([env.transitions, env.transitions.flip(-1)])  # 2 MDPs
    r = torch.stack([env.expected_rewards, 2 * env.expected_rewards])
    shared = evaluate_policy(policy, r.unsqueeze(1), P.unsqueeze(1))
    copies = evaluate_policy(
        policy,
        r.unsqueeze(1).expand(2, 4, 5, 3),
        P.unsqueeze(1).expand(2, 4, 5, 3, 5).clone(),
    )
    torch.testing.assert_close(shared, copies)
