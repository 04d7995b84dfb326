r"""Baselines for preference-based RL: EPMC and PSRL with numeric rewards.

- :func:`run_psrl`: posterior sampling RL [Osband2013]_ that observes the
  numeric reward of every step (the upper reference). Rewards per state-action
  have a Normal-Gamma prior :math:`NG(\mu_0, k_0, \alpha_0, \beta_0) = (1, 1, 1,
  1)`; dynamics the Dirichlet posterior. One trajectory per iteration.
- :func:`run_epmc`: Every-visit Preference Monte Carlo [Wirth2013]_: pairwise
  action-preference estimates :math:`P(a \succ a' | s)` in the states both
  trajectories visited, updated with learning rate :math:`\alpha`, turned into
  a Q-function and an EXP3 exploration policy with rate :math:`\eta`. Two
  trajectories per iteration: the first follows the EXP3 policy, the second
  the greedy policy except in states the first visited.

Both are batched over runs with one generator per run, like :func:`run_dps`.

.. [Osband2013] I. Osband, B. Van Roy, D. Russo. (More) efficient
   reinforcement learning via posterior sampling. NeurIPS 2013.
.. [Wirth2013] C. Wirth, J. Fürnkranz. A policy iteration algorithm for learning
   from preference-based feedback. IDA 2013.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.random import make_run_generators
from prefopt.rl.dps import _check_iterations, optimal_value, record_transitions
from prefopt.rl.dynamics import sample_dirichlet_dynamics
from prefopt.rl.envs import TabularMDP
from prefopt.rl.feedback import PreferenceNoise, parse_noise
from prefopt.rl.planning import policy_value, value_iteration
from prefopt.rl.rollouts import (
    Trajectories,
    rollout,
    rollout_uniforms,
    trajectory_returns,
)
from prefopt.rl.trace import RLTrace

__all__ = ["run_epmc", "run_psrl"]


def run_psrl(
    env: TabularMDP,
    *,
    iterations: int = 400,
    runs: int = 1,
    normal_gamma: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0),
    dirichlet_prior: float = 1.0,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
) -> RLTrace:
    r"""PSRL with numeric rewards, one trajectory per iteration.

    Args:
        env: The true MDP (unbatched or `batch_shape == (runs,)`).
        iterations: Number of trajectories.
        runs: Number of runs, batched.
        normal_gamma: Prior :math:`(\mu_0, k_0, \alpha_0, \beta_0)` of each
            state-action's reward mean and precision.
        dirichlet_prior: Dirichlet prior concentration of the dynamics.
        generator: One generator per run, or one generator to seed them.

    Returns:
        The trace (`runs x iterations x 1`).
    """
    _check_iterations(iterations)
    mu0, k0, a0, b0 = (float(v) for v in normal_gamma)
    if not (k0 > 0 and a0 > 0 and b0 > 0):
        raise InputDataError(f"normal_gamma needs k0, alpha0, beta0 > 0, got {normal_gamma}")
    rng = make_run_generators(runs, generator)
    envb = env.expand(runs)
    S, A, h = envb.num_states, envb.num_actions, envb.horizon
    optimal = optimal_value(envb)
    counts = torch.zeros(runs, S, A, S, dtype=torch.float64)
    n = torch.zeros(runs, S * A, dtype=torch.float64)
    total = torch.zeros(runs, S * A, dtype=torch.float64)
    total_sq = torch.zeros(runs, S * A, dtype=torch.float64)
    returns = torch.zeros(runs, iterations, 1, dtype=torch.float64)
    values = torch.zeros(runs, iterations, 1, dtype=torch.float64)
    n_u = rollout_uniforms(h)
    for t in range(iterations):
        P_s = sample_dirichlet_dynamics(counts, 1, prior=dirichlet_prior, generator=rng)
        # Normal-Gamma posterior per state-action (Murphy 2007, eqs. 85-89)
        avg = total / n.clamp_min(1.0)
        kn, an = k0 + n, a0 + 0.5 * n
        mun = (k0 * mu0 + total) / kn
        ss = (total_sq - n * avg * avg).clamp_min(0.0)
        bn = b0 + 0.5 * ss + k0 * n * (avg - mu0) ** 2 / (2.0 * kn)
        prec = rng.standard_gamma(an.unsqueeze(1)) / bn.unsqueeze(1)  # runs x 1 x SA
        r_s = mun.unsqueeze(1) + rng.randn(1, S * A) / (kn.unsqueeze(1) * prec).sqrt()
        policy = value_iteration(r_s.reshape(runs, 1, S, A), P_s, h).policy
        values[:, t] = policy_value(
            policy,
            envb.expected_rewards.unsqueeze(1),
            envb.transitions.unsqueeze(1),
            envb.initial.unsqueeze(1),
        )
        u = rng.rand(1, n_u)
        traj = rollout(policy, envb.transitions, envb.initial, u)
        counts = record_transitions(counts, traj)
        returns[:, t] = trajectory_returns(traj, envb.rewards)
        idx = traj.states[:, 0, :-1] * A + traj.actions[:, 0]  # runs x h
        r_obs = envb.rewards[
            torch.arange(runs).unsqueeze(-1),
            traj.states[:, 0, :-1],
            traj.actions[:, 0],
            traj.states[:, 0, 1:],
        ]  # runs x h
        n = n.scatter_add(-1, idx, torch.ones_like(r_obs))
        total = total.scatter_add(-1, idx, r_obs)
        total_sq = total_sq.scatter_add(-1, idx, r_obs * r_obs)
    return RLTrace(returns, values, optimal, "psrl")


def _visited(traj: Trajectories, S: int, A: int) -> tuple[Tensor, Tensor]:
    """Visited states `runs x S` and actions taken `runs x S x A` of one trajectory."""
    runs = traj.actions.shape[0]
    sa = torch.zeros(runs, S * A, dtype=torch.float64)
    idx = traj.states[:, 0, :-1] * A + traj.actions[:, 0]
    sa = sa.scatter_add(-1, idx, torch.ones_like(idx, dtype=torch.float64)) > 0
    sa = sa.reshape(runs, S, A)
    return sa.any(-1), sa


def _epmc_q(P: Tensor) -> Tensor:
    r"""Q-function from pairwise estimates ``P[s, i, j] = P(i \succ j | s)`` (i > j).

    :math:`Q(s, a) = 1 / (2 - A + \sum_{a' \ne a} 1 / P(a \succ a' | s))`.
    """
    A = P.shape[-1]
    lower = torch.tril(torch.ones(A, A, dtype=torch.bool), diagonal=-1)
    win = torch.where(lower, P, 1.0 - P.transpose(-1, -2))  # P(a > a') for a != a'
    off = ~torch.eye(A, dtype=torch.bool)
    inv = torch.where(off, 1.0 / win, torch.zeros_like(win))
    return 1.0 / (2.0 - A + inv.sum(-1))


def run_epmc(
    env: TabularMDP,
    *,
    noise: str | PreferenceNoise = "logistic:1",
    iterations: int = 200,
    runs: int = 1,
    alpha: float = 0.1,
    eta: float = 0.1,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
) -> RLTrace:
    r"""EPMC with probabilistic credit assignment, batched over runs.

    Args:
        env: The true MDP (unbatched or `batch_shape == (runs,)`).
        noise: Simulated user.
        iterations: Number of iterations (two trajectories each).
        runs: Number of runs, batched.
        alpha: Learning rate of the action-preference estimates, in (0, 1].
        eta: EXP3 exploration rate, in (0, 1].
        generator: One generator per run, or one generator to seed them.

    Returns:
        The trace (`runs x iterations x 2`); values are exact for the executed
        (stationary, stochastic) policies.
    """
    _check_iterations(iterations)
    for name, v in (("alpha", alpha), ("eta", eta)):
        if not 0 < v <= 1:
            raise InputDataError(f"{name} must be in (0, 1], got {v}")
    user = parse_noise(noise)
    rng = make_run_generators(runs, generator)
    envb = env.expand(runs)
    S, A, h = envb.num_states, envb.num_actions, envb.horizon
    optimal = optimal_value(envb)
    r_true = envb.expected_rewards
    n_u = rollout_uniforms(h)
    det = rng.rand(S).mul(A).floor().long().clamp_max(A - 1)  # runs x S
    G = torch.zeros(runs, S, A, dtype=torch.float64)
    P = 0.5 * torch.tril(torch.ones(runs, S, A, A, dtype=torch.float64))
    exp3 = torch.full((runs, S, A), 1.0 / A, dtype=torch.float64)
    lower = torch.tril(torch.ones(A, A, dtype=torch.bool), diagonal=-1)
    returns = torch.zeros(runs, iterations, 2, dtype=torch.float64)
    values = torch.zeros(runs, iterations, 2, dtype=torch.float64)
    for t in range(iterations):
        u = rng.rand(2 * n_u + 1 + S * A)
        pol1 = exp3.unsqueeze(1).unsqueeze(1).expand(runs, 1, h, S, A)
        traj1 = rollout(pol1, envb.transitions, envb.initial, u[:, None, :n_u])
        vis1, act1 = _visited(traj1, S, A)
        greedy = torch.nn.functional.one_hot(det, A).to(torch.float64)
        pol2_s = torch.where(vis1.unsqueeze(-1), exp3, greedy)  # runs x S x A
        pol2 = pol2_s.unsqueeze(1).unsqueeze(1).expand(runs, 1, h, S, A)
        traj2 = rollout(pol2, envb.transitions, envb.initial, u[:, None, n_u : 2 * n_u])
        vis2, act2 = _visited(traj2, S, A)
        for j, pol in enumerate((pol1, pol2)):
            values[:, t, j] = policy_value(pol[:, 0], r_true, envb.transitions, envb.initial)
        G1 = trajectory_returns(traj1, envb.rewards)[:, 0]
        G2 = trajectory_returns(traj2, envb.rewards)[:, 0]
        returns[:, t, 0], returns[:, t, 1] = G1, G2
        second, tie = user.sample(G1, G2, u[:, 2 * n_u])
        # sampled action-preference values in the states both trajectories visited
        n_ov = (vis1 & vis2).sum(-1).to(torch.float64).clamp_min(1.0)  # runs
        hi = (n_ov + 1.0) / (2.0 * n_ov)
        v1 = torch.where(second, 1.0 - hi, hi).reshape(runs, 1, 1, 1)  # T1's action wins
        c1 = (act1.unsqueeze(-1) & act2.unsqueeze(-2) & lower).to(torch.float64)
        c2 = (act2.unsqueeze(-1) & act1.unsqueeze(-2) & lower).to(torch.float64)
        has = (c1 + c2) > 0
        sampled = (c1 * v1 + c2 * (1.0 - v1)) / (c1 + c2).clamp_min(1.0)
        update = has & ~tie.reshape(runs, 1, 1, 1)
        P = torch.where(update, (1.0 - alpha) * P + alpha * sampled, P)
        Q = _epmc_q(P)  # runs x S x A
        # greedy policy with uniformly random tie breaking
        best = Q.amax(-1, keepdim=True) - 1e-12 <= Q
        keys = u[:, 2 * n_u + 1 :].reshape(runs, S, A)
        det = torch.where(best, keys, -1.0).argmax(-1)
        exp3 = torch.softmax((eta / A) * G, dim=-1)
        exp3 = eta / A + (1.0 - eta) * exp3
        G = G + Q / exp3
    return RLTrace(returns, values, optimal, "epmc")
