from __future__ import annotations

import pytest
import torch

from prefopt.exceptions import InputDataError, PrefoptError
from prefopt.rl import RunGenerators, policy_value, random_mdp, riverswim, run_dps


@pytest.mark.parametrize("credit", ["blr", "gp-preference"])
def test_batch_equals_loop(credit):
    env = riverswim(horizon=20)
    seeds = [11, 12, 13]
    batched = run_dps(
        env,
        credit=credit,
        iterations=8,
        runs=3,
        generator=RunGenerators.from_seeds(seeds).generators,
    )
    for r, s in enumerate(seeds):
        single = run_dps(
            env,
            credit=credit,
            iterations=8,
            runs=1,
            generator=RunGenerators.from_seeds([s]).generators,
        )
        torch.testing.assert_close(batched.returns[r], single.returns[0])
        torch.testing.assert_close(batched.values[r], single.values[0])


def test_per_run_environments():
    mdps = [random_mdp(horizon=5, generator=torch.Generator().manual_seed(s)) for s in range(2)]
    from prefopt.rl import TabularMDP

    env = TabularMDP(
        torch.stack([m.transitions for m in mdps]),
        torch.stack([m.rewards for m in mdps]),
        torch.stack([m.initial for m in mdps]),
        5,
    )
    gens = RunGenerators.from_seeds([0, 1]).generators
    tr = run_dps(env, credit="logistic", iterations=4, runs=2, generator=gens)
    single = run_dps(
        mdps[1],
        credit="logistic",
        iterations=4,
        runs=1,
        generator=[RunGenerators.from_seeds([1]).generators[0]],
    )
    torch.testing.assert_close(tr.values[1], single.values[0])
    assert (tr.regret() >= -1e-9).all()


def test_dps_beats_random_policies_in_riverswim():
    env = riverswim()
    uniform = torch.full((50, 6, 2), 0.5, dtype=torch.float64)
    random_value = policy_value(uniform, env.expected_rewards, env.transitions, env.initial).item()
    tr = run_dps(
        env,
        credit="logistic",
        iterations=40,
        runs=4,
        generator=torch.Generator().manual_seed(0),
    )
    late = tr.returns[:, -10:].mean().item()
    assert late > 5.0 > 5 * random_value
    assert tr.values[:, -10:].mean().item() > 5.0
    frame = tr.to_frame()
    assert list(frame.columns)[:4] == ["run", "iteration", "trajectories", "return"]
    assert len(frame) == 4 * 40


def test_deterministic_ties_skip_update(monkeypatch):
    """A tie enters the fit with weight 0 and leaves the posterior as it was."""
    from prefopt.rl import credit as credit_module

    calls = []
    fit = credit_module.CreditModel.fit

    def recording_fit(self, winners, losers, weights, **kwargs):
        post, warm = fit(self, winners, losers, weights, **kwargs)
        calls.append((weights[:, -1].clone(), post.mean.clone(), post.scale_tril.clone()))
        return post, warm

    monkeypatch.setattr(credit_module.CreditModel, "fit", recording_fit)
    # with horizon 1 from state 0 both trajectories often earn the same reward
    tr = run_dps(
        riverswim(horizon=1),
        noise="deterministic",
        iterations=8,
        runs=2,
        generator=torch.Generator().manual_seed(0),
    )
    ties = tr.returns[..., 0] == tr.returns[..., 1]  # runs x T
    assert len(calls) == 8 and bool(ties.any()) and bool((~ties).any())
    prior = credit_module.CreditModel().prior(2, calls[0][1].shape[-1])
    previous = (prior.mean, prior.scale_tril)
    for t, (w, mean, root) in enumerate(calls):
        assert torch.equal(w, (~ties[:, t]).to(torch.float64))
        for r in range(2):
            if ties[r, t]:  # the update is skipped: the posterior is unchanged
                assert torch.allclose(mean[r], previous[0][r], atol=1e-12)
                assert torch.allclose(root[r], previous[1][r], atol=1e-12)
        previous = (mean, root)
    assert torch.isfinite(tr.returns).all()


def test_bad_input():
    env = riverswim()
    with pytest.raises(PrefoptError, match="unknown credit"):
        run_dps(env, credit="nope", iterations=2)
    with pytest.raises(InputDataError, match="iterations"):
        run_dps(env, iterations=0)
    with pytest.raises(InputDataError, match="noise"):
        run_dps(env, noise="gaussian:1", iterations=2)
    with pytest.raises(InputDataError, match="generators"):
        run_dps(env, runs=2, iterations=2, generator=[torch.Generator()])


def test_mountain_car_smoke():
    from prefopt.rl import mountain_car

    env = mountain_car(horizon=30, samples_per_bin=50, generator=torch.Generator().manual_seed(0))
    tr = run_dps(
        env,
        credit="blr",
        iterations=2,
        runs=2,
        generator=torch.Generator().manual_seed(0),
    )
    # returns are minus the number of steps taken before the goal
    assert ((tr.returns <= 0) & (tr.returns >= -30)).all()
    assert torch.equal(tr.returns, tr.returns.round())
    assert (tr.regret() >= -1e-9).all()
