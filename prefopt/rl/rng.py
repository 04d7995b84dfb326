r"""One random stream per run (see :mod:`prefopt.random`, re-exported here).

Every run of a batched RL study owns a :class:`torch.Generator`, so a batched
study equals a loop of single runs under the same seeds.
"""

from __future__ import annotations

from prefopt.random import RunGenerators, make_run_generators

__all__ = ["RunGenerators", "make_run_generators"]
