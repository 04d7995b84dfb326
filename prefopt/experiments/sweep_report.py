r"""A sweep's ``summary.txt`` and one plot per configuration.

Every configuration is summarised by its study's main measure, mean and
standard error over runs at a few steps: the normalized value by trial
(preference studies), the return by iteration (RL studies), the cumulative
regret by iteration and method (``dps-bandit``), by method too where a
study's table compares several methods. Configurations with missing
runs (failed tasks) say how many runs they have.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

from prefopt.experiments.sweep_spec import BANDIT_STUDY, SweepSpec, is_preference_study

if TYPE_CHECKING:
    from prefopt.experiments.sweep import SweepReport

__all__ = ["write_summary"]

_MARKS = (1, 10, 25, 50, 100, 150, 200, 300)


def _measure(study: str) -> tuple[str, str, str | None]:
    """``(step column, value column, hue column)`` of a study's tables."""
    if is_preference_study(study):
        return "trial", "normalized_value", None
    if study == BANDIT_STUDY:
        return "iteration", "cumulative_regret", "method"
    return "iteration", "return", None


def _file_name(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.=-]+", "_", label.replace(" ", "__")) or "configuration"


def write_summary(
    spec: SweepSpec, out: Path, frame: pd.DataFrame, report: SweepReport
) -> list[Path]:
    """Write ``out/summary.txt`` and ``out/plots/*.png`` from the results table.

    Args:
        spec: The sweep's spec.
        out: The sweep folder.
        frame: Every result row of the sweep (:func:`~prefopt.experiments.sweep.read_results`).
        report: The run's counts and failures.

    Returns:
        The files written.
    """
    from prefopt.experiments.results import plot_learning_curves

    step, value, hue = _measure(spec.study)
    lines = [
        f"sweep of {spec.study}: {len(spec.configurations())} configurations x {spec.runs} runs, "
        f"{report.total} tasks of up to {spec.runs_per_task} runs",
        f"tasks: {report.completed} run now, {report.skipped} done before, "
        f"{len(report.failed)} failed; {report.elapsed:.1f} s",
        f"measure: {value} by {step}, mean (sem over runs)",
    ]
    files = []
    config_ids = {t.config_id: t for t in spec.tasks()}
    for config_id, task in config_ids.items():
        part = frame[frame["sweep_config"] == config_id] if len(frame) else frame
        lines.append("")
        if not len(part):
            lines.append(f"{task.label}: no results")
            continue
        runs = part["run"].nunique()
        missing = "" if runs == spec.runs else f" (of {spec.runs}; see failures.csv)"
        lines.append(f"{task.label}: {runs} runs{missing}")
        by = hue
        if by is None and "method" in part and part["method"].nunique() > 1:
            by = "method"  # a study that compares methods within each run
        groups = list(part.groupby(by, sort=False)) if by else [(None, part)]
        last = int(part[step].max())
        marks = sorted({m for m in _MARKS if m <= last} | {last})
        for name, group in groups:
            stats = group[group[step].isin(marks)].groupby(step)[value].agg(["mean", "sem"])
            cells = "  ".join(
                f"{step} {int(t)}: {row['mean']:.3f} ({row['sem']:.3f})"
                for t, row in stats.iterrows()
            )
            lines.append(f"  {'' if name is None else f'{name}: '}{cells}")
        plot = out / "plots" / f"{_file_name(task.label)}.png"
        curves = part.rename(columns={step: "trial"}) if step != "trial" else part
        files.append(
            plot_learning_curves(
                curves,
                plot,
                column=value,
                hue=by,
                ylim=(0.0, 1.0) if is_preference_study(spec.study) else None,
                title=f"{spec.study}: {task.label}",
                xlabel=step,
                ylabel=value,
            )
        )
    if report.failed:
        lines += ["", f"failed tasks ({len(report.failed)}; see failures.csv):"]
        lines += [
            f"  {f['task']} {f['configuration']} runs {f['run_range']}" for f in report.failed
        ]
    summary = out / "summary.txt"
    summary.write_text("\n".join(lines) + "\n")
    return [summary, *files]
