from __future__ import annotations

import math

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from prefopt.exceptions import InputDataError  # noqa: E402
from prefopt.robots.gait import Gait, GaitGenerator  # noqa: E402
from prefopt.robots.gait_parameters import GaitParameters  # noqa: E402
from prefopt.robots.model import ExoskeletonModel, build_exoskeleton  # noqa: E402


@pytest.fixture(scope="module")
def gait(exo: ExoskeletonModel) -> Gait:
    return GaitGenerator(exo).generate(GaitParameters.nominal())


def test_ik_converges(gait: Gait) -> None:
    assert gait.q.shape == (31, 19)
    assert gait.v.shape == gait.a.shape == (31, 18)
    assert gait.com_error.max() < 1e-6
    assert (gait.overreach == 0).all()


def test_stance_foot_stays_put_and_swing_follows(
    exo: ExoskeletonModel, gait: Gait
) -> None:
    data = exo.model.createData()
    stance, swing = exo.sole_frames
    for k in range(gait.t.size):
        pin.framesForwardKinematics(exo.model, data, gait.q[k])
        np.testing.assert_allclose(
            data.oMf[stance].translation, gait.stance_sole, atol=1e-10
        )
        np.testing.assert_allclose(data.oMf[stance].rotation, np.eye(3), atol=1e-10)
        np.testing.assert_allclose(
            data.oMf[swing].translation, gait.swing_sole_ref[k], atol=1e-10
        )
        com = pin.centerOfMass(exo.model, data, gait.q[k])
        np.testing.assert_allclose(com, gait.com_ref[k], atol=1e-6)


def test_references_follow_the_parameters(gait: Gait) -> None:
    p = gait.params
    swing = gait.swing_sole_ref
    assert swing[0, 0] == pytest.approx(-p.step_length)
    assert swing[-1, 0] == pytest.approx(p.step_length)
    fine = np.linspace(0, p.step_duration, 4001)
    gen = GaitGenerator(build_exoskeleton())
    assert gen.references(p, fine)[1][:, 2].max() == pytest.approx(
        p.max_foot_clearance, rel=1e-5
    )
    assert swing[:, 2].max() <= p.max_foot_clearance + 1e-12
    # the trailing foot stays down during double support, then lifts off
    ds = gait.in_double_support
    assert ds[0] and not ds[-1]
    assert gait.double_support == pytest.approx(0.2 * p.step_duration)
    np.testing.assert_allclose(swing[ds], np.broadcast_to(gait.trailing_sole, swing[ds].shape))
    assert gait.stance_sole[1] == pytest.approx(p.step_width / 2)
    # the CoM is over the stance foot at mid single support (time symmetry)
    t_ds = gait.double_support
    mid = gen.references(p, np.array([t_ds + (p.step_duration - t_ds) / 2]))[0]
    assert mid[0, 0] == pytest.approx(0.0, abs=1e-12)
    # pelvis pitch is constant, peak roll equals the parameter
    rpy = np.array(
        [pin.rpy.matrixToRpy(pin.Quaternion(q[3:7]).matrix()) for q in gait.q]
    )
    np.testing.assert_allclose(rpy[:, 1], math.radians(p.pelvis_pitch), atol=1e-12)
    assert np.abs(rpy[:, 0]).max() == pytest.approx(
        math.radians(p.pelvis_roll), rel=1e-9
    )


def test_lipm_com_is_periodic(gait: Gait) -> None:
    # the end state is the start state shifted by one step (x) or mirrored (y)
    com, L = gait.com_ref, gait.params.step_length
    assert com[-1, 0] == pytest.approx(com[0, 0] + L, abs=1e-12)
    assert com[-1, 1] == pytest.approx(-com[0, 1], abs=1e-12)


def test_zmp_ramps_from_the_trailing_to_the_leading_foot(exo: ExoskeletonModel) -> None:
    # two paths: the ZMP p = x - x''/omega^2 of the horizontal CoM reference
    # (second differences) against the ramp trailing -> leading foot over
    # double support, then the leading foot
    gen = GaitGenerator(exo)
    p = GaitParameters.nominal()
    T, L, W = p.step_duration, p.step_length, p.step_width
    t_ds = gen.double_support * T
    t = np.concatenate([np.linspace(0.02, t_ds - 0.02, 5), np.linspace(t_ds + 0.02, T - 0.02, 5)])
    h = 1e-4
    c0, cm, cp = (gen.references(p, t + d)[0][:, :2] for d in (0.0, -h, h))
    zmp = c0 - (cp - 2 * c0 + cm) / h**2 / (9.81 / gen.com_height)
    share = np.clip(t / t_ds, 0.0, 1.0)
    np.testing.assert_allclose(zmp[:, 0], -L * (1 - share), atol=1e-5)
    np.testing.assert_allclose(zmp[:, 1], -W / 2 + W * share, atol=1e-5)


def test_without_double_support_the_com_is_the_classic_lipm(exo: ExoskeletonModel) -> None:
    # two paths: the moving-ZMP solution with T_ds = 0 against the closed-form
    # periodic LIPM with the ZMP on the stance foot for the whole step
    gen = GaitGenerator(exo, double_support=0.0, push_off=0.0)
    p = GaitParameters.nominal()
    L, T, W = p.step_length, p.step_duration, p.step_width
    t = np.linspace(0.0, T, 11)
    com = gen.references(p, t)[0]
    w = math.sqrt(9.81 / gen.com_height)
    s = w * (t - T / 2)
    np.testing.assert_allclose(com[:, 0], (L / 2) * np.sinh(s) / math.sinh(w * T / 2), atol=1e-12)
    np.testing.assert_allclose(
        com[:, 1], (W / 2) * (1 - np.cosh(s) / math.cosh(w * T / 2)), atol=1e-12
    )
    assert np.isfinite(gen.generate(p).v).all()


def test_velocities_match_the_references_and_the_stance_foot(
    exo: ExoskeletonModel, gait: Gait
) -> None:
    # two paths: CoM velocity from (q, v) by Pinocchio versus a central
    # difference of the references (the fourth-order differences lose accuracy
    # where the phases meet, C2 there); the stance foot does not move
    p = gait.params
    gen, h = GaitGenerator(exo), 1e-6
    ref_v = (gen.references(p, gait.t + h)[0] - gen.references(p, gait.t - h)[0]) / (2 * h)
    vx, vy, vz = ref_v.T
    data = exo.model.createData()
    for k in range(gait.t.size):
        pin.centerOfMass(exo.model, data, gait.q[k], gait.v[k], gait.a[k])
        np.testing.assert_allclose(data.vcom[0], [vx[k], vy[k], vz[k]], atol=2e-3)
        pin.computeJointJacobians(exo.model, data, gait.q[k])
        J = pin.getFrameJacobian(
            exo.model, data, exo.sole_frames[0], pin.ReferenceFrame.LOCAL
        )
        np.testing.assert_allclose(J @ gait.v[k], 0.0, atol=3e-4)


def test_com_vaults_and_arrives_descending(exo: ExoskeletonModel, gait: Gait) -> None:
    # without a pre-emptive push-off the CoM is highest at mid-stance and moves
    # down and forward at heel strike; with the default push-off (p = 0.5) half
    # of the redirection is done before it, so it arrives moving level; the
    # swing foot is still descending at contact either way
    data = exo.model.createData()
    passive_gen = GaitGenerator(exo, push_off=0.0)
    passive = passive_gen.generate(gait.params)
    vz = {}
    for name, g in (("passive", passive), ("default", gait)):
        pin.centerOfMass(exo.model, data, g.q[-1], g.v[-1])
        assert data.vcom[0][0] > 0
        vz[name] = data.vcom[0][2]
    assert vz["passive"] < -0.005
    # half of the change from the trailing leg's arc to the leading leg's
    L, zc, x_T = gait.params.step_length, gait.com_height, passive.com_ref[-1, 0]
    d = L - x_T
    lead = data.vcom[0][0] * d / math.sqrt(zc**2 - d**2)
    assert vz["default"] == pytest.approx(vz["passive"] + 0.5 * (lead - vz["passive"]), abs=2e-3)
    z = passive.com_ref[:, 2]
    mid = int(np.argmin(np.abs(passive.t - passive.params.step_duration / 2)))
    assert z[mid] == pytest.approx(passive.com_height, abs=1e-4)
    assert z[-1] < z[mid] - 1e-3
    for g, gen in ((passive, passive_gen), (gait, GaitGenerator(exo))):
        pin.forwardKinematics(exo.model, data, g.q[-1], g.v[-1])
        foot = pin.getFrameVelocity(
            exo.model, data, exo.sole_frames[1], pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).linear
        v_td = gen.landing_speed(g.params)
        assert v_td > 0
        assert foot[2] == pytest.approx(-v_td, abs=2e-3)
    assert GaitGenerator(exo).landing_speed(gait.params) == pytest.approx(
        0.5 * passive_gen.landing_speed(gait.params), rel=1e-12
    )


def test_finite_differences_are_fourth_order(exo: ExoskeletonModel, gait: Gait) -> None:
    fine = GaitGenerator(exo, num_knots=120).generate(gait.params)
    mid = GaitGenerator(exo, num_knots=60).generate(gait.params)
    np.testing.assert_allclose(fine.q[::4], gait.q, atol=1e-6)
    # the references are C2 where the phases meet (t = 0 and t = T_ds); away
    # from those knots the differences are fourth order
    dt = gait.t[1] - gait.t[0]
    far = (np.abs(gait.t) > 2.5 * dt) & (np.abs(gait.t - gait.double_support) > 2.5 * dt)
    err_coarse = np.abs(fine.v[::4] - gait.v)[far].max()
    err_mid = np.abs(fine.v[::2] - mid.v)[::2][far].max()
    # O(dt^4): (1 - 1/256) / (1/16 - 1/256) = 17
    assert 12.0 < err_coarse / err_mid < 22.0
    assert err_coarse < 1e-2


def test_bad_generator_arguments(exo: ExoskeletonModel) -> None:
    with pytest.raises(InputDataError):
        GaitGenerator(exo, num_knots=2)
    with pytest.raises(InputDataError):
        GaitGenerator(exo, com_height=-1.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_knots": 4.5}, "num_knots"),
        ({"num_knots": 2}, "num_knots"),
        ({"com_height": 1e-6}, "com_height"),
        ({"knee_ratio": 1.5}, "knee_ratio"),
        ({"tol": 0.0}, "tol"),
    ],
)
def test_generator_refuses_bad_settings(exo, kwargs, match) -> None:
    from prefopt.exceptions import InputDataError
    from prefopt.robots.gait import GaitGenerator

    with pytest.raises(InputDataError, match=match):
        GaitGenerator(exo, **kwargs)
