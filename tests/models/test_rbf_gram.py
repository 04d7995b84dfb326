from __future__ import annotations

import pytest
import torch
from gpytorch.kernels import MaternKernel, RBFKernel, ScaleKernel

from prefopt.models import PreferenceGP, laplace, prefopt_kernel
from prefopt.models.rbf_gram import fused_pair_gram, rbf_pair_gram


def _data(batch=(), n=30, m=45, d=3, seed=0, duplicates=False, uniform=False):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(*batch, n, d, dtype=torch.float64, generator=g)
    if duplicates:
        X[..., -5:, :] = X[..., :5, :]
    first = torch.randint(0, n, (*batch, m), generator=g)
    comps = torch.stack([first, (first + torch.randint(1, n, (*batch, m), generator=g)) % n], -1)
    scale = 0.5 + torch.rand(*batch, m, dtype=torch.float64, generator=g)
    if uniform:  # one noise for every comparison
        scale = torch.full_like(scale, 0.7)
    return X, comps, scale, g


def _kernel(d, batch=(), ard=True, seed=0):
    g = torch.Generator().manual_seed(seed + 1)
    k = ScaleKernel(
        RBFKernel(ard_num_dims=d if ard else None, batch_shape=torch.Size(batch)),
        batch_shape=torch.Size(batch),
    ).double()
    ls = k.base_kernel.lengthscale
    k.base_kernel.lengthscale = 0.2 + torch.rand(ls.shape, dtype=torch.float64, generator=g)
    k.outputscale = 0.5 + torch.rand(k.outputscale.shape, dtype=torch.float64, generator=g)
    return k


@pytest.mark.parametrize(
    "batch, ard, nugget, duplicates, uniform",
    [
        ((), True, 0.0, False, False),
        ((3,), True, 1e-3, True, False),
        ((), False, 1e-6, True, False),
        ((2,), False, 0.0, False, False),
        ((), True, 0.0, False, True),
        ((3,), True, 1e-3, True, True),
    ],
)
def test_fused_gram_and_gradients_equal_gpytorch_and_autograd(
    batch, ard, nugget, duplicates, uniform
):
    X, comps, scale, g = _data(batch, duplicates=duplicates, uniform=uniform)
    k = _kernel(X.shape[-1], batch, ard)
    obs = laplace.PairObservations(comps, scale)
    W = torch.randn(*batch, comps.shape[-2], comps.shape[-2], dtype=torch.float64, generator=g)
    params = [k.raw_outputscale, k.base_kernel.raw_lengthscale]

    K = k(X, X).to_dense()
    K = K + nugget * (X.unsqueeze(-2) == X.unsqueeze(-3)).all(-1).to(K)
    M_ref = obs.gram(K)
    grads_ref = torch.autograd.grad((M_ref * W).sum(), params)

    M = fused_pair_gram(k, X, obs, nugget)
    assert M is not None
    grads = torch.autograd.grad((M * W).sum(), params)
    assert torch.allclose(M, M_ref, rtol=1e-12, atol=1e-13)
    for a, b in zip(grads, grads_ref):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


def test_fused_gram_falls_back_for_other_kernels_and_input_gradients():
    X, comps, scale, _ = _data()
    obs = laplace.PairObservations(comps, scale)
    matern = ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=3)).double()
    assert fused_pair_gram(matern, X, obs, 0.0) is None
    assert fused_pair_gram(_kernel(3).base_kernel, X, obs, 0.0) is None  # unscaled RBF
    assert fused_pair_gram(_kernel(3), X.clone().requires_grad_(True), obs, 0.0) is None
    with_dims = ScaleKernel(RBFKernel(active_dims=torch.tensor([0, 1]))).double()
    assert fused_pair_gram(with_dims, X, obs, 0.0) is None


def test_rbf_pair_gram_broadcasts_a_shared_kernel_over_batched_points():
    X, comps, scale, _ = _data(batch=(4,))
    k = _kernel(3)  # one kernel for every batch element
    obs = laplace.PairObservations(comps, scale)
    M = rbf_pair_gram(X, k.base_kernel.lengthscale, k.outputscale, obs)
    assert M.shape == (4, 45, 45)
    assert torch.allclose(M, obs.gram(k(X, X).to_dense()), rtol=1e-12, atol=1e-13)


def test_preference_gp_evidence_gradient_is_the_same_with_the_fused_gram(monkeypatch):
    X, comps, _, _ = _data(n=40, m=60, d=2, seed=3)
    model = PreferenceGP(X, comps, covar_module=prefopt_kernel(2))
    value = model.log_marginal_likelihood()
    grads = torch.autograd.grad(value, list(model.parameters()))
    import prefopt.models.preference_gp_laplace as module

    monkeypatch.setattr(module, "fused_pair_gram", lambda *args: None)
    slow = PreferenceGP(X, comps, covar_module=prefopt_kernel(2))
    slow_value = slow.log_marginal_likelihood()
    slow_grads = torch.autograd.grad(slow_value, list(slow.parameters()))
    assert torch.allclose(value, slow_value, rtol=1e-12)
    for a, b in zip(grads, slow_grads):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "batch, ard, nugget, logistic",
    [((), True, 0.0, False), ((3,), True, 1e-3, True), ((2,), False, 1e-6, False)],
)
def test_fused_evidence_and_gradients_equal_the_two_step_path(batch, ard, nugget, logistic):
    from prefopt.models import LogisticLikelihood, ProbitLikelihood
    from prefopt.models.rbf_gram import rbf_laplace_evidence

    X, comps, scale, g = _data(batch, duplicates=nugget > 0)
    k = _kernel(X.shape[-1], batch, ard)
    lik = LogisticLikelihood(0.3) if logistic else ProbitLikelihood(0.2)
    obs = laplace.PairObservations(comps, scale)
    weights = torch.rand(*batch, comps.shape[-2], dtype=torch.float64, generator=g)
    weights[..., ::5] = 0.0  # padding rows
    params = [k.raw_outputscale, k.base_kernel.raw_lengthscale]

    M = rbf_pair_gram(X, k.base_kernel.lengthscale, k.outputscale, obs, nugget)
    ref, ref_state = laplace.laplace_evidence(M, lik, weights, tol=1e-13)
    grads_ref = torch.autograd.grad(ref.sum(), params)

    out = rbf_laplace_evidence(k, X, obs, nugget, lik, weights, tol=1e-13)
    assert out is not None
    value, state = out
    grads = torch.autograd.grad(value.sum(), params)
    assert torch.allclose(value, ref, rtol=1e-12, atol=1e-12)
    assert torch.allclose(state.beta, ref_state.beta, rtol=1e-10, atol=1e-12)
    assert state.dual_cov is not None  # filled by the backward pass, for chord steps
    for a, b in zip(grads, grads_ref):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-11)
    matern = ScaleKernel(MaternKernel(nu=2.5)).double()
    assert rbf_laplace_evidence(matern, X, obs, nugget, lik, weights) is None


def test_fused_evidence_backward_leaves_the_dual_covariance_intact():
    """dual_cov (S B^-1 S) drives the next solve's chord steps: the backward must not scale it."""
    from prefopt.models import ProbitLikelihood
    from prefopt.models.rbf_gram import rbf_laplace_evidence

    X, comps, scale, _ = _data()
    k = _kernel(3)
    lik = ProbitLikelihood(0.2)
    obs = laplace.PairObservations(comps, scale)
    w = torch.ones(comps.shape[-2], dtype=torch.float64)
    out = rbf_laplace_evidence(k, X, obs, 0.0, lik, w)
    assert out is not None
    value, state = out
    (3.0 * value).backward()  # a gradient scale other than 1
    M = rbf_pair_gram(X, k.base_kernel.lengthscale, k.outputscale, obs).detach()
    S = torch.diag(state.sqrt_lam)
    B = torch.eye(M.shape[-1], dtype=M.dtype) + S @ M @ S
    assert torch.allclose(state.dual_cov, S @ torch.linalg.inv(B) @ S, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("slab", [1 << 18, 7 * 11])  # one slab; slabs of 7 rows, a short last one
def test_block_difference_in_slabs_equals_the_two_blocks(slab, monkeypatch):
    from prefopt.models import rbf_gram

    monkeypatch.setattr(rbf_gram, "_SLAB_ELEMENTS", slab)
    gen = torch.Generator().manual_seed(4)
    Zw, Zl, Zb = (0.7 * torch.randn(k, 3, generator=gen, dtype=torch.float64) for k in (45, 45, 11))
    log_row = 0.1 * torch.randn(45, generator=gen, dtype=torch.float64)
    plain = rbf_gram._rbf_block(Zw, Zb, log_row) - rbf_gram._rbf_block(Zl, Zb, log_row)
    with torch.no_grad():
        slabs = rbf_gram._rbf_block_difference(Zw, Zl, Zb, log_row)
    assert torch.allclose(slabs, plain, rtol=1e-13, atol=1e-15)
    # with gradients: the blocks recomputed in the backward pass, same gradients
    leaves = [t.clone().requires_grad_(True) for t in (Zw, Zl, Zb, log_row)]
    G = torch.randn(45, 11, generator=gen, dtype=torch.float64)
    out = rbf_gram._rbf_block_difference(*leaves)
    assert out.grad_fn is not None and torch.allclose(out, plain, rtol=1e-13, atol=1e-15)
    grads = torch.autograd.grad(out, leaves, G)
    ref = [t.clone().requires_grad_(True) for t in (Zw, Zl, Zb, log_row)]
    expect = torch.autograd.grad(
        rbf_gram._rbf_block(ref[0], ref[2], ref[3]) - rbf_gram._rbf_block(ref[1], ref[2], ref[3]),
        ref,
        G,
    )
    for g, e in zip(grads, expect):
        assert torch.allclose(g, e, rtol=1e-12, atol=1e-14)
    # only some inputs need gradients; second derivatives through the recomputation
    Zb_only = Zb.clone().requires_grad_(True)
    (g1,) = torch.autograd.grad(
        (rbf_gram._rbf_block_difference(Zw, Zl, Zb_only, log_row) * G).sum(),
        Zb_only,
        create_graph=True,
    )
    Zb_ref = Zb.clone().requires_grad_(True)
    (e1,) = torch.autograd.grad(
        (
            (rbf_gram._rbf_block(Zw, Zb_ref, log_row) - rbf_gram._rbf_block(Zl, Zb_ref, log_row))
            * G
        ).sum(),
        Zb_ref,
        create_graph=True,
    )
    assert torch.allclose(g1, e1, rtol=1e-12, atol=1e-14)
    (h,) = torch.autograd.grad(g1.square().sum(), Zb_only)
    (e,) = torch.autograd.grad(e1.square().sum(), Zb_ref)
    assert torch.allclose(h, e, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    "lengthscale, outputscale", [(1e-3, 1.0), (0.05, 1e8), (0.3, 1e-8), (30.0, 1e4)]
)
def test_base_2_exponents_match_gpytorch_at_extreme_hyperparameters(lengthscale, outputscale):
    """The blocks are exp2 of base-2 exponents: GPyTorch's (natural exp) kernel to the
    accuracy of the augmented product, O(|z|^2 eps) relative (about 1e-10 at
    lengthscale 1e-3 on the unit cube, as with exp), for tiny and huge scales."""
    from prefopt.models.rbf_gram import fused_pair_cross

    X, comps, scale, g = _data(n=30, m=45, d=3)
    k = ScaleKernel(RBFKernel(ard_num_dims=3)).double()
    k.base_kernel.lengthscale = lengthscale
    k.outputscale = outputscale
    obs = laplace.PairObservations(comps, scale)
    M = fused_pair_gram(k, X, obs, 0.0)
    M_ref = obs.gram(k(X, X).to_dense())
    tol = 1e-12 * outputscale
    rtol = 1e-11 + 1e-15 * float(((X - X.mean(-2)) / lengthscale).square().sum(-1).max())
    assert torch.isfinite(M).all()
    assert torch.allclose(M, M_ref, rtol=rtol, atol=tol)
    Xt = torch.rand(25, 3, dtype=torch.float64, generator=g)
    C = fused_pair_cross(k, X, Xt, obs, 0.0)
    C_ref = obs.cross(k(X, Xt).to_dense())
    assert torch.isfinite(C).all()
    assert torch.allclose(C, C_ref, rtol=rtol, atol=tol)


def _exact_kernel(X1, X2, lengthscale, outputscale):
    """``s exp(-|x - x'|^2 / (2 l^2))`` from the differences (no expansion)."""
    D = (X1.unsqueeze(-2) - X2.unsqueeze(-3)) / lengthscale  # n1 x n2 x d
    return outputscale * torch.exp(-0.5 * (D * D).sum(-1))


@pytest.mark.parametrize("scale", [1.0, 1e4, 1e7, 1e8, 1e12, 1e15])
def test_fused_gram_and_cross_keep_their_accuracy_at_every_input_scale(scale):
    """Points scaled by up to 1e15 with lengthscales of the unit problem (duplicates
    then carry all the covariance) and with lengthscales scaled alike (the same
    problem): the fused blocks equal a direct evaluation and GPyTorch's kernel of
    the unit problem."""
    from prefopt.models.rbf_gram import fused_pair_cross

    X, comps, scale_k, g = _data(n=20, m=30, d=2, duplicates=True)
    obs = laplace.PairObservations(comps, scale_k)
    Xt = torch.cat([X[:4], torch.rand(3, 2, dtype=torch.float64, generator=g)])  # 7 x 2
    k_unit = ScaleKernel(RBFKernel(ard_num_dims=2)).double()
    f64 = torch.float64  # (a Python float would be set through float32)
    k_unit.base_kernel.lengthscale = torch.tensor(0.3, dtype=f64)
    k_unit.outputscale = torch.tensor(2.0, dtype=f64)
    M_unit = obs.gram(k_unit(X, X).to_dense())
    C_unit = obs.cross(k_unit(X, Xt).to_dense())
    # the same problem at another scale
    k_scaled = ScaleKernel(RBFKernel(ard_num_dims=2)).double()
    k_scaled.base_kernel.lengthscale = torch.tensor(0.3 * scale, dtype=f64)
    k_scaled.outputscale = torch.tensor(2.0, dtype=f64)
    M = fused_pair_gram(k_scaled, X * scale, obs, 0.0)
    C = fused_pair_cross(k_scaled, X * scale, Xt * scale, obs, 0.0)
    assert torch.allclose(M, M_unit, rtol=1e-10, atol=1e-12)
    assert torch.allclose(C, C_unit, rtol=1e-10, atol=1e-12)
    # unit lengthscales at this scale: far apart but for the duplicates
    M_far = fused_pair_gram(k_unit, X * scale, obs, 0.0)
    C_far = fused_pair_cross(k_unit, X * scale, Xt * scale, obs, 0.0)
    ls, s = k_unit.base_kernel.lengthscale, k_unit.outputscale
    K = _exact_kernel(X * scale, X * scale, ls, s)
    assert torch.allclose(M_far, obs.gram(K), rtol=1e-10, atol=1e-12)
    K_t = _exact_kernel(X * scale, Xt * scale, ls, s)
    assert torch.allclose(C_far, obs.cross(K_t), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("scale", [1e8, 1e12])
def test_fused_gradients_at_huge_input_scales_equal_autograd_of_a_direct_kernel(scale):
    X, comps, scale_k, g = _data(n=15, m=20, d=2, duplicates=True)
    obs = laplace.PairObservations(comps, scale_k)
    k = ScaleKernel(RBFKernel(ard_num_dims=2)).double()
    k.base_kernel.lengthscale = torch.tensor([[0.3 * scale, 0.5 * scale]], dtype=torch.float64)
    W = torch.randn(20, 20, dtype=torch.float64, generator=g)
    params = [k.raw_outputscale, k.base_kernel.raw_lengthscale]
    grads = torch.autograd.grad((fused_pair_gram(k, X * scale, obs, 0.0) * W).sum(), params)
    K = _exact_kernel(X * scale, X * scale, k.base_kernel.lengthscale, k.outputscale)
    expect = torch.autograd.grad((obs.gram(K) * W).sum(), params)
    for a, b in zip(grads, expect):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12)


def test_posterior_of_points_scaled_by_1e8_equals_the_unit_problem():
    """Variance at training points keeps the prior's share (it was 0 where the
    exponent's rounding error reached its size), and fitting succeeds."""
    from botorch.fit import fit_gpytorch_mll

    from prefopt.models import LaplaceMarginalLogLikelihood

    X, comps, _, _ = _data(n=12, m=10, d=2, duplicates=True)
    unit = PreferenceGP(X, comps, covar_module=prefopt_kernel(2), consolidate_atol=0.0)
    k = prefopt_kernel(2)
    k.base_kernel.lengthscale = unit.covar_module.base_kernel.lengthscale * 1e8
    big = PreferenceGP(X * 1e8, comps, covar_module=k, nugget=0.0, consolidate_atol=0.0)
    unit.nugget = 0.0
    p_unit, p_big = unit.posterior(X[:5]), big.posterior(X[:5] * 1e8)
    assert torch.allclose(p_big.mean, p_unit.mean, rtol=1e-8, atol=1e-10)
    assert torch.allclose(p_big.variance, p_unit.variance, rtol=1e-8, atol=1e-10)
    # unit lengthscales at 1e8 spacing: independent points; both kernels fit
    far = PreferenceGP(X * 1e8, comps, covar_module=prefopt_kernel(2))
    fit_gpytorch_mll(LaplaceMarginalLogLikelihood(far))
    var = far.posterior(X[:5] * 1e8).variance
    assert torch.isfinite(var).all() and bool((var > 0.1).all())
    default = PreferenceGP(X * 1e8, comps)  # PairwiseGP's kernel and priors
    fit_gpytorch_mll(LaplaceMarginalLogLikelihood(default.likelihood, default))
    var = default.posterior(X[:5] * 1e8).variance
    assert torch.isfinite(var).all() and bool((var > 0).all())
