"""Simulated users and objectives over generated options and points."""

from __future__ import annotations

import math

import torch
from hypothesis import given
from hypothesis import strategies as st

from prefopt.exceptions import PrefoptError
from prefopt.simulation.objectives import compass_gait_cot, compass_gait_objective
from prefopt.simulation.users import LINKS, SimulatedUser

D = torch.float64


def utility(X):
    return -(X * X).sum(-1)


probability = st.floats(0.0, 1.0)
options = st.fixed_dictionaries(
    {
        "link": st.sampled_from(LINKS),
        "noise": st.floats(1e-6, 1e3),
        "mistake_probability": probability,
        "skip_probability": probability,
        "tie_tolerance": st.none() | st.floats(0.0, 1.0),
        "skip_below": st.none() | st.floats(-10.0, 10.0),
    }
)


@given(options, st.integers(2, 8), st.integers(1, 10), st.integers(0, 2**64 - 1))
def test_answers_are_consistent_records_and_follow_the_seed(bounded, opts, k, p, seed):
    g = torch.Generator().manual_seed(seed % 2**63)
    X = torch.randn(3, k, 2, dtype=D, generator=g)
    first = torch.randint(0, k, (3, p), generator=g)
    pairs = torch.stack([first, (first + torch.randint(1, k, (3, p), generator=g)) % k], -1)
    with bounded():
        user = SimulatedUser(utility, **opts)
        res = user.compare(X, pairs, generator=seed)
        again = user.compare(X, pairs, generator=torch.Generator().manual_seed(seed))
    assert torch.equal(res.comparisons, again.comparisons)
    assert not bool((res.answered & (res.tied | res.skipped)).any())
    assert torch.equal(res.comparisons.sort(-1).values, pairs.sort(-1).values)  # same items
    if opts["link"] == "deterministic" and opts["mistake_probability"] == 0.0:
        u = utility(X)
        won = u.gather(-1, res.comparisons[..., 0]) >= u.gather(-1, res.comparisons[..., 1])
        assert bool(won[res.answered].all())


BAD_OPTIONS = st.sampled_from(
    [
        {"noise": float("nan")},
        {"noise": 0.0},
        {"noise": "0.1"},
        {"mistake_probability": 1.5},
        {"mistake_probability": "0.1"},
        {"skip_probability": float("nan")},
        {"tie_tolerance": -1.0},
        {"tie_tolerance": float("inf")},
        {"skip_below": float("nan")},
        {"link": "cauchy"},
    ]
)


@given(BAD_OPTIONS)
def test_invalid_options_raise_a_prefopt_error_with_a_message(bounded, bad):
    try:
        with bounded():
            SimulatedUser(utility, **bad)
    except PrefoptError as err:
        assert str(err)
    else:
        raise AssertionError(f"{bad}: accepted")


@given(st.floats(0.0, 1.0, allow_subnormal=False) | st.lists(st.floats(-5.0, 5.0), max_size=6))
def test_compass_gait_cot_is_positive_in_its_range_or_refused(bounded, x):
    from prefopt.simulation.objectives import COMPASS_GAIT_STEP_RANGE

    lo, hi = COMPASS_GAIT_STEP_RANGE
    inside = bool(((torch.as_tensor(x, dtype=D) >= lo) & (torch.as_tensor(x, dtype=D) <= hi)).all())
    try:
        with bounded():
            out = compass_gait_cot(x)
    except PrefoptError as err:
        assert not inside and "step_length must be in" in str(err)
        return
    assert inside and torch.isfinite(out).all() and bool((out > 0).all())


@given(
    st.sampled_from([float("nan"), float("inf"), -float("inf"), "0.1", None, True])
    | st.integers(-5, 1)
    | st.floats(1.1, 50.0).filter(lambda v: not v.is_integer())
)
def test_invalid_compass_gait_inputs_raise_a_prefopt_error(bounded, value):
    try:
        with bounded():
            if isinstance(value, float) and math.isfinite(value):
                compass_gait_objective(value)  # type: ignore[arg-type]
            elif isinstance(value, int) and not isinstance(value, bool):
                compass_gait_objective(value)
            else:
                compass_gait_cot(value)  # type: ignore[arg-type]
    except PrefoptError as err:
        assert str(err)
    else:
        raise AssertionError(f"{value!r}: accepted")
