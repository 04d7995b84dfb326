r"""Batched rollouts in tabular MDPs and trajectory features.

A trajectory of horizon :math:`h` is the state sequence :math:`s_0, \dots, s_h`
and the actions :math:`a_0, \dots, a_{h-1}`. Its feature vector is the
state-action visit count :math:`x(\tau) \in \mathbb{N}^{SA}` with index
:math:`A s + a` (the counts sum to :math:`h`), and its return is
:math:`\sum_t R(s_t, a_t, s_{t+1})`.

Rollouts consume caller-supplied uniforms (`runs x k x (2h + 1)`: one for the
initial state, then one for the action and one for the next state per step),
so the random numbers of a run come from that run's own generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError

__all__ = [
    "Trajectories",
    "rollout",
    "rollout_uniforms",
    "trajectory_returns",
    "visit_counts",
]


@dataclass(frozen=True)
class Trajectories:
    """A batch of trajectories.

    Attributes:
        states: `runs x k x (h + 1)` long.
        actions: `runs x k x h` long.
    """

    states: Tensor
    actions: Tensor


def rollout_uniforms(horizon: int) -> int:
    """The number of uniforms one trajectory of length ``horizon`` consumes."""
    return 2 * horizon + 1


def _categorical(cdf: Tensor, u: Tensor) -> Tensor:
    # first index whose cumulative probability exceeds u
    idx = (cdf <= u.unsqueeze(-1)).sum(-1)
    return idx.clamp_max(cdf.shape[-1] - 1)


def rollout(
    policy: Tensor,
    transitions: Tensor,
    initial: Tensor,
    uniforms: Tensor,
) -> Trajectories:
    r"""Roll out `k` policies per run in each run's (true) MDP.

    Args:
        policy: Either `runs x k x h x S` long actions (deterministic,
            time-dependent) or `runs x k x h x S x A` float action probabilities
            (an expanded view of a stationary policy is fine).
        transitions: `runs x S x A x S` transition probabilities.
        initial: `runs x S` initial-state distribution.
        uniforms: `runs x k x (2h + 1)` uniforms on ``[0, 1)``.

    Returns:
        The trajectories.

    Raises:
        InputDataError: On mismatched shapes.
    """
    deterministic = not policy.is_floating_point()
    runs, k, h = policy.shape[:3]
    if uniforms.shape != (runs, k, 2 * h + 1):
        raise InputDataError(
            f"uniforms must be `runs x k x (2h + 1)` = {(runs, k, 2 * h + 1)}, "
            f"got {tuple(uniforms.shape)}"
        )
    if transitions.shape[0] != runs or initial.shape[0] != runs:
        raise InputDataError(
            f"transitions and initial must have {runs} runs, got "
            f"{tuple(transitions.shape)} and {tuple(initial.shape)}"
        )
    r = torch.arange(runs).unsqueeze(-1).expand(runs, k)  # runs x k
    j = torch.arange(k).unsqueeze(0).expand(runs, k)
    cdf_p = transitions.cumsum(-1)  # runs x S x A x S
    s = _categorical(initial.cumsum(-1).unsqueeze(1).expand(runs, k, -1), uniforms[..., 0])
    states = torch.empty(runs, k, h + 1, dtype=torch.long)
    actions = torch.empty(runs, k, h, dtype=torch.long)
    states[..., 0] = s
    for t in range(h):
        if deterministic:
            a = policy[r, j, t, s]
        else:
            a = _categorical(policy[r, j, t, s].cumsum(-1), uniforms[..., 1 + 2 * t])
        s = _categorical(cdf_p[r, s, a], uniforms[..., 2 + 2 * t])
        actions[..., t] = a
        states[..., t + 1] = s
    return Trajectories(states, actions)


def visit_counts(traj: Trajectories, num_states: int, num_actions: int) -> Tensor:
    r"""State-action visit counts :math:`x(\tau)`, index :math:`A s + a`.

    Args:
        traj: `runs x k` trajectories of horizon `h`.
        num_states: :math:`S`.
        num_actions: :math:`A`.

    Returns:
        `runs x k x (S A)` float64 counts summing to `h`.
    """
    idx = traj.states[..., :-1] * num_actions + traj.actions  # runs x k x h
    out = torch.zeros(*idx.shape[:-1], num_states * num_actions, dtype=torch.float64)
    return out.scatter_add_(-1, idx, torch.ones_like(idx, dtype=torch.float64))


def trajectory_returns(traj: Trajectories, rewards: Tensor) -> Tensor:
    r"""Realized returns :math:`\sum_t R(s_t, a_t, s_{t+1})`.

    Args:
        traj: `runs x k` trajectories.
        rewards: `runs x S x A x S` rewards.

    Returns:
        `runs x k` returns.
    """
    runs = rewards.shape[0]
    r = torch.arange(runs).reshape(runs, 1, 1)
    s, a, s2 = traj.states[..., :-1], traj.actions, traj.states[..., 1:]
    return rewards[r, s, a, s2].sum(-1)
