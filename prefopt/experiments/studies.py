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

Every study takes ``strategy``, a name of
:data:`~prefopt.acquisition.strategies.STRATEGY_NAMES` (or a
:class:`~prefopt.acquisition.protocol.Strategy`), so that strategies compare on
the same functions, simulated people and seeds. The default is the published
one: CoSpar on the grid studies, LineCoSpar on the box studies (where
``"cospar"`` means LineCoSpar too). The variant's ``n, b`` apply to CoSpar and
LineCoSpar; the other strategies execute and buffer their own numbers of
actions (DPS, EUBO and random: one pair of two new actions per iteration), so
for them a variant selects only coactive feedback or none, and ``cospar-2d``'s
``variant="all"`` (which compares ``n, b``) is refused. ``results.csv`` has a
``strategy`` column.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch
from torch import Tensor

from prefopt.acquisition.protocol import Strategy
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
from prefopt.random import make_run_generators
from prefopt.simulation import (
    EXO_LOWER,
    EXO_STEPS,
    EXO_UPPER,
    CoSparGradientFeedback,
    GradientFeedback,
    RandomStepFeedback,
    SeparablePolynomialObjective,
    SimulatedUser,
    compass_gait_objective,
    hartmann,
    load_cospar_2d_objectives,
    sample_exo_polynomials,
)
from prefopt.validation import check_batch_memory, check_seed, loop_bytes_per_run

__all__ = ["STUDIES", "StudyResult", "run_study"]

Progress = Callable[[int, int], None]
StrategyLike = Strategy | str | None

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


def _box_strategy(strategy: StrategyLike) -> StrategyLike:
    """A box study's strategy: CoSpar in a box is LineCoSpar."""
    return "linecospar" if strategy == "cospar" else strategy


def _cospar_like(strategy: StrategyLike) -> bool:
    """Whether the study's ``n, b`` apply: the default, ``"cospar"`` or ``"linecospar"``."""
    return strategy is None or strategy in ("cospar", "linecospar")


def _schedule(strategy: StrategyLike, value: int) -> int | None:
    """The loop's ``num_samples`` or ``buffer_size``: the study's for CoSpar, else None."""
    return value if _cospar_like(strategy) else None


def _label(strategy: StrategyLike) -> str:
    """The strategy's name for titles (empty for the study's default)."""
    if strategy is None:
        return ""
    name = strategy if isinstance(strategy, str) else getattr(strategy, "name", "custom")
    return f", strategy {name}"


def _run_bounds(runs: int, run_range: tuple[int, int] | None) -> tuple[int, int]:
    """``(a, b)`` of ``run_range`` (``(0, runs)`` if None), checked: ``0 <= a < b <= runs``."""
    if run_range is None:
        return 0, runs
    a, b = (int(v) for v in run_range)
    if not 0 <= a < b <= runs:
        raise InputDataError(f"run_range must satisfy 0 <= a < b <= runs={runs}, got {run_range}")
    return a, b


def _run_subset(
    runs: int, run_range: tuple[int, int] | None, generator: torch.Generator
) -> tuple[int, int, torch.Generator | list[torch.Generator]]:
    """Runs ``[a, b)`` of a ``runs``-run study and their generators.

    The per-run generators are drawn from ``generator`` exactly as for the whole
    study, so run ``r`` of a subset equals run ``r`` of the whole study.

    Raises:
        InputDataError: If the range is not ``0 <= a < b <= runs``.
    """
    a, b = _run_bounds(runs, run_range)
    if run_range is None:
        return a, b, generator
    return a, b, make_run_generators(runs, generator).generators[a:b]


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
    strategy: StrategyLike = None,
    run_range: tuple[int, int] | None = None,
) -> StudyResult:
    """CoSpar (or ``strategy``) on the 100 shipped 2-D functions; run ``r`` uses function ``r``.

    ``run_range=(a, b)`` runs only runs ``[a, b)`` of the ``runs``-run study (the
    same for every study): each run gets the seed and function it has in the
    whole study, and the ``run`` column keeps its index there.

    ``reference_numerics=True`` reproduces the reference code's silent MAP
    failure (:mod:`prefopt.experiments.reference_numerics`), which is what makes
    the shipped results lower late in a run; the default is the exact posterior.
    """
    if variant == "all" and not _cospar_like(strategy):
        name = strategy if isinstance(strategy, str) else getattr(strategy, "name", "custom")
        raise InputDataError(
            f"variant 'all' compares CoSpar's n and b, which strategy {name!r} does not "
            "use (only coactive feedback or none applies to it): run one variant "
            "without and one with coactive feedback, e.g. n1_b1 and n1_b1_coactive"
        )
    variants = list(COSPAR_VARIANTS) if variant == "all" else [variant]
    unknown = [v for v in variants if v not in COSPAR_VARIANTS]
    if unknown:
        raise InputDataError(
            f"unknown cospar-2d variant {unknown[0]!r}; expected one of "
            f"{sorted(COSPAR_VARIANTS)} or 'all'"
        )
    if not 1 <= runs <= 100:
        raise InputDataError(f"cospar-2d has 100 functions: runs must be in [1, 100], got {runs}")
    first, stop = _run_bounds(runs, run_range)
    objectives = load_cospar_2d_objectives()[torch.arange(first, stop)]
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
        gen = _run_subset(runs, run_range, torch.Generator().manual_seed(seed))[2]
        hist = run_preference_loop(
            domain,
            COSPAR_2D,
            DETERMINISTIC,
            num_trials=trials,
            num_samples=_schedule(strategy, n),
            buffer_size=_schedule(strategy, b),
            generator=gen,
            progress=progress,
            reference_numerics=reference_numerics,
            strategy=strategy,
        )
        frame = history_frame(hist, variant=v)
        frame["run"] += first
        which = "" if runs == 100 else f" on functions 0-{runs - 1}"
        title = (
            f"cospar-2d {v} ({runs} runs{_label(strategy)}; "
            f"reference: shipped CoSpar results{which})"
        )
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
    objective: str = "polynomial",
    strategy: StrategyLike = None,
    run_range: tuple[int, int] | None = None,
) -> StudyResult:
    """Self-Sparring (``n = 2, b = 0``; or ``strategy``) over 24 step lengths, lower COT better.

    ``objective``: ``"polynomial"`` (CoSpar's fitted COT, the default) or
    ``"simulated"`` (the simulated compass gait,
    :func:`~prefopt.simulation.objectives.simulated_compass_gait_objective`).
    """
    if objective not in ("polynomial", "simulated"):
        raise InputDataError(
            f"Expected objective 'polynomial' or 'simulated', got {objective!r}."
        )
    if objective == "simulated":
        from prefopt.simulation.objectives import simulated_compass_gait_objective

        obj = simulated_compass_gait_objective()
    else:
        obj = compass_gait_objective()
    first, stop, gen = _run_subset(runs, run_range, torch.Generator().manual_seed(seed))
    values = obj.values.expand(stop - first, -1)
    domain = GridDomain(obj.points, values)
    hist = run_preference_loop(
        domain,
        COSPAR_COMPASS_GAIT,
        DETERMINISTIC,
        num_trials=trials,
        num_samples=_schedule(strategy, 2),
        buffer_size=_schedule(strategy, 0),
        generator=gen,
        progress=progress,
        strategy=strategy,
    )
    suffix = "_simulated" if objective == "simulated" else ""
    frame = history_frame(hist, variant="compass_gait_n2_b0" + suffix)
    frame["run"] += first
    idx = (hist.points[..., 0].unsqueeze(-1) - obj.points[:, 0]).abs().argmin(-1)  # R x T
    frame["step_length_index"] = idx.reshape(-1).numpy()
    last = idx[:, -10:]
    opt = int(obj.values.argmax())
    at_opt = (last == opt).double().mean().item()
    near = ((last - opt).abs() <= 1).double().mean().item()
    summary = (
        f"compass-gait ({objective}), n = 2, b = 0, {trials} trials, {runs} runs"
        f"{_label(strategy)}\n"
        f"  grid optimum: index {opt}, step length {float(obj.points[opt, 0]):.4f} m\n"
        f"  share of the last 10 trials at the optimum:              {at_opt:.3f}"
        f"{'   (reference run 0: 0.4)' if objective == 'polynomial' else ''}\n"
        f"  share of the last 10 trials at the optimum or a neighbour: {near:.3f}"
        f"{'   (reference run 0: 1.0 within indices 11-14)' if objective == 'polynomial' else ''}\n"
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
    strategy: StrategyLike = None,
    run_range: tuple[int, int] | None = None,
) -> StudyResult:
    """LineCoSpar (or ``strategy``) on negated Hartmann 3 or 6 (step 0.1, deterministic answers).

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
    first, stop, gen = _run_subset(runs, run_range, torch.Generator().manual_seed(seed))
    opt = torch.full((stop - first,), float(H.optimal_value), dtype=torch.float64)
    domain = BoxDomain(
        H.bounds,
        torch.full((H.dim,), 0.1, dtype=torch.float64),
        H,
        opt,
        coactive=GradientFeedback(H, H.bounds) if coactive else None,
        max_redraws=max_redraws,
    )
    hist = run_preference_loop(
        domain,
        LINECOSPAR,
        DETERMINISTIC,
        num_trials=trials,
        num_samples=_schedule(_box_strategy(strategy), n),
        buffer_size=_schedule(_box_strategy(strategy), b),
        runs=stop - first,
        generator=gen,
        progress=progress,
        strategy=_box_strategy(strategy),
    )
    name = f"{function}_{variant}" + ("_coactive" if coactive else "")
    label = name + (f"_redraws{max_redraws}" if max_redraws else "")
    frame = history_frame(hist, variant=label)
    frame["run"] += first
    summary = _linecospar_summary(
        frame,
        name,
        f"linecospar-hartmann {label} ({runs} runs, seed {seed}{_label(strategy)})",
        trials,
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
    strategy: StrategyLike = None,
    run_range: tuple[int, int] | None = None,
) -> StudyResult:
    """LineCoSpar (``n = 1, b = 1``; or ``strategy``) on random polynomials over the exo box.

    Actions are normalized to ``[0, 1]^6`` (the reference applies lengthscale 0.15
    to raw units, ``docs/algorithms.md`` §6.3); the step is the exoskeleton step over
    the range. Values are normalized by each polynomial's exact min and max.
    """
    gen = torch.Generator().manual_seed(seed)
    # the loop's stream is seeded first, so that run r (its polynomial and its
    # answers) is the same whatever the number of runs
    loop_gen = torch.Generator().manual_seed(int(torch.randint(0, 2**62, (1,), generator=gen)))
    polys = sample_exo_polynomials(runs, generator=gen)
    first, stop, run_gens = _run_subset(runs, run_range, loop_gen)
    if run_range is not None:
        polys = SeparablePolynomialObjective(
            polys.coefficients[first:stop], polys.weights[first:stop], polys.bounds, name=polys.name
        )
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
        num_samples=_schedule(_box_strategy(strategy), 1),
        buffer_size=_schedule(_box_strategy(strategy), 1),
        runs=stop - first,
        generator=run_gens,
        progress=progress,
        strategy=_box_strategy(strategy),
    )
    name = "exo_poly_n1_b1" + ("_coactive" if coactive else "")
    frame = history_frame(hist, variant=name)
    frame["run"] += first
    marks = _marks(trials, (10, 25, 50, 100, 150))
    cmp = compare_to_reference(frame, {t: float("nan") for t in marks})
    summary = _table(
        cmp, f"exo-polynomials {name} ({runs} runs{_label(strategy)}; no published numbers)"
    )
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
    check_seed(options.get("seed", 0), "seed")
    runs, steps = (int(options.get(k) or v) for k, v in (("runs", 100), ("trials", 150)))  # type: ignore[call-overload]
    check_batch_memory(runs, loop_bytes_per_run(2 * steps, 1000), f"study {name!r}")
    return STUDIES[name](**options)
