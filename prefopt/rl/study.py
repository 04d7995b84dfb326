r"""Named RL studies: DPS and its baselines, with the reference code's numbers beside.

:func:`run_rl_study` runs `runs` batched runs (run ``r`` seeded with
``seed + r``) and writes to ``out_dir``:

- ``results.csv``: tidy, one row per run and iteration (columns of
  :meth:`~prefopt.rl.trace.RLTrace.to_frame`: ``run``, ``iteration``,
  ``trajectories``, ``return``, ``expected_return``, ``regret``,
  ``cumulative_regret``);
- ``results.png``: mean return and cumulative regret (± one standard error);
- ``summary.txt``: mean return over iterations 1-20, 21-50, 51-100, 101-200 and
  the cumulative regret over all trajectories, beside the reference numbers of
  docs/algorithms.md §5.5 where they exist (RiverSwim), with ``z``: the difference in
  units of its standard error (see :func:`summarize`).

The reference cells are means of only 20 runs (10 for GP preference), so they
carry sampling error of their own. Rerun unchanged (``np.random.seed(s)``), the
reference code's BLR / slope-1000 cell gives, over seeds 0-99, 20-run block
means of 9.18-9.42 (return over iterations 101-200) and 590-639 (regret) around
9.26 ± 0.03 and 611 ± 13 (table: 9.32, 591); its logistic / slope-1 cell gives,
over seeds 0-59, blocks of 9.52-9.60 and 326-437 around 9.57 ± 0.05 and
377 ± 17 (table: 9.54, 411).

PSRL rolls out one trajectory per iteration, so it runs ``2 * iterations``
iterations (the same number of trajectories as DPS).
"""

from __future__ import annotations

import time
from pathlib import Path

import pandas as pd
import torch

from prefopt.exceptions import InputDataError
from prefopt.random import RunGenerators
from prefopt.rl.baselines import run_epmc, run_psrl
from prefopt.rl.credit import CreditModel, make_credit
from prefopt.rl.dps import run_dps
from prefopt.rl.envs import ENVIRONMENTS, TabularMDP, make_env
from prefopt.rl.feedback import parse_noise
from prefopt.rl.trace import RLTrace

__all__ = [
    "METHODS",
    "REFERENCE_DPS_RIVERSWIM",
    "REFERENCE_PSRL_RIVERSWIM",
    "REFERENCE_RUNS",
    "STUDIES",
    "run_rl_study",
    "summarize",
]

METHODS = ("dps", "epmc", "psrl")

# docs/algorithms.md §5.5: (return 1-20, 21-50, 51-100, 101-200, cumulative regret / 400)
REFERENCE_DPS_RIVERSWIM: dict[tuple[str, str], tuple[float, float, float, float, float]] = {
    ("blr", "logistic:1000"): (1.83, 7.26, 8.94, 9.32, 591),
    ("blr", "logistic:1"): (1.96, 7.40, 8.71, 9.14, 635),
    ("blr", "logistic:0.5"): (1.91, 6.97, 8.53, 8.99, 713),
    ("blr", "logistic:0.1"): (1.60, 3.94, 6.10, 6.96, 1554),
    ("blr", "linear:0.01"): (1.54, 2.63, 3.42, 3.69, 2559),
    ("logistic", "logistic:1000"): (0.75, 5.14, 8.59, 9.21, 816),
    ("logistic", "logistic:1"): (2.08, 8.61, 9.39, 9.54, 411),
    ("logistic", "logistic:0.5"): (2.19, 8.67, 9.32, 9.52, 413),
    ("logistic", "logistic:0.1"): (1.16, 3.29, 6.28, 8.50, 1286),
    ("logistic", "linear:0.01"): (0.84, 2.32, 3.73, 4.41, 2428),
    ("gpr", "logistic:1000"): (2.66, 7.66, 8.71, 8.91, 638),
    ("gpr", "logistic:1"): (2.78, 7.09, 7.60, 8.07, 946),
    ("gpr", "logistic:0.5"): (2.59, 6.54, 7.10, 7.64, 1124),
    ("gpr", "logistic:0.1"): (1.34, 3.04, 4.37, 5.84, 2016),
    ("gpr", "linear:0.01"): (1.29, 2.01, 3.10, 3.23, 2729),
    ("gp-preference", "logistic:1000"): (0.23, 2.87, 6.78, 8.04, 1390),
    ("gp-preference", "logistic:1"): (1.40, 7.93, 9.24, 9.55, 492),
    ("gp-preference", "logistic:0.5"): (1.27, 7.95, 8.95, 9.42, 549),
    ("gp-preference", "logistic:0.1"): (1.23, 4.79, 5.47, 6.96, 1582),
    ("gp-preference", "linear:0.01"): (1.10, 2.54, 3.02, 3.92, 2576),
}
# PSRL, numeric rewards: return over trajectories 1-40, 41-100, 201-400; regret / 400
REFERENCE_PSRL_RIVERSWIM = (6.55, 9.71, 9.64, 126.0)
# runs behind each reference cell (docs/algorithms.md §5.5)
REFERENCE_RUNS = {"blr": 20, "logistic": 20, "gpr": 20, "gp-preference": 10, "psrl": 20}

DPS_BINS = ((1, 20), (21, 50), (51, 100), (101, 200))
PSRL_BINS = ((1, 40), (41, 100), (201, 400))

STUDIES: dict[str, dict[str, str]] = {
    f"{method}-{env}": {"method": method, "env": env} for method in METHODS for env in ENVIRONMENTS
}
"""CLI names (``dps-riverswim``, ``psrl-mountain-car``, ...) -> study kwargs."""


def _make_envs(env: str, runs: int, seed: int, horizon: int | None) -> TabularMDP:
    if env not in ENVIRONMENTS:
        raise InputDataError(f"unknown environment {env!r}; expected one of {ENVIRONMENTS}")
    if env != "random-mdp":
        # Mountain Car's tabular model is one fixed Monte Carlo estimate
        return make_env(env, horizon=horizon, generator=torch.Generator().manual_seed(0))
    mdps = [
        make_env(
            env,
            horizon=horizon,
            generator=torch.Generator().manual_seed(10**6 + seed + r),
        )
        for r in range(runs)
    ]
    return TabularMDP(
        torch.stack([m.transitions for m in mdps]),
        torch.stack([m.rewards for m in mdps]),
        torch.stack([m.initial for m in mdps]),
        mdps[0].horizon,
        env,
    )


def run_rl_study(
    env: str = "riverswim",
    credit: str | CreditModel = "blr",
    noise: str = "logistic:1",
    runs: int = 20,
    iterations: int = 200,
    out_dir: str | Path | None = None,
    seed: int = 0,
    method: str = "dps",
    *,
    horizon: int | None = None,
    epmc_alpha: float = 0.1,
    epmc_eta: float = 0.1,
) -> pd.DataFrame:
    """Run a batched RL study and write its results, plot and summary.

    Args:
        env: ``'riverswim'``, ``'random-mdp'`` (one random MDP per run) or
            ``'mountain-car'``.
        credit: DPS credit model (``'blr'``, ``'logistic'``, ``'gpr'``,
            ``'gp-preference'`` or a :class:`CreditModel`); ignored by EPMC and
            PSRL.
        noise: Simulated user, e.g. ``'logistic:1'``, ``'linear:0.01'``,
            ``'deterministic'``; ignored by PSRL.
        runs: Number of runs (batched; run ``r`` uses seed ``seed + r``).
        iterations: Iterations of two trajectories (PSRL runs twice as many
            single-trajectory iterations).
        out_dir: Output folder (created); ``None`` writes nothing.
        seed: Seed of run 0.
        method: ``'dps'``, ``'epmc'`` or ``'psrl'``.
        horizon: Override of the environment's horizon.
        epmc_alpha: EPMC learning rate.
        epmc_eta: EPMC EXP3 rate.

    Returns:
        The tidy results table.

    Raises:
        InputDataError: On unknown names or bad sizes.
    """
    if method not in METHODS:
        raise InputDataError(f"unknown method {method!r}; expected one of {METHODS}")
    if not isinstance(runs, int) or runs < 1:
        raise InputDataError(f"runs must be a positive int, got {runs!r}")
    model = make_credit(credit)
    user = parse_noise(noise)
    mdp = _make_envs(env, runs, seed, horizon)
    gens = RunGenerators.from_seeds([seed + r for r in range(runs)]).generators
    start = time.perf_counter()
    trace: RLTrace
    if method == "dps":
        trace = run_dps(
            mdp,
            credit=model,
            noise=user,
            iterations=iterations,
            runs=runs,
            generator=gens,
        )
    elif method == "epmc":
        trace = run_epmc(
            mdp,
            noise=user,
            iterations=iterations,
            runs=runs,
            alpha=epmc_alpha,
            eta=epmc_eta,
            generator=gens,
        )
    else:
        trace = run_psrl(mdp, iterations=2 * iterations, runs=runs, generator=gens)
    seconds = time.perf_counter() - start
    frame = trace.to_frame()
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        frame.to_csv(out / "results.csv", index=False)
        cname = model.name if method == "dps" else "-"
        if method == "dps" and model.cov_scale != 1.0:
            cname += f" (cov_scale {model.cov_scale:g})"
        if method == "dps" and model.curvature_scale != 1.0:
            cname += f" (curvature_scale {model.curvature_scale:g})"
        nname = str(user) if method != "psrl" else "-"
        _plot(
            frame,
            float(trace.optimal.mean()),
            f"{env}: {method} credit={cname} noise={nname}",
            out / "results.png",
        )
        header = (
            f"study: method={method} env={env} credit={cname} noise={nname} "
            f"runs={runs} iterations={iterations} seed={seed} horizon={mdp.horizon}\n"
            f"wall time: {seconds:.1f} s ({seconds / runs:.2f} s per run, batched)\n"
            f"optimal expected return: {float(trace.optimal.mean()):.3f}\n"
        )
        ref = _reference(env, method, model.name, str(user))
        n_ref = REFERENCE_RUNS.get("psrl" if method == "psrl" else model.name, 20)
        (out / "summary.txt").write_text(
            header + summarize(frame, method, ref, reference_runs=n_ref)
        )
    return frame


def _reference(env: str, method: str, credit: str, noise: str) -> tuple[float, ...] | None:
    if env != "riverswim":
        return None
    if method == "psrl":
        return REFERENCE_PSRL_RIVERSWIM
    if method == "dps":
        return REFERENCE_DPS_RIVERSWIM.get((credit, noise))
    return None


def summarize(
    frame: pd.DataFrame,
    method: str = "dps",
    reference: tuple[float, ...] | None = None,
    *,
    reference_runs: int = 20,
) -> str:
    r"""Binned mean returns and total regret (mean ± standard error over runs).

    Beside each reference number, ``z`` is the difference divided by its
    standard error :math:`\sqrt{s^2/n + s^2/n_\text{ref}}`, with :math:`s` the
    per-run standard deviation measured here (an estimate of the reference's, as
    only its means are known) and :math:`n, n_\text{ref}` the numbers of runs;
    :math:`|z| < 2` is within sampling error.

    Args:
        frame: A table from :func:`run_rl_study`.
        method: ``'psrl'`` bins by trajectories 1-40, 41-100, 201-400; the others
            by iterations 1-20, 21-50, 51-100, 101-200.
        reference: The reference numbers in the same order (bins, then regret).
        reference_runs: Number of runs behind each reference number.

    Returns:
        A plain-text table.

    Raises:
        InputDataError: If ``reference_runs`` is not a positive int.
    """
    if isinstance(reference_runs, bool) or not (
        isinstance(reference_runs, int) and reference_runs >= 1
    ):
        raise InputDataError(f"reference_runs must be a positive int, got {reference_runs!r}")
    key, bins, unit = (
        ("trajectories", PSRL_BINS, "trajectories")
        if method == "psrl"
        else ("iteration", DPS_BINS, "iterations")
    )
    ref = list(reference) if reference is not None else []
    n_traj = int(frame["trajectories"].max())
    full = bins[-1][1] == int(frame[key].max())
    lines = [f"{'quantity':<40} {'measured':>16} {'reference':>10} {'z':>6}"]
    for i, (lo, hi) in enumerate(bins):
        part = frame[(frame[key] >= lo) & (frame[key] <= hi)]
        if part.empty or int(part[key].max()) < hi:
            continue
        per_run = part.groupby("run")["return"].mean()
        r = ref[i] if i < len(ref) - 1 else None
        lines.append(_row(f"return, {unit} {lo}-{hi}", per_run, r, reference_runs))
    total = frame.groupby("run")["regret"].sum()
    r = ref[-1] if ref and full else None
    lines.append(_row(f"cumulative regret ({n_traj} trajectories)", total, r, reference_runs))
    if ref:
        lines.append(
            f"(reference: {reference_runs} runs of the reference code; z = "
            "(measured - reference) / its standard error, taking the reference's "
            "per-run spread equal to the one measured here; |z| < 2: within "
            "sampling error)"
        )
    return "\n".join(lines) + "\n"


def _row(name: str, per_run: pd.Series, reference: float | None, reference_runs: int) -> str:
    n = len(per_run)
    mean = float(per_run.mean())
    sem = float(per_run.sem()) if n > 1 else float("nan")
    rs, zs = f"{'-':>10}", f"{'-':>6}"
    if reference is not None:
        rs = f"{reference:10.2f}"
        sd = float(per_run.std()) if n > 1 else float("nan")
        se = sd * (1.0 / n + 1.0 / reference_runs) ** 0.5
        if se > 0:  # False for nan
            zs = f"{(mean - reference) / se:6.1f}"
    return f"{name:<40} {mean:9.2f} ± {sem:4.2f} {rs} {zs}"


def _plot(frame: pd.DataFrame, optimal: float, title: str, path: Path) -> None:
    # a figure of its own on the Agg canvas: no pyplot state, and the caller's
    # matplotlib backend (e.g. a notebook's inline one) is left alone
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    g = frame.groupby("iteration")
    fig = Figure(figsize=(10, 3.6))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    for ax, col, lab in (
        (axes[0], "return", "return (mean of the iteration's trajectories)"),
        (axes[1], "cumulative_regret", "cumulative regret"),
    ):
        mean, sem = g[col].mean(), g[col].sem().fillna(0.0)
        ax.plot(mean.index, mean.values)
        ax.fill_between(mean.index, (mean - sem).values, (mean + sem).values, alpha=0.3)
        ax.set_xlabel("iteration")
        ax.set_ylabel(lab)
    axes[0].axhline(optimal, color="k", ls="--", lw=1, label="optimal")
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
