r"""Random draws from one generator, or from one generator per run.

Batched studies stack independent runs along a leading ``runs`` dimension. If all
runs drew from one generator, the numbers a run receives would depend on the
other runs in the batch. With :class:`RunGenerators` every run owns a
``torch.Generator`` and each run's slice is drawn from its own generator (a
short Python loop over runs that only calls the random kernels; the arithmetic
stays batched), so a run of a batch equals the same run alone.

Every stochastic function of prefopt accepts ``generator: torch.Generator |
RunGenerators | None`` and draws through :func:`randn`, :func:`rand` and
:func:`randint`, naming which dimension is the run dimension. ``None`` uses
torch's global generator; anything else (an int seed) is refused here with an
:class:`~prefopt.exceptions.InputDataError`: public entry points turn a seed into
a generator once (:func:`prefopt.validation.as_generator`), since a seed turned
into a generator at every draw would repeat the same numbers.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError

__all__ = [
    "GeneratorLike",
    "RunGenerators",
    "make_run_generators",
    "rand",
    "randint",
    "randn",
    "randn_where",
]


class RunGenerators:
    """One ``torch.Generator`` per run."""

    def __init__(self, generators: Sequence[torch.Generator]) -> None:
        """Wrap the generators (run ``r`` draws from ``generators[r]``)."""
        gens = list(generators)
        if not gens or not all(isinstance(g, torch.Generator) for g in gens):
            raise InputDataError("RunGenerators needs a non-empty list of torch.Generator")
        self.generators = gens

    @classmethod
    def from_seeds(cls, seeds: Sequence[int]) -> RunGenerators:
        """One CPU generator per seed.

        Args:
            seeds: Integer seeds in ``[0, 2^64)`` (Python or numpy ints, a numpy
                array or an integer tensor), one per run.

        Raises:
            InputDataError: On a string or another non-sequence, or a seed that
                is not such an integer (a float, a bool, a negative or a 65-bit
                number).
        """
        from prefopt.validation import check_seed

        if isinstance(seeds, Tensor):
            if seeds.is_floating_point() or seeds.is_complex() or seeds.dtype == torch.bool:
                raise InputDataError(f"seeds must be integers, got a {seeds.dtype} tensor")
            seeds = seeds.reshape(-1).tolist()
        elif type(seeds).__module__ == "numpy" and hasattr(seeds, "tolist"):  # an array
            seeds = seeds.tolist() if getattr(seeds, "ndim", 0) else [seeds.tolist()]
        if isinstance(seeds, str | bytes) or not isinstance(seeds, Sequence):
            raise InputDataError(
                f"seeds must be a sequence of integer seeds, got {type(seeds).__name__} {seeds!r}"
            )
        checked = [check_seed(s, f"seeds[{i}]") for i, s in enumerate(seeds)]
        return cls([torch.Generator().manual_seed(s) for s in checked])

    def __len__(self) -> int:
        return len(self.generators)

    def __getitem__(self, index: int) -> torch.Generator:
        return self.generators[index]

    def rand(self, *shape: int) -> Tensor:
        """`runs x *shape` uniform draws (float64)."""
        return rand((len(self), *shape), self)

    def randn(self, *shape: int) -> Tensor:
        """`runs x *shape` standard normal draws (float64)."""
        return randn((len(self), *shape), self)

    def standard_gamma(self, concentration: Tensor) -> Tensor:
        """Gamma(concentration, rate 1) draws, run ``r`` from generator ``r``.

        Args:
            concentration: `runs x ...` positive float64 shapes.
        """
        if concentration.shape[0] != len(self):
            raise InputDataError(
                f"concentration must be `runs x ...` with runs={len(self)}, got shape "
                f"{tuple(concentration.shape)}"
            )
        # torch.distributions.Gamma takes no generator; the kernel it calls does
        return torch.stack(
            [torch._standard_gamma(c, generator=g) for c, g in zip(concentration, self.generators)]
        )


GeneratorLike = torch.Generator | RunGenerators | None


def make_run_generators(
    runs: int, generator: GeneratorLike | Sequence[torch.Generator] = None
) -> RunGenerators:
    """Per-run generators: given as a sequence, taken from a :class:`RunGenerators`,
    or seeded from one generator or an int seed (``runs`` seeds drawn from it; 0 if None).

    Raises:
        InputDataError: On a bad ``runs``, a seed outside ``[0, 2^64)``, a sequence
            of the wrong length, or another type of generator.
    """
    if not isinstance(runs, int) or isinstance(runs, bool) or runs < 1:
        raise InputDataError(f"runs must be a positive int, got {runs!r}")
    if isinstance(generator, int) and not isinstance(generator, bool):  # a seed
        from prefopt.validation import as_generator

        generator = as_generator(generator)
    if isinstance(generator, RunGenerators | list | tuple):
        gens = RunGenerators(list(generator))  # type: ignore[arg-type]
        if len(gens) != runs:
            raise InputDataError(f"expected {runs} generators (one per run), got {len(gens)}")
        return gens
    if generator is not None and not isinstance(generator, torch.Generator):
        _check_generator(generator)
    base = generator if isinstance(generator, torch.Generator) else torch.Generator().manual_seed(0)
    seeds = torch.randint(0, 2**62, (runs,), generator=base).tolist()
    return RunGenerators.from_seeds(seeds)


def _check_generator(generator: object) -> None:
    """Refuse anything but a generator, per-run generators or ``None`` (e.g. an int seed)."""
    if generator is not None and not isinstance(generator, torch.Generator | RunGenerators):
        raise InputDataError(
            "generator must be a torch.Generator, a RunGenerators or None, got "
            f"{type(generator).__name__} {generator!r} (public functions turn an int seed "
            "into a generator once: prefopt.validation.as_generator)"
        )


def _per_run(draw, shape: tuple[int, ...], generator: RunGenerators, run_dim: int) -> Tensor:
    if len(shape) <= run_dim or shape[run_dim] != len(generator):
        if len(generator) == 1:  # one run: draw the whole tensor from it
            return draw(shape, generator[0])
        raise InputDataError(
            f"RunGenerators of {len(generator)} runs cannot draw shape {shape} with "
            f"the run dimension at {run_dim}"
        )
    inner = shape[:run_dim] + shape[run_dim + 1 :]
    return torch.stack([draw(inner, g) for g in generator.generators], dim=run_dim)


def _floats(fn, shape: Sequence[int], generator: GeneratorLike, run_dim: int, dtype) -> Tensor:
    shape = tuple(shape)
    _check_generator(generator)
    if isinstance(generator, RunGenerators):
        return _per_run(lambda s, g: fn(s, generator=g, dtype=dtype), shape, generator, run_dim)
    return fn(shape, generator=generator, dtype=dtype)


def randn(
    shape: Sequence[int],
    generator: GeneratorLike,
    *,
    run_dim: int = 0,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Standard normals of ``shape``; with :class:`RunGenerators`, ``shape[run_dim]`` is runs."""
    return _floats(torch.randn, shape, generator, run_dim, dtype)


def rand(
    shape: Sequence[int],
    generator: GeneratorLike,
    *,
    run_dim: int = 0,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Uniforms on [0, 1) of ``shape`` (see :func:`randn`)."""
    return _floats(torch.rand, shape, generator, run_dim, dtype)


def randint(
    low: int, high: int, shape: Sequence[int], generator: GeneratorLike, *, run_dim: int = 0
) -> Tensor:
    """Integers in ``[low, high)`` of ``shape`` (see :func:`randn`)."""
    shape = tuple(shape)
    _check_generator(generator)
    if isinstance(generator, RunGenerators):
        return _per_run(
            lambda s, g: torch.randint(low, high, s, generator=g), shape, generator, run_dim
        )
    return torch.randint(low, high, shape, generator=generator)


def randn_where(
    mask: Tensor, num_samples: int, generator: GeneratorLike, *, dtype: torch.dtype = torch.float64
) -> Tensor:
    r"""`num_samples x mask.shape` normals where ``mask`` is True, zeros elsewhere.

    Only the True entries consume random numbers (per run, in order), so the draws
    of a run do not depend on padding that batching adds around it.

    Args:
        mask: `runs x n` (or `n`) bool.
        num_samples: ``s``.
        generator: One generator or per-run generators.
    """
    _check_generator(generator)
    if bool(mask.all()):  # nothing to skip: one draw per run, in the same order
        return randn((num_samples, *mask.shape), generator, run_dim=1, dtype=dtype)
    out = torch.zeros(num_samples, *mask.shape, dtype=dtype)
    if mask.numel() == 0:
        return out
    if mask.dim() == 1:
        mask = mask.unsqueeze(0)
        view = out.unsqueeze(1)
    else:
        view = out
    rows = mask.reshape(-1, mask.shape[-1])
    flat = view.reshape(num_samples, -1, mask.shape[-1])
    gens = generator.generators if isinstance(generator, RunGenerators) else None
    if gens is not None and len(gens) not in (1, rows.shape[0]):
        raise InputDataError(f"{len(gens)} generators for {rows.shape[0]} runs")
    for r, k in enumerate(rows.sum(-1).tolist()):  # (the counts in one sync)
        if k == 0:
            continue
        g = gens[r if len(gens) > 1 else 0] if gens is not None else generator
        assert g is None or isinstance(g, torch.Generator)
        flat[:, r, rows[r]] = torch.randn(num_samples, k, generator=g, dtype=dtype)
    return out
