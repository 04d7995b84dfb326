r"""What a run of the preference loop recorded: :class:`History` and its tidy table."""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd
import torch
from torch import Tensor

from prefopt.data import PreferenceData
from prefopt.exceptions import InputDataError
from prefopt.models import PreferenceGP

__all__ = ["History", "history_frame"]


@dataclass
class History:
    r"""What happened in every run and trial (all `R x T` unless noted).

    Attributes:
        points: `R x T x d` executed actions.
        values: Objective value of each executed action.
        normalized: Normalized value of each executed action.
        incumbent_values: Value of the incumbent (posterior-mean argmax) when the
            action was chosen.
        incumbent_normalized: Its normalized value.
        num_preferences: Answered preferences so far (after the trial's iteration).
        num_suggestions: Coactive suggestions so far.
        model: The final batched model.
        extra: Optional `R x T` records (``collapsed`` under reference numerics).
        strategy: Name of the query strategy.
    """

    points: Tensor
    values: Tensor
    normalized: Tensor
    incumbent_values: Tensor
    incumbent_normalized: Tensor
    num_preferences: Tensor
    num_suggestions: Tensor
    model: PreferenceGP | None = None
    extra: dict[str, Tensor] = field(default_factory=dict)
    strategy: str | None = None

    def preference_data(self, run: int) -> PreferenceData:
        """Run ``run``'s feedback as a :class:`~prefopt.data.PreferenceData`.

        The datapoints are the run's model datapoints (the grid, or the registry of
        visited and suggested actions); the comparisons are the answered ones
        (padding rows of weight 0 dropped), with their weights and kinds.

        Raises:
            InputDataError: If the history has no model or ``run`` is out of range.
        """
        if self.model is None:
            raise InputDataError("this History has no model to read the data from")
        R = self.values.shape[0]
        if isinstance(run, bool) or not isinstance(run, int) or not 0 <= run < R:
            raise InputDataError(f"run must be an int in [0, {R}), got {run!r}")
        answered = self.model.weights[run] > 0  # m
        return PreferenceData(
            datapoints=self.model.datapoints[run],
            comparisons=self.model.comparisons[run][answered],
            weights=self.model.weights[run][answered],
            kinds=self.model.kinds[run][answered],
        )


def history_frame(history: History, *, variant: str | None = None) -> pd.DataFrame:
    """Tidy results: one row per run x trial (``trial`` is 1-based).

    Columns ``variant`` (if given) and ``strategy`` (if the history names one)
    come first.
    """
    R, T = history.values.shape
    frame = pd.DataFrame(
        {
            "run": torch.arange(R).repeat_interleave(T).numpy(),
            "trial": torch.arange(1, T + 1).repeat(R).numpy(),
            "value": history.values.reshape(-1).numpy(),
            "normalized_value": history.normalized.reshape(-1).numpy(),
            "incumbent_value": history.incumbent_values.reshape(-1).numpy(),
            "incumbent_normalized_value": history.incumbent_normalized.reshape(-1).numpy(),
            "num_preferences": history.num_preferences.reshape(-1).numpy(),
            "num_suggestions": history.num_suggestions.reshape(-1).numpy(),
        }
    )
    for j in range(history.points.shape[-1]):
        frame[f"x{j}"] = history.points[..., j].reshape(-1).numpy()
    if history.strategy is not None:
        frame.insert(0, "strategy", history.strategy)
    if variant is not None:
        frame.insert(0, "variant", variant)
    return frame
