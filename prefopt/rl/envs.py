r"""Tabular finite-horizon MDPs with exact transition and reward tensors.

Every environment is a :class:`TabularMDP`: transitions :math:`P(s' | s, a)`
(`batch_shape x S x A x S`), rewards :math:`R(s, a, s')` (same shape), an
initial-state distribution (`batch_shape x S`) and a horizon. Since the model
is exact, optimal values and regret are exact too (no Monte Carlo).

- :func:`riverswim`: RiverSwim [Osband2013]_, 6 states, 2 actions, horizon 50.
- :func:`random_mdp`: 10 states, 5 actions; rewards Exponential(scale 5)
  shifted to minimum 0 and divided by their mean; transitions and initial state
  Dirichlet(1) (the DPS reference's generator).
- :func:`mountain_car`: the simple Mountain Car of [Wirth2013]_ discretized to
  10 x 10 (position x velocity) bins, plus one absorbing goal state. The
  continuous dynamics are not Markov in the bins, so the tabular model is
  estimated once by Monte Carlo: for every bin and action, states uniform in
  the bin are pushed through one step of the continuous dynamics (with its
  uniform action noise) and the landing bins counted. Reward -1 per step
  before the goal, 0 in the goal, so a trajectory's return is minus the number
  of steps it took to reach the goal.

.. [Osband2013] I. Osband, B. Van Roy, D. Russo. (More) efficient
   reinforcement learning via posterior sampling. NeurIPS 2013.
.. [Wirth2013] C. Wirth, J. Fürnkranz. EPMC: Every visit preference Monte
   Carlo for reinforcement learning. ACML 2013.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError, InputDataWarning

__all__ = [
    "ENVIRONMENTS",
    "TabularMDP",
    "make_env",
    "mountain_car",
    "random_mdp",
    "riverswim",
]

_ROW_TOL = 1e-8


def _as_float64(x: Tensor, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise InputDataError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise InputDataError(f"{name} must be a floating tensor, got {x.dtype}")
    if x.dtype != torch.float64:
        warnings.warn(
            f"{name} has dtype {x.dtype}; converting to float64",
            InputDataWarning,
            stacklevel=4,
        )
        x = x.to(torch.float64)
    if not torch.isfinite(x).all():
        raise InputDataError(f"{name} contains NaN or inf values")
    return x


def _check_distribution(p: Tensor, name: str, tol: float = _ROW_TOL) -> None:
    if (p < 0).any():
        raise InputDataError(f"{name} has negative probabilities")
    err = (p.sum(-1) - 1.0).abs().max().item()
    if err > tol:
        raise InputDataError(
            f"every row of {name} must sum to 1, got a maximal deviation of {err:.3g} "
            f"(shape {tuple(p.shape)})"
        )


@dataclass(frozen=True)
class TabularMDP:
    r"""A finite-horizon tabular MDP (optionally a batch of them).

    Attributes:
        transitions: `batch_shape x S x A x S`, rows sum to 1.
        rewards: `batch_shape x S x A x S`, the reward :math:`R(s, a, s')`.
        initial: `batch_shape x S` initial-state distribution.
        horizon: Episode length :math:`h > 0`.
        name: A label used in results.
    """

    transitions: Tensor
    rewards: Tensor
    initial: Tensor
    horizon: int
    name: str = "mdp"

    def __post_init__(self) -> None:
        low = any(
            isinstance(t, Tensor) and t.dtype != torch.float64
            for t in (self.transitions, self.initial)
        )
        tol = 1e-5 if low else _ROW_TOL
        P = _as_float64(self.transitions, "transitions")
        R = _as_float64(self.rewards, "rewards")
        mu = _as_float64(self.initial, "initial")
        if P.dim() < 3 or P.shape[-1] != P.shape[-3]:
            raise InputDataError(
                f"transitions must be `batch_shape x S x A x S`, got {tuple(P.shape)}"
            )
        if R.shape != P.shape:
            raise InputDataError(
                f"rewards must have the shape of transitions {tuple(P.shape)}, got {tuple(R.shape)}"
            )
        if mu.shape != P.shape[:-3] + P.shape[-1:]:
            raise InputDataError(
                "initial must be `batch_shape x S` = "
                f"{tuple(P.shape[:-3] + P.shape[-1:])}, got {tuple(mu.shape)}"
            )
        _check_distribution(P, "transitions", tol)
        _check_distribution(mu, "initial", tol)
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int):
            raise InputDataError(f"horizon must be an int, got {self.horizon!r}")
        if self.horizon <= 0:
            raise InputDataError(f"horizon must be positive, got {self.horizon}")
        object.__setattr__(self, "transitions", P)
        object.__setattr__(self, "rewards", R)
        object.__setattr__(self, "initial", mu)

    @property
    def num_states(self) -> int:
        """The number of states :math:`S`."""
        return self.transitions.shape[-1]

    @property
    def num_actions(self) -> int:
        """The number of actions :math:`A`."""
        return self.transitions.shape[-2]

    @property
    def batch_shape(self) -> torch.Size:
        """The batch shape of the tensors (``()`` for a single MDP)."""
        return self.transitions.shape[:-3]

    @property
    def expected_rewards(self) -> Tensor:
        r"""`batch_shape x S x A`: :math:`r(s, a) = \sum_{s'} P(s'|s,a) R(s,a,s')`."""
        return (self.transitions * self.rewards).sum(-1)

    def expand(self, runs: int) -> TabularMDP:
        """The MDP with a leading `runs` batch dimension (views, no copies).

        A batched MDP must already have `batch_shape == (runs,)`.
        """
        if self.batch_shape == torch.Size([runs]):
            return self
        if self.batch_shape != torch.Size([]):
            raise InputDataError(
                f"cannot expand an MDP with batch_shape {tuple(self.batch_shape)} to {runs} runs"
            )
        S, A = self.num_states, self.num_actions
        return TabularMDP(
            self.transitions.expand(runs, S, A, S),
            self.rewards.expand(runs, S, A, S),
            self.initial.expand(runs, S),
            self.horizon,
            self.name,
        )

    def select(self, index: int) -> TabularMDP:
        """One MDP of a batch with `batch_shape == (runs,)` (itself if unbatched)."""
        if self.batch_shape == torch.Size([]):
            return self
        return TabularMDP(
            self.transitions[index],
            self.rewards[index],
            self.initial[index],
            self.horizon,
            self.name,
        )


def riverswim(num_states: int = 6, horizon: int = 50) -> TabularMDP:
    r"""RiverSwim: a chain where swimming right pays off only at the far end.

    Action 0 (left) moves deterministically to :math:`\max(s - 1, 0)` and pays
    0.005 when staying in state 0. Action 1 (right) from state 0 stays with
    probability 0.4 and moves right with 0.6; from a middle state it moves left
    0.05, stays 0.6, right 0.35; from the last state it moves left 0.4 or stays
    0.6 with reward 1. Episodes start in state 0. The optimal expected 50-step
    return of the 6-state chain is 9.643.

    Args:
        num_states: Chain length (``>= 2``).
        horizon: Episode length.

    Returns:
        The MDP (unbatched).
    """
    if not isinstance(num_states, int) or num_states < 2:
        raise InputDataError(f"num_states must be an int >= 2, got {num_states!r}")
    S = num_states
    P = torch.zeros(S, 2, S, dtype=torch.float64)
    R = torch.zeros(S, 2, S, dtype=torch.float64)
    for s in range(S):
        P[s, 0, max(s - 1, 0)] = 1.0
    R[0, 0, 0] = 0.005
    P[0, 1, 0], P[0, 1, 1] = 0.4, 0.6
    for s in range(1, S - 1):
        P[s, 1, s - 1], P[s, 1, s], P[s, 1, s + 1] = 0.05, 0.6, 0.35
    P[S - 1, 1, S - 2], P[S - 1, 1, S - 1] = 0.4, 0.6
    R[S - 1, 1, S - 1] = 1.0
    initial = torch.zeros(S, dtype=torch.float64)
    initial[0] = 1.0
    return TabularMDP(P, R, initial, horizon, "riverswim")


def _dirichlet_ones(shape: tuple[int, ...], generator: torch.Generator | None) -> Tensor:
    # Dirichlet(1) = normalized Exponential(1) draws
    e = -torch.log1p(-torch.rand(shape, generator=generator, dtype=torch.float64))
    return e / e.sum(-1, keepdim=True)


def random_mdp(
    num_states: int = 10,
    num_actions: int = 5,
    horizon: int = 20,
    *,
    reward_scale: float = 5.0,
    generator: torch.Generator | None = None,
) -> TabularMDP:
    r"""A random MDP as generated by the DPS reference code.

    Rewards :math:`R(s, a, s') \sim \mathrm{Exponential}(\text{scale})`, shifted so
    the minimum is 0 and divided by their mean; every transition row and the
    initial distribution are Dirichlet(1). The reference ships no horizon; 20 is
    this package's default.

    Args:
        num_states: :math:`S`.
        num_actions: :math:`A`.
        horizon: Episode length.
        reward_scale: Scale of the exponential rewards (cancels after normalizing).
        generator: Random source.

    Returns:
        The MDP (unbatched).
    """
    for name, v in (("num_states", num_states), ("num_actions", num_actions)):
        if not isinstance(v, int) or v < 1:
            raise InputDataError(f"{name} must be a positive int, got {v!r}")
    S, A = num_states, num_actions
    u = torch.rand(S, A, S, generator=generator, dtype=torch.float64)
    R = -reward_scale * torch.log1p(-u)
    R = R - R.min()
    R = R / R.mean()
    P = _dirichlet_ones((S, A, S), generator)
    initial = _dirichlet_ones((S,), generator)
    return TabularMDP(P, R, initial, horizon, "random-mdp")


def mountain_car(
    horizon: int = 500,
    *,
    bins: int = 10,
    samples_per_bin: int = 1000,
    generator: torch.Generator | None = None,
) -> TabularMDP:
    r"""The simple Mountain Car, discretized to `bins x bins` states plus a goal.

    Continuous dynamics (Wirth & Fürnkranz 2013): position in [-1.2, 0.6],
    velocity in [-0.07, 0.07]; :math:`v \leftarrow \mathrm{clip}(v + (a - 1 + u)
    \cdot 0.001 - 0.0023 \cos(3 x))` with :math:`u \sim U(-0.2, 0.2)`,
    :math:`x \leftarrow \mathrm{clip}(x + v)`, velocity zeroed at the left wall;
    the goal is :math:`x \geq 0.5`. State index ``bins * i + j`` for position bin
    ``i`` and velocity bin ``j``; index ``bins**2`` is the absorbing goal.
    Episodes start uniformly over the state box, i.e. uniformly over the bins.

    Args:
        horizon: Episode length (the reference's 500).
        bins: Bins per dimension.
        samples_per_bin: Monte Carlo samples per bin and action used to estimate
            the tabular transitions.
        generator: Random source of the Monte Carlo estimate.

    Returns:
        The MDP with ``bins**2 + 1`` states and 3 actions (unbatched).
    """
    if not isinstance(bins, int) or bins < 2:
        raise InputDataError(f"bins must be an int >= 2, got {bins!r}")
    if not isinstance(samples_per_bin, int) or samples_per_bin < 1:
        raise InputDataError(f"samples_per_bin must be a positive int, got {samples_per_bin!r}")
    lo = torch.tensor([-1.2, -0.07], dtype=torch.float64)
    hi = torch.tensor([0.6, 0.07], dtype=torch.float64)
    width = (hi - lo) / bins
    nb, A, n = bins * bins, 3, samples_per_bin
    ij = torch.stack(torch.meshgrid(torch.arange(bins), torch.arange(bins), indexing="ij"), -1)
    corner = lo + width * ij.reshape(nb, 1, 1, 2).to(torch.float64)  # nb x 1 x 1 x 2
    u = torch.rand(nb, A, n, 3, generator=generator, dtype=torch.float64)
    x = corner[..., 0] + width[0] * u[..., 0]  # nb x A x n
    v = corner[..., 1] + width[1] * u[..., 1]
    a = torch.arange(A, dtype=torch.float64).reshape(1, A, 1)
    v = v + (a - 1.0 + 0.4 * u[..., 2] - 0.2) * 0.001 - 0.0023 * torch.cos(3.0 * x)
    v = v.clamp(lo[1].item(), hi[1].item())
    x = (x + v).clamp(lo[0].item(), hi[0].item())
    v = torch.where((x <= lo[0]) & (v < 0), torch.zeros_like(v), v)
    bi = ((x - lo[0]) / width[0]).floor().long().clamp(0, bins - 1)
    bj = ((v - lo[1]) / width[1]).floor().long().clamp(0, bins - 1)
    nxt = torch.where(x >= 0.5, torch.full_like(bi, nb), bi * bins + bj)  # nb x A x n
    S = nb + 1
    P = torch.zeros(S, A, S, dtype=torch.float64)
    P[:nb].scatter_add_(-1, nxt, torch.full(nxt.shape, 1.0 / n, dtype=torch.float64))
    P[nb, :, nb] = 1.0
    R = torch.full((S, A, S), -1.0, dtype=torch.float64)
    R[nb] = 0.0
    initial = torch.full((S,), 1.0 / nb, dtype=torch.float64)
    initial[nb] = 0.0
    return TabularMDP(P, R, initial, horizon, "mountain-car")


ENVIRONMENTS = ("riverswim", "random-mdp", "mountain-car")


def make_env(
    name: str,
    *,
    horizon: int | None = None,
    generator: torch.Generator | None = None,
) -> TabularMDP:
    """Build an environment by name.

    Args:
        name: ``'riverswim'``, ``'random-mdp'`` or ``'mountain-car'``.
        horizon: Override of the environment's default horizon.
        generator: Random source (random MDP, Mountain Car's Monte Carlo model).

    Returns:
        The MDP.

    Raises:
        InputDataError: On an unknown name.
    """
    kwargs = {} if horizon is None else {"horizon": horizon}
    if name == "riverswim":
        return riverswim(**kwargs)
    if name == "random-mdp":
        return random_mdp(generator=generator, **kwargs)
    if name == "mountain-car":
        return mountain_car(generator=generator, **kwargs)
    raise InputDataError(f"unknown environment {name!r}; expected one of {ENVIRONMENTS}")
