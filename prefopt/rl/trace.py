r"""What a batch of learning runs produced, and its tidy table.

Regret is exact: each executed policy is evaluated on the true MDP, and the
regret of a trajectory is :math:`V^* - V^{\pi}` from the initial distribution
(its expectation equals the reference's :math:`V^* - \text{realized return}`).
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd
import torch
from torch import Tensor

__all__ = ["RLTrace"]


@dataclass(frozen=True)
class RLTrace:
    """Per-iteration results of `runs` learning runs.

    Attributes:
        returns: `runs x T x k` realized returns of the `k` trajectories rolled
            out per iteration (2 for DPS and EPMC, 1 for PSRL).
        values: `runs x T x k` exact expected returns of the executed policies.
        optimal: `runs` optimal expected return.
        method: Label of the algorithm.
    """

    returns: Tensor
    values: Tensor
    optimal: Tensor
    method: str = "dps"

    @property
    def runs(self) -> int:
        """The number of runs."""
        return self.returns.shape[0]

    @property
    def iterations(self) -> int:
        """The number of iterations ``T``."""
        return self.returns.shape[1]

    @property
    def per_iteration(self) -> int:
        """Trajectories per iteration ``k``."""
        return self.returns.shape[2]

    def regret(self) -> Tensor:
        """`runs x T` exact regret of each iteration (summed over its trajectories)."""
        return (self.optimal.reshape(-1, 1, 1) - self.values).sum(-1)

    def to_frame(self, run_offset: int = 0) -> pd.DataFrame:
        """Tidy table: one row per run and iteration.

        Columns: ``run``, ``iteration`` (from 1), ``trajectories`` (cumulative
        count), ``return`` (mean realized return of the iteration's
        trajectories), ``expected_return`` (mean exact value of its policies),
        ``regret`` (exact, summed over its trajectories), ``cumulative_regret``.
        """
        R, T, k = self.returns.shape
        regret = self.regret()
        it = torch.arange(1, T + 1).expand(R, T)
        run = (torch.arange(R) + run_offset).unsqueeze(-1).expand(R, T)
        return pd.DataFrame(
            {
                "run": run.reshape(-1).numpy(),
                "iteration": it.reshape(-1).numpy(),
                "trajectories": (k * it).reshape(-1).numpy(),
                "return": self.returns.mean(-1).reshape(-1).numpy(),
                "expected_return": self.values.mean(-1).reshape(-1).numpy(),
                "regret": regret.reshape(-1).numpy(),
                "cumulative_regret": regret.cumsum(-1).reshape(-1).numpy(),
            }
        )
