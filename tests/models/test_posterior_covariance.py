from __future__ import annotations

import pytest
import torch
from gpytorch.kernels import MaternKernel, ScaleKernel

from prefopt.models import PreferenceGP, laplace, prefopt_kernel
from prefopt.models.likelihoods import ProbitLikelihood
from prefopt.models.posterior_covariance import LaplacePosteriorCovariance, column_squares
from prefopt.models.rbf_gram import fused_pair_cross, fused_posterior_root


def _model(n=40, m=60, d=2, seed=0, nugget=1e-6, covar_module=None, batch=()):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(*batch, n, d, dtype=torch.float64, generator=g)
    first = torch.randint(0, n, (*batch, m), generator=g)
    comps = torch.stack([first, (first + torch.randint(1, n, (*batch, m), generator=g)) % n], -1)
    kernel = covar_module or prefopt_kernel(d)
    model = PreferenceGP(X, comps, covar_module=kernel, nugget=nugget).eval()
    return model, X, g


def _dense_reference(model, Xt):
    """The textbook path: dense kernels, gathers, dense moments."""
    state = model.laplace_state()
    obs = model._observations()
    cross = obs.cross(model.prior_covariance(model.datapoints, Xt))
    return laplace.posterior_moments(state, cross, model.prior_covariance(Xt, Xt))


@pytest.mark.parametrize("nugget", [0.0, 1e-3])
def test_lazy_posterior_equals_the_dense_computation(nugget):
    model, X, g = _model(nugget=nugget)
    Xt = torch.cat([torch.rand(30, 2, dtype=torch.float64, generator=g), X[:5], X[:2]])
    mean, cov = _dense_reference(model, Xt)
    with torch.no_grad():
        post = model.posterior(Xt)
    lazy = post.distribution.lazy_covariance_matrix
    assert isinstance(lazy, LaplacePosteriorCovariance)
    assert torch.allclose(post.mean.squeeze(-1), mean, atol=1e-12)
    assert torch.allclose(post.variance.squeeze(-1), cov.diagonal(), atol=1e-12)
    assert torch.allclose(lazy.to_dense(), cov, atol=1e-12)
    rhs = torch.randn(Xt.shape[0], 3, dtype=torch.float64, generator=g)
    assert torch.allclose(lazy @ rhs, cov @ rhs, atol=1e-12)
    assert torch.allclose(lazy[3:7, 3:7].to_dense(), cov[3:7, 3:7], atol=1e-12)
    assert torch.allclose(lazy.expand(2, *cov.shape).to_dense(), cov.expand(2, *cov.shape))


def test_samples_use_the_exact_cholesky_beyond_max_cholesky_size():
    model, _, g = _model(n=30, m=40)
    Xt = torch.rand(900, 2, dtype=torch.float64, generator=g)  # > max_cholesky_size (800)
    with torch.no_grad():
        post = model.posterior(Xt)
        lazy = post.distribution.lazy_covariance_matrix
        root = lazy.root_decomposition().root.to_dense()
        dense = lazy.to_dense()
    assert torch.allclose(root @ root.mT, dense, atol=1e-8)
    assert torch.allclose(root, torch.tril(root))  # a Cholesky factor, not Lanczos


def test_fused_cross_equals_gpytorch_with_batches_nuggets_and_gradients():
    model, X, g = _model(nugget=1e-3, batch=(3,))
    Xt = torch.cat(
        [torch.rand(5, 3, 7, 2, dtype=torch.float64, generator=g), X[:, :4].expand(5, 3, 4, 2)], -2
    )
    Xt.requires_grad_(True)
    obs = model._observations()
    fused = fused_pair_cross(model.covar_module, X, Xt, obs, model.nugget)
    dense = obs.cross(model.prior_covariance(X.expand(5, 3, *X.shape[-2:]), Xt))
    assert fused is not None and fused.shape == (5, 3, 60, 11)
    assert torch.allclose(fused, dense, atol=1e-13)
    w = torch.randn(fused.shape, dtype=torch.float64, generator=g)
    (g1,) = torch.autograd.grad((fused * w).sum(), Xt)
    (g2,) = torch.autograd.grad((dense * w).sum(), Xt)
    assert torch.allclose(g1, g2, atol=1e-11)


@pytest.mark.parametrize("case", ["curved", "padding", "saturated"])
def test_fused_root_equals_the_generic_root_with_gradients(case):
    """The curvature folded into the blocks' exponents: the same mean, V^T V, gradients."""
    if case == "saturated":  # rows left out of the solve
        model, g = _saturated_model(batch=(2,))
        X = model.datapoints
    else:
        model, X, g = _model(nugget=1e-3, batch=(2,))
        if case == "padding":  # s_k = 0 rows, too few to be left out: the plain path
            model = PreferenceGP(
                X,
                model.comparisons,
                covar_module=model.covar_module,
                nugget=1e-3,
                weights=torch.ones(2, 60, dtype=torch.float64).index_fill(
                    -1, torch.tensor([3]), 0.0
                ),
            ).eval()
    d = X.shape[-1]
    Xt = torch.cat(
        [torch.rand(4, 2, 40, d, dtype=torch.float64, generator=g), X[:, :3].expand(4, 2, 3, d)], -2
    )  # t-batches and training points
    Xt.requires_grad_(True)
    state, obs = model.laplace_state(), model._observations()
    fused = fused_posterior_root(model.covar_module, X, Xt, obs, model.nugget, state)
    cross = fused_pair_cross(model.covar_module, X, Xt, obs, model.nugget)
    generic = laplace.posterior_root(state, cross)
    assert fused is not None
    cov_f, cov_g = (V.mT @ V for V in (fused[1], generic[1]))
    assert torch.allclose(fused[0], generic[0], atol=1e-11)
    assert torch.allclose(cov_f, cov_g, atol=1e-11)
    w1 = torch.randn(fused[0].shape, dtype=torch.float64, generator=g)
    w2 = torch.randn(cov_f.shape, dtype=torch.float64, generator=g)
    ls = model.covar_module.base_kernel.raw_lengthscale
    grads = [
        torch.autograd.grad((mu * w1).sum() + (cov * w2).sum(), (Xt, ls))
        for mu, cov in ((fused[0], cov_f), (generic[0], cov_g))
    ]
    for a, b in zip(*grads):
        assert torch.allclose(a, b, atol=1e-9)


def test_other_kernels_take_the_generic_path_with_the_same_answer():
    kernel = ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=2)).double()
    model, _, g = _model(covar_module=kernel)
    Xt = torch.rand(12, 2, dtype=torch.float64, generator=g)
    mean, cov = _dense_reference(model, Xt)
    with torch.no_grad():
        post = model.posterior(Xt)
    assert torch.allclose(post.mean.squeeze(-1), mean, atol=1e-12)
    assert torch.allclose(post.distribution.covariance_matrix, cov, atol=1e-12)


def _saturated_model(batch=()):
    """Clear winners under a large outputscale: most comparisons are flat at the mode.

    The exact probit, whose curvature vanishes for clear winners (BoTorch's clamped
    default keeps it at its value at the clamp).
    """
    g = torch.Generator().manual_seed(3)
    n, m = 160, 80
    X = torch.rand(*batch, n, 1, dtype=torch.float64, generator=g)
    first = torch.arange(0, n, 2).expand(*batch, m)
    u = torch.sin(6 * X[..., 0])
    wins = u.gather(-1, first) >= u.gather(-1, first + 1)
    second = first + 1
    comps = torch.stack([torch.where(wins, first, second), torch.where(wins, second, first)], -1)
    kernel = prefopt_kernel(1)
    kernel.outputscale = 400.0
    kernel.base_kernel.lengthscale = 0.3
    weights = torch.ones(*batch, m, dtype=torch.float64)
    weights[..., -10:] = 0.0  # padding rows are flat too
    model = PreferenceGP(
        X, comps, ProbitLikelihood(noise=1.0), covar_module=kernel, weights=weights
    ).eval()
    return model, g


@pytest.mark.parametrize("batch", [(), (2,)])
def test_flat_comparisons_left_out_of_the_solve_change_nothing(batch):
    model, g = _saturated_model(batch)
    state = model.laplace_state()
    share = state.sqrt_lam.square() * state.gram.diagonal(dim1=-2, dim2=-1)
    assert (share <= laplace._FLAT_SHARE).double().mean() > 0.3  # the reduction is taken
    Xt = torch.rand(*batch, 200, 1, dtype=torch.float64, generator=g)
    with torch.no_grad():
        post = model.posterior(Xt)
        V = post.distribution.lazy_covariance_matrix.V
        # the textbook formula with every comparison: K** - C^T S B^-1 S C
        obs = model._observations()
        C = obs.cross(model.prior_covariance(model.datapoints, Xt))
        S = torch.diag_embed(state.sqrt_lam)
        B = torch.eye(80, dtype=torch.float64) + S @ state.gram @ S
        cov = model.prior_covariance(Xt, Xt) - C.mT @ S @ torch.linalg.solve(B, S @ C)
    assert V.shape[-2] < 80  # rows were left out (in a batch: flat in every member)
    scale = cov.diagonal(dim1=-2, dim2=-1).abs().max()
    assert torch.allclose(post.mean.squeeze(-1), (C.mT @ state.beta.unsqueeze(-1)).squeeze(-1))
    assert (post.variance.squeeze(-1) - cov.diagonal(dim1=-2, dim2=-1)).abs().max() < 1e-9 * scale
    assert (post.distribution.covariance_matrix - cov).abs().max() < 1e-9 * scale
    # the restricted factor is kept on the state: a second posterior reuses it
    assert state.restricted is not None and state.restricted[1].shape[-1] == V.shape[-2]
    kept = state.restricted[1]
    with torch.no_grad():
        again = model.posterior(Xt)
    assert state.restricted[1] is kept
    assert torch.equal(again.variance, post.variance) and torch.equal(again.mean, post.mean)


@pytest.mark.parametrize("shape", [(0, 5), (1, 3), (130, 7), (2, 3, 70, 4)])
def test_column_squares_equals_the_squared_sum_and_differentiates(shape):
    gen = torch.Generator().manual_seed(5)
    V = torch.randn(*shape, dtype=torch.float64, generator=gen)
    out = column_squares(V)
    assert out.shape == (*shape[:-2], shape[-1])
    assert torch.allclose(out, (V * V).sum(-2), rtol=1e-13, atol=1e-15)
    if shape[-2] > 0:
        small = V[..., :9, :].clone().requires_grad_(True)
        assert torch.autograd.gradcheck(column_squares, (small,))
        assert torch.autograd.gradgradcheck(column_squares, (small,))


@pytest.mark.parametrize("differentiable", [False, True])
def test_in_place_whitening_keeps_the_posterior_gradients(differentiable):
    """With the model's fixed mode the fused posterior solves in its right-hand side's
    memory under autograd; with a differentiable mode (whose mean product saved the
    right-hand side) it solves out of place. Gradients equal an out-of-place solve's."""
    model, X, g = _model(nugget=0.0)
    Xt = torch.rand(30, 2, dtype=torch.float64, generator=g).requires_grad_(True)
    ls = model.covar_module.base_kernel.raw_lengthscale
    state = model.laplace_state(differentiable=differentiable)
    assert state.chol.requires_grad == differentiable
    obs = model._observations()
    mean, V = fused_posterior_root(model.covar_module, X, Xt, obs, 0.0, state)
    cross = fused_pair_cross(model.covar_module, X, Xt, obs, 0.0)
    rhs = state.sqrt_lam.unsqueeze(-1) * cross
    V_ref = torch.linalg.solve_triangular(state.chol, rhs, upper=False)
    assert torch.allclose(V, V_ref, rtol=1e-12, atol=1e-13)
    in_place = "WhitenInPlace" in type(V.grad_fn).__name__
    assert in_place == (not differentiable)
    w1 = torch.randn(mean.shape, dtype=torch.float64, generator=g)
    w2 = torch.randn(V.shape[-1], V.shape[-1], dtype=torch.float64, generator=g)
    grads = [
        torch.autograd.grad((mean * w1).sum() + (W.mT @ W * w2).sum(), (Xt, ls), retain_graph=True)
        for W in (V, V_ref)
    ]
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


def test_generic_posterior_in_train_mode_differentiates_through_the_factor():
    """A Matern kernel (the generic root) with a differentiable mode: the in-place
    solve's gradient flows into the factor too, as an out-of-place solve's."""
    kernel = ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=2)).double()
    model, X, g = _model(covar_module=kernel)
    Xt = torch.rand(20, 2, dtype=torch.float64, generator=g)
    state = model.laplace_state(differentiable=True)
    assert state.chol.requires_grad
    cross = model._observations().cross(model.prior_covariance(X, Xt))
    _, V = laplace.posterior_root(state, cross)
    assert "WhitenInPlace" in type(V.grad_fn).__name__
    V_ref = torch.linalg.solve_triangular(
        state.chol, state.sqrt_lam.unsqueeze(-1) * cross, upper=False
    )
    assert torch.allclose(V, V_ref, rtol=1e-12, atol=1e-13)
    w = torch.randn(20, 20, dtype=torch.float64, generator=g)
    params = [p for p in model.covar_module.parameters() if p.requires_grad]
    grads = [
        torch.autograd.grad((W.mT @ W * w).sum(), params, retain_graph=True) for W in (V, V_ref)
    ]
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


def test_whitening_never_overwrites_a_view_of_a_leaf_that_needs_a_gradient():
    model, _, g = _model()
    state = model.laplace_state()
    leaf = torch.randn(2, 60, 5, dtype=torch.float64, generator=g).requires_grad_(True)
    before = leaf.detach().clone()
    V = laplace.whiten(state, leaf[0], overwrite_rhs=True)
    assert torch.equal(leaf.detach(), before)
    expected = torch.linalg.solve_triangular(state.chol, before[0], upper=False)
    assert torch.allclose(V, expected, rtol=1e-12, atol=1e-13)
    V.sum().backward()
    assert leaf.grad is not None and torch.isfinite(leaf.grad).all()


def test_batched_padding_row_kept_for_another_member_gives_a_finite_exact_mean():
    """A row flat in one batch member (weight 0) but curved in the other is kept in the
    solve; the member where it is padding must not divide 0 by 0 in the fused mean."""
    model, g = _saturated_model(batch=(2,))
    share = model.laplace_state().sqrt_lam.square() * model.laplace_state().gram.diagonal(
        dim1=-2, dim2=-1
    )
    curved = (share[1, :-10] > laplace._FLAT_SHARE).nonzero().squeeze(-1)
    assert curved.numel() > 0
    weights = torch.ones(2, 80, dtype=torch.float64)
    weights[:, -10:] = 0.0
    weights[0, curved[0]] = 0.0  # padding in member 0 only
    padded = PreferenceGP(
        model.datapoints,
        model.comparisons,
        ProbitLikelihood(noise=1.0),
        covar_module=model.covar_module,
        weights=weights,
    ).eval()
    state = padded.laplace_state()
    assert laplace.curved_rows(state, 400) is not None  # rows are left out
    Xt = torch.rand(2, 200, 1, dtype=torch.float64, generator=g)
    with torch.no_grad():
        post = padded.posterior(Xt)
        mean, var = post.mean.squeeze(-1), post.variance.squeeze(-1)
        ref_mean, ref_cov = _dense_reference(padded, Xt)
    assert torch.isfinite(mean).all() and torch.isfinite(var).all()
    assert torch.allclose(mean, ref_mean, rtol=1e-9, atol=1e-9)
    assert torch.allclose(var, ref_cov.diagonal(dim1=-2, dim2=-1), rtol=1e-9, atol=1e-9)


def test_known_prior_diagonal_gives_the_dense_variance_over_batches():
    """The fused RBF path passes the outputscale as the prior's diagonal: the variance
    is the dense covariance's diagonal for batched kernels and t-batched points."""
    kernel = prefopt_kernel(2, torch.Size([3]))
    kernel.outputscale = torch.tensor([0.5, 2.0, 7.0], dtype=torch.float64)
    model, _, g = _model(batch=(3,), covar_module=kernel, nugget=1e-3)
    Xt = torch.rand(4, 3, 7, 2, dtype=torch.float64, generator=g)
    with torch.no_grad():
        post = model.posterior(Xt)
        cov = post.distribution.lazy_covariance_matrix
        assert cov.prior_diag is not None
        dense = cov.to_dense().diagonal(dim1=-2, dim2=-1)
        assert post.variance.shape == (4, 3, 7, 1)
        assert torch.allclose(post.variance.squeeze(-1), dense, rtol=1e-12, atol=1e-13)
        _, ref_cov = _dense_reference(model, Xt)
        assert torch.allclose(dense, ref_cov.diagonal(dim1=-2, dim2=-1), rtol=1e-9, atol=1e-10)


def test_samples_of_a_numerically_singular_covariance_take_jitter_with_a_warning():
    """Lengthscale 1000 on a batched 6-D model and no nugget: test points that the
    kernel cannot tell apart; the factor takes jitter and warns, samples are finite."""
    from linear_operator.utils.warnings import NumericalWarning

    kernel = prefopt_kernel(6, torch.Size([3]))
    kernel.base_kernel.lengthscale = torch.tensor(1000.0, dtype=torch.float64)
    model, _, g = _model(n=20, m=10, d=6, nugget=0.0, covar_module=kernel, batch=(3,))
    Xt = torch.rand(3, 50, 6, dtype=torch.float64, generator=g)
    with torch.no_grad(), pytest.warns(NumericalWarning, match="jitter"):
        samples = model.posterior(Xt).rsample(torch.Size([4]))
    assert samples.shape == (4, 3, 50, 1) and torch.isfinite(samples).all()


def test_a_covariance_without_any_factor_raises_a_model_fitting_error():
    from prefopt.exceptions import ModelFittingError

    prior = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=torch.float64)  # indefinite
    cov = LaplacePosteriorCovariance(prior, torch.zeros(1, 2, dtype=torch.float64))
    with pytest.raises(ModelFittingError, match="2 test points"):
        cov.cholesky()
    nan = LaplacePosteriorCovariance(prior, torch.full((1, 2), float("nan"), dtype=torch.float64))
    with pytest.raises(ModelFittingError, match="no Cholesky factor"):
        nan.cholesky()
