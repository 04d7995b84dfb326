r"""Contact wrenches of flat feet by a well-posed non-negative least squares.

Each foot plate is a rectangle whose four corners may push on the ground
(unilateral) inside a linearized friction cone: every corner force is a
non-negative combination of the four edges :math:`n \pm \mu t_x`,
:math:`n \pm \mu t_y` of the friction pyramid (inscribed in the Coulomb cone,
:math:`|f_x| + |f_y| \le \mu f_z`). With :math:`G` (``6 x 16``) mapping the
16 edge intensities of a foot to its wrench at the sole frame and
:math:`J_{i,b}` the base columns of foot ``i``'s contact Jacobian, the split
solves

.. math::

    \min_{\lambda \ge 0}\;
    \Big\| \sum_i J_{i,b}^\top G \lambda_i - \tau_b \Big\|^2
    + \varepsilon \sum_i \frac{\|\lambda_i\|^2}{s_i},

a strictly convex problem (unique solution) solved by ``scipy.optimize.nnls``
on the stacked system. Every returned wrench therefore has a non-negative
normal force, a centre of pressure inside its foot and a tangential force
inside the friction pyramid; a non-zero residual means the feet cannot supply
the wrench the motion needs (the motion is infeasible). The shares ``s_i``
(weight transfer) decide between the many exact splits of double support:
foot ``i`` is asked to carry about ``s_i`` of the load where the balance
permits.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import nnls

from prefopt.exceptions import InputDataError
from prefopt.validation import as_tensor, check_number

__all__ = ["friction_pyramid", "split_contact_wrench"]

_EPS = 1e-12


def friction_pyramid(length: float, width: float, friction: float) -> np.ndarray:
    """``6 x 16`` map from corner-edge intensities to the sole-frame wrench.

    Args:
        length: Foot-plate length (m), along ``x``.
        width: Foot-plate width (m), along ``y``.
        friction: Coulomb coefficient ``mu``.

    Returns:
        ``G`` with columns ``[f; p x f]`` for each corner ``p`` and edge ``f``.

    Raises:
        InputDataError: Unless all three are positive finite real numbers.
    """
    for name, value in (("foot length", length), ("foot width", width), ("friction", friction)):
        check_number(value, name)
    if not all(np.isfinite(v) and v > 0 for v in (length, width, friction)):
        raise InputDataError(
            f"Expected positive foot length, width and friction, got {length}, "
            f"{width} and {friction}."
        )
    a, b, mu = length / 2, width / 2, friction
    edges = np.array([[mu, 0, 1], [-mu, 0, 1], [0, mu, 1], [0, -mu, 1]], dtype=float)
    cols = []
    for px, py in ((a, b), (a, -b), (-a, b), (-a, -b)):
        p = np.array([px, py, 0.0])
        for f in edges:
            cols.append(np.concatenate([f, np.cross(p, f)]))
    return np.array(cols).T


def split_contact_wrench(
    tau_base: np.ndarray,
    jacobians: np.ndarray,
    pyramid: np.ndarray,
    shares: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    r"""Wrenches of the contacts that best balance the base rows of RNEA.

    Batched over knots: the unconstrained minimizer is computed for all knots
    in its ``6 x 6`` dual form, :math:`\lambda = D^{-1}A^\top(AD^{-1}A^\top +
    \varepsilon I)^{-1}\tau_b`; where it is non-negative it satisfies the KKT
    conditions and is the solution, elsewhere ``nnls`` solves the knot.

    Args:
        tau_base: ``batch x 6`` base rows of the inverse dynamics.
        jacobians: ``batch x c x 6 x nv`` contact Jacobians (``LOCAL``; only the
            base columns ``[..., :6]`` are used).
        pyramid: ``6 x 16`` :func:`friction_pyramid` of the feet.
        shares: ``batch x c`` positive load shares (equal if omitted).

    Returns:
        ``(wrenches batch x c x 6, residual batch)``: force then moment in each
        sole frame, and the norm of the unbalanced base wrench (0 when the
        feet can supply it).

    Raises:
        InputDataError: On wrong shapes or non-finite input.
    """
    tau_base = as_tensor(tau_base, "tau_base").to(torch.float64).numpy()
    J = as_tensor(jacobians, "jacobians").to(torch.float64).numpy()
    pyramid = as_tensor(pyramid, "pyramid").to(torch.float64).numpy()
    if (
        tau_base.ndim != 2
        or tau_base.shape[1] != 6
        or J.ndim != 4
        or J.shape[0] != tau_base.shape[0]
        or J.shape[2] != 6
        or J.shape[3] < 6
        or pyramid.shape != (6, 16)
    ):
        raise InputDataError(
            f"Expected tau_base batch x 6, jacobians batch x c x 6 x nv and a 6 x 16 "
            f"pyramid, got {tau_base.shape}, {J.shape} and {pyramid.shape}."
        )
    n, c = J.shape[:2]
    shares = (
        np.ones((n, c))
        if shares is None
        else as_tensor(shares, "shares").to(torch.float64).numpy()
    )
    if shares.shape != (n, c) or not (np.isfinite(shares).all() and (shares > 0).all()):
        raise InputDataError(
            f"Expected positive finite shares of shape {(n, c)}, got {shares.shape}."
        )
    if not (np.isfinite(tau_base).all() and np.isfinite(J).all()):
        raise InputDataError("Expected a finite base wrench and Jacobians, got NaN/inf.")
    # A[k] = [J_1b^T G, ..., J_cb^T G]: batch x 6 x 16c
    A = (np.swapaxes(J[..., :6], -1, -2) @ pyramid).transpose(0, 2, 1, 3).reshape(n, 6, 16 * c)
    d_inv = np.repeat(shares / shares.max(axis=1, keepdims=True), 16, axis=1)
    AD = A * d_inv[:, None, :]
    gram = AD @ np.swapaxes(A, -1, -2) + _EPS * np.eye(6)
    lam = (np.swapaxes(AD, -1, -2) @ np.linalg.solve(gram, tau_base[..., None]))[..., 0]
    fallback = np.flatnonzero((lam < 0).any(axis=1))
    if fallback.size:
        m = 16 * c
        system = np.zeros((6 + m, m))
        rhs = np.zeros(6 + m)
        diag = np.arange(m)
        for k in fallback:
            system[:6] = A[k]
            system[6 + diag, diag] = np.sqrt(_EPS / d_inv[k])
            rhs[:6] = tau_base[k]
            lam[k] = nnls(system, rhs)[0]
    residual = np.linalg.norm((A @ lam[..., None])[..., 0] - tau_base, axis=-1)
    wrenches = (pyramid @ lam.reshape(n, c, 16)[..., None])[..., 0]
    return wrenches, residual
