r"""Studies of ties and ordinal labels: does modelling every answer find better actions?

Simulated people answer "which do you prefer?" for the new action against the
previous one (``n = 1, b = 1``) with deterministic answers, except that they
are indifferent (a tie) when the normalized utilities differ by at most a band.
``study ties`` compares **ties dropped** (today's strict model: a tie gets
weight 0) with **ties modelled** (the ordered-probit / Rao-Kupper likelihood of
:mod:`prefopt.models.ordinal`, its band chosen per run every
:data:`REFIT_EVERY` trials by the Laplace evidence over :data:`BAND_GRID`).
``study ordinal``: the person also rates every executed action on a 5-level
scale (thresholds at normalized utilities 0.2, 0.4, 0.6, 0.8, label noise
0.05); **labels ignored** against **labels used** (a preset scale:
thresholds at the prior quantiles of the latent utility).

Two problems, each in lockstep over its runs (one batched
:class:`~prefopt.models.AnswerGP` per trial):

- ``cospar-2d``: the CoSpar 2-D functions on their 30 x 30 grid (run ``r``:
  function ``r``), preset :data:`~prefopt.models.presets.COSPAR_2D`, prefopt's
  CoSpar (``n = 1, b = 1``): the next action maximizes one posterior draw over the grid.
- ``linecospar-h6``: negated Hartmann 6 on :math:`[0, 1]^6`, preset
  :data:`~prefopt.models.presets.LINECOSPAR`, prefopt's LineCoSpar
  (``n = 1, b = 1``, line step 0.1, no coactive feedback): the draw is over the
  visited actions and a random line through the posterior-mean incumbent.

The loop itself is :mod:`prefopt.experiments.answer_loop`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd
import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.experiments.answer_loop import (
    BAND_GRID,
    LABEL_NOISE,
    LABEL_THRESHOLDS,
    REFIT_EVERY,
    run_method,
    study_problems,
)
from prefopt.experiments.results import plot_learning_curves
from prefopt.simulation import SimulatedUser

if TYPE_CHECKING:
    from prefopt.experiments.studies import StudyResult

__all__ = [
    "BAND_GRID",
    "DEFAULT_BANDS",
    "REFIT_EVERY",
    "ordinal_study",
    "run_answer_study",
    "ties_study",
]

Progress = Callable[[int, int], None]

DEFAULT_BANDS = (0.02, 0.05, 0.1, 0.2)
"""Indifference bands of the simulated people, in normalized utility."""
REPORT_TRIALS = (10, 25, 50, 150)


def _frame(values: Tensor, normalized: Tensor, **columns: object) -> pd.DataFrame:
    R, T = values.shape
    frame = pd.DataFrame(
        {
            "run": torch.arange(R).repeat_interleave(T).numpy(),
            "trial": torch.arange(1, T + 1).repeat(R).numpy(),
            "value": values.reshape(-1).numpy(),
            "normalized_value": normalized.reshape(-1).numpy(),
        }
    )
    for i, (k, v) in enumerate(columns.items()):
        frame.insert(i, k, v)
    return frame


def _summary(frame: pd.DataFrame, trials: int, title: str, baseline: str) -> str:
    """Mean ± SE at the report trials per curve; the paired difference to ``baseline``."""
    marks = sorted({t for t in REPORT_TRIALS if t <= trials} | {trials})
    lines = [title, ""]
    keys = ["problem", "band"]
    for (prob, band), part in frame.groupby(keys, sort=False):
        lines.append(f"{prob}, indifference band {band:g}:" if band > 0 else f"{prob}:")
        wide = part[part.trial.isin(marks)].pivot_table(
            index=["run", "trial"], columns="method", values="normalized_value"
        )
        for method in part.method.unique():
            stats = wide[method].groupby("trial").agg(["mean", "sem"])
            cells = "  ".join(
                f"t{t}: {r['mean']:.3f} ± {r['sem']:.3f}" for t, r in stats.iterrows()
            )
            lines.append(f"  {method:15s} {cells}")
        for method in part.method.unique():
            if method == baseline:
                continue
            diff = (wide[method] - wide[baseline]).groupby("trial").agg(["mean", "sem"])
            verdicts = []
            for t, r in diff.iterrows():
                word = "neutral"
                if r["mean"] > 2 * r["sem"]:
                    word = "helps"
                elif r["mean"] < -2 * r["sem"]:
                    word = "hurts"
                verdicts.append(f"t{t}: {r['mean']:+.3f} ± {r['sem']:.3f} ({word})")
            lines.append(f"  {method} - {baseline}: " + "  ".join(verdicts))
        lines.append("")
    lines.append("(mean ± standard error over runs; helps/hurts: paired difference beyond 2 SE)")
    return "\n".join(lines)


def run_answer_study(
    name: str,
    runs: int = 100,
    *,
    trials: int = 150,
    bands: tuple[float, ...] = DEFAULT_BANDS,
    problems: tuple[str, ...] = ("cospar-2d", "linecospar-h6"),
    seed: int = 0,
    out: Path | None = None,
    progress: Progress | None = None,
) -> pd.DataFrame:
    """Run ``"ties"`` or ``"ordinal"``; write ``results.csv``, plots and ``summary.txt``.

    Args:
        name: ``"ties"`` (ties dropped / modelled, one block per band) or
            ``"ordinal"`` (labels ignored / used).
        runs: Runs per method (at most 100: one CoSpar function each).
        trials: Trials per run.
        bands: Indifference bands (normalized utility) of ``"ties"``.
        problems: Any of ``"cospar-2d"``, ``"linecospar-h6"``.
        seed: Seed; every method of a block sees the same first actions.
        out: Output folder (None: write nothing).
        progress: ``callback(done, total)`` over the method runs.

    Returns:
        The tidy table (``problem, band, method, run, trial, value, normalized_value``).

    Raises:
        InputDataError: On an unknown study or problem, no problem, runs outside
            [1, 100] or trials not a positive int.
    """
    if name not in ("ties", "ordinal"):
        raise InputDataError(f"answer study must be 'ties' or 'ordinal', got {name!r}")
    if not 1 <= runs <= 100:
        raise InputDataError(f"runs must be in [1, 100] (one CoSpar function each), got {runs}")
    if not isinstance(trials, int) or isinstance(trials, bool) or trials < 1:
        raise InputDataError(f"trials must be a positive int, got {trials!r}")
    if not problems:
        raise InputDataError("problems must name at least one problem, got none")
    available = study_problems(runs)
    unknown = [p for p in problems if p not in available]
    if unknown:
        raise InputDataError(f"unknown problem {unknown[0]!r}; expected {sorted(available)}")
    if name == "ties":
        if not bands or any(not 0 < b < 1 for b in bands):
            raise InputDataError(f"bands must lie in (0, 1) (normalized utility), got {bands}")
        blocks = [
            (p, b, SimulatedUser(lambda v: v, link="deterministic", band=b))
            for p in problems
            for b in bands
        ]
        methods = (("ties dropped", False, False), ("ties modelled", True, False))
    else:
        user = SimulatedUser(
            lambda v: v,
            link="deterministic",
            label_thresholds=LABEL_THRESHOLDS,
            label_noise=LABEL_NOISE,
        )
        blocks = [(p, 0.0, user) for p in problems]
        methods = (("labels ignored", False, False), ("labels used", False, True))
    frames, done, total = [], 0, len(blocks) * len(methods)
    for prob, band, user in blocks:
        for method, ties, labels in methods:
            values, normalized = run_method(
                available[prob],
                user,
                runs=runs,
                trials=trials,
                model_ties=ties,
                use_labels=labels,
                seed=seed,
            )
            frames.append(_frame(values, normalized, problem=prob, band=band, method=method))
            done += 1
            if progress is not None:
                progress(done, total)
    frame = pd.concat(frames, ignore_index=True)
    baseline = methods[0][0]
    summary = _summary(
        frame, trials, f"study {name} ({runs} runs, {trials} trials, seed {seed})", baseline
    )
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        columns = ["method", "run", "trial", "value", "normalized_value", "problem", "band"]
        frame[columns].to_csv(out / "results.csv", index=False)
        (out / "summary.txt").write_text(summary + "\n")
        for prob in problems:
            part = frame[frame.problem == prob].copy()
            part["curve"] = part.method + (
                ", band " + part.band.map("{:g}".format) if name == "ties" else ""
            )
            plot_learning_curves(
                part,
                out / f"learning_curves_{prob}.png",
                hue="curve",
                ylim=(0.0, 1.0),
                title=f"{name}: {prob} ({runs} runs)",
            )
    frame.attrs["summary"] = summary
    return frame


def _study(
    name: str, runs: int, trials: int, seed: int, out: Path | None, progress: Progress | None
) -> StudyResult:
    from prefopt.experiments.studies import StudyResult

    frame = run_answer_study(name, runs, trials=trials, seed=seed, out=out, progress=progress)
    files: list[Path] = []
    if out is not None:
        files = sorted(Path(out).iterdir())
    return StudyResult(frame, frame.attrs["summary"], files)


def ties_study(
    runs: int = 100,
    *,
    trials: int = 150,
    seed: int = 0,
    out: Path | None = None,
    progress: Progress | None = None,
) -> StudyResult:
    """``prefopt study ties``: ties dropped vs modelled over :data:`DEFAULT_BANDS`."""
    return _study("ties", runs, trials, seed, out, progress)


def ordinal_study(
    runs: int = 100,
    *,
    trials: int = 150,
    seed: int = 0,
    out: Path | None = None,
    progress: Progress | None = None,
) -> StudyResult:
    """``prefopt study ordinal``: labels ignored vs used."""
    return _study("ordinal", runs, trials, seed, out, progress)
