r"""Generalized linear dueling bandits: DPS and its baselines, batched over runs.

Each run has a finite action set :math:`A \subset R^d` (``runs x K x d``) and a
utility :math:`u(x) = r^\top x`. Every iteration a method picks two actions
:math:`x_1, x_2` and receives feedback (:class:`DuelingFeedback`), with
:math:`\Delta = r^\top (x_1 - x_2)`:

- ``logistic:β``: :math:`P(x_1 \succ x_2) = \sigma(\beta \Delta)`;
- ``probit:β``: :math:`P(x_1 \succ x_2) = \Phi(\beta \Delta)`;
- ``gaussian:σ`` ("relative Gaussian feedback"): the real value
  :math:`y = \Delta + N(0, \sigma^2)` is observed and :math:`x_1 \succ x_2`
  iff :math:`y > 0`.

The slope :math:`\beta` means what it means for the RL noise models of
:mod:`prefopt.rl.feedback`. The regret of an iteration is the mean regret of
its two actions, :math:`\max_a u(a) - (u(x_1) + u(x_2)) / 2`.

Methods (:data:`BANDIT_METHODS`):

- ``dps``: Dueling Posterior Sampling [Novoseller2020dps]_: two independent
  weight draws from the credit-assignment posterior, the argmax of each over
  the action set, one preference between them, refit on all preferences. The
  query is the preference loop's
  :class:`~prefopt.acquisition.DuelingPosteriorSampling` on the credit
  posterior as a BoTorch model (:class:`PosteriorLinearUtility`), given the
  iteration's standard normals (all are drawn before the first iteration).
  Credit models (:data:`BANDIT_CREDITS`), with prior :math:`r \sim N(0, v I)`
  (``prior_var`` :math:`v`):

  =================  ========================================================
  ``blr``            regression of 0.5 on rows :math:`x_w - x_l`,
                     :math:`\sigma = 0.5` (DPS); with ``gaussian`` feedback
                     the real :math:`y` is regressed on :math:`x_1 - x_2`
                     with the true :math:`\sigma` (the exact posterior).
  ``logistic``       Laplace, :math:`\sigma(x^\top r / c)`, :math:`c` = the
                     feedback's scale (:attr:`DuelingFeedback.scale`).
  ``probit``         Laplace, :math:`\Phi(x^\top r / c)` (exact link for
                     ``probit`` and ``gaussian`` feedback).
  ``gpr``            DPS GP regression: labels +0.5 / -0.5 on the single
                     actions, :math:`\sigma_\epsilon^2 = 10^{-5}`.
  ``gp-preference``  the preference GP with a linear kernel, which is
                     logistic regression with :math:`c = 2` and prior
                     variance :math:`v + 10^{-3}` (DPS defaults).
  =================  ========================================================

- ``sparring``: Sparring [Ailon2014reducing]_ with two UCB1 learners
  [Auer2002finite]_ over the ``K`` arms (no linear structure): learner
  :math:`j` plays :math:`\arg\max_k \bar w_{jk} + \sqrt{2 \ln t / n_{jk}}`
  (untried arms first, ties at random), where :math:`t` is the number of
  iterations so far, :math:`n_{jk}` the plays of arm :math:`k` by learner
  :math:`j` and :math:`\bar w_{jk}` the fraction of those it won; learner 1
  plays :math:`x_1`, learner 2 :math:`x_2`, and each gets reward 1 when its
  arm wins.
- ``self-sparring``: Self-Sparring [Sui2017multi]_ with independent
  Beta-Bernoulli arms: two independent Thompson draws from
  :math:`\mathrm{Beta}(1 + W_k, 1 + L_k)`, the winner's :math:`W` and the
  loser's :math:`L` grow by one.
- ``random``: two uniformly random actions.

Randomness: every run has its own generator (:mod:`prefopt.random`), so a
batch of runs equals the same runs one by one; all arithmetic is batched over
runs. :mod:`prefopt.rl.bandit_study` estimates the information ratio and
runs the studies.

.. [Novoseller2020dps] E. Novoseller, Y. Wei, Y. Sui, Y. Yue and J. Burdick.
   Dueling posterior sampling for preference-based reinforcement learning.
   UAI 2020.
.. [Ailon2014reducing] N. Ailon, Z. Karnin and T. Joachims. Reducing dueling
   bandits to cardinal bandits. ICML 2014.
.. [Auer2002finite] P. Auer, N. Cesa-Bianchi and P. Fischer. Finite-time
   analysis of the multiarmed bandit problem. Machine Learning 47, 2002.
.. [Sui2017multi] Y. Sui, V. Zhuang, J. Burdick and Y. Yue. Multi-dueling
   bandits with dependent arms. UAI 2017.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from prefopt import random as prandom
from prefopt.acquisition.posterior_sampling import DuelingPosteriorSampling
from prefopt.data import check_count
from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.models.likelihoods import (
    ComparisonLikelihood,
    LogisticLikelihood,
    ProbitLikelihood,
)
from prefopt.models.linear import (
    BayesianLinearUtility,
    LinearPosterior,
    bayesian_linear_regression,
    bayesian_logistic_regression,
    gp_regression_credit,
)
from prefopt.random import make_run_generators

__all__ = [
    "BANDIT_CREDITS",
    "BANDIT_METHODS",
    "FEEDBACK_KINDS",
    "BanditResult",
    "DuelingBandit",
    "DuelingFeedback",
    "PosteriorLinearUtility",
    "box_actions",
    "fit_bandit_credit",
    "run_dueling_bandit",
    "sphere_actions",
]

FEEDBACK_KINDS = ("logistic", "probit", "gaussian")
BANDIT_CREDITS = ("blr", "logistic", "probit", "gpr", "gp-preference")
BANDIT_METHODS = ("dps", "sparring", "self-sparring", "random")
D = torch.float64


@dataclass(frozen=True)
class DuelingFeedback:
    r"""A simulated user's feedback on a duel (see the module docstring).

    Attributes:
        kind: ``'logistic'``, ``'probit'`` or ``'gaussian'``.
        param: The slope :math:`\beta` (logistic, probit) or the noise standard
            deviation :math:`\sigma` (gaussian).
    """

    kind: str = "logistic"
    param: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in FEEDBACK_KINDS:
            raise InputDataError(
                f"unknown feedback {self.kind!r}; expected one of {FEEDBACK_KINDS}"
            )
        if not (isinstance(self.param, int | float) and math.isfinite(self.param)):
            raise InputDataError(f"feedback parameter must be a float, got {self.param!r}")
        if self.param <= 0:
            raise InputDataError(f"feedback parameter must be positive, got {self.param}")

    @classmethod
    def parse(cls, spec: str | DuelingFeedback) -> DuelingFeedback:
        """Parse ``'logistic:1'``, ``'probit:2'`` or ``'gaussian:0.5'``."""
        if isinstance(spec, DuelingFeedback):
            return spec
        if not isinstance(spec, str):
            raise InputDataError(f"feedback spec must be a string, got {type(spec).__name__}")
        kind, _, value = spec.strip().lower().partition(":")
        try:
            param = float(value) if value else 1.0
        except ValueError as err:
            raise InputDataError(f"feedback parameter must be a number, got {value!r}") from err
        return cls(kind, param)

    def __str__(self) -> str:
        return f"{self.kind}:{self.param:g}"

    @property
    def scale(self) -> float:
        r"""The link scale :math:`c` with :math:`P = g(\Delta / c)`."""
        return self.param if self.kind == "gaussian" else 1.0 / self.param

    def likelihood(self) -> ComparisonLikelihood:
        """The exact comparison likelihood of this feedback's preferences."""
        if self.kind == "logistic":
            return LogisticLikelihood(noise=self.scale)
        return ProbitLikelihood(noise=self.scale, sqrt2=False)

    def prob_first(self, diff: Tensor) -> Tensor:
        r"""`batch_shape` probability of :math:`x_1 \succ x_2` given :math:`\Delta`."""
        z = diff / self.scale
        return torch.sigmoid(z) if self.kind == "logistic" else torch.special.ndtr(z)

    def observe(self, diff: Tensor, uniform: Tensor, normal: Tensor) -> tuple[Tensor, Tensor]:
        r"""Simulate feedback.

        Args:
            diff: `batch_shape` utility differences :math:`\Delta`.
            uniform: `batch_shape` uniforms (binary feedback).
            normal: `batch_shape` standard normals (gaussian feedback).

        Returns:
            ``(first_wins, y)``: bool, and the observed real value (gaussian) or
            :math:`\pm 1` (binary).
        """
        if self.kind == "gaussian":
            y = diff + self.param * normal
            return y > 0, y
        first = uniform < self.prob_first(diff)
        return first, torch.where(first, 1.0, -1.0).to(diff)


def sphere_actions(
    num_actions: int,
    dim: int = 3,
    *,
    min_distance: float | None = None,
    batch_shape: Sequence[int] = (),
    generator: prandom.GeneratorLike = None,
    max_proposals: int | None = None,
) -> Tensor:
    r"""Poisson-disk sample of actions on the unit sphere (dart throwing).

    Uniform proposals on :math:`S^{d-1}` are accepted when their Euclidean
    (chordal) distance to every accepted point is at least ``min_distance``;
    all batch elements are sampled together.

    Args:
        num_actions: ``K``, points per action set.
        dim: ``d >= 2``.
        min_distance: Minimum distance (default ``0.6 (|S^{d-1}| / K)^{1/(d-1)}``,
            about 0.21 for ``K = 100`` in 3-D).
        batch_shape: Number of independent action sets.
        generator: Random number generator, or one per action set (``RunGenerators``;
            each set then depends on its own stream only).
        max_proposals: Give up after this many proposals (default ``1000 K``).

    Returns:
        `batch_shape x K x d` float64 unit vectors.

    Raises:
        InputDataError: On bad arguments or when ``min_distance`` is too large
            for ``K`` points.
    """
    K = check_count(num_actions, "num_actions")
    d = check_count(dim, "dim", 2)
    if min_distance is None:
        area = 2 * math.pi ** (d / 2) / math.gamma(d / 2)
        min_distance = 0.6 * (area / K) ** (1 / (d - 1))
    if not (math.isfinite(min_distance) and 0 <= min_distance <= 2):
        raise InputDataError(f"min_distance must be in [0, 2], got {min_distance!r}")
    limit = 1000 * K if max_proposals is None else max_proposals
    batch = torch.Size(batch_shape)
    B = batch.numel()
    points = torch.zeros(B, K, d, dtype=D)
    count = torch.zeros(B, dtype=torch.long)
    rows = torch.arange(B)
    for _ in range(limit):
        if isinstance(generator, prandom.RunGenerators):
            # only the runs still placing points draw: each run's points, and what
            # its stream draws next, do not depend on the other runs
            active = count < K
            x = prandom.randn_where(active.unsqueeze(-1).expand(B, d), 1, generator, dtype=D)[0]
            x[~active, 0] = 1.0  # (finished runs: any unit vector, never placed)
        else:
            x = torch.randn(B, d, generator=generator, dtype=D)
        x = x / x.norm(dim=-1, keepdim=True)  # B x d
        dist = (points - x.unsqueeze(-2)).norm(dim=-1)  # B x K
        filled = torch.arange(K) < count.unsqueeze(-1)
        ok = torch.where(filled, dist >= min_distance, True).all(-1) & (count < K)
        slot = count.clamp(max=K - 1)
        points[rows[ok], slot[ok]] = x[ok]
        count = count + ok.long()
        if bool((count == K).all()):
            return points.reshape(*batch, K, d)
    raise InputDataError(
        f"could not place {K} points at distance >= {min_distance:.3g} on the sphere "
        f"in {limit} proposals; lower min_distance"
    )


def box_actions(
    num_actions: int,
    bounds: Tensor,
    *,
    batch_shape: Sequence[int] = (),
    generator: prandom.GeneratorLike = None,
) -> Tensor:
    """Uniform random actions in a box.

    Args:
        num_actions: ``K``.
        bounds: `2 x d` lower and upper bounds.
        batch_shape: Number of independent action sets.
        generator: Random number generator, or one per action set (``RunGenerators``).

    Returns:
        `batch_shape x K x d` float64 actions.
    """
    K = check_count(num_actions, "num_actions")
    if not isinstance(bounds, Tensor) or bounds.dim() != 2 or bounds.shape[0] != 2:
        raise InputDataError(f"bounds must be a `2 x d` tensor, got {bounds!r}")
    bounds = bounds.to(D)
    if not torch.isfinite(bounds).all() or (bounds[1] <= bounds[0]).any():
        raise InputDataError("bounds must be finite with upper > lower")
    u = prandom.rand((*batch_shape, K, bounds.shape[1]), generator)
    return bounds[0] + u * (bounds[1] - bounds[0])


@dataclass(frozen=True)
class DuelingBandit:
    r"""A batch of linear dueling bandit instances.

    Attributes:
        actions: `runs x K x d` action sets.
        utility: `runs x d` true utility weights :math:`r`.
        feedback: The simulated user's feedback model.
    """

    actions: Tensor
    utility: Tensor
    feedback: DuelingFeedback = DuelingFeedback()

    def __post_init__(self) -> None:
        A, r = self.actions, self.utility
        if not isinstance(A, Tensor) or not isinstance(r, Tensor):
            raise InputDataError("actions and utility must be tensors")
        if A.dim() != 3 or r.dim() != 2 or A.shape[0] != r.shape[0] or A.shape[2] != r.shape[1]:
            raise InputDataError(
                f"expected actions `runs x K x d` and utility `runs x d`, got "
                f"{tuple(A.shape)} and {tuple(r.shape)}"
            )
        if A.shape[1] < 2:
            raise InputDataError(f"need at least 2 actions, got {A.shape[1]}")
        if not (torch.isfinite(A).all() and torch.isfinite(r).all()):
            raise InputDataError("actions and utility must be finite")
        object.__setattr__(self, "actions", A.to(D))
        object.__setattr__(self, "utility", r.to(D))
        object.__setattr__(self, "feedback", DuelingFeedback.parse(self.feedback))

    @classmethod
    def random(
        cls,
        runs: int,
        *,
        num_actions: int = 100,
        dim: int = 3,
        action_set: str = "sphere",
        bounds: Tensor | None = None,
        utility_var: float = 1.0,
        feedback: str | DuelingFeedback = "logistic:1",
        generator: prandom.GeneratorLike = None,
    ) -> DuelingBandit:
        r"""Random instances: action sets on the sphere or in a box, :math:`r \sim
        N(0, v I)`.

        Args:
            runs: Number of instances.
            num_actions: ``K``.
            dim: ``d``.
            action_set: ``'sphere'`` (Poisson disk) or ``'box'``.
            bounds: `2 x d` box bounds (default ``[-1, 1]^d``).
            utility_var: Prior variance :math:`v` of the true weights.
            feedback: Feedback spec.
            generator: Random number generator, or one per run (``RunGenerators``:
                run ``r``'s instance then depends on its own stream only).
        """
        runs = check_count(runs, "runs")
        if action_set == "sphere":
            A = sphere_actions(num_actions, dim, batch_shape=(runs,), generator=generator)
        elif action_set == "box":
            if bounds is None:
                bounds = torch.stack([-torch.ones(dim, dtype=D), torch.ones(dim, dtype=D)])
            A = box_actions(num_actions, bounds, batch_shape=(runs,), generator=generator)
        else:
            raise InputDataError(f"action_set must be 'sphere' or 'box', got {action_set!r}")
        if not (math.isfinite(utility_var) and utility_var > 0):
            raise InputDataError(f"utility_var must be positive, got {utility_var!r}")
        r = math.sqrt(utility_var) * prandom.randn((runs, A.shape[-1]), generator)
        return cls(A, r, DuelingFeedback.parse(feedback))

    @property
    def runs(self) -> int:
        """Number of instances."""
        return self.actions.shape[0]

    @property
    def values(self) -> Tensor:
        """`runs x K` true utilities of the actions."""
        return (self.actions @ self.utility.unsqueeze(-1)).squeeze(-1)

    def __getitem__(self, index: int | slice) -> DuelingBandit:
        """Instances ``index`` (an int keeps a batch of one)."""
        sl = slice(index, index + 1) if isinstance(index, int) else index
        return DuelingBandit(self.actions[sl], self.utility[sl], self.feedback)


def fit_bandit_credit(
    credit: str,
    first: Tensor,
    second: Tensor,
    first_wins: Tensor,
    y: Tensor,
    feedback: DuelingFeedback,
    *,
    prior_var: float = 1.0,
    init: Tensor | None = None,
) -> LinearPosterior:
    r"""The credit-assignment posterior after the duels so far (see module table).

    Args:
        credit: One of :data:`BANDIT_CREDITS`.
        first: `runs x m x d` first actions.
        second: `runs x m x d` second actions.
        first_wins: `runs x m` bool preferences.
        y: `runs x m` observed values (used by ``blr`` with gaussian feedback).
        feedback: The feedback model (sets link scales).
        prior_var: Prior variance of the weights.
        init: `runs x d` Newton warm start (Laplace models).

    Returns:
        The `runs x d` weight posterior.
    """
    win = torch.where(first_wins.unsqueeze(-1), first, second)
    lose = torch.where(first_wins.unsqueeze(-1), second, first)
    if credit == "blr":
        if feedback.kind == "gaussian":
            return bayesian_linear_regression(
                first - second,
                y,
                noise_std=feedback.param,
                prior_precision=1 / prior_var,
            )
        half = torch.full(win.shape[:-1], 0.5, dtype=D)
        return bayesian_linear_regression(win - lose, half, prior_precision=1 / prior_var)
    if credit in ("logistic", "probit", "gp-preference"):
        if credit == "gp-preference":
            lik: ComparisonLikelihood = LogisticLikelihood(noise=2.0)
            prior_var = prior_var + 1e-3
        elif credit == "logistic":
            lik = LogisticLikelihood(noise=feedback.scale)
        else:
            lik = ProbitLikelihood(noise=feedback.scale, sqrt2=False)
        return bayesian_logistic_regression(
            win - lose, likelihood=lik, prior_cov=prior_var, init=init
        )
    if credit == "gpr":
        rows = torch.cat([win, lose], -2)  # runs x 2m x d
        labels = torch.cat([torch.full_like(y, 0.5), torch.full_like(y, -0.5)], -1)
        return gp_regression_credit(rows, labels, prior_cov=prior_var)
    raise InputDataError(f"unknown credit model {credit!r}; expected one of {BANDIT_CREDITS}")


class PosteriorLinearUtility(BayesianLinearUtility):
    r"""The linear utility :math:`u(x) = x^\top r` over action sets, with a given posterior.

    A BoTorch model for the query strategies of :mod:`prefopt.acquisition`: its
    weight posterior is the credit posterior of :func:`fit_bandit_credit` (the
    duels live there, so the model holds no comparisons).
    """

    def __init__(self, actions: Tensor, posterior: LinearPosterior) -> None:
        """Wrap the `runs x d` ``posterior`` of utilities on `runs x K x d` ``actions``."""
        super().__init__(actions)
        self.set_weight_posterior(posterior)

    def set_weight_posterior(self, posterior: LinearPosterior) -> None:
        """Replace the weight posterior (`runs x d`, as the actions' batch and dimension)."""
        X = self.datapoints
        expected = (*X.shape[:-2], X.shape[-1])
        square = (*expected, X.shape[-1])
        if posterior.mean.shape != expected or posterior.scale_tril.shape != square:
            raise InputDataError(
                f"the posterior must be over `runs x d` = {expected} weights, got mean "
                f"{tuple(posterior.mean.shape)} and scale_tril {tuple(posterior.scale_tril.shape)}"
            )
        if posterior.mean.dtype != X.dtype or posterior.mean.device != X.device:
            raise InputDataError(
                f"the posterior must be {X.dtype} on {X.device} as the actions, got "
                f"{posterior.mean.dtype} on {posterior.mean.device}"
            )
        self._set_posterior(posterior)

    def condition_on_observations(self, X: Tensor, Y: Tensor, **kwargs: Any) -> Any:
        """Refused: the duels live in the credit posterior, not in this model."""
        raise UnsupportedError(
            "PosteriorLinearUtility holds a given credit posterior and no comparisons; "
            "refit the credit (fit_bandit_credit) and call set_weight_posterior instead"
        )

    def fantasize(self, *args: Any, **kwargs: Any) -> Any:
        """Refused, as :meth:`condition_on_observations`."""
        return self.condition_on_observations(None, None)  # type: ignore[arg-type]


@dataclass(frozen=True)
class BanditResult:
    r"""What one method did on a batch of bandit runs.

    Attributes:
        method: The method name.
        credit: The credit model (``dps`` only, else ``None``).
        feedback: The feedback spec.
        regret: `runs x T` per-iteration regret.
        chosen: `runs x T x 2` long indices of the two actions of each duel.
        first_wins: `runs x T` bool preferences.
        posterior_mean: `runs x T x d` credit posterior mean used at each
            iteration (``dps`` only).
        posterior_scale_tril: `runs x T x d x d` its covariance factor.
    """

    method: str
    credit: str | None
    feedback: str
    regret: Tensor
    chosen: Tensor
    first_wins: Tensor
    posterior_mean: Tensor | None = None
    posterior_scale_tril: Tensor | None = None

    @property
    def cumulative_regret(self) -> Tensor:
        """`runs x T` cumulative regret."""
        return self.regret.cumsum(-1)

    def posterior(self, iteration: int) -> LinearPosterior:
        """The `runs x d` posterior DPS sampled from at ``iteration`` (1-based)."""
        if self.posterior_mean is None or self.posterior_scale_tril is None:
            raise InputDataError(f"method {self.method!r} keeps no posterior")
        t = iteration - 1
        return LinearPosterior(self.posterior_mean[:, t], self.posterior_scale_tril[:, t])

    def to_frame(self) -> pd.DataFrame:
        """Tidy table: one row per run × iteration.

        Columns ``run``, ``iteration`` (1-based), ``method``, ``credit``,
        ``feedback``, ``regret``, ``cumulative_regret``, ``first``, ``second``
        (action indices), ``first_wins``.
        """
        runs, T = self.regret.shape
        return pd.DataFrame(
            {
                "run": np.repeat(np.arange(runs), T),
                "iteration": np.tile(np.arange(1, T + 1), runs),
                "method": self.method,
                "credit": self.credit or "",
                "feedback": self.feedback,
                "regret": self.regret.reshape(-1).numpy(),
                "cumulative_regret": self.cumulative_regret.reshape(-1).numpy(),
                "first": self.chosen[..., 0].reshape(-1).numpy(),
                "second": self.chosen[..., 1].reshape(-1).numpy(),
                "first_wins": self.first_wins.reshape(-1).numpy(),
            }
        )


def _ucb_choice(wins: Tensor, plays: Tensor, t: int, uniform: Tensor) -> Tensor:
    """UCB1 arm of each learner: `runs x 2 x K` statistics -> `runs x 2` indices."""
    mean = wins / plays.clamp(min=1)
    bonus = torch.sqrt(2 * math.log(max(t, 1)) / plays.clamp(min=1))
    score = torch.where(plays == 0, 1e9 + uniform, mean + bonus + 1e-12 * uniform)
    return score.argmax(-1)


def run_dueling_bandit(
    problem: DuelingBandit,
    method: str = "dps",
    *,
    credit: str = "logistic",
    iterations: int = 200,
    prior_var: float = 1.0,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
) -> BanditResult:
    r"""Run one method on every instance of ``problem`` at once.

    Args:
        problem: `runs` bandit instances.
        method: One of :data:`BANDIT_METHODS`.
        credit: The DPS credit model (:data:`BANDIT_CREDITS`).
        iterations: Number of duels ``T``.
        prior_var: Prior variance of the DPS weight posterior.
        generator: One generator per run (run ``r`` of the batch then equals a
            single run with ``generator[r]``), or one generator to draw per-run
            seeds from (``None``: seed 0).

    Returns:
        The regret and choices of every run and iteration.

    Raises:
        InputDataError: On an unknown method or credit model, or bad sizes.
    """
    if method not in BANDIT_METHODS:
        raise InputDataError(f"unknown method {method!r}; expected one of {BANDIT_METHODS}")
    if method == "dps" and credit not in BANDIT_CREDITS:
        raise InputDataError(f"unknown credit model {credit!r}; expected one of {BANDIT_CREDITS}")
    T = check_count(iterations, "iterations")
    if not (math.isfinite(prior_var) and prior_var > 0):
        raise InputDataError(f"prior_var must be positive, got {prior_var!r}")
    A, fb = problem.actions, problem.feedback
    R, K, d = A.shape
    gens = make_run_generators(R, generator)
    base = gens.randn(T, 2, d).transpose(0, 1)  # T x R x 2 x d posterior-sample normals
    unif = gens.rand(T, 3).transpose(0, 1)  # T x R x 3 (feedback, two random picks)
    noise = gens.randn(T).transpose(0, 1)  # T x R (gaussian feedback)
    values, rows = problem.values, torch.arange(R)
    best = values.max(-1).values  # R
    first = torch.zeros(R, T, d, dtype=D)
    second = torch.zeros(R, T, d, dtype=D)
    wins_first = torch.zeros(R, T, dtype=torch.bool)
    ys = torch.zeros(R, T, dtype=D)
    regret = torch.zeros(R, T, dtype=D)
    chosen = torch.zeros(R, T, 2, dtype=torch.long)
    means = torch.zeros(R, T, d, dtype=D) if method == "dps" else None
    trils = torch.zeros(R, T, d, d, dtype=D) if method == "dps" else None
    stats = torch.zeros(R, 2, K, 2, dtype=D)  # per learner/arm: (wins, plays) or (W, L)
    post = LinearPosterior(
        torch.zeros(R, d, dtype=D),
        math.sqrt(prior_var) * torch.eye(d, dtype=D).expand(R, d, d),
    )
    if method == "dps":  # the credit posterior as a model, asked by the loop's DPS
        utility = PosteriorLinearUtility(A, post)
        dps = DuelingPosteriorSampling(utility)
    for t in range(T):
        if method == "dps":
            assert means is not None and trils is not None
            if t > 0:
                post = fit_bandit_credit(
                    credit,
                    first[:, :t],
                    second[:, :t],
                    wins_first[:, :t],
                    ys[:, :t],
                    fb,
                    prior_var=prior_var,
                    init=post.mean,
                )
            means[:, t], trils[:, t] = post.mean, post.scale_tril
            # the preference loop's DPS on the credit posterior, with this
            # iteration's two weight draws (R x 2 x d normals, drawn up front)
            utility.set_weight_posterior(post)
            query = dps(A, base_samples=base[t].movedim(-2, 0))
            assert query.candidate_indices is not None
            idx = query.candidate_indices  # R x 2
        elif method == "random":
            idx = (unif[t, :, 1:] * K).long().clamp(max=K - 1)
        elif method == "sparring":
            idx = _ucb_choice(stats[..., 0], stats[..., 1], t, gens.rand(2, K))
        else:  # self-sparring: Beta(1 + W, 1 + L) through two gamma draws
            conc = (1.0 + stats[:, 0]).unsqueeze(1).expand(R, 2, K, 2)  # R x 2 x K x 2
            g = gens.standard_gamma(conc.contiguous())
            theta = g[..., 0] / (g[..., 0] + g[..., 1])  # R x 2 x K
            idx = theta.argmax(-1)
        x1, x2 = A[rows, idx[:, 0]], A[rows, idx[:, 1]]
        u1, u2 = values[rows, idx[:, 0]], values[rows, idx[:, 1]]
        w, y = fb.observe(u1 - u2, unif[t, :, 0], noise[t])
        first[:, t], second[:, t], wins_first[:, t], ys[:, t] = x1, x2, w, y
        regret[:, t] = best - 0.5 * (u1 + u2)
        chosen[:, t] = idx
        if method == "sparring":
            stats[rows, 0, idx[:, 0], 0] += w.to(D)
            stats[rows, 1, idx[:, 1], 0] += (~w).to(D)
            stats[rows, 0, idx[:, 0], 1] += 1.0
            stats[rows, 1, idx[:, 1], 1] += 1.0
        elif method == "self-sparring":
            win_idx = torch.where(w, idx[:, 0], idx[:, 1])
            lose_idx = torch.where(w, idx[:, 1], idx[:, 0])
            stats[rows, 0, win_idx, 0] += 1.0
            stats[rows, 0, lose_idx, 1] += 1.0
    return BanditResult(
        method,
        credit if method == "dps" else None,
        str(fb),
        regret,
        chosen,
        wins_first,
        means,
        trils,
    )
