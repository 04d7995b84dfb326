from __future__ import annotations

import pytest
import torch

from prefopt.exceptions import InputDataError, PrefoptError
from prefopt.rl import CREDIT_MODELS, CreditModel, make_credit


def _data(runs=2, m=6, p=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.randint(0, 4, (runs, m, p), generator=g).double()
    l = torch.randint(0, 4, (runs, m, p), generator=g).double()
    return w, l


def test_unknown_name():
    with pytest.raises(PrefoptError, match="unknown credit model"):
        make_credit("svm")
    with pytest.raises(InputDataError):
        CreditModel("ridge")
    assert make_credit("GP_preference").name == "gp-preference"


@pytest.mark.parametrize("name", CREDIT_MODELS)
def test_prior_without_data(name):
    w = torch.zeros(3, 0, 4, dtype=torch.float64)
    post, _ = make_credit(name).fit(w, w, torch.zeros(3, 0, dtype=torch.float64))
    assert post.mean.shape == (3, 4) and post.mean.eq(0).all()
    assert post.scale_tril.shape == (3, 4, 4)


@pytest.mark.parametrize("name", CREDIT_MODELS)
def test_batch_equals_loop_and_padding(name):
    w, l = _data()
    weights = torch.ones(2, 6, dtype=torch.float64)
    weights[1, 4:] = 0.0
    model = make_credit(name)
    post, _ = model.fit(w, l, weights)
    for r in range(2):
        m = 6 if r == 0 else 4
        single, _ = model.fit(w[r : r + 1, :m], l[r : r + 1, :m], weights[r : r + 1, :m])
        torch.testing.assert_close(post.mean[r], single.mean[0], atol=1e-8, rtol=1e-8)
        torch.testing.assert_close(post.scale_tril[r], single.scale_tril[0], atol=1e-8, rtol=1e-8)


def test_gp_preference_equals_logistic_with_scale_two():
    """Laplace in the dual (m x m) and Newton in weight space (p x p) agree."""
    w, l = _data(m=8)
    weights = torch.ones(2, 8, dtype=torch.float64)
    gp, _ = make_credit("gp-preference").fit(w, l, weights)
    lr, _ = CreditModel("logistic", logistic_noise=2.0, logistic_prior_cov=1.0 + 1e-3).fit(
        w, l, weights
    )
    torch.testing.assert_close(gp.mean, lr.mean, atol=1e-7, rtol=1e-7)
    torch.testing.assert_close(gp.covariance, lr.covariance, atol=1e-7, rtol=1e-7)


def test_blr_direction_of_preference():
    # the winner always visits feature 0 more: its utility must be learned higher
    w = torch.zeros(1, 10, 3, dtype=torch.float64)
    w[..., 0] = 2.0
    l = torch.zeros(1, 10, 3, dtype=torch.float64)
    l[..., 1] = 2.0
    for name in CREDIT_MODELS:
        post, _ = make_credit(name).fit(w, l, torch.ones(1, 10, dtype=torch.float64))
        assert post.mean[0, 0] > post.mean[0, 2] > post.mean[0, 1], name


def test_cov_scale_shrinks_the_sampling_covariance():
    w, l = _data()
    weights = torch.ones(2, 6, dtype=torch.float64)
    base, _ = make_credit("logistic").fit(w, l, weights)
    narrow, _ = CreditModel("logistic", cov_scale=0.25).fit(w, l, weights)
    torch.testing.assert_close(narrow.mean, base.mean)
    torch.testing.assert_close(narrow.covariance, 0.25 * base.covariance)
    with pytest.raises(InputDataError, match="cov_scale"):
        CreditModel("blr", cov_scale=0.0)


def test_curvature_scale_four_is_the_reference_hessian():
    """The reference's Hessian (docs/algorithms.md §5.3) with its labels y = 0.5.

    H = Σ0^-1 + Σ_i x_i x_i^T e^{y x_i^T r} / (1 + e^{y x_i^T r})^2.
    """
    w, l = _data(m=8)
    weights = torch.ones(2, 8, dtype=torch.float64)
    weights[1, 6:] = 0.0
    base, _ = make_credit("logistic").fit(w, l, weights)
    ref, _ = CreditModel("logistic", curvature_scale=4.0).fit(w, l, weights)
    torch.testing.assert_close(ref.mean, base.mean)  # the same likelihood and prior
    for r in range(2):
        H = torch.eye(5, dtype=torch.float64)
        for i in range(8 if r == 0 else 6):
            x = w[r, i] - l[r, i]
            e = torch.exp(0.5 * x @ base.mean[r])
            H = H + torch.outer(x, x) * e / (1 + e) ** 2
        torch.testing.assert_close(ref.covariance[r], torch.linalg.inv(H))
    # overconfident: every marginal variance is smaller than the Laplace one
    assert bool(
        (
            ref.covariance.diagonal(dim1=-2, dim2=-1) < base.covariance.diagonal(dim1=-2, dim2=-1)
        ).all()
    )


def test_curvature_scale_checks():
    with pytest.raises(InputDataError, match="curvature_scale"):
        CreditModel("logistic", curvature_scale=-1.0)
    with pytest.raises(InputDataError, match="logistic"):
        CreditModel("blr", curvature_scale=4.0)
