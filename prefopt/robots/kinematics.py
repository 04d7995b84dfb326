r"""Inverse kinematics of the exoskeleton: closed-form legs and whole-body Newton.

Two computation paths, cross-checked in the tests:

* :func:`leg_ik` solves one leg in closed form (the three hip axes intersect
  and the two ankle axes intersect, so hip-yaw-roll-pitch / knee /
  ankle-pitch-roll has the classic analytic solution), vectorized over knots.
  The gait generator uses it, with a chord-Newton iteration on the pelvis
  position for the centre of mass (:mod:`prefopt.robots.gait`).
* :func:`whole_body_ik` is a damped Newton (Levenberg-Marquardt) on the
  configuration manifold in Pinocchio: 18 equations (stance sole SE(3), swing
  sole SE(3), CoM, pelvis orientation) in 18 unknowns, warm-started from a
  given configuration.

Angles: pelvis orientation is ``R = Ry(pitch) Rx(roll)`` (Pinocchio's
``rpyToMatrix(roll, pitch, 0)``); the feet stay flat.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from prefopt.exceptions import InputDataError
from prefopt.robots.model import ExoskeletonModel

__all__ = [
    "IKTarget",
    "configuration",
    "leg_ik",
    "pelvis_quaternion",
    "pelvis_rotation",
    "whole_body_ik",
]


def pelvis_rotation(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """``R = Ry(pitch) Rx(roll)``; ``N`` angles (rad) -> ``N x 3 x 3``."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    R = np.empty((*np.shape(roll), 3, 3))
    R[..., 0, :] = np.stack([cp, sp * sr, sp * cr], -1)
    R[..., 1, :] = np.stack([np.zeros_like(cr), cr, -sr], -1)
    R[..., 2, :] = np.stack([-sp, cp * sr, cp * cr], -1)
    return R


def pelvis_quaternion(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Quaternion ``(x, y, z, w)`` of ``Ry(pitch) Rx(roll)``, ``N -> N x 4``."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    return np.stack([cp * sr, sp * cr, -sp * sr, cp * cr], -1)


def leg_ik(
    exo: ExoskeletonModel,
    side: str | np.ndarray,
    pelvis_pos: np.ndarray,
    pelvis_rot: np.ndarray,
    sole_pos: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    r"""Closed-form inverse kinematics of one leg with a flat foot.

    Args:
        exo: The exoskeleton model.
        side: ``"left"`` or ``"right"``, or ``N`` signs (``+1`` left, ``-1``
            right) to solve both legs in one batch.
        pelvis_pos: ``N x 3`` pelvis (hip-centre) positions in the world.
        pelvis_rot: ``N x 3 x 3`` pelvis rotations.
        sole_pos: ``N x 3`` target sole positions (the sole stays level).

    Returns:
        A tuple ``(angles, overreach)``: ``N x 6`` joint angles (hip yaw, roll,
        pitch, knee, ankle pitch, roll) and ``N`` amounts (m) by which the
        target is out of the leg's reach (0 when reachable; the knee is then
        clamped straight or folded).
    """
    spec = exo.spec
    A, B = spec.thigh_length, spec.shank_length
    if isinstance(side, str):
        if side not in ("left", "right"):
            raise InputDataError(f"Expected side 'left' or 'right', got {side!r}.")
        sign = np.array(1.0 if side == "left" else -1.0)
    else:
        sign = np.asarray(side, dtype=np.float64)
    half = (sign * spec.hip_width / 2)[..., None]
    r = pelvis_pos + pelvis_rot[..., :, 1] * half - sole_pos  # hip - sole, N x 3
    rx, ry = r[..., 0], r[..., 1]
    rz = r[..., 2] - spec.ankle_height  # hip - ankle, in the (level) foot frame
    w2 = ry * ry + rz * rz
    dist = np.sqrt(rx * rx + w2)
    overreach = np.maximum(dist - (A + B), 0.0) + np.maximum(abs(A - B) - dist, 0.0)
    cos_knee = (dist * dist - (A * A + B * B)) / (2 * A * B)
    knee = np.arccos(np.minimum(np.maximum(cos_knee, -1.0), 1.0))
    w = np.sqrt(w2)
    ankle_roll = np.arctan2(ry, rz)
    ankle_pitch = np.arctan2(-rx, w) - np.arctan2(
        A * np.sin(knee), A * np.cos(knee) + B
    )
    # hip rotation R_hip = P^T Rx(-q5) Ry(-(q3 + q4)) for a flat foot; only the
    # entries that the yaw-roll-pitch decomposition needs are formed
    c5, s5 = rz / w, ry / w
    ct, st = np.cos(knee + ankle_pitch), np.sin(knee + ankle_pitch)
    P = pelvis_rot
    r01 = P[..., 1, 0] * c5 - P[..., 2, 0] * s5
    r11 = P[..., 1, 1] * c5 - P[..., 2, 1] * s5
    r21 = P[..., 1, 2] * c5 - P[..., 2, 2] * s5
    m2 = P[..., 1, 2] * s5 + P[..., 2, 2] * c5
    r20 = P[..., 0, 2] * ct + m2 * st
    r22 = m2 * ct - P[..., 0, 2] * st
    angles = np.empty((*knee.shape, 6))
    angles[..., 0] = np.arctan2(-r01, r11)
    angles[..., 1] = np.arcsin(np.minimum(np.maximum(r21, -1.0), 1.0))
    angles[..., 2] = np.arctan2(-r20, r22)
    angles[..., 3] = knee
    angles[..., 4] = ankle_pitch
    angles[..., 5] = ankle_roll
    return angles, overreach


def configuration(
    exo: ExoskeletonModel,
    pelvis_pos: np.ndarray,
    roll: np.ndarray,
    pitch: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
) -> np.ndarray:
    """Assemble ``N x 19`` configurations from base pose and leg angles.

    Args:
        exo: The exoskeleton model.
        pelvis_pos: ``N x 3`` pelvis positions.
        roll: ``N`` pelvis roll angles (rad).
        pitch: ``N`` pelvis pitch angles (rad).
        left: ``N x 6`` left-leg angles.
        right: ``N x 6`` right-leg angles.

    Returns:
        ``N x 19`` configurations (free-flyer quaternion ``x, y, z, w``).
    """
    q = np.empty((pelvis_pos.shape[0], exo.model.nq))
    q[:, :3] = pelvis_pos
    q[:, 3:7] = pelvis_quaternion(roll, pitch)
    q[:, 7:][:, exo.leg_slice("left")] = left
    q[:, 7:][:, exo.leg_slice("right")] = right
    return q


@dataclass(frozen=True)
class IKTarget:
    """Targets of the whole-body IK at one knot.

    Attributes:
        left_sole: Desired left-sole placement.
        right_sole: Desired right-sole placement.
        com: Desired centre of mass, shape ``3``.
        pelvis: Desired pelvis rotation, ``3 x 3``.
    """

    left_sole: pin.SE3
    right_sole: pin.SE3
    com: np.ndarray
    pelvis: np.ndarray


def _ik_residual(
    exo: ExoskeletonModel, data: pin.Data, q: np.ndarray, target: IKTarget
) -> tuple[np.ndarray, np.ndarray]:
    model = exo.model
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    rows, jacs = [], []
    for frame, des in zip(
        exo.sole_frames, (target.left_sole, target.right_sole), strict=True
    ):
        err = pin.log6(des.actInv(data.oMf[frame])).vector
        J = pin.getFrameJacobian(model, data, frame, pin.ReferenceFrame.LOCAL)
        rows.append(err)
        jacs.append(pin.Jlog6(pin.exp6(err)) @ J)
    Jcom = pin.jacobianCenterOfMass(model, data, q, False)
    rows.append(data.com[0] - target.com)
    jacs.append(Jcom)
    Rp = data.oMf[exo.pelvis_frame].rotation
    err_r = pin.log3(target.pelvis.T @ Rp)
    Jp = pin.getFrameJacobian(model, data, exo.pelvis_frame, pin.ReferenceFrame.LOCAL)
    rows.append(err_r)
    jacs.append(pin.Jlog3(pin.exp3(err_r)) @ Jp[3:])
    return np.concatenate(rows), np.vstack(jacs)


def whole_body_ik(
    exo: ExoskeletonModel,
    data: pin.Data,
    q0: np.ndarray,
    target: IKTarget,
    *,
    tol: float = 1e-10,
    max_iter: int = 50,
    damping: float = 1e-8,
) -> tuple[np.ndarray, float, int]:
    r"""Damped Newton whole-body IK on the configuration manifold.

    Solves ``e(q) = 0`` for 18 task errors with steps
    :math:`\delta v = -(J^\top J + \lambda I)^{-1} J^\top e` and
    ``q <- pin.integrate(model, q, delta_v)``.

    Args:
        exo: The exoskeleton model.
        data: A Pinocchio workspace of ``exo.model``.
        q0: ``19`` warm start.
        target: The task targets.
        tol: Stop when the error norm is below this.
        max_iter: Iteration limit.
        damping: Levenberg-Marquardt damping ``lambda``.

    Returns:
        A tuple ``(q, residual, iterations)``.
    """
    q = np.array(q0, dtype=np.float64)
    eye = np.eye(exo.model.nv)
    err = np.full(1, np.inf)
    for it in range(max_iter):
        err, J = _ik_residual(exo, data, q, target)
        if np.linalg.norm(err) < tol:
            return q, float(np.linalg.norm(err)), it
        dv = -np.linalg.solve(J.T @ J + damping * eye, J.T @ err)
        q = pin.integrate(exo.model, q, dv)
    err, _ = _ik_residual(exo, data, q, target)
    return q, float(np.linalg.norm(err)), max_iter
