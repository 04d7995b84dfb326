from __future__ import annotations

import pytest
import torch
from botorch.acquisition import PosteriorMean
from botorch.acquisition.preference import (
    AnalyticExpectedUtilityOfBestOption,
    qExpectedUtilityOfBestOption,
)
from botorch.generation.sampling import MaxPosteriorSampling
from botorch.models.deterministic import GenericDeterministicModel
from botorch.optim import optimize_acqf
from botorch.sampling.normal import SobolQMCNormalSampler
from botorch.sampling.pairwise_samplers import PairwiseSobolQMCNormalSampler
from linear_operator.operators import RootLinearOperator

from prefopt.exceptions import InputDataError, InputDataWarning, UnsupportedError
from prefopt.models.likelihoods import LogisticLikelihood, ProbitLikelihood
from prefopt.models.linear.posterior import (
    bayesian_linear_regression,
    bayesian_logistic_regression,
    gp_regression_credit,
)
from prefopt.models.linear.utility import (
    BayesianLinearRegressionUtility,
    BayesianLogisticUtility,
    GPRegressionCreditUtility,
)

D = torch.float64
CLASSES = [
    BayesianLinearRegressionUtility,
    BayesianLogisticUtility,
    GPRegressionCreditUtility,
]
BOUNDS = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=D)


def _data(batch=(), n=10, d=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(*batch, n, d, generator=g, dtype=D)
    true = torch.tensor([1.0, -2.0, 0.5], dtype=D)[:d]
    pairs = torch.stack([torch.arange(0, n - 1), torch.arange(1, n)], -1)  # n-1 x 2
    u = X @ true
    first = u[..., pairs[:, 0]] >= u[..., pairs[:, 1]]
    comps = torch.where(first.unsqueeze(-1), pairs, pairs.flip(-1))
    return X, comps


def test_models_match_their_kernels():
    X, c = _data()
    rows = X[c[:, 0]] - X[c[:, 1]]
    expected = {
        BayesianLinearRegressionUtility: bayesian_linear_regression(
            rows, torch.full((9,), 0.5, dtype=D)
        ),
        BayesianLogisticUtility: bayesian_logistic_regression(rows),
        GPRegressionCreditUtility: gp_regression_credit(
            torch.cat([X[c[:, 0]], X[c[:, 1]]]),
            torch.cat([torch.full((9,), 0.5), torch.full((9,), -0.5)]).to(D),
        ),
    }
    for cls, post in expected.items():
        m = cls(X, c)
        assert torch.allclose(m.weight_posterior.mean, post.mean, atol=1e-10)
        assert torch.allclose(m.weight_posterior.covariance, post.covariance, atol=1e-12)


@pytest.mark.parametrize("cls", CLASSES)
def test_posterior_is_weight_space_gaussian(cls):
    X, c = _data()
    m = cls(X, c)
    Z = torch.rand(4, 6, 3, generator=torch.Generator().manual_seed(1), dtype=D)
    post = m.posterior(Z)
    assert post.mean.shape == (4, 6, 1)
    assert isinstance(post.distribution.lazy_covariance_matrix, RootLinearOperator)
    assert post.base_sample_shape[-1] == 3
    w = m.weight_posterior
    assert torch.allclose(post.mean.squeeze(-1), Z @ w.mean)
    assert torch.allclose(post.covariance_matrix, Z @ w.covariance @ Z.mT, atol=1e-12)


@pytest.mark.parametrize("cls", CLASSES)
def test_one_base_sample_is_one_linear_function(cls):
    X, c = _data()
    m = cls(X, c)
    g = torch.Generator().manual_seed(2)
    Z1 = torch.rand(5, 3, generator=g, dtype=D)
    Z2 = torch.rand(7, 3, generator=g, dtype=D)
    base = torch.randn(8, 3, generator=g, dtype=D)
    w = m.weight_posterior
    r = w.mean + base @ w.scale_tril.T  # 8 x p weight draws
    for Z in (Z1, Z2):
        s = m.posterior(Z).rsample_from_base_samples(torch.Size([8]), base)
        assert torch.allclose(s.squeeze(-1), r @ Z.T, atol=1e-12)


@pytest.mark.parametrize("cls", CLASSES)
def test_posterior_moments_match_sampled_weights(cls):
    X, c = _data()
    m = cls(X, c)
    Z = torch.rand(4, 3, generator=torch.Generator().manual_seed(3), dtype=D)
    r = m.weight_posterior.sample(20000, generator=torch.Generator().manual_seed(4))
    u = r @ Z.T  # 20000 x 4
    post = m.posterior(Z)
    sd = post.variance.squeeze(-1).sqrt()
    assert ((u.mean(0) - post.mean.squeeze(-1)).abs() < 0.05 * sd).all()
    assert torch.allclose(u.std(0), sd, rtol=0.03)


@pytest.mark.parametrize("cls", CLASSES)
def test_batch_equals_loop_and_padding(cls):
    X, c = _data(batch=(2, 3))
    w = torch.ones(2, 3, 9, dtype=D)
    m = cls(X, c, w)
    assert m.batch_shape == (2, 3)
    pad_c = torch.cat([c, torch.tensor([[0, 5], [3, 3]]).expand(2, 3, 2, 2)], -2)
    padded = cls(X, pad_c, torch.cat([w, torch.zeros(2, 3, 2, dtype=D)], -1))
    Z = torch.rand(5, 3, generator=torch.Generator().manual_seed(5), dtype=D)
    post = m.posterior(Z)
    assert torch.allclose(padded.posterior(Z).mean, post.mean, atol=1e-10)
    for i in range(2):
        for j in range(3):
            one = cls(X[i, j], c[i, j]).posterior(Z)
            assert torch.allclose(post.mean[i, j], one.mean, atol=1e-10)
            assert torch.allclose(post.covariance_matrix[i, j], one.covariance_matrix, atol=1e-12)


def test_feature_map_module():
    X, c = _data()
    fm = torch.nn.Linear(3, 2, bias=False).to(D)
    m = BayesianLogisticUtility(X, c, feature_map=fm)
    rows = fm(X[c[:, 0]]) - fm(X[c[:, 1]])
    post = bayesian_logistic_regression(rows.detach())
    assert torch.allclose(m.weight_mean.detach(), post.mean, atol=1e-10)
    assert m.posterior(X[:4]).base_sample_shape[-1] == 2


def test_gpr_label_convention_invariant_to_comparison_order():
    X, c = _data()
    a = GPRegressionCreditUtility(X, c)
    b = GPRegressionCreditUtility(X, c.flip(0))
    assert torch.allclose(a.weight_mean, b.weight_mean, atol=1e-10)
    # winners score above losers in the posterior mean
    u = a.posterior(X).mean.squeeze(-1)
    assert (u[c[:, 0]] > u[c[:, 1]]).float().mean() > 0.8


def test_logistic_kinds_use_coactive_noise():
    X, c = _data()
    lik = LogisticLikelihood(noise=1.0, coactive_noise=4.0)
    kinds = torch.ones(9, dtype=torch.long)
    a = BayesianLogisticUtility(X, c, kinds=kinds, likelihood=lik)
    b = BayesianLogisticUtility(X / 4.0, c)
    assert torch.allclose(a.weight_mean, b.weight_mean, atol=1e-9)
    assert torch.allclose(a.weight_scale_tril, b.weight_scale_tril, atol=1e-9)


@pytest.mark.parametrize("cls", CLASSES)
def test_botorch_acquisitions_run(cls):
    X, c = _data()
    m = cls(X, c)
    pairs = torch.rand(6, 2, 3, generator=torch.Generator().manual_seed(6), dtype=D)
    eubo = AnalyticExpectedUtilityOfBestOption(m)(pairs)
    sampler = SobolQMCNormalSampler(torch.Size([4096]), seed=0)
    qeubo = qExpectedUtilityOfBestOption(m, sampler=sampler)(pairs)
    assert torch.isfinite(eubo).all()
    assert torch.allclose(eubo, qeubo, atol=0.02 * eubo.abs().max().item())
    cand, val = optimize_acqf(
        AnalyticExpectedUtilityOfBestOption(m),
        BOUNDS,
        q=2,
        num_restarts=2,
        raw_samples=32,
    )
    assert cand.shape == (2, 3) and torch.isfinite(val)
    chosen = MaxPosteriorSampling(m, replacement=False)(torch.rand(40, 3, dtype=D), num_samples=2)
    assert chosen.shape == (2, 3)


@pytest.mark.parametrize("cls", CLASSES)
def test_sample_utility_is_a_reproducible_deterministic_model(cls):
    X, c = _data()
    m = cls(X, c)
    s1 = m.sample_utility(generator=torch.Generator().manual_seed(7))
    s2 = m.sample_utility(generator=torch.Generator().manual_seed(7))
    assert isinstance(s1, GenericDeterministicModel)
    Z = torch.rand(5, 3, dtype=D)
    r = m.weight_posterior.sample(1, generator=torch.Generator().manual_seed(7))[0]
    assert torch.allclose(s1(Z), (Z @ r).unsqueeze(-1))
    assert torch.equal(s1(Z), s2(Z))
    cand, _ = optimize_acqf(PosteriorMean(s1), BOUNDS, q=1, num_restarts=2, raw_samples=32)
    # a linear function is maximized at the box corner given by the signs of r
    assert torch.allclose(cand[0], (r > 0).to(D), atol=1e-6)


@pytest.mark.parametrize("cls", CLASSES)
def test_condition_on_observations(cls):
    X, c = _data()
    m = cls(X[:6], c[:5])
    before = m.weight_mean.clone()
    new = m.condition_on_observations(X[6:], c[6:] - 6)  # Y indexes the new points
    full = cls(X, torch.cat([c[:5], c[6:]]))
    assert torch.equal(m.weight_mean, before) and m.datapoints.shape == (6, 3)
    assert torch.allclose(new.weight_mean, full.weight_mean, atol=1e-9)
    assert torch.allclose(new.weight_scale_tril, full.weight_scale_tril, atol=1e-9)
    with pytest.raises(UnsupportedError, match="long comparison"):
        m.condition_on_observations(X[6:], torch.rand(3, 1, dtype=D))
    with pytest.raises(InputDataError, match=r"in \[0, 4\)"):
        m.condition_on_observations(X[6:], c[5:] - 6)  # -1: an old point, not allowed
    with pytest.raises(InputDataError, match="x 3"):
        m.condition_on_observations(X[6:, :2], c[6:] - 6)
    # weights and kinds of the new comparisons are honoured (weight 0: no information)
    padded = m.condition_on_observations(X[6:], c[6:] - 6, weights=torch.zeros(3, dtype=D))
    assert torch.equal(padded.weights[-3:], torch.zeros(3, dtype=D))
    assert torch.allclose(padded.weight_mean, m.weight_mean, atol=1e-9)
    kinds = torch.ones(3, dtype=torch.long)
    assert torch.equal(m.condition_on_observations(X[6:], c[6:] - 6, kinds=kinds).kinds[-3:], kinds)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # numpy use in BoTorch's sampler
@pytest.mark.parametrize("cls", CLASSES)
def test_fantasize_with_pairwise_sampler(cls):
    X, c = _data()
    m = cls(X, c)
    f = m.fantasize(X[:3] + 0.1, PairwiseSobolQMCNormalSampler(torch.Size([4]), seed=0))
    assert f.batch_shape == (4,)
    assert f.posterior(X[:2]).mean.shape == (4, 2, 1)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((torch.full((4, 3), float("nan"), dtype=D), torch.tensor([[0, 1]])), "NaN"),
        ((torch.rand(4, 3, dtype=D), torch.tensor([[0, 4]])), r"\[0, 4\)"),
        ((torch.rand(4, 3, dtype=D), torch.tensor([[1, 1]])), "itself"),
        ((torch.rand(4, 3, dtype=D), torch.tensor([[0.0, 1.0]])), "long"),
        ((torch.rand(4, 3, dtype=D), "[[0, 1]]"), "array-like"),
        (
            (
                torch.rand(4, 3, dtype=D),
                torch.tensor([[0, 1]]),
                -torch.ones(1, dtype=D),
            ),
            "weights",
        ),
        (
            (torch.rand(4, 3, dtype=D), torch.tensor([[0, 1]]), torch.ones(2, dtype=D)),
            "shape",
        ),
        (
            (
                torch.rand(4, 3, dtype=D),
                torch.tensor([[0, 1], [1, 2], [2, 3]]),
                torch.ones(2, dtype=D),
            ),
            "shape",
        ),
        ((torch.rand(4, 3, dtype=D), torch.tensor([0, 1])), "m x 2"),
    ],
)
@pytest.mark.parametrize("cls", CLASSES)
def test_bad_input(cls, args, match):
    with pytest.raises(InputDataError, match=match):
        cls(*args)


def test_bad_query_and_float32():
    X, c = _data()
    m = BayesianLinearRegressionUtility(X, c)
    with pytest.raises(InputDataError, match="batch_shape x q x 3"):
        m.posterior(torch.rand(2, 4, dtype=D))
    with pytest.warns(InputDataWarning, match="float32"):
        m32 = BayesianLogisticUtility(X.float(), c, likelihood=ProbitLikelihood())
    assert m32.weight_mean.dtype == D


def test_empty_data_gives_prior():
    m = BayesianLinearRegressionUtility(torch.zeros(0, 3, dtype=D))
    assert torch.allclose(m.weight_posterior.covariance, 10.0 * torch.eye(3, dtype=D))
    assert m.posterior(torch.rand(2, 3, dtype=D)).mean.abs().max() == 0


@pytest.mark.parametrize("cls", CLASSES)
def test_posterior_refuses_nan_and_unbatched_points(cls):
    X, c = _data()
    m = cls(X, c)
    with pytest.raises(InputDataError, match="NaN"):
        m.posterior(torch.full((2, 3), float("nan"), dtype=D))
    with pytest.raises(InputDataError, match="n x d"):
        m.posterior(torch.rand(3, dtype=D))


def test_posterior_variance_at_a_zero_feature_row_is_zero_without_a_warning():
    import warnings

    X, C = _data()[:2]
    model = BayesianLinearRegressionUtility(X, C)
    Xt = torch.cat([torch.zeros(1, X.shape[-1], dtype=D), X[:2]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # (GPyTorch's "negative variance" warning)
        var = model.posterior(Xt).variance.squeeze(-1)
    root = model.weight_scale_tril
    expected = ((Xt @ root) ** 2).sum(-1)  # the diagonal of Phi L L^T Phi^T
    assert var[0] == 0.0
    torch.testing.assert_close(var, expected)
