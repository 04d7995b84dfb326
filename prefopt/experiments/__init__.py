r"""Running simulated studies: tidy results, aggregation, reference tables, plots.

The batched preference-learning loop (:func:`run_preference_loop`) and the named
studies (:func:`run_study`) are here too; the exoskeleton demo is in
``prefopt.experiments.demos`` (needs the ``robots`` extra).
"""

from __future__ import annotations

from prefopt.experiments.loop import (
    BoxDomain,
    GridDomain,
    History,
    history_frame,
    run_preference_loop,
)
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
from prefopt.experiments.studies import STUDIES, StudyResult, run_study

__all__ = [
    "DEFAULT_TRIALS",
    "STUDIES",
    "BoxDomain",
    "GridDomain",
    "History",
    "StudyResult",
    "aggregate",
    "compare_to_reference",
    "cospar_2d_reference_results_frame",
    "cospar_2d_reference_table",
    "history_frame",
    "plot_learning_curves",
    "results_frame",
    "run_preference_loop",
    "run_study",
    "runs_by_trials",
]
