from __future__ import annotations

import contextlib

import pytest
import torch

from prefopt.exceptions import ModelFittingError
from prefopt.models import PreferenceGP, laplace, prefopt_kernel, triangular
from prefopt.models.likelihoods import ProbitLikelihood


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


@pytest.mark.parametrize("spread", [0.0, 3.0, 4.0])  # kappa(B) about 4, 8e5, 7e7
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_product_with_the_inverse_equals_the_solve_in_place(spread, dtype):
    upper, R = _factor(300, spread, dtype)
    solved = torch.linalg.solve_triangular(upper, R.mT, upper=True, left=False).mT
    W = triangular.upper_inverse(upper)
    eps = torch.finfo(dtype).eps
    eye = torch.eye(300, dtype=dtype)
    assert (W.triu() @ upper - eye).abs().max() < 1e3 * eps * 10 ** (spread / 2)
    out = R.clone()
    ptr, version = out.data_ptr(), out._version
    V = triangular.whiten_by_inverse_(out, W)
    assert V is out and V.data_ptr() == ptr
    assert out._version > version  # (autograd sees the write)
    # measured: 2e-15 .. 2e-14 (float64) of max |V|; the solve's own error is 2e-15 .. 7e-15
    assert (V - solved).abs().max() < 500 * eps * solved.abs().max()
    squares, ref = V.square().sum(-2), solved.square().sum(-2)
    assert ((squares - ref).abs() / ref).max() < 200 * eps


def test_a_singular_factor_raises_a_typed_error():
    upper, _ = _factor(260, 0.0)
    singular = upper.clone()
    singular[7, 7] = 0.0
    with pytest.raises(ModelFittingError, match="singular"):
        triangular.upper_inverse(singular)


def test_the_product_differentiates_twice_in_the_right_hand_side():
    upper, R = _factor(260, 1.0)
    W = triangular.upper_inverse(upper)
    small = R[:, :3].clone().requires_grad_(True)

    def f(r):
        return triangular.WhitenProduct.apply(r.clone(), W)

    assert torch.autograd.gradcheck(f, (small,))
    assert torch.autograd.gradgradcheck(f, (small,))
    solved = torch.linalg.solve_triangular(upper, small.mT, upper=True, left=False).mT
    g1 = torch.autograd.grad(solved.square().sum(), small)[0]
    g2 = torch.autograd.grad(f(small).square().sum(), small)[0]
    assert torch.allclose(g1, g2, rtol=1e-12)


def test_applicable_only_on_one_cpu_thread_without_gradient():
    upper, _ = _factor(260, 0.0)
    wide = triangular.MIN_COLUMNS
    with _threads(1):
        assert triangular.inverse_applicable(upper, wide)
        assert not triangular.inverse_applicable(upper, wide - 1)  # too few columns to pay
        assert not triangular.inverse_applicable(upper[:100, :100], wide)  # too small
        assert not triangular.inverse_applicable(upper.unsqueeze(0), wide)  # batched
        assert not triangular.inverse_applicable(upper.clone().requires_grad_(True), wide)
    with _threads(2):
        assert not triangular.inverse_applicable(upper, wide)


def _model(n=640, d=3, seed=0, nugget=0.0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, d, dtype=torch.float64, generator=g)
    first = torch.arange(0, n, 2)
    y = -(X - 0.4).square().sum(-1) + 0.05 * torch.randn(n, dtype=torch.float64, generator=g)
    wins = y[first] >= y[first + 1]
    comps = torch.stack(
        [torch.where(wins, first, first + 1), torch.where(wins, first + 1, first)], -1
    )
    model = PreferenceGP(X, comps, covar_module=prefopt_kernel(d), nugget=nugget).eval()
    return model, g


def _inverse(state, rows=None):
    """The state's inverse of its factor on ``rows``, or ``None``."""
    for count in state.inverses:
        if (count.rows is None) == (rows is None) and (
            rows is None or torch.equal(count.rows, rows)
        ):
            return count.inverse
    return None


@pytest.mark.parametrize("nugget", [0.0, 1e-3])
def test_repeated_posteriors_switch_to_the_inverse_with_the_same_answer(nugget):
    model, g = _model(nugget=nugget)
    Xt = torch.rand(400, 3, dtype=torch.float64, generator=g)
    pairs = torch.rand(50, 2, 3, dtype=torch.float64, generator=g)
    with _threads(1):
        state = model.laplace_state()
        m = state.chol.shape[-1]
        assert m >= triangular.MIN_ROWS and state.restricted is None
        first = model.posterior(Xt)
        mean0, var0 = first.mean.detach(), first.variance.detach()
        cov0 = model.posterior(pairs).distribution.covariance_matrix.detach()
        pg = pairs.clone().requires_grad_(True)
        cov_g0 = model.posterior(pg).distribution.covariance_matrix
        grad_pairs0 = torch.autograd.grad(cov_g0.sum(), pg)[0]
        assert _inverse(state) is None  # 400 + 2 x 100 columns: not yet worth an inverse
        for _ in range(laplace.INVERSE_AFTER * m // 400 + 1):
            post = model.posterior(Xt)
        kept = _inverse(state)
        assert kept is not None
        Xg = Xt.clone().requires_grad_(True)
        post = model.posterior(Xg)
        assert _inverse(state) is kept and len(state.inverses) == 1  # (reused)
        (post.mean.sum() + post.variance.sum()).backward()
        # t-batched points (EUBO's pairs) are folded into the product's columns
        cov1 = model.posterior(pairs).distribution.covariance_matrix.detach()
        cov_g1 = model.posterior(pg).distribution.covariance_matrix
        grad_pairs1 = torch.autograd.grad(cov_g1.sum(), pg)[0]
    scale = var0.abs().max()
    assert (post.mean.detach() - mean0).abs().max() < 1e-12 * mean0.abs().max()
    assert (post.variance.detach() - var0).abs().max() < 1e-12 * scale
    assert (cov1 - cov0).abs().max() < 1e-12 * scale
    assert torch.allclose(grad_pairs1, grad_pairs0, rtol=1e-10, atol=1e-12)
    # the gradient in the test points equals the solve's (two threads: no inverse)
    with _threads(2):
        Xs = Xt.clone().requires_grad_(True)
        ref = model.posterior(Xs)
        (ref.mean.sum() + ref.variance.sum()).backward()
    assert torch.allclose(Xg.grad, Xs.grad, rtol=1e-10, atol=1e-12 * Xs.grad.abs().max())


def test_a_new_mode_starts_without_the_inverse():
    model, g = _model()
    Xt = torch.rand(700, 3, dtype=torch.float64, generator=g)
    with _threads(1), torch.no_grad():
        for _ in range(3):
            model.posterior(Xt)
        assert _inverse(model.laplace_state()) is not None
        model.covar_module.outputscale = 2.0  # new hyperparameters: a new mode
        assert model.laplace_state().inverses == []


def _saturated_model(n=1400, m=700):
    """Clear winners under a large outputscale, and padding: flat rows at the mode.

    The exact probit, whose curvature vanishes for clear winners.
    """
    g = torch.Generator().manual_seed(3)
    X = torch.rand(n, 1, dtype=torch.float64, generator=g)
    first = torch.arange(0, n, 2)
    u = torch.sin(6 * X[..., 0])
    wins = u[first] >= u[first + 1]
    comps = torch.stack(
        [torch.where(wins, first, first + 1), torch.where(wins, first + 1, first)], -1
    )
    kernel = prefopt_kernel(1)
    kernel.outputscale = 30.0
    kernel.base_kernel.lengthscale = 0.3
    weights = torch.ones(m, dtype=torch.float64)
    weights[-100:] = 0.0
    likelihood = ProbitLikelihood(noise=1.0)
    model = PreferenceGP(X, comps, likelihood, covar_module=kernel, weights=weights)
    return model.eval(), g


def test_the_inverse_of_the_factor_restricted_to_the_curved_rows():
    """The solve leaves the flat rows out, and the inverse is formed for the
    restricted factor."""
    model, g = _saturated_model()
    Xt = torch.rand(900, 1, dtype=torch.float64, generator=g)
    with _threads(1), torch.no_grad():
        first_post = model.posterior(Xt)
        mean0, var0 = first_post.mean, first_post.variance
        state = model.laplace_state()
        rows = state.restricted[0]
        assert triangular.MIN_ROWS <= rows.numel() < 700
        model.posterior(Xt)
        assert _inverse(state, rows) is not None and _inverse(state) is None
        post = model.posterior(Xt)
    assert (post.mean - mean0).abs().max() < 1e-12 * mean0.abs().max()
    assert (post.variance - var0).abs().max() < 1e-12 * var0.abs().max()


def test_calls_alternating_between_factors_keep_one_count_each(monkeypatch):
    """Fewer than 32 columns whiten with the whole factor, by the solve (too few for
    the product); more with the curved rows' factor, whose inverse is formed once."""
    model, g = _saturated_model()
    big = torch.rand(700, 1, dtype=torch.float64, generator=g)
    small = torch.rand(20, 1, dtype=torch.float64, generator=g)
    formed = []
    real = triangular.upper_inverse
    monkeypatch.setattr(triangular, "upper_inverse", lambda u: formed.append(u.shape) or real(u))
    with _threads(1), torch.no_grad():
        ref_small, ref_big = model.posterior(small).variance, model.posterior(big).variance
        for _ in range(5):
            post_big = model.posterior(big)
            post = model.posterior(small)
    state = model.laplace_state()
    assert len(formed) == 1 and len(state.inverses) == 1
    assert _inverse(state, state.restricted[0]) is not None
    assert (post.variance - ref_small).abs().max() < 1e-12 * ref_small.abs().max()
    assert (post_big.variance - ref_big).abs().max() < 1e-12 * ref_big.abs().max()
    # two factors of one state (as a direct caller of whiten can make): one count each
    upper = state.chol.mT
    rows = state.restricted[0]
    for _ in range(3):
        for r in (None, rows):
            rhs = torch.rand(rows.numel() if r is not None else 700, 600, dtype=torch.float64)
            with _threads(1):
                laplace.whiten(state, rhs.clone(), r, overwrite_rhs=True)
    assert len(formed) == 2 and len(state.inverses) == 2
    assert _inverse(state) is not None and upper.shape[-1] == 700
