r"""The demos behind ``prefopt demo`` and ``prefopt demo-gp``.

- :func:`run_exoskeleton_demo` (:mod:`~prefopt.experiments.demos.exoskeleton`, plots in
  :mod:`~prefopt.experiments.demos.exoskeleton_plots`): a simulated gait-tuning
  session with LineCoSpar and coactive suggestions; running it needs the
  ``robots`` extra (Pinocchio).
- :func:`run_gp_demo` (:mod:`~prefopt.experiments.demos.gp`): a PreferenceGP fitted
  to noisy preferences on Branin.
"""

from __future__ import annotations

from prefopt.experiments.demos.exoskeleton import AxisSuggestion, run_exoskeleton_demo
from prefopt.experiments.demos.gp import run_gp_demo

__all__ = ["AxisSuggestion", "run_exoskeleton_demo", "run_gp_demo"]
