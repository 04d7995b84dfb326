"""Feasibility margins of an evaluated gait: CoP, contact forces, limits, IK.

The margins are defined in :mod:`prefopt.robots.evaluation`; positive means
satisfied. In double support the combined centre of pressure is measured
against the convex hull of both feet, and a wrench the feet cannot supply (the
contact split's residual) makes the margin negative.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull

from prefopt.robots.device import available_torque
from prefopt.robots.gait import GRAVITY, Gait
from prefopt.robots.model import ExoskeletonModel

__all__ = ["gait_margins"]


def gait_margins(
exo: ExoskeletonModel,
gait: Gait,
    tau: np.ndarray,
    wrench: np.ndarray,
    trailing: np.ndarray,
    residual: np.ndarray,
    zmp: np.ndarray,
    swing: np.ndarray,
    ik_residual: np.ndarray,
    *,
    min_clearance: float,
    min_foot_gap: float,
    ik_tol: float,
) -> dict[str, float]:
    """Feasibility margins of an evaluated gait (see :mod:`prefopt.robots.evaluation`).

    Args:
        exo: The exoskeleton model.
        gait: The generated gait (``K`` knots).
        tau: ``K x 12`` joint torques.
        wrench: ``K x 6`` leading (stance) sole wrench.
        trailing: ``K x 6`` trailing sole wrench (zero in single support).
        residual: ``K`` unbalanced base wrench of the contact split (0 if none).
        zmp: ``K x 2`` combined centre of pressure (world ``x, y``).
        swing: ``K x 3`` achieved swing-sole positions.
        ik_residual: ``K`` IK residuals (m).
        min_clearance: Required swing-sole height over mid-swing (m).
        min_foot_gap: Required lateral gap between the foot plates (m).
        ik_tol: Largest acceptable IK residual (m).

    Returns:
        The margins by name (:data:`~prefopt.robots.evaluation.MARGIN_NAMES`);
        positive means satisfied.
    """
    spec = exo.spec
    weight = spec.total_mass * GRAVITY
    half = np.array([spec.foot_length / 2, spec.foot_width / 2])
    ds = gait.in_double_support
    q_j, v_j = gait.q[:, 7:], gait.v[:, 6:]
    tau_mid = (gait.t - gait.double_support) / (
        gait.params.step_duration - gait.double_support
    )
    mid = (tau_mid >= 0.25) & (tau_mid <= 0.75)
    gap = np.abs(gait.stance_sole[1] - swing[:, 1]) - spec.foot_width

    # single support: the CoP in the stance foot; double support: the
    # combined CoP in the convex hull of both feet, minus the unbalanced wrench
    fz = np.maximum(wrench[:, 2], 1e-9)
    cop = np.stack([-wrench[:, 4] / fz, wrench[:, 3] / fz], -1)
    zmp_margin = (half - np.abs(cop)).min(-1)
    zmp_margin = np.where(wrench[:, 2] > 0, zmp_margin, -np.inf)
    f_z = wrench[:, 2] + trailing[:, 2] * ds
    f_t = np.hypot(wrench[:, 0] + trailing[:, 0] * ds, wrench[:, 1] + trailing[:, 1] * ds)
    if ds.any():
        hull = _support_hull(gait.stance_sole[:2], gait.trailing_sole[:2], half)
        inside = -(zmp[ds] @ hull[:, :2].T + hull[:, 2]).max(-1)
        zmp_margin[ds] = inside - half[0] * residual[ds] / weight
    peak, speed = exo.effort_limits, exo.velocity_limits
    avail = np.maximum(available_torque(v_j, peak, speed), 1e-3 * peak)
    return {
        "zmp": float(zmp_margin.min()),
        "normal_force": float(f_z.min() / weight),
        "friction": float(1 - (f_t / (spec.friction * np.maximum(f_z, 1e-9))).max()),
        "joint_position": float(
            np.minimum(q_j - exo.lower_limits, exo.upper_limits - q_j).min()
        ),
        "joint_velocity": float(1 - (np.abs(v_j) / speed).max()),
        "torque": float(1 - (np.abs(tau) / avail).max()),
        "clearance": float(swing[mid, 2].min() - min_clearance),
        "foot_gap": float(gap.min() - min_foot_gap),
        "ik": float(ik_tol - ik_residual.max()),
    }


def _support_hull(a: np.ndarray, b: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Edges ``(n_x, n_y, c)`` (unit outward normals) of the hull of two level feet.

    A point ``p`` is inside iff ``n . p + c <= 0`` for every edge.
    """
    corners = np.array([[sx * half[0], sy * half[1]] for sx in (1, -1) for sy in (1, -1)])
    return ConvexHull(np.concatenate([a + corners, b + corners])).equations
