r"""Batched Laplace approximation on a general observation matrix (pure tensor kernels).

Model: latent values :math:`f \sim N(0, K)` at :math:`n` points; observation
:math:`k` is a row :math:`a_k` with likelihood :math:`g(a_k^\top f / s_k)`.
Write :math:`\tilde A = \mathrm{diag}(1/s) A` (``m x n``) and
:math:`M = \tilde A K \tilde A^\top` (``m x m``).

The mode satisfies :math:`\hat f = K \nabla \log p(y | \hat f) = K \tilde A^\top \beta`
with :math:`\beta = w \odot (\log g)'(\hat z)`, so Newton runs in the
:math:`m`-dimensional dual variable :math:`\beta` (:math:`z = M \beta`). With
:math:`\Lambda = \mathrm{diag}(w \odot -(\log g)''(z))` and
:math:`B = I + \Lambda^{1/2} M \Lambda^{1/2}` (eigenvalues :math:`\ge 1`), the
Newton step from :math:`\beta` is

.. math::
    c = \Lambda z + w \odot (\log g)'(z), \qquad
    \beta_{\text{new}} = c - \Lambda^{1/2} B^{-1} \Lambda^{1/2} M c,

which is exactly Newton on :math:`f` (GPML Algorithm 3.1 in the pairwise
form). The objective :math:`\Psi(\beta) = -\tfrac12 \beta^\top M \beta +
\sum_k w_k \log g(z_k)` is concave; a step-halving line search keeps it
increasing. Newton inverts nothing, and :math:`K` need not be invertible.

Predictions at test points with :math:`C = \tilde A K(X, X_*)`:
mean :math:`C^\top \beta`, covariance :math:`K_{**} - (\Lambda^{1/2} C)^\top B^{-1}
(\Lambda^{1/2} C)`. Laplace evidence:
:math:`\Psi(\hat\beta) - \sum \log \mathrm{diag}(\mathrm{chol}\, B)`
(Sylvester: :math:`|I + K W| = |B|`).

.. [Rasmussen2006gpml] C. E. Rasmussen and C. K. I. Williams. Gaussian Processes
   for Machine Learning, ch. 3. MIT Press, 2006.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import torch
from torch import Tensor

from prefopt.exceptions import ConvergenceWarning, ModelFittingError
from prefopt.models import triangular
from prefopt.models.likelihoods import ComparisonLikelihood

__all__ = [
    "DenseObservations",
    "LaplaceState",
    "PairObservations",
    "chol_inverse",
    "chol_solve",
    "curved_rows",
    "evidence_gradient",
    "evidence_value",
    "find_mode",
    "laplace_evidence",
    "log_evidence",
    "newton_step",
    "posterior_moments",
    "posterior_root",
    "state_at",
    "whiten",
]


def _bcast(*tensors: Tensor, core: tuple[int, ...]) -> list[Tensor]:
    """Broadcast the batch dims of tensors whose last ``core[i]`` dims are kept."""
    shapes = [t.shape[: t.dim() - c] for t, c in zip(tensors, core)]
    if all(sh == shapes[0] for sh in shapes):
        return list(tensors)
    batch = torch.broadcast_shapes(*shapes)
    return [t.expand(*batch, *t.shape[t.dim() - c :]) for t, c in zip(tensors, core)]


class PairObservations:
    r"""Pair observations :math:`a_k = (e_{w_k} - e_{l_k}) / s_k`, stored by index."""

    def __init__(self, comparisons: Tensor, scale: Tensor) -> None:
        r"""Create the operator.

        Args:
            comparisons: `batch_shape x m x 2` long ``[winner, loser]`` indices.
            scale: `batch_shape x m` positive scales :math:`s_k`.
        """
        self.winners = comparisons[..., 0]  # batch_shape x m
        self.losers = comparisons[..., 1]  # batch_shape x m
        self.inv_scale = 1.0 / scale  # batch_shape x m

    def remap(self, index: Tensor) -> PairObservations:
        """The same observations with item ``i`` renamed ``index[..., i]``.

        Args:
            index: `batch_shape x n` long, e.g. each datapoint's row in a candidate set.
        """
        out = PairObservations.__new__(PairObservations)
        w, idx = _bcast(self.winners, index, core=(1, 1))
        out.winners = idx.gather(-1, w)
        out.losers = idx.gather(-1, _bcast(self.losers, index, core=(1, 1))[0])
        out.inv_scale = self.inv_scale
        return out

    def cross(self, K_nq: Tensor) -> Tensor:
        r"""Rows of :math:`\tilde A K(X, X_*)`: `batch x n x q` -> `batch x m x q`."""
        if K_nq.dim() == 2:  # shared K: plain row indexing (fast path)
            diff = K_nq[self.winners] - K_nq[self.losers]  # batch x m x q
            return diff * self.inv_scale.unsqueeze(-1)
        w, K_b = _bcast(self.winners, K_nq, core=(1, 2))
        l, _ = _bcast(self.losers, K_nq, core=(1, 2))
        q = K_b.shape[-1]
        idx_w = w.unsqueeze(-1).expand(*w.shape, q)  # batch x m x q
        idx_l = l.unsqueeze(-1).expand(*l.shape, q)  # batch x m x q
        diff = K_b.gather(-2, idx_w) - K_b.gather(-2, idx_l)  # batch x m x q
        return diff * self.inv_scale.unsqueeze(-1)

    def gram(self, K: Tensor) -> Tensor:
        r""":math:`M = \tilde A K \tilde A^\top`: `batch x n x n` -> `batch x m x m`."""
        C = self.cross(K)  # batch x m x n
        w, C = _bcast(self.winners, C, core=(1, 2))
        l, _ = _bcast(self.losers, C, core=(1, 2))
        m = w.shape[-1]
        Cw = C.gather(-1, w.unsqueeze(-2).expand(*w.shape[:-1], m, m))  # batch x m x m
        Cl = C.gather(-1, l.unsqueeze(-2).expand(*l.shape[:-1], m, m))  # batch x m x m
        return (Cw - Cl) * self.inv_scale.unsqueeze(-2)

    def gram_from_shared(self, K: Tensor) -> Tensor:
        r""":math:`M` from a shared (unbatched) `n x n` ``K`` by four gathers."""
        w, l = self.winners, self.losers
        wr, wc, lr, lc = w.unsqueeze(-1), w.unsqueeze(-2), l.unsqueeze(-1), l.unsqueeze(-2)
        M = K[wr, wc] - K[wr, lc] - K[lr, wc] + K[lr, lc]  # batch x m x m
        return M * (self.inv_scale.unsqueeze(-1) * self.inv_scale.unsqueeze(-2))

    def adjoint(self, v: Tensor, size: int) -> Tensor:
        r""":math:`\tilde A^\top v`: `batch x m` -> `batch x size` (a scatter)."""
        vs = v * self.inv_scale
        w, vs = _bcast(self.winners, vs, core=(1, 1))
        l, _ = _bcast(self.losers, vs, core=(1, 1))
        out = vs.new_zeros(*vs.shape[:-1], size)
        return out.scatter_add_(-1, w, vs).scatter_add_(-1, l, -vs)

    def adjoint_times(self, v: Tensor, K: Tensor, num_cols: int | None = None) -> Tensor:
        r""":math:`(\tilde A^\top v)^\top K` for a shared symmetric `n x n` ``K``.

        Args:
            v: `... x batch x m`.
            K: `n x n` shared covariance.
            num_cols: Keep the first ``num_cols`` columns of ``K`` (default all).

        Returns:
            `... x batch x num_cols`. Uses the ``m`` rows of ``K`` the comparisons
            touch when that is cheaper than a dense product with all ``n`` rows.
        """
        Kc = K if num_cols is None else K[:, :num_cols]
        batch_m = self.winners.numel()
        if batch_m <= K.shape[0]:  # few comparisons: gather their rows
            rows = Kc[self.winners] - Kc[self.losers]  # batch x m x q
            vs = v * self.inv_scale  # ... x batch x m
            return (vs.unsqueeze(-2) @ rows).squeeze(-2)  # ... x batch x q
        return self.adjoint(v, K.shape[0]) @ Kc  # ... x batch x q

    def apply(self, f: Tensor) -> Tensor:
        r""":math:`\tilde A f`: `batch x n` -> `batch x m`."""
        w, f_b = _bcast(self.winners, f, core=(1, 1))
        l, _ = _bcast(self.losers, f, core=(1, 1))
        return (f_b.gather(-1, w) - f_b.gather(-1, l)) * self.inv_scale


class DenseObservations:
    r"""Dense observation rows :math:`a_k / s_k` (e.g. visit-count differences)."""

    def __init__(self, A: Tensor, scale: Tensor) -> None:
        r"""Create the operator.

        Args:
            A: `batch_shape x m x n` observation rows.
            scale: `batch_shape x m` positive scales :math:`s_k`.
        """
        self.A = A / scale.unsqueeze(-1)  # batch_shape x m x n

    def cross(self, K_nq: Tensor) -> Tensor:
        r"""Rows of :math:`\tilde A K(X, X_*)`: `batch x n x q` -> `batch x m x q`."""
        return self.A @ K_nq

    def gram(self, K: Tensor) -> Tensor:
        r""":math:`M = \tilde A K \tilde A^\top`: `batch x n x n` -> `batch x m x m`."""
        return self.A @ K @ self.A.transpose(-1, -2)

    def apply(self, f: Tensor) -> Tensor:
        r""":math:`\tilde A f`: `batch x n` -> `batch x m`."""
        return (self.A @ f.unsqueeze(-1)).squeeze(-1)


@dataclass
class LaplaceState:
    r"""The Laplace approximation at the mode, in the dual variable.

    Attributes:
        beta: `batch x m` dual mode, :math:`\hat f = K \tilde A^\top \beta`.
        z: `batch x m` standardized differences :math:`M \beta` at the mode.
        sqrt_lam: `batch x m` :math:`\sqrt{w \odot -(\log g)''(z)}`.
        chol: `batch x m x m` lower Cholesky factor of :math:`B`.
        num_iter: Newton iterations taken.
        converged: Whether the tolerance was met for every batch element.
        gram: `batch x m x m` the (detached) ``M`` the mode was found for; with
            ``sqrt_lam`` and ``chol`` it lets the next solve for nearby
            hyperparameters start with cheap chord steps (see :func:`find_mode`).
        dual_cov: `batch x m x m` :math:`S B^{-1} S`, filled in by the evidence's
            backward pass (which computes :math:`B^{-1}` anyway); it turns each
            chord step into two matrix-vector products.
        restricted: ``(rows, U)``: the upper factor restricted to the comparisons
            ``rows`` (:func:`curved_rows`), filled in by the first posterior that
            leaves rows out (:func:`whiten`) and reused by the next ones.
        inverses: One :class:`WhiteningCount` per factor whitened with (the whole
            one, rows ``None``, and the restricted one): the columns whitened so
            far, and the factor's inverse once :func:`whiten` has formed it (after
            :data:`INVERSE_AFTER` times `m'` columns, for a detached mode).
    """

    beta: Tensor
    z: Tensor
    sqrt_lam: Tensor
    chol: Tensor
    num_iter: int = 0
    converged: bool = True
    gram: Tensor | None = None
    dual_cov: Tensor | None = None
    restricted: tuple[Tensor, Tensor] | None = None
    inverses: list[WhiteningCount] = field(default_factory=list)


@dataclass
class WhiteningCount:
    """The columns whitened with one factor of a state, and that factor's inverse.

    Attributes:
        rows: The comparisons the factor is restricted to (``None``: all).
        columns: The right-hand-side columns whitened with it so far.
        inverse: `m' x m'` its inverse (upper triangle; :func:`whiten`), or ``None``.
    """

    rows: Tensor | None
    columns: int = 0
    inverse: Tensor | None = None


def _safe_sqrt(x: Tensor) -> Tensor:
    """sqrt with a finite gradient at 0 (weight-0 rows)."""
    return torch.where(x > 0, x.clamp_min(1e-300).sqrt(), torch.zeros_like(x))


# The solvers' loops run a few dozen small tensor ops per step; for m in the
# hundreds each op's dispatch costs more than its arithmetic. The helpers below
# keep the hot loops short: the tests of one problem (unbatched, or a batch of
# one) are done on Python floats.


def _mv(M: Tensor, v: Tensor) -> Tensor:
    """``M v``: `batch x k x m` times `batch x m` (a plain matrix-vector product unbatched).

    One batch dim of equal size goes straight to ``bmm`` (``matmul`` would add four
    reshaping ops around it).
    """
    if M.dim() == 2 and v.dim() == 1:
        return M @ v
    if M.dim() == 3 and v.dim() == 2 and M.shape[0] == v.shape[0]:
        return torch.bmm(M, v.unsqueeze(-1)).squeeze(-1)
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _psi(beta: Tensor, z: Tensor, weights: Tensor, log_g: Tensor) -> Tensor:
    r""":math:`\Psi = \sum_k w_k \log g(z_k) - \tfrac12 \beta^\top z` (`batch`)."""
    return torch.linalg.vecdot(weights, log_g) - 0.5 * torch.linalg.vecdot(beta, z)


def _not_lower(new: Tensor, old: Tensor) -> bool:
    """Whether ``new`` is finite and not below ``old`` (to rounding) for every batch member."""
    if new.numel() == 1:
        n, o = float(new), float(old)
        return math.isfinite(n) and n >= o - 1e-12 * abs(o)
    return bool((torch.isfinite(new) & (new >= old - 1e-12 * old.abs())).all())


def _flat(gain: Tensor, psi: Tensor) -> bool:
    r"""Whether every gain of :math:`\Psi` is at its floating-point resolution."""
    if gain.numel() == 1:
        return float(gain) <= 1e-15 * (1.0 + abs(float(psi)))
    return bool((gain <= 1e-15 * (1.0 + psi.abs())).all())


def _form_B(M: Tensor, sqrt_lam: Tensor) -> Tensor:
    """``I + S M S`` (``S = diag(sqrt_lam)``), a new row-major `batch x m x m` tensor."""
    B = (M * sqrt_lam.unsqueeze(-1)).mul_(sqrt_lam.unsqueeze(-2))
    B.diagonal(dim1=-2, dim2=-1).add_(1.0)
    return B


def _cholesky_B(M: Tensor, sqrt_lam: Tensor) -> Tensor:
    """Lower Cholesky of ``I + S M S`` (``S = diag(sqrt_lam)``), with a jitter fallback."""
    B = _form_B(M, sqrt_lam)
    # The upper factor in LAPACK's (column-major) layout is the cheaper one to
    # compute; its transpose, returned, is the lower factor as a row-major view,
    # and ``L.mT`` with ``upper=True`` hands the solvers their native layout
    # (:func:`chol_solve`, :func:`chol_inverse`).
    if not (torch.is_grad_enabled() and B.requires_grad):
        # factored in B's own memory: B is symmetric, so B.mT is B in LAPACK's layout,
        # and the factor needs no m x m buffer of its own, nor a copy into it
        info = torch.empty(B.shape[:-2], dtype=torch.int32, device=B.device)
        U, info = torch.linalg.cholesky_ex(B.mT, upper=True, out=(B.mT, info))
        if int(info.max()) == 0:
            return U.mT
        B = _form_B(M, sqrt_lam)  # overwritten by the failed factorization
    U, info = torch.linalg.cholesky_ex(B, upper=True)
    jitter = 1e-10
    while int(info.max()) > 0:
        if jitter > 1e-4 or not torch.isfinite(B).all():
            raise ModelFittingError(
                "Cholesky of I + Lam^1/2 M Lam^1/2 failed (M is not positive "
                "semi-definite or not finite); check the kernel and the data"
            )
        eye = torch.eye(B.shape[-1], dtype=B.dtype, device=B.device)
        U, info = torch.linalg.cholesky_ex(B + jitter * eye, upper=True)
        jitter *= 10.0
    return U.mT


# A float32 factor gives Newton directions to a relative error of about
# kappa(B) * eps32, and kappa(B) <= trace(B) because B's eigenvalues are >= 1:
# it is used only while that bound stays below this.
_LOW_PRECISION_ERROR = 1e-3


def _cholesky_B_low(M: Tensor, sqrt_lam: Tensor) -> Tensor | None:
    r"""A float32 lower factor of ``I + S M S`` for Newton directions, or ``None``.

    It costs about half a float64 factorization. The solver still tests every
    iterate in float64 (ascent, stationarity), so the mode found is the same to the
    tolerance; only the direction of a step is approximate, by at most
    ``_LOW_PRECISION_ERROR`` relative. ``None`` where that bound does not hold or
    the float32 factorization fails.
    """
    B = _form_B(M.to(torch.float32), sqrt_lam.to(torch.float32))
    bound = B.diagonal(dim1=-2, dim2=-1).sum(-1).max()
    if not float(bound) * torch.finfo(torch.float32).eps <= _LOW_PRECISION_ERROR:
        return None
    info = torch.empty(B.shape[:-2], dtype=torch.int32, device=B.device)
    U, info = torch.linalg.cholesky_ex(B.mT, upper=True, out=(B.mT, info))
    return U.mT if int(info.max()) == 0 else None


def chol_solve(rhs: Tensor, L: Tensor) -> Tensor:
    """``B^-1 rhs`` from the lower factor ``L`` of :class:`LaplaceState` (`... x m x k`).

    Equal to ``torch.cholesky_solve(rhs, L)``, without the copy of ``L`` that the
    state's row-major layout would cost there.
    A float32 factor (:func:`_cholesky_B_low`) solves in float32 and returns ``rhs``'s
    dtype.
    """
    if L.dtype != rhs.dtype:
        return torch.cholesky_solve(rhs.to(L.dtype), L.mT, upper=True).to(rhs.dtype)
    return torch.cholesky_solve(rhs, L.mT, upper=True)


def chol_inverse(L: Tensor) -> Tensor:
    """``B^-1`` (`batch x m x m`) from the lower factor ``L``."""
    return torch.cholesky_inverse(L.mT, upper=True)


def _objective(
    M: Tensor, beta: Tensor, likelihood: ComparisonLikelihood, weights: Tensor
) -> tuple[Tensor, Tensor]:
    """``(Psi(beta), z)`` with ``z = M beta``; both batched."""
    z = _mv(M, beta)  # batch x m
    return _psi(beta, z, weights, likelihood.link_terms(z)[0]), z


def newton_step(
    M: Tensor, beta: Tensor, likelihood: ComparisonLikelihood, weights: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    r"""One full Newton step in the dual variable (differentiable).

    Args:
        M: `batch x m x m` Gram matrix :math:`\tilde A K \tilde A^\top`.
        beta: `batch x m` current dual variable.
        likelihood: Supplies :meth:`~ComparisonLikelihood.link_terms`.
        weights: `batch x m` observation weights.

    Returns:
        ``(beta_new, residual, L)``: the Newton iterate, the stationarity residual
        :math:`w \odot (\log g)'(z) - \beta` at the *input* ``beta``, and the
        Cholesky factor of :math:`B` at the input.
    """
    z = (M @ beta.unsqueeze(-1)).squeeze(-1)  # batch x m
    _, g1, g2 = likelihood.link_terms(z)
    lam = weights * g2
    sqrt_lam = _safe_sqrt(lam)
    L = _cholesky_B(M, sqrt_lam)
    c = lam * z + weights * g1  # batch x m
    Mc = M @ c.unsqueeze(-1)  # batch x m x 1
    corr = chol_solve(sqrt_lam.unsqueeze(-1) * Mc, L)  # batch x m x 1
    beta_new = c - sqrt_lam * corr.squeeze(-1)
    return beta_new, weights * g1 - beta, L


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
        terms = likelihood.link_terms(z)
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


def _max_abs(x: Tensor) -> Tensor:
    """``max |x|`` over the last dim (`batch`), in one op."""
    return torch.linalg.vector_norm(x, math.inf, -1)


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
                    and torch.equal((weights * g2).sqrt(), previous.sqrt_lam)
                    and torch.equal(M, previous.gram)
                )
                solved = previous if same else None
            else:
                # the hyperparameters jumped (chord steps stalled): rescale the start
                beta, z = _ray_start(beta, z, likelihood, weights)
                log_g, g1, g2 = likelihood.link_terms(z)
        else:
            z = _mv(M, beta)  # batch x m
            log_g, g1, g2 = likelihood.link_terms(z)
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
            terms = likelihood.link_terms(new_z)
            new_psi = _psi(new_beta, new_z, weights, terms[0])
            if not _not_lower(new_psi, psi):
                new_beta, new_z, new_psi = _backtrack(
                    beta, z, psi, d_beta, d_z, likelihood, weights
                )
                terms = likelihood.link_terms(new_z)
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
            g2 = likelihood.link_terms(z)[2]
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
    """
    beta, _, _ = newton_step(M, state.beta.detach(), likelihood, weights)
    z = (M @ beta.unsqueeze(-1)).squeeze(-1)
    sqrt_lam = _safe_sqrt(weights * likelihood.link_terms(z)[2])
    L = _cholesky_B(M, sqrt_lam)
    return LaplaceState(beta, z, sqrt_lam, L, state.num_iter, state.converged, state.gram)


def posterior_root(state: LaplaceState, cross: Tensor) -> tuple[Tensor, Tensor]:
    r"""Laplace predictive mean and the whitened cross-covariance at test points.

    The predictive covariance is :math:`K_{**} - V^\top V` with
    :math:`V = L^{-1} \Lambda^{1/2} \tilde A K(X, X_*)`; the rows of comparisons
    the mode has saturated (and of padding) are left out of ``V`` where that
    shrinks the triangular solve (they change the covariance by less than double
    rounding; :func:`curved_rows`).

    Args:
        state: The mode (from :func:`find_mode` or :func:`differentiable_state`).
        cross: `... x batch x m x q` ``obs.cross(K(X, X*))`` (leading t-batches share
            the factor and are folded into the columns of one triangular solve).

    Returns:
        ``(mean, V)`` of shapes `... x batch x q` and `... x batch x m' x q`, where
        :math:`m' \le m`.
    """
    mean = (cross.transpose(-1, -2) @ state.beta.unsqueeze(-1)).squeeze(-1)  # batch x q
    sqrt_lam = state.sqrt_lam
    rows = curved_rows(state, cross.shape[-1] * cross.shape[:-2].numel())
    if rows is not None:
        sqrt_lam, cross = sqrt_lam.index_select(-1, rows), cross.index_select(-2, rows)
    return mean, whiten(state, sqrt_lam.unsqueeze(-1) * cross, rows, overwrite_rhs=True)


def _restricted_upper(state: LaplaceState, rows: Tensor) -> Tensor:
    """The upper factor on ``rows``, cached on ``state`` where no gradient flows."""
    cached = state.restricted
    if cached is not None and _same_rows(cached[0], rows):
        return cached[1]
    upper = state.chol.mT.index_select(-2, rows).index_select(-1, rows)
    if not upper.requires_grad:  # (a detached mode: the model's cached state)
        state.restricted = (rows, upper)
    return upper


# a detached mode whose posteriors have whitened this many times m columns gets
# its factor's inverse (triangular). At m = 1000 on one thread the trtri takes
# 12.7 ms and each later 1000 columns 5.5 ms less (19.9 against 25.4 ms), so the
# inverse pays for itself after about 2.3 m columns; formed after 2 m, it costs at
# most about as much as the solves before it where no more follow (rent or buy)
INVERSE_AFTER = 2


def _same_rows(a: Tensor | None, b: Tensor | None) -> bool:
    if a is None or b is None:
        return a is b
    return a.shape == b.shape and torch.equal(a, b)


def _cached_inverse(
    state: LaplaceState, upper: Tensor, rows: Tensor | None, rhs: Tensor
) -> Tensor | None:
    """``upper``'s inverse where :mod:`~prefopt.models.triangular` serves it, or ``None``.

    Formed once ``upper`` has whitened :data:`INVERSE_AFTER` times `m'` columns
    in calls the product serves (counting this call's, ``rhs``'s; see
    :func:`~prefopt.models.triangular.inverse_applicable`), then kept on
    ``state``: one count per factor (all rows, the curved rows), so that calls
    alternating between them form each inverse once.
    """
    if not (
        triangular.inverse_applicable(upper, rhs.shape[-1])
        and rhs.dtype == upper.dtype
        and rhs.device == upper.device
    ):
        return None
    count = next((c for c in state.inverses if _same_rows(c.rows, rows)), None)
    if count is None:
        count = WhiteningCount(rows)
        state.inverses = [*state.inverses[-1:], count]  # (at most two factors per state)
    if count.inverse is None:
        count.columns += rhs.shape[-1]
        if count.columns >= INVERSE_AFTER * upper.shape[-1]:
            count.inverse = triangular.upper_inverse(upper)
    return count.inverse


def whiten(
    state: LaplaceState, rhs: Tensor, rows: Tensor | None = None, *, overwrite_rhs: bool = False
) -> Tensor:
    r""":math:`V = L^{-1} \cdot` ``rhs``, with the factor restricted to ``rows``.

    A triangular solve; for a model asked for many posteriors, on one CPU thread,
    a product with the factor's inverse once that has paid for itself
    (:func:`_cached_inverse`, :mod:`~prefopt.models.triangular`).

    Args:
        state: The mode.
        rhs: `... x batch x m' x q` right-hand sides :math:`\Lambda^{1/2} \tilde A
            K(X, X_*)` on the rows ``rows`` (all ``m`` if ``None``; see
            :func:`curved_rows`). Leading t-batches share the factor and are
            folded into the columns of one triangular solve.
        overwrite_rhs: ``rhs`` is a temporary of the caller's: solve in its memory
            (no `m' x q` output buffer to allocate and fill; for a 1000 x 1000
            solve 1-4 ms of page faults and copying), under autograd through
            :class:`_WhitenInPlace` or
            :class:`~prefopt.models.triangular.WhitenProduct` (a leaf tensor that
            needs a gradient, or a view, is solved out of place, or copied first).

    Returns:
        `... x batch x m' x q` (``rhs`` itself, or a view of its memory, where
        solved in place).
    """
    upper = state.chol.mT  # B = U^T U in LAPACK's layout
    if rows is not None:
        upper = _restricted_upper(state, rows)
    extra = rhs.dim() - upper.dim()
    if extra > 0 and rhs.shape[extra:-2] == upper.shape[:-2]:
        # t-batches (e.g. EUBO's candidate pairs) share the factor: fold them into
        # the right-hand side's columns instead of broadcasting the factor
        t_shape, q = rhs.shape[:extra], rhs.shape[-1]
        folded = rhs.movedim(tuple(range(extra)), tuple(range(-extra - 1, -1)))
        folded = folded.reshape(*upper.shape[:-1], -1)  # batch x m' x (t q)
        inverse = _cached_inverse(state, upper, rows, folded)
        if inverse is None:
            V = torch.linalg.solve_triangular(upper.mT, folded, upper=False)
        else:  # in folded's memory: a copy of rhs's, unless rhs was laid out so already
            if not folded.is_contiguous() or (
                folded.data_ptr() == rhs.data_ptr() and not overwrite_rhs
            ):
                folded = folded.clone(memory_format=torch.contiguous_format)
            V = _in_place(upper, folded, inverse)
            assert V is not None  # (with an inverse at hand, always in place)
        V = V.reshape(*upper.shape[:-1], *t_shape, q)  # batch x m' x t x q
        return V.movedim(tuple(range(-extra - 1, -1)), tuple(range(extra)))  # t x b x m' x q
    # solved as V^T U = rhs^T: LAPACK's layout, no transposed copies of U or rhs
    if overwrite_rhs and rhs.is_contiguous() and rhs.shape[:-2] == upper.shape[:-2]:
        inverse = _cached_inverse(state, upper, rows, rhs)
        V = _in_place(upper, rhs, inverse)
        if V is not None:
            return V
    return torch.linalg.solve_triangular(upper, rhs.mT, upper=True, left=False).mT


def _in_place(upper: Tensor, rhs: Tensor, inverse: Tensor | None) -> Tensor | None:
    r""":math:`U^{-\top}` ``rhs`` in ``rhs``'s memory (contiguous), or ``None`` where autograd
    forbids overwriting it (a leaf that needs a gradient, or a view) and no inverse
    is at hand."""
    grad = torch.is_grad_enabled() and (rhs.requires_grad or upper.requires_grad)
    if not grad:
        if inverse is not None:
            return triangular.whiten_by_inverse_(rhs, inverse)
        torch.linalg.solve_triangular(upper, rhs.mT, upper=True, left=False, out=rhs.mT)
        return rhs
    if rhs._is_view() or (rhs.grad_fn is None and rhs.requires_grad):
        if inverse is None:
            return None
        rhs = rhs.clone()
    if inverse is not None:  # (upper needs no gradient here: inverse_applicable)
        return triangular.WhitenProduct.apply(rhs, inverse)
    return _WhitenInPlace.apply(upper, rhs)


class _WhitenInPlace(torch.autograd.Function):
    r""":math:`V = U^{-\top} R` solved in the memory of ``R`` (a temporary), differentiably.

    With :math:`H = U^{-1} \bar V`: :math:`\bar R = H` and
    :math:`\bar U = -\mathrm{triu}(V H^\top)`. Autograd's own solve would copy
    ``R`` into a new `m x q` output (at m = q = 1000 about 1-3 ms of copying and
    page faults, a tenth of the posterior).
    """

    @staticmethod
    def forward(ctx, upper, rhs):  # type: ignore[override]
        torch.linalg.solve_triangular(upper, rhs.mT, upper=True, left=False, out=rhs.mT)
        ctx.mark_dirty(rhs)
        ctx.save_for_backward(upper, rhs if ctx.needs_input_grad[0] else None)
        return rhs

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        upper, V = ctx.saved_tensors
        H = torch.linalg.solve_triangular(upper, grad, upper=True)  # U H = grad
        grad_upper = None if V is None else -(V @ H.mT).triu()
        return grad_upper, H


# a comparison whose curvature share s_k^2 M_kk of B is at most this is left out
# of the whitened cross-covariance (see curved_rows)
_FLAT_SHARE = 1e-18


def curved_rows(state: LaplaceState, columns: int) -> Tensor | None:
    r"""The comparisons that carry likelihood curvature, or ``None`` for all of them.

    A comparison the mode has saturated (a clear winner: :math:`\lambda_k \approx 0`)
    or a weight-0 padding row has :math:`s_k^2 M_{kk} \le 10^{-18}`. Its row and
    column of :math:`B = I + S M S` are then :math:`e_k` up to :math:`10^{-9}`, so
    the factor of the other rows' block is that block of the full factor (a
    triangular matrix stays triangular on an ordered subset of its indices) to
    :math:`O(10^{-18})`, and its whitened row :math:`s_k (\tilde A k_*)_k` is below
    :math:`10^{-9} \sqrt{k_{**}}`: leaving such rows out changes the predictive
    covariance by :math:`O(10^{-18}) k_{**}`, below double rounding, and shrinks the
    triangular solve, the posterior's main cost, from :math:`m^2 q` to :math:`m'^2 q`.
    Rows are kept where any batch member needs them. ``None`` (no reduction) when
    the Gram matrix is unknown, when fewer than 5% of the rows are flat, or when
    the solve is too small (``columns`` right-hand sides) to repay the gather.
    """
    m = state.sqrt_lam.shape[-1]
    if state.gram is None or columns < 32 or m < 64:
        return None
    with torch.no_grad():
        share = state.sqrt_lam.detach().square() * state.gram.diagonal(dim1=-2, dim2=-1)
        keep = (share > _FLAT_SHARE).reshape(-1, m).any(0)
        if int(keep.sum()) > 0.95 * m:
            return None
        return keep.nonzero().squeeze(-1)


def posterior_moments(
    state: LaplaceState, cross: Tensor, prior_cov: Tensor, prior_mean: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    r"""Laplace predictive mean and (dense) covariance at test points.

    Args:
        state: The mode (from :func:`find_mode` or :func:`differentiable_state`).
        cross: `batch x m x q` ``obs.cross(K(X, X*))``.
        prior_cov: `batch x q x q` prior covariance :math:`K(X_*, X_*)`.
        prior_mean: `batch x q` prior mean at the test points (default 0).

    Returns:
        ``(mean, cov)`` of shapes `batch x q` and `batch x q x q`.
    """
    mean, V = posterior_root(state, cross)
    if prior_mean is not None:
        mean = mean + prior_mean
    return mean, prior_cov - V.transpose(-1, -2) @ V


def log_evidence(
    M: Tensor, state: LaplaceState, likelihood: ComparisonLikelihood, weights: Tensor
) -> Tensor:
    r"""Laplace approximation of :math:`\log p(y \mid \theta)` (`batch`).

    Pass the state from :func:`differentiable_state` for hyperparameter gradients.
    """
    psi, _ = _objective(M, state.beta, likelihood, weights)
    return psi - state.chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)


class _Evidence(torch.autograd.Function):
    r"""Laplace evidence as a function of :math:`M` with its analytic gradient.

    With :math:`\hat\beta` the mode, :math:`S = \Lambda^{1/2}` and
    :math:`\nu = (I + \Lambda M)^{-1}\gamma`,
    :math:`\gamma_k = (1 - (B^{-1})_{kk})\, \lambda'_k / (2 \lambda_k)`, the
    gradient is :math:`\tfrac12 \hat\beta\hat\beta^\top - \tfrac12 S B^{-1} S
    - \mathrm{sym}(\hat\beta \nu^\top)` (envelope theorem for :math:`\Psi`; the
    implicit function theorem for the mode inside :math:`\log|B|`). It reuses the
    mode's Cholesky factor: one ``cholesky_inverse`` instead of differentiating
    through factorizations.
    """

    @staticmethod
    def forward(ctx, M, beta, chol, sqrt_lam, z, weights, likelihood, state):  # type: ignore[override]
        ctx.save_for_backward(beta, chol, sqrt_lam, z, weights)
        ctx.likelihood, ctx.state = likelihood, state
        return evidence_value(beta, z, chol, weights, likelihood)

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        beta, chol, s, z, weights = ctx.saved_tensors
        G = evidence_gradient(beta, chol, s, z, weights, ctx.likelihood, grad, ctx.state)
        return G, None, None, None, None, None, None, None


def evidence_value(
    beta: Tensor, z: Tensor, chol: Tensor, weights: Tensor, likelihood: ComparisonLikelihood
) -> Tensor:
    r""":math:`\Psi(\hat\beta) - \log|L|` at the mode (`batch`), all inputs `batch x m (x m)`."""
    psi = _psi(beta, z, weights, likelihood.link_terms(z)[0])
    return psi - chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)


def evidence_gradient(
    beta: Tensor,
    chol: Tensor,
    s: Tensor,
    z: Tensor,
    weights: Tensor,
    likelihood: ComparisonLikelihood,
    grad: Tensor,
    state: LaplaceState | None = None,
) -> Tensor:
    r"""``grad`` times the evidence gradient :math:`G = \partial \log q / \partial M`.

    :math:`G = -\tfrac12 Q + \tfrac12 (a a^\top - \nu\nu^\top)` with
    :math:`Q = S B^{-1} S`, :math:`\nu = (I + \Lambda M)^{-1}\gamma` and
    :math:`a = \hat\beta - \nu` (see :class:`_Evidence`): symmetric by
    construction. :math:`Q` is also stored, unscaled, as ``state.dual_cov`` for
    the next solve's chord steps.

    Args:
        beta, chol, s, z, weights: The mode (`batch x m`, ``chol`` `batch x m x m`).
        grad: `batch` incoming gradient of the evidence.

    Returns:
        `batch x m x m`.
    """
    if chol.shape[-1] == 0:  # no comparisons: the evidence is 0 for any M
        return chol.new_zeros(chol.shape)
    B_inv = chol_inverse(chol)  # batch x m x m
    curv, d_curv = likelihood.curvature_terms(z)
    active = (weights > 0) & (s > 0)
    ratio = torch.where(active, d_curv / curv.clamp_min(1e-300), 0.0)
    gamma = (1.0 - B_inv.diagonal(dim1=-2, dim2=-1)) * 0.5 * ratio  # batch x m
    q = torch.where(active, gamma / s.clamp_min(1e-300), 0.0)  # S^-1 gamma
    nu = s * (B_inv @ q.unsqueeze(-1)).squeeze(-1)  # (I + Lam M)^-1 gamma
    Q = B_inv.mul_(s.unsqueeze(-1)).mul_(s.unsqueeze(-2))  # S B^-1 S, in place
    if state is not None:
        state.dual_cov = Q.detach()
    a = beta - nu
    # scaled by grad: one new m x m tensor (Q stays intact) plus one rank-2 product
    g = 0.5 * grad.unsqueeze(-1)  # batch x 1
    m = Q.shape[-1]
    U = torch.stack([a, nu], -1).reshape(-1, m, 2)
    V = torch.stack([g * a, -g * nu], -1).reshape(-1, m, 2)
    G = (Q * -g.unsqueeze(-1)).reshape(-1, m, m).baddbmm_(U, V.mT)
    return G.reshape(Q.shape)


def laplace_evidence(
    M: Tensor,
    likelihood: ComparisonLikelihood,
    weights: Tensor,
    *,
    init: Tensor | None = None,
    tol: float = 1e-10,
    max_iter: int = 100,
    previous: LaplaceState | None = None,
) -> tuple[Tensor, LaplaceState]:
    r"""Laplace log evidence (`batch`) with an analytic gradient with respect to ``M``.

    The mode is found without autograd (warm-started from ``init``); the gradient
    flows into ``M`` (and through it into the kernel hyperparameters) by
    :class:`_Evidence`. Returns the evidence and the (detached) state.
    """
    state = find_mode(
        M, likelihood, weights, init=init, tol=tol, max_iter=max_iter, previous=previous
    )
    w = weights.detach().to(M).expand_as(state.beta)
    value = _Evidence.apply(
        M, state.beta, state.chol, state.sqrt_lam, state.z, w, likelihood, state
    )
    return value, state
