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

# the helpers of the files below are reachable from the package too (tests, peers)
# ruff: noqa: F401
from prefopt.models.laplace.evidence import (
    _Evidence,
    evidence_gradient,
    evidence_value,
    laplace_evidence,
    log_evidence,
)
from prefopt.models.laplace.observations import (
    DenseObservations,
    PairObservations,
    RowObservations,
    _bcast,
)
from prefopt.models.laplace.predict import (
    _FLAT_SHARE,
    curved_rows,
    posterior_moments,
    posterior_root,
)
from prefopt.models.laplace.solver import (
    _backtrack,
    _converged,
    _flat,
    differentiable_state,
    find_mode,
    newton_step,
    pairwise_gp_state,
    state_at,
)
from prefopt.models.laplace.state import (
    _LOW_PRECISION_ERROR,
    LaplaceState,
    WhiteningCount,
    _cholesky_B,
    _cholesky_B_low,
    _form_B,
    _max_abs,
    _mv,
    _objective,
    _psi,
    _safe_sqrt,
    chol_inverse,
    chol_solve,
)
from prefopt.models.laplace.warm_start import _RAY, _bordered, _chord_steps, _not_lower, _ray_start
from prefopt.models.laplace.whitening import (
    INVERSE_AFTER,
    _cached_inverse,
    _in_place,
    _restricted_upper,
    _same_rows,
    _WhitenInPlace,
    whiten,
)

__all__ = [
    "INVERSE_AFTER",
    "DenseObservations",
    "LaplaceState",
    "PairObservations",
    "RowObservations",
    "WhiteningCount",
    "chol_inverse",
    "chol_solve",
    "curved_rows",
    "differentiable_state",
    "evidence_gradient",
    "evidence_value",
    "find_mode",
    "laplace_evidence",
    "log_evidence",
    "newton_step",
    "pairwise_gp_state",
    "posterior_moments",
    "posterior_root",
    "state_at",
    "whiten",
]
