"""AnswerGP: one Laplace model over strict, tie, graded and label rows."""

from __future__ import annotations

import warnings

import pytest
import torch
from botorch.acquisition.preference import (
    AnalyticExpectedUtilityOfBestOption,
    qExpectedUtilityOfBestOption,
)
from botorch.fit import fit_gpytorch_mll
from botorch.optim import optimize_acqf

from prefopt.data import AnswerType, PreferenceData
from prefopt.exceptions import InputDataError
from prefopt.models import LaplaceMarginalLogLikelihood, PreferenceGP
from prefopt.models.answer_gp import AnswerGP
from prefopt.models.ordinal import AnswerLikelihood
from prefopt.models.presets import GPPreset

f64 = torch.float64
S, T, G, C, L = (int(a) for a in AnswerType)


def _kernel(lengthscale: float = 0.4):
    return GPPreset("test", 1.0, lengthscale, 1e-6, 0.5, "probit").covar_module(1)


def _lik(**kw: object) -> AnswerLikelihood:
    opts: dict = dict(band=0.4, grade_gap=0.6, thresholds=[-1.0, 0.0, 1.0], label_noise=0.5)
    opts.update(kw)
    return AnswerLikelihood("probit", noise=0.5, **opts)


def _mixed(seed: int = 0, n: int = 8, m: int = 12):
    """Random rows of every type on ``n`` 1-D points."""
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 1, dtype=f64, generator=g)
    first = torch.randint(0, n, (m,), generator=g)
    second = (first + torch.randint(1, n, (m,), generator=g)) % n
    answers = torch.randint(0, 5, (m,), generator=g)
    comps = torch.stack([first, torch.where(answers == L, first, second)], -1)
    levels = torch.randint(0, 4, (m,), generator=g)
    return X, comps, answers, levels


def test_laplace_moments_agree_with_numerical_integration():
    # Tolerance: the exact posterior of three latent values by an 81^3 quadrature on
    # [-6, 6]^3 prior standard deviations (equal to a 121^3 one to 1e-4). Laplace's mean is the
    # mode: a top label (one-sided interval) skews the posterior, and the mode sits
    # about a tenth of a prior sd from the mean; its curvature misses ~10% of the
    # variance. So: means within 0.1 (prior sd 1), variances within 15%.
    X = torch.tensor([[0.1], [0.5], [0.9]], dtype=f64)
    comps = torch.tensor([[0, 1], [2, 1], [0, 0], [2, 2], [1, 1]])
    answers, levels = torch.tensor([T, S, L, L, L]), torch.tensor([0, 0, 2, 3, 1])
    model = AnswerGP(
        X, comps, answers=answers, levels=levels, likelihood=_lik().fix(), covar_module=_kernel()
    ).eval()
    with torch.no_grad():
        post = model.posterior(X)
        mean, var = post.mean.squeeze(-1), post.variance.squeeze(-1)
        chol = torch.linalg.cholesky(model.prior_covariance(X, X))
        grid = torch.linspace(-6.0, 6.0, 81, dtype=f64)
        E = torch.stack(torch.meshgrid(grid, grid, grid, indexing="ij"), -1).reshape(-1, 3)
        F = E @ chol.T
        log_w = -0.5 * E.square().sum(-1)
        log_w = log_w + model._link().link_terms(model._observations().apply(F))[0].sum(-1)
        w = torch.softmax(log_w, 0)
        q_mean = (w.unsqueeze(-1) * F).sum(0)
        q_var = (w.unsqueeze(-1) * (F - q_mean).square()).sum(0)
    torch.testing.assert_close(mean, q_mean, rtol=0, atol=0.1)
    torch.testing.assert_close(var, q_var, rtol=0.15, atol=0)


def test_zero_band_model_equals_the_strict_model_with_ties_dropped():
    X, comps, answers, _ = _mixed(1)
    pair = answers != L
    comps, answers = comps[pair], torch.where(answers[pair] == T, T, S)
    ours = AnswerGP(
        X, comps, answers=answers, likelihood=AnswerLikelihood(noise=0.5), covar_module=_kernel()
    ).eval()
    strict = PreferenceGP(
        X,
        comps,
        weights=(answers != T).to(f64),
        likelihood=AnswerLikelihood(noise=0.5).base,
        covar_module=_kernel(),
    ).eval()
    Xt = torch.linspace(0, 1, 7, dtype=f64).unsqueeze(-1)
    with torch.no_grad():
        a, b = ours.posterior(Xt), strict.posterior(Xt)
        torch.testing.assert_close(a.mean, b.mean, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(a.variance, b.variance, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(
            ours.log_marginal_likelihood(), strict.log_marginal_likelihood(), rtol=1e-9, atol=1e-9
        )


@pytest.mark.parametrize(
    "kw",
    [
        {"band": 1e-8},
        {"band": 1e3, "grade_gap": 1e3},
        {"thresholds": [-1e-6, 0.0, 1e-6]},
        {"thresholds": [-500.0, 0.0, 500.0], "label_noise": 1e-3},
    ],
)
def test_newton_converges_at_extreme_bands_and_thresholds(kw):
    X, comps, answers, levels = _mixed(2)
    model = AnswerGP(
        X, comps, answers=answers, levels=levels, likelihood=_lik(**kw), covar_module=_kernel()
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        state = model.laplace_state()
    assert state.converged
    assert torch.isfinite(state.beta).all() and torch.isfinite(model.log_marginal_likelihood())


def test_newton_converges_with_every_row_a_tie_and_with_labels_only():
    X = torch.rand(6, 1, dtype=f64, generator=torch.Generator().manual_seed(3))
    ties = torch.tensor([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 0]])
    labels = torch.arange(6).unsqueeze(-1).expand(6, 2)
    for comps, answers in ((ties, torch.full((6,), T)), (labels, torch.full((6,), L))):
        model = AnswerGP(
            X,
            comps,
            answers=answers,
            levels=torch.tensor([0, 1, 2, 3, 3, 0]),
            likelihood=_lik(),
            covar_module=_kernel(),
        ).eval()
        state = model.laplace_state()
        assert state.converged and torch.isfinite(state.beta).all()
        assert torch.isfinite(model.posterior(X).variance).all()
    # all ties: the mode is flat (every value equal, here 0)
    model = AnswerGP(
        X, ties, answers=torch.full((6,), T), likelihood=_lik(), covar_module=_kernel()
    )
    torch.testing.assert_close(model.posterior(X).mean.detach(), torch.zeros(6, 1, dtype=f64))


def test_batch_equals_loop():
    parts = [_mixed(s) for s in range(3)]
    X, comps, answers, levels = (torch.stack(t) for t in zip(*parts))
    batched = AnswerGP(
        X, comps, answers=answers, levels=levels, likelihood=_lik(), covar_module=_kernel()
    ).eval()
    Xt = torch.linspace(0, 1, 5, dtype=f64).unsqueeze(-1)
    with torch.no_grad():
        pb = batched.posterior(Xt)
        eb = batched.log_marginal_likelihood()
        for i, (x, c, a, lv) in enumerate(parts):
            one = AnswerGP(
                x, c, answers=a, levels=lv, likelihood=_lik(), covar_module=_kernel()
            ).eval()
            p = one.posterior(Xt)
            torch.testing.assert_close(pb.mean[i], p.mean, rtol=1e-8, atol=1e-10)
            torch.testing.assert_close(pb.variance[i], p.variance, rtol=1e-8, atol=1e-10)
            torch.testing.assert_close(eb[i], one.log_marginal_likelihood(), rtol=1e-9, atol=1e-9)


def test_evidence_gradient_matches_finite_differences_in_the_likelihood_hyperparameters():
    X, comps, answers, levels = _mixed(4, m=16)
    lik = _lik()
    model = AnswerGP(
        X, comps, answers=answers, levels=levels, likelihood=lik, covar_module=_kernel()
    )
    model.newton_tol = 1e-13
    params = [lik.raw_band, lik.raw_gap, lik.raw_first, lik.raw_steps, lik.raw_label_noise]
    grads = torch.autograd.grad(model.log_marginal_likelihood(), params)
    h = 1e-6
    for p, g in zip(params, grads):
        for j in range(p.numel()):
            with torch.no_grad():
                p.view(-1)[j] += h
                up = model.log_marginal_likelihood()
                p.view(-1)[j] -= 2 * h
                down = model.log_marginal_likelihood()
                p.view(-1)[j] += h
            fd = (up - down) / (2 * h)
            torch.testing.assert_close(g.view(-1)[j], fd, rtol=1e-4, atol=1e-6)


def test_fit_gpytorch_mll_fits_band_and_thresholds_and_raises_the_evidence():
    X, comps, answers, levels = _mixed(5, m=20)
    lik = _lik(band=0.05)
    model = AnswerGP(
        X, comps, answers=answers, levels=levels, likelihood=lik, covar_module=_kernel()
    )
    mll = LaplaceMarginalLogLikelihood(model)
    before = mll().item()
    band = lik.band.item()
    fit_gpytorch_mll(mll)
    assert mll().item() > before
    assert lik.band.item() != band
    assert bool((lik.thresholds[1:] > lik.thresholds[:-1]).all())


def test_botorch_acquisitions_run_on_a_model_with_ties_and_labels():
    X, comps, answers, levels = _mixed(6)
    model = AnswerGP(
        X, comps, answers=answers, levels=levels, likelihood=_lik(), covar_module=_kernel()
    ).eval()
    bounds = torch.tensor([[0.0], [1.0]], dtype=f64)
    eubo = AnalyticExpectedUtilityOfBestOption(pref_model=model)
    value = eubo(torch.rand(4, 2, 1, dtype=f64, generator=torch.Generator().manual_seed(0)))
    assert value.shape == (4,) and torch.isfinite(value).all()
    cand, _ = optimize_acqf(eubo, bounds, q=2, num_restarts=2, raw_samples=16)
    assert cand.shape == (2, 1)
    qeubo = qExpectedUtilityOfBestOption(pref_model=model)
    cand, val = optimize_acqf(qeubo, bounds, q=2, num_restarts=2, raw_samples=16)
    assert cand.shape == (2, 1) and torch.isfinite(val)


def test_condition_on_observations_keeps_the_answer_types():
    X, comps, answers, levels = _mixed(7)
    model = AnswerGP(
        X, comps, answers=answers, levels=levels, likelihood=_lik(), covar_module=_kernel()
    ).eval()
    model.laplace_state()
    new = model.condition_on_observations(
        torch.rand(2, 1, dtype=f64), torch.tensor([[0, 1]]), answers=torch.tensor([T])
    )
    assert new.answers.tolist() == [*answers.tolist(), T]
    assert new.levels[:-1].tolist() == levels.tolist()
    assert new.laplace_state().converged


def test_from_data_reads_every_answer_type():
    X = torch.rand(4, 1, dtype=f64, generator=torch.Generator().manual_seed(8))
    data = PreferenceData(X).append_tie(0, 1).append_label(2, 3)
    data = data.append_answer(3, 0, AnswerType.CLEAR)
    model = AnswerGP.from_data(data, likelihood=_lik(), covar_module=_kernel())
    assert model.answers.tolist() == [T, L, C]
    assert model.levels.tolist() == [0, 3, 0]
    assert model.laplace_state().converged


def test_bad_rows_raise_input_data_error():
    X = torch.rand(3, 1, dtype=f64)
    with pytest.raises(InputDataError, match="itself"):
        AnswerGP(X, torch.tensor([[1, 1]]), answers=torch.tensor([T]), likelihood=_lik())
    with pytest.raises(InputDataError, match="label row"):
        AnswerGP(X, torch.tensor([[0, 1]]), answers=torch.tensor([L]), likelihood=_lik())
    with pytest.raises(InputDataError, match="levels"):
        AnswerGP(
            X,
            torch.tensor([[0, 0]]),
            answers=torch.tensor([L]),
            levels=torch.tensor([4]),
            likelihood=_lik(),
        )
    with pytest.raises(InputDataError, match="AnswerType"):
        AnswerGP(X, torch.tensor([[0, 1]]), answers=torch.tensor([7]), likelihood=_lik())
    with pytest.raises(InputDataError, match="AnswerLikelihood"):
        AnswerGP(X, torch.tensor([[0, 1]]), likelihood=AnswerLikelihood().base)  # type: ignore[arg-type]


def test_answer_gp_and_its_likelihood_are_exported_from_prefopt_models():
    import prefopt.models as models

    assert models.AnswerGP is AnswerGP and models.AnswerLikelihood is AnswerLikelihood
    assert {"AnswerGP", "AnswerLikelihood"} <= set(models.__all__)


@pytest.mark.parametrize("batched", [False, True])
def test_joint_samples_have_the_posterior_moments_of_a_model_with_labels(batched):
    """Pathwise draws (CoSpar's, LineCoSpar's) observe label rows as labels, not as pairs."""
    from prefopt.models.sampling import joint_samples

    X, comps, answers, levels = _mixed(2)
    answers[:4] = L  # several label rows
    comps[:4, 1] = comps[:4, 0]
    model = AnswerGP(
        X, comps, answers=answers, levels=levels, likelihood=_lik(), covar_module=_kernel()
    ).eval()
    cand = torch.linspace(0, 1, 7, dtype=f64).unsqueeze(-1)
    cand = torch.cat([cand, X])  # the datapoints are candidates too
    gen = torch.Generator().manual_seed(0)
    if batched:  # a batch of one run, candidates with a mask (LineCoSpar's path)
        model = AnswerGP(
            X[None],
            comps[None],
            answers=answers[None],
            levels=levels[None],
            likelihood=_lik(),
            covar_module=_kernel(),
        ).eval()
        f = joint_samples(
            model,
            cand.unsqueeze(0),
            40000,
            generator=gen,
            candidate_mask=torch.ones(1, len(cand), dtype=torch.bool),
        )[:, 0]
    else:
        f = joint_samples(model, cand, 40000, generator=gen)
    with torch.no_grad():
        post = model.posterior(cand)
    mean, cov = post.mean.squeeze(-1).reshape(-1), post.covariance_matrix.reshape(len(cand), -1)
    torch.testing.assert_close(f.mean(0), mean, rtol=0, atol=0.03)
    torch.testing.assert_close(f.T.cov(), cov, rtol=0, atol=0.03)
