"""A default PreferenceGP is a default PairwiseGP: clamped link, mode, posterior, evidence, fit.

Two paths compared each time: BoTorch's ``PairwiseGP`` (scipy's ``fsolve`` and two
Newton steps in the utilities) against prefopt's dual Newton solve with the
analytic evidence gradient; and that gradient against finite differences, of the
evidence where the clamp is inactive and, where it binds, of an `n`-space
transcription of ``PairwiseGP``'s two Newton steps at a frozen mode (the function
``PairwiseGP`` differentiates).

Tolerances: ``PairwiseGP``'s mode is ``fsolve``'s with ``xtol=1e-6``; observed
differences of mode, posterior, evidence and gradient are below 1e-8, asserted at
1e-6. Fitted hyperparameters move with that precision: 3e-6 observed on a
well-conditioned fit, asserted at 1e-4. Where the optimum sits on the edge of the
SmoothedBox outputscale prior, ``PairwiseGP``'s own fit depends on its solver
tolerance (and on the random start of ``fsolve``), so it is compared at
``xtol=1e-8``: 3e-9 observed, asserted at 1e-6.
"""

from __future__ import annotations

import math

import pytest
import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models.pairwise_gp import PairwiseGP, PairwiseLaplaceMarginalLogLikelihood
from botorch.optim.fit import fit_gpytorch_mll_scipy

from prefopt.models import LaplaceMarginalLogLikelihood, PreferenceGP
from prefopt.models.botorch_likelihoods import PairwiseProbit

DT = torch.float64


def _problem(seed: int, repeats: int = 1, n: int = 10, m: int = 25) -> tuple:
    """Noise-free comparisons of a steep utility, each pair asked ``repeats`` times."""
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=g, dtype=DT)
    u = 3.0 * torch.sin(3.0 * X).sum(-1)
    pairs = torch.randint(0, n, (m, 2), generator=g)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    won = (u[pairs[:, 0]] > u[pairs[:, 1]]).unsqueeze(-1)
    return X, torch.where(won, pairs, pairs.flip(-1)).repeat(repeats, 1)


def _raw(model: torch.nn.Module) -> list[torch.Tensor]:
    kernel = model.covar_module
    return [kernel.raw_outputscale, kernel.base_kernel.raw_lengthscale]


def _pair(outputscale: float, seed: int = 0, repeats: int = 3) -> tuple:
    X, comps = _problem(seed, repeats)
    peer = PairwiseGP(X, comps)
    with torch.no_grad():
        peer.covar_module.outputscale = outputscale
    model = PreferenceGP(X, comps)
    model.load_state_dict(peer.state_dict(), strict=False)
    peer.set_train_data(X, comps)  # its mode at these hyperparameters
    return model, peer


CASES = {"clamp active": 100.0, "clamp inactive": 0.05}


def test_default_likelihood_is_pairwise_probit() -> None:
    X, comps = _problem(0)
    assert type(PreferenceGP(X, comps).likelihood) is PairwiseProbit
    assert type(PreferenceGP(None, None).likelihood) is PairwiseProbit


@pytest.mark.parametrize("case", list(CASES))
def test_equal_hyperparameters_give_pairwise_gp_posterior_and_evidence(case: str) -> None:
    model, peer = _pair(CASES[case])
    z = model.laplace_state().z.abs().max()
    assert (z > 3.0) if case == "clamp active" else (z < 3.0)
    Xt = torch.rand(7, 2, dtype=DT, generator=torch.Generator().manual_seed(9))
    ours, theirs = model.posterior(Xt), peer.posterior(Xt)
    torch.testing.assert_close(ours.mean, theirs.mean, rtol=0, atol=1e-6)
    cov, peer_cov = ours.distribution.covariance_matrix, theirs.distribution.covariance_matrix
    torch.testing.assert_close(cov, peer_cov, rtol=0, atol=1e-6)
    torch.testing.assert_close(model.utility, peer.utility, rtol=0, atol=1e-6)
    model.train()
    peer.train()
    expected = PairwiseLaplaceMarginalLogLikelihood(peer.likelihood, peer)(
        peer(*peer.train_inputs), peer.train_targets
    )
    expected_grads = torch.autograd.grad(expected, _raw(peer))
    # prefopt's MLL, and BoTorch's called directly on the PreferenceGP
    prefopt_mll = LaplaceMarginalLogLikelihood(model.likelihood, model)()
    botorch_mll = PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model)(
        model(*model.train_inputs), model.train_targets
    )
    for value in (prefopt_mll, botorch_mll):
        grads = torch.autograd.grad(value, _raw(model))
        torch.testing.assert_close(value, expected, rtol=1e-6, atol=1e-6)
        for g, e in zip(grads, expected_grads, strict=True):
            torch.testing.assert_close(g, e, rtol=1e-6, atol=1e-6)


def _two_newton_step_evidence(model: PreferenceGP, x0: torch.Tensor) -> torch.Tensor:
    r"""``PairwiseGP``'s evidence from the frozen mode ``x0``, written in the utilities.

    Two Newton steps :math:`x \leftarrow x - (I + K H)^{-1}(x + K b)` with BoTorch's
    clamped gradient :math:`b` and Hessian :math:`H`, then
    :math:`\sum \log\Phi(\bar z) - \tfrac12 x^\top K^{-1} x - \tfrac12 \log|I + K H|`.
    """
    X = model.datapoints
    K = model.covar_module(X).to_dense()
    D = model.D
    eye = torch.eye(K.shape[-1], dtype=DT)
    x, H = x0, None
    for _ in range(2):
        zc = (D @ x / math.sqrt(2.0)).clamp(-3.0, 3.0)
        r = torch.exp(-0.5 * zc * zc - 0.5 * math.log(2 * math.pi) - torch.special.log_ndtr(zc))
        b = -(D.mT @ r) / math.sqrt(2.0)
        H = D.mT @ ((r * (zc + r) / 2.0).unsqueeze(-1) * D)
        x = x - torch.linalg.solve(eye + K @ H, x + K @ b)
    zc = (D @ x / math.sqrt(2.0)).clamp(-3.0, 3.0)
    quad = x @ torch.linalg.solve(K, x)
    return torch.special.log_ndtr(zc).sum() - 0.5 * quad - 0.5 * torch.logdet(eye + K @ H)


@pytest.mark.parametrize("case", list(CASES))
def test_evidence_gradient_matches_finite_differences(case: str) -> None:
    model, _ = _pair(CASES[case], seed=1, repeats=1)
    with torch.no_grad():
        model.covar_module.outputscale = CASES[case] / 4  # in the prior's box
    active = bool((model.laplace_state().z.abs() > 3.0).any())
    assert active == (case == "clamp active")
    params = _raw(model)
    grads = torch.autograd.grad(model.log_marginal_likelihood(), params)
    x0 = model.utility.detach()
    # where the clamp binds, PairwiseGP's gradient is that of its two Newton steps
    # from its mode (not the derivative of the evidence); elsewhere both are one
    frozen = _two_newton_step_evidence if active else None
    eps = 1e-6
    for p, g in zip(params, grads, strict=True):
        flat = p.data.view(-1)
        for i in range(flat.numel()):
            values = []
            for step in (eps, -eps):
                flat[i] += step
                with torch.no_grad():
                    if frozen is None:
                        values.append(float(model.log_marginal_likelihood()))
                    else:
                        values.append(float(frozen(model, x0)))
                flat[i] -= step
            fd = (values[0] - values[1]) / (2 * eps)
            assert abs(fd - float(g.view(-1)[i])) < 1e-5 * max(1.0, abs(fd))
    if active:  # the same function, at the mode, is the evidence
        with torch.no_grad():
            torch.testing.assert_close(
                _two_newton_step_evidence(model, x0), model.log_marginal_likelihood()
            )


@pytest.mark.parametrize(
    ("seed", "repeats", "xtol", "tol"), [(2, 3, None, 1e-4), (0, 3, 1e-8, 1e-6)]
)
def test_fitted_default_equals_fitted_pairwise_gp(seed, repeats, xtol, tol) -> None:
    """Saturated data (the clamp binds at the fitted mode), both fitted the same way."""
    X, comps = _problem(seed, repeats)
    torch.manual_seed(0)  # fit_gpytorch_mll's retries draw from the global generator
    peer = PairwiseGP(X, comps, xtol=xtol)
    fit_gpytorch_mll(PairwiseLaplaceMarginalLogLikelihood(peer.likelihood, peer))
    torch.manual_seed(0)
    model = PreferenceGP(X, comps)
    mll = PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model)
    fit_gpytorch_mll(mll, optimizer=fit_gpytorch_mll_scipy)  # BoTorch's optimizer, as peer's
    assert float(model.laplace_state().z.abs().max()) > 3.0
    for ours, theirs in zip(_raw(model), _raw(peer), strict=True):
        torch.testing.assert_close(ours.detach(), theirs.detach(), rtol=0, atol=tol)
    Xt = torch.rand(6, 2, dtype=DT, generator=torch.Generator().manual_seed(9))
    a, b = model.posterior(Xt), peer.posterior(Xt)
    scale = float(b.mean.abs().max())
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=10 * tol * scale)
    torch.testing.assert_close(a.variance, b.variance, rtol=10 * tol, atol=10 * tol * scale)


def test_log_evidence_reads_the_clamped_link_like_the_model():
    # beyond the clamp the evidence is PairwiseGP's (flat log-likelihood), on
    # both paths: the model's evidence and the functional laplace.log_evidence
    from prefopt.models import laplace

    g = torch.Generator().manual_seed(0)
    X = torch.rand(10, 1, dtype=torch.float64, generator=g)
    comps = torch.tensor([[0, 1]] * 15 + [[2, 3]] * 10 + [[4, 5]] * 5 + [[6, 7]] * 20)
    model = PreferenceGP(X, comps)
    model.covar_module.outputscale = 200.0
    with torch.no_grad():
        value = model.log_marginal_likelihood()
        state = model.laplace_state()
        _, M, _ = model._gram()
        weights = model._require_data("the evidence")[2]
        functional = laplace.log_evidence(M, state, model.likelihood, weights)
    assert state.z.abs().max() > model.likelihood.clamp_limit  # the clamp binds
    torch.testing.assert_close(functional, value, rtol=1e-12, atol=1e-12)
