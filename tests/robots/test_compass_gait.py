from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from prefopt.exceptions import InputDataError
from prefopt.robots.compass_gait import CompassGait, cospar_cot


@pytest.fixture(scope="module")
def walker() -> tuple[CompassGait, np.ndarray]:
    cg = CompassGait(alpha=0.25)
    return cg, cg.fixed_point()


def test_returns_to_its_fixed_point_after_a_step(walker) -> None:
    cg, x_star = walker
    step = cg.step(x_star)
    np.testing.assert_allclose(step.x_next, x_star, atol=1e-8)
    # and again: the gait is periodic
    np.testing.assert_allclose(cg.step(step.x_next).x_next, x_star, atol=1e-7)
    assert x_star[0] + x_star[1] == pytest.approx(2 * cg.slope)
    assert step.step_length == pytest.approx(2 * math.sin(0.25), rel=2e-3)  # tracking


def test_cost_of_transport_is_positive(walker) -> None:
    cg, x_star = walker
    out = cg.cost_of_transport(x_star)
    assert 0 < out["cot"] < 1
    assert out["speed"] == pytest.approx(out["step_length"] / out["duration"])


def test_mass_matrix_two_paths() -> None:
    cg = CompassGait()
    theta = np.array([0.2, -0.3])
    np.testing.assert_allclose(
        cg.mass_matrix(theta), cg.floating_mass_matrix(theta)[2:, 2:], atol=1e-12
    )


def test_impact_stops_the_new_stance_foot_and_conserves_momentum() -> None:
    cg = CompassGait()
    x_minus = np.array([cg.slope + 0.25, cg.slope - 0.25, 1.1, 0.2])
    x_plus = cg.impact(x_minus)
    assert x_plus[0] == x_minus[1] and x_plus[1] == x_minus[0]
    # angular momentum about the impact point is conserved (two paths)

    def momentum(x: np.ndarray, pivot_is_stance: bool) -> float:
        l, a, b, m, mh = cg.leg_length, cg.a, cg.b, cg.m_leg, cg.m_hip
        th1, th2, w1, w2 = x
        hip = l * np.array([math.sin(th1), math.cos(th1)])
        v_hip = l * w1 * np.array([math.cos(th1), -math.sin(th1)])
        pts = [
            (
                m,
                a * np.array([math.sin(th1), math.cos(th1)]),
                a * w1 * np.array([math.cos(th1), -math.sin(th1)]),
            ),
            (mh, hip, v_hip),
            (
                m,
                hip - b * np.array([math.sin(th2), math.cos(th2)]),
                v_hip - b * w2 * np.array([math.cos(th2), -math.sin(th2)]),
            ),
        ]
        pivot = (
            np.zeros(2)
            if pivot_is_stance
            else hip - l * np.array([math.sin(th2), math.cos(th2)])
        )
        r = [(mi, p - pivot, v) for mi, p, v in pts]
        return sum(mi * float(d[0] * v[1] - d[1] * v[0]) for mi, d, v in r)

    before = momentum(x_minus, pivot_is_stance=False)  # about the swing foot
    after = momentum(x_plus, pivot_is_stance=True)  # about the new stance foot
    assert after == pytest.approx(before, rel=1e-10)


def test_cospar_polynomial() -> None:
    assert cospar_cot(0.1322) == pytest.approx(0.01953, abs=1e-5)
    grid = np.linspace(0.08, 0.18, 24)
    assert int(np.argmin(cospar_cot(grid))) == 12


def test_bad_parameters() -> None:
    with pytest.raises(InputDataError):
        CompassGait(alpha=float("nan"))
    with pytest.raises(InputDataError):
        CompassGait(m_leg=-1.0)
    with pytest.raises(InputDataError, match="slope"):
        CompassGait(slope=float("nan"))
    with pytest.raises(InputDataError, match="b < leg_length"):
        CompassGait(b=1.5)
