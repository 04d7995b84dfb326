r"""One random stream per run, so that a batched study equals a loop of single runs.

Batched simulation studies stack many independent runs along a leading
``runs`` dimension. If all runs drew from one generator, the numbers a run
receives would depend on how many other runs are in the batch. Instead every
run owns a :class:`torch.Generator`; :class:`RunGenerators` draws each run's
slice from its own generator (a short Python loop over runs that only calls the
random-number kernels; all arithmetic stays batched).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError

__all__ = ["RunGenerators", "make_run_generators"]


def make_run_generators(
    runs: int,
    generator: torch.Generator | Sequence[torch.Generator] | None = None,
) -> RunGenerators:
    r"""Build one generator per run.

    Args:
        runs: The number of runs (``>= 1``).
        generator: Either one generator per run (used as given, so run ``r`` of a
            batch equals a single run with ``generator[r]``), a single generator
            from which ``runs`` seeds are drawn, or ``None`` (fresh seeds from a
            generator seeded with 0).

    Returns:
        The per-run generators.

    Raises:
        InputDataError: If ``runs < 1`` or the sequence has the wrong length.
    """
    if not isinstance(runs, int) or runs < 1:
        raise InputDataError(f"runs must be a positive int, got {runs!r}")
    if isinstance(generator, Sequence):
        gens = list(generator)
        if len(gens) != runs:
            raise InputDataError(
                f"expected {runs} generators (one per run), got {len(gens)}"
            )
        if not all(isinstance(g, torch.Generator) for g in gens):
            raise InputDataError("every entry of `generator` must be a torch.Generator")
        return RunGenerators(gens)
    base = generator if generator is not None else torch.Generator().manual_seed(0)
    seeds = torch.randint(0, 2**62, (runs,), generator=base).tolist()
    return RunGenerators([torch.Generator().manual_seed(int(s)) for s in seeds])


class RunGenerators:
    r"""A generator per run; every draw returns a `runs x ...` tensor."""

    def __init__(self, generators: Sequence[torch.Generator]) -> None:
        """Wrap the generators.

        Args:
            generators: One :class:`torch.Generator` per run.
        """
        self.generators = list(generators)

    @classmethod
    def from_seeds(cls, seeds: Sequence[int]) -> RunGenerators:
        """One CPU generator per seed (run ``r`` uses ``manual_seed(seeds[r])``)."""
        return cls([torch.Generator().manual_seed(int(s)) for s in seeds])

    def __len__(self) -> int:
        return len(self.generators)

    def __getitem__(self, index: int) -> RunGenerators:
        """The generator of one run, as a one-run :class:`RunGenerators`."""
        return RunGenerators([self.generators[index]])

    def rand(self, *shape: int) -> Tensor:
        """`runs x shape` float64 uniforms on ``[0, 1)``."""
        return torch.stack(
            [
                torch.rand(shape, generator=g, dtype=torch.float64)
                for g in self.generators
            ]
        )

    def randn(self, *shape: int) -> Tensor:
        """`runs x shape` float64 standard normals."""
        return torch.stack(
            [
                torch.randn(shape, generator=g, dtype=torch.float64)
                for g in self.generators
            ]
        )

    def standard_gamma(self, concentration: Tensor) -> Tensor:
        """Gamma(concentration, rate 1) draws.

        Args:
            concentration: `runs x ...` positive float64 shapes.

        Returns:
            `runs x ...` draws, run ``r`` from generator ``r``.
        """
        if concentration.shape[0] != len(self.generators):
            raise InputDataError(
                f"concentration must be `runs x ...` with runs={len(self.generators)}, "
                f"got shape {tuple(concentration.shape)}"
            )
        return torch.stack(
            [
                torch._standard_gamma(c, generator=g)
                for c, g in zip(concentration, self.generators, strict=True)
            ]
        )
