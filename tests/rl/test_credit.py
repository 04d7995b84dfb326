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
        single, _ = model.fit(
            w[r : r + 1, :m], l[r : r + 1, :m], weights[r : r + 1, :m]
        )
        torch.testing.assert_close(post.mean[r], single.mean[0], atol=1e-8, rtol=1e-8)
        torch.testing.assert_close(
            post.scale_tril[r], single.scale_tril[0], atol=1e-8, rtol=1e-8
        )


def test_gp_preference_equals_logistic_with_scale_two():
    """Laplace in the dual (m x m) and Newton in weight space (p x p) agree."""
    w, l = _data(m=8)
    weights = torch.ones(2, 8, dtype=torch.float64)
    gp, _ = make_credit("gp-preference").fit(w, l, weights)
    lr, _ = CreditModel(
        "logistic", logistic_noise=2.0, logistic_prior_cov=1.0 + 1e-3
    ).fit(w, l, weights)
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
