r"""Opt-in reproduction of a numerical failure of the reference CoSpar code.

The reference CoSpar code (``ernovoseller/CoSpar``, ``Preference_GP_learning.py``,
``feedback``) finds the MAP with scipy's L-BFGS-B started at :math:`f = 0`,
with the objective :math:`-\sum_k \log \Phi(z_k)` computed as
``np.log(norm.cdf(z))``. L-BFGS-B's first trial point is the unit step
:math:`f_1 = \mathrm{net} / \|\mathrm{net}\|_2` along the negative gradient,
where :math:`\mathrm{net}_i` is item :math:`i`'s number of wins minus losses.
If at :math:`f_1` some comparison has
:math:`z_k = (f_{1,w_k} - f_{1,l_k}) / s_k < -Z_U`,
:math:`Z_U = \sqrt{2 \ln \mathrm{DBL\_MAX}} \approx 37.68`, then
``norm.cdf(z_k)`` is exactly 0, the objective is infinite, the line search
falls back to a zero step and L-BFGS-B reports success at :math:`f = 0`. The
reference then samples from the Laplace approximation *at* :math:`f = 0` (mean
0, curvature of the likelihood at :math:`z = 0`) instead of at the MAP.

With the CoSpar presets (:math:`s = \sqrt 2 \cdot 0.01`) this happens when an
incumbent that has collected most of the net wins loses a comparison; it never
happens before about 80 trials, and once a run has collapsed its nearly random
new comparisons rarely undo it. It explains the reference's lower late means
in the 2-D study (e.g. ``n1_b1`` at trial 150: 0.890 shipped against about 0.97
for an exact solver). ``tests/experiments/test_reference_numerics.py`` checks
the underflow constant against scipy's ``norm.cdf`` and the rule on hand-made
histories.

:func:`collapsed` evaluates the rule per run; :func:`apply_reference_numerics`
replaces the Laplace state of the collapsed runs of a model by the state at
:math:`f = 0`. This is a *reproduction* mode for comparing against the
published numbers, not a recommended setting.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from prefopt.models import PreferenceGP
from prefopt.models.laplace import LaplaceState, state_at

__all__ = ["Z_UNDERFLOW", "apply_reference_numerics", "collapsed"]

#: The most negative ``z`` with ``norm.cdf(z) > 0`` in float64: sqrt(2 ln DBL_MAX).
Z_UNDERFLOW = math.sqrt(2.0 * math.log(torch.finfo(torch.float64).max))


def collapsed(comparisons: Tensor, weights: Tensor, scale: Tensor, num_items: int) -> Tensor:
    r"""Whether the reference L-BFGS-B fit would stop at :math:`f = 0`, per run.

    Args:
        comparisons: `batch x m x 2` ``[winner, loser]`` indices.
        weights: `batch x m` weights (only comparisons with weight > 0 count).
        scale: `batch x m` link scales :math:`s_k` (``likelihood.scale(kinds)``).
        num_items: Number of items the indices refer to.

    Returns:
        `batch` bool.
    """
    active = weights > 0
    if active.shape[-1] == 0:
        return torch.zeros(active.shape[:-1], dtype=torch.bool, device=active.device)
    w, l_ = comparisons[..., 0], comparisons[..., 1]
    one = active.to(torch.float64)
    net = torch.zeros(*w.shape[:-1], num_items, dtype=torch.float64, device=w.device)
    net.scatter_add_(-1, w, one).scatter_add_(-1, l_, -one)  # wins - losses
    norm = net.norm(dim=-1, keepdim=True)  # batch x 1
    gap = (net.gather(-1, l_) - net.gather(-1, w)) / scale  # batch x m
    z_min = torch.where(active, gap, torch.zeros_like(gap)).amax(-1, keepdim=True)
    return ((norm > 0) & (z_min > Z_UNDERFLOW * norm)).squeeze(-1)


def apply_reference_numerics(model: PreferenceGP, num_items: int) -> Tensor:
    """Give the collapsed runs of ``model`` the Laplace state at ``f = 0``.

    Args:
        model: A (batched) CoSpar model; its comparisons index ``num_items`` items.
        num_items: Size of the index space (the grid).

    Returns:
        `batch` bool, the runs that collapsed.
    """
    scale = model.likelihood.scale(model.kinds).to(model.datapoints)
    mask = collapsed(model.comparisons, model.weights, scale, num_items)
    if not bool(mask.any()):
        return mask
    with torch.no_grad():
        exact = model.laplace_state()
        M = exact.gram
        assert M is not None
        beta = torch.where(mask.unsqueeze(-1), torch.zeros_like(exact.beta), exact.beta)
        at = state_at(M, beta, model.likelihood, model.weights)
        model.replace_laplace_state(
            LaplaceState(at.beta, at.z, at.sqrt_lam, at.chol, exact.num_iter, exact.converged, M)
        )
    return mask
