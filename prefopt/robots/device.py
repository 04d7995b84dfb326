r"""Device limits of the exoskeleton's actuators and their torque-speed envelope.

**Torques.** The sagittal peak torques are those of the hip-knee-ankle
exoskeleton of Bryan, Franks, Klein, Peuchen & Collins, "A hip-knee-ankle
exoskeleton emulator for studying gait assistance", *Int J Robot Res* (2020),
doi:10.1177/0278364920961452: 200 N m in hip flexion/extension and in ankle
plantarflexion, 250 N m in knee extension (140 N m in knee flexion; the model's
limits are symmetric, so the knee takes the extension value it needs in
stance). That device does not actuate hip ab/adduction, hip rotation or ankle
inversion; for those joints the values below are assumptions of this model
(hip roll as the knee, 250 N m, since it carries the body in single support;
hip yaw and ankle roll as the cited ankle, 200 N m).

**Speeds and ranges** are assumptions of this model: 4 rad/s no-load speed at
every joint (well above the joint speeds of slow exoskeleton walking) and
ranges that contain the human walking range of motion. The infeasible part of
the study box comes mostly from this assumed speed through the torque-speed
line below, not from the cited peak torques alone (which few of its gaits
exceed); the README's "Exoskeleton gait physics" section gives how the
infeasible share moves with the no-load speed.

**Torque-speed envelope.** Each joint is driven through a gearbox by a motor
whose available torque falls linearly from the peak (stall) torque at rest to
zero at the no-load speed, the DC-motor line,

.. math:: \tau_{avail}(\dot q) = \tau_{peak}\,(1 - |\dot q| / \dot q_{max}),

so a joint that is both loaded and fast (the stance knee late in a long,
quick step) runs out of torque before it reaches either limit alone.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DEVICE_LIMITS", "available_torque"]

#: ``(lower rad, upper rad, no-load speed rad/s, peak torque N m)`` per joint kind.
DEVICE_LIMITS: dict[str, tuple[float, float, float, float]] = {
    "hip_yaw": (-0.6, 0.6, 4.0, 200.0),
    "hip_roll": (-0.5, 0.5, 4.0, 250.0),
    "hip_pitch": (-2.0, 0.5, 4.0, 200.0),
    "knee": (0.0, 2.2, 4.0, 250.0),
    "ankle_pitch": (-0.7, 0.5, 4.0, 200.0),
    "ankle_roll": (-0.4, 0.4, 4.0, 200.0),
}


def available_torque(
    velocity: np.ndarray, peak_torque: np.ndarray, max_speed: np.ndarray
) -> np.ndarray:
    """Torque available at joint speed ``velocity`` on the DC-motor line.

    Args:
        velocity: ``... x n`` joint velocities (rad/s).
        peak_torque: ``n`` peak (stall) torques (N m).
        max_speed: ``n`` no-load speeds (rad/s).

    Returns:
        ``... x n`` available torques (N m), zero at and beyond the no-load speed.
    """
    return peak_torque * np.clip(1.0 - np.abs(velocity) / max_speed, 0.0, 1.0)
