r"""A periodic walking-gait generator driven by the six gait parameters.

One step of a periodic gait, from one heel strike to the next, with the left
foot leading and the right foot trailing (the next step is its mirror image).
With step length ``L``, duration ``T``, width ``W``, clearance ``h``, peak
pelvis roll ``phi`` and pelvis pitch ``theta`` the step has two phases:

* **Double support** ``[0, T_ds]`` with ``T_ds = ds T``: the left foot has just
  struck at ``(0, W/2, 0)``, the right (trailing) foot is still down at
  ``(-L, -W/2, 0)``; the weight moves from the trailing to the leading foot and
  the trailing leg pushes off (the step-to-step transition).
* **Single support** ``[T_ds, T]``: the right foot swings from ``x = -L`` to
  ``x = +L`` along a minimum-jerk profile and strikes at ``t = T`` while still
  descending at the touchdown velocity ``v_td``:
  :math:`z = A\,64\tau^3(1-\tau)^3 + v_{td} T_{ss}\,\tau^3(1 - \tau)`,
  ``tau = (t - T_ds) / T_ss``, with ``A`` set so the peak height is ``h``.
* **Centre of mass**: horizontally the periodic linear-inverted-pendulum
  solution (:math:`\omega = \sqrt{g / z_c}`, :math:`\ddot x_G = \omega^2
  (x_G - p)`) whose ZMP ``p`` ramps linearly from the trailing to the leading
  foot over double support (``x: -L -> 0``, ``y: -W/2 -> W/2``) and stays on
  the leading foot in single support, so the load moves from the trailing to
  the leading foot (weight transfer); closed form per phase, periodic up to
  the step (``x``) and the mirror (``y``), see :func:`_lipm_axis`. Vertically
  it **vaults** over the stance leg, on the arc of a rigid leg of
  length ``z_c`` pivoting about the stance foot,
  :math:`z_G = \sqrt{z_c^2 - (x_G - x_f)^2}`. In double support the height
  blends (minimum-jerk weight ``s``) from the trailing foot's arc
  (``x_f = -L``) to the leading foot's (``x_f = 0``), which redirects the
  centre-of-mass velocity from downward to upward. On the arc alone the centre
  of mass arrives at heel strike moving down and forward, as in the
  inverted-pendulum models of walking (Kuo, Donelan & Ruina 2005, Exerc Sport
  Sci Rev 33:88).
* **Push-off before the impact**: over the last ``T_ds`` of single support the
  stance leg (the next step's trailing leg) lifts the centre of mass above its
  arc, a bump :math:`c \propto u^4 (1 - u)^3` spanning ``[T - T_ds, T + T_ds]``
  that redirects the share ``p`` of the CoM's velocity change from the trailing
  to the leading arc before heel strike (the mechanism of Kuo 2002, J Biomech
  Eng 124:113: a push-off just before heel strike leaves less velocity for the
  collision to dissipate); the rest is left to the collision and to double
  support.
* **Pelvis**: constant pitch ``theta``; roll ``-phi * y_G / max(y_G)``, i.e.
  the swing-side hip is raised by up to ``phi`` at mid-stance.
* **Whole-body IK** per knot (:mod:`prefopt.robots.kinematics`): closed-form
  legs, the pelvis position iterated until Pinocchio's CoM meets its
  reference (chord Newton with a Jacobian cached per pelvis pitch).
* **Velocities and accelerations** by fourth-order central differences on the
  configuration manifold, in the tangent space at each knot: with
  :math:`d_j = q_{k+j} \ominus q_k` (``pin.difference``),
  :math:`v_k = (8(d_1 - d_{-1}) - (d_2 - d_{-2})) / 12\Delta t` and
  :math:`a_k = (16(d_1 + d_{-1}) - (d_2 + d_{-2})) / 12\Delta t^2`, using two
  ghost knots before and after the step on which each phase's references are
  continued analytically, so the last knot carries the pre-impact velocity
  (the heel strike itself is an impulse, :mod:`prefopt.robots.impact`).

Defaults: double support ``ds = 0.2`` of a step (each double-limb support
lasts about 10 % of the gait cycle, i.e. 20 % of a step, in unimpaired walking:
Perry & Burnfield, *Gait Analysis*, 2nd ed., 2010); the touchdown velocity is
the body's descent along the extended leading leg
(:meth:`GaitGenerator.landing_speed`); the push-off share ``p = 0.5`` (an
assumption: in human walking the trailing leg's push-off begins before the
leading heel strikes and goes on through double support, Perry & Burnfield).
At the study box's slow steps the collision it avoids is small, so the
pre-emptive push-off costs more joint work than it saves and raises the cost
of transport a little; ``push_off=0`` gives the cheaper gait.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from prefopt.exceptions import InputDataError
from prefopt.robots.gait_parameters import GaitParameters
from prefopt.robots.kinematics import leg_ik, pelvis_quaternion, pelvis_rotation
from prefopt.robots.model import ExoskeletonModel

__all__ = ["GRAVITY", "Gait", "GaitGenerator"]

#: Gravity (m/s^2) used by the generator and the evaluation.
GRAVITY = 9.81


@dataclass(frozen=True, eq=False)
class Gait:
    """One generated step, sampled at ``K = num_knots + 1`` knots on ``[0, T]``.

    Attributes:
        params: The gait parameters.
        t: ``K`` knot times (s).
        q: ``K x 19`` configurations.
        v: ``K x 18`` velocities.
        a: ``K x 18`` accelerations.
        com_ref: ``K x 3`` CoM references.
        stance_sole: ``3`` stance (left) sole position.
        swing_sole_ref: ``K x 3`` swing (right) sole references.
        com_error: ``K`` CoM error norms of the IK (m).
        overreach: ``K`` distance by which a sole target was out of reach (m).
        com_height: LIPM height ``z_c`` (m), also the vaulting leg's length.
        double_support: Duration ``T_ds`` of the double-support phase (s).
        trailing_sole: ``3`` trailing (right) sole position in double support.
        touchdown_velocity: Vertical swing-sole speed at heel strike (m/s).
        push_off: Share of the CoM's redirection done before heel strike.
    """

    params: GaitParameters
    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    com_ref: np.ndarray
    stance_sole: np.ndarray
    swing_sole_ref: np.ndarray
    com_error: np.ndarray
    overreach: np.ndarray
    com_height: float
    double_support: float = 0.0
    trailing_sole: np.ndarray = field(default_factory=lambda: np.zeros(3))
    touchdown_velocity: float = 0.0
    push_off: float = 0.0

    @property
    def in_push_off(self) -> np.ndarray:
        """``K`` booleans: the stance leg's pre-impact push-off (last ``T_ds``)."""
        T = self.params.step_duration
        return (self.push_off > 0) & (self.t > T - self.double_support + 1e-12)

    @property
    def in_double_support(self) -> np.ndarray:
        """``K`` booleans: knots of the double-support phase (both feet down)."""
        return self.t < self.double_support - 1e-12


class GaitGenerator:
    """Generate periodic gaits of an exoskeleton from :class:`GaitParameters`.

    Args:
        exo: The exoskeleton model.
        num_knots: Knot intervals per step (``num_knots + 1`` knots).
        com_height: LIPM CoM height ``z_c`` (m); by default the CoM height of a
            posture with the hips ``knee_ratio`` of the leg length above the
            ankles.
        knee_ratio: Hip-ankle distance over thigh-plus-shank length for the
            default ``com_height``.
        tol: CoM tolerance of the IK (m).
        double_support: Double-support share ``ds`` of a step, in ``[0, 0.5]``.
        touchdown_velocity: Vertical swing-sole speed at heel strike ``v_td``
            (m/s), non-negative; by default derived (:meth:`landing_speed`).
        push_off: Share ``p`` in ``[0, 1]`` of the CoM's redirection from the
            trailing to the leading leg's arc done by the trailing leg's
            push-off before the heel strike (needs ``double_support > 0``).
    """

    def __init__(
        self,
        exo: ExoskeletonModel,
        *,
        num_knots: int = 30,
        com_height: float | None = None,
        knee_ratio: float = 0.95,
        tol: float = 1e-6,
        double_support: float = 0.2,
        touchdown_velocity: float | None = None,
        push_off: float = 0.5,
    ) -> None:
        if isinstance(num_knots, bool) or not isinstance(num_knots, int) or num_knots < 4:
            raise InputDataError(f"Expected an int num_knots >= 4, got {num_knots!r}.")
        if not (math.isfinite(knee_ratio) and 0 < knee_ratio <= 1):
            raise InputDataError(f"Expected knee_ratio in (0, 1], got {knee_ratio}.")
        if not (math.isfinite(tol) and tol > 0):
            raise InputDataError(f"Expected a positive tol, got {tol}.")
        if not (math.isfinite(double_support) and 0.0 <= double_support <= 0.5):
            raise InputDataError(
                f"Expected double_support in [0, 0.5] of a step, got {double_support}."
            )
        if touchdown_velocity is not None and not (
            math.isfinite(touchdown_velocity) and 0.0 <= touchdown_velocity <= 2.0
        ):
            raise InputDataError(
                f"Expected touchdown_velocity in [0, 2] m/s or None, got "
                f"{touchdown_velocity}."
            )
        if not (math.isfinite(push_off) and 0.0 <= push_off <= 1.0):
            raise InputDataError(f"Expected push_off in [0, 1], got {push_off}.")
        if push_off > 0 and double_support == 0:
            raise InputDataError(
                "A push-off (push_off > 0) needs a double-support phase "
                "(double_support > 0); set push_off=0 for instantaneous support exchange."
            )
        self.push_off = float(push_off)
        self.double_support = float(double_support)
        self.touchdown_velocity = (
            None if touchdown_velocity is None else float(touchdown_velocity)
        )
        self.exo = exo
        self.data = exo.model.createData()
        self.num_knots = int(num_knots)
        self.tol = float(tol)
        self._chord: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._sign_cache: dict[int, np.ndarray] = {}
        spec = exo.spec
        self._hip_z = spec.ankle_height + knee_ratio * (
            spec.thigh_length + spec.shank_length
        )
        if com_height is None:
            offset, _ = self._chord_for(0.0)
            com_height = self._hip_z - float(offset[2])
        # the LIPM reference needs sinh(omega T / 2) finite for the slowest steps:
        # omega = sqrt(g / h), so h well below a millimetre overflows it
        if not (math.isfinite(com_height) and com_height >= 1e-3):
            raise InputDataError(f"Expected a com_height of at least 1 mm, got {com_height}.")
        self.com_height = float(com_height)

    def _com(
        self, p: np.ndarray, R: np.ndarray, quat: np.ndarray, soles: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CoM, configuration and overreach of pelvis positions ``p`` (``N x 3``).

        ``R`` (``2N x 3 x 3``) and ``soles`` (``2N x 3``) stack the left then the
        right leg; ``quat`` is ``N x 4``.
        """
        n = p.shape[0]
        angles, over = leg_ik(
            self.exo, self._signs(n), np.concatenate([p, p]), R, soles
        )
        q = np.empty((n, self.exo.model.nq))
        q[:, :3] = p
        q[:, 3:7] = quat
        q[:, 7:13] = angles[:n]  # left leg, then right leg (Pinocchio's v order)
        q[:, 13:] = angles[n:]
        model, data = self.exo.model, self.data
        c = np.array([pin.centerOfMass(model, data, qk) for qk in q])
        return c, q, np.maximum(over[:n], over[n:])

    def _signs(self, n: int) -> np.ndarray:
        if n not in self._sign_cache:
            self._sign_cache[n] = np.concatenate([np.ones(n), -np.ones(n)])
        return self._sign_cache[n]

    def _pose(
        self, roll: np.ndarray, pitch: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        R = pelvis_rotation(roll, pitch)
        return np.concatenate([R, R]), pelvis_quaternion(roll, pitch)

    def _chord_for(self, pitch: float) -> tuple[np.ndarray, np.ndarray]:
        """Pelvis-minus-CoM offset and inverse CoM Jacobian at a reference pose."""
        key = round(pitch, 12)
        if key not in self._chord:
            half = self.exo.spec.hip_width / 2
            soles = np.array([[0.0, half, 0.0], [0.0, -half, 0.0]])
            p0 = np.array([[0.0, 0.0, self._hip_z]])
            R, quat = self._pose(np.zeros(1), np.full(1, pitch))
            c0 = self._com(p0, R, quat, soles)[0][0]
            J = np.empty((3, 3))
            step = 1e-5
            for i in range(3):
                dp = p0.copy()
                dp[0, i] += step
                J[:, i] = (self._com(dp, R, quat, soles)[0][0] - c0) / step
            self._chord[key] = (p0[0] - c0, np.linalg.inv(J))
        return self._chord[key]

    def references(
        self, params: GaitParameters, t: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """CoM, swing-sole, pelvis roll and pitch references at times ``t``.

        Times before ``T_ds`` follow the double-support formulas and later ones
        the single-support formulas, each continued analytically beyond the
        step (ghost knots).

        Args:
            params: The gait parameters.
            t: ``N`` times (s); the step is ``[0, T]``.

        Returns:
            ``(com N x 3, swing_sole N x 3, roll N, pitch N)`` (angles in rad).
        """
        T, L, W = params.step_duration, params.step_length, params.step_width
        h = params.max_foot_clearance
        zc = self.com_height
        omega = math.sqrt(GRAVITY / zc)
        t_ds = self.double_support * T
        t_ss = T - t_ds
        ds = t < t_ds - 1e-12
        com = np.empty((t.size, 3))
        # ZMP: trailing -> leading foot over double support, then on the leading foot
        com[:, 0] = _lipm_axis(t, omega, t_ds, T, -L, 0.0, 1.0, L)
        com[:, 1] = _lipm_axis(t, omega, t_ds, T, -W / 2, W / 2, -1.0, 0.0)
        lead = _arc(com[:, 0], zc)
        if t_ds > 0:
            u = np.clip(t / t_ds, 0.0, 1.0)  # the previous step before t = 0
            blend = u**3 * (10 - 15 * u + 6 * u**2)
            trail = _arc(com[:, 0] + L, zc)
            com[:, 2] = np.where(ds, (1 - blend) * trail + blend * lead, lead)
        else:
            com[:, 2] = lead
        if self.push_off > 0 and t_ds > 0:
            # pre-emptive push-off: a bump over [T - T_ds, T + T_ds] around the
            # heel strike (times of double-support knots count from the previous
            # one) that redirects the share ``push_off`` of the CoM's vertical
            # velocity before the impact; C2 at both ends
            x_T, xdot = self._strike_state(params)
            d = L - x_T  # from the CoM to the leading foot at the next strike
            rate = self.push_off * xdot * (
                x_T / math.sqrt(max(zc**2 - x_T**2, 1e-12))
                + d / math.sqrt(max(zc**2 - d**2, 1e-12))
            )
            since = np.where(ds, t, t - T)
            u = np.clip((since + t_ds) / (2 * t_ds), 0.0, 1.0)
            # d/du u^4 (1 - u)^3 = 1/64 at u = 1/2, the heel strike
            com[:, 2] += rate * 2 * t_ds * 64 * u**4 * (1 - u) ** 3
        tau = (t - t_ds) / t_ss
        v_td = self.landing_speed(params)
        swing = np.empty((t.size, 3))
        swing[:, 0] = np.where(ds, -L, -L + 2 * L * tau**3 * (10 - 15 * tau + 6 * tau**2))
        swing[:, 1] = -W / 2
        lift = v_td * t_ss
        swing[:, 2] = np.where(ds, 0.0, _swing_height(tau, h, lift))
        # the lateral excursion peaks at mid single support (time symmetry)
        y_max = float(
            _lipm_axis(np.array([t_ds + t_ss / 2]), omega, t_ds, T, -W / 2, W / 2, -1.0, 0.0)[0]
        )
        roll = -math.radians(params.pelvis_roll) * com[:, 1] / y_max
        pitch = np.full(t.size, math.radians(params.pelvis_pitch))
        return com, swing, roll, pitch

    def landing_speed(self, params: GaitParameters) -> float:
        r"""Vertical swing-sole speed at heel strike ``v_td`` (m/s).

        The set ``touchdown_velocity`` or, by default, the speed at which the
        body descends along the leading leg at contact: with the centre of mass
        at ``(x_T, z)`` over the stance foot moving at :math:`\dot x` along
        the stance arc and the leading foot at ``L`` (``d = L - x_T`` ahead),
        a leg that stops shortening just before contact carries the foot down
        at :math:`v_{td} = L\dot x z / (d^2 + z^2)` (its vertical part). A
        pre-emptive push-off of share ``p`` leaves :math:`(1 - p)` of it. With
        the joints free over the heel strike
        (:func:`~prefopt.robots.impact.heel_strike`) the collision loss is set
        by this speed and the inertia the body presents at the landing foot.
        """
        if self.touchdown_velocity is not None:
            return self.touchdown_velocity
        L = params.step_length
        x_T, xdot = self._strike_state(params)
        d = L - x_T  # the leading foot lands at x = L
        z = math.sqrt(max(self.com_height**2 - x_T**2, 1e-12))
        return (1 - self.push_off) * L * xdot * z / (d**2 + z**2)

    def _strike_state(self, params: GaitParameters) -> tuple[float, float]:
        """CoM position ``x_G(T)`` over the stance foot and speed at heel strike."""
        T, L = params.step_duration, params.step_length
        omega = math.sqrt(GRAVITY / self.com_height)
        t_ds = self.double_support * T
        h = 1e-6 * T
        x = _lipm_axis(np.array([T - h, T, T + h]), omega, t_ds, T, -L, 0.0, 1.0, L)
        # (x(T + h) continues the single-support formula analytically)
        return float(x[1]), float((x[2] - x[0]) / (2 * h))

    def generate(self, params: GaitParameters) -> Gait:
        """Generate one step of the periodic gait.

        Args:
            params: The gait parameters.

        Returns:
            The :class:`Gait` (IK errors are reported, never raised).
        """
        if not isinstance(params, GaitParameters):
            raise InputDataError(f"Expected GaitParameters, got {type(params).__name__}.")
        n = self.num_knots
        dt = params.step_duration / n
        t = dt * np.arange(-2, n + 3, dtype=np.float64)  # two ghost knots per side
        com, swing, roll, pitch = self.references(params, t)
        stance = np.array([0.0, params.step_width / 2, 0.0])
        soles = np.concatenate([np.broadcast_to(stance, swing.shape), swing])
        offset, J_inv = self._chord_for(float(pitch[0]))
        p = com + offset
        R, quat = self._pose(roll, pitch)
        for _ in range(20):
            c, q, over = self._com(p, R, quat, soles)
            err = com - c
            if np.abs(err).max() < self.tol:
                break
            p = p + err @ J_inv.T
        model = self.exo.model
        diff = pin.difference
        # tangent coordinates d_j = q_{k+j} - q_k at each knot k (j = -2..2)
        knots = range(2, n + 3)
        d = {
            j: np.array([diff(model, q[k], q[k + j]) for k in knots])
            for j in (-2, -1, 1, 2)
        }
        v = (8 * (d[1] - d[-1]) - (d[2] - d[-2])) / (12 * dt)
        a = (16 * (d[1] + d[-1]) - (d[2] + d[-2])) / (12 * dt**2)
        inner = slice(2, n + 3)
        return Gait(
            params=params,
            t=t[inner],
            q=q[inner],
            v=v,
            a=a,
            com_ref=com[inner],
            stance_sole=stance,
            swing_sole_ref=swing[inner],
            com_error=np.linalg.norm(err, axis=-1)[inner],
            overreach=over[inner],
            com_height=self.com_height,
            double_support=self.double_support * params.step_duration,
            trailing_sole=np.array([-params.step_length, -params.step_width / 2, 0.0]),
            touchdown_velocity=self.landing_speed(params),
            push_off=self.push_off,
        )


def _lipm_axis(
    t: np.ndarray,
    omega: float,
    t_ds: float,
    T: float,
    p0: float,
    p1: float,
    sign: float,
    shift: float,
) -> np.ndarray:
    r"""One horizontal CoM axis of the periodic LIPM with a moving ZMP.

    The ZMP :math:`p(t)` ramps linearly from ``p0`` (the trailing foot) to
    ``p1`` (the leading foot) over double support ``[0, t_ds]`` and stays at
    ``p1`` in single support, so the load moves from the trailing to the
    leading foot; :math:`\ddot x = \omega^2 (x - p)` is solved in closed form
    on each phase,

    .. math::

        x = p_0 + r t + A\cosh\omega t + B\sinh\omega t \;(t < t_{ds}),\quad
        x = p_1 + C\cosh\omega(t - t_{ds}) + D\sinh\omega(t - t_{ds}),

    (:math:`r = (p_1 - p_0) / t_{ds}`), with ``x`` and :math:`\dot x`
    continuous at ``t_ds`` and the step periodic up to the mirror:
    :math:`x(T) = \sigma x(0) + \mathrm{shift}`, :math:`\dot x(T) = \sigma
    \dot x(0)` (``sigma = 1, shift = L`` forward; ``sigma = -1, shift = 0``
    sideways). Each formula continues analytically beyond its phase.

    Args:
        t: ``N`` times (s).
        omega: LIPM frequency :math:`\sqrt{g / z_c}` (1/s).
        t_ds: Double-support duration (s), ``0 <= t_ds < T``.
        T: Step duration (s).
        p0: ZMP at the start of double support (m).
        p1: ZMP in single support (m).
        sign: ``sigma``, ``1`` or ``-1``.
        shift: Periodic shift (m).

    Returns:
        ``N`` CoM coordinates (m).
    """
    r = (p1 - p0) / t_ds if t_ds > 0 else 0.0
    ch, sh = math.cosh(omega * t_ds), math.sinh(omega * t_ds)
    cH, sH = math.cosh(omega * (T - t_ds)), math.sinh(omega * (T - t_ds))
    system = np.array(
        [
            [ch, sh, -1.0, 0.0],
            [sh, ch, 0.0, -1.0],
            [-sign, 0.0, cH, sH],
            [0.0, -sign, sH, cH],
        ]
    )
    # x continuous at t_ds: p0 + r t_ds + A ch + B sh = p1 + C (without double
    # support the ZMP jumps from p0 to p1 at t = 0)
    jump = p1 - p0 - r * t_ds
    rhs = np.array([jump, -r / omega, sign * p0 + shift - p1, sign * r / omega])
    A, B, C, D = np.linalg.solve(system, rhs)
    u = omega * (t - t_ds)
    single = p1 + C * np.cosh(u) + D * np.sinh(u)
    if t_ds <= 0:
        return single
    double = p0 + r * t + A * np.cosh(omega * t) + B * np.sinh(omega * t)
    return np.where(t < t_ds - 1e-12, double, single)


def _arc(dx: np.ndarray, length: float) -> np.ndarray:
    """Height of a rigid leg of ``length`` at horizontal offset ``dx`` from its foot."""
    return np.sqrt(np.maximum(length**2 - dx**2, 0.0))


def _swing_height(tau: np.ndarray, clearance: float, lift: float) -> np.ndarray:
    r"""Swing-sole height :math:`A\,64\tau^3(1-\tau)^3 + \ell\,\tau^3(1-\tau)`.

    Zero height, speed and acceleration at lift-off (``tau = 0``), zero height
    and speed ``-lift / T_ss`` at heel strike (``tau = 1``); ``A`` makes the
    peak over ``[0, 1]`` equal ``clearance`` (two fixed-point passes on a
    grid, exact at the grid's peak).
    """
    amp = _swing_amplitude(round(clearance, 12), round(lift, 12))
    return amp * 64 * tau**3 * (1 - tau) ** 3 + lift * tau**3 * (1 - tau)


@functools.lru_cache(maxsize=4096)
def _swing_amplitude(clearance: float, lift: float) -> float:
    grid = np.linspace(0.0, 1.0, 2001)
    bump, tilt = 64 * grid**3 * (1 - grid) ** 3, lift * grid**3 * (1 - grid)
    amp = clearance
    for _ in range(4):
        k = int(np.argmax(amp * bump + tilt))
        amp = (clearance - tilt[k]) / bump[k]
    return float(amp)
