"""The validators' fast paths against the plain torch computation of the same check."""

from __future__ import annotations

import itertools

import pytest
import torch

import prefopt.memory as memory
from prefopt.exceptions import InputDataError
from prefopt.validation import (
    all_finite,
    broadcast_batch,
    check_finite_parameters,
    check_kernel_dims,
    check_sample_memory,
)

D = torch.float64
SIZES = (0, 1, 2, 3)
SHAPES = [()] + [s for k in (1, 2, 3) for s in itertools.product(SIZES, repeat=k)]


def _torch_broadcast(*shapes):
    try:
        return torch.broadcast_shapes(*shapes)
    except RuntimeError:
        return None


def _ours(**shapes):
    try:
        return broadcast_batch(**shapes)
    except InputDataError:
        return None


@pytest.mark.parametrize("third", [None, (), (1,), (2, 1), torch.Size([3, 1, 1])])
def test_broadcast_batch_equals_torch_broadcast_shapes(third):
    for a, b in itertools.product(SHAPES, repeat=2):
        shapes = {"a": a, "b": torch.Size(b)}
        if third is not None:
            shapes["c"] = third
        ref, got = _torch_broadcast(*shapes.values()), _ours(**shapes)
        assert got == ref, shapes
        assert got is None or type(got) is torch.Size


def test_broadcast_batch_leaves_other_sizes_to_torch():
    assert broadcast_batch() == torch.Size([])
    assert broadcast_batch(a=(2,), b=1) == torch.broadcast_shapes((2,), 1) == (2,)
    with pytest.raises(InputDataError, match=r"a \(2,\), b 3"):
        broadcast_batch(a=(2,), b=3)
    with pytest.raises(InputDataError, match=r"a \(2,\), b \(3,\)"):
        broadcast_batch(a=(2,), b=torch.Size([3]))


def _cases():
    nan, inf = float("nan"), float("inf")
    yield torch.zeros(0, dtype=D)
    yield torch.rand(900, 2, dtype=D)
    yield torch.tensor([1e308, 1e308], dtype=D)  # finite entries, the sum overflows
    yield torch.tensor([-1e308, -1e308, 5.0], dtype=D)
    yield torch.tensor([6e4, 6e4], dtype=torch.float16)  # half precision overflow
    yield torch.tensor([3e38, 3e38], dtype=torch.float32)
    for bad in (nan, inf, -inf):
        for dtype in (D, torch.float32, torch.float16, torch.bfloat16):
            t = torch.rand(5, 3).to(dtype)
            t[2, 1] = bad
            yield t
    t = torch.tensor([inf, -inf], dtype=D)  # the sum is NaN
    yield t
    yield torch.arange(6).view(2, 3)  # integers are finite
    yield torch.tensor([True, False])
    yield torch.nn.Parameter(torch.tensor([[0.3, nan]], dtype=D))
    yield torch.nn.Parameter(torch.tensor([0.3, 2.0], dtype=D))


def test_all_finite_equals_isfinite_all():
    for t in _cases():
        assert all_finite(t) == bool(torch.isfinite(t).all()), t


def test_parameters_made_nan_in_place_are_still_refused():
    module = torch.nn.Linear(2, 1).double()
    check_finite_parameters(module)
    module.weight.data[0, 1] = float("nan")  # (does not bump the version counter)
    with pytest.raises(InputDataError, match="parameter weight"):
        check_finite_parameters(module)
    module.weight.data[0, 1] = 1e308
    module.weight.data[0, 0] = 1e308  # finite, only their sum overflows
    check_finite_parameters(module)


def test_memory_readings_are_reused_only_for_small_requests_and_grants_add_up(monkeypatch):
    reads: list[int] = []
    have = {"bytes": 24 * 1000 * 100}

    def reading() -> int:
        reads.append(have["bytes"])
        return have["bytes"]

    monkeypatch.setattr(memory, "available_memory", reading)
    check_sample_memory(10, 1000)  # read: 100 samples' worth
    check_sample_memory(10, 1000)  # reused, then 90 left of the reading
    check_sample_memory(10, 1000)  # reused (8 x 10 <= 90), then 80 left
    assert len(reads) == 1
    check_sample_memory(10, 1000)  # 8 x 10 <= 80: reused, 70 left
    check_sample_memory(10, 1000)  # 8 x 10 > 70: the grants used the budget, read
    assert len(reads) == 2
    check_sample_memory(51, 1000)  # more than an eighth of the reading: read again
    assert len(reads) == 3
    have["bytes"] = 24 * 1000 * 40  # the memory shrank: a request near the reading sees so
    with pytest.raises(InputDataError, match="at most 40 samples"):
        check_sample_memory(51, 1000)
    assert len(reads) == 4
    monkeypatch.setattr(memory, "available_memory", lambda: 24 * 1000 * 5)
    with pytest.raises(InputDataError, match="at most 5 samples"):  # a new source: read
        check_sample_memory(6, 1000)


@pytest.mark.parametrize("shape", [(), (1, 1), (2, 3, 1), (100,), (10, 10)])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), None])
def test_finite_parameter_check_equals_a_check_per_parameter(shape, bad):
    outer = torch.nn.Sequential(torch.nn.Linear(2, 2).double(), torch.nn.Sequential())
    value = torch.full(shape, 0.5, dtype=D)
    if bad is not None:
        value.view(-1)[-1] = bad
    outer[1].register_parameter("deep", torch.nn.Parameter(value))
    outer.register_module("missing", None)
    refused = not all(bool(torch.isfinite(p).all()) for p in outer.parameters())
    if refused:
        with pytest.raises(InputDataError, match=r"parameter 1\.deep"):
            check_finite_parameters(outer)
    else:
        check_finite_parameters(outer)


@pytest.mark.parametrize("dtype", [D, torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), -1e-300, 0.0, 2.0])
def test_weight_check_equals_isfinite_and_sign(dtype, bad):
    from prefopt.data import check_weights_and_kinds

    w = torch.ones(2, 7, dtype=dtype)
    w[1, 3] = bad
    kinds = torch.zeros(2, 7, dtype=torch.long)
    refused = not bool(torch.isfinite(w).all()) or bool((w < 0).any())
    if refused:
        with pytest.raises(InputDataError, match="finite and non-negative"):
            check_weights_and_kinds(w, kinds, w.shape)
    else:
        check_weights_and_kinds(w, kinds, w.shape)
    kinds[0, 2] = -1
    with pytest.raises(InputDataError, match=r"got \[-1, 0\]"):
        check_weights_and_kinds(torch.ones(2, 7, dtype=D), kinds, w.shape)


def test_kernel_dims_name_the_first_bad_kernel_in_module_order():
    from gpytorch.kernels import AdditiveKernel, MaternKernel, RBFKernel, ScaleKernel

    from prefopt.validation import check_kernel_dims

    kernel = AdditiveKernel(ScaleKernel(MaternKernel(ard_num_dims=5)), RBFKernel(ard_num_dims=4))
    first = next(m for m in kernel.modules() if getattr(m, "ard_num_dims", None) not in (None, 3))
    with pytest.raises(InputDataError, match=f"{type(first).__name__} has ard_num_dims=5"):
        check_kernel_dims(kernel, 3)
    check_kernel_dims(AdditiveKernel(RBFKernel(ard_num_dims=3), RBFKernel()), 3)


def test_module_walks_visit_shared_and_cyclic_modules_once():
    from gpytorch.kernels import RBFKernel, ScaleKernel

    kernel = ScaleKernel(RBFKernel(ard_num_dims=2))
    kernel.base_kernel.add_module("back", kernel)  # a cycle: modules() visits once
    check_kernel_dims(kernel, 2)
    check_finite_parameters(kernel)
    with pytest.raises(InputDataError, match="ard_num_dims=2"):
        check_kernel_dims(kernel, 3)
