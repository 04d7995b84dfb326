"""Linear utilities over generated data: finite posteriors, batch = loop, and a
PrefoptError with a message for invalid data; nothing hangs."""

from __future__ import annotations

import warnings

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from prefopt.exceptions import PrefoptError
from prefopt.models import (
    BayesianLinearRegressionUtility,
    BayesianLogisticUtility,
    GPRegressionCreditUtility,
    LogisticLikelihood,
    ProbitLikelihood,
)

D = torch.float64
CLASSES = st.sampled_from(
    [BayesianLinearRegressionUtility, BayesianLogisticUtility, GPRegressionCreditUtility]
)


@st.composite
def linear_data(draw, batch=()):
    n = draw(st.integers(0, 10))
    d = draw(st.integers(1, 4))
    m = draw(st.integers(0, 30)) if n >= 2 else 0
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    scale = 10.0 ** draw(st.integers(-4, 4))
    X = scale * torch.randn(*batch, n, d, dtype=D, generator=g)
    if m:
        first = torch.randint(0, n, (*batch, m), generator=g)
        second = (first + torch.randint(1, n, (*batch, m), generator=g)) % n
        if draw(st.booleans()):  # one pair repeated (and reversed) many times
            first, second = torch.zeros_like(first), torch.ones_like(second)
            if draw(st.booleans()):
                first[..., ::2], second[..., ::2] = 1, 0
        C = torch.stack([first, second], -1)
    else:
        C = torch.zeros(*batch, 0, 2, dtype=torch.long)
    return X, C, g


def _kwargs(cls, noise):
    if cls is BayesianLogisticUtility:
        like = LogisticLikelihood if noise[0] == "logistic" else ProbitLikelihood
        return {"likelihood": like(noise=noise[1])}
    return {}


NOISE = st.tuples(st.sampled_from(["logistic", "probit"]), st.sampled_from([1e-3, 0.1, 1.0, 10.0]))


@given(CLASSES, linear_data(), NOISE)
def test_posterior_is_finite_with_nonnegative_variance(bounded, cls, data, noise):
    X, C, g = data
    Xt = torch.randn(5, X.shape[-1], dtype=D, generator=g)
    with bounded(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        post = cls(X, C, **_kwargs(cls, noise)).posterior(Xt)
        mean, var = post.mean, post.variance
    assert torch.isfinite(mean).all() and torch.isfinite(var).all()
    assert bool((var >= 0).all())


@given(CLASSES, linear_data(batch=(2,)))
def test_a_batched_model_equals_its_members_one_by_one(bounded, cls, data):
    X, C, g = data
    Xt = torch.randn(2, 3, X.shape[-1], dtype=D, generator=g)
    with bounded(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batched = cls(X, C).posterior(Xt)
        loop = [cls(X[b], C[b]).posterior(Xt[b]) for b in range(2)]
    for b, post in enumerate(loop):
        assert torch.allclose(batched.mean[b], post.mean, rtol=1e-6, atol=1e-8)
        assert torch.allclose(batched.variance[b], post.variance, rtol=1e-6, atol=1e-8)


BAD = ["nan", "string", "floats", "out_of_range", "self", "weights", "noise", "test_dim", "ragged"]


@pytest.mark.parametrize("kind", BAD)
@settings(max_examples=max(5, settings().max_examples // 5))
@given(cls=CLASSES, data=linear_data())
def test_invalid_input_raises_a_prefopt_error_with_a_message(bounded, kind, cls, data):
    X, _C, g = data
    X = torch.cat([X, torch.randn(2, X.shape[-1], dtype=D, generator=g)])  # n >= 2
    n, d = X.shape
    args: list = [X, torch.tensor([[0, 1]])]
    kwargs: dict = {}
    Xt = X[:2]
    if kind == "nan":
        args[0] = X.clone().index_fill_(0, torch.tensor([0]), float("nan"))
    elif kind == "string":
        args[1] = "[[0, 1]]"
    elif kind == "floats":
        args[1] = [[0.0, 1.0]]
    elif kind == "out_of_range":
        args[1] = torch.tensor([[0, n]])
    elif kind == "self":
        args[1] = torch.tensor([[1, 1]])
    elif kind == "weights":
        args.append(torch.tensor([float("nan")], dtype=D))
    elif kind == "noise":
        kwargs = {
            BayesianLinearRegressionUtility: {"noise_std": float("nan")},
            BayesianLogisticUtility: {"tol": float("nan")},
            GPRegressionCreditUtility: {"noise_var": "1e-5"},
        }[cls]
    elif kind == "test_dim":
        Xt = torch.randn(2, d + 1, dtype=D)
    elif kind == "ragged":
        args[1] = [[0, 1], [1]]
    try:
        with bounded(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _ = cls(*args, **kwargs).posterior(Xt).variance
    except PrefoptError as err:
        assert str(err), kind
    else:
        raise AssertionError(f"{kind}: accepted")
