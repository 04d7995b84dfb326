from __future__ import annotations

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from prefopt.robots.kinematics import (  # noqa: E402
    IKTarget,
    leg_ik,
    pelvis_quaternion,
    pelvis_rotation,
    whole_body_ik,
)
from prefopt.robots.model import ExoskeletonModel  # noqa: E402


def _random_targets(n: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    pelvis = np.column_stack(
        [rng.normal(0, 0.03, n), rng.normal(0, 0.03, n), rng.uniform(0.8, 0.88, n)]
    )
    roll, pitch = rng.normal(0, 0.08, n), rng.uniform(0.1, 0.3, n)
    left = np.column_stack(
        [rng.normal(0, 0.1, n), rng.uniform(0.12, 0.16, n), np.zeros(n)]
    )
    right = np.column_stack(
        [rng.normal(0, 0.1, n), rng.uniform(-0.16, -0.12, n), rng.uniform(0, 0.07, n)]
    )
    return pelvis, roll, pitch, left, right


def test_pelvis_quaternion_matches_rotation() -> None:
    rng = np.random.default_rng(0)
    roll, pitch = rng.normal(size=5), rng.normal(size=5)
    R = pelvis_rotation(roll, pitch)
    quat = pelvis_quaternion(roll, pitch)
    for k in range(5):
        np.testing.assert_allclose(pin.Quaternion(quat[k]).matrix(), R[k], atol=1e-12)
        np.testing.assert_allclose(
            pin.rpy.rpyToMatrix(roll[k], pitch[k], 0), R[k], atol=1e-12
        )


def test_leg_ik_matches_pinocchio_forward_kinematics(exo: ExoskeletonModel) -> None:
    pelvis, roll, pitch, left, right = _random_targets(20, seed=1)
    R = pelvis_rotation(roll, pitch)
    q_left, over_l = leg_ik(exo, "left", pelvis, R, left)
    q_right, over_r = leg_ik(exo, "right", pelvis, R, right)
    assert (over_l == 0).all() and (over_r == 0).all()
    data = exo.model.createData()
    for k in range(20):
        q = pin.neutral(exo.model)
        q[:3], q[3:7] = pelvis[k], pelvis_quaternion(roll[k], pitch[k])
        q[7:13], q[13:] = q_left[k], q_right[k]
        pin.framesForwardKinematics(exo.model, data, q)
        for frame, target in zip(exo.sole_frames, (left[k], right[k]), strict=True):
            np.testing.assert_allclose(data.oMf[frame].translation, target, atol=1e-12)
            np.testing.assert_allclose(data.oMf[frame].rotation, np.eye(3), atol=1e-12)


def test_leg_ik_batch_equals_loop(exo: ExoskeletonModel) -> None:
    pelvis, roll, pitch, left, _ = _random_targets(6, seed=2)
    R = pelvis_rotation(roll, pitch)
    batch, _ = leg_ik(exo, "left", pelvis, R, left)
    for k in range(6):
        single, _ = leg_ik(
            exo, "left", pelvis[k : k + 1], R[k : k + 1], left[k : k + 1]
        )
        np.testing.assert_allclose(single[0], batch[k], atol=1e-14)


def test_leg_ik_reports_overreach(exo: ExoskeletonModel) -> None:
    pelvis = np.array([[0.0, 0.0, 1.5]])
    R = pelvis_rotation(np.zeros(1), np.zeros(1))
    angles, over = leg_ik(exo, "left", pelvis, R, np.array([[0.0, 0.167, 0.0]]))
    assert over[0] > 0.5
    assert np.isfinite(angles).all()


def test_whole_body_ik_converges_to_closed_form(exo: ExoskeletonModel) -> None:
    pelvis, roll, pitch, left, right = _random_targets(1, seed=3)
    R = pelvis_rotation(roll, pitch)
    q_left, _ = leg_ik(exo, "left", pelvis, R, left)
    q_right, _ = leg_ik(exo, "right", pelvis, R, right)
    q_ref = pin.neutral(exo.model)
    q_ref[:3], q_ref[3:7] = pelvis[0], pelvis_quaternion(roll, pitch)[0]
    q_ref[7:13], q_ref[13:] = q_left[0], q_right[0]
    data = exo.model.createData()
    com = pin.centerOfMass(exo.model, data, q_ref).copy()
    target = IKTarget(
        pin.SE3(np.eye(3), left[0]), pin.SE3(np.eye(3), right[0]), com, R[0]
    )
    q0 = pin.integrate(exo.model, q_ref, np.random.default_rng(4).normal(0, 0.05, 18))
    q, residual, iterations = whole_body_ik(exo, data, q0, target)
    assert residual < 1e-9
    assert iterations < 20
    np.testing.assert_allclose(pin.difference(exo.model, q, q_ref), 0, atol=1e-7)


def test_leg_ik_refuses_an_unknown_side(exo) -> None:
    from prefopt.exceptions import InputDataError

    with pytest.raises(InputDataError, match="'left' or 'right'"):
        leg_ik(exo, "Left", np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)))
