from __future__ import annotations

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from prefopt.exceptions import InputDataError, ModelFittingError  # noqa: E402
from prefopt.robots.compass_gait import CompassGait  # noqa: E402
from prefopt.robots.evaluation import GaitEvaluation, GaitEvaluator  # noqa: E402
from prefopt.robots.gait_parameters import GaitParameters  # noqa: E402
from prefopt.robots.impact import (  # noqa: E402
    contact_jacobian,
    heel_strike,
    kinetic_energy,
    point_jacobian,
    rigid_heel_strike,
)
from prefopt.robots.model import ExoskeletonModel  # noqa: E402

# compass-gait coordinates -> the URDF's: (x, z, theta_st, theta_sw - theta_st)
_TO_URDF = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, -1, 1]], float)


@pytest.fixture(scope="module")
def nominal(evaluator: GaitEvaluator) -> GaitEvaluation:
    return evaluator.evaluate(GaitParameters.nominal())


def _compass_states(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    theta_st = rng.uniform(0.1, 0.45, n)
    theta_sw = -theta_st + rng.uniform(-0.05, 0.05, n)
    return np.column_stack([theta_st, theta_sw, rng.uniform(-2, -0.3, n), rng.uniform(-1, 1, n)])


@pytest.mark.parametrize("walker", [CompassGait(), CompassGait(m_leg=3.0, m_hip=12.0, b=0.3)])
def test_compass_heel_strike_closed_form_equals_pinocchio(walker: CompassGait) -> None:
    model = pin.buildModelFromXML(walker.urdf())
    data = model.createData()
    foot = model.getFrameId("swing_foot")
    for x in _compass_states(8):
        q = _TO_URDF @ np.array([0.0, 0.0, x[0], x[1]])
        v = _TO_URDF @ np.array([0.0, 0.0, x[2], x[3]])
        # the same mass matrix and swing-foot position on both paths
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(
            _TO_URDF.T @ M @ _TO_URDF, walker.floating_mass_matrix(x[:2]), atol=1e-9
        )
        J = contact_jacobian(model, data, q, [foot], pin.LOCAL_WORLD_ALIGNED)[[0, 2]]
        strike = heel_strike(model, data, q, v, J)
        np.testing.assert_allclose(
            strike.v_plus, _TO_URDF @ walker.impact_velocity(x), atol=1e-9
        )
        np.testing.assert_allclose(strike.contact_velocity, 0.0, atol=1e-9)
        assert strike.energy_loss >= 0.0


def test_compass_collision_grows_as_step_length_to_the_fourth() -> None:
    # Donelan, Kram & Kuo 2002 (J Exp Biol 205:3717): at a fixed step frequency
    # the collision loss grows as the fourth power of step length; here it
    # comes out of pin.impulseDynamics on the compass gait (legs rotating
    # together at the rate that covers the inter-leg angle in one step)
    walker = CompassGait()
    model = pin.buildModelFromXML(walker.urdf())
    data = model.createData()
    foot = model.getFrameId("swing_foot")
    alphas = np.linspace(0.05, 0.3, 6)
    step_time = 0.55
    lengths, energy = [], []
    for alpha in alphas:
        omega = -2 * alpha / step_time
        q = _TO_URDF @ np.array([0.0, 0.0, alpha, -alpha])
        v = _TO_URDF @ np.array([0.0, 0.0, omega, omega])
        J = contact_jacobian(model, data, q, [foot], pin.LOCAL_WORLD_ALIGNED)[[0, 2]]
        energy.append(heel_strike(model, data, q, v, J).energy_loss)
        lengths.append(2 * walker.leg_length * np.sin(alpha))
    slope = np.polyfit(np.log(lengths), np.log(energy), 1)[0]
    assert 3.0 <= slope <= 5.0


def test_exoskeleton_heel_strike_is_a_valid_plastic_contact(
    exo: ExoskeletonModel, nominal: GaitEvaluation
) -> None:
    impact = nominal.impact
    assert impact is not None
    # both soles at rest after the impact: the landing one and the trailing one
    np.testing.assert_allclose(impact.contact_velocity, 0.0, atol=1e-9)
    assert impact.impulse.shape == (12,)  # (force, moment) of landing, trailing
    landing, trailing = impact.impulse[:6], impact.impulse[6:]
    # unilateral: the landing impulse pushes the foot up, its centre of pressure
    # lies on the sole, and the trailing foot is not pulled down
    assert landing[2] > 0
    spec = exo.spec
    assert abs(landing[4] / landing[2]) < spec.foot_length / 2
    assert abs(landing[3] / landing[2]) < spec.foot_width / 2
    assert trailing[2] > -1e-6
    assert nominal.energy["collision_energy"] == impact.energy_loss > 0
    # two paths: the kinetic-energy drop equals the loss of the velocity jump
    model, data = exo.model, exo.model.createData()
    q = nominal.gait.q[-1]
    before = kinetic_energy(model, data, q, impact.v_minus)
    after = kinetic_energy(model, data, q, impact.v_plus)
    assert impact.energy_loss == pytest.approx(before - after, rel=1e-9)
    # the landing foot arrives descending, as the generator says
    swing = exo.sole_frames[1]
    J = contact_jacobian(model, data, q, [swing], pin.LOCAL_WORLD_ALIGNED)
    assert (J @ impact.v_minus)[2] == pytest.approx(-nominal.gait.touchdown_velocity, rel=0.05)


@pytest.mark.parametrize("push_off", [0.0, 0.5])
def test_exoskeleton_collision_grows_as_step_length_to_the_fourth(
    exo: ExoskeletonModel, push_off: float
) -> None:
    # Donelan, Kram & Kuo 2002 (J Exp Biol 205:3717): at a fixed step frequency
    # the collision loss grows as the fourth power of step length; fitted over
    # the study box's step lengths at its shortest, nominal and longest steps
    evaluator = GaitEvaluator(exo, push_off=push_off)
    lengths = np.linspace(0.08, 0.18, 6)
    for duration in (0.85, 1.0, 1.15):
        energy = [
            evaluator.evaluate(
                GaitParameters.outside_study_box(step_length=L, step_duration=duration)
            ).energy["collision_energy"]
            for L in lengths
        ]
        slope = np.polyfit(np.log(lengths), np.log(energy), 1)[0]
        assert 3.0 <= slope <= 5.0, (duration, slope)


def test_rigid_impact_option_stops_the_body_as_one(
    exo: ExoskeletonModel, nominal: GaitEvaluation
) -> None:
    rigid = GaitEvaluator(exo, impact="rigid").evaluate(GaitParameters.nominal())
    impact = rigid.impact
    assert impact is not None and impact.impulse.shape == (3,)
    # the rigid body's landing point comes to rest; the joints keep their speeds
    np.testing.assert_allclose(impact.contact_velocity, 0.0, atol=1e-9)
    np.testing.assert_allclose(impact.v_plus[6:], impact.v_minus[6:], atol=1e-9)
    assert impact.impulse[2] > 0
    assert rigid.energy["collision_energy"] == impact.energy_loss > 0
    for bad in ("elastic", "Rigid", None, 1, np.array(["free", "rigid"])):
        with pytest.raises(InputDataError, match="impact"):
            GaitEvaluator(exo, impact=bad)


def test_rigid_impact_never_adds_energy(exo: ExoskeletonModel, nominal: GaitEvaluation) -> None:
    model, data = exo.model, exo.model.createData()
    q = nominal.gait.q[-1]
    J6 = contact_jacobian(model, data, q, [exo.sole_frames[1]])
    J = point_jacobian(J6, np.array([-0.13, 0.0, 0.0]))
    rng = np.random.default_rng(2)
    for _ in range(20):
        v = rng.normal(size=model.nv)
        strike = rigid_heel_strike(model, data, q, v, J)
        before = kinetic_energy(model, data, q, v)
        after = kinetic_energy(model, data, q, strike.v_plus)
        assert strike.energy_loss >= 0.0
        assert strike.energy_loss == pytest.approx(before - after, rel=1e-8, abs=1e-9)
    with pytest.raises(InputDataError, match="Jacobian"):
        rigid_heel_strike(model, data, q, v, np.vstack([J, J, J]))
    with pytest.raises(InputDataError, match="offset"):
        point_jacobian(J6, np.zeros(2))


def test_impact_never_adds_energy_and_two_energy_paths_agree(
    exo: ExoskeletonModel, nominal: GaitEvaluation
) -> None:
    model, data = exo.model, exo.model.createData()
    q = nominal.gait.q[-1]
    J = contact_jacobian(model, data, q, exo.sole_frames)
    rng = np.random.default_rng(1)
    for _ in range(20):
        v = rng.normal(size=model.nv)
        strike = heel_strike(model, data, q, v, J)
        before = kinetic_energy(model, data, q, v)
        after = kinetic_energy(model, data, q, strike.v_plus)
        assert strike.energy_loss >= 0.0
        assert after <= before
        assert strike.energy_loss == pytest.approx(before - after, rel=1e-9)
        # plastic impact: the loss is the kinetic energy of the velocity jump
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        dv = v - strike.v_plus
        assert strike.energy_loss == pytest.approx(0.5 * dv @ M @ dv, rel=1e-8)
        np.testing.assert_allclose(J @ strike.v_plus, 0.0, atol=1e-9)


def test_heel_strike_refuses_bad_input(exo: ExoskeletonModel) -> None:
    model, data = exo.model, exo.model.createData()
    q, v = pin.neutral(model), np.zeros(model.nv)
    J = contact_jacobian(model, data, q, exo.sole_frames)
    with pytest.raises(InputDataError, match="shape"):
        heel_strike(model, data, q[:-1], v, J)
    with pytest.raises(InputDataError, match="Jacobian"):
        heel_strike(model, data, q, v, J[:, :-1])
    with pytest.raises(InputDataError, match="finite"):
        heel_strike(model, data, q, np.full(model.nv, np.nan), J)
    with pytest.raises(ModelFittingError, match="rank"):
        heel_strike(model, data, q, v, np.vstack([J[:6], J[:6]]))
