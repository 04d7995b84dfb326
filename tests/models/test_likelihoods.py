from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.special import expit, log_ndtr

from prefopt.exceptions import InputDataError
from prefopt.models.likelihoods import LogisticLikelihood, ProbitLikelihood

Z = torch.linspace(-60.0, 60.0, 241, dtype=torch.float64)


@pytest.mark.parametrize("lik", [ProbitLikelihood(), LogisticLikelihood()])
def test_derivatives_match_autograd(lik):
    z = torch.linspace(-30, 30, 121, dtype=torch.float64, requires_grad=True)
    log_g, g1, g2 = lik.link_terms(z)
    (d1,) = torch.autograd.grad(log_g.sum(), z, create_graph=True)
    (d2,) = torch.autograd.grad(d1.sum(), z)
    assert torch.allclose(g1, d1, rtol=1e-9, atol=1e-12)
    assert torch.allclose(g2, -d2, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("lik", [ProbitLikelihood(), LogisticLikelihood()])
def test_curvature_terms_match_autograd(lik):
    z = torch.linspace(-8, 8, 81, dtype=torch.float64, requires_grad=True)
    curv, d_curv = lik.curvature_terms(z)
    (d,) = torch.autograd.grad(lik.link_terms(z)[2].sum(), z)
    assert torch.allclose(curv, lik.link_terms(z)[2].detach(), rtol=1e-12, atol=1e-15)
    assert torch.allclose(d_curv, d, rtol=1e-7, atol=1e-10)
    assert torch.equal(lik.curvature_derivative(z), d_curv)


def test_probit_log_space_matches_scipy_and_stays_finite():
    log_g, g1, g2 = ProbitLikelihood().link_terms(Z)
    assert np.allclose(log_g.numpy(), log_ndtr(Z.numpy()), rtol=1e-12)
    for t in (log_g, g1, g2):
        assert torch.isfinite(t).all()
    assert ((g2 >= 0) & (g2 <= 1)).all()
    # inverse Mills ratio ~ -z for very negative z
    assert abs(g1[0].item() - 60.0) < 0.05


def test_logistic_matches_closed_form():
    log_g, _g1, g2 = LogisticLikelihood().link_terms(Z)
    assert np.allclose(log_g.exp().numpy(), expit(Z.numpy()), rtol=1e-12, atol=1e-300)
    assert torch.isfinite(log_g).all() and (g2 >= 0).all()


def test_scales_per_kind():
    lik = ProbitLikelihood(noise=0.01, coactive_noise=0.02)
    s = lik.scale(torch.tensor([0, 1, 0]))
    assert torch.allclose(s, torch.tensor([0.01, 0.02, 0.01], dtype=torch.float64) * math.sqrt(2))
    assert LogisticLikelihood(0.005).scale(torch.tensor([0])).item() == pytest.approx(0.005)
    assert ProbitLikelihood(1.0, sqrt2=False).scale(torch.tensor([1])).item() == 1.0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_noise_raises(bad):
    with pytest.raises(InputDataError, match="noise"):
        ProbitLikelihood(noise=bad)
