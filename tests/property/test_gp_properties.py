"""PreferenceGP over generated data: valid data give finite posteriors whose batch
equals the loop; invalid data raise a PrefoptError with a message; nothing hangs."""

from __future__ import annotations

import warnings

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from prefopt.exceptions import PrefoptError
from prefopt.models import PreferenceGP, default_covar_module

D = torch.float64


@st.composite
def preference_data(draw, batch=()):
    """Points (any float64 scale and offset) and comparisons of distinct items."""
    n = draw(st.integers(2, 10))
    d = draw(st.integers(1, 3))
    m = draw(st.integers(0, 12))
    seed = draw(st.integers(0, 2**31 - 1))
    scale = 10.0 ** draw(st.integers(-3, 12))
    offset = draw(st.sampled_from([0.0, 1.0, -1e6, 1e9]))
    g = torch.Generator().manual_seed(seed)
    X = offset + scale * torch.rand(*batch, n, d, dtype=D, generator=g)
    first = torch.randint(0, n, (*batch, m), generator=g)
    second = (first + torch.randint(1, n, (*batch, m), generator=g)) % n
    if draw(st.booleans()) and n >= 4:  # duplicated points
        X[..., -1, :] = X[..., 0, :]
    return X, torch.stack([first, second], -1), g, scale


def _lengthscale(scale: float) -> torch.Tensor:
    return torch.tensor(0.3 * scale, dtype=D)


@given(preference_data(), st.sampled_from([None, "scaled"]))
def test_posterior_is_finite_with_nonnegative_variance(bounded, data, kernel):
    X, C, g, scale = data
    k = default_covar_module(X.shape[-1])
    if kernel == "scaled":  # the lengthscale of the data's scale
        k.base_kernel.lengthscale = _lengthscale(scale)
    Xt = torch.cat([X[:3], X[:2] + scale * torch.rand(2, X.shape[-1], dtype=D, generator=g)])
    with bounded(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        post = PreferenceGP(X, C, covar_module=k).posterior(Xt)
        mean, var = post.mean, post.variance
    assert torch.isfinite(mean).all() and torch.isfinite(var).all()
    assert bool((var >= -1e-9 * k.outputscale).all())


@given(preference_data(batch=(3,)))
def test_a_batched_model_equals_its_members_one_by_one(bounded, data):
    X, C, _g, _scale = data
    Xt = X[..., :4, :]
    with bounded(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # (batched data is never consolidated: the members merge only exact duplicates,
        # so that both paths solve the same problem)
        batched = PreferenceGP(X, C).posterior(Xt)
        loop = [PreferenceGP(X[b], C[b], consolidate_atol=0.0).posterior(Xt[b]) for b in range(3)]
    for b, post in enumerate(loop):
        assert torch.allclose(batched.mean[b], post.mean, rtol=1e-6, atol=1e-8)
        assert torch.allclose(batched.variance[b], post.variance, rtol=1e-6, atol=1e-8)


BAD = [
    "nan_point",
    "inf_point",
    "string_comparisons",
    "float_comparisons",
    "index_out_of_range",
    "self_comparison",
    "batch_mismatch",
    "one_dim_points",
    "nugget_nan",
    "nugget_negative",
    "newton_tol_nan",
    "max_iter_float",
    "kernel_string",
    "kernel_dims",
    "weights_shape",
    "weights_negative",
    "kinds_float",
    "ragged_list",
    "test_points_dim",
    "test_points_nan",
    "nan_lengthscale",
]


@pytest.mark.parametrize("kind", BAD)
@settings(max_examples=max(5, settings().max_examples // 5))
@given(data=preference_data())
def test_invalid_input_raises_a_prefopt_error_with_a_message(bounded, kind, data):
    X, C, _g, _scale = data
    n, d = X.shape[-2:]
    args: list = [X, C]
    kwargs: dict = {}
    Xt = X[:2]
    if kind == "nan_point":
        X = X.clone()
        X[0, 0] = float("nan")
        args[0] = X
    elif kind == "inf_point":
        X = X.clone()
        X[-1, -1] = float("inf")
        args[0] = X
    elif kind == "string_comparisons":
        args[1] = "0,1"
    elif kind == "float_comparisons":
        args[1] = torch.tensor([[0.0, 1.0]], dtype=D)
    elif kind == "index_out_of_range":
        args[1] = torch.tensor([[0, n]])
    elif kind == "self_comparison":
        args[1] = torch.tensor([[1, 1]])
    elif kind == "batch_mismatch":
        args = [X.expand(3, n, d), torch.tensor([[0, 1]]).expand(2, 1, 2)]
    elif kind == "one_dim_points":
        args[0] = X[..., 0, :]
    elif kind == "nugget_nan":
        kwargs["nugget"] = float("nan")
    elif kind == "nugget_negative":
        kwargs["nugget"] = -1.0
    elif kind == "newton_tol_nan":
        kwargs["newton_tol"] = float("nan")
    elif kind == "max_iter_float":
        kwargs["max_newton_iter"] = 1.5
    elif kind == "kernel_string":
        kwargs["covar_module"] = "rbf"
    elif kind == "kernel_dims":
        kwargs["covar_module"] = default_covar_module(d + 1)
    elif kind == "weights_shape":
        kwargs["weights"] = torch.ones(C.shape[0] + 2, dtype=D)
    elif kind == "weights_negative":
        args[1] = torch.tensor([[0, 1]])
        kwargs["weights"] = -torch.ones(1, dtype=D)
    elif kind == "kinds_float":
        args[1] = torch.tensor([[0, 1]])
        kwargs["kinds"] = torch.zeros(1, dtype=D)
    elif kind == "ragged_list":
        args[1] = [[0, 1], [1]]
    elif kind == "test_points_dim":
        Xt = torch.rand(2, d + 1, dtype=D)
    elif kind == "test_points_nan":
        Xt = torch.full((2, d), float("nan"), dtype=D)
    elif kind == "nan_lengthscale":
        args[1] = torch.tensor([[0, 1]])
        k = default_covar_module(d)
        k.base_kernel.raw_lengthscale.data.fill_(float("nan"))
        kwargs["covar_module"] = k
    try:
        with bounded(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _ = PreferenceGP(*args, **kwargs).posterior(Xt).variance
    except PrefoptError as err:
        assert str(err), kind
    else:
        raise AssertionError(f"{kind}: accepted")


@given(preference_data(), st.integers(1, 4), st.integers(0, 3))
def test_conditioning_equals_a_model_of_all_the_data(bounded, data, q, m_new):
    X, C, g, scale = data
    d = X.shape[-1]
    Xn = X.mean(0) + scale * torch.rand(q, d, dtype=D, generator=g)
    if q < 2:
        m_new = 0
    first = torch.randint(0, max(q, 1), (m_new,), generator=g)
    Y = torch.stack([first, (first + 1) % max(q, 2)], -1) if m_new else torch.zeros(0, 2).long()
    with bounded(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = PreferenceGP(X, C)
        model.posterior(X[:1])
        new = model.condition_on_observations(Xn, Y)
        full = PreferenceGP(torch.cat([X, Xn]), torch.cat([C, Y + X.shape[0]]))
        a, b = new.posterior(Xn), full.posterior(Xn)
    assert torch.allclose(a.mean, b.mean, rtol=1e-6, atol=1e-8)
    assert torch.allclose(a.variance, b.variance, rtol=1e-6, atol=1e-8)


CONDITIONING_BAD = ["Y_batch", "Y_floats", "Y_out_of_range", "X_dim", "X_nan", "X_string"]


@pytest.mark.parametrize("kind", CONDITIONING_BAD)
@settings(max_examples=max(5, settings().max_examples // 5))
@given(data=preference_data(batch=(2,)))
def test_invalid_conditioning_raises_a_prefopt_error_with_a_message(bounded, kind, data):
    X, C, _, _ = data
    d = X.shape[-1]
    Xn, Y = X[..., :2, :] + 0.5, torch.tensor([[0, 1]])
    if kind == "Y_batch":
        Y = Y.expand(3, 1, 2)
    elif kind == "Y_floats":
        Y = [[0.0, 1.0]]
    elif kind == "Y_out_of_range":
        Y = torch.tensor([[0, 2]])
    elif kind == "X_dim":
        Xn = torch.rand(2, 2, d + 1, dtype=D)
    elif kind == "X_nan":
        Xn = torch.full((2, 2, d), float("nan"), dtype=D)
    elif kind == "X_string":
        Xn = "x"
    try:
        with bounded(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            PreferenceGP(X, C).condition_on_observations(Xn, Y)
    except PrefoptError as err:
        assert str(err), kind
    else:
        raise AssertionError(f"{kind}: accepted")
