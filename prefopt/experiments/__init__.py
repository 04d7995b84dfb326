r"""Running simulated studies: tidy results, aggregation, reference tables, plots.

The batched preference-learning loop and the named studies live in
``prefopt.experiments.loop`` and ``prefopt.experiments.studies``.
"""

from __future__ import annotations

from prefopt.experiments.results import (
    DEFAULT_TRIALS,
    aggregate,
    compare_to_reference,
    cospar_2d_reference_results_frame,
    cospar_2d_reference_table,
    plot_learning_curves,
    results_frame,
    runs_by_trials,
)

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
