r"""The damped Newton solver for the Laplace mode in the dual variable.

See :mod:`prefopt.models.laplace` for the iteration; warm starts live in
:mod:`.warm_start`.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from prefopt.exceptions import ConvergenceWarning
from prefopt.models.laplace.state import (
    LaplaceState,
    _cholesky_B,
    _cholesky_B_low,
    _max_abs,
    _mv,
    _psi,
    _safe_sqrt,
    chol_solve,
)
from prefopt.models.laplace.warm_start import _bordered, _chord_steps, _not_lower, _ray_start
from prefopt.models.likelihoods import ComparisonLikelihood

__all__ = ["differentiable_state", "find_mode", "newton_step", "pairwise_gp_state", "state_at"]


def _flat(gain: Tensor, psi: Tensor) -> bool:
    r"""Whether every gain of :math:`\Psi` is at its floating-point resolution."""
    if gain.numel() == 1:
        return float(gain) <= 1e-15 * (1.0 + abs(float(psi)))
    return bool((gain <= 1e-15 * (1.0 + psi.abs())).all())


def newton_step(
    M: Tensor, beta: Tensor, likelihood: ComparisonLikelihood, weights: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    r"""One full Newton step in the dual variable (differentiable).

    Args:
        M: `batch x m x m` Gram matrix :math:`\tilde A K \tilde A^\top`.
        beta: `batch x m` current dual variable.
        likelihood: Supplies :meth:`~ComparisonLikelihood.mode_terms`.
        weights: `batch x m` observation weights.

    Returns:
        ``(beta_new, residual, L)``: the Newton iterate, the stationarity residual
        :math:`w \odot (\log g)'(z) - \beta` at the *input* ``beta``, and the
        Cholesky factor of :math:`B` at the input.
    """
    z = (M @ beta.unsqueeze(-1)).squeeze(-1)  # batch x m
    _, g1, g2 = likelihood.mode_terms(z)
    lam = weights * g2
    sqrt_lam = _safe_sqrt(lam)
    L = _cholesky_B(M, sqrt_lam)
    c = lam * z + weights * g1  # batch x m
    Mc = M @ c.unsqueeze(-1)  # batch x m x 1
    corr = chol_solve(sqrt_lam.unsqueeze(-1) * Mc, L)  # batch x m x 1
    beta_new = c - sqrt_lam * corr.squeeze(-1)
    return beta_new, weights * g1 - beta, L


def _converged(resid: Tensor, beta: Tensor, tol: float) -> bool:
    """Whether ``max |resid| <= tol (1 + max |beta|)`` for every batch element."""
    r, b = _max_abs(resid), _max_abs(beta)
    if r.numel() == 1:
        return float(r) <= tol * (1.0 + float(b))
    return bool((r <= tol * (1.0 + b)).all())


def _backtrack(
    beta: Tensor,
    z: Tensor,
    psi: Tensor,
    d_beta: Tensor,
    d_z: Tensor,
    likelihood: ComparisonLikelihood,
    weights: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """Step halving along a Newton direction, per batch element, until Psi does not drop."""
    t = torch.ones_like(psi)
    accepted = torch.zeros_like(psi, dtype=torch.bool)
    new_beta, new_z, new_psi = beta, z, psi
    for _ in range(40):
        tb, tz = beta + t.unsqueeze(-1) * d_beta, z + t.unsqueeze(-1) * d_z
        psi_t = _psi(tb, tz, weights, likelihood.link_terms(tz)[0])
        ok = ~accepted & torch.isfinite(psi_t) & (psi_t >= psi - 1e-12 * psi.abs())
        new_beta = torch.where(ok.unsqueeze(-1), tb, new_beta)
        new_z = torch.where(ok.unsqueeze(-1), tz, new_z)
        new_psi = torch.where(ok, psi_t, new_psi)
        accepted = accepted | ok
        if bool(accepted.all()):
            break
        t = torch.where(accepted, t, 0.5 * t)
    return new_beta, new_z, new_psi


def find_mode(
    M: Tensor,
    likelihood: ComparisonLikelihood,
    weights: Tensor,
    *,
    init: Tensor | None = None,
    tol: float = 1e-10,
    max_iter: int = 100,
    previous: LaplaceState | None = None,
    reuse_factor_above: int = 500,
) -> LaplaceState:
    r"""Find the Laplace mode by damped Newton in the dual variable (no autograd).

    Args:
        M: `batch x m x m` Gram matrix ``obs.gram(K)``.
        likelihood: The link (scales must already be folded into ``M``).
        weights: `batch x m` non-negative observation weights (0 = padding).
        init: `batch x m` warm start (default zeros, i.e. :math:`f = 0`).
        tol: Stop when :math:`\max |w (\log g)'(z) - \beta| \le tol (1 + \max|\beta|)`.
        max_iter: Newton iteration limit (a :class:`ConvergenceWarning` is issued
            if it is reached).
        previous: The state of the same comparisons under other (nearby)
            hyperparameters, e.g. the last evaluation of a fit, or of the leading
            comparisons of these (answers appended since; its factor is then
            bordered with the new rows, :func:`_bordered`). Its factor drives
            cheap chord steps from ``init`` before any Newton step; the mode found
            is the same (to ``tol``), only the work differs.
        reuse_factor_above: From this many observations on, factorizations
            dominate the cost, and each Newton step saves on them: its direction
            comes from a float32 factor where that is accurate to 1e-3
            (:func:`_cholesky_B_low`; every iterate is still tested in float64,
            and the returned factor is float64), and it is followed by up to ten
            chord steps with its factor, kept only while they raise the objective
            and halve the residual, and stopped when, at the contraction seen,
            more than six more would be needed (a Shamanskii method).

    Returns:
        The :class:`LaplaceState` at the mode (detached).
    """
    M = M.detach()
    weights = weights.detach().to(M)
    batch = torch.broadcast_shapes(M.shape[:-2], weights.shape[:-1])
    M = M.expand(*batch, *M.shape[-2:])
    weights = weights.expand(*batch, weights.shape[-1])
    m = M.shape[-1]
    beta = torch.zeros(*batch, m, dtype=M.dtype, device=M.device)
    if init is not None:
        beta = beta + init.detach().to(M)
    converged = m == 0
    num_iter = num_flat = 0
    solved: LaplaceState | None = None  # set when ``previous`` is this very problem, solved
    with torch.no_grad():
        bordered = previous is not None and init is not None and previous.sqrt_lam.shape[-1] < m
        if bordered:
            assert previous is not None
            previous = _bordered(previous, M, likelihood, weights, beta)
        if (
            previous is not None
            and previous.gram is not None
            and init is not None
            and m > 0
            and previous.chol.shape == M.shape
            and previous.sqrt_lam.shape == beta.shape
        ):
            start = beta
            beta, z, (log_g, g1, g2) = _chord_steps(M, previous, likelihood, weights, beta, tol)
            if _converged(weights * g1 - beta, beta, tol):
                # the previous problem itself, already solved (e.g. a fit's first evaluation
                # at the hyperparameters of the model's cached mode): its factor is this one's
                same = (
                    not bordered  # (its leading block need not be this M's)
                    and beta is start
                    and torch.equal(beta, previous.beta)
                    and torch.equal(
                        (weights * likelihood.link_terms(z)[2]).sqrt(), previous.sqrt_lam
                    )
                    and torch.equal(M, previous.gram)
                )
                solved = previous if same else None
            else:
                # the hyperparameters jumped (chord steps stalled): rescale the start
                beta, z = _ray_start(beta, z, likelihood, weights)
                log_g, g1, g2 = likelihood.mode_terms(z)
        else:
            z = _mv(M, beta)  # batch x m
            log_g, g1, g2 = likelihood.mode_terms(z)
        exact = True  # z (and the link terms) are exactly those of M beta
        psi = _psi(beta, z, weights, log_g)  # batch
        for num_iter in range(1, (max_iter if m else 0) + 1):  # noqa: B007
            if _converged(weights * g1 - beta, beta, tol):
                converged = True
                break
            lam = weights * g2
            sqrt_lam = lam.sqrt()
            # for large m the directions come from a float32 factor where it is accurate
            # (the final factor, below, is float64)
            L = _cholesky_B_low(M, sqrt_lam) if m >= reuse_factor_above else None
            if L is None:
                L = _cholesky_B(M, sqrt_lam)
            c = torch.addcmul(weights * g1, lam, z)  # batch x m
            Mc = _mv(M, c)
            corr = chol_solve((sqrt_lam * Mc).unsqueeze(-1), L).squeeze(-1)
            new_beta = torch.addcmul(c, sqrt_lam, corr, value=-1.0)  # the Newton point
            d_beta = new_beta - beta
            d_z = _mv(M, d_beta)  # M is linear: z(t) = z + t d_z
            # the full step first (almost always accepted): its link terms are reused
            new_z = z + d_z
            terms = likelihood.mode_terms(new_z)
            new_psi = _psi(new_beta, new_z, weights, terms[0])
            if not _not_lower(new_psi, psi):
                new_beta, new_z, new_psi = _backtrack(
                    beta, z, psi, d_beta, d_z, likelihood, weights
                )
                terms = likelihood.mode_terms(new_z)
            gain = new_psi - psi
            beta, z, psi, exact = new_beta, new_z, new_psi, False
            log_g, g1, g2 = terms
            if m >= reuse_factor_above:  # cheap steps with this factor (Shamanskii)
                factor = LaplaceState(beta, z, sqrt_lam, L, gram=M)
                beta, z, (log_g, g1, g2) = _chord_steps(
                    M,
                    factor,
                    likelihood,
                    weights,
                    beta,
                    tol,
                    max_steps=10,
                    max_remaining=6.0,
                    psi=psi,
                )
                psi = _psi(beta, z, weights, log_g)
                exact = True
            # At the floating-point resolution of Psi, steps stop paying: the mode.
            num_flat = num_flat + 1 if _flat(gain, psi) else 0
            if num_flat >= 3:
                converged = True
                break
        if not converged:
            warnings.warn(
                f"Laplace Newton iterations reached max_iter={max_iter} before the "
                f"tolerance {tol:g}",
                ConvergenceWarning,
                stacklevel=2,
            )
        if not exact:  # z + t d_z accumulates rounding: the exact z at the returned beta
            z = _mv(M, beta)
        if not exact or likelihood.saturation(z) is not None:
            g2 = likelihood.link_terms(z)[2]  # the posterior's curvature
        if solved is not None:  # converged before any step: the previous factor
            sqrt_lam, L = solved.sqrt_lam, solved.chol
        else:
            sqrt_lam = (weights * g2).sqrt()
            L = _cholesky_B(M, sqrt_lam)
    return LaplaceState(beta, z, sqrt_lam, L, num_iter, converged, M)


def state_at(
    M: Tensor, beta: Tensor, likelihood: ComparisonLikelihood, weights: Tensor
) -> LaplaceState:
    r"""The Laplace state *at* a given dual point (no Newton iterations, detached).

    The Gaussian approximation with mean :math:`K \tilde A^\top \beta` and the
    likelihood curvature at :math:`z = M\beta`; at the mode this is
    :func:`find_mode`'s result. Used to reproduce solvers that stop elsewhere
    (:mod:`prefopt.experiments.reference_numerics`).

    Args:
        M: `batch x m x m` Gram matrix; beta: `batch x m`; weights: `batch x m`.
    """
    with torch.no_grad():
        M = M.detach()
        beta = beta.detach().to(M)
        z = (M @ beta.unsqueeze(-1)).squeeze(-1)
        sqrt_lam = (weights.to(M) * likelihood.link_terms(z)[2]).sqrt()
        return LaplaceState(beta, z, sqrt_lam, _cholesky_B(M, sqrt_lam), 0, True, M)


def differentiable_state(
    M: Tensor, state: LaplaceState, likelihood: ComparisonLikelihood, weights: Tensor
) -> LaplaceState:
    r"""Re-attach the mode to the graph of ``M`` with one Newton step.

    By the implicit function theorem one Newton step from the exact (detached)
    mode has the derivative of the mode with respect to the hyperparameters.
    For a clamped link saturated at the mode (:meth:`~ComparisonLikelihood.saturation`)
    the derivatives are those of ``PairwiseGP``'s two Newton steps
    (:func:`pairwise_gp_state`).
    """
    saturation = likelihood.saturation(state.z)
    if saturation is not None and bool(saturation[0].any()):
        return pairwise_gp_state(M, state, likelihood, weights)
    beta, _, _ = newton_step(M, state.beta.detach(), likelihood, weights)
    z = (M @ beta.unsqueeze(-1)).squeeze(-1)
    sqrt_lam = _safe_sqrt(weights * likelihood.link_terms(z)[2])
    L = _cholesky_B(M, sqrt_lam)
    return LaplaceState(beta, z, sqrt_lam, L, state.num_iter, state.converged, state.gram)


def pairwise_gp_state(
    M: Tensor, state: LaplaceState, likelihood: ComparisonLikelihood, weights: Tensor
) -> LaplaceState:
    r"""The mode with the hyperparameter-derivatives of ``PairwiseGP``'s Newton steps.

    ``PairwiseGP`` re-attaches its (detached) mode :math:`\hat f` to the
    hyperparameters with two Newton steps in the utilities, each with BoTorch's
    Hessian :math:`\tilde H = \tilde A^\top \Lambda \tilde A` (the posterior
    curvature), and reads its likelihood Hessian after the first. Where a clamp
    binds, :math:`\tilde H` is not the derivative of the gradient (which is flat
    there), and these derivatives are not the implicit function theorem's. To
    first order, with :math:`dM` the change of :math:`M`, :math:`S = \Lambda^{1/2}`,
    :math:`R^\top = (I + \Lambda M)^{-1} = I - S B^{-1} S M` and
    :math:`\Lambda_e` the curvature in excess of that derivative
    (:meth:`~ComparisonLikelihood.saturation`), the steps are
    :math:`\hat f_j = K \tilde A^\top \beta_j` with

    .. math::
        \beta_1 = \hat\beta - S B^{-1} S\, dM \hat\beta, \qquad
        dz_1 = (I + M\Lambda)^{-1} dM \hat\beta, \qquad
        \beta_2 = \beta_1 + R^\top \Lambda_e\, dz_1,

    computed here with :math:`dM = M - M_{\text{detached}}` (0 in value): an
    `m`-space version, without :math:`K^{-1}`.

    Args:
        M: `batch x m x m` Gram matrix (with its graph).
        state: The detached mode (:func:`find_mode`).
        likelihood: The (clamped) link.
        weights: `batch x m` observation weights.

    Returns:
        A :class:`LaplaceState` with ``beta`` :math:`\beta_2` (the utilities
        :math:`\hat f_2`) and ``z``, ``sqrt_lam``, ``chol`` at the first step
        (:math:`z_1`: BoTorch's likelihood Hessian); values those of ``state``.
    """
    beta, s, L = state.beta.detach(), state.sqrt_lam.detach(), state.chol.detach()
    M0 = M.detach()
    w = weights.to(M)

    def bsb(v: Tensor) -> Tensor:  # S B^-1 S v
        return s * chol_solve((s * v).unsqueeze(-1), L).squeeze(-1)

    dM_beta = _mv(M - M0, beta)  # 0, with the derivative dM beta
    step = bsb(dM_beta)
    beta1 = beta - step
    dz1 = dM_beta - _mv(M0, step)  # (I + M Lam)^-1 dM beta
    saturation = likelihood.saturation(state.z)
    excess = torch.zeros_like(w) if saturation is None else w * saturation[1].to(M)
    v = excess * dz1
    beta2 = beta1 + v - bsb(_mv(M0, v))
    z1 = state.z.detach() + dz1
    sqrt_lam = _safe_sqrt(w * likelihood.link_terms(z1)[2])
    chol = _cholesky_B(M, sqrt_lam)
    return LaplaceState(beta2, z1, sqrt_lam, chol, state.num_iter, state.converged, state.gram)
