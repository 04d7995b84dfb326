r"""Warm starts of the Newton solver: chord steps, a rescaled start, a bordered factor.

Each reuses a previous mode (nearby hyperparameters, or fewer comparisons) so
that :func:`~prefopt.models.laplace.solver.find_mode` reaches the same mode
with fewer factorizations.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from prefopt.models.laplace.state import (
    LaplaceState,
    _max_abs,
    _mv,
    _psi,
    _safe_sqrt,
    chol_solve,
)
from prefopt.models.likelihoods import ComparisonLikelihood


def _not_lower(new: Tensor, old: Tensor) -> bool:
    """Whether ``new`` is finite and not below ``old`` (to rounding) for every batch member."""
    if new.numel() == 1:
        n, o = float(new), float(old)
        return math.isfinite(n) and n >= o - 1e-12 * abs(o)
    return bool((torch.isfinite(new) & (new >= old - 1e-12 * old.abs())).all())


def _chord_steps(
    M: Tensor,
    previous: LaplaceState,
    likelihood: ComparisonLikelihood,
    weights: Tensor,
    beta: Tensor,
    tol: float,
    max_steps: int = 15,
    rate: float = 0.5,
    max_remaining: float = 8.0,
    psi: Tensor | None = None,
) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor, Tensor]]:
    r"""Chord iterations for the stationarity condition, with a previous mode's factor.

    Solves :math:`F(\beta) = w \odot (\log g)'(M\beta) - \beta = 0` with the
    Newton step of the *previous* problem,
    :math:`\Delta\beta = (I + \tilde\Lambda \tilde M)^{-1} F
    = F - \tilde S \tilde B^{-1} \tilde S \tilde M F`, which costs two
    triangular solves instead of a Cholesky factorization. Near the previous
    hyperparameters (the late iterations of a fit) it contracts by 10-100x per
    step; it stops as soon as a step contracts the residual by less than ``rate``,
    or when, at the contraction observed, more than ``max_remaining`` further
    steps would be needed to reach ``tol`` (Newton, whose step costs about four
    chord steps, converges quadratically from there: a few percent faster fits
    in ``benchmarks/bench_preference_gp.py``); the caller's Newton iterations
    then take over from the best point.

    With ``psi`` (`batch`, :math:`\Psi` at ``beta``) a step is also kept only if it
    does not lower :math:`\Psi`, so that iterations mixed with damped Newton steps
    stay monotone (:func:`find_mode`'s reuse of each Newton factor).

    Returns:
        ``(beta, z, terms)``: the best iterate (smallest residual), `batch x m`, its
        ``z = M beta`` and the link terms at ``z``.
    """
    M_old, s, L, Q = previous.gram, previous.sqrt_lam, previous.chol, previous.dual_cov
    assert M_old is not None

    def residual(b: Tensor) -> tuple[Tensor, Tensor, Tensor, tuple[Tensor, Tensor, Tensor]]:
        z = _mv(M, b)
        terms = likelihood.mode_terms(z)
        F = weights * terms[1] - b
        return F, _max_abs(F) / (1.0 + _max_abs(b)), z, terms

    F, r, z, terms = residual(beta)
    for _ in range(max_steps):
        if float(r.max()) <= tol:
            break
        MF = _mv(M_old, F)  # batch x m
        if Q is not None:
            trial = beta + F - _mv(Q, MF)
        else:
            trial = beta + F - s * chol_solve((s * MF).unsqueeze(-1), L).squeeze(-1)
        F_t, r_t, z_t, terms_t = residual(trial)
        psi_t = None if psi is None else _psi(trial, z_t, weights, terms_t[0])
        if r_t.numel() == 1:  # one problem: the tests on floats
            rt, r0 = float(r_t), float(r)
            ok = rt <= rate * r0 or rt <= tol
            worst, contraction = rt, (rt / max(r0, 1e-300) if rt > tol else 0.0)
        else:
            ok = bool(((r_t <= rate * r) | (r_t <= tol)).all())
            open_ = r_t > tol  # the batch members still to converge contract by <= rate
            worst = float(r_t.max())
            contraction = float(torch.where(open_, r_t / r.clamp_min(1e-300), 0.0).max())
        if psi is not None:
            assert psi_t is not None
            ok = ok and _not_lower(psi_t, psi)
        if not ok:
            break  # not contracting fast enough (or not finite): leave it to Newton
        psi = psi_t
        beta, F, r, z, terms = trial, F_t, r_t, z_t, terms_t
        if (
            worst > tol
            and contraction > 0.0
            and (math.log(tol / worst) / math.log(contraction) > max_remaining)
        ):
            break  # slow: Newton from here
    return beta, z, terms


_RAY = (0.0, *(2.0 ** (k / 2) for k in range(-12, 3)))  # 0 and 2^-6 ... 2


def _ray_start(
    beta: Tensor,
    z: Tensor,
    likelihood: ComparisonLikelihood,
    weights: Tensor,
) -> tuple[Tensor, Tensor]:
    r"""The best multiple :math:`\alpha\beta` of a warm start on a grid of :math:`\alpha`.

    After a large change of the hyperparameters the previous mode can be a poor
    start (its :math:`z = M\beta` far too large: :math:`\Psi` in the thousands where
    the mode has tens); :math:`\Psi(\alpha\beta) = -\tfrac12\alpha^2 \beta^\top z +
    \sum w \log g(\alpha z)` costs one link evaluation per :math:`\alpha`, all in
    one call. :math:`\alpha = 1` (no change) and :math:`0` (a cold start) are on
    the grid.

    Returns:
        ``(alpha beta, alpha z)`` per batch element, `batch x m` each.
    """
    alphas = torch.tensor(_RAY, dtype=z.dtype, device=z.device).view(-1, *([1] * z.dim()))
    az = alphas * z  # r x batch x m
    psi = -0.5 * alphas.squeeze(-1) ** 2 * (beta * z).sum(-1) + (
        weights * likelihood.link_terms(az)[0]
    ).sum(-1)  # r x batch
    psi = torch.where(torch.isfinite(psi), psi, -torch.inf)
    best = alphas.view(-1)[psi.argmax(0)].unsqueeze(-1)  # batch x 1
    return best * beta, best * z


def _bordered(
    previous: LaplaceState,
    M: Tensor,
    likelihood: ComparisonLikelihood,
    weights: Tensor,
    init: Tensor,
) -> LaplaceState | None:
    r"""``previous``, a mode of the leading ``m0`` comparisons, extended to all ``m``.

    With the new rows' curvature :math:`s_n` at ``init`` and the previous one
    :math:`s_o`, the factor of
    :math:`\tilde B = I + \tilde S M \tilde S`, :math:`\tilde S = \mathrm{diag}(s_o, s_n)`,
    whose leading block is ``previous``'s :math:`B` (when ``M``'s leading block is
    ``previous.gram``), is the previous factor bordered by
    :math:`\ell = s_n M_{no} s_o L_0^{-\top}` and the Cholesky factor of
    :math:`I + s_n M_{nn} s_n - \ell\ell^\top`: `m0^2 k` work for ``k`` new rows,
    not a factorization. Its chord steps (:func:`_chord_steps`) then solve the
    new problem when a few comparisons were appended (a preference loop's next
    iteration). ``None`` if the shapes do not fit or the border is not positive
    definite.
    """
    m0, m = previous.sqrt_lam.shape[-1], M.shape[-1]
    batch = M.shape[:-2]
    if not (
        0 < m0 < m
        and previous.chol.shape == (*batch, m0, m0)
        and previous.sqrt_lam.shape[:-1] == batch
        and init.shape == (*batch, m)
    ):
        return None
    L0, s_o = previous.chol, previous.sqrt_lam
    z_n = _mv(M[..., m0:, :], init)  # batch x k
    s_n = _safe_sqrt(weights[..., m0:] * likelihood.link_terms(z_n)[2])
    C = M[..., m0:, :m0] * s_n.unsqueeze(-1) * s_o.unsqueeze(-2)  # batch x k x m0
    ell = torch.linalg.solve_triangular(L0.mT, C, upper=True, left=False)  # C L0^-T
    D = M[..., m0:, m0:] * s_n.unsqueeze(-1) * s_n.unsqueeze(-2) - ell @ ell.mT
    D.diagonal(dim1=-2, dim2=-1).add_(1.0)
    delta, info = torch.linalg.cholesky_ex(D)
    if int(info.max()) > 0:
        return None
    L = M.new_zeros(*batch, m, m)
    L[..., :m0, :m0] = L0
    L[..., m0:, :m0] = ell
    L[..., m0:, m0:] = delta
    return LaplaceState(init, init, torch.cat([s_o, s_n], -1), L, gram=M)
