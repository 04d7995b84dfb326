"""The exoskeleton's specification and gait parameters over generated values:
valid ones are kept finite, anything else raises a PrefoptError with a message."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from prefopt.exceptions import PrefoptError

pytest.importorskip("pinocchio")

from prefopt.robots import ExoskeletonSpec, GaitParameters

pytestmark = pytest.mark.robots

ANY_VALUE = (
    st.floats(allow_nan=True, allow_infinity=True)
    | st.integers(-(10**20), 10**20)
    | st.sampled_from(["1.75", None, True, [1.0], object()])
)


@given(st.sampled_from(["height", "body_mass", "device_mass", "foot_width"]), ANY_VALUE)
def test_a_specification_is_finite_and_positive_or_refused(bounded, key, value):
    try:
        with bounded():
            spec = ExoskeletonSpec(**{key: value})
    except PrefoptError as err:
        assert str(err)
        return
    kept = getattr(spec, key)
    assert math.isfinite(kept) and kept > 0


@given(st.integers(0, 5), ANY_VALUE)
def test_gait_parameters_are_within_bounds_or_refused(bounded, index, value):
    from prefopt.robots.gait_parameters import GAIT_BOUNDS

    values = [0.1297, 1.0165, 0.28, 0.07, 7.0, 12.0]
    values[index] = value
    try:
        with bounded():
            params = GaitParameters(*values)
    except PrefoptError as err:
        assert str(err)
        return
    x = params.to_tensor()
    assert bool(((x >= GAIT_BOUNDS[0]) & (x <= GAIT_BOUNDS[1])).all())


@given(
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4),
    st.sampled_from([0.0, 0.01, 0.05, 0.5]),
    st.floats(0.01, 8.0),
)
def test_a_compass_gait_step_is_finite_and_physical_or_a_fall(bounded, offset, scale, max_time):
    """Post-impact states around the passive gait's fixed point."""
    import numpy as np

    from prefopt.exceptions import ModelFittingError
    from prefopt.robots import CompassGait

    walker = CompassGait()
    x_plus = np.array([-0.2475, 0.3525, 1.1394, 0.4622]) + scale * np.array(offset)
    try:
        with bounded():
            step = walker.step(x_plus, max_time=max_time)
    except ModelFittingError as err:  # fell or stalled: a typed error with a message
        assert str(err)
        return
    assert 0.0 < step.duration <= max_time
    assert np.isfinite(step.x_next).all() and np.isfinite(step.x_minus).all()
    assert 0.0 <= step.step_length <= 2 * walker.leg_length  # a chord of two legs
    assert step.hip_work >= 0.0  # an absolute work
    # the swing foot is on the slope at heel strike
    assert abs(step.x_minus[0] + step.x_minus[1] - 2 * walker.slope) < 1e-6


@pytest.mark.parametrize("x_plus", [[float("nan")] * 4, [0.1, -0.1, -0.5], "0.1"])
def test_a_compass_gait_step_refuses_a_bad_state(bounded, x_plus):
    from prefopt.robots import CompassGait

    with bounded(), pytest.raises(PrefoptError, match="state"):
        CompassGait().step(x_plus)


@pytest.mark.timeout(60)  # (a second guard beside the time limit)
def test_a_compass_gait_step_refuses_a_nan_max_time(bounded):
    from prefopt.robots import CompassGait

    with bounded(2.0), pytest.raises(PrefoptError, match="max_time"):
        CompassGait().step([-0.2475, 0.3525, 1.1394, 0.4622], max_time=float("nan"))
