from __future__ import annotations

import copy

import pytest
import torch
from botorch.acquisition.preference import (
    AnalyticExpectedUtilityOfBestOption,
    qExpectedUtilityOfBestOption,
)
from botorch.generation.sampling import MaxPosteriorSampling
from botorch.models.pairwise_gp import PairwiseGP
from botorch.models.transforms.input import Normalize
from botorch.optim import optimize_acqf
from botorch.sampling.pairwise_samplers import PairwiseSobolQMCNormalSampler
from gpytorch.kernels import RBFKernel, ScaleKernel

from prefopt.exceptions import InputDataError, InputDataWarning, UnsupportedError
from prefopt.models import PreferenceGP, ProbitLikelihood
from prefopt.models.candidates import CandidateCache
from prefopt.models.presets import COSPAR_2D

DT = torch.float64


def _data(n, d, m, seed=0, spread=1.0, batch=()):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(*batch, n, d, generator=g, dtype=DT)
    util = spread * torch.sin(3 * X).sum(-1)
    first = torch.randint(0, n, (*batch, m), generator=g)
    second = (first + torch.randint(1, n, (*batch, m), generator=g)) % n
    pairs = torch.stack([first, second], -1)
    uw = util.gather(-1, first)
    ul = util.gather(-1, second)
    comps = torch.where((uw >= ul).unsqueeze(-1), pairs, pairs.flip(-1))
    return X, comps


def _kernel(d, ls=0.4, scale=1.5):
    k = ScaleKernel(RBFKernel(ard_num_dims=d)).to(DT)
    k.base_kernel.lengthscale = ls
    k.outputscale = scale
    return k


@pytest.mark.parametrize("d", [1, 2, 6])
def test_agrees_with_botorch_pairwise_gp(d):
    n, m = {1: (8, 12), 2: (20, 30), 6: (30, 40)}[d]
    X, comps = _data(n, d, m, seed=d)
    kernel = _kernel(d, ls=0.25 if d == 1 else 0.5, scale=0.5)
    ref = PairwiseGP(X, comps, covar_module=copy.deepcopy(kernel)).eval()
    ours = PreferenceGP(
        X,
        comps,
        covar_module=copy.deepcopy(kernel),
        nugget=0.0,
        likelihood=ProbitLikelihood(noise=1.0),
    ).eval()
    Xt = torch.cat([X, torch.rand(15, d, generator=torch.Generator().manual_seed(9), dtype=DT)])
    with torch.no_grad():
        pr, po = ref.posterior(Xt), ours.posterior(Xt)
        assert (ref.utility.abs() < 2.5).all()  # PairwiseGP's z clamp (±3) does not bind
        assert torch.allclose(po.mean, pr.mean, atol=1e-6)
        assert torch.allclose(po.covariance_matrix, pr.covariance_matrix, atol=1e-6)


def test_cospar_preset_matches_dense_grid_computation():
    grid = torch.stack(torch.meshgrid(*[torch.linspace(0, 1, 30, dtype=DT)] * 2, indexing="ij"), -1)
    grid = grid.reshape(900, 2)
    g = torch.Generator().manual_seed(0)
    visited = torch.randperm(900, generator=g)[:60]
    f_true = torch.sin(5 * grid[:, 0]) * torch.cos(4 * grid[:, 1])
    a = torch.randint(0, 60, (100,), generator=g)
    b = (a + torch.randint(1, 60, (100,), generator=g)) % 60
    pairs = torch.stack([a, b], -1)
    comps = torch.where(
        (f_true[visited[a]] > f_true[visited[b]]).unsqueeze(-1), pairs, pairs.flip(-1)
    )
    model = COSPAR_2D.make_model(grid[visited], comps)
    with torch.no_grad():
        post = model.posterior(grid)
        mean, cov = post.mean.squeeze(-1), post.covariance_matrix
    # independent dense computation over all 900 grid points (the reference model)
    K = 1e-4 * torch.exp(-0.5 * torch.cdist(grid, grid) ** 2 / 0.15**2) + 1e-5 * torch.eye(
        900, dtype=DT
    )
    Kinv = torch.linalg.inv(K)
    A = torch.zeros(100, 900, dtype=DT)
    A[torch.arange(100), visited[comps[:, 0]]] = 1.0
    A[torch.arange(100), visited[comps[:, 1]]] -= 1.0
    A = A / (2**0.5 * 0.01)
    lik = ProbitLikelihood()
    f = torch.zeros(900, dtype=DT)
    for _ in range(50):
        _, g1, g2 = lik.link_terms(A @ f)
        grad = -Kinv @ f + A.T @ g1
        f = f + torch.linalg.solve(Kinv + A.T @ torch.diag(g2) @ A, grad)
    cov_ref = torch.linalg.inv(Kinv + A.T @ torch.diag(lik.link_terms(A @ f)[2]) @ A)
    assert grad.abs().max() < 1e-8
    assert torch.allclose(mean, f, atol=1e-6 * 1e-2)  # values are O(1e-2)
    assert torch.allclose(cov, cov_ref, atol=1e-6 * 1e-4)  # variances are O(1e-4)
    rel = (mean - f).abs().max() / f.abs().max()
    assert rel < 1e-6


def test_batch_equals_loop_with_padding():
    X, comps = _data(15, 2, 20, batch=(3,))
    w = torch.ones(3, 20, dtype=DT)
    w[2, 12:] = 0.0
    comps[2, 12:] = torch.tensor([0, 0])  # padding rows may be self-pairs
    model = PreferenceGP(X, comps, weights=w, covar_module=_kernel(2)).eval()
    Xt = torch.rand(3, 7, 2, dtype=DT, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        post = model.posterior(Xt)
        assert post.mean.shape == (3, 7, 1)
        for b in range(3):
            keep = w[b] > 0
            single = PreferenceGP(X[b], comps[b, keep], covar_module=_kernel(2)).eval()
            ps = single.posterior(Xt[b])
            assert torch.allclose(post.mean[b], ps.mean, atol=1e-9)
            assert torch.allclose(post.covariance_matrix[b], ps.covariance_matrix, atol=1e-9)


def test_posterior_broadcasts_t_batches():
    X, comps = _data(12, 2, 15)
    model = PreferenceGP(X, comps).eval()
    with torch.no_grad():
        post = model.posterior(torch.rand(4, 5, 2, dtype=DT))
    assert post.mean.shape == (4, 5, 1)
    assert torch.isfinite(post.variance).all() and (post.variance > 0).all()


def test_condition_on_observations_is_a_new_warm_started_model():
    X, comps = _data(12, 2, 15)
    model = PreferenceGP(X, comps, covar_module=_kernel(2)).eval()
    Xt = torch.rand(6, 2, dtype=DT, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        before = model.posterior(Xt).mean.clone()
    X_new = torch.rand(3, 2, dtype=DT, generator=torch.Generator().manual_seed(3))
    Y_new = torch.tensor([[0, 1], [2, 1]])
    cond = model.condition_on_observations(X_new, Y_new)
    assert cond is not model and model.comparisons.shape == (15, 2)
    with torch.no_grad():
        assert torch.equal(model.posterior(Xt).mean, before)
        full = PreferenceGP(
            torch.cat([X, X_new]), torch.cat([comps, Y_new + 12]), covar_module=_kernel(2)
        ).eval()
        assert torch.allclose(cond.posterior(Xt).mean, full.posterior(Xt).mean, atol=1e-9)
    assert cond.laplace_state().num_iter <= full.laplace_state().num_iter
    with pytest.raises(UnsupportedError, match="long"):
        model.condition_on_observations(X_new, torch.rand(3, 1, dtype=DT))


def test_fantasize_with_pairwise_sampler():
    X, comps = _data(10, 2, 12)
    model = PreferenceGP(X, comps).eval()
    sampler = PairwiseSobolQMCNormalSampler(sample_shape=torch.Size([4]), seed=0)
    fant = model.fantasize(torch.rand(3, 2, dtype=DT), sampler)
    assert fant.batch_shape == (4,)
    with torch.no_grad():
        assert fant.posterior(torch.rand(5, 2, dtype=DT)).mean.shape == (4, 5, 1)


def test_botorch_acquisitions_run():
    X, comps = _data(20, 2, 25)
    model = PreferenceGP(X, comps).eval()
    eubo = AnalyticExpectedUtilityOfBestOption(pref_model=model)
    vals = eubo(torch.rand(8, 2, 2, dtype=DT))
    assert vals.shape == (8,) and torch.isfinite(vals).all()
    qeubo = qExpectedUtilityOfBestOption(pref_model=model)
    assert torch.isfinite(qeubo(torch.rand(4, 3, 2, dtype=DT))).all()
    bounds = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=DT)
    cand, val = optimize_acqf(eubo, bounds=bounds, q=2, num_restarts=2, raw_samples=16)
    assert cand.shape == (2, 2) and torch.isfinite(val)
    mps = MaxPosteriorSampling(model=model, replacement=True)
    pts = mps(torch.rand(50, 2, dtype=DT), num_samples=3)
    assert pts.shape == (3, 2)


def test_input_transform_normalize_equals_unit_inputs():
    X, comps = _data(15, 2, 20)
    lo, hi = torch.tensor([2.0, -5.0], dtype=DT), torch.tensor([4.0, 5.0], dtype=DT)
    Xs = lo + (hi - lo) * X
    bounds = torch.stack([lo, hi])
    a = PreferenceGP(X, comps, covar_module=_kernel(2)).eval()
    b = PreferenceGP(
        Xs, comps, covar_module=_kernel(2), input_transform=Normalize(2, bounds=bounds)
    ).eval()
    Xt = torch.rand(6, 2, dtype=DT)
    with torch.no_grad():
        assert torch.allclose(
            a.posterior(Xt).mean, b.posterior(lo + (hi - lo) * Xt).mean, atol=1e-10
        )


def test_posterior_is_differentiable_in_X():
    X, comps = _data(12, 2, 15)
    model = PreferenceGP(X, comps).eval()
    Xt = torch.rand(4, 2, dtype=DT, requires_grad=True)
    model.posterior(Xt).mean.sum().backward()
    assert Xt.grad is not None and torch.isfinite(Xt.grad).all()


def test_no_comparisons_gives_the_prior():
    X = torch.rand(3, 2, dtype=DT)
    model = PreferenceGP(X, torch.zeros(0, 2, dtype=torch.long), covar_module=_kernel(2)).eval()
    with torch.no_grad():
        post = model.posterior(X)
    assert torch.allclose(post.mean, torch.zeros(3, 1, dtype=DT))
    assert torch.allclose(post.variance.squeeze(-1), torch.full((3,), 1.5, dtype=DT))


@pytest.mark.parametrize(
    ("X", "comps", "match"),
    [
        (torch.tensor([[0.1], [float("nan")]], dtype=DT), torch.tensor([[0, 1]]), "NaN"),
        (torch.tensor([[0.1], [float("inf")]], dtype=DT), torch.tensor([[0, 1]]), "NaN or inf"),
        (torch.rand(3, dtype=DT), torch.tensor([[0, 1]]), "batch_shape x n x d"),
        (torch.zeros(0, 2, dtype=DT), torch.zeros(0, 2, dtype=torch.long), "at least 1"),
        (torch.rand(3, 1, dtype=DT), torch.tensor([[0, 3]]), r"\[0, 3\)"),
        (torch.rand(3, 1, dtype=DT), torch.tensor([[-1, 0]]), r"\[0, 3\)"),
        (torch.rand(3, 1, dtype=DT), torch.tensor([[1, 1]]), "itself"),
        (torch.rand(3, 1, dtype=DT), torch.tensor([[0.0, 1.0]]), "long"),
        (torch.rand(3, 1, dtype=DT), torch.tensor([[0, 1, 2]]), "m x 2"),
        (torch.tensor([[0, 1]]), torch.tensor([[0, 1]]), "floating"),
    ],
)
def test_bad_input_raises(X, comps, match):
    with pytest.raises(InputDataError, match=match):
        PreferenceGP(X, comps)


def test_bad_posterior_input_raises():
    model = PreferenceGP(torch.rand(4, 2, dtype=DT), torch.tensor([[0, 1]])).eval()
    with pytest.raises(InputDataError, match="x 2"):
        model.posterior(torch.rand(3, 3, dtype=DT))
    with pytest.raises(InputDataError, match="NaN"):
        model.posterior(torch.tensor([[0.0, float("nan")]], dtype=DT))


def test_float32_warns():
    with pytest.warns(InputDataWarning, match="float32"):
        PreferenceGP(torch.rand(4, 2), torch.tensor([[0, 1]]))


def test_cache_notices_hyperparameters_written_through_data():
    X, comps = _data(10, 2, 8)
    model = PreferenceGP(X, comps).eval()
    with torch.no_grad():
        model.posterior(X[:3])
        model.covar_module.outputscale = 40.0  # GPyTorch writes through .data
        after = model.posterior(X[:3]).mean
    fresh = PreferenceGP(X, comps)
    fresh.covar_module.outputscale = 40.0
    with torch.no_grad():
        assert torch.allclose(after, fresh.eval().posterior(X[:3]).mean, atol=1e-8)


def test_warm_state_of_the_leading_comparisons_gives_the_same_model():
    X, comps = _data(30, 2, 40, seed=4)
    Xt = torch.rand(7, 2, dtype=DT, generator=torch.Generator().manual_seed(5))
    old = PreferenceGP(X, comps[:37], covar_module=_kernel(2)).eval()
    state = old.laplace_state()
    init = torch.cat([state.beta, torch.zeros(3, dtype=DT)])
    cache = CandidateCache(warm_state=state)
    warm = PreferenceGP(X, comps, covar_module=_kernel(2), warm_start=init, candidates=cache).eval()
    fresh = PreferenceGP(X, comps, covar_module=_kernel(2)).eval()
    with torch.no_grad():
        pw, pf = warm.posterior(Xt), fresh.posterior(Xt)
        assert torch.allclose(pw.mean, pf.mean, atol=1e-9)
        assert torch.allclose(pw.variance, pf.variance, atol=1e-9)
    assert warm.laplace_state().num_iter < fresh.laplace_state().num_iter
    assert old.laplace_state() is state  # the old model is untouched


def test_condition_on_observations_keeps_the_learned_input_transform():
    # the new model uses the bounds learned on the original data (as BoTorch), not
    # bounds refitted to the new points
    X, comps = _data(10, 2, 12)
    model = PreferenceGP(X, comps, nugget=0.0, input_transform=Normalize(2)).eval()
    X_new = torch.tensor([[2.0, -1.0], [0.5, 0.5]], dtype=DT)
    cond = model.condition_on_observations(X_new, torch.tensor([[0, 1]]))
    assert torch.equal(cond.input_transform.coefficient, model.input_transform.coefficient)
    fixed = Normalize(2, bounds=torch.stack([X.amin(0), X.amax(0)]))
    full = PreferenceGP(
        torch.cat([X, X_new]),
        torch.cat([comps, torch.tensor([[10, 11]])]),
        nugget=0.0,
        input_transform=fixed,
    ).eval()
    Xt = torch.rand(5, 2, dtype=DT)
    with torch.no_grad():
        assert torch.allclose(cond.posterior(Xt).mean, full.posterior(Xt).mean, atol=1e-8)


def test_condition_on_observations_refuses_bad_input():
    X, comps = _data(8, 2, 10)
    model = PreferenceGP(X, comps).eval()
    with pytest.raises(InputDataError, match=r"\[0, 2\)"):  # -1 is not a new point
        model.condition_on_observations(torch.rand(2, 2, dtype=DT), torch.tensor([[-1, 0]]))
    with pytest.raises(InputDataError, match="x 2"):
        model.condition_on_observations(torch.rand(2, 3, dtype=DT), torch.tensor([[1, 0]]))
    with pytest.raises(UnsupportedError, match="long"):
        model.condition_on_observations(torch.rand(2, 2, dtype=DT), torch.tensor([[True, False]]))
    with pytest.raises(InputDataError, match="weights must have shape"):
        model.condition_on_observations(
            torch.rand(2, 2, dtype=DT), torch.tensor([[0, 1]]), weights=torch.ones(3, dtype=DT)
        )
    with pytest.raises(InputDataError, match="kinds must be integer"):
        model.condition_on_observations(
            torch.rand(2, 2, dtype=DT), torch.tensor([[0, 1]]), kinds=torch.tensor([0.5])
        )


def test_fit_without_comparisons_gives_the_prior_mode():
    from botorch.fit import fit_gpytorch_mll

    from prefopt.models import LaplaceMarginalLogLikelihood, prefopt_kernel

    model = PreferenceGP(
        torch.rand(5, 2, dtype=DT),
        torch.zeros(0, 2, dtype=torch.long),
        covar_module=prefopt_kernel(2),
    )
    fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model))
    # prefopt_kernel's outputscale prior Gamma(2, 0.2) has its mode at 5
    assert abs(float(model.covar_module.outputscale.detach()) - 5.0) < 1e-3


def test_posterior_takes_the_models_dtype():
    X, comps = _data(8, 2, 10)
    with pytest.warns(InputDataWarning):
        m32 = PreferenceGP(X.float(), comps).eval()
    with torch.no_grad():
        post = m32.posterior(torch.rand(3, 2, dtype=DT))
    assert post.mean.dtype == torch.float32 and torch.isfinite(post.variance).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"weights": torch.ones(2, dtype=DT)}, r"weights must have shape \(3,\)"),
        ({"kinds": torch.zeros(5, dtype=torch.long)}, r"kinds must have shape \(3,\)"),
        ({"kinds": torch.tensor([0.9, 0.0, 0.0])}, "integer"),
        ({"weights": torch.ones(3, dtype=torch.bool)}, "numeric"),
        ({"nugget": float("inf")}, "finite"),
        ({"nugget": -1.0}, "finite float >= 0"),
    ],
)
def test_bad_weights_kinds_and_nugget(kwargs, match):
    with pytest.raises(InputDataError, match=match):
        PreferenceGP(torch.rand(6, 2, dtype=DT), torch.tensor([[0, 1], [2, 3], [4, 5]]), **kwargs)


def test_a_candidate_prior_is_dropped_when_the_hyperparameters_change():
    g = torch.Generator().manual_seed(0)
    C = torch.rand(30, 2, dtype=DT, generator=g)
    comps = torch.tensor([[0, 1], [2, 3], [4, 5], [6, 7], [8, 9]])
    base = PreferenceGP(C[:10], comps)
    cache = CandidateCache.for_candidates(base, C)
    model = PreferenceGP(C[:10], comps, candidates=cache).eval()
    model.candidate_mean()
    model.covar_module.outputscale = 20.0
    model.covar_module.base_kernel.lengthscale = 0.1
    fresh = copy.deepcopy(model)
    with pytest.warns(InputDataWarning, match="no longer used"), torch.no_grad():
        mean = model.posterior(C).mean
    with pytest.raises(InputDataError, match="no candidate prior"):
        model.candidate_mean()
    ref = PreferenceGP(C[:10], comps, covar_module=fresh.covar_module).eval()
    with torch.no_grad():
        assert torch.allclose(mean, ref.posterior(C).mean, atol=1e-10)


def test_preset_values_are_exact_and_lengthscale_zero_is_a_delta_kernel():
    from prefopt.models import KroneckerDeltaKernel, default_covar_module, prefopt_kernel
    from prefopt.models.presets import DPS_GP_PREFERENCE

    k = COSPAR_2D.covar_module(2)
    assert float(k.base_kernel.lengthscale.detach()) == 0.15
    assert abs(float(k.outputscale.detach()) - 1e-4) < 1e-19
    assert float(prefopt_kernel(2).outputscale.detach()) == 4.0
    assert abs(float(default_covar_module(2).outputscale.detach()) - 1.0) < 1e-6  # PairwiseGP's
    X = torch.rand(6, 3, dtype=DT)
    model = DPS_GP_PREFERENCE.make_model(X, torch.tensor([[0, 1], [2, 3]]))
    assert isinstance(model.covar_module.base_kernel, KroneckerDeltaKernel)
    with torch.no_grad():
        post = model.posterior(X)
    mean, var = post.mean.squeeze(-1), post.variance.squeeze(-1)
    # independent utilities: points 4, 5 keep the prior, each pair is symmetric
    assert torch.allclose(mean[4:], torch.zeros(2, dtype=DT))
    assert torch.allclose(var[4:], torch.full((2,), 1.0 + 1e-3, dtype=DT))
    assert mean[0] > 0 and torch.allclose(mean[0], -mean[1]) and torch.allclose(mean[2], -mean[3])


def test_from_data_equals_the_direct_constructor() -> None:
    from prefopt.data import PreferenceData
    from prefopt.exceptions import InputDataError

    g = torch.Generator().manual_seed(11)
    X = torch.rand(7, 2, dtype=torch.float64, generator=g)
    comps = torch.tensor([[0, 1], [2, 3], [4, 5], [6, 0]])
    weights = torch.tensor([1.0, 0.5, 2.0, 1.0], dtype=torch.float64)
    kinds = torch.tensor([0, 1, 0, 1])
    data = PreferenceData(X, comps, weights=weights, kinds=kinds)
    from prefopt.models.likelihoods import LogisticLikelihood

    a = PreferenceGP.from_data(data, likelihood=LogisticLikelihood(noise=0.5, coactive_noise=1.0))
    b = PreferenceGP(
        X,
        comps,
        likelihood=LogisticLikelihood(noise=0.5, coactive_noise=1.0),
        weights=weights,
        kinds=kinds,
    )
    assert torch.equal(a.datapoints, b.datapoints)
    assert torch.equal(a.weights, b.weights) and torch.equal(a.kinds, b.kinds)
    Xt = torch.rand(5, 2, dtype=torch.float64, generator=g)
    torch.testing.assert_close(a.posterior(Xt).mean, b.posterior(Xt).mean, rtol=0, atol=0)
    torch.testing.assert_close(a.posterior(Xt).variance, b.posterior(Xt).variance, rtol=0, atol=0)
    with pytest.raises(InputDataError, match="weights"):
        PreferenceGP.from_data(data, weights=weights)
