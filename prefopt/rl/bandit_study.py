r"""Dueling-bandit studies: DPS against its baselines, and DPS's information ratio.

:func:`information_ratio` estimates, from posterior weight samples, the
information ratio of Russo and Van Roy [Russo2016information]_ for DPS's
action distribution (two independent draws :math:`x_1, x_2 \sim p_t`, where
:math:`p_t(a)` is the posterior probability that :math:`a` is optimal):

.. math::
    \Gamma_t = \frac{\Delta_t^2}{I_t}, \quad
    \Delta_t = E_t[u(x^*)] - E_t[u(x_1)], \quad
    I_t = E_{x_1, x_2}\, I_t\big(x^*; y \mid x_1, x_2\big),

with :math:`y` the feedback on the duel. With :math:`M` weight draws
:math:`r_m`: :math:`x^*_m = \arg\max_a r_m^\top a` gives :math:`\hat p_t`;
:math:`\Delta_t` is the mean of :math:`\max_a r_m^\top a` minus
:math:`\sum_a \hat p_t(a) \bar u(a)`; ``num_pairs`` duels :math:`(a, b)`
are drawn with :math:`a \sim \hat p_t` and :math:`b \sim \hat p_t` restricted
to :math:`b \ne a`, weighted by :math:`1 - \hat p_t(a)` (so that their mean is
the sum over :math:`a \ne b` of :math:`\hat p_a \hat p_b I(a, b)`; equal
actions are uninformative), and each duel's mutual information is the plug-in
:math:`\sum_k \hat p_k\, KL(P(y \mid x^* = k) \,\|\, P(y))`, where
:math:`P(y \mid x^* = k)` averages the feedback distribution over the draws
whose optimum is :math:`k` (Bernoulli for binary feedback; for ``gaussian``
feedback a Gaussian mixture, integrated on a grid). The thesis' analysis
(Figs 4.2-4.3) conjectures :math:`\Gamma_t \le d`. Also returned is the
variance-based ratio :math:`\Delta_t^2 / v_t` with :math:`v_t =
E_{x_1, x_2} \mathrm{Var}_t(E_t[y \mid x^*])`. The plug-in information is
biased upwards by roughly (number of distinct optima) / (2M) nats, which
matters only once :math:`I_t` is that small.

:func:`run_bandit_study` runs every method on the same instances and seeds and
writes ``results.csv``, ``cumulative_regret.png``, ``information_ratio.png``
and ``summary.txt``.

.. [Russo2016information] D. Russo and B. Van Roy. An information-theoretic
   analysis of Thompson sampling. JMLR 17, 2016.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from torch import Tensor

from prefopt.data import check_count
from prefopt.exceptions import InputDataError
from prefopt.models.linear import LinearPosterior
from prefopt.random import RunGenerators
from prefopt.rl.bandits import (
    BANDIT_METHODS,
    DuelingBandit,
    DuelingFeedback,
    run_dueling_bandit,
)

__all__ = ["BanditStudy", "InformationRatio", "information_ratio", "run_bandit_study"]

D = torch.float64


@dataclass(frozen=True)
class InformationRatio:
    """Per-run estimates (each `batch_shape`).

    Attributes:
        ratio: :math:`\\Delta^2 / I`.
        regret: Expected regret :math:`\\Delta` of a DPS action.
        information: :math:`I` in nats.
        variance_ratio: :math:`\\Delta^2 / v`.
    """

    ratio: Tensor
    regret: Tensor
    information: Tensor
    variance_ratio: Tensor


def _kl_bernoulli(p: Tensor, q: Tensor) -> Tensor:
    return torch.special.xlogy(p, p / q) + torch.special.xlogy(1 - p, (1 - p) / (1 - q))


def _gaussian_information(
    mu: Tensor, p: Tensor, group_mean: Callable[[Tensor], Tensor], grid_size: int
) -> Tensor:
    r"""`batch x P` plug-in :math:`I(x^*; y)` for :math:`y = \mu + N(0, 1)`.

    ``mu`` is `batch x M x P` (in units of the noise SD); the conditional
    densities are mixtures over the draws of each optimum, integrated by the
    trapezoid rule on a per-run grid of ``grid_size`` points.
    """
    out = torch.zeros(*mu.shape[:-2], mu.shape[-1], dtype=D)
    frac = torch.linspace(0, 1, grid_size, dtype=D)
    for j in range(mu.shape[-1]):  # batch x M x Gr densities, one duel at a time
        m = mu[..., j]  # batch x M
        lo, hi = m.min(-1).values - 6.0, m.max(-1).values + 6.0
        z = lo.unsqueeze(-1) + (hi - lo).unsqueeze(-1) * frac  # batch x Gr
        dens = torch.sub(z.unsqueeze(-2), m.unsqueeze(-1)).square_().mul_(-0.5).exp_()
        cond = group_mean(dens) / math.sqrt(2 * math.pi)  # batch x K x Gr
        marg = (p.unsqueeze(-1) * cond).sum(-2, keepdim=True)  # batch x 1 x Gr
        terms = p.unsqueeze(-1) * torch.special.xlogy(cond, cond / marg.clamp(min=1e-300))
        out[..., j] = torch.trapezoid(terms.sum(-2), z, dim=-1)
    return out


def information_ratio(
    posterior: LinearPosterior,
    actions: Tensor,
    feedback: DuelingFeedback | str,
    *,
    num_samples: int = 1024,
    num_pairs: int = 16,
    grid_size: int = 65,
    generator: torch.Generator | None = None,
) -> InformationRatio:
    r"""Estimate DPS's information ratio from posterior weight samples.

    Args:
        posterior: `batch_shape x d` weight posterior.
        actions: `batch_shape x K x d` action sets.
        feedback: The feedback model of the duel.
        num_samples: Weight draws ``M``.
        num_pairs: Duels ``P`` (``2 P <= M``) to average the information over.
        grid_size: Grid points for the gaussian-feedback integral.
        generator: Random number generator.

    Returns:
        The estimates.
    """
    fb = DuelingFeedback.parse(feedback)
    M, P = num_samples, num_pairs
    if not (isinstance(M, int) and isinstance(P, int) and P >= 1 and 2 * P <= M):
        raise InputDataError(f"need 1 <= num_pairs and 2 num_pairs <= num_samples, got {P}, {M}")
    batch = posterior.batch_shape
    A = actions.to(D).expand(*batch, *actions.shape[-2:])
    if A.shape[-1] != posterior.num_features:
        raise InputDataError(
            f"actions must be `... x K x {posterior.num_features}`, got {tuple(actions.shape)}"
        )
    r = posterior.sample(M, generator=generator).movedim(0, -2)  # batch x M x d
    u = r @ A.transpose(-1, -2)  # batch x M x K
    star = u.argmax(-1)  # batch x M
    n = torch.nn.functional.one_hot(star, A.shape[-2]).to(D).sum(-2)  # batch x K
    p = n / M
    regret = u.max(-1).values.mean(-1) - (p * u.mean(-2)).sum(-1)  # batch
    # duels (a, b), a ~ p and b ~ p restricted to b != a (Gumbel-max); the weight
    # 1 - p_a makes the mean over duels the sum over a != b of p_a p_b (a = b is
    # uninformative), so rare disagreements are not missed
    first = star[..., :P]  # batch x P
    p_first = p.gather(-1, first)  # batch x P
    logp = torch.log(p).unsqueeze(-2).expand(*batch, P, p.shape[-1])
    logp = logp.scatter(-1, first.unsqueeze(-1), -math.inf)  # batch x P x K
    uni = torch.rand(logp.shape, generator=generator, dtype=D).clamp(min=1e-300)
    second = (logp - torch.log(-torch.log(uni))).argmax(-1)  # batch x P
    pick = lambda idx: A.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, A.shape[-1]))  # noqa: E731
    mu = r @ (pick(first) - pick(second)).transpose(-1, -2)  # batch x M x P
    K = A.shape[-2]

    def group_mean(vals: Tensor) -> Tensor:  # batch x M x C -> batch x K x C
        idx = star.unsqueeze(-1).expand(vals.shape)
        total = torch.zeros(*batch, K, vals.shape[-1], dtype=D).scatter_add_(-2, idx, vals)
        return total / n.clamp(min=1).unsqueeze(-1)

    mean_k = group_mean(mu)  # batch x K x P: E[y | x* = k] (gaussian)
    if fb.kind == "gaussian":
        var_terms = (p.unsqueeze(-1) * (mean_k - mu.mean(-2, keepdim=True)) ** 2).sum(-2)
        info = _gaussian_information(mu / fb.param, p, group_mean, grid_size)
    else:
        q = fb.prob_first(mu)  # batch x M x P
        q_k = group_mean(q).clamp(1e-300, 1 - 1e-16)  # batch x K x P
        q_bar = q.mean(-2, keepdim=True).clamp(1e-300, 1 - 1e-16)  # batch x 1 x P
        info = (p.unsqueeze(-1) * _kl_bernoulli(q_k, q_bar)).sum(-2)
        var_terms = (p.unsqueeze(-1) * (q_k - q_bar) ** 2).sum(-2)
    pair_w = 1.0 - p_first  # batch x P
    info = (pair_w * info.clamp(min=0)).mean(-1)
    var = (pair_w * var_terms).mean(-1)
    inf = torch.full_like(regret, math.inf)
    zero = regret <= 1e-12 * (1.0 + u.abs().amax((-1, -2)))
    ratio = torch.where(zero, 0.0, torch.where(info > 0, regret**2 / info, inf))
    vratio = torch.where(zero, 0.0, torch.where(var > 0, regret**2 / var, inf))
    return InformationRatio(ratio, regret.clamp(min=0), info, vratio)


@dataclass(frozen=True)
class BanditStudy:
    """Outputs of :func:`run_bandit_study`.

    Attributes:
        results: Tidy per run × iteration table of every method.
        information: Tidy table (``run``, ``iteration``, ``information_ratio``,
            ``variance_ratio``, ``expected_regret``, ``information``) for DPS.
        summary: Final cumulative regret per method (mean, sd, se).
        paths: Files written, by name.
    """

    results: pd.DataFrame
    information: pd.DataFrame
    summary: pd.DataFrame
    paths: dict[str, Path]


def run_bandit_study(
    credit: str = "logistic",
    noise: str = "logistic:1",
    runs: int = 100,
    iterations: int = 200,
    out_dir: str | Path = "dps-bandit",
    *,
    methods: Sequence[str] = BANDIT_METHODS,
    num_actions: int = 100,
    dim: int = 3,
    action_set: str = "sphere",
    utility_var: float | None = None,
    info_every: int = 25,
    info_samples: int = 1024,
    seed: int = 0,
    generator: torch.Generator | None = None,
) -> BanditStudy:
    r"""Compare DPS with Sparring, Self-Sparring and random duels.

    All methods see the same ``runs`` instances (``DuelingBandit.random``, one
    per run from its own seed) and the same per-run generators, so run ``r``
    does not depend on ``runs``; DPS's prior is the distribution of the true
    weights.

    Args:
        credit: DPS credit model.
        noise: Feedback spec (``'logistic:1'``, ``'probit:1'``, ``'gaussian:1'``).
        runs: Number of runs.
        iterations: Duels per run.
        out_dir: Output folder (created).
        methods: Methods to run.
        num_actions: Actions per set.
        dim: Action dimension ``d``.
        action_set: ``'sphere'`` or ``'box'``.
        utility_var: Variance :math:`v` of the true weights :math:`N(0, v I)`
            and of the DPS prior (default ``1 / dim``, so :math:`E|r|^2 = 1`).
        info_every: Estimate DPS's information ratio every this many
            iterations (0: never).
        info_samples: Weight draws per estimate.
        seed: Seed used when ``generator`` is None.
        generator: Random number generator (instances, runs, estimates).

    Returns:
        The tables and the paths written.
    """
    for m in methods:
        if m not in BANDIT_METHODS:
            raise InputDataError(f"unknown method {m!r}; expected one of {BANDIT_METHODS}")
    if not isinstance(info_every, int) or info_every < 0:
        raise InputDataError(f"info_every must be an int >= 0, got {info_every!r}")
    runs = check_count(runs, "runs")
    g = torch.Generator().manual_seed(seed) if generator is None else generator
    v = 1.0 / dim if utility_var is None else utility_var
    # run r's instance and answers come from seeds r of two streams, so that run r
    # is the same whatever the number of runs (the information-ratio estimates,
    # one batched draw, are not)
    streams = torch.randint(0, 2**62, (2,), generator=g).tolist()
    instance_seeds, run_seeds = (
        torch.randint(0, 2**62, (runs,), generator=torch.Generator().manual_seed(s)).tolist()
        for s in streams
    )
    problem = DuelingBandit.random(
        runs,
        utility_var=v,
        num_actions=num_actions,
        dim=dim,
        action_set=action_set,
        feedback=noise,
        generator=RunGenerators.from_seeds(instance_seeds),
    )
    frames, info_rows = [], []
    for m in methods:
        gens = [torch.Generator().manual_seed(int(s)) for s in run_seeds]
        res = run_dueling_bandit(
            problem,
            m,
            credit=credit,
            iterations=iterations,
            prior_var=v,
            generator=gens,
        )
        frames.append(res.to_frame())
        if m == "dps" and info_every > 0:
            for t in range(1, iterations + 1, info_every):
                est = information_ratio(
                    res.posterior(t),
                    problem.actions,
                    problem.feedback,
                    num_samples=info_samples,
                    generator=g,
                )
                info_rows.append(
                    pd.DataFrame(
                        {
                            "run": np.arange(runs),
                            "iteration": t,
                            "information_ratio": est.ratio.numpy(),
                            "variance_ratio": est.variance_ratio.numpy(),
                            "expected_regret": est.regret.numpy(),
                            "information": est.information.numpy(),
                        }
                    )
                )
    results = pd.concat(frames, ignore_index=True)
    information = pd.concat(info_rows, ignore_index=True) if info_rows else pd.DataFrame()
    final = results[results["iteration"] == iterations]
    summary = final.groupby("method", sort=False)["cumulative_regret"].agg(["mean", "std", "count"])
    summary["se"] = summary["std"] / np.sqrt(summary["count"])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"results": out / "results.csv", "summary": out / "summary.txt"}
    results.to_csv(paths["results"], index=False)
    paths["cumulative_regret"] = _plot_regret(results, out / "cumulative_regret.png", credit)
    if len(information):
        information.to_csv(out / "information_ratio.csv", index=False)
        paths["information"] = out / "information_ratio.csv"
        paths["information_plot"] = _plot_information(
            information, out / "information_ratio.png", dim
        )
    paths["summary"].write_text(
        _summary_text(summary, information, credit, noise, runs, iterations, num_actions, dim)
    )
    return BanditStudy(results, information, summary, paths)


def _plot_regret(results: pd.DataFrame, path: Path, credit: str) -> Path:
    fig = Figure(figsize=(6, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for method, df in results.groupby("method", sort=False):
        stats = df.groupby("iteration")["cumulative_regret"].agg(["mean", "std"])
        label = f"DPS ({credit})" if method == "dps" else str(method)
        ax.plot(stats.index, stats["mean"], label=label)
        ax.fill_between(
            stats.index,
            stats["mean"] - stats["std"],
            stats["mean"] + stats["std"],
            alpha=0.2,
        )
    ax.set_xlabel("iteration")
    ax.set_ylabel("cumulative regret (mean ± SD)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def _plot_information(info: pd.DataFrame, path: Path, dim: int) -> Path:
    fig = Figure(figsize=(6, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    stats = info.groupby("iteration")[["information_ratio", "variance_ratio"]]
    med, hi = stats.median(), stats.quantile(0.9)
    ax.plot(med.index, med["information_ratio"], label="Γ median")
    ax.plot(hi.index, hi["information_ratio"], "--", label="Γ 90th percentile")
    ax.plot(med.index, med["variance_ratio"], label="Δ²/v median")
    ax.axhline(dim, color="k", lw=0.8, label=f"d = {dim}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("estimated information ratio")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def _summary_text(
    summary: pd.DataFrame,
    info: pd.DataFrame,
    credit: str,
    noise: str,
    runs: int,
    iterations: int,
    num_actions: int,
    dim: int,
) -> str:
    lines = [
        f"Linear dueling bandit: {runs} runs x {iterations} iterations, "
        f"K = {num_actions} actions in d = {dim}, feedback {noise}, "
        f"DPS credit {credit}",
        "Cumulative regret at the last iteration (mean, SD, SE over runs):",
    ]
    for method, row in summary.iterrows():
        lines.append(f"  {method:14s} {row['mean']:9.2f} {row['std']:9.2f} {row['se']:8.2f}")
    if len(info):
        finite = info["information_ratio"][np.isfinite(info["information_ratio"])]
        lines += [
            f"DPS information ratio over {len(info)} (run, iteration) estimates:",
            f"  median {finite.median():.3f}, "
            f"99th percentile {finite.quantile(0.99):.3f}, "
            f"max {info['information_ratio'].max():.3f}; fraction below d = {dim}: "
            f"{(info['information_ratio'] < dim).mean():.3f}",
            f"  variance-based ratio: median {info['variance_ratio'].median():.3f}, "
            f"max {info['variance_ratio'].max():.3f}",
            "Reference (thesis, no public numbers): DPS competitive with the "
            "baselines; all estimated information ratios well below d.",
        ]
    return "\n".join(lines) + "\n"
