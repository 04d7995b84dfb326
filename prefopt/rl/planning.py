r"""Finite-horizon planning: backward value iteration and exact policy evaluation.

With :math:`V_h = 0` and no discounting,

.. math::
    Q_t(s, a) = r(s, a) + \sum_{s'} P(s' | s, a) V_{t+1}(s'), \qquad
    V_t(s) = \max_a Q_t(s, a),

and the greedy time-dependent policy is :math:`\pi_t(s) = \arg\max_a Q_t(s, a)`.
Everything is batched over a leading `batch_shape` (sampled MDPs x runs).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError

__all__ = [
    "PlanningResult",
    "deterministic_probs",
    "evaluate_policy",
    "policy_value",
    "value_iteration",
]


@dataclass(frozen=True)
class PlanningResult:
    """Output of :func:`value_iteration`.

    Attributes:
        policy: `batch_shape x h x S` long greedy actions per time step.
        values: `batch_shape x (h + 1) x S` optimal values, ``values[..., h, :] = 0``.
    """

    policy: Tensor
    values: Tensor


def _check(rewards: Tensor, transitions: Tensor, horizon: int) -> None:
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon <= 0:
        raise InputDataError(f"horizon must be a positive int, got {horizon!r}")
    if transitions.dim() < 3 or rewards.shape[-2:] != transitions.shape[-3:-1]:
        raise InputDataError(
            "expected rewards `batch_shape x S x A` and transitions "
            f"`batch_shape x S x A x S`, got {tuple(rewards.shape)} and "
            f"{tuple(transitions.shape)}"
        )


def value_iteration(rewards: Tensor, transitions: Tensor, horizon: int) -> PlanningResult:
    r"""Solve a batch of finite-horizon MDPs by backward induction.

    Args:
        rewards: `batch_shape x S x A` expected rewards :math:`r(s, a)`.
        transitions: `batch_shape x S x A x S` transition probabilities.
        horizon: :math:`h > 0`.

    Returns:
        The greedy policy (ties broken towards the lowest action) and values.

    Raises:
        InputDataError: On a non-positive horizon or mismatched shapes.
    """
    _check(rewards, transitions, horizon)
    batch = torch.broadcast_shapes(rewards.shape[:-2], transitions.shape[:-3])
    S, A = rewards.shape[-2:]
    P = transitions.expand(*batch, S, A, S).reshape(*batch, S * A, S)
    r = rewards.expand(*batch, S, A)
    values = rewards.new_zeros(*batch, horizon + 1, S)
    policy = torch.empty(*batch, horizon, S, dtype=torch.long)
    V = rewards.new_zeros(*batch, S)
    for t in range(horizon - 1, -1, -1):
        Q = r + (P @ V.unsqueeze(-1)).reshape(*batch, S, A)  # batch x S x A
        V, a = Q.max(-1)
        values[..., t, :] = V
        policy[..., t, :] = a
    return PlanningResult(policy, values)


def evaluate_policy(action_probs: Tensor, rewards: Tensor, transitions: Tensor) -> Tensor:
    r"""Exact values of a (possibly stochastic, time-dependent) policy.

    Args:
        action_probs: `batch_shape x h x S x A` probabilities :math:`\pi_t(a|s)`
            (an expanded view of a stationary `batch_shape x S x A` policy is fine),
            or `batch_shape x h x S` long actions of a deterministic policy.
        rewards: `batch_shape x S x A` expected rewards.
        transitions: `batch_shape x S x A x S`.

    Returns:
        `batch_shape x (h + 1) x S` values :math:`V^\pi_t(s)`.
    """
    deterministic = not action_probs.is_floating_point()
    core = 2 if deterministic else 3
    horizon = action_probs.shape[-core]
    _check(rewards, transitions, horizon)
    batch = torch.broadcast_shapes(
        action_probs.shape[:-core], rewards.shape[:-2], transitions.shape[:-3]
    )
    S, A = rewards.shape[-2:]
    tb = transitions.shape[:-3]
    # one MDP shared by the last batch dimension (k policies per MDP): one matmul
    # with k columns instead of k matrix-vector products on copies of the MDP
    shared = len(batch) > 0 and len(tb) == len(batch) and tb[-1] == 1 and batch[-1] > 1
    if shared:
        P = transitions.squeeze(-4).expand(*batch[:-1], S, A, S).reshape(*batch[:-1], S * A, S)
    else:
        P = transitions.expand(*batch, S, A, S).reshape(*batch, S * A, S)
    values = rewards.new_zeros(*batch, horizon + 1, S)
    V = rewards.new_zeros(*batch, S)
    for t in range(horizon - 1, -1, -1):
        if shared:
            PV = (P @ V.transpose(-1, -2)).transpose(-1, -2)  # batch x SA
        else:
            PV = (P @ V.unsqueeze(-1)).squeeze(-1)  # batch x SA
        Q = rewards + PV.reshape(*batch, S, A)
        if deterministic:
            a = action_probs[..., t, :].expand(*batch, S)
            V = Q.gather(-1, a.unsqueeze(-1)).squeeze(-1)
        else:
            V = (action_probs[..., t, :, :] * Q).sum(-1)
        values[..., t, :] = V
    return values


def policy_value(
    action_probs: Tensor, rewards: Tensor, transitions: Tensor, initial: Tensor
) -> Tensor:
    r"""Expected return :math:`\sum_s \mu(s) V^\pi_0(s)` from the initial distribution.

    Args:
        action_probs: `batch_shape x h x S x A` probabilities or `batch_shape x h x S`
            long actions.
        rewards: `batch_shape x S x A`.
        transitions: `batch_shape x S x A x S`.
        initial: `batch_shape x S`.

    Returns:
        `batch_shape` expected returns.
    """
    V0 = evaluate_policy(action_probs, rewards, transitions)[..., 0, :]
    return (V0 * initial).sum(-1)


def deterministic_probs(policy: Tensor, num_actions: int) -> Tensor:
    """One-hot `... x A` float64 probabilities of a `...` long action tensor."""
    return torch.nn.functional.one_hot(policy, num_actions).to(torch.float64)
