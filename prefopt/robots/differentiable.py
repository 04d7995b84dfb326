r"""Differentiable foot kinematics through pytorch-kinematics.

The chain is built from the same URDF string as the Pinocchio model, so foot
placement and clearance become torch functions of the joint angles (and of the
pelvis pose) with autograd gradients, e.g. for a differentiable feasibility
surrogate inside BoTorch. The tests check positions and Jacobians against
Pinocchio to 1e-9. Joint angles are in the Pinocchio order of
``ExoskeletonModel.joint_names``.
"""

from __future__ import annotations

import pytorch_kinematics as pk
import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.robots.model import ExoskeletonModel

__all__ = ["DifferentiableKinematics"]


class DifferentiableKinematics:
    """Sole poses, foot placement and clearance as differentiable torch functions.

    Args:
        exo: The exoskeleton model (its URDF is parsed by pytorch-kinematics).
    """

    def __init__(self, exo: ExoskeletonModel) -> None:
        self.exo = exo
        # pytorch-kinematics stores URDF offsets in the default dtype: build in
        # float64 so that positions agree with Pinocchio to 1e-9 (all rpy are 0)
        previous = torch.get_default_dtype()
        torch.set_default_dtype(torch.float64)
        try:
            chain = pk.build_chain_from_urdf(exo.urdf.encode())
        finally:
            torch.set_default_dtype(previous)
        self.chain = chain.to(dtype=torch.float64)
        names = list(self.chain.get_joint_parameter_names())
        # column of each pytorch-kinematics joint in prefopt's joint vector
        self._perm = torch.tensor([exo.joint_names.index(n) for n in names])
        self._frames = self.chain.get_frame_indices("left_sole", "right_sole")

    def _check(self, joints: Tensor) -> Tensor:
        if not isinstance(joints, Tensor) or joints.dim() < 1 or joints.shape[-1] != 12:
            shape = tuple(joints.shape) if hasattr(joints, "shape") else type(joints).__name__
            raise InputDataError(f"Expected joint angles of shape batch x 12, got {shape}.")
        if not torch.isfinite(joints).all():
            raise InputDataError("Expected finite joint angles, got NaN or inf.")
        return joints.to(torch.float64)

    def sole_poses(self, joints: Tensor) -> Tensor:
        """Sole poses relative to the pelvis.

        Args:
            joints: ``batch x 12`` joint angles.

        Returns:
            ``batch x 2 x 4 x 4`` homogeneous transforms of (left, right) sole.
        """
        joints = self._check(joints)
        th = joints[..., self._perm]
        flat = th.reshape(-1, 12)
        out = self.chain.forward_kinematics(flat, frame_indices=self._frames)
        poses = torch.stack(
            [out["left_sole"].get_matrix(), out["right_sole"].get_matrix()], -3
        )  # b x 2 x 4 x 4
        return poses.reshape(*joints.shape[:-1], 2, 4, 4)

    def sole_positions(
        self,
        joints: Tensor,
        base_position: Tensor | None = None,
        base_rotation: Tensor | None = None,
    ) -> Tensor:
        """World sole positions for a pelvis pose.

        Args:
            joints: ``batch x 12`` joint angles.
            base_position: ``batch x 3`` pelvis positions (default zero).
            base_rotation: ``batch x 3 x 3`` pelvis rotations (default identity).

        Returns:
            ``batch x 2 x 3`` positions of the (left, right) soles.
        """
        local = self.sole_poses(joints)[..., :3, 3]  # batch x 2 x 3
        if base_rotation is not None:
            local = local @ base_rotation.to(torch.float64).transpose(-1, -2)
        if base_position is not None:
            local = local + base_position.to(torch.float64).unsqueeze(-2)
        return local

    def foot_placement(
        self, joints: Tensor, base_rotation: Tensor | None = None
    ) -> Tensor:
        """Right-sole minus left-sole position (world-aligned).

        Args:
            joints: ``batch x 12`` joint angles.
            base_rotation: ``batch x 3 x 3`` pelvis rotations (default identity).

        Returns:
            ``batch x 3``: forward offset (step), lateral offset (minus the step
            width) and height difference of the right foot.
        """
        soles = self.sole_positions(joints, base_rotation=base_rotation)
        return soles[..., 1, :] - soles[..., 0, :]

    def clearance(
        self, joints: Tensor, base_position: Tensor, base_rotation: Tensor
    ) -> Tensor:
        """Height of the right (swing) sole above the ground ``z = 0``.

        Args:
            joints: ``batch x 12`` joint angles.
            base_position: ``batch x 3`` pelvis positions.
            base_rotation: ``batch x 3 x 3`` pelvis rotations.

        Returns:
            ``batch`` swing-sole heights (m).
        """
        return self.sole_positions(joints, base_position, base_rotation)[..., 1, 2]
