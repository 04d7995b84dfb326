"""BoTorch's likelihood objects in a PreferenceGP: exactly PairwiseGP's model, clamps included."""

from __future__ import annotations

import pytest
import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models.likelihoods.pairwise import PairwiseLogitLikelihood, PairwiseProbitLikelihood
from botorch.models.pairwise_gp import PairwiseGP, PairwiseLaplaceMarginalLogLikelihood
from botorch.optim.fit import fit_gpytorch_mll_scipy

from prefopt.models import LaplaceMarginalLogLikelihood, PreferenceGP
from prefopt.models.botorch_likelihoods import PairwiseLogit, PairwiseProbit
from prefopt.models.likelihoods import ProbitLikelihood

LIKELIHOODS = [PairwiseProbitLikelihood, PairwiseLogitLikelihood]


def _problem(seed: int, n: int = 10, m: int = 25) -> tuple[torch.Tensor, torch.Tensor]:
    """Noise-free comparisons of a steep utility: differences beyond the clamps at the mode."""
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=g, dtype=torch.float64)
    u = 3.0 * torch.sin(3.0 * X).sum(-1)
    pairs = torch.randint(0, n, (m, 2), generator=g)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    won = (u[pairs[:, 0]] > u[pairs[:, 1]]).unsqueeze(-1)
    return X, torch.where(won, pairs, pairs.flip(-1))


def _hyper(model: torch.nn.Module) -> torch.Tensor:
    kernel = model.covar_module
    return torch.cat(
        [kernel.raw_outputscale.reshape(-1), kernel.base_kernel.raw_lengthscale.reshape(-1)]
    )


def test_botorch_objects_become_the_clamped_likelihoods() -> None:
    X, comps = _problem(0)
    assert type(PreferenceGP(X, comps).likelihood) is PairwiseProbit  # PairwiseGP's default
    probit = PreferenceGP(X, comps, likelihood=PairwiseProbitLikelihood())
    logit = PreferenceGP(X, comps, likelihood=PairwiseLogitLikelihood())
    assert type(probit.likelihood) is PairwiseProbit
    assert type(logit.likelihood) is PairwiseLogit
    exact = PreferenceGP(X, comps, likelihood=ProbitLikelihood())
    assert type(exact.likelihood) is ProbitLikelihood


@pytest.mark.parametrize("likelihood", LIKELIHOODS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_equal_hyperparameters_give_pairwise_gp_mode_evidence_and_gradient(
    likelihood: type, seed: int
) -> None:
    X, comps = _problem(seed)
    peer = PairwiseGP(X, comps, likelihood=likelihood())
    with torch.no_grad():
        peer.covar_module.outputscale = 100.0  # differences beyond the clamp at the mode
    model = PreferenceGP(X, comps, likelihood=likelihood())
    model.load_state_dict(peer.state_dict(), strict=False)
    if likelihood is PairwiseProbitLikelihood:  # the probit clamp is active at the mode
        assert float(model.laplace_state().z.abs().max()) > model.likelihood.clamp_limit
    peer.train()
    model.train()
    expected = PairwiseLaplaceMarginalLogLikelihood(peer.likelihood, peer)(
        peer(*peer.train_inputs), peer.train_targets
    )
    value = LaplaceMarginalLogLikelihood(model.likelihood, model)()
    expected.backward()
    value.backward()
    torch.testing.assert_close(value, expected, rtol=1e-7, atol=1e-7)  # BoTorch's xtol
    torch.testing.assert_close(model.utility.detach(), peer.utility.detach(), rtol=0, atol=1e-7)
    for ours, theirs in zip(
        (model.covar_module.raw_outputscale, model.covar_module.base_kernel.raw_lengthscale),
        (peer.covar_module.raw_outputscale, peer.covar_module.base_kernel.raw_lengthscale),
        strict=True,
    ):
        torch.testing.assert_close(ours.grad, theirs.grad, rtol=1e-5, atol=1e-6)
    model.eval()
    peer.eval()
    Xt = torch.rand(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    ours_post, peer_post = model.posterior(Xt), peer.posterior(Xt)
    torch.testing.assert_close(ours_post.mean, peer_post.mean, rtol=0, atol=1e-6)
    torch.testing.assert_close(ours_post.variance, peer_post.variance, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    ("likelihood", "seed"),
    [(PairwiseProbitLikelihood, 1), (PairwiseProbitLikelihood, 2)],
)
def test_fitted_hyperparameters_equal_pairwise_gp(likelihood: type, seed: int) -> None:
    X, comps = _problem(seed)
    peer = PairwiseGP(X, comps, likelihood=likelihood())
    torch.manual_seed(0)  # fit_gpytorch_mll's retries draw from the global generator
    fit_gpytorch_mll(PairwiseLaplaceMarginalLogLikelihood(peer.likelihood, peer))
    torch.manual_seed(0)
    model = PreferenceGP(X, comps, likelihood=likelihood())
    mll = PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model)
    fit_gpytorch_mll(mll, optimizer=fit_gpytorch_mll_scipy)  # BoTorch's optimizer, as peer's
    torch.testing.assert_close(_hyper(model), _hyper(peer), rtol=0, atol=2e-3)
    Xt = torch.rand(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    torch.testing.assert_close(
        model.posterior(Xt).mean, peer.posterior(Xt).mean, rtol=5e-2, atol=1e-2
    )


def test_exact_likelihood_differs_from_clamped_only_beyond_the_clamp() -> None:
    z = torch.linspace(-6.0, 6.0, 49, dtype=torch.float64)
    clamped, exact = PairwiseProbit(), ProbitLikelihood()
    inside = z.abs() <= 3.0
    for a, b in zip(clamped.link_terms(z), exact.link_terms(z), strict=True):
        torch.testing.assert_close(a[inside], b[inside])
    # beyond the clamp: gradient and curvature frozen at the clamp, as BoTorch's
    torch.testing.assert_close(
        clamped.link_terms(z)[1][-1], exact.link_terms(torch.tensor(3.0, dtype=torch.float64))[1]
    )
    assert not torch.allclose(clamped.link_terms(z)[1], exact.link_terms(z)[1])
