from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from prefopt.robots.device import DEVICE_LIMITS, available_torque
from prefopt.robots.model import JOINT_SUFFIXES, ExoskeletonModel


def test_torque_speed_line() -> None:
    peak, speed = np.array([200.0, 250.0]), np.array([4.0, 4.0])
    v = np.array([[0.0, 0.0], [2.0, -1.0], [4.0, -5.0]])
    np.testing.assert_allclose(
        available_torque(v, peak, speed), [[200, 250], [100, 187.5], [0, 0]]
    )


def test_model_carries_the_device_limits(exo: ExoskeletonModel) -> None:
    assert set(DEVICE_LIMITS) == set(JOINT_SUFFIXES)
    for i, name in enumerate(exo.joint_names):
        lo, hi, speed, torque = DEVICE_LIMITS[name.split("_", 1)[1]]
        assert exo.effort_limits[i] == torque
        assert exo.velocity_limits[i] == speed
        assert exo.upper_limits[i] - exo.lower_limits[i] == pytest.approx(hi - lo)
