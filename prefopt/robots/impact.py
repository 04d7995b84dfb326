r"""Heel strike as a plastic impulse on the landing foot's contact, in Pinocchio.

At touchdown the contact of the landing foot (and of any foot already down) is
imposed instantaneously. With the joint-space inertia :math:`M(q)`
(``pin.crba``) and the stacked contact Jacobian :math:`J` (``c x nv``), the
plastic impact (restitution 0) is the solution of

.. math::

    M (v^+ - v^-) = J^\top \Lambda, \qquad J v^+ = 0,

i.e. :math:`\Lambda = -(J M^{-1} J^\top)^{-1} J v^-`, which Pinocchio's
``impulseDynamics`` computes (post-impact velocity in ``data.dq_after``,
impulse in ``data.impulse_c``). The kinetic energy lost,

.. math:: \Delta E = \tfrac12 {v^-}^\top M v^- - \tfrac12 {v^+}^\top M v^+
          = \tfrac12 (v^- - v^+)^\top M (v^- - v^+) \ge 0,

is the collision loss of the step (Kuo, Donelan & Ruina 2005); a walking gait
must resupply it with positive actuator work in every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from prefopt.exceptions import InputDataError, ModelFittingError

__all__ = ["HeelStrike", "contact_jacobian", "heel_strike", "kinetic_energy"]


@dataclass(frozen=True)
class HeelStrike:
    """Result of one plastic impact.

    Attributes:
        v_minus: ``nv`` velocity just before the impact.
        v_plus: ``nv`` velocity just after it (``J v_plus = 0``).
        impulse: ``c`` contact impulse (N s; force then moment rows of each
            contact, in the frames of ``J``).
        energy_loss: Kinetic energy dissipated (J), non-negative.
        contact_velocity: ``c`` post-impact contact velocity ``J v_plus``.
    """

    v_minus: np.ndarray
    v_plus: np.ndarray
    impulse: np.ndarray
    energy_loss: float
    contact_velocity: np.ndarray


def kinetic_energy(model: pin.Model, data: pin.Data, q: np.ndarray, v: np.ndarray) -> float:
    r"""Kinetic energy :math:`\tfrac12 v^\top M(q) v` with ``M`` from ``pin.crba``."""
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
    return 0.5 * float(v @ M @ v)


def contact_jacobian(
    model: pin.Model,
    data: pin.Data,
    q: np.ndarray,
    frames: tuple[int, ...] | list[int],
    reference: pin.ReferenceFrame = pin.ReferenceFrame.LOCAL,
) -> np.ndarray:
    """Stacked 6-D frame Jacobians of flat-foot contacts, ``6 len(frames) x nv``."""
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    return np.vstack([pin.getFrameJacobian(model, data, f, reference) for f in frames])


def heel_strike(
    model: pin.Model,
    data: pin.Data,
    q: np.ndarray,
    v_minus: np.ndarray,
    jacobian: np.ndarray,
) -> HeelStrike:
    """Plastic impact of the contacts ``jacobian`` at configuration ``q``.

    Args:
        model: Pinocchio model.
        data: A workspace of ``model``.
        q: ``nq`` configuration at the impact.
        v_minus: ``nv`` pre-impact velocity.
        jacobian: ``c x nv`` contact Jacobian (full row rank).

    Returns:
        The :class:`HeelStrike`.

    Raises:
        InputDataError: On wrong shapes or non-finite input.
        ModelFittingError: If the contact Jacobian is rank deficient (the
            impulse is then not unique).
    """
    q, v_minus = np.asarray(q, dtype=np.float64), np.asarray(v_minus, dtype=np.float64)
    J = np.asarray(jacobian, dtype=np.float64)
    if q.shape != (model.nq,) or v_minus.shape != (model.nv,):
        raise InputDataError(
            f"Expected q of shape ({model.nq},) and v of shape ({model.nv},), got "
            f"{q.shape} and {v_minus.shape}."
        )
    if J.ndim != 2 or J.shape[1] != model.nv or J.shape[0] > model.nv:
        raise InputDataError(
            f"Expected a contact Jacobian of shape c x {model.nv} with c <= "
            f"{model.nv}, got {J.shape}."
        )
    if not (np.isfinite(q).all() and np.isfinite(v_minus).all() and np.isfinite(J).all()):
        raise InputDataError("Expected finite q, v and contact Jacobian, got NaN/inf.")
    if np.linalg.matrix_rank(J) < J.shape[0]:
        raise ModelFittingError(
            f"The {J.shape[0]} x {J.shape[1]} contact Jacobian is rank deficient; "
            "the impulse is not unique."
        )
    v_plus = np.array(pin.impulseDynamics(model, data, q, v_minus, J, 0.0, 0.0))
    impulse = np.array(data.impulse_c)
    M = np.triu(data.M) + np.triu(data.M, 1).T  # impulseDynamics ran crba
    loss = 0.5 * float(v_minus @ M @ v_minus) - 0.5 * float(v_plus @ M @ v_plus)
    return HeelStrike(
        v_minus=v_minus,
        v_plus=v_plus,
        impulse=impulse,
        energy_loss=loss,
        contact_velocity=J @ v_plus,
    )
