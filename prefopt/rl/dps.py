r"""Dueling Posterior Sampling for preference-based RL, batched over runs.

Per iteration and run (docs/algorithms.md §5.2, [Novoseller2020dps]_):

1. draw two (dynamics, utility) pairs: :math:`\tilde p(\cdot|s,a) \sim
   \mathrm{Dirichlet}(1 + n_{s,a})` for all state-actions at once and
   :math:`\tilde r \sim N(\mu, \Sigma)` from the credit-assignment posterior;
2. plan each by finite-horizon value iteration (greedy, time-dependent);
3. roll both policies out in the true MDP and add every transition to the
   Dirichlet counts;
4. ask the simulated user which trajectory it prefers (ties skip the update);
5. refit the credit-assignment posterior on all preferences so far.

Each run draws from its own generator (:mod:`prefopt.random`), so run ``r`` of a
batch equals a single run with the same generator.

This tabular-MDP DPS is not the preference loop's DPS strategy: a posterior draw
here is a pair of dynamics and utility that is planned on (value iteration) and
rolled out, not a utility maximized over a candidate set, so it keeps its own
planning; the utility draws are those of the credit posterior
(:meth:`~prefopt.models.linear.LinearPosterior.sample`, one generator per run).

.. [Novoseller2020dps] E. Novoseller, Y. Wei, Y. Sui, Y. Yue, J. Burdick.
   Dueling posterior sampling for preference-based reinforcement learning.
   UAI 2020.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.models.linear import LinearPosterior
from prefopt.random import RunGenerators, make_run_generators
from prefopt.rl.credit import CreditModel, make_credit
from prefopt.rl.dynamics import add_transition_counts, sample_dirichlet_dynamics
from prefopt.rl.envs import TabularMDP
from prefopt.rl.feedback import PreferenceNoise, parse_noise
from prefopt.rl.planning import policy_value, value_iteration
from prefopt.rl.rollouts import (
    Trajectories,
    rollout,
    rollout_uniforms,
    trajectory_returns,
    visit_counts,
)
from prefopt.rl.trace import RLTrace

__all__ = ["optimal_value", "record_transitions", "run_dps"]


def optimal_value(env: TabularMDP) -> Tensor:
    """Optimal expected return from the initial distribution (`batch_shape`)."""
    res = value_iteration(env.expected_rewards, env.transitions, env.horizon)
    return (res.values[..., 0, :] * env.initial).sum(-1)


def record_transitions(counts: Tensor, traj: Trajectories) -> Tensor:
    """Add every transition of `runs x k` trajectories to `runs x S x A x S` counts."""
    runs = counts.shape[0]
    return add_transition_counts(
        counts,
        traj.states[..., :-1].reshape(runs, -1),
        traj.actions.reshape(runs, -1),
        traj.states[..., 1:].reshape(runs, -1),
    )


def _check_iterations(iterations: int) -> None:
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise InputDataError(f"iterations must be a positive int, got {iterations!r}")


def run_dps(
    env: TabularMDP,
    *,
    credit: str | CreditModel = "blr",
    noise: str | PreferenceNoise = "logistic:1",
    iterations: int = 200,
    runs: int = 1,
    dirichlet_prior: float = 1.0,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
) -> RLTrace:
    r"""Run DPS in a tabular MDP from simulated trajectory preferences.

    Args:
        env: The true MDP (unbatched, shared by all runs, or `batch_shape ==
            (runs,)`, one MDP per run).
        credit: Credit-assignment model (name or :class:`CreditModel`).
        noise: Simulated user (spec such as ``"logistic:1"`` or a
            :class:`PreferenceNoise`).
        iterations: Number of iterations (two trajectories each).
        runs: Number of independent runs, batched.
        dirichlet_prior: Dirichlet prior concentration of the dynamics.
        generator: One generator per run (run ``r`` of the batch then equals a
            single run with ``generator[r]``), or one generator to seed them.

    Returns:
        The trace (`runs x iterations x 2` realized returns and exact values).

    Raises:
        InputDataError: On bad arguments.
    """
    _check_iterations(iterations)
    model = make_credit(credit)
    user = parse_noise(noise)
    rng = make_run_generators(runs, generator)
    envb = env.expand(runs)
    S, A, h, p = (
        envb.num_states,
        envb.num_actions,
        envb.horizon,
        envb.num_states * envb.num_actions,
    )
    r_true = envb.expected_rewards.unsqueeze(1)  # runs x 1 x S x A
    P_true = envb.transitions.unsqueeze(1)  # runs x 1 x S x A x S
    mu_true = envb.initial.unsqueeze(1)  # runs x 1 x S
    optimal = optimal_value(envb)  # runs
    counts = torch.zeros(runs, S, A, S, dtype=torch.float64)
    winners = torch.zeros(runs, iterations, p, dtype=torch.float64)
    losers = torch.zeros(runs, iterations, p, dtype=torch.float64)
    weights = torch.zeros(runs, iterations, dtype=torch.float64)
    returns = torch.zeros(runs, iterations, 2, dtype=torch.float64)
    values = torch.zeros(runs, iterations, 2, dtype=torch.float64)
    posterior = model.prior(runs, p)
    warm: Tensor | None = None
    n_u = rollout_uniforms(h)
    for t in range(iterations):
        P_s = sample_dirichlet_dynamics(counts, 2, prior=dirichlet_prior, generator=rng)
        policy = _sample_policies(posterior, P_s, h, rng)
        values[:, t] = policy_value(policy, r_true, P_true, mu_true)
        u = rng.rand(2 * n_u + 1)  # runs x (2 n_u + 1)
        traj = rollout(policy, envb.transitions, envb.initial, u[:, :-1].reshape(runs, 2, n_u))
        counts = record_transitions(counts, traj)
        x = visit_counts(traj, S, A)  # runs x 2 x p
        G = trajectory_returns(traj, envb.rewards)  # runs x 2
        returns[:, t] = G
        second, tie = user.sample(G[:, 0], G[:, 1], u[:, -1])
        winners[:, t] = torch.where(second.unsqueeze(-1), x[:, 1], x[:, 0])
        losers[:, t] = torch.where(second.unsqueeze(-1), x[:, 0], x[:, 1])
        weights[:, t] = (~tie).to(torch.float64)
        posterior, warm = model.fit(
            winners[:, : t + 1],
            losers[:, : t + 1],
            weights[:, : t + 1],
            warm_start=warm,
        )
    return RLTrace(returns, values, optimal, f"dps-{model.name}")


def _sample_policies(
    posterior: LinearPosterior, P_s: Tensor, horizon: int, rng: RunGenerators
) -> Tensor:
    """Greedy policies of `runs x k` sampled (dynamics, utility) pairs.

    Args:
        posterior: The `runs x p` credit posterior of the utilities.
        P_s: `runs x k x S x A x S` sampled dynamics.
        horizon: The horizon.
        rng: Per-run generators.

    Returns:
        `runs x k x h x S` long actions.
    """
    runs, k, S, A, _ = P_s.shape
    r = posterior.sample(k, generator=rng).movedim(0, 1)  # runs x k x p utility draws
    return value_iteration(r.reshape(runs, k, S, A), P_s, horizon).policy
