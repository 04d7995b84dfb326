from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import torch

from prefopt.exceptions import InputDataError, InputDataWarning
from prefopt.models.likelihoods import LogisticLikelihood, ProbitLikelihood
from prefopt.models.linear.posterior import (
    LinearPosterior,
    _root_of_inverse,
    bayesian_linear_regression,
    bayesian_logistic_regression,
    gp_regression_credit,
)

D = torch.float64


def _data(batch=(3,), m=20, p=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(*batch, m, p, generator=g, dtype=D)
    y = torch.randn(*batch, m, generator=g, dtype=D)
    return X, y


def _neg_log_post(r, X, w, lik, prior_cov, kinds=None):
    kinds = torch.zeros(X.shape[:-1], dtype=torch.long) if kinds is None else kinds
    z = X @ r / lik.scale(kinds)
    return 0.5 * r @ torch.linalg.solve(prior_cov, r) - (w * lik.link_terms(z)[0]).sum()


def test_root_of_inverse_is_lower_and_inverts():
    A = torch.randn(2, 5, 5, generator=torch.Generator().manual_seed(1), dtype=D)
    H = A @ A.mT + torch.eye(5, dtype=D)
    R = _root_of_inverse(H)
    assert torch.equal(R, R.tril())
    assert torch.allclose(R @ R.mT @ H, torch.eye(5, dtype=D).expand(2, 5, 5), atol=1e-10)


def test_blr_matches_dense_numpy_solve():
    X, y = _data()
    w = torch.rand(X.shape[:-1], generator=torch.Generator().manual_seed(2), dtype=D)
    post = bayesian_linear_regression(X, y, w, noise_std=0.5, prior_precision=0.1)
    for b in range(3):
        Xn, yn, wn = X[b].numpy(), y[b].numpy(), w[b].numpy()
        A = Xn.T @ (wn[:, None] * Xn) + 0.25 * 0.1 * np.eye(4)
        mu = np.linalg.solve(A, Xn.T @ (wn * yn))
        np.testing.assert_allclose(post.mean[b].numpy(), mu, atol=1e-10)
        np.testing.assert_allclose(post.covariance[b].numpy(), 0.25 * np.linalg.inv(A), atol=1e-12)
    assert torch.equal(post.scale_tril, post.scale_tril.tril())


def test_blr_empty_data_is_prior():
    post = bayesian_linear_regression(torch.zeros(0, 3, dtype=D), torch.zeros(0, dtype=D))
    assert torch.allclose(post.mean, torch.zeros(3, dtype=D))
    assert torch.allclose(post.covariance, 10.0 * torch.eye(3, dtype=D))


def test_gpr_matches_reference_function_space_formula():
    X, y = _data(m=6, p=5)  # fewer rows than features: the usual DPS regime early on
    post = gp_regression_credit(X, y)
    K = 0.101 * torch.eye(5, dtype=D)
    B = X @ K @ X.mT + 1e-5 * torch.eye(6, dtype=D)
    mu = (K @ X.mT @ torch.linalg.solve(B, y.unsqueeze(-1))).squeeze(-1)
    S = K - K @ X.mT @ torch.linalg.solve(B, X @ K) + 1e-7 * torch.eye(5, dtype=D)
    assert torch.allclose(post.mean, mu, atol=1e-9)
    assert torch.allclose(post.covariance, S, atol=1e-12)


def test_gpr_with_matrix_prior_equals_formula():
    X, y = _data(batch=(), m=4, p=3)
    A = torch.randn(3, 3, generator=torch.Generator().manual_seed(3), dtype=D)
    K = A @ A.T + 0.5 * torch.eye(3, dtype=D)
    post = gp_regression_credit(X, y, prior_cov=K, noise_var=0.1, jitter=0.0)
    B = X @ K @ X.T + 0.1 * torch.eye(4, dtype=D)
    assert torch.allclose(post.mean, K @ X.T @ torch.linalg.solve(B, y), atol=1e-10)
    S = K - K @ X.T @ torch.linalg.solve(B, X @ K)
    assert torch.allclose(post.covariance, S, atol=1e-10)


@pytest.mark.parametrize("lik", [LogisticLikelihood(noise=1.0), ProbitLikelihood(noise=0.7)])
def test_logistic_laplace_mode_and_hessian(lik):
    X, _ = _data(batch=(), m=30, p=4)
    w = torch.rand(30, generator=torch.Generator().manual_seed(4), dtype=D) + 0.5
    A = torch.randn(4, 4, generator=torch.Generator().manual_seed(5), dtype=D)
    S0 = A @ A.T + torch.eye(4, dtype=D)
    post = bayesian_logistic_regression(X, w, likelihood=lik, prior_cov=S0)
    r = post.mean.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(_neg_log_post(r, X, w, lik, S0), r)
    assert grad.abs().max() < 1e-8
    H = torch.autograd.functional.hessian(lambda t: _neg_log_post(t, X, w, lik, S0), post.mean)
    assert torch.allclose(post.covariance @ H, torch.eye(4, dtype=D), atol=1e-8)


def test_logistic_matches_scipy_minimize():
    X, _ = _data(batch=(), m=25, p=3, seed=7)
    Xn = X.numpy()

    def f(r):
        z = Xn @ r
        return 0.5 * r @ r + np.logaddexp(0.0, -z).sum()

    def jac(r):
        return r - Xn.T @ (1.0 / (1.0 + np.exp(Xn @ r)))

    res = scipy.optimize.minimize(f, np.full(3, 0.5), jac=jac, method="BFGS", tol=1e-12)
    post = bayesian_logistic_regression(X)
    np.testing.assert_allclose(post.mean.numpy(), res.x, atol=1e-7)


def test_logistic_separable_large_scale_converges():
    # all rows agree and are large: the likelihood alone has no mode
    X = 50.0 * torch.ones(10, 2, dtype=D)
    post = bayesian_logistic_regression(X, prior_cov=100.0, likelihood=ProbitLikelihood())
    r = post.mean.clone().requires_grad_(True)
    lik = ProbitLikelihood()
    loss = _neg_log_post(r, X, torch.ones(10, dtype=D), lik, 100.0 * torch.eye(2, dtype=D))
    (grad,) = torch.autograd.grad(loss, r)
    assert torch.isfinite(post.covariance).all() and grad.abs().max() < 1e-8


def test_logistic_kinds_use_their_noise():
    X, _ = _data(batch=(), m=10, p=2)
    lik = LogisticLikelihood(noise=1.0, coactive_noise=3.0)
    kinds = torch.ones(10, dtype=torch.long)
    a = bayesian_logistic_regression(X, likelihood=lik, kinds=kinds)
    b = bayesian_logistic_regression(X / 3.0)
    assert torch.allclose(a.mean, b.mean, atol=1e-10)
    assert torch.allclose(a.covariance, b.covariance, atol=1e-10)


def test_logistic_warm_start_same_answer():
    X, _ = _data()
    cold = bayesian_logistic_regression(X)
    warm = bayesian_logistic_regression(X, init=cold.mean + 0.3)
    assert torch.allclose(cold.mean, warm.mean, atol=1e-9)


def _fits():
    return [
        lambda X, y, w: bayesian_linear_regression(X, y, w),
        lambda X, y, w: bayesian_logistic_regression(X, w),
        lambda X, y, w: bayesian_logistic_regression(X, w, likelihood=ProbitLikelihood()),
        lambda X, y, w: gp_regression_credit(X, y, w),
    ]


@pytest.mark.parametrize("fit", _fits())
def test_batch_equals_loop(fit):
    X, y = _data(batch=(2, 3), m=8, p=3)
    w = torch.ones(2, 3, 8, dtype=D)
    post = fit(X, y, w)
    assert post.batch_shape == torch.Size([2, 3])
    for i in range(2):
        for j in range(3):
            one = fit(X[i, j], y[i, j], w[i, j])
            assert torch.allclose(post.mean[i, j], one.mean, atol=1e-10)
            assert torch.allclose(post.scale_tril[i, j], one.scale_tril, atol=1e-10)


@pytest.mark.parametrize("fit", _fits())
def test_zero_weight_padding_changes_nothing(fit):
    X, y = _data(batch=(2,), m=8, p=3)
    g = torch.Generator().manual_seed(9)
    pad_X = torch.randn(2, 5, 3, generator=g, dtype=D) * 10
    pad_y = torch.randn(2, 5, generator=g, dtype=D)
    w = torch.cat([torch.ones(2, 8, dtype=D), torch.zeros(2, 5, dtype=D)], -1)
    padded = fit(torch.cat([X, pad_X], -2), torch.cat([y, pad_y], -1), w)
    plain = fit(X, y, torch.ones(2, 8, dtype=D))
    assert torch.allclose(padded.mean, plain.mean, atol=1e-10)
    assert torch.allclose(padded.covariance, plain.covariance, atol=1e-12)


@pytest.mark.parametrize("fit", _fits())
def test_weight_two_equals_duplicated_row(fit):
    X, y = _data(batch=(), m=6, p=3)
    w = torch.ones(6, dtype=D)
    w[0] = 2.0
    a = fit(X, y, w)
    b = fit(torch.cat([X, X[:1]]), torch.cat([y, y[:1]]), torch.ones(7, dtype=D))
    assert torch.allclose(a.mean, b.mean, atol=1e-9)
    assert torch.allclose(a.covariance, b.covariance, atol=1e-12)


def test_sample_moments_and_reproducibility():
    X, y = _data(batch=(2,), m=5, p=3)
    post = bayesian_linear_regression(X, y)
    s = post.sample(40000, generator=torch.Generator().manual_seed(0))
    assert s.shape == (40000, 2, 3)
    assert torch.allclose(s.mean(0), post.mean, atol=0.02)
    centred = s - s.mean(0)
    cov = torch.einsum("nbi,nbj->bij", centred, centred) / (s.shape[0] - 1)
    assert torch.allclose(cov, post.covariance, rtol=0.05, atol=2e-3)
    again = post.sample(40000, generator=torch.Generator().manual_seed(0))
    assert torch.equal(s, again)


def test_utility_mean_and_root():
    X, y = _data(batch=(), m=5, p=3)
    post = LinearPosterior(*(lambda q: (q.mean, q.scale_tril))(bayesian_linear_regression(X, y)))
    Z = torch.randn(4, 3, generator=torch.Generator().manual_seed(1), dtype=D)
    mean, root = post.utility(Z)
    assert torch.allclose(mean, Z @ post.mean)
    assert torch.allclose(root @ root.T, Z @ post.covariance @ Z.T)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"X": torch.full((3, 2), float("nan"), dtype=D)}, "NaN"),
        ({"X": torch.ones(3, dtype=D)}, "batch_shape x"),
        ({"X": torch.ones(3, 2, dtype=torch.long)}, "floating"),
        ({"y": torch.ones(4, dtype=D)}, "shape"),
        ({"y": torch.tensor([1.0, float("inf"), 0.0], dtype=D)}, "NaN or inf"),
        ({"weights": -torch.ones(3, dtype=D)}, "non-negative"),
        ({"weights": torch.ones(2, dtype=D)}, "shape"),
        ({"noise_std": 0.0}, "noise_std"),
        ({"prior_precision": float("nan")}, "prior_precision"),
    ],
)
def test_blr_bad_input(kwargs, match):
    args = {"X": torch.ones(3, 2, dtype=D), "y": torch.ones(3, dtype=D)} | kwargs
    with pytest.raises(InputDataError, match=match):
        bayesian_linear_regression(**args)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"prior_cov": torch.ones(3, 3, dtype=D)}, "prior_cov"),
        (
            {"prior_cov": torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=D)},
            "positive definite",
        ),
        ({"prior_cov": -1.0}, "prior_cov"),
        ({"kinds": torch.full((3,), 5, dtype=torch.long)}, "kinds"),
        ({"kinds": torch.zeros(3, dtype=D)}, "kinds"),
        ({"likelihood": "logistic"}, "ComparisonLikelihood"),
        ({"init": torch.ones(3, dtype=D)}, "init"),
        ({"init": torch.ones(4, 2, dtype=D)}, "init"),
        ({"max_iter": 0}, "max_iter"),
    ],
)
def test_logistic_bad_input(kwargs, match):
    with pytest.raises(InputDataError, match=match):
        bayesian_logistic_regression(torch.ones(3, 2, dtype=D), **kwargs)


def test_gpr_bad_input():
    X, y = torch.ones(3, 2, dtype=D), torch.ones(3, dtype=D)
    with pytest.raises(InputDataError, match="noise_var"):
        gp_regression_credit(X, y, noise_var=-1.0)
    with pytest.raises(InputDataError, match="jitter"):
        gp_regression_credit(X, y, jitter=float("nan"))


def test_float32_warns_and_computes_in_float64():
    X, y = _data(batch=(), m=5, p=2)
    with pytest.warns(InputDataWarning, match="float32"):
        post = bayesian_linear_regression(X.float(), y)
    assert post.mean.dtype == D
    with pytest.warns(InputDataWarning, match="float32"):
        post = bayesian_logistic_regression(X.float())
    assert post.mean.dtype == D


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e4])
@pytest.mark.parametrize(
    "lik", [LogisticLikelihood(1e-3), LogisticLikelihood(10.0), ProbitLikelihood(1e-3)]
)
def test_logistic_newton_converges_at_extreme_scales(scale, lik):
    # 1000 rows, half of them one duplicated row; no ConvergenceWarning (an error in
    # the test configuration) and a finite posterior
    X = torch.randn(1000, 5, generator=torch.Generator().manual_seed(11), dtype=D) * scale
    X[500:] = X[0]
    post = bayesian_logistic_regression(X, likelihood=lik)
    assert torch.isfinite(post.mean).all() and torch.isfinite(post.scale_tril).all()
    assert (post.scale_tril.diagonal() > 0).all()


def test_a_numerically_singular_precision_takes_jitter_with_a_warning():
    """[[1, 1], [1, 1 + 1e-17]] (positive definite) rounds to a singular matrix: the
    factor takes 1e-12 of the mean diagonal, says so, and reproduces the matrix to
    that jitter; NaN raises."""
    from prefopt.exceptions import ModelFittingError, NumericsWarning
    from prefopt.models.linear.posterior import _safe_cholesky

    H = torch.tensor([[1.0, 1.0], [1.0, 1.0 + 1e-17]], dtype=D)
    assert int(torch.linalg.cholesky_ex(H).info) != 0
    with pytest.warns(NumericsWarning, match="jitter of 1e-12"):
        L = _safe_cholesky(H, "the test matrix")
    assert torch.allclose(L @ L.T, H, rtol=0.0, atol=2e-12)
    with pytest.raises(ModelFittingError, match="NaN"):
        _safe_cholesky(torch.full((2, 2), float("nan"), dtype=D), "the test matrix")
