from __future__ import annotations

import numpy as np
import pytest
import torch

pin = pytest.importorskip("pinocchio")
pytest.importorskip("pytorch_kinematics")

from prefopt.exceptions import InputDataError  # noqa: E402
from prefopt.robots.differentiable import DifferentiableKinematics  # noqa: E402
from prefopt.robots.model import ExoskeletonModel  # noqa: E402


@pytest.fixture(scope="module")
def kin(exo: ExoskeletonModel) -> DifferentiableKinematics:
    return DifferentiableKinematics(exo)


def _joints(exo: ExoskeletonModel, n: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.as_tensor(rng.uniform(exo.lower_limits, exo.upper_limits, (n, 12)))


def _pinocchio_state(exo: ExoskeletonModel, joints: np.ndarray, pos, rot) -> np.ndarray:
    q = pin.neutral(exo.model)
    q[:3] = pos
    q[3:7] = pin.Quaternion(rot).coeffs()
    q[7:] = joints
    return q


def test_positions_match_pinocchio(
    exo: ExoskeletonModel, kin: DifferentiableKinematics
) -> None:
    joints = _joints(exo, 8, seed=0)
    rng = np.random.default_rng(1)
    pos = torch.as_tensor(rng.normal(size=(8, 3)))
    rot = torch.as_tensor(
        np.stack([pin.rpy.rpyToMatrix(*rng.normal(0, 0.3, 3)) for _ in range(8)])
    )
    world = kin.sole_positions(joints, pos, rot)
    local = kin.sole_poses(joints)
    assert world.shape == (8, 2, 3) and local.shape == (8, 2, 4, 4)
    data = exo.model.createData()
    for k in range(8):
        q = _pinocchio_state(exo, joints[k].numpy(), pos[k].numpy(), rot[k].numpy())
        pin.framesForwardKinematics(exo.model, data, q)
        for i, frame in enumerate(exo.sole_frames):
            np.testing.assert_allclose(
                world[k, i].numpy(), data.oMf[frame].translation, atol=1e-9
            )
            np.testing.assert_allclose(
                (rot[k] @ local[k, i, :3, :3]).numpy(),
                data.oMf[frame].rotation,
                atol=1e-9,
            )


def test_gradients_match_pinocchio_jacobian(
    exo: ExoskeletonModel, kin: DifferentiableKinematics
) -> None:
    joints = _joints(exo, 3, seed=2)
    rng = np.random.default_rng(3)
    pos = torch.as_tensor(rng.normal(size=3))
    rot = torch.as_tensor(pin.rpy.rpyToMatrix(*rng.normal(0, 0.3, 3)))
    data = exo.model.createData()
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    for k in range(3):

        def f(th: torch.Tensor) -> torch.Tensor:
            return kin.sole_positions(
                th.unsqueeze(0), pos.unsqueeze(0), rot.unsqueeze(0)
            )[0]

        jac = torch.autograd.functional.jacobian(f, joints[k])  # 2 x 3 x 12
        q = _pinocchio_state(exo, joints[k].numpy(), pos.numpy(), rot.numpy())
        pin.computeJointJacobians(exo.model, data, q)
        pin.updateFramePlacements(exo.model, data)
        for i, frame in enumerate(exo.sole_frames):
            J = pin.getFrameJacobian(exo.model, data, frame, lwa)
            np.testing.assert_allclose(jac[i].numpy(), J[:3, 6:], atol=1e-9)


def test_clearance_and_placement_have_gradients(
    exo: ExoskeletonModel, kin: DifferentiableKinematics
) -> None:
    joints = _joints(exo, 4, seed=4).requires_grad_(True)
    pos = torch.tensor([[0.0, 0.0, 0.9]], dtype=torch.float64).expand(4, 3)
    rot = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    clearance = kin.clearance(joints, pos, rot)
    placement = kin.foot_placement(joints)
    assert clearance.shape == (4,) and placement.shape == (4, 3)
    (clearance.sum() + placement.sum()).backward()
    assert joints.grad is not None and torch.isfinite(joints.grad).all()
    # two paths: clearance = world z of the right sole
    torch.testing.assert_close(clearance, kin.sole_positions(joints, pos, rot)[:, 1, 2])


def test_bad_joint_input(kin: DifferentiableKinematics) -> None:
    with pytest.raises(InputDataError, match="batch x 12"):
        kin.sole_poses(torch.zeros(2, 11, dtype=torch.float64))
    with pytest.raises(InputDataError, match="finite"):
        kin.sole_poses(torch.full((2, 12), float("nan"), dtype=torch.float64))
    with pytest.raises(InputDataError, match="batch x 12"):
        kin.sole_poses(torch.tensor(0.0))
    with pytest.raises(InputDataError, match="batch x 12"):
        kin.sole_poses(np.zeros(12))  # type: ignore[arg-type]
