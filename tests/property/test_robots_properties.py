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
