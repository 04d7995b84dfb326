from __future__ import annotations

import pytest
import torch

from prefopt.exceptions import InputDataError, InputDataWarning, PrefoptError
from prefopt.rl import (
    TabularMDP,
    make_env,
    mountain_car,
    optimal_value,
    policy_value,
    random_mdp,
    riverswim,
)


def test_riverswim_optimal_and_always_left():
    env = riverswim()
    assert env.num_states == 6 and env.num_actions == 2 and env.horizon == 50
    assert optimal_value(env).item() == pytest.approx(9.643, abs=5e-4)
    left = torch.zeros(50, 6, dtype=torch.long)
    v = policy_value(left, env.expected_rewards, env.transitions, env.initial)
    assert v.item() == pytest.approx(0.25, abs=1e-12)


def test_random_mdp_is_seeded_and_normalized():
    a = random_mdp(generator=torch.Generator().manual_seed(3))
    b = random_mdp(generator=torch.Generator().manual_seed(3))
    c = random_mdp(generator=torch.Generator().manual_seed(4))
    assert torch.equal(a.transitions, b.transitions) and torch.equal(a.rewards, b.rewards)
    assert not torch.equal(a.transitions, c.transitions)
    assert a.transitions.shape == (10, 5, 10)
    assert a.rewards.min().item() == 0.0
    assert a.rewards.mean().item() == pytest.approx(1.0)
    torch.testing.assert_close(a.initial.sum(), torch.tensor(1.0, dtype=torch.float64))


def test_mountain_car_model():
    env = mountain_car(samples_per_bin=200, generator=torch.Generator().manual_seed(0))
    assert env.num_states == 101 and env.num_actions == 3 and env.horizon == 500
    torch.testing.assert_close(env.transitions.sum(-1), torch.ones(101, 3, dtype=torch.float64))
    # the goal is absorbing and free; every other step costs 1
    assert env.transitions[100, :, 100].eq(1.0).all()
    assert env.rewards[100].eq(0.0).all() and env.rewards[:100].eq(-1.0).all()
    v = optimal_value(env).item()
    assert -500 < v < -10


def test_make_env_names():
    assert make_env("riverswim", horizon=7).horizon == 7
    assert make_env("random-mdp", generator=torch.Generator().manual_seed(0)).num_actions == 5
    with pytest.raises(InputDataError, match="unknown environment"):
        make_env("cartpole")


def test_expand_and_select():
    env = riverswim().expand(3)
    assert env.batch_shape == (3,)
    assert torch.equal(env.select(1).transitions, riverswim().transitions)
    with pytest.raises(InputDataError):
        env.expand(4)


def _bad(P=None, R=None, mu=None, horizon=5):
    env = riverswim()
    return TabularMDP(
        env.transitions if P is None else P,
        env.rewards if R is None else R,
        env.initial if mu is None else mu,
        horizon,
    )


def test_rows_not_summing_to_one():
    P = riverswim().transitions.clone()
    P[2, 1, 3] += 0.1
    with pytest.raises(PrefoptError, match="sum to 1"):
        _bad(P=P)
    mu = torch.full((6,), 0.2, dtype=torch.float64)
    with pytest.raises(InputDataError, match="sum to 1"):
        _bad(mu=mu)


@pytest.mark.parametrize("horizon", [0, -3])
def test_non_positive_horizon(horizon):
    with pytest.raises(InputDataError, match="horizon"):
        _bad(horizon=horizon)
    with pytest.raises(InputDataError, match="horizon"):
        riverswim(horizon=horizon)


def test_bad_shapes_and_values():
    env = riverswim()
    with pytest.raises(InputDataError, match="shape"):
        _bad(R=env.rewards[:, :1])
    P = env.transitions.clone()
    P[0, 0, 0] = float("nan")
    with pytest.raises(InputDataError, match="NaN"):
        _bad(P=P)
    P = env.transitions.clone()
    P[1, 0, 0], P[1, 0, 1] = 1.5, -0.5
    with pytest.raises(InputDataError, match="negative"):
        _bad(P=P)


def test_float32_warns_and_converts():
    env = riverswim()
    with pytest.warns(InputDataWarning):
        e = TabularMDP(env.transitions.float(), env.rewards, env.initial, 50)
    assert e.transitions.dtype == torch.float64
