r"""Dirichlet posterior over tabular transition dynamics.

Each state-action row :math:`p(\cdot | s, a)` has the posterior
:math:`\mathrm{Dirichlet}(\alpha_0 + n_{s,a,\cdot})` with prior concentration
:math:`\alpha_0` (1 in the DPS reference) and observed transition counts
:math:`n`. All rows are sampled at once, as normalized Gamma draws.

``torch.distributions.Dirichlet`` and ``Gamma`` take no generator; the kernel
they call, ``torch._standard_gamma``, does, so it is used directly to keep every
draw on the caller's generator.
"""

from __future__ import annotations

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.random import RunGenerators

__all__ = ["add_transition_counts", "sample_dirichlet_dynamics"]


def sample_dirichlet_dynamics(
    counts: Tensor,
    num_samples: int,
    *,
    prior: float = 1.0,
    generator: RunGenerators | torch.Generator | None = None,
) -> Tensor:
    r"""Sample transition tensors from the Dirichlet posterior.

    Args:
        counts: `runs x S x A x S` observed transition counts (float64, >= 0).
        num_samples: Samples per run.
        prior: Dirichlet prior concentration :math:`\alpha_0 > 0`.
        generator: Per-run generators (run ``r`` drawn from generator ``r``), one
            generator for the whole batch, or ``None``.

    Returns:
        `runs x num_samples x S x A x S` transition tensors whose rows sum to 1.

    Raises:
        InputDataError: On negative counts or a non-positive prior.
    """
    if counts.dim() != 4:
        raise InputDataError(f"counts must be `runs x S x A x S`, got {tuple(counts.shape)}")
    if (counts < 0).any():
        raise InputDataError("transition counts must be non-negative")
    if not prior > 0:
        raise InputDataError(f"prior must be positive, got {prior}")
    conc = (counts + prior).unsqueeze(1).expand(-1, num_samples, -1, -1, -1)
    if isinstance(generator, RunGenerators):
        g = generator.standard_gamma(conc.contiguous())
    else:
        g = torch._standard_gamma(conc.contiguous(), generator=generator)
    # Gamma draws with shape >= 1 are positive; guard against underflow anyway
    g = g.clamp_min(torch.finfo(torch.float64).tiny)
    return g / g.sum(-1, keepdim=True)


def add_transition_counts(
    counts: Tensor, states: Tensor, actions: Tensor, next_states: Tensor
) -> Tensor:
    r"""Add observed transitions to the counts.

    Args:
        counts: `runs x S x A x S` counts.
        states: `runs x n` long states :math:`s_t`.
        actions: `runs x n` long actions :math:`a_t`.
        next_states: `runs x n` long next states :math:`s_{t+1}`.

    Returns:
        The updated `runs x S x A x S` counts (a new tensor).
    """
    runs, S, A, _ = counts.shape
    flat = (states * A + actions) * S + next_states  # runs x n
    out = counts.reshape(runs, S * A * S).clone()
    out.scatter_add_(-1, flat, torch.ones_like(flat, dtype=counts.dtype))
    return out.reshape(runs, S, A, S)
