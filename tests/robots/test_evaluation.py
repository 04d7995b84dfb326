from __future__ import annotations

import math

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from prefopt.exceptions import InputDataError  # noqa: E402
from prefopt.robots.evaluation import (  # noqa: E402
    MARGIN_NAMES,
    GaitEvaluation,
    GaitEvaluator,
    contact_wrenches,
    cost_of_transport,
)
from prefopt.robots.gait import GRAVITY  # noqa: E402
from prefopt.robots.gait_parameters import GaitParameters  # noqa: E402
from prefopt.robots.model import (  # noqa: E402
    ExoskeletonModel,
    ExoskeletonSpec,
    build_exoskeleton,
)


@pytest.fixture(scope="module")
def nominal(evaluator: GaitEvaluator) -> GaitEvaluation:
    return evaluator.evaluate(GaitParameters.nominal())


def test_nominal_gait_is_feasible_with_zmp_inside_the_foot(
    exo: ExoskeletonModel, nominal: GaitEvaluation
) -> None:
    assert nominal.feasible
    assert set(nominal.margins) == set(MARGIN_NAMES)
    assert nominal.margin_vector().shape == (9,)
    assert (nominal.margin_vector() >= 0).all()
    # single support: inside the stance foot; double support: between the feet
    ss = ~nominal.gait.in_double_support
    local = nominal.zmp[ss] - nominal.gait.stance_sole[:2]
    assert (np.abs(local[:, 0]) < exo.spec.foot_length / 2).all()
    assert (np.abs(local[:, 1]) < exo.spec.foot_width / 2).all()
    both = nominal.zmp[~ss]
    half = exo.spec.foot_length / 2
    assert (both[:, 0] > nominal.gait.trailing_sole[0] - half).all()
    assert (both[:, 0] < nominal.gait.stance_sole[0] + half).all()
    assert nominal.margins["zmp"] > 0.01


def test_double_support_moves_the_weight_from_the_trailing_foot(
    exo: ExoskeletonModel, nominal: GaitEvaluation
) -> None:
    # weight transfer: the trailing foot carries most of the weight when double
    # support starts and unloads monotonically to about zero at its end
    ds = nominal.gait.in_double_support
    mg = exo.spec.total_mass * GRAVITY
    trailing = nominal.trailing_wrench[ds, 2] / mg
    leading = nominal.wrench[ds, 2] / mg
    assert trailing[0] > 0.7
    assert (np.diff(trailing) < 0).all() and (np.diff(leading) > 0).all()
    # linear extrapolation of the last two knots to the end of double support
    t = nominal.gait.t[ds]
    slope = (trailing[-1] - trailing[-2]) / (t[-1] - t[-2])
    end = trailing[-1] + slope * (nominal.gait.double_support - t[-1])
    assert abs(end) < 0.05
    assert trailing[-1] < 0.2


def _mechanical_energy(exo: ExoskeletonModel, gait) -> np.ndarray:
    """``K`` kinetic plus potential energy of the body along the gait (J)."""
    from prefopt.robots.impact import kinetic_energy

    model, data = exo.model, exo.model.createData()
    m = exo.spec.total_mass
    return np.array(
        [
            kinetic_energy(model, data, q, v)
            + m * GRAVITY * pin.centerOfMass(model, data, q)[2]
            for q, v in zip(gait.q, gait.v, strict=True)
        ]
    )


def test_cost_of_transport_is_bounded_by_the_physics(
    exo: ExoskeletonModel, nominal: GaitEvaluation
) -> None:
    # the feet do no work, so the summed joint power is dE/dt: the absolute joint
    # work is at least the total variation of the body's mechanical energy, and
    # the collision term is exactly E_c / (m g L)
    energy = _mechanical_energy(exo, nominal.gait)
    m, L = exo.spec.total_mass, nominal.params.step_length
    work = nominal.energy
    lower = (np.abs(np.diff(energy)).sum() + work["collision_energy"]) / (m * GRAVITY * L)
    assert lower <= nominal.cot
    assert work["collision_cot"] == pytest.approx(
        work["collision_energy"] / (m * GRAVITY * L), rel=1e-12
    )
    # published mechanical COTs run from about 0.05 (human walking) to 1.6 (ASIMO)
    assert 0.05 < nominal.cot < 1.6
    metrics = nominal.metrics()
    assert metrics["cost_of_transport"] == nominal.cot
    assert metrics["speed"] == pytest.approx(
        nominal.params.step_length / nominal.params.step_duration
    )


def test_vertical_force_balances_weight(
    exo: ExoskeletonModel, nominal: GaitEvaluation
) -> None:
    # two paths: the contact forces from the base rows of RNEA versus Newton's
    # law for the CoM, m (g + z''_G), with the CoM acceleration from Pinocchio
    model, data = exo.model, exo.model.createData()
    gait, m = nominal.gait, exo.spec.total_mass
    f_z = nominal.wrench[:, 2] + nominal.trailing_wrench[:, 2]
    for k in range(gait.t.size):
        pin.centerOfMass(model, data, gait.q[k], gait.v[k], gait.a[k])
        assert f_z[k] == pytest.approx(m * (GRAVITY + data.acom[0][2]), rel=1e-9)
    # the vaulting CoM is not level: the vertical force is not constant
    assert np.ptp(f_z) > 1e-3 * m * GRAVITY


def test_zmp_matches_centroidal_formula(
    exo: ExoskeletonModel, nominal: GaitEvaluation
) -> None:
    model, data = exo.model, exo.model.createData()
    gait, m = nominal.gait, exo.spec.total_mass
    for k in range(0, gait.t.size, 5):
        q, v, a = gait.q[k], gait.v[k], gait.a[k]
        dh = pin.computeCentroidalMomentumTimeVariation(model, data, q, v, a)
        com = data.com[0]
        acc = dh.linear / m
        dl = dh.angular
        denom = acc[2] + GRAVITY
        x = com[0] - com[2] * acc[0] / denom - dl[1] / (m * denom)
        y = com[1] - com[2] * acc[1] / denom + dl[0] / (m * denom)
        np.testing.assert_allclose(nominal.zmp[k], [x, y], atol=1e-8)


def test_swing_torques_are_small(
    exo: ExoskeletonModel, nominal: GaitEvaluation
) -> None:
    # in single support (in double support the right leg carries load)
    ss = ~nominal.gait.in_double_support
    stance = np.abs(nominal.tau[ss][:, exo.leg_slice("left")]).max()
    swing = np.abs(nominal.tau[ss][:, exo.leg_slice("right")]).max()
    assert swing < 0.5 * stance


def test_infeasible_gait_reported_by_margins() -> None:
    weak = ExoskeletonSpec(
        joint_limits={
            name: (lo, hi, vel, 20.0)
            for name, (lo, hi, vel, _) in ExoskeletonSpec().joint_limits.items()
        }
    )
    result = GaitEvaluator(build_exoskeleton(weak)).evaluate(GaitParameters.nominal())
    assert not result.feasible
    assert result.margins["torque"] < 0
    assert result.margins["zmp"] > 0


def test_static_double_support_split() -> None:
    exo = build_exoskeleton()
    model, data = exo.model, exo.model.createData()
    q = pin.neutral(model)
    q[2] = 0.9275  # soles on the ground
    zero = np.zeros(model.nv)
    tau = pin.rnea(model, data, q, zero, zero)
    pin.computeJointJacobians(model, data, q)
    jacs = [
        pin.getFrameJacobian(model, data, f, pin.ReferenceFrame.LOCAL)
        for f in exo.sole_frames
    ]
    wrenches = contact_wrenches(tau[:6], jacs)
    assert wrenches.shape == (2, 6)
    weight = exo.spec.total_mass * GRAVITY
    assert wrenches[:, 2].sum() == pytest.approx(weight, rel=1e-9)
    assert wrenches[0, 2] == pytest.approx(wrenches[1, 2], rel=1e-9)  # symmetric
    residual = sum(J[:, :6].T @ w for J, w in zip(jacs, wrenches, strict=True))
    np.testing.assert_allclose(residual, tau[:6], atol=1e-8)


def test_cost_of_transport_definition() -> None:
    t = np.linspace(0, 2, 201)
    tau = np.full((201, 2), 10.0)
    v = np.column_stack([np.full(201, 0.5), np.full(201, -0.5)])
    # |P| = 10 W over 2 s = 20 J
    assert cost_of_transport(tau, v, t, 10.0, 0.5) == pytest.approx(
        20 / (10 * GRAVITY * 0.5)
    )


@pytest.mark.parametrize(
    "normalized",
    [[0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1], [1, 0, 1, 0, 1, 0], [0, 1, 0, 1, 0, 1]],
)
def test_corners_evaluate_without_errors(
    evaluator: GaitEvaluator, normalized: list[float]
) -> None:
    import torch

    params = GaitParameters.from_normalized(
        torch.tensor(normalized, dtype=torch.float64)
    )
    result = evaluator.evaluate(params)
    assert math.isfinite(result.cot)
    assert np.isfinite(result.margin_vector()).all()
    assert result.tau.shape == (31, 12)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.ones((5, 2)), np.ones((5, 2)), np.linspace(0, 1, 5), 10.0, 0.0), "positive"),
        ((np.ones((5, 2)), np.ones((5, 2)), np.linspace(0, 1, 5), 0.0, 1.0), "positive"),
        ((np.ones((5, 2)), np.ones((5, 2)), np.linspace(0, 1, 5), 10.0, -1.0), "positive"),
        ((np.ones((5, 2)), np.ones((4, 2)), np.linspace(0, 1, 5), 10.0, 1.0), "shape"),
    ],
)
def test_cost_of_transport_refuses_bad_input(args, match) -> None:
    from prefopt.exceptions import InputDataError

    with pytest.raises(InputDataError, match=match):
        cost_of_transport(*args)


def test_evaluate_refuses_what_is_not_gait_parameters(evaluator: GaitEvaluator) -> None:
    from prefopt.exceptions import InputDataError

    with pytest.raises(InputDataError, match="GaitParameters"):
        evaluator.evaluate((0.1, 1.0, 0.28, 0.07, 7.0, 12.0))  # type: ignore[arg-type]


def test_collision_energy_grows_with_step_width(evaluator: GaitEvaluator) -> None:
    # at these slow steps the collision is mostly frontal: the lateral sway's
    # velocity is redirected at heel strike, so it grows with step width as in
    # Donelan, Kram & Kuo 2001 (Proc R Soc B 268:1985); the sagittal L^4 law is
    # checked on the compass gait (tests/robots/test_impact.py)
    widths = np.linspace(0.25, 0.30, 4)
    energy = [
        evaluator.evaluate(GaitParameters.outside_study_box(step_width=w)).energy[
            "collision_energy"
        ]
        for w in widths
    ]
    assert (np.diff(energy) > 0).all() and energy[0] > 0


def test_cost_of_transport_has_an_interior_minimum_at_fixed_speed(
    evaluator: GaitEvaluator,
) -> None:
    # Kuo 2001: at a fixed speed the cost falls and then rises with step length
    nominal = GaitParameters.nominal()
    speed = nominal.step_length / nominal.step_duration
    lengths = np.linspace(0.08, 0.23, 16)
    cot = np.array(
        [
            evaluator.evaluate(
                GaitParameters.outside_study_box(step_length=L, step_duration=L / speed)
            ).cot
            for L in lengths
        ]
    )
    best = int(np.argmin(cot))
    assert 0 < best < lengths.size - 1
    assert cot[0] > 1.5 * cot[best] and cot[-1] > 1.02 * cot[best]


def test_work_terms_balance_and_the_cot_formula(exo: ExoskeletonModel) -> None:
    params = GaitParameters.nominal()
    plain = GaitEvaluator(exo).evaluate(params)
    e = plain.energy
    # the joints are the only source of work: net joint work is the change in
    # the body's mechanical energy over the (periodic) step
    energy = _mechanical_energy(exo, plain.gait)
    net = e["positive_work"] - e["negative_work"]
    assert net == pytest.approx(energy[-1] - energy[0], abs=0.02 * e["positive_work"])
    assert 0 < e["push_off_work"] < e["positive_work"]
    weight_distance = exo.spec.total_mass * GRAVITY * params.step_length
    assert plain.cot == pytest.approx(
        (e["positive_work"] + e["negative_work"] + e["collision_energy"]) / weight_distance,
        rel=1e-12,
    )
    # efficiencies and regeneration enter as documented (two paths)
    other = GaitEvaluator(
        exo, positive_efficiency=0.25, negative_efficiency=1.2, regeneration=0.5
    ).evaluate(params)
    expected = (
        e["positive_work"] / 0.25
        + (1 / 1.2 - 0.5) * e["negative_work"]
        + e["collision_energy"] / 0.25
    ) / weight_distance
    assert other.cot == pytest.approx(expected, rel=1e-9)
    metrics = plain.metrics()
    for name in (
        "cost_of_transport",
        "collision_energy",
        "push_off_work",
        "positive_work",
        "negative_work",
    ):
        assert math.isfinite(metrics[name])


def test_actuator_envelope_makes_part_of_the_box_infeasible(
    exo: ExoskeletonModel, evaluator: GaitEvaluator, nominal: GaitEvaluation
) -> None:
    import torch

    from prefopt.robots.device import available_torque

    # long, quick steps with a large pelvis roll: the stance knee and hip run
    # out of torque at speed
    fast = torch.tensor([1.0, 0.0, 1.0, 0.0, 1.0, 0.0], dtype=torch.float64)
    corner = evaluator.evaluate(GaitParameters.from_normalized(fast))
    assert not corner.feasible and corner.margins["torque"] < 0
    assert nominal.feasible and 0 < nominal.margins["torque"] < 0.3
    # the torque margin is against the torque-speed line, not the peak torque
    avail = available_torque(corner.gait.v[:, 6:], exo.effort_limits, exo.velocity_limits)
    assert corner.margins["torque"] == pytest.approx(
        1 - (np.abs(corner.tau) / avail).max(), rel=1e-12
    )
    assert (np.abs(corner.tau) < exo.effort_limits).all()  # within the peak alone


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"positive_efficiency": 0.0}, "positive_efficiency"),
        ({"negative_efficiency": -1.0}, "negative_efficiency"),
        ({"regeneration": 2.0}, "regeneration"),
        ({"double_support": 0.7}, "double_support"),
        ({"touchdown_velocity": -0.1}, "touchdown_velocity"),
    ],
)
def test_evaluator_refuses_bad_physics_settings(exo, kwargs, match) -> None:
    from prefopt.exceptions import InputDataError

    with pytest.raises(InputDataError, match=match):
        GaitEvaluator(exo, **kwargs)


def test_broken_gait_is_reported_not_raised(
    evaluator: GaitEvaluator, nominal: GaitEvaluation
) -> None:
    import dataclasses

    v = nominal.gait.v.copy()
    v[[0, -1]] = np.nan  # a double-support knot and the heel strike
    result = evaluator.evaluate_gait(dataclasses.replace(nominal.gait, v=v))
    assert not result.feasible
    assert result.impact is None
    assert result.margins["ik"] <= -1.0


def test_push_off_before_heel_strike_cuts_the_collision(exo: ExoskeletonModel) -> None:
    # Kuo 2002: a push-off before heel strike leaves less of the CoM's velocity
    # to redirect by the collision (an emergent effect: the impact sees only the
    # CoM's velocity and the leg's angle)
    params = GaitParameters.nominal()
    energy = {
        p: GaitEvaluator(exo, push_off=p).evaluate(params).energy for p in (0.0, 0.5, 0.9)
    }
    collision = [energy[p]["collision_energy"] for p in (0.0, 0.5, 0.9)]
    assert collision[0] > collision[1] > collision[2] > 0
    # the push-off's own work is counted: lifting the CoM before the impact costs
    assert energy[0.5]["push_off_work"] > energy[0.0]["push_off_work"]
    with pytest.raises(InputDataError, match="double-support"):
        GaitEvaluator(exo, double_support=0.0, push_off=0.5)
