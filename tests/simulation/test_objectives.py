from __future__ import annotations

from importlib import resources

import numpy as np
import pytest
import torch
from botorch.test_functions.synthetic import Branin

from prefopt.exceptions import InputDataError, InputDataWarning, UnsupportedError
from prefopt.simulation import (
    COSPAR_2D_VARIANTS,
    EXO_LOWER,
    EXO_UPPER,
    BoTorchObjective,
    GridObjective,
    SeparablePolynomialObjective,
    compass_gait_cot,
    compass_gait_objective,
    cospar_2d_grid,
    grid_gradient,
    hartmann,
    load_cospar_2d_objectives,
    load_cospar_2d_reference_results,
    sample_cospar_2d_functions,
    sample_exo_polynomials,
)


def _raw(name: str) -> dict[str, np.ndarray]:
    path = resources.files("prefopt.simulation") / "data" / name
    with resources.as_file(path) as p, np.load(p) as data:
        return {k: np.array(data[k]) for k in data.files}


@pytest.fixture(scope="module")
def cospar():
    return load_cospar_2d_objectives()


def test_package_data_small_and_licensed():
    base = resources.files("prefopt.simulation") / "data"
    for name in ("cospar_2d_objectives.npz", "cospar_2d_reference_results.npz"):
        with resources.as_file(base / name) as p:
            assert p.stat().st_size < 2 * 1024 * 1024
    assert "MIT" in (base / "LICENSE-CoSpar.txt").read_text()


def test_cospar_reference_indexing(cospar):
    raw = _raw("cospar_2d_objectives.npz")
    sample, gradient, points = raw["sample"], raw["gradient"], raw["points_to_sample"]
    assert cospar.values.shape == (100, 900)
    assert cospar.gradients.shape == (100, 2, 900)
    assert cospar.points.shape == (900, 2)
    x = np.linspace(0, 1, 30)
    for r, i, j in [(0, 0, 0), (3, 4, 17), (99, 29, 2), (50, 13, 29)]:
        k = 30 * i + j
        assert np.array_equal(points[k], [x[i], x[j]])
        assert cospar.values[r, k].item() == sample[r, i, j] == sample[r].flatten()[k]
        for d in range(2):
            assert cospar.gradients[r, d, k].item() == gradient[r, d, i, j]
    assert torch.allclose(cospar_2d_grid(), cospar.points, atol=1e-15, rtol=0)
    # evaluating at the grid points returns the tabulated values, per function
    X = cospar.points.expand(100, 900, 2)
    assert torch.equal(cospar(X), cospar.values)


def test_cospar_gradient_recomputed_bit_for_bit(cospar):
    again = grid_gradient(cospar.values, (30, 30), 1.0 / 29)
    assert torch.equal(again, cospar.gradients)
    raw = _raw("cospar_2d_objectives.npz")
    numpy_path = np.stack(np.gradient(raw["sample"], 1 / 29, 1 / 29, axis=(1, 2)), 1)
    assert np.array_equal(numpy_path.reshape(100, 2, -1), again.numpy())


def test_reference_results_index_the_shipped_functions(cospar):
    results = load_cospar_2d_reference_results()
    assert tuple(results) == COSPAR_2D_VARIANTS
    for v in COSPAR_2D_VARIANTS:
        res = results[v]
        assert res.shape == (100, 150)
        # every executed value of run r is one of function r's grid values
        hit = (res.unsqueeze(-1) == cospar.values.unsqueeze(1)).any(-1)
        assert hit.all()
        norm = cospar.normalize(res)
        assert norm.min() >= 0 and norm.max() <= 1
    assert torch.allclose(
        cospar.normalize(cospar.values).amax(-1), torch.ones(100, dtype=torch.float64)
    )
    assert cospar.normalize(cospar.values).amin(-1).abs().max() == 0


def test_grid_objective_subset_and_optimum(cospar):
    sub = cospar[torch.tensor([2, 5])]
    assert torch.equal(sub.values, cospar.values[[2, 5]])
    opt = cospar.optimal_value
    assert torch.equal(opt, cospar.values.amax(-1))
    idx = cospar.optimizer_index.unsqueeze(-1)  # 100 x 1
    assert torch.equal(cospar.values_at(idx).squeeze(-1), opt)


def test_sample_cospar_2d_functions_seeded_and_distributed():
    a = sample_cospar_2d_functions(3, generator=torch.Generator().manual_seed(1))
    b = sample_cospar_2d_functions(3, generator=torch.Generator().manual_seed(1))
    c = sample_cospar_2d_functions(3, generator=torch.Generator().manual_seed(2))
    assert torch.equal(a.values, b.values) and not torch.equal(a.values, c.values)
    assert a.gradients is not None and a.gradients.shape == (3, 2, 900)
    ref = np.stack(
        np.gradient(a.values.reshape(3, 30, 30).numpy(), 1 / 29, 1 / 29, axis=(1, 2)), 1
    )
    assert np.array_equal(ref.reshape(3, 2, -1), a.gradients.numpy())
    many = sample_cospar_2d_functions(400, generator=torch.Generator().manual_seed(0))
    v = many.values
    assert abs(v.mean().item() - 0.5) < 0.05
    assert abs(v.var(0).mean().item() - 0.1) < 0.015
    # neighbouring grid points along y: correlation exp(-0.5 (1/29/0.15)^2)
    k = torch.arange(899)[torch.arange(899) % 30 != 29]
    corr = ((v[:, k] - 0.5) * (v[:, k + 1] - 0.5)).mean() / 0.1
    assert abs(corr.item() - np.exp(-0.5 * (1 / 29 / 0.15) ** 2)) < 0.03


def _hartmann_by_hand(X: torch.Tensor, dim: int) -> torch.Tensor:
    alpha = torch.tensor([1.0, 1.2, 3.0, 3.2], dtype=torch.float64)
    if dim == 3:
        A = [[3, 10, 30], [0.1, 10, 35], [3, 10, 30], [0.1, 10, 35]]
        P = [
            [3689, 1170, 2673],
            [4699, 4387, 7470],
            [1091, 8732, 5547],
            [381, 5743, 8828],
        ]
    else:
        A = [
            [10, 3, 17, 3.5, 1.7, 8],
            [0.05, 10, 17, 0.1, 8, 14],
            [3, 3.5, 1.7, 10, 17, 8],
            [17, 8, 0.05, 10, 0.1, 14],
        ]
        P = [
            [1312, 1696, 5569, 124, 8283, 5886],
            [2329, 4135, 8307, 3736, 1004, 9991],
            [2348, 1451, 3522, 2883, 3047, 6650],
            [4047, 8828, 8732, 5743, 1091, 381],
        ]
    At = torch.tensor(A, dtype=torch.float64)
    Pt = 1e-4 * torch.tensor(P, dtype=torch.float64)
    inner = (At * (X.unsqueeze(-2) - Pt) ** 2).sum(-1)
    return (alpha * torch.exp(-inner)).sum(-1)


@pytest.mark.parametrize(("dim", "best"), [(3, 3.86278), (6, 3.32237)])
def test_hartmann_maxima_and_formula(dim, best):
    h = hartmann(dim)
    assert h.dim == dim and h.optimal_value == best
    assert abs(h(h.optimizer).item() - best) < 1e-4
    X = torch.rand(
        64, dim, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    # the float64 tables (BoTorch's are float32: 1.2 is 1.2000000477 there)
    assert torch.allclose(h(X), _hartmann_by_hand(X, dim), rtol=0.0, atol=1e-13)
    with pytest.raises(InputDataError, match="outside"):
        h(torch.full((1, dim), 1.1, dtype=torch.float64))
    assert (h(X) < best).all()
    assert abs(h.normalize(h(h.optimizer)).item() - 1) < 1e-4
    assert torch.equal(
        h.bounds, torch.tensor([[0.0] * dim, [1.0] * dim], dtype=torch.float64)
    )


def test_botorch_wrapper_negates():
    obj = BoTorchObjective(Branin())
    X = torch.rand(
        8, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    X = obj.bounds[0] + (obj.bounds[1] - obj.bounds[0]) * X
    assert torch.allclose(obj(X), -Branin().evaluate_true(X))
    assert abs(obj.optimal_value + 0.397887) < 1e-6
    assert abs(obj(obj.optimizer).item() - obj.optimal_value) < 1e-5
    # the function's own negate flag does not change the utility
    assert torch.allclose(BoTorchObjective(Branin(negate=True))(X), obj(X))
    with pytest.raises(UnsupportedError):
        obj.normalize(obj(X))
    with pytest.raises(InputDataError):
        BoTorchObjective(lambda x: x)  # type: ignore[arg-type]


def test_botorch_wrapper_keeps_maximization_problems():
    from botorch.test_functions.synthetic import Cosine8

    obj = BoTorchObjective(Cosine8())  # a maximization problem by default: max 0.8 at 0
    assert obj.optimal_value == pytest.approx(0.8)
    zero = torch.zeros(1, 8, dtype=torch.float64)
    assert obj(zero).item() == pytest.approx(0.8)
    X = torch.rand(16, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) - 0.5
    assert (obj(X) <= 0.8).all()


def test_compass_gait_grid_optimum():
    cg = compass_gait_objective()
    assert cg.points.shape == (24, 1)
    assert int(cg.optimizer_index) == 12
    assert abs(cg.points[12, 0].item() - 0.1322) < 1e-4
    assert abs(-cg.optimal_value - 0.01953) < 5e-6
    x = np.linspace(0.08, 0.18, 24)
    coef = [-660.1898, 556.5202, -186.4672, 34.1877, -3.4090, 0.1602]
    assert np.allclose(
        compass_gait_cot(torch.tensor(x)).numpy(), np.polyval(coef, x), atol=1e-14
    )
    # §4 table spot checks
    assert abs(-cg.values[0].item() - 0.03144) < 1e-5
    assert abs(-cg.values[23].item() - 0.02625) < 1e-5
    assert torch.equal(cg(cg.points), cg.values)
    assert cg.normalize(cg.values).max() == 1


def test_exo_polynomials_exact_extrema():
    gen = torch.Generator().manual_seed(3)
    poly = sample_exo_polynomials(20, generator=gen)
    assert poly.batch_shape == (20,) and poly.dim == 6
    lb = torch.tensor(EXO_LOWER, dtype=torch.float64)
    ub = torch.tensor(EXO_UPPER, dtype=torch.float64)
    # value at the optimizer and minimizer are the extrema
    assert torch.allclose(
        poly(poly.optimizer.unsqueeze(1)).squeeze(1), poly.optimal_value
    )
    assert torch.allclose(
        poly(poly.minimizer.unsqueeze(1)).squeeze(1), poly.minimal_value
    )
    # dense per-coordinate grid (a second path): never beats the exact extrema
    t = lb + (ub - lb) * torch.linspace(0, 1, 20001, dtype=torch.float64).unsqueeze(-1)
    a, w = poly.coefficients, poly.weights
    p = sum(a[:, k, None, None] * t**k for k in range(6))  # 20 x 20001 x 6
    vals = w.unsqueeze(1) * p
    dense_max, dense_min = vals.amax(1).sum(-1), vals.amin(1).sum(-1)
    opt, low = poly.optimal_value, poly.minimal_value
    assert (dense_max <= opt + 1e-10 * opt.abs()).all()
    assert (dense_min >= low - 1e-10 * low.abs()).all()
    assert torch.allclose(dense_max, poly.optimal_value, rtol=1e-6)
    assert torch.allclose(dense_min, poly.minimal_value, rtol=1e-6)
    # normalization maps the box into [0, 1]
    U = torch.rand(20, 500, 6, dtype=torch.float64, generator=gen)
    norm = poly.normalize(poly(lb + (ub - lb) * U))
    assert norm.min() >= 0 and norm.max() <= 1


def test_exo_polynomials_batch_equals_loop():
    poly = sample_exo_polynomials(4, generator=torch.Generator().manual_seed(0))
    X = (
        poly.bounds[0]
        + poly.bounds[1] * 0
        + torch.rand(
            4, 7, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(1)
        )
        * (poly.bounds[1] - poly.bounds[0])
    )
    batched = poly(X)
    for r in range(4):
        single = SeparablePolynomialObjective(
            poly.coefficients[r], poly.weights[r], poly.bounds
        )
        assert torch.allclose(single(X[r]), batched[r], rtol=1e-13)
        assert abs(single.optimal_value - poly.optimal_value[r].item()) < 1e-9


def test_exo_polynomials_seeded():
    a = sample_exo_polynomials(3, generator=torch.Generator().manual_seed(5))
    b = sample_exo_polynomials(3, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.coefficients, b.coefficients)
    assert a.coefficients.abs().max() <= 1 and a.weights.abs().max() <= 1


def test_bad_inputs(cospar):
    h = hartmann(3)
    with pytest.raises(InputDataError):
        h(torch.rand(4, 2, dtype=torch.float64))
    with pytest.raises(InputDataError):
        h(torch.tensor([[0.1, float("nan"), 0.2]], dtype=torch.float64))
    with pytest.raises(InputDataError):
        h(torch.ones(2, 3, dtype=torch.long))
    with pytest.warns(InputDataWarning):
        h(torch.rand(2, 3))
    with pytest.raises(InputDataError):
        hartmann(4)
    with pytest.raises(InputDataError):
        cospar(torch.full((100, 1, 2), 0.01, dtype=torch.float64))  # off the grid
    with pytest.raises(InputDataError):
        cospar.values_at(torch.full((100, 1), 900))
    with pytest.raises(InputDataError):
        cospar.values_at(torch.zeros(3, 1, dtype=torch.long))  # wrong batch
    with pytest.raises(InputDataError):
        GridObjective(torch.zeros(4, 2), torch.zeros(5))
    with pytest.raises(InputDataError):
        sample_exo_polynomials(0)
    with pytest.raises(InputDataError):
        sample_cospar_2d_functions(0)
