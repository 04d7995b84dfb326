from __future__ import annotations

import contextlib

import pytest
import torch

from prefopt.models import PreferenceGP, default_covar_module, laplace, triangular


@contextlib.contextmanager
def _threads(n):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _factor(m, spread, dtype=torch.float64, seed=0):
    """The upper factor of ``B = I + S M S`` with curvature spread over ``spread`` decades."""
    g = torch.Generator().manual_seed(seed)
    F = torch.randn(m, m // 2, dtype=torch.float64, generator=g)
    s = torch.logspace(0, spread, m, dtype=torch.float64)[torch.randperm(m, generator=g)]
    B = torch.eye(m, dtype=torch.float64) + s[:, None] * (F @ F.mT) * s[None, :] / m
    upper = torch.linalg.cholesky(B).mT.to(dtype)  # (as the state holds it: a view)
    return upper, torch.randn(m, 300, dtype=dtype, generator=g)


@pytest.mark.parametrize("spread", [0.0, 3.0])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_product_with_the_inverse_equals_the_solve_in_place(spread, dtype):
    upper, R = _factor(300, spread, dtype)
    solved = torch.linalg.solve_triangular(upper, R.mT, upper=True, left=False).mT
    W = triangular.upper_inverse(upper)
    assert torch.allclose(
        W.triu() @ upper,
        torch.eye(300, dtype=dtype),
        atol=1e-10 * 10**spread if dtype == torch.float64 else 1e-3 * 10**spread,
    )
    out = R.clone()
    ptr = out.data_ptr()
    V = triangular.whiten_by_inverse_(out, W)
    assert V is out and V.data_ptr() == ptr
    tol = 1e-12 if dtype == torch.float64 else 1e-4
    scale = solved.abs().max()
    assert (V - solved).abs().max() < tol * 10**spread * scale
    # the column squares the variance takes agree to the same relative order
    assert torch.allclose(V.square().sum(-2), solved.square().sum(-2), rtol=tol * 10**spread)


def test_the_product_differentiates_in_the_right_hand_side():
    upper, R = _factor(260, 1.0)
    W = triangular.upper_inverse(upper)
    small = R[:, :3].clone().requires_grad_(True)

    def f(r):
        return triangular.WhitenProduct.apply(r.clone(), W)

    assert torch.autograd.gradcheck(f, (small,))
    solved = torch.linalg.solve_triangular(upper, small.mT, upper=True, left=False).mT
    g1 = torch.autograd.grad(solved.square().sum(), small)[0]
    g2 = torch.autograd.grad(f(small).square().sum(), small)[0]
    assert torch.allclose(g1, g2, rtol=1e-12)


def test_applicable_only_on_one_cpu_thread_without_gradient():
    upper, _ = _factor(260, 0.0)
    with _threads(1):
        assert triangular.inverse_applicable(upper)
        assert not triangular.inverse_applicable(upper[:200, :200])  # too small to pay
        assert not triangular.inverse_applicable(upper.unsqueeze(0))  # batched
        assert not triangular.inverse_applicable(upper.clone().requires_grad_(True))
    with _threads(2):
        assert not triangular.inverse_applicable(upper)


def _model(n=640, d=3, seed=0, nugget=0.0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, d, dtype=torch.float64, generator=g)
    first = torch.arange(0, n, 2)
    y = -(X - 0.4).square().sum(-1) + 0.05 * torch.randn(n, dtype=torch.float64, generator=g)
    wins = y[first] >= y[first + 1]
    comps = torch.stack(
        [torch.where(wins, first, first + 1), torch.where(wins, first + 1, first)], -1
    )
    model = PreferenceGP(X, comps, covar_module=default_covar_module(d), nugget=nugget).eval()
    return model, g


@pytest.mark.parametrize("nugget", [0.0, 1e-3])
def test_repeated_posteriors_switch_to_the_inverse_with_the_same_answer(nugget):
    model, g = _model(nugget=nugget)
    Xt = torch.rand(400, 3, dtype=torch.float64, generator=g)
    pairs = torch.rand(50, 2, 3, dtype=torch.float64, generator=g)
    with _threads(1):
        state = model.laplace_state()
        m = state.chol.shape[-1]
        assert m >= triangular.MIN_ROWS
        first = model.posterior(Xt)
        mean0, var0 = first.mean.detach(), first.variance.detach()
        cov0 = model.posterior(pairs).distribution.covariance_matrix.detach()
        assert state.inverse is None  # 400 + 100 columns: not yet worth an inverse
        for _ in range(laplace.INVERSE_AFTER * m // 400 + 1):
            post = model.posterior(Xt)
        assert state.inverse is not None
        kept = state.inverse[1]
        Xg = Xt.clone().requires_grad_(True)
        post = model.posterior(Xg)
        assert state.inverse[1] is kept  # (reused, not formed again)
        (post.mean.sum() + post.variance.sum()).backward()
        cov1 = model.posterior(pairs).distribution.covariance_matrix.detach()
    scale = var0.abs().max()
    assert (post.mean.detach() - mean0).abs().max() < 1e-12 * mean0.abs().max()
    assert (post.variance.detach() - var0).abs().max() < 1e-11 * scale
    assert (cov1 - cov0).abs().max() < 1e-11 * scale
    # the gradient in the test points equals the solve's (two threads: no inverse)
    with _threads(2):
        Xs = Xt.clone().requires_grad_(True)
        ref = model.posterior(Xs)
        (ref.mean.sum() + ref.variance.sum()).backward()
    assert torch.allclose(Xg.grad, Xs.grad, rtol=1e-9, atol=1e-12 * Xs.grad.abs().max())


def test_a_new_mode_starts_without_the_inverse():
    model, g = _model()
    Xt = torch.rand(700, 3, dtype=torch.float64, generator=g)
    with _threads(1), torch.no_grad():
        for _ in range(3):
            model.posterior(Xt)
        assert model.laplace_state().inverse is not None
        model.covar_module.outputscale = 2.0  # new hyperparameters: a new mode
        state = model.laplace_state()
        assert state.inverse is None and state.whitened_columns == 0


def test_the_inverse_of_the_factor_restricted_to_the_curved_rows():
    """Clear winners under a large outputscale: the solve leaves the flat rows out,
    and the inverse is formed for the restricted factor."""
    g = torch.Generator().manual_seed(3)
    n, m = 1400, 700
    X = torch.rand(n, 1, dtype=torch.float64, generator=g)
    first = torch.arange(0, n, 2)
    u = torch.sin(6 * X[..., 0])
    wins = u[first] >= u[first + 1]
    comps = torch.stack(
        [torch.where(wins, first, first + 1), torch.where(wins, first + 1, first)], -1
    )
    kernel = default_covar_module(1)
    kernel.outputscale = 30.0
    kernel.base_kernel.lengthscale = 0.3
    weights = torch.ones(m, dtype=torch.float64)
    weights[-100:] = 0.0  # padding rows are flat too
    model = PreferenceGP(X, comps, covar_module=kernel, weights=weights).eval()
    Xt = torch.rand(900, 1, dtype=torch.float64, generator=g)
    with _threads(1), torch.no_grad():
        first_post = model.posterior(Xt)
        mean0, var0 = first_post.mean, first_post.variance
        state = model.laplace_state()
        rows = state.restricted[0]
        assert triangular.MIN_ROWS <= rows.numel() < m
        model.posterior(Xt)
        assert state.inverse is not None and torch.equal(state.inverse[0], rows)
        post = model.posterior(Xt)
    assert (post.mean - mean0).abs().max() < 1e-12 * mean0.abs().max()
    assert (post.variance - var0).abs().max() < 1e-11 * var0.abs().max()
