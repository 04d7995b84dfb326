r"""Inverse dynamics of a generated gait: torques, contact wrenches, impact, COT.

Per knot, floating-base RNEA gives :math:`\tau = M(q) a + h(q, v)` (18). In
single support the stance-sole wrench :math:`\lambda` (6, in the sole frame,
``LOCAL``) is unique: the base rows give :math:`J_{c,b}^\top \lambda =
\tau_b`. In double support the two sole wrenches are split by the
non-negative least squares of :mod:`prefopt.robots.contact` (unilateral corner
forces inside friction pyramids). The weight transfer comes from the motion:
the generator's ZMP ramps from the trailing to the leading foot, so the
balance itself moves the load (the trailing foot carries about ``m g`` when
double support starts and nothing when it ends); the split's load shares,
moving linearly the same way, only choose among the exact splits. The joint
torques are :math:`\tau_j = \tau_{6:} - \sum_i J_{i,j}^\top \lambda_i`. The
heel strike at the end of the step is the plastic impact map of walking-robot
models (Hurmuzlu & Marghitu 1994, Int J Robot Res 13:82; Westervelt et al.,
*Feedback Control of Dynamic Bipedal Robot Locomotion*, 2007), computed by
:func:`prefopt.robots.impact.heel_strike` (``pin.impulseDynamics``): the
landing sole's flat contact (6 rows) is imposed with the joints free, and the
trailing sole, which stays down for the next double support, keeps its
contact (6 rows). The loss is set by the landing foot's velocity, which the
generator derives from the body's descent along the leading leg, weighted by
the inertia the whole body presents at that foot; with a vaulting centre of
mass it grows as the fourth power of the step length at a fixed step
frequency, as in the compass-gait collision of Kuo (2002) and Donelan, Kram &
Kuo (2002). ``impact="rigid"`` instead holds the joints rigid over the impact
(:func:`prefopt.robots.impact.rigid_heel_strike`, the body pivoting about the
landing sole's centre): an upper bound that also stops the body's sideways
and rolling motion.

**Energy of a step** (trapezoidal rule over the knots; joint power
:math:`P_j = \tau_j \dot q_j`):

* ``positive_work`` :math:`W^+ = \sum_j\int \max(P_j, 0)\,dt`,
* ``negative_work`` :math:`W^- = \sum_j\int \max(-P_j, 0)\,dt` (a magnitude),
* ``push_off_work``: the positive joint work in the push-off windows, the
  trailing (right) leg's in double support plus the stance (left) leg's over
  the last ``T_ds`` of single support (the same leg, one step apart; part of
  :math:`W^+`). The windows do not depend on the push-off share ``p``, and the
  work in them includes supporting the body, not only the push-off: the
  pre-emptive push-off's own cost is the difference from ``p = 0``.
* ``collision_energy`` :math:`E_c`: kinetic energy lost at heel strike,
  resupplied by positive actuator work in every step,
* ``collision_cot``: its share of the COT, and ``step_energy``: the numerator
  of the COT below (J per step).

**Cost of transport** (the convention used throughout prefopt): over a full
stride (two mirrored steps, distance ``2 L``),

.. math::

    \mathrm{COT} = \frac{W^+/\eta^+ + (1/\eta^- - r)\,W^- + E_c/\eta^+}{m g L},

with positive and negative work efficiencies :math:`\eta^\pm` (default 1: the
absolute mechanical COT, comparable with published mechanical COTs) and the
regeneration factor ``r`` (default 0: negative work is dissipated, none is
recovered; ``eta- = r = 1`` counts positive work only). ``m`` is the total mass
(wearer + device) and ``g = 9.81``. :func:`cost_of_transport` is the joint part
with the defaults, :math:`\sum_j\int|\tau_j\dot q_j|dt / (m g d)`.

**Margins** (positive means satisfied; ``feasible`` iff all are >= 0):

==================  ==========================================================
``zmp``             min distance of the CoP inside its foot rectangle (m); in
                    double support of each loaded foot, and minus
                    ``(foot_length / 2) * residual / (m g)`` where the feet
                    cannot supply the wrench
``normal_force``    min total vertical contact force over ``m g``
``friction``        ``1 - max |f_t| / (mu f_z)`` over the loaded feet
``joint_position``  min distance to a joint position limit (rad)
``joint_velocity``  ``1 - max |v_j| / v_max_j``
``torque``          ``1 - max |tau_j| / tau_avail_j(v_j)``: the actuator's
                    torque-speed envelope (:mod:`prefopt.robots.device`)
``clearance``       min swing-sole height over mid-swing minus ``min_clearance`` (m)
``foot_gap``        lateral gap between the foot plates minus ``min_foot_gap`` (m)
``ik``              ``ik_tol`` minus the max IK residual (m)
==================  ==========================================================
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from prefopt.exceptions import InputDataError, ModelFittingError
from prefopt.robots.contact import friction_pyramid, split_contact_wrench
from prefopt.robots.gait import GRAVITY, Gait, GaitGenerator
from prefopt.robots.gait_parameters import GaitParameters
from prefopt.robots.impact import HeelStrike, heel_strike, point_jacobian, rigid_heel_strike
from prefopt.robots.margins import gait_margins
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


def contact_wrenches(
    tau_base: np.ndarray,
    jacobians: list[np.ndarray],
    *,
    foot_size: tuple[float, float] = (0.26, 0.14),
    friction: float = 0.7,
    shares: np.ndarray | None = None,
) -> np.ndarray:
    r"""Contact wrenches that balance the base rows of the inverse dynamics.

    Solves :math:`\sum_i J_{i,b}^\top \lambda_i = \tau_b`: uniquely for one
    contact; for two or more by the friction-pyramid NNLS of
    :func:`~prefopt.robots.contact.split_contact_wrench`.

    Args:
        tau_base: ``6`` base rows of RNEA.
        jacobians: One ``6 x nv`` contact Jacobian (``LOCAL``) per contact.
        foot_size: Foot-plate ``(length, width)`` (m) of every contact.
        friction: Coulomb coefficient of the feet.
        shares: ``c`` load shares (equal if omitted).

    Returns:
        ``c x 6`` wrenches (force, then moment) in each contact frame.
    """
    if len(jacobians) == 1:
        return np.linalg.solve(jacobians[0][:, :6].T, tau_base).reshape(1, 6)
    pyramid = friction_pyramid(foot_size[0], foot_size[1], friction)
    J = np.stack(jacobians)[None]
    sh = None if shares is None else np.asarray(shares, dtype=np.float64)[None]
    return split_contact_wrench(np.asarray(tau_base)[None], J, pyramid, sh)[0][0]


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
        trailing_wrench: ``K x 6`` trailing-sole wrench (zero in single support).
        impact: The heel strike at the end of the step.
        energy: The energy terms of the step and the COT (module docstring).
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
    trailing_wrench: np.ndarray | None = None
    impact: HeelStrike | None = None
    energy: dict[str, float] | None = None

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
        """Scalar summaries: COT and its terms, speed, peak torque and power."""
        power = np.abs(self.tau * self.gait.v[:, 6:]).sum(axis=-1)
        return {
            "cost_of_transport": self.cot,
            **{k: v for k, v in (self.energy or {}).items() if k != "cost_of_transport"},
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
        double_support: Double-support share of a step (generator).
        touchdown_velocity: Swing-sole speed at heel strike (m/s; by default
            the body's descent along the leading leg, see the generator).
        push_off: Share of the CoM's redirection done before heel strike
            (generator).
        positive_efficiency: Efficiency ``eta+`` of positive work, in ``(0, 1]``.
        negative_efficiency: Efficiency ``eta-`` of negative work, positive.
        regeneration: Fraction ``r`` of negative work recovered, in
            ``[0, 1 / eta-]``.
        impact: ``"free"`` (the joints free over the heel strike, the impact
            map of walking-robot models) or ``"rigid"`` (the joints held
            rigid, the body pivoting about the landing sole's centre).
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
        double_support: float = 0.2,
        touchdown_velocity: float | None = None,
        push_off: float = 0.5,
        positive_efficiency: float = 1.0,
        negative_efficiency: float = 1.0,
        regeneration: float = 0.0,
        impact: str = "free",
    ) -> None:
        finite = dict(min_clearance=min_clearance, min_foot_gap=min_foot_gap, com_height=com_height)
        check_numbers(
            ik_tol=(ik_tol, 0.0, None),
            double_support=(double_support, 0.0, None),
            touchdown_velocity=(touchdown_velocity, None, None),
            push_off=(push_off, 0.0, None),
            positive_efficiency=(positive_efficiency, None, None),
            negative_efficiency=(negative_efficiency, None, None),
            regeneration=(regeneration, None, None),
            **{k: (v, None, None) for k, v in finite.items()},
        )
        if not (math.isfinite(positive_efficiency) and 0 < positive_efficiency <= 1):
            raise InputDataError(
                f"Expected positive_efficiency in (0, 1], got {positive_efficiency}."
            )
        if not (math.isfinite(negative_efficiency) and negative_efficiency > 0):
            raise InputDataError(
                f"Expected a positive negative_efficiency, got {negative_efficiency}."
            )
        if not (math.isfinite(regeneration) and 0 <= regeneration <= 1 / negative_efficiency):
            raise InputDataError(
                f"Expected regeneration in [0, 1 / negative_efficiency] = "
                f"[0, {1 / negative_efficiency:.4g}], got {regeneration}."
            )
        if not isinstance(impact, str) or impact not in ("free", "rigid"):
            raise InputDataError(f"Expected impact 'free' or 'rigid', got {impact!r}.")
        self.impact = impact
        self.exo = exo
        self.generator = GaitGenerator(
            exo,
            num_knots=num_knots,
            com_height=com_height,
            double_support=double_support,
            touchdown_velocity=touchdown_velocity,
            push_off=push_off,
        )
        self.positive_efficiency = float(positive_efficiency)
        self.negative_efficiency = float(negative_efficiency)
        self.regeneration = float(regeneration)
        spec = exo.spec
        self._pyramid = friction_pyramid(spec.foot_length, spec.foot_width, spec.friction)
        # the landing point: the sole's centre, under the ankle (with steps of
        # 8-18 cm a heel point would land behind the centre of mass)
        self._landing_point = np.zeros(3)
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
        """Inverse dynamics, contact wrenches, impact, COT and margins of a gait.

        Infeasible gaits are reported through their margins, never raised.
        """
        exo, model, data = self.exo, self.exo.model, self.data
        stance_id, swing_id = exo.sole_frames
        local = pin.ReferenceFrame.LOCAL
        K = gait.t.size
        ds = gait.in_double_support
        tau = np.empty((K, model.nv))
        J = np.zeros((K, 2, 6, model.nv))  # the trailing sole only where used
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
            J[k, 0] = frame_jac(model, data, stance_id, local)
            if ds[k] or k == K - 1:
                J[k, 1] = frame_jac(model, data, swing_id, local)
            tau[k] = rnea(model, data, qk, gait.v[k], gait.a[k])
        Jt = np.swapaxes(J, -1, -2)  # K x 2 x nv x 6
        # single support: J_base^T lambda = tau_base, batched over the knots
        wrench = np.linalg.solve(Jt[:, 0, :6], tau[:, :6, None])[..., 0]  # K x 6
        trailing = np.zeros((K, 6))
        residual = np.zeros(K)
        broken = not (np.isfinite(tau).all() and np.isfinite(J).all())
        if ds.any() and broken:  # reported by the margins (NaN COT), not raised
            wrench[ds], trailing[ds], residual[ds] = np.nan, np.nan, np.nan
        elif ds.any():
            share = np.clip(gait.t[ds] / gait.double_support, 0.0, 1.0)
            shares = np.stack([0.05 + share, 1.05 - share], -1)  # lead, trail
            split, residual[ds] = split_contact_wrench(
                tau[ds, :6], J[ds], self._pyramid, shares
            )
            wrench[ds], trailing[ds] = split[:, 0], split[:, 1]
        tau_j = (
            tau[:, 6:]
            - (Jt[:, 0, 6:] @ wrench[..., None])[..., 0]
            - (Jt[:, 1, 6:] @ trailing[..., None])[..., 0] * ds[:, None]
        )  # K x 12
        # heel strike at the end of the step (the landing sole is index 1)
        impact: HeelStrike | None = None
        if not broken and np.isfinite(gait.v[-1]).all():
            try:
                impact = self._heel_strike(gait.q[-1], gait.v[-1], J[-1])
            except ModelFittingError:  # singular contacts: a NaN COT flags it
                impact = None
        f_z = wrench[:, 2] + trailing[:, 2]
        safe_fz = np.where(f_z > 1e-9, f_z, 1e-9)
        # combined centre of pressure (level soles at z = 0)
        cop_x = stance[:, 0] * wrench[:, 2] - wrench[:, 4] + (
            gait.trailing_sole[0] * trailing[:, 2] - trailing[:, 4]
        ) * ds
        cop_y = stance[:, 1] * wrench[:, 2] + wrench[:, 3] + (
            gait.trailing_sole[1] * trailing[:, 2] + trailing[:, 3]
        ) * ds
        zmp = np.stack([cop_x, cop_y], -1) / safe_fz[:, None]
        ik_residual = np.maximum.reduce(
            [
                np.linalg.norm(stance - gait.stance_sole, axis=-1),
                np.linalg.norm(np.where(ds[:, None], 0.0, swing - gait.swing_sole_ref), axis=-1),
                np.linalg.norm(np.where(ds[:, None], swing - gait.trailing_sole, 0.0), axis=-1),
                gait.com_error,
                gait.overreach,
            ]
        )
        margins = gait_margins(
            exo, gait, tau_j, wrench, trailing, residual, zmp, swing, ik_residual,
            min_clearance=self.min_clearance,
            min_foot_gap=self.min_foot_gap,
            ik_tol=self.ik_tol,
        )  # fmt: skip
        energy = self._energy(gait, tau_j, impact)
        cot = energy["cost_of_transport"]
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
            trailing_wrench=trailing,
            impact=impact,
            energy=energy,
        )

    def _heel_strike(self, q: np.ndarray, v: np.ndarray, soles: np.ndarray) -> HeelStrike:
        """The impact at ``q, v`` given the ``2 x 6 x nv`` (stance, landing) sole Jacobians."""
        model, data = self.exo.model, self.data
        if self.impact == "rigid":
            landing = point_jacobian(soles[1], self._landing_point)
            return rigid_heel_strike(model, data, q, v, landing)
        return heel_strike(model, data, q, v, np.concatenate([soles[1], soles[0]]))

    def _energy(
        self, gait: Gait, tau: np.ndarray, impact: HeelStrike | None
    ) -> dict[str, float]:
        """Work terms of the step and the COT (see the module docstring)."""
        power = tau * gait.v[:, 6:]  # K x 12
        dt = np.diff(gait.t)
        w = np.zeros(gait.t.size)  # trapezoidal weights
        w[:-1] += dt / 2
        w[1:] += dt / 2
        positive = float(w @ np.maximum(power, 0.0).sum(-1))
        negative = float(w @ np.maximum(-power, 0.0).sum(-1))
        # the push-off windows: the stance leg's last T_ds before heel strike and
        # the trailing leg's double support (the same leg, one step apart)
        lead, trail = self.exo.leg_slice("left"), self.exo.leg_slice("right")
        ds = gait.in_double_support
        late = gait.t > gait.params.step_duration - gait.double_support + 1e-12
        push_off = float(
            (w * ds) @ np.maximum(power[:, trail], 0.0).sum(-1)
            + (w * late) @ np.maximum(power[:, lead], 0.0).sum(-1)
        )
        collision = float("nan") if impact is None else impact.energy_loss
        if collision < -1e-9:  # a plastic impact never adds energy
            raise ModelFittingError(
                f"The heel strike added {-collision:.3g} J of kinetic energy; expected a "
                "non-negative loss."
            )
        eta_p, eta_n, r = (
            self.positive_efficiency, self.negative_efficiency, self.regeneration
        )
        energy = positive / eta_p + (1 / eta_n - r) * negative + collision / eta_p
        weight_distance = self.exo.spec.total_mass * GRAVITY * gait.params.step_length
        return {
            "cost_of_transport": energy / weight_distance,
            "collision_energy": collision,
            "push_off_work": push_off,
            "positive_work": positive,
            "negative_work": negative,
            "collision_cot": collision / eta_p / weight_distance,
            "step_energy": energy,
        }
