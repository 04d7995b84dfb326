r"""A hip-actuated compass-gait biped on a slope (Goswami et al., 1996).

Two kneeless legs with point masses ``m`` at distance ``b`` below the hip (``a
= l - b`` above the foot) and a point hip mass ``m_h``. Angles are measured
from the vertical, both as the direction from foot to hip, positive when the
hip is ahead (downhill, ``+x``) of the foot: stance ``theta_st``, swing
``theta_sw``. Equations (derived by Lagrange, matching the notation of Drake's
``compass_gait`` example):

* :math:`M\ddot\theta = B u - h`, with
  :math:`M = [[m_h l^2 + m(l^2 + a^2), -m l b\cos(\theta_{sw}-\theta_{st})],
  [\cdot, m b^2]]`, :math:`B = [-1, 1]^\top` and the bias
  :math:`h = [-m l b \dot\theta_{sw}^2\sin(\theta_{st}-\theta_{sw}) - (m_h l +
  m(a + l)) g\sin\theta_{st},\; m l b\dot\theta_{st}^2\sin(\theta_{st}-
  \theta_{sw}) + m b g\sin\theta_{sw}]`.
* Heel strike when :math:`\theta_{st} + \theta_{sw} = 2\gamma` with the swing
  foot ahead; the inelastic impact is the impulse on the 4-DoF floating model
  :math:`v^+ = v^- - M_f^{-1}J^\top(JM_f^{-1}J^\top)^{-1}Jv^-`, then the legs
  swap.
* Controller: input-output linearization of the virtual constraint
  :math:`\theta_{sw} = \gamma + \alpha - 2\alpha\, b(s)`, with
  :math:`s = (\theta_{st} - \gamma + \alpha) / 2\alpha` and :math:`b(s) = 1 -
  (1 - s)^2`, so the legs strike at half inter-leg angle ``alpha`` (step length
  :math:`2 l \sin\alpha`).
* Periodic gaits: a 1-D Poincaré search (``brentq`` on the pre-impact stance
  velocity) refined by a 3-D root of the full post-impact map.
* Cost of transport: hip work :math:`\int |u(\dot\theta_{sw} -
  \dot\theta_{st})| dt` over :math:`(2m + m_h) g d` for a step of length ``d``.

The CoSpar compass-gait study used only a fitted polynomial (fixed speed);
:func:`prefopt.simulation.compass_gait_cot` holds it for comparison
(``ernovoseller/CoSpar``, MIT).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, root

from prefopt.exceptions import InputDataError, ModelFittingError
from prefopt.validation import as_finite_tensor, check_number

MAX_STEP_TIME = 100.0
"""Longest ``max_time`` of one step (s): a step of the walker lasts about a second."""


def _vector(value: object, name: str, size: int) -> np.ndarray:
    """``value`` as ``size`` finite float64 numbers (a numpy array).

    Raises:
        InputDataError: On non-numbers, NaN, infinity or another shape.
    """
    x = as_finite_tensor(value, name).numpy()
    if x.shape != (size,):
        raise InputDataError(f"{name} must be {size} numbers, got shape {tuple(x.shape)}")
    return x

__all__ = [
    "CompassGait",
    "CompassGaitStep",
]

@dataclass(frozen=True)
class CompassGaitStep:
    """One simulated step from a post-impact state.

    Attributes:
        x_next: ``4`` post-impact state of the next step (legs swapped).
        x_minus: ``4`` state just before heel strike.
        duration: Step duration (s).
        step_length: Distance between the feet at heel strike (m).
        hip_work: Absolute hip work over the step (J).
    """

    x_next: np.ndarray
    x_minus: np.ndarray
    duration: float
    step_length: float
    hip_work: float


@dataclass(frozen=True)
class CompassGait:
    """Compass-gait biped with Goswami's standard parameters (Drake's defaults).

    Args:
        alpha: Target half inter-leg angle at heel strike (rad).
        m_leg: Leg mass (kg).
        m_hip: Hip mass (kg).
        leg_length: Leg length ``l`` (m).
        b: Hip to leg centre of mass (m).
        gravity: ``g`` (m/s^2).
        slope: Ground slope ``gamma`` (rad).
        kp: Proportional gain of the constraint controller.
        kd: Derivative gain of the constraint controller.
    """

    alpha: float = 0.3
    m_leg: float = 5.0
    m_hip: float = 10.0
    leg_length: float = 1.0
    b: float = 0.5
    gravity: float = 9.81
    slope: float = 0.0525
    kp: float = 400.0
    kd: float = 40.0

    def __post_init__(self) -> None:
        for name in ("alpha", "m_leg", "m_hip", "leg_length", "b", "gravity", "slope", "kp", "kd"):
            check_number(getattr(self, name), name)
        if not (math.isfinite(self.alpha) and 0.02 < self.alpha < 0.8):
            raise InputDataError(
                f"Expected alpha in (0.02, 0.8) rad, got {self.alpha}."
            )
        for name in ("m_leg", "m_hip", "leg_length", "b", "gravity", "kp", "kd"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InputDataError(f"Expected a positive finite {name}, got {value}.")
        if not self.b < self.leg_length:
            raise InputDataError(
                f"Expected the leg's centre of mass on the leg, b < leg_length, got "
                f"b = {self.b} and leg_length = {self.leg_length}."
            )
        if not (math.isfinite(self.slope) and abs(self.slope) < math.pi / 4):
            raise InputDataError(f"Expected a finite slope below 45 degrees, got {self.slope}.")

    @property
    def a(self) -> float:
        """Foot to leg centre of mass, ``l - b`` (m)."""
        return self.leg_length - self.b

    def mass_matrix(self, theta: np.ndarray) -> np.ndarray:
        """``2 x 2`` mass matrix at angles ``(theta_st, theta_sw)``.

        Raises:
            InputDataError: Unless ``theta`` is two finite numbers.
        """
        theta = _vector(theta, "the angles theta", 2)
        m, mh, l, a, b = self.m_leg, self.m_hip, self.leg_length, self.a, self.b
        c = -m * l * b * math.cos(theta[1] - theta[0])
        return np.array([[mh * l**2 + m * (l**2 + a**2), c], [c, m * b**2]])

    def bias(self, x: np.ndarray) -> np.ndarray:
        """``2`` Coriolis and gravity terms ``h`` at state ``x``.

        Raises:
            InputDataError: Unless the state ``x`` is four finite numbers.
        """
        x = _vector(x, "the state x", 4)
        m, mh, l, a, b, g = (
            self.m_leg, self.m_hip, self.leg_length, self.a, self.b, self.gravity,
        )  # fmt: skip
        s = math.sin(x[0] - x[1])
        return np.array(
            [
                -m * l * b * x[3] ** 2 * s
                - (mh * l + m * (a + l)) * g * math.sin(x[0]),
                m * l * b * x[2] ** 2 * s + m * b * g * math.sin(x[1]),
            ]
        )

    def floating_mass_matrix(self, theta: np.ndarray) -> np.ndarray:
        """``4 x 4`` mass matrix of ``(x_foot, y_foot, theta_st, theta_sw)``.

        Raises:
            InputDataError: Unless ``theta`` is two finite numbers.
        """
        theta = _vector(theta, "the angles theta", 2)
        l, a, b = self.leg_length, self.a, self.b
        s1, c1, s2, c2 = (math.sin(theta[0]), math.cos(theta[0]),
                          math.sin(theta[1]), math.cos(theta[1]))  # fmt: skip
        bodies = (
            (self.m_leg, np.array([[1, 0, a * c1, 0], [0, 1, -a * s1, 0]])),
            (self.m_hip, np.array([[1, 0, l * c1, 0], [0, 1, -l * s1, 0]])),
            (self.m_leg, np.array([[1, 0, l * c1, -b * c2], [0, 1, -l * s1, b * s2]])),
        )
        return sum(mass * J.T @ J for mass, J in bodies)  # type: ignore[return-value]

    def swing_foot_jacobian(self, theta: np.ndarray) -> np.ndarray:
        """``2 x 4`` Jacobian of the swing foot's ``(x, y)`` in floating coordinates.

        Raises:
            InputDataError: Unless ``theta`` is two finite numbers.
        """
        theta = _vector(theta, "the angles theta", 2)
        l = self.leg_length
        return np.array(
            [
                [1, 0, l * math.cos(theta[0]), -l * math.cos(theta[1])],
                [0, 1, -l * math.sin(theta[0]), l * math.sin(theta[1])],
            ]
        )

    def impact_velocity(self, x_minus: np.ndarray) -> np.ndarray:
        r"""Closed-form plastic heel strike on the floating model, before the swap.

        Args:
            x_minus: ``4`` pre-impact state ``(theta_st, theta_sw, dtheta_st,
                dtheta_sw)`` (stance foot at rest).

        Returns:
            ``4`` post-impact floating velocity ``(dx_foot, dy_foot, dtheta_st,
            dtheta_sw)``: :math:`v^+ = v^- - M_f^{-1}J^\top(JM_f^{-1}J^\top)^{-1}Jv^-`.

        Raises:
            InputDataError: Unless the state ``x_minus`` is four finite numbers.
        """
        x_minus = _vector(x_minus, "the state x_minus", 4)
        th = x_minus[:2]
        Mf = self.floating_mass_matrix(th)
        J = self.swing_foot_jacobian(th)
        v = np.array([0.0, 0.0, x_minus[2], x_minus[3]])
        MiJt = np.linalg.solve(Mf, J.T)  # 4 x 2
        return v - MiJt @ np.linalg.solve(J @ MiJt, J @ v)

    def impact(self, x_minus: np.ndarray) -> np.ndarray:
        """Heel-strike map with leg swap: pre-impact ``4`` -> post-impact ``4``."""
        v_plus = self.impact_velocity(x_minus)
        return np.array([x_minus[1], x_minus[0], v_plus[3], v_plus[2]])

    def urdf(self) -> str:
        """The same biped as a planar URDF for Pinocchio (a second path).

        Two prismatic joints (``x``, ``z``) carry the stance foot, a revolute
        joint about ``y`` at the foot turns the stance leg (``theta_st``) and a
        revolute joint at the hip turns the swing leg relative to it
        (``theta_sw - theta_st``); ``swing_foot`` is the swing leg's tip. The
        compass gait's vertical axis is the URDF's ``z``; the links carry the
        three point masses (zero rotational inertia).
        """
        import pinocchio as pin

        from prefopt.robots.model import inertia_xml  # the shared URDF writer

        m, mh, l, a, b = self.m_leg, self.m_hip, self.leg_length, self.a, self.b
        tiny = np.zeros((3, 3))  # point masses
        stance = pin.Inertia(m, np.array([0.0, 0.0, a]), tiny) + pin.Inertia(
            mh, np.array([0.0, 0.0, l]), tiny
        )
        swing = pin.Inertia(m, np.array([0.0, 0.0, -b]), tiny)

        def link(name: str, inertia: pin.Inertia | None) -> str:
            body = "" if inertia is None else inertia_xml(inertia)
            return f'<link name="{name}">{body}</link>'

        def joint(name: str, kind: str, parent: str, child: str, xyz: str, axis: str) -> str:
            limit = '<limit lower="-10" upper="10" velocity="100" effort="1000"/>'
            return (
                f'<joint name="{name}" type="{kind}"><parent link="{parent}"/>'
                f'<child link="{child}"/><origin xyz="{xyz}" rpy="0 0 0"/>'
                f'<axis xyz="{axis}"/>{limit}</joint>'
            )

        parts = [
            '<?xml version="1.0"?>',
            '<robot name="compass_gait">',
            link("world", None),
            link("slider", None),
            link("stance_foot", None),
            link("stance_leg", stance),
            link("swing_leg", swing),
            link("swing_foot", None),
            joint("foot_x", "prismatic", "world", "slider", "0 0 0", "1 0 0"),
            joint("foot_z", "prismatic", "slider", "stance_foot", "0 0 0", "0 0 1"),
            joint("stance", "revolute", "stance_foot", "stance_leg", "0 0 0", "0 1 0"),
            joint("hip", "revolute", "stance_leg", "swing_leg", f"0 0 {l!r}", "0 1 0"),
            '<joint name="swing_tip" type="fixed"><parent link="swing_leg"/>'
            f'<child link="swing_foot"/><origin xyz="0 0 {-l!r}" rpy="0 0 0"/></joint>',
            "</robot>",
        ]
        return "\n".join(parts)

    def _accelerations(self, x: np.ndarray) -> tuple[float, float, float]:
        """Hip torque and the two angular accelerations at state ``x``."""
        m, mh, l, a, b, g = (
            self.m_leg, self.m_hip, self.leg_length, self.a, self.b, self.gravity,
        )  # fmt: skip
        al, g0 = self.alpha, self.slope
        sd, cd = math.sin(x[0] - x[1]), math.cos(x[1] - x[0])
        m11, m12, m22 = mh * l**2 + m * (l**2 + a**2), -m * l * b * cd, m * b**2
        h1 = -m * l * b * x[3] ** 2 * sd - (mh * l + m * (a + l)) * g * math.sin(x[0])
        h2 = m * l * b * x[2] ** 2 * sd + m * b * g * math.sin(x[1])
        det = m11 * m22 - m12 * m12
        # M^{-1} B and M^{-1} (-h), with B = [-1, 1]
        beta1, beta2 = (-m22 - m12) / det, (m12 + m11) / det
        delta1, delta2 = (-m22 * h1 + m12 * h2) / det, (m12 * h1 - m11 * h2) / det
        s = (x[0] - g0 + al) / (2 * al)
        h = g0 + al - 2 * al * (1 - (1 - s) ** 2)
        dh, ddh = -2 * (1 - s), 1 / al
        y, dy = x[1] - h, x[3] - dh * x[2]
        gain = beta2 - dh * beta1
        drift = delta2 - dh * delta1 - ddh * x[2] ** 2
        u = (-self.kp * y - self.kd * dy - drift) / gain
        return u, delta1 + beta1 * u, delta2 + beta2 * u

    def control(self, x: np.ndarray) -> float:
        """Hip torque ``u`` that drives the virtual-constraint error to zero."""
        return float(self._accelerations(x)[0])

    def _rhs(self, _t: float, z: np.ndarray) -> list[float]:
        u, dd1, dd2 = self._accelerations(z)
        return [z[2], z[3], dd1, dd2, abs(u * (z[3] - z[2]))]

    def step(self, x_plus: np.ndarray, *, max_time: float = 4.0) -> CompassGaitStep:
        """Simulate one step from a post-impact state to the next heel strike.

        Args:
            x_plus: ``4`` post-impact state
                ``(theta_st, theta_sw, dtheta_st, dtheta_sw)``.
            max_time: Give up after this long (s).

        Returns:
            The :class:`CompassGaitStep`.

        Raises:
            InputDataError: Unless the state ``x_plus`` is four finite numbers and
                ``max_time`` a finite number in ``(0, MAX_STEP_TIME]``.
            ModelFittingError: If the walker falls or stalls before heel strike.
        """
        x0 = _vector(x_plus, "the state x_plus", 4)
        max_time = check_number(
            max_time, "max_time", low=0.0, low_inclusive=False, high=MAX_STEP_TIME
        )
        g0 = self.slope

        def crossed(_t: float, z: np.ndarray) -> float:  # legs pass each other
            return float(z[0] - z[1])

        def strike(_t: float, z: np.ndarray) -> float:  # swing foot hits the slope
            return float(z[0] + z[1] - 2 * g0)

        def fall(_t: float, z: np.ndarray) -> float:
            return float(abs(z[0] - g0) - 1.2)

        for ev in (crossed, strike, fall):
            ev.terminal = True  # type: ignore[attr-defined]
        crossed.direction, strike.direction = 1.0, 1.0  # type: ignore[attr-defined]
        z0 = np.concatenate([x0, [0.0]])
        t0 = 0.0
        for event in (crossed, strike):
            sol = solve_ivp(
                self._rhs, (t0, max_time), z0, events=(event, fall),
                method="DOP853", rtol=1e-10, atol=1e-11,
            )  # fmt: skip
            if sol.t_events[0].size == 0:
                raise ModelFittingError("The compass gait fell or stalled.")
            z0, t0 = sol.y_events[0][0], float(sol.t_events[0][0])
        work = float(z0[4])
        x_minus = z0[:4]
        length = 2 * self.leg_length * abs(math.sin((x_minus[0] - x_minus[1]) / 2))
        return CompassGaitStep(
            x_next=self.impact(x_minus),
            x_minus=x_minus,
            duration=t0,
            step_length=length,
            hip_work=work,
        )

    def _reduced(self, omega: float) -> np.ndarray:
        g0, al = self.slope, self.alpha
        return self.impact(np.array([g0 + al, g0 - al, omega, 0.0]))

    def fixed_point(self, omega_bounds: tuple[float, float] = (0.2, 3.0)) -> np.ndarray:
        """The periodic gait's post-impact state (a fixed point of the step map).

        Args:
            omega_bounds: Range of pre-impact stance velocities (rad/s) scanned
                for the 1-D Poincaré search.

        Returns:
            ``4`` post-impact state ``x*`` with ``step(x*).x_next == x*``.

        Raises:
            InputDataError: Unless ``omega_bounds`` are two finite numbers, low < high.
            ModelFittingError: If no periodic gait is found.
        """
        low, high = _vector(omega_bounds, "omega_bounds", 2)
        if not low < high:
            raise InputDataError(
                f"omega_bounds must be (low, high) with low < high, got {(low, high)}"
            )

        def reduced_map(omega: float) -> float:
            try:
                return float(self.step(self._reduced(omega)).x_minus[2]) - omega
            except ModelFittingError:
                return -omega

        grid = np.linspace(low, high, 9)
        values = [reduced_map(w) for w in grid]
        bracket = [i for i in range(grid.size - 1) if values[i] > 0 > values[i + 1]]
        if not bracket:
            raise ModelFittingError(f"No periodic gait for alpha={self.alpha}.")
        i = bracket[-1]
        omega = brentq(reduced_map, grid[i], grid[i + 1], xtol=1e-12)
        guess = self._reduced(omega)

        def residual(z: np.ndarray) -> np.ndarray:
            x = np.array([z[0], 2 * self.slope - z[0], z[1], z[2]])
            try:
                nxt = self.step(x).x_next
            except ModelFittingError:
                return np.full(3, 1e3)
            return nxt[[0, 2, 3]] - z

        sol = root(residual, guess[[0, 2, 3]], tol=1e-12)
        z = sol.x
        x_star = np.array([z[0], 2 * self.slope - z[0], z[1], z[2]])
        if not np.abs(residual(z)).max() < 1e-7:
            raise ModelFittingError(
                f"Fixed-point search failed for alpha={self.alpha}."
            )
        return x_star

    def cost_of_transport(self, x_star: np.ndarray | None = None) -> dict[str, float]:
        """Step length, speed and hip-work COT of the periodic gait.

        Args:
            x_star: The fixed point (found with :meth:`fixed_point` if omitted).

        Returns:
            ``{"step_length", "speed", "duration", "cot"}``.

        Raises:
            InputDataError: Unless ``x_star`` is four finite numbers (or None).
            ModelFittingError: If no periodic gait is found or the step falls.
        """
        x_star = self.fixed_point() if x_star is None else _vector(x_star, "the state x_star", 4)
        res = self.step(x_star)
        total = (2 * self.m_leg + self.m_hip) * self.gravity
        return {
            "step_length": res.step_length,
            "speed": res.step_length / res.duration,
            "duration": res.duration,
            "cot": res.hip_work / (total * res.step_length),
        }
