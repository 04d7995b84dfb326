r"""Named studies reproducing the published CoSpar and LineCoSpar experiments.

Each study runs its runs in lockstep (one batched model), writes
``results.csv`` (one row per run x trial), a PNG plot and ``summary.txt`` that
puts the measured means beside the reference numbers, and returns the tidy
table. ``t`` counts objective evaluations (trials), 1-based.

- ``cospar-2d``: the 100 CoSpar 2-D functions, six variants (``docs/algorithms.md``
  §2.3; reference means in ``cospar_2d_reference_results.npz``).
- ``compass-gait``: cost of transport over 24 step lengths, ``n = 2, b = 0``,
  150 trials (§2.3, §4).
- ``linecospar-hartmann``: LineCoSpar on Hartmann 3/6, ``n = 1, b = 1`` or
  ``n = 3, b = 0``, with or without coactive feedback (§3.3; reference: the
  independent re-implementation's table, 30 runs).
- ``exo-polynomials``: random separable polynomials over the exoskeleton box,
  ``n = 1, b = 1``, with and without coactive feedback (§3.3; no published
  numbers).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch
from torch import Tensor

from prefopt.data import check_count
from prefopt.exceptions import InputDataError
from prefopt.experiments.answer_studies import ordinal_study, ties_study
from prefopt.experiments.loop import BoxDomain, GridDomain, history_frame, run_preference_loop
from prefopt.experiments.results import (
    DEFAULT_TRIALS,
    compare_to_reference,
    cospar_2d_reference_table,
    plot_learning_curves,
)
from prefopt.models.presets import COSPAR_2D, COSPAR_COMPASS_GAIT, LINECOSPAR
from prefopt.simulation import (
    EXO_LOWER,
    EXO_STEPS,
    EXO_UPPER,
    CoSparGradientFeedback,
    GradientFeedback,
    RandomStepFeedback,
    SimulatedUser,
    compass_gait_objective,
    hartmann,
    load_cospar_2d_objectives,
    sample_exo_polynomials,
)

__all__ = ["STUDIES", "StudyResult", "run_study"]

Progress = Callable[[int, int], None]

REFERENCE_TRIALS = 150  # trials per run in the shipped CoSpar results

COSPAR_VARIANTS = {
    "n2_b0": (2, 0, False),
    "n3_b0": (3, 0, False),
    "n1_b1": (1, 1, False),
    "n2_b0_coactive": (2, 0, True),
    "n3_b0_coactive": (3, 0, True),
    "n1_b1_coactive": (1, 1, True),
}

# docs/algorithms.md §3.3, independent re-implementation over 30 runs: (mean, SD) by trial
_LINECOSPAR_TABLE = {
    "h3_n1_b1": ((0.374, 0.260), (0.633, 0.305), (0.679, 0.323), (0.788, 0.274), (0.879, 0.185)),
    "h3_n1_b1_coactive": (
        (0.578, 0.319),
        (0.810, 0.232),
        (0.838, 0.213),
        (0.871, 0.210),
        (0.959, 0.044),
    ),
    "h3_n3_b0": ((0.353, 0.244), (0.622, 0.287), (0.765, 0.216), (0.853, 0.204), (0.914, 0.146)),
    "h6_n1_b1": ((0.160, 0.157), (0.273, 0.201), (0.373, 0.244), (0.601, 0.247), (0.676, 0.217)),
    "h6_n1_b1_coactive": (
        (0.287, 0.235),
        (0.522, 0.299),
        (0.821, 0.173),
        (0.917, 0.130),
        (0.936, 0.125),
    ),
    "h6_n3_b0": ((0.148, 0.182), (0.216, 0.218), (0.388, 0.231), (0.617, 0.225), (0.720, 0.196)),
}
_LINECOSPAR_TRIALS = (10, 25, 50, 100, 150)
LINECOSPAR_REFERENCE = {
    k: {t: ms[0] for t, ms in zip(_LINECOSPAR_TRIALS, v)} for k, v in _LINECOSPAR_TABLE.items()
}
LINECOSPAR_REFERENCE_SD = {
    k: {t: ms[1] for t, ms in zip(_LINECOSPAR_TRIALS, v)} for k, v in _LINECOSPAR_TABLE.items()
}
LINECOSPAR_REFERENCE_RUNS = 30

DETERMINISTIC = SimulatedUser(lambda values: values, link="deterministic")


@dataclass
class StudyResult:
    """A finished study: the tidy table, what was written, the summary text."""

    frame: pd.DataFrame
    summary: str
    files: list[Path]


def _write(
    frame: pd.DataFrame, summary: str, out: Path | None, title: str, ylim: tuple | None = (0.4, 1.0)
) -> StudyResult:
    files: list[Path] = []
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        frame.to_csv(out / "results.csv", index=False)
        (out / "summary.txt").write_text(summary + "\n")
        plot = plot_learning_curves(frame, out / "learning_curve.png", title=title, ylim=ylim)
        files = [out / "results.csv", out / "summary.txt", plot]
    return StudyResult(frame, summary, files)


def _marks(trials: int, base: tuple[int, ...] = DEFAULT_TRIALS) -> list[int]:
    """The trials a summary reports: the reference trials up to ``trials``, and the last."""
    return sorted({t for t in base if t <= trials} | {trials})


def _table(cmp: pd.DataFrame, name: str) -> str:
    lines = [f"{name}:", "  trial   mean    sem   reference   difference"]
    for row in cmp.itertuples():
        ref = "      -" if pd.isna(row.reference) else f"{row.reference:8.3f}"
        diff = "      -" if pd.isna(row.difference) else f"{row.difference:+8.3f}"
        lines.append(f"  {row.trial:5d}  {row.mean:.3f}  {row.sem:.3f}   {ref}   {diff}")
    return "\n".join(lines)


def cospar_2d(
    variant: str = "n1_b1_coactive",
    runs: int = 100,
    *,
    trials: int = 150,
    seed: int = 0,
    reference_numerics: bool = False,
    out: Path | None = None,
    progress: Progress | None = None,
) -> StudyResult:
    """CoSpar on the 100 shipped 2-D functions; run ``r`` uses function ``r``.

    ``reference_numerics=True`` reproduces the reference code's silent MAP
    failure (:mod:`prefopt.experiments.reference_numerics`), which is what makes
    the shipped results lower late in a run; the default is the exact posterior.
    """
    variants = list(COSPAR_VARIANTS) if variant == "all" else [variant]
    unknown = [v for v in variants if v not in COSPAR_VARIANTS]
    if unknown:
        raise InputDataError(
            f"unknown cospar-2d variant {unknown[0]!r}; expected one of "
            f"{sorted(COSPAR_VARIANTS)} or 'all'"
        )
    if not 1 <= runs <= 100:
        raise InputDataError(f"cospar-2d has 100 functions: runs must be in [1, 100], got {runs}")
    objectives = load_cospar_2d_objectives()[torch.arange(runs)]
    marks = _marks(trials)
    ref_marks = [t for t in marks if t <= REFERENCE_TRIALS]
    # the reference over the same functions (run r used function r)
    reference = cospar_2d_reference_table(ref_marks, runs=runs)
    frames, parts = [], []
    for v in variants:
        n, b, coactive = COSPAR_VARIANTS[v]
        domain = GridDomain(
            objectives.points,
            objectives.values,
            coactive=CoSparGradientFeedback(objectives) if coactive else None,
        )
        gen = torch.Generator().manual_seed(seed)
        hist = run_preference_loop(
            domain,
            COSPAR_2D,
            DETERMINISTIC,
            num_trials=trials,
            num_samples=n,
            buffer_size=b,
            generator=gen,
            progress=progress,
            reference_numerics=reference_numerics,
        )
        frame = history_frame(hist, variant=v)
        which = "" if runs == 100 else f" on functions 0-{runs - 1}"
        title = f"cospar-2d {v} ({runs} runs; reference: shipped CoSpar results{which})"
        if reference_numerics:
            frame["collapsed"] = hist.extra["collapsed"].reshape(-1).numpy()
            share = hist.extra["collapsed"][:, -1].double().mean().item()
            title += f"; reference numerics: {share:.2f} of runs collapsed at the last trial"
        frames.append(frame)
        ref_map = {t: float(reference.loc[v, t]) if t in ref_marks else float("nan") for t in marks}
        cmp = compare_to_reference(frame, ref_map, tolerance=0.04)
        parts.append(_table(cmp, title))
    summary = "\n\n".join(parts)
    return _write(pd.concat(frames, ignore_index=True), summary, out, "CoSpar, 2-D functions")


def compass_gait(
    runs: int = 100,
    *,
    trials: int = 150,
    seed: int = 0,
    out: Path | None = None,
    progress: Progress | None = None,
) -> StudyResult:
    """Self-Sparring (``n = 2, b = 0``) over 24 step lengths, lower COT preferred."""
    obj = compass_gait_objective()
    values = obj.values.expand(runs, -1)
    domain = GridDomain(obj.points, values)
    gen = torch.Generator().manual_seed(seed)
    hist = run_preference_loop(
        domain,
        COSPAR_COMPASS_GAIT,
        DETERMINISTIC,
        num_trials=trials,
        num_samples=2,
        buffer_size=0,
        generator=gen,
        progress=progress,
    )
    frame = history_frame(hist, variant="compass_gait_n2_b0")
    idx = (hist.points[..., 0].unsqueeze(-1) - obj.points[:, 0]).abs().argmin(-1)  # R x T
    frame["step_length_index"] = idx.reshape(-1).numpy()
    last = idx[:, -10:]
    opt = int(obj.values.argmax())
    at_opt = (last == opt).double().mean().item()
    near = ((last - opt).abs() <= 1).double().mean().item()
    summary = (
        f"compass-gait, n = 2, b = 0, {trials} trials, {runs} runs\n"
        f"  grid optimum: index {opt}, step length {float(obj.points[opt, 0]):.4f} m\n"
        f"  share of the last 10 trials at the optimum:              {at_opt:.3f}"
        f"   (reference run 0: 0.4)\n"
        f"  share of the last 10 trials at the optimum or a neighbour: {near:.3f}"
        f"   (reference run 0: 1.0 within indices 11-14)\n"
        f"  runs with most (> 5) of the last 10 trials there:      "
        f"{(((last - opt).abs() <= 1).sum(-1) > 5).double().mean().item():.3f}"
    )
    return _write(frame, summary, out, "CoSpar, compass-gait cost of transport", ylim=None)


def linecospar_hartmann(
    function: str = "h6",
    variant: str = "n1_b1",
    runs: int = 100,
    *,
    coactive: bool = True,
    trials: int = 150,
    seed: int = 0,
    max_redraws: int = 0,
    out: Path | None = None,
    progress: Progress | None = None,
) -> StudyResult:
    """LineCoSpar on negated Hartmann 3 or 6 (step 0.1, deterministic answers).

    ``max_redraws = 0`` lets Thompson draws repeat an action (the reference Python
    code); 50 redraws repeats as POLAR does (:class:`~prefopt.acquisition.LineCoSpar`).
    """
    dims = {"h3": 3, "h6": 6}
    if function not in dims:
        raise InputDataError(f"function must be 'h3' or 'h6', got {function!r}")
    nb = {"n1_b1": (1, 1), "n3_b0": (3, 0)}
    if variant not in nb:
        raise InputDataError(f"variant must be one of {sorted(nb)}, got {variant!r}")
    n, b = nb[variant]
    H = hartmann(dims[function])
    assert H.optimal_value is not None
    opt = torch.full((runs,), float(H.optimal_value), dtype=torch.float64)
    domain = BoxDomain(
        H.bounds,
        torch.full((H.dim,), 0.1, dtype=torch.float64),
        H,
        opt,
        coactive=GradientFeedback(H, H.bounds) if coactive else None,
        max_redraws=max_redraws,
    )
    gen = torch.Generator().manual_seed(seed)
    hist = run_preference_loop(
        domain,
        LINECOSPAR,
        DETERMINISTIC,
        num_trials=trials,
        num_samples=n,
        buffer_size=b,
        runs=runs,
        generator=gen,
        progress=progress,
    )
    name = f"{function}_{variant}" + ("_coactive" if coactive else "")
    label = name + (f"_redraws{max_redraws}" if max_redraws else "")
    frame = history_frame(hist, variant=label)
    summary = _linecospar_summary(
        frame, name, f"linecospar-hartmann {label} ({runs} runs, seed {seed})", trials
    )
    return _write(frame, summary, out, f"LineCoSpar, Hartmann {dims[function]}", ylim=(0.0, 1.0))


def _linecospar_summary(frame: pd.DataFrame, name: str, title: str, trials: int) -> str:
    r"""The measured means beside the §3.3 reference, with both standard errors.

    ``z`` is the difference over :math:`\sqrt{sem^2 + sem_{ref}^2}` (the reference
    is a 30-run estimate). The mean value at one trial is noisy (a Thompson
    draw may explore a poor line point at that trial, and a few runs settle on
    one of Hartmann's small local maxima), so the mean over the last 10 trials,
    the incumbent's value and the share of runs below 0.5 are given too.
    """
    ref = LINECOSPAR_REFERENCE.get(name, {})
    ref_sd = LINECOSPAR_REFERENCE_SD.get(name, {})
    marks = _marks(trials, (10, 25, 50, 100, 150, 300))
    cmp = compare_to_reference(frame, {t: ref.get(t, float("nan")) for t in marks})
    lines = [
        f"{title}; reference: docs/algorithms.md §3.3, {LINECOSPAR_REFERENCE_RUNS} runs:",
        "  trial   mean    sem   reference  ref sem   difference      z",
    ]
    for row in cmp.itertuples():
        t = int(row.trial)
        if t in ref:
            rsem = ref_sd[t] / LINECOSPAR_REFERENCE_RUNS**0.5
            z = row.difference / (row.sem**2 + rsem**2) ** 0.5
            tail = f"{row.reference:8.3f}  {rsem:7.3f}    {row.difference:+8.3f}  {z:+5.1f}"
        else:
            tail = "       -        -           -      -"
        lines.append(f"  {t:5d}  {row.mean:.3f}  {row.sem:.3f}   {tail}")
    T = int(frame["trial"].max())
    last = frame[frame["trial"] > T - 10]
    per_run = last.groupby("run")["normalized_value"]
    inc = frame.loc[frame["trial"] == T, "incumbent_normalized_value"].mean()
    sugg = frame.groupby("run")["num_suggestions"].max().mean()
    lines += [
        f"  trials {max(T - 9, 1)}-{T}: mean {per_run.mean().mean():.3f};"
        f" incumbent at {T}: {inc:.3f}",
        f"  runs whose median over trials {max(T - 9, 1)}-{T} is below 0.5: "
        f"{(per_run.median() < 0.5).mean():.3f}; coactive suggestions per run: {sugg:.1f}",
    ]
    return "\n".join(lines)


def exo_polynomials(
    runs: int = 100,
    *,
    coactive: bool = True,
    trials: int = 150,
    seed: int = 0,
    out: Path | None = None,
    progress: Progress | None = None,
) -> StudyResult:
    """LineCoSpar (``n = 1, b = 1``) on seeded random polynomials over the exoskeleton box.

    Actions are normalized to ``[0, 1]^6`` (the reference applies lengthscale 0.15
    to raw units, ``docs/algorithms.md`` §6.3); the step is the exoskeleton step over
    the range. Values are normalized by each polynomial's exact min and max.
    """
    gen = torch.Generator().manual_seed(seed)
    # the loop's stream is seeded first, so that run r (its polynomial and its
    # answers) is the same whatever the number of runs
    loop_gen = torch.Generator().manual_seed(int(torch.randint(0, 2**62, (1,), generator=gen)))
    polys = sample_exo_polynomials(runs, generator=gen)
    lo = torch.tensor(EXO_LOWER, dtype=torch.float64)
    hi = torch.tensor(EXO_UPPER, dtype=torch.float64)
    span = hi - lo

    def utility(Xn: Tensor) -> Tensor:
        return polys(lo + Xn * span)

    unit = torch.stack([torch.zeros(6), torch.ones(6)]).to(torch.float64)
    step = torch.tensor(EXO_STEPS, dtype=torch.float64) / span
    domain = BoxDomain(
        unit,
        step,
        utility,
        polys.optimal_value,  # type: ignore[arg-type]
        normalize=polys.normalize,
        coactive=RandomStepFeedback(utility, unit, step) if coactive else None,
        snap=True,
    )
    hist = run_preference_loop(
        domain,
        LINECOSPAR,
        DETERMINISTIC,
        num_trials=trials,
        num_samples=1,
        buffer_size=1,
        runs=runs,
        generator=loop_gen,
        progress=progress,
    )
    name = "exo_poly_n1_b1" + ("_coactive" if coactive else "")
    frame = history_frame(hist, variant=name)
    marks = _marks(trials, (10, 25, 50, 100, 150))
    cmp = compare_to_reference(frame, {t: float("nan") for t in marks})
    summary = _table(cmp, f"exo-polynomials {name} ({runs} runs; no published numbers)")
    return _write(frame, summary, out, "LineCoSpar, exoskeleton polynomials", ylim=(0.0, 1.0))


STUDIES: dict[str, Callable[..., StudyResult]] = {
    "cospar-2d": cospar_2d,
    "compass-gait": compass_gait,
    "linecospar-hartmann": linecospar_hartmann,
    "exo-polynomials": exo_polynomials,
    "ties": ties_study,
    "ordinal": ordinal_study,
}


def run_study(name: str, **options: object) -> StudyResult:
    """Run a named study (see :data:`STUDIES`) with its options."""
    if name not in STUDIES:
        raise InputDataError(f"unknown study {name!r}; expected one of {sorted(STUDIES)}")
    for key in ("runs", "trials"):
        if options.get(key) is not None:
            check_count(options[key], key)
    return STUDIES[name](**options)
