r"""Tidy study results, their aggregation, reference comparisons and plots.

A results table has one row per run × trial with at least the columns ``run``
(0-based), ``trial`` (1-based: the number of objective evaluations so far),
``value`` and ``normalized_value``; optional columns (``variant``,
``incumbent_value``, ``num_preferences``, ``num_suggestions``, ...) ride along.
:func:`results_frame` builds one from `runs x trials` arrays, :func:`aggregate`
gives mean, standard deviation and standard error per trial,
:func:`compare_to_reference` puts a study's means beside published ones, and
:func:`plot_learning_curves` draws mean ± standard error bands in the style
of the CoSpar and LineCoSpar figures (saved as PNG with matplotlib's Agg
canvas; no window is ever opened).

References: docs/algorithms.md §2.3, §3.3; ``prefopt/simulation/data`` (the CoSpar
reference results, MIT licence, ernovoseller/CoSpar).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from torch import Tensor

from prefopt.exceptions import InputDataError

__all__ = [
    "DEFAULT_TRIALS",
    "aggregate",
    "compare_to_reference",
    "cospar_2d_reference_results_frame",
    "cospar_2d_reference_table",
    "plot_learning_curves",
    "results_frame",
    "runs_by_trials",
]

DEFAULT_TRIALS = (10, 25, 50, 75, 100, 150)
"""The trials at which the reference tables report means."""

ArrayLike = Tensor | np.ndarray


def _as_2d(name: str, a: ArrayLike, shape: tuple[int, ...] | None = None) -> np.ndarray:
    arr = a.detach().cpu().numpy() if isinstance(a, Tensor) else np.asarray(a)
    if arr.ndim != 2:
        raise InputDataError(f"{name} must be `runs x trials`, got shape {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise InputDataError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def results_frame(
    values: ArrayLike,
    normalized_values: ArrayLike | None = None,
    *,
    extra: Mapping[str, ArrayLike] | None = None,
    variant: str | None = None,
    first_run: int = 0,
) -> pd.DataFrame:
    """Build a tidy results table from `runs x trials` arrays.

    Args:
        values: `runs x trials` raw objective values of the executed actions.
        normalized_values: `runs x trials` normalized values (default: NaN).
        extra: More `runs x trials` columns by name (e.g. ``incumbent_value``,
            ``num_preferences``, ``num_suggestions``).
        variant: If given, a constant ``variant`` column.
        first_run: The number of the first run.

    Returns:
        A DataFrame with columns ``run``, ``trial`` (1-based), ``value``,
        ``normalized_value``, the extra columns and ``variant``; one row per
        run × trial, sorted by run then trial.

    Raises:
        InputDataError: On arrays that are not `runs x trials` of one shape.
    """
    v = _as_2d("values", values)
    runs, trials = v.shape
    cols: dict[str, object] = {
        "run": np.repeat(np.arange(first_run, first_run + runs), trials),
        "trial": np.tile(np.arange(1, trials + 1), runs),
        "value": v.reshape(-1).astype(np.float64),
        "normalized_value": (
            np.full(runs * trials, np.nan)
            if normalized_values is None
            else _as_2d("normalized_values", normalized_values, v.shape).reshape(-1)
        ),
    }
    for name, arr in (extra or {}).items():
        if name in cols:
            raise InputDataError(
                f"extra column {name!r} clashes with a standard column"
            )
        cols[name] = _as_2d(name, arr, v.shape).reshape(-1)
    df = pd.DataFrame(cols)
    if variant is not None:
        df["variant"] = variant
    return df


def aggregate(
    df: pd.DataFrame,
    by: str | Sequence[str] = "trial",
    column: str = "normalized_value",
    *,
    ddof: int = 1,
) -> pd.DataFrame:
    r"""Mean, standard deviation and standard error of a column per group.

    Args:
        df: A tidy results table.
        by: The grouping column(s), e.g. ``"trial"`` or ``["variant", "trial"]``.
        column: The column to summarize.
        ddof: Delta degrees of freedom of the standard deviation: 1 (default) is
            the sample SD, and ``sem = std / sqrt(count)`` the usual standard error
            (NaN for a single run); 0 gives numpy's population SD, as in the
            reference tables' "± SD" (a factor sqrt(99/100) at 100 runs).

    Returns:
        A DataFrame with the ``by`` columns and ``mean``, ``std``, ``sem``,
        ``count``.
    """
    keys = [by] if isinstance(by, str) else list(by)
    missing = [c for c in [*keys, column] if c not in df.columns]
    if missing:
        raise InputDataError(
            f"columns {missing} not in the results ({list(df.columns)})"
        )
    g = df.groupby(keys, sort=True)[column]
    out = g.agg(["mean", "count"]).reset_index()
    out["std"] = g.std(ddof=ddof).to_numpy()
    out["sem"] = out["std"] / np.sqrt(out["count"])
    return out[[*keys, "mean", "std", "sem", "count"]]


def compare_to_reference(
    df: pd.DataFrame,
    reference: Mapping[int, float],
    *,
    column: str = "normalized_value",
    tolerance: float | None = None,
) -> pd.DataFrame:
    """Put a study's mean per trial beside reference means.

    Args:
        df: A tidy results table (one variant).
        reference: Reference mean by trial, e.g. ``{50: 0.874, 150: 0.932}``.
        column: The column compared.
        tolerance: If given, add a ``within_tolerance`` column
            (``|difference| <= tolerance``).

    Returns:
        A DataFrame with ``trial``, ``mean``, ``sem``, ``reference``,
        ``difference`` (mean - reference) and optionally ``within_tolerance``.

    Raises:
        InputDataError: If a reference trial is not in the results.
    """
    agg = aggregate(df, "trial", column).set_index("trial")
    trials = sorted(int(t) for t in reference)
    absent = [t for t in trials if t not in agg.index]
    if absent:
        raise InputDataError(f"trials {absent} are not in the results")
    out = pd.DataFrame(
        {
            "trial": trials,
            "mean": agg.loc[trials, "mean"].to_numpy(),
            "sem": agg.loc[trials, "sem"].to_numpy(),
            "reference": [float(reference[t]) for t in trials],
        }
    )
    out["difference"] = out["mean"] - out["reference"]
    if tolerance is not None:
        out["within_tolerance"] = out["difference"].abs() <= tolerance
    return out


def cospar_2d_reference_results_frame(
    variants: Sequence[str] | None = None, runs: int = 100
) -> pd.DataFrame:
    """The reference CoSpar 2-D results as one tidy table with a ``variant`` column.

    Args:
        variants: Which variants (default: all six).
        runs: The first ``runs`` runs (run ``r`` used function ``r``).

    Returns:
        Rows run × trial × variant with raw and per-function normalized values.
    """
    from prefopt.simulation.cospar_2d import (
        COSPAR_2D_VARIANTS,
        load_cospar_2d_objectives,
        load_cospar_2d_reference_results,
    )

    names = list(COSPAR_2D_VARIANTS if variants is None else variants)
    unknown = [v for v in names if v not in COSPAR_2D_VARIANTS]
    if unknown:
        raise InputDataError(f"unknown variants {unknown}; known: {COSPAR_2D_VARIANTS}")
    if not (isinstance(runs, int) and 1 <= runs <= 100):
        raise InputDataError(f"runs must be an int in [1, 100], got {runs!r}")
    objectives = load_cospar_2d_objectives()[torch.arange(runs)]
    results = load_cospar_2d_reference_results()
    frames = [
        results_frame(results[v][:runs], objectives.normalize(results[v][:runs]), variant=v)
        for v in names
    ]
    return pd.concat(frames, ignore_index=True)


def cospar_2d_reference_table(
    trials: Sequence[int] = DEFAULT_TRIALS,
    statistic: str = "mean",
    runs: int = 100,
    *,
    ddof: int = 0,
) -> pd.DataFrame:
    """The reference table of the CoSpar 2-D study (as in the data README).

    Args:
        trials: The trials (1-based) to report.
        statistic: ``"mean"``, ``"std"`` or ``"sem"`` of the normalized value.
        runs: Over the first ``runs`` runs (functions ``0 .. runs - 1``), to
            compare with a study of that many runs.
        ddof: Of ``std`` and ``sem`` (0, numpy's, is the data README's "± SD").

    Returns:
        A DataFrame indexed by variant with one column per trial.
    """
    if statistic not in ("mean", "std", "sem"):
        raise InputDataError(f"statistic must be mean, std or sem, got {statistic!r}")
    frame = cospar_2d_reference_results_frame(runs=runs)
    agg = aggregate(frame, ["variant", "trial"], ddof=ddof)
    agg = agg[agg["trial"].isin(list(trials))]
    table = agg.pivot(index="variant", columns="trial", values=statistic)
    from prefopt.simulation.cospar_2d import COSPAR_2D_VARIANTS

    return table.loc[list(COSPAR_2D_VARIANTS), list(trials)]


def plot_learning_curves(
    df: pd.DataFrame,
    path: str | Path,
    *,
    column: str = "normalized_value",
    hue: str | None = "variant",
    band: str = "sem",
    ylim: tuple[float, float] | None = (0.4, 1.0),
    reference: pd.DataFrame | None = None,
    title: str | None = None,
    xlabel: str = "Number of objective function evaluations",
    ylabel: str = "Normalized objective value",
    dpi: int = 120,
) -> Path:
    """Plot mean ± standard error (or SD) per trial, one line per variant; save a PNG.

    Args:
        df: A tidy results table.
        path: Where to write the PNG (folders are created).
        column: The column plotted.
        hue: The column that separates curves (None or absent: one curve).
        band: ``"sem"``, ``"std"`` or ``"none"``.
        ylim: The y-range (the CoSpar figure uses [0.4, 1]); None for automatic.
        reference: Optional tidy reference results (same ``hue`` values), drawn dashed.
        title: The title.
        xlabel: The x label.
        ylabel: The y label.
        dpi: Resolution.

    Returns:
        The path written.
    """
    if band not in ("sem", "std", "none"):
        raise InputDataError(f"band must be 'sem', 'std' or 'none', got {band!r}")
    fig = Figure(figsize=(6.4, 4.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)

    def draw(frame: pd.DataFrame, label: str | None, dashed: bool) -> None:
        agg = aggregate(frame, "trial", column)
        x, m = agg["trial"].to_numpy(), agg["mean"].to_numpy()
        (line,) = ax.plot(x, m, "--" if dashed else "-", label=label, lw=1.6)
        if band != "none" and not dashed:
            s = agg[band].to_numpy()
            ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.2, lw=0)

    use_hue = hue is not None and hue in df.columns
    groups = list(df.groupby(hue, sort=False)) if use_hue else [(None, df)]
    for name, frame in groups:
        draw(frame, None if name is None else str(name), False)
        if reference is not None:
            ref = reference[reference[hue] == name] if use_hue else reference
            if len(ref):
                draw(
                    ref,
                    f"{name} (reference)" if name is not None else "reference",
                    True,
                )
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if use_hue or reference is not None:
        ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, format="png")
    return out


def runs_by_trials(df: pd.DataFrame, column: str = "normalized_value") -> Tensor:
    """A column of a tidy table (one variant) as a `runs x trials` float64 tensor."""
    if column not in df.columns:
        raise InputDataError(
            f"column {column!r} not in the results ({list(df.columns)})"
        )
    wide = df.pivot(index="run", columns="trial", values=column)
    return torch.from_numpy(np.array(wide.to_numpy(), dtype=np.float64))
