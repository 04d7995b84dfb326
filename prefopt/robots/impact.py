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

is the loss of a plastic impact (Kuo, Donelan & Ruina 2005); a walking gait
must resupply it with positive actuator work in every step.
:func:`heel_strike` is the impact with the joints free: the impact map of the
compass gait and of walking-robot models, and the one the gait evaluation uses.
:func:`rigid_heel_strike` holds the joints rigid over the impact, so that the
collision also stops the body's sideways and rolling motion (the evaluation's
``impact="rigid"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from prefopt.exceptions import InputDataError, ModelFittingError

__all__ = [
    "HeelStrike",
    "contact_jacobian",
    "heel_strike",
    "kinetic_energy",
    "point_jacobian",
    "rigid_heel_strike",
]


@dataclass(frozen=True)
class HeelStrike:
    """Result of one plastic impact.

    Attributes:
        v_minus: ``nv`` velocity just before the impact.
        v_plus: ``nv`` velocity just after it (``J v_plus = 0`` for
            :func:`heel_strike`; the joint velocities kept for
            :func:`rigid_heel_strike`).
        impulse: ``c`` contact impulse (N s; force then moment rows of each
            contact, in the frames of ``J``).
        energy_loss: Kinetic energy dissipated (J), non-negative.
        contact_velocity: ``c`` post-impact contact velocity: ``J v_plus``, or
            the rigid body's ``J u_plus`` for :func:`rigid_heel_strike`.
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


def _impact_input(
    model: pin.Model, q: object, v_minus: object, jacobian: object, *, rigid: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked float64 ``q``, ``v_minus`` and contact Jacobian of an impact.

    A free impact takes ``c <= nv`` contact rows of full rank; a rigid one
    ``0 < c <= 6`` rows whose base block has full rank (the impulse is unique).
    """
    q, v_minus = np.asarray(q, dtype=np.float64), np.asarray(v_minus, dtype=np.float64)
    J = np.asarray(jacobian, dtype=np.float64)
    if q.shape != (model.nq,) or v_minus.shape != (model.nv,):
        raise InputDataError(
            f"Expected q of shape ({model.nq},) and v of shape ({model.nv},), got "
            f"{q.shape} and {v_minus.shape}."
        )
    rows = J.shape[0] if J.ndim == 2 else -1
    rows_ok = 0 < rows <= 6 if rigid else 0 <= rows <= model.nv
    if J.ndim != 2 or J.shape[1] != model.nv or not rows_ok:
        limit = "0 < c <= 6" if rigid else f"c <= {model.nv}"
        raise InputDataError(
            f"Expected a contact Jacobian of shape c x {model.nv} with {limit}, got {J.shape}."
        )
    if not (np.isfinite(q).all() and np.isfinite(v_minus).all() and np.isfinite(J).all()):
        raise InputDataError("Expected finite q, v and contact Jacobian, got NaN/inf.")
    if np.linalg.matrix_rank(J[:, :6] if rigid else J) < J.shape[0]:
        block = "base block of the " if rigid else ""
        raise ModelFittingError(
            f"The {block}{J.shape[0]} x {J.shape[1]} contact Jacobian is rank deficient; "
            "the impulse is not unique."
        )
    return q, v_minus, J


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
    q, v_minus, J = _impact_input(model, q, v_minus, jacobian, rigid=False)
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


def rigid_heel_strike(
    model: pin.Model,
    data: pin.Data,
    q: np.ndarray,
    v_minus: np.ndarray,
    jacobian: np.ndarray,
) -> HeelStrike:
    r"""Plastic impact of a body whose joints are held rigid over the impact.

    The compass-gait collision (Kuo 2002, J Biomech Eng 124:113; Donelan, Kram
    & Kuo 2002, J Exp Biol 205:3717): at heel strike the body moves as one
    rigid body and pivots about the landing heel, so the collision redirects
    the centre of mass's velocity and dissipates its component that the new
    contact forbids. With the joints locked the body is the composite rigid
    body of the base block :math:`M_{bb}` of :math:`M(q)`; its velocity
    before the impact is the one with the same spatial momentum as the
    body's, :math:`u_b = M_{bb}^{-1} (M v^-)_b`, :math:`u = (u_b, 0)`. The
    impact is then Pinocchio's ``impulseDynamics`` on the contact rows ``J``
    stacked with the joint-lock rows :math:`S = [0\;I]`,

    .. math::

        M (u^+ - u) = [J; S]^\top \Lambda, \qquad J u^+ = 0,\; S u^+ = 0,

    so only the base velocity jumps, :math:`\Delta v = u^+ - u = (\Delta_b,
    0)`, and :math:`v^+ = v^- + \Delta v` keeps the joint velocities. The loss
    of the whole body equals the rigid body's,
    :math:`\tfrac12 {v^-}^\top M v^- - \tfrac12 {v^+}^\top M v^+ =
    \tfrac12 u^\top M u - \tfrac12 {u^+}^\top M u^+ =
    \tfrac12 \Delta_b^\top M_{bb} \Delta_b \ge 0`
    (the cross terms only see :math:`(M v^-)_b = M_{bb} u_b`): it follows
    from the centre of mass's velocity and the leg's angle, not from how fast
    the foot itself descends. The contact rows are equalities (a bilateral
    impulse); the sign of the returned impulse is the caller's to check.

    Args:
        model: Pinocchio model with a free-flyer base (``nv = 6 + joints``).
        data: A workspace of ``model``.
        q: ``nq`` configuration at the impact.
        v_minus: ``nv`` pre-impact velocity.
        jacobian: ``c x nv`` contact Jacobian, ``c <= 6`` (e.g. the 3
            translation rows of the heel point).

    Returns:
        The :class:`HeelStrike`: ``v_plus`` is :math:`v^+`, ``impulse`` the
        ``c`` contact impulse, ``contact_velocity`` :math:`J u^+ = 0` (the
        rigid body's contact point at rest).

    Raises:
        InputDataError: On wrong shapes or non-finite input.
        ModelFittingError: If the base block of the contact Jacobian is rank
            deficient.
    """
    q, v_minus, J = _impact_input(model, q, v_minus, jacobian, rigid=True)
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    u = np.zeros(model.nv)
    u[:6] = np.linalg.solve(M[:6, :6], M[:6] @ v_minus)
    lock = np.eye(model.nv)[6:]
    stacked = np.vstack([J, lock])
    u_plus = np.array(pin.impulseDynamics(model, data, q, u, stacked, 0.0, 0.0))
    impulse = np.array(data.impulse_c)[: J.shape[0]]
    dv = u_plus - u
    dv[6:] = 0.0  # zero up to round-off: the joints are locked
    loss = 0.5 * float(u @ M @ u) - 0.5 * float(u_plus @ M @ u_plus)
    return HeelStrike(
        v_minus=v_minus,
        v_plus=v_minus + dv,
        impulse=impulse,
        energy_loss=loss,
        contact_velocity=J @ u_plus,
    )


def point_jacobian(frame_jacobian: np.ndarray, offset: np.ndarray) -> np.ndarray:
    r"""``3 x nv`` Jacobian of a point fixed in a frame, from the frame's own.

    With the ``6 x nv`` frame Jacobian :math:`[J_v; J_\omega]` (``LOCAL``) and
    the point at ``offset`` :math:`r` in that frame, the point's velocity in
    the frame's axes is :math:`v + \omega \times r`, i.e.
    :math:`J_p = J_v - [r]_\times J_\omega`.

    Args:
        frame_jacobian: ``6 x nv`` frame Jacobian (linear rows first).
        offset: ``3`` point position in the frame (m).

    Returns:
        ``3 x nv`` point Jacobian, in the frame's axes.
    """
    Jf = np.asarray(frame_jacobian, dtype=np.float64)
    r = np.asarray(offset, dtype=np.float64)
    if Jf.ndim != 2 or Jf.shape[0] != 6 or r.shape != (3,):
        raise InputDataError(
            f"Expected a 6 x nv frame Jacobian and a 3-vector offset, got "
            f"{Jf.shape} and {r.shape}."
        )
    skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    return Jf[:3] - skew @ Jf[3:]
