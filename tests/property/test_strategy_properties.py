"""Query strategies over generated models and candidate sets: their queries come from
the candidates and follow the seed; invalid calls raise a PrefoptError; no hang."""

from __future__ import annotations

import warnings

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from prefopt.acquisition import CoSpar, DiscreteEUBO, DuelingPosteriorSampling, RandomQuery
from prefopt.exceptions import PrefoptError
from prefopt.models import BayesianLinearRegressionUtility, PreferenceGP, default_covar_module

D = torch.float64


def _strategy(name, model):
    return {
        "cospar": lambda: CoSpar(model, num_samples=2, buffer_size=1),
        "cospar_n1": lambda: CoSpar(model, num_samples=1, buffer_size=1),
        "dps": lambda: DuelingPosteriorSampling(model),
        "random": lambda: RandomQuery(model),
        "eubo": lambda: DiscreteEUBO(model),
    }[name]()


STRATEGIES = st.sampled_from(["cospar", "cospar_n1", "dps", "random", "eubo"])


@st.composite
def problem(draw):
    n = draw(st.integers(2, 8))
    d = draw(st.integers(1, 3))
    N = draw(st.integers(2, 30))
    m = draw(st.integers(0, 8))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    X = torch.rand(n, d, dtype=D, generator=g)
    first = torch.randint(0, n, (m,), generator=g)
    C = torch.stack([first, (first + torch.randint(1, n, (m,), generator=g)) % n], -1)
    cands = torch.rand(N, d, dtype=D, generator=g)
    linear = draw(st.booleans())
    model = BayesianLinearRegressionUtility(X, C) if linear else PreferenceGP(X, C)
    return model, cands, g


@given(STRATEGIES, problem(), st.integers(0, 2**64 - 1))
def test_queries_come_from_the_candidates_and_follow_the_seed(bounded, name, prob, seed):
    model, cands, _g = prob
    strategy = _strategy(name, model)
    buffer = cands[:1] if name.startswith("cospar") else None  # 1 x d
    with bounded(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q = strategy(cands, buffer=buffer, generator=seed)
        again = strategy(cands, buffer=buffer, generator=torch.Generator().manual_seed(seed))
    assert torch.isfinite(q.points).all()
    assert torch.equal(q.points, again.points)
    if q.candidate_indices is not None:
        assert torch.equal(q.points, cands[q.candidate_indices])
    assert int(q.pairs.min()) >= 0 and int(q.pairs.max()) < q.items.shape[-2]


BAD = [
    "generator_float",
    "generator_string",
    "generator_bool",
    "generator_negative",
    "generator_huge",
    "float_mask",
    "mask_shape",
    "buffer_batch",
    "nan_candidates",
    "candidates_dim",
    "empty_candidates",
    "string_candidates",
    "nan_lengthscale",
]


@pytest.mark.parametrize("kind", BAD)
@settings(max_examples=max(5, settings().max_examples // 5))
@given(name=STRATEGIES, prob=problem())
def test_invalid_calls_raise_a_prefopt_error_with_a_message(bounded, kind, name, prob):
    model, cands, g = prob
    d = cands.shape[-1]
    kwargs: dict = {"generator": 0}
    buffer = cands[:1]  # 1 x d
    if kind == "nan_lengthscale":
        k = default_covar_module(d)
        k.base_kernel.raw_lengthscale.data.fill_(float("nan"))
        X = torch.rand(4, d, dtype=D, generator=g)
        model = PreferenceGP(X, torch.tensor([[0, 1], [2, 3]]), covar_module=k)
        if name == "random":  # draws no sample: nothing to refuse
            kwargs["generator"] = 0.5
    strategy = _strategy(name, model)
    if kind.startswith("generator"):
        kwargs["generator"] = {
            "generator_float": 0.5,
            "generator_string": "0",
            "generator_bool": True,
            "generator_negative": -1,
            "generator_huge": 2**64,
        }[kind]
    elif kind == "float_mask":
        kwargs.update(buffer=buffer, buffer_mask=torch.ones(1))
    elif kind == "mask_shape":
        kwargs.update(buffer=buffer, buffer_mask=torch.ones(2, dtype=torch.bool))
    elif kind == "buffer_batch":
        kwargs.update(buffer=buffer.expand(2, 1, d))
    elif kind == "nan_candidates":
        cands = cands.clone()
        cands[0, 0] = float("nan")
    elif kind == "candidates_dim":
        cands = torch.rand(5, d + 1, dtype=D)
    elif kind == "empty_candidates":
        cands = cands[:0]
    elif kind == "string_candidates":
        cands = "grid"
    try:
        with bounded(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            strategy(cands, **kwargs)
    except PrefoptError as err:
        assert str(err), kind
    else:
        raise AssertionError(f"{name}, {kind}: accepted")
