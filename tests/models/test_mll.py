from __future__ import annotations

import pytest
import torch
from botorch.fit import fit_gpytorch_mll

from prefopt.models import LaplaceMarginalLogLikelihood, PreferenceGP

DT = torch.float64


def _branin_data(n, m, seed):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=g, dtype=DT)
    x1, x2 = 15 * X[:, 0] - 5, 15 * X[:, 1]
    branin = (x2 - 5.1 / (4 * torch.pi**2) * x1**2 + 5 / torch.pi * x1 - 6) ** 2
    util = -(branin + 10 * (1 - 1 / (8 * torch.pi)) * torch.cos(x1) + 10) / 50
    noisy = util + 0.1 * torch.randn(n, generator=g, dtype=DT)
    pairs = torch.randperm(n, generator=g)[: 2 * m].view(m, 2)
    comps = torch.where(
        (noisy[pairs[:, 0]] > noisy[pairs[:, 1]]).unsqueeze(-1), pairs, pairs.flip(-1)
    )
    return X, comps, util


def test_evidence_gradient_matches_finite_differences():
    X, comps, _ = _branin_data(40, 20, 0)
    model = PreferenceGP(X, comps)
    params = [model.covar_module.raw_outputscale, model.covar_module.base_kernel.raw_lengthscale]
    value = model.log_marginal_likelihood()
    grads = torch.autograd.grad(value, params)
    eps = 1e-6
    for p, g in zip(params, grads):
        flat = p.data.view(-1)
        for i in range(flat.numel()):
            old = flat[i].item()
            flat[i] = old + eps
            up = model.log_marginal_likelihood().item()
            flat[i] = old - eps
            down = model.log_marginal_likelihood().item()
            flat[i] = old
            fd = (up - down) / (2 * eps)
            assert abs(fd - g.view(-1)[i].item()) < 1e-5 * max(1.0, abs(fd))


def test_fit_is_robust_and_meaningful():
    X, comps, util = _branin_data(200, 100, 1)
    model = PreferenceGP(X, comps)
    fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model))
    ls = model.covar_module.base_kernel.lengthscale
    assert torch.isfinite(ls).all() and (ls > 0.05).all()
    g = torch.Generator().manual_seed(5)
    Xt = torch.rand(500, 2, generator=g, dtype=DT)
    x1, x2 = 15 * Xt[:, 0] - 5, 15 * Xt[:, 1]
    truth = -(
        (x2 - 5.1 / (4 * torch.pi**2) * x1**2 + 5 / torch.pi * x1 - 6) ** 2
        + 10 * (1 - 1 / (8 * torch.pi)) * torch.cos(x1)
    )
    with torch.no_grad():
        mean = model.posterior(Xt).mean.squeeze(-1)
    i, j = torch.randint(0, 500, (2, 2000), generator=g)
    acc = ((mean[i] > mean[j]) == (truth[i] > truth[j])).double().mean()
    assert acc > 0.85
    del util


def test_batched_fit_equals_separate_fits():
    data = [_branin_data(30, 15, s) for s in range(3)]
    X = torch.stack([d[0] for d in data])
    comps = torch.stack([d[1] for d in data])
    from prefopt.models import default_covar_module
    from prefopt.models.likelihoods import ProbitLikelihood

    # the exact probit: its gradient is the evidence's, so L-BFGS-B reaches the optimum
    # of each member (BoTorch's clamped default differentiates PairwiseGP's way, which
    # is not the derivative of its value where the clamp binds)
    batched = PreferenceGP(
        X, comps, ProbitLikelihood(), covar_module=default_covar_module(2, torch.Size([3]))
    )
    fit_gpytorch_mll(
        LaplaceMarginalLogLikelihood(batched), optimizer_kwargs={"options": {"maxiter": 200}}
    )
    for b in range(3):
        single = PreferenceGP(X[b], comps[b], ProbitLikelihood())
        fit_gpytorch_mll(
            LaplaceMarginalLogLikelihood(single), optimizer_kwargs={"options": {"maxiter": 200}}
        )
        ev_b = batched.log_marginal_likelihood()[b].item()
        ev_s = single.log_marginal_likelihood().item()
        # the summed objective is separable, so each batch member reaches its own optimum
        assert abs(ev_b - ev_s) < 1e-3 * max(1.0, abs(ev_s))


def test_log_scale_parametrization_reaches_the_softplus_optimum():
    """prefopt_kernel's raw parameters are logs; the fitted values are the same."""
    from gpytorch.constraints import Positive

    from prefopt.models import prefopt_kernel

    X, comps, _ = _branin_data(120, 60, 3)
    fitted = []
    for log_scale in (True, False):
        kernel = prefopt_kernel(2)
        if not log_scale:  # GPyTorch's default transform (softplus)
            kernel.register_constraint("raw_outputscale", Positive())
            kernel.base_kernel.register_constraint("raw_lengthscale", Positive())
            kernel.outputscale, kernel.base_kernel.lengthscale = 4.0, 0.5
        model = PreferenceGP(X, comps, covar_module=kernel)
        mll = LaplaceMarginalLogLikelihood(model)
        fit_gpytorch_mll(mll)
        with torch.no_grad():
            fitted.append(
                (kernel.outputscale.clone(), kernel.base_kernel.lengthscale.clone(), mll())
            )
    (s1, l1, v1), (s2, l2, v2) = fitted
    assert torch.allclose(v1, v2, rtol=0, atol=1e-6)
    assert torch.allclose(s1, s2, rtol=1e-3) and torch.allclose(l1, l2, rtol=1e-3)


def test_gamma_prior_fast_path_equals_torch_log_prob():
    from gpytorch.priors import GammaPrior, LogNormalPrior

    from prefopt.models.mll import _log_prior

    x = torch.tensor([[1e-3, 0.5, 2.0], [7.0, 30.0, 1e3]], dtype=DT)
    for prior in (GammaPrior(2.4, 2.7), GammaPrior(torch.tensor([1.0, 3.0, 0.5]), 0.2)):
        prior = prior.to(DT)
        assert torch.allclose(_log_prior(prior, x), prior.log_prob(x), rtol=1e-13, atol=1e-13)
    other = LogNormalPrior(0.0, 1.0).to(DT)  # any other prior: its own log_prob
    assert torch.equal(_log_prior(other, x), other.log_prob(x))


def _evidence_and_gradients(model):
    value = LaplaceMarginalLogLikelihood(model)()
    value.backward()
    return value, [p.grad for p in model.parameters() if p.grad is not None]


@pytest.mark.parametrize(
    ("raw_s", "raw_l"), [(50.0, 0.0), (800.0, 0.0), (0.0, 800.0), (0.0, -50.0), (-50.0, 0.0)]
)
def test_extreme_raw_hyperparameters_give_finite_values(raw_s, raw_l):
    """A wild line-search step on the log scale must not produce NaN (exp overflow)."""
    from prefopt.models import prefopt_kernel

    X, comps, _ = _branin_data(60, 30, 4)
    model = PreferenceGP(X, comps, covar_module=prefopt_kernel(2))
    model.covar_module.raw_outputscale.data.fill_(raw_s)
    model.covar_module.base_kernel.raw_lengthscale.data.fill_(raw_l)
    value, grads = _evidence_and_gradients(model)  # none of these may raise
    assert torch.isfinite(value)
    assert len(grads) == 2 and all(torch.isfinite(g).all() for g in grads)


def test_a_vanishing_lengthscale_gives_a_finite_value_or_a_typed_error():
    """``exp(-800)`` underflows the lengthscale to 0: the only case allowed to raise."""
    from prefopt.exceptions import ModelFittingError
    from prefopt.models import prefopt_kernel

    X, comps, _ = _branin_data(60, 30, 4)
    model = PreferenceGP(X, comps, covar_module=prefopt_kernel(2))
    model.covar_module.base_kernel.raw_lengthscale.data.fill_(-800.0)
    try:
        value, grads = _evidence_and_gradients(model)
    except ModelFittingError as err:
        assert "Cholesky" in str(err)
    else:
        assert torch.isfinite(value) and all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize(("scale", "lengthscale"), [(5e-3, 1e-4), (200.0, 1e-4), (200.0, 1e6)])
def test_default_kernel_at_its_bounds_gives_finite_values(scale, lengthscale):
    """PairwiseGP's kernel: the optimizer's bounds (outputscale in [0.005, 200],
    lengthscale >= 1e-4) keep every evaluation finite."""
    X, comps, _ = _branin_data(60, 30, 4)
    model = PreferenceGP(X, comps)
    model.covar_module.outputscale = scale
    model.covar_module.base_kernel.raw_lengthscale.data.fill_(lengthscale)
    value, grads = _evidence_and_gradients(model)
    assert torch.isfinite(value) and all(torch.isfinite(g).all() for g in grads)
