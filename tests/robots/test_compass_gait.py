from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("pinocchio")

from prefopt.exceptions import InputDataError
from prefopt.robots.compass_gait import CompassGait
from prefopt.simulation import compass_gait_cot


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
    assert float(compass_gait_cot(torch.tensor(0.1322))) == pytest.approx(0.01953, abs=1e-5)
    grid = torch.linspace(0.08, 0.18, 24, dtype=torch.float64)
    assert int(compass_gait_cot(grid).argmin()) == 12


def test_bad_parameters() -> None:
    with pytest.raises(InputDataError):
        CompassGait(alpha=float("nan"))
    with pytest.raises(InputDataError):
        CompassGait(m_leg=-1.0)
    with pytest.raises(InputDataError, match="slope"):
        CompassGait(slope=float("nan"))
    with pytest.raises(InputDataError, match="b < leg_length"):
        CompassGait(b=1.5)


def test_simulated_objective_is_u_shaped_in_step_length() -> None:
    from prefopt.simulation.objectives import simulated_compass_gait_objective

    obj = simulated_compass_gait_objective(num_points=3)
    steps = obj.points[:, 0]
    assert (steps.diff() > 0).all()  # longer steps for larger alpha
    best = int(obj.values.argmax())
    assert best == 1  # the cost of transport has an interior minimum
    assert (obj.values < 0).all()


def test_simulated_objective_refuses_bad_settings() -> None:
    from prefopt.simulation.objectives import simulated_compass_gait_objective

    with pytest.raises(InputDataError, match="num_points"):
        simulated_compass_gait_objective(num_points=1)
    with pytest.raises(InputDataError, match="alpha_range"):
        simulated_compass_gait_objective(alpha_range=(0.3, 0.2))


def test_study_objective_option_is_checked() -> None:
    from typer.testing import CliRunner

    from prefopt.cli import app

    runner = CliRunner()
    wrong = runner.invoke(app, ["study", "cospar-2d", "--objective", "simulated"])
    assert wrong.exit_code == 2
    bad = runner.invoke(app, ["study", "compass-gait", "--objective", "fitted", "--runs", "1"])
    assert bad.exit_code == 2
    assert "polynomial" in bad.output


@pytest.mark.slow
def test_study_runs_on_the_simulated_compass_gait(tmp_path) -> None:
    from typer.testing import CliRunner

    from prefopt.cli import app

    result = CliRunner().invoke(
        app,
        ["study", "compass-gait", "--objective", "simulated", "--runs", "2",
         "--trials", "6", "--out", str(tmp_path)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    summary = (tmp_path / "summary.txt").read_text()
    assert "compass-gait (simulated)" in summary


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda w: w.fixed_point((float("nan"), 3.0)), "omega_bounds must be finite"),
        (lambda w: w.fixed_point((3.0, 0.2)), "low < high"),
        (lambda w: w.cost_of_transport(np.full(4, np.nan)), "x_star must be finite"),
        (lambda w: w.cost_of_transport(np.zeros(3)), "x_star must be 4 numbers"),
        (lambda w: w.mass_matrix([float("nan"), 0.0]), "theta must be finite"),
        (lambda w: w.step([0.1] * 4, max_time=1e9), "max_time must be <="),
        (lambda w: w.step([0.1] * 4, max_time=0.0), "max_time must be >"),
    ],
)
def test_bad_states_and_settings_are_refused(call, match) -> None:
    with pytest.raises(InputDataError, match=match):
        call(CompassGait())


def test_a_string_slope_is_refused() -> None:
    with pytest.raises(InputDataError, match="slope must be a real number"):
        CompassGait(slope="0.05")  # type: ignore[arg-type]
