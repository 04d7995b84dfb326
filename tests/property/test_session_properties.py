"""Session answers and study configs over generated values: what a web form or a
script sends is either taken (as canonical data) or refused with a PrefoptError
that has a message, never a raw exception or a hang."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from prefopt.exceptions import PrefoptError
from prefopt.session.answers import normalize_answer
from prefopt.session.config import ANSWER_KINDS, SessionConfig

ANSWER_KEYS = ("kind", "winner", "parameter", "direction", "size", "value", "item", "reason")
JSON_VALUE = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**63)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.sampled_from([*ANSWER_KINDS, "up", "down", "little", "lot", "x1"])
    | st.lists(st.integers(0, 3), max_size=3)
)
VALID_ANSWERS = [
    {"kind": "preference", "winner": 1},
    {"kind": "tie"},
    {"kind": "skip", "reason": "tired"},
    {"kind": "invalid"},
    {"kind": "continue"},
    {"kind": "coactive", "parameter": "x1", "direction": "up", "size": "little"},
    {"kind": "coactive", "parameter": "x1", "value": 0.5, "item": 0},
]


@st.composite
def answers(draw: st.DrawFn) -> object:
    """A valid answer, one with a key set to any JSON value, or any JSON value."""
    choice = draw(st.integers(0, 3))
    if choice == 3:
        return draw(JSON_VALUE | st.dictionaries(st.sampled_from(ANSWER_KEYS), JSON_VALUE))
    answer = dict(draw(st.sampled_from(VALID_ANSWERS)))
    if choice:
        answer[draw(st.sampled_from(ANSWER_KEYS))] = draw(JSON_VALUE)
    return answer


ANSWERS = answers()


@given(ANSWERS)
def test_an_answer_is_canonical_json_or_refused(bounded, answer):
    try:
        with bounded():
            out = normalize_answer(answer)
    except PrefoptError as err:
        assert str(err)
        return
    assert out["kind"] in ANSWER_KINDS
    assert json.loads(json.dumps(out, allow_nan=False)) == out  # no NaN, no objects
    if out["kind"] == "preference":
        assert out["winner"] in (0, 1) and not isinstance(out["winner"], bool)


def test_an_integer_coactive_value_beyond_float_range_is_refused():
    with pytest.raises(PrefoptError, match="value"):
        normalize_answer({"kind": "coactive", "parameter": "x1", "value": 10**400})


TOML = """
name = "generated"
seed = {seed}
[strategy]
kind = "{strategy}"
n = {n}
b = {b}
[model]
preset = "cospar-2d"
lengthscale = {lengthscale}
[[parameters]]
name = "x1"
lower = {lower}
upper = {upper}
step = {step}
"""

@given(
    st.integers(0, 2**63 - 1),
    st.sampled_from(["cospar", "linecospar"]),
    st.sampled_from([(1, 1), (2, 0), (1, 1), (2, 0), (1, 0), (3, 1)]),
    st.floats(-1.0, 1e3),
    st.floats(-100.0, 100.0) | st.floats(-1e300, 1e300),
    st.floats(1e-3, 10.0) | st.sampled_from([-1.0, 0.0, 1e-300, 1e300]),
    st.floats(1e-3, 1.0) | st.sampled_from([-0.1, 0.0, 1.0, 2.0, 1e-9]),
)
def test_a_config_is_consistent_or_refused(bounded, seed, strategy, nb, ls, lower, width, share):
    """A parameter ``[lower, lower + width]`` in steps of ``share * width``."""
    upper, step = lower + width, share * width
    text = TOML.format(
        seed=seed,
        strategy=strategy,
        n=nb[0],
        b=nb[1],
        lengthscale=repr(float(ls)),
        lower=repr(float(lower)),
        upper=repr(float(upper)),
        step=repr(float(step)),
    )
    try:
        with bounded():
            config = SessionConfig.from_toml(text)
            again = SessionConfig.from_dict(json.loads(config.to_json()))
    except PrefoptError as err:
        assert str(err)
        return
    (p,) = config.parameters
    assert p.lower < p.upper and 0 < p.step <= p.upper - p.lower and p.grid_size >= 2
    assert (config.num_samples, config.buffer_size) in ((1, 1), (2, 0))
    assert config.lengthscale is not None and math.isfinite(config.lengthscale)
    assert again == config  # the stored form reads back to the same config


def test_a_string_hyperparameter_in_a_config_is_refused():
    text = TOML.format(
        seed=0, strategy="cospar", n=1, b=1, lengthscale='"0.2"', lower=0.0, upper=1.0, step=0.25
    )
    with pytest.raises(PrefoptError, match="lengthscale"):
        SessionConfig.from_toml(text)


def test_a_parameter_range_beyond_float_range_is_refused():
    text = TOML.format(
        seed=0,
        strategy="cospar",
        n=1,
        b=1,
        lengthscale=0.2,
        lower=-1e308,
        upper=1e308,
        step=1e308,
    )
    with pytest.raises(PrefoptError, match="x1"):
        SessionConfig.from_toml(text)
