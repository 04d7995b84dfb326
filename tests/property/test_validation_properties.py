"""The shared validators over arbitrary Python values: each returns what it
documents or raises an InputDataError with a message, never another error."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given
from hypothesis import strategies as st

from prefopt.exceptions import InputDataError
from prefopt.validation import (
    as_generator,
    as_index_tensor,
    check_count,
    check_number,
    validate_points,
)

SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=5)
    | st.complex_numbers(max_magnitude=10)
)
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4), max_leaves=12)


def _valid_or_input_error(fn, value):
    try:
        return True, fn(value)
    except InputDataError as err:
        assert str(err)
        return False, None


@given(VALUES)
def test_generators_are_generators_or_refused(bounded, value):
    with bounded():
        ok, out = _valid_or_input_error(as_generator, value)
    if ok:
        assert out is None or isinstance(out, torch.Generator)


@given(VALUES)
def test_numbers_are_finite_floats_or_refused(bounded, value):
    with bounded():
        ok, out = _valid_or_input_error(lambda v: check_number(v, "x", low=0.0), value)
    if ok:
        assert isinstance(out, float) and np.isfinite(out) and out >= 0.0


@given(VALUES)
def test_counts_are_ints_or_refused(bounded, value):
    with bounded():
        ok, out = _valid_or_input_error(lambda v: check_count(v, "n"), value)
    if ok:
        assert type(out) is int and out >= 1


@given(VALUES)
def test_points_are_finite_float_tensors_or_refused(bounded, value):
    with bounded():
        ok, out = _valid_or_input_error(lambda v: validate_points(v, "X", min_points=0), value)
    if ok:
        assert out.is_floating_point() and out.dim() >= 2 and torch.isfinite(out).all()


@given(VALUES)
def test_indices_are_long_tensors_or_refused(bounded, value):
    with bounded():
        ok, out = _valid_or_input_error(lambda v: as_index_tensor(v, "comparisons"), value)
    if ok:
        assert out.dtype == torch.long
