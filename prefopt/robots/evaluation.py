r"""Inverse dynamics of a generated gait: torques, contact wrench, COT, margins.

Per knot, floating-base RNEA gives :math:`\tau = M(q) a + h(q, v)` (18). In
single support the stance-sole wrench :math:`\lambda` (6, in the sole frame,
``LOCAL``) is unique: the base rows give :math:`J_{c,b}^\top \lambda =
\tau_b`, and the joint torques are :math:`\tau_j = \tau_{6:} - J_{c,j}^\top
\lambda`. :func:`contact_wrenches` also splits a double-support load by the
least-norm solution.

**Cost of transport** (the convention used throughout prefopt): the absolute
mechanical COT over one step,

.. math:: \mathrm{COT} = \frac{\sum_j \int_0^T |\tau_j \dot q_j|\,dt}{m g L},

with ``m`` the total mass (wearer + device), ``g = 9.81`` and ``L`` the step
length (the distance the CoM travels in one step); no credit for regenerated
negative work; trapezoidal rule over the knots.

**Margins** (positive means satisfied; ``feasible`` iff all are >= 0):

==================  ==========================================================
``zmp``             min distance of the ZMP (CoP) inside the foot rectangle (m)
``normal_force``    min vertical contact force over ``m g``
``friction``        ``1 - max |f_t| / (mu f_z)``
``joint_position``  min distance to a joint position limit (rad)
``joint_velocity``  ``1 - max |v_j| / v_max_j``
``torque``          ``1 - max |tau_j| / tau_max_j``
``clearance``       min swing-sole height over mid-swing minus ``min_clearance`` (m)
``foot_gap``        lateral gap between the foot plates minus ``min_foot_gap`` (m)
``ik``              ``ik_tol`` minus the max IK residual (m)
==================  ==========================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from prefopt.exceptions import InputDataError
from prefopt.robots.gait import GRAVITY, Gait, GaitGenerator
from prefopt.robots.gait_parameters import GaitParameters
from prefopt.robots.model import ExoskeletonModel
from prefopt.validation import check_numbers

__all__ = [
    "MARGIN_NAMES",
    "GaitEvaluation",
    "GaitEvaluator",
    "contact_wrenches",
    "cost_of_transport",
]

#: Names of the feasibility margins, in :meth:`GaitEvaluation.margin_vector` order.
MARGIN_NAMES = (
    "zmp",
    "normal_force",
    "friction",
    "joint_position",
    "joint_velocity",
    "torque",
    "clearance",
    "foot_gap",
    "ik",
)


def cost_of_transport(
    tau: np.ndarray, v: np.ndarray, t: np.ndarray, mass: float, distance: float
) -> float:
    r"""Absolute mechanical cost of transport :math:`\sum_j\int|\tau_j v_j|dt/(mgd)`.

    Args:
        tau: ``K x n`` actuator torques.
        v: ``K x n`` actuator velocities.
        t: ``K`` knot times.
        mass: Total mass ``m`` (kg).
        distance: Distance travelled ``d`` (m).

    Returns:
        The dimensionless COT.
    """
    tau, v, t = np.asarray(tau, dtype=float), np.asarray(v, dtype=float), np.asarray(t, dtype=float)
    if tau.ndim != 2 or tau.shape != v.shape or t.shape != tau.shape[:1]:
        raise InputDataError(
            f"Expected tau and v of shape K x n and t of shape K, got {tau.shape}, "
            f"{v.shape} and {t.shape}."
        )
    if not (np.isfinite(mass) and mass > 0 and np.isfinite(distance) and distance > 0):
        raise InputDataError(
            f"Expected a positive mass and distance, got mass {mass} and distance {distance}."
        )
    power = np.abs(tau * v).sum(axis=-1)
    energy = float(np.sum(0.5 * (power[1:] + power[:-1]) * np.diff(t)))
    return energy / (mass * GRAVITY * distance)


def contact_wrenches(tau_base: np.ndarray, jacobians: list[np.ndarray]) -> np.ndarray:
    r"""Contact wrenches that balance the base rows of the inverse dynamics.

    Solves :math:`\sum_i J_{i,b}^\top \lambda_i = \tau_b` (unique for one
    contact, least-norm for two).

    Args:
        tau_base: ``6`` base rows of RNEA.
        jacobians: One ``6 x nv`` contact Jacobian (``LOCAL``) per contact.

    Returns:
        ``c x 6`` wrenches (force, then moment) in each contact frame.
    """
    A = np.hstack([J[:, :6].T for J in jacobians])  # 6 x 6c
    if len(jacobians) == 1:
        lam = np.linalg.solve(A, tau_base)
    else:
        lam = np.linalg.lstsq(A, tau_base, rcond=None)[0]
    return lam.reshape(len(jacobians), 6)


@dataclass(frozen=True, eq=False)
class GaitEvaluation:
    """Evaluated gait: metrics, margins and the trajectories for plotting.

    Attributes:
        gait: The generated :class:`~prefopt.robots.gait.Gait` (``t``, ``q``,
            ``v``, ``a``; joint angles are ``gait.q[:, 7:]`` in
            ``joint_names`` order).
        joint_names: The 12 actuated joint names.
        cot: Absolute mechanical cost of transport.
        margins: Feasibility margins by name (see the module docstring).
        feasible: Whether every margin is non-negative.
        tau: ``K x 12`` joint torques (N m).
        wrench: ``K x 6`` stance-sole wrench (force, moment), sole frame.
        zmp: ``K x 2`` ZMP path (world ``x, y``).
        swing_sole: ``K x 3`` achieved swing-sole positions.
        ik_residual: ``K`` IK residuals (m).
    """

    gait: Gait
    joint_names: tuple[str, ...]
    cot: float
    margins: dict[str, float]
    feasible: bool
    tau: np.ndarray
    wrench: np.ndarray
    zmp: np.ndarray
    swing_sole: np.ndarray
    ik_residual: np.ndarray

    @property
    def params(self) -> GaitParameters:
        """The gait parameters."""
        return self.gait.params

    @property
    def time(self) -> np.ndarray:
        """``K`` knot times (s)."""
        return self.gait.t

    @property
    def joint_angles(self) -> np.ndarray:
        """``K x 12`` joint angles (rad), columns in ``joint_names`` order."""
        return self.gait.q[:, 7:]

    def margin_vector(self) -> np.ndarray:
        """Margins as a ``9`` array in :data:`MARGIN_NAMES` order."""
        return np.array([self.margins[k] for k in MARGIN_NAMES])

    def metrics(self) -> dict[str, float]:
        """Scalar summaries: COT, speed, peak torque, peak power, CoM height."""
        power = np.abs(self.tau * self.gait.v[:, 6:]).sum(axis=-1)
        return {
            "cost_of_transport": self.cot,
            "speed": self.params.step_length / self.params.step_duration,
            "peak_torque": float(np.abs(self.tau).max()),
            "peak_power": float(power.max()),
            "mean_power": float(power.mean()),
            "com_height": self.gait.com_height,
        }


class GaitEvaluator:
    """Generate and evaluate gaits of one exoskeleton (reuses one Pinocchio data).

    Args:
        exo: The exoskeleton model.
        num_knots: Knot intervals per step.
        min_clearance: Required swing-sole height over mid-swing (m).
        min_foot_gap: Required lateral gap between the foot plates (m).
        ik_tol: Largest acceptable IK residual (m).
        com_height: LIPM height; see :class:`~prefopt.robots.gait.GaitGenerator`.
    """

    def __init__(
        self,
        exo: ExoskeletonModel,
        *,
        num_knots: int = 30,
        min_clearance: float = 0.02,
        min_foot_gap: float = 0.05,
        ik_tol: float = 1e-4,
        com_height: float | None = None,
    ) -> None:
        finite = dict(min_clearance=min_clearance, min_foot_gap=min_foot_gap, com_height=com_height)
        check_numbers(ik_tol=(ik_tol, 0.0, None), **{k: (v, None, None) for k, v in finite.items()})
        self.exo = exo
        self.generator = GaitGenerator(exo, num_knots=num_knots, com_height=com_height)
        self.data = exo.model.createData()
        self.min_clearance = float(min_clearance)
        self.min_foot_gap = float(min_foot_gap)
        self.ik_tol = float(ik_tol)

    def evaluate(self, params: GaitParameters) -> GaitEvaluation:
        """Generate the gait of ``params`` and evaluate it."""
        if not isinstance(params, GaitParameters):
            raise InputDataError(
                f"Expected GaitParameters (e.g. GaitParameters.from_tensor(x)), got "
                f"{type(params).__name__}."
            )
        return self.evaluate_gait(self.generator.generate(params))

    def evaluate_gait(self, gait: Gait) -> GaitEvaluation:
        """Inverse dynamics, contact wrench, COT and margins of a generated gait.

        Infeasible gaits are reported through their margins, never raised.
        """
        exo, model, data = self.exo, self.exo.model, self.data
        stance_id, swing_id = exo.sole_frames
        local = pin.ReferenceFrame.LOCAL
        K = gait.t.size
        tau = np.empty((K, model.nv))
        J = np.empty((K, 6, model.nv))
        stance = np.empty((K, 3))
        swing = np.empty((K, 3))
        rnea = pin.rnea
        jacobians, frame_jac = pin.computeJointJacobians, pin.getFrameJacobian
        place = pin.updateFramePlacement
        for k in range(K):
            qk = gait.q[k]
            jacobians(model, data, qk)  # forward kinematics + joint Jacobians
            stance[k] = place(model, data, stance_id).translation
            swing[k] = place(model, data, swing_id).translation
            J[k] = frame_jac(model, data, stance_id, local)
            tau[k] = rnea(model, data, qk, gait.v[k], gait.a[k])
        # single support: J_base^T lambda = tau_base, batched over the knots
        Jt = np.swapaxes(J, -1, -2)  # K x nv x 6
        wrench = np.linalg.solve(Jt[:, :6], tau[:, :6, None])[..., 0]  # K x 6
        tau_j = tau[:, 6:] - (Jt[:, 6:] @ wrench[..., None])[..., 0]  # K x 12
        mass = exo.spec.total_mass
        f_z = wrench[:, 2]
        safe_fz = np.where(f_z > 1e-9, f_z, 1e-9)
        zmp_local = np.stack([-wrench[:, 4] / safe_fz, wrench[:, 3] / safe_fz], -1)
        zmp = stance[:, :2] + zmp_local  # the stance sole is level
        ik_residual = np.maximum.reduce(
            [
                np.linalg.norm(stance - gait.stance_sole, axis=-1),
                np.linalg.norm(swing - gait.swing_sole_ref, axis=-1),
                gait.com_error,
                gait.overreach,
            ]
        )
        margins = self._margins(gait, tau_j, wrench, zmp_local, swing, ik_residual)
        cot = cost_of_transport(
            tau_j, gait.v[:, 6:], gait.t, mass, gait.params.step_length
        )
        if not np.isfinite(cot):  # (min() would keep a NaN margin)
            ik = margins["ik"]
            margins["ik"] = -1.0 if np.isnan(ik) else min(ik, -1.0)
        return GaitEvaluation(
            gait=gait,
            joint_names=exo.joint_names,
            cot=cot,
            margins=margins,
            feasible=bool(all(m >= 0 for m in margins.values())),
            tau=tau_j,
            wrench=wrench,
            zmp=zmp,
            swing_sole=swing,
            ik_residual=ik_residual,
        )

    def _margins(
        self,
        gait: Gait,
        tau: np.ndarray,
        wrench: np.ndarray,
        zmp_local: np.ndarray,
        swing: np.ndarray,
        ik_residual: np.ndarray,
    ) -> dict[str, float]:
        exo, spec = self.exo, self.exo.spec
        half = np.array([spec.foot_length / 2, spec.foot_width / 2])
        f_z = wrench[:, 2]
        f_t = np.hypot(wrench[:, 0], wrench[:, 1])
        q_j, v_j = gait.q[:, 7:], gait.v[:, 6:]
        tau_mid = gait.t / gait.params.step_duration
        mid = (tau_mid >= 0.25) & (tau_mid <= 0.75)
        gap = np.abs(gait.stance_sole[1] - swing[:, 1]) - spec.foot_width
        zmp_margin = (half - np.abs(zmp_local)).min(axis=-1)
        zmp_margin = np.where(f_z > 0, zmp_margin, -np.inf)
        return {
            "zmp": float(zmp_margin.min()),
            "normal_force": float(f_z.min() / (spec.total_mass * GRAVITY)),
            "friction": float(
                1 - (f_t / (spec.friction * np.maximum(f_z, 1e-9))).max()
            ),
            "joint_position": float(
                np.minimum(q_j - exo.lower_limits, exo.upper_limits - q_j).min()
            ),
            "joint_velocity": float(1 - (np.abs(v_j) / exo.velocity_limits).max()),
            "torque": float(1 - (np.abs(tau) / exo.effort_limits).max()),
            "clearance": float(swing[mid, 2].min() - self.min_clearance),
            "foot_gap": float(gap.min() - self.min_foot_gap),
            "ik": float(self.ik_tol - ik_residual.max()),
        }
