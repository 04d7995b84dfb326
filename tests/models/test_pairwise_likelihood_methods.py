"""BoTorch's PairwiseLikelihood methods and its Laplace MLL called directly on a PreferenceGP."""

from __future__ import annotations

import pytest
import torch
from botorch.fit import fit_gpytorch_mll
from botorch.models.pairwise_gp import PairwiseGP, PairwiseLaplaceMarginalLogLikelihood

from prefopt.exceptions import UnsupportedError
from prefopt.models import LaplaceMarginalLogLikelihood, PreferenceGP
from prefopt.models.likelihoods import LogisticLikelihood, ProbitLikelihood


def _problem(seed: int = 0, n: int = 8, m: int = 12) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=g, dtype=torch.float64)
    u = X.sum(-1) + 0.3 * torch.randn(n, generator=g, dtype=torch.float64)
    pairs = torch.randint(0, n, (m, 2), generator=g)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    won = (u[pairs[:, 0]] > u[pairs[:, 1]]).unsqueeze(-1)
    return X, torch.where(won, pairs, pairs.flip(-1))


def _params(model: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def test_botorch_mll_value_equals_pairwise_gp_and_prefopt_mll() -> None:
    X, comps = _problem()
    model = PreferenceGP(X, comps)
    peer = PairwiseGP(X, comps)
    peer.load_state_dict(model.state_dict(), strict=False)
    model.train()
    peer.train()
    ours = PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model)
    value = ours(model(*model.train_inputs), model.train_targets)
    peer_mll = PairwiseLaplaceMarginalLogLikelihood(peer.likelihood, peer)
    expected = peer_mll(peer(*peer.train_inputs), peer.train_targets)
    prefopt_value = LaplaceMarginalLogLikelihood(model.likelihood, model)()
    torch.testing.assert_close(value, expected, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(value, prefopt_value, rtol=1e-9, atol=1e-9)


def _adam(model: PreferenceGP, mll_class: type, steps: int, lr: float) -> list[float]:
    model.train()
    mll = mll_class(model.likelihood, model)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        optimizer.zero_grad()
        loss = -mll(model(*model.train_inputs), model.train_targets)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return losses


def test_manual_adam_loops_of_both_mlls_take_the_same_steps() -> None:
    X, comps = _problem()
    a, b = PreferenceGP(X, comps), PreferenceGP(X, comps)
    losses_a = _adam(a, PairwiseLaplaceMarginalLogLikelihood, 60, 0.1)
    losses_b = _adam(b, LaplaceMarginalLogLikelihood, 60, 0.1)
    assert losses_a[-1] < losses_a[0] - 1.0
    torch.testing.assert_close(torch.tensor(losses_a), torch.tensor(losses_b), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(_params(a), _params(b), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "mll_class", [PairwiseLaplaceMarginalLogLikelihood, LaplaceMarginalLogLikelihood]
)
def test_manual_loop_stays_at_the_fit_optimum(mll_class: type) -> None:
    X, comps = _problem()
    # the exact probit: a fit's optimum is a stationary point of its evidence (BoTorch's
    # clamped default's gradient is not its value's derivative where the clamp binds)
    model = PreferenceGP(X, comps, ProbitLikelihood())
    tight = {"options": {"ftol": 1e-15, "gtol": 1e-9}}
    fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model.likelihood, model), optimizer_kwargs=tight)
    start = _params(model)
    best = -LaplaceMarginalLogLikelihood(model)().item()
    model.train()
    loss = -mll_class(model.likelihood, model)(model(*model.train_inputs), model.train_targets)
    loss.backward()
    grad = torch.cat([p.grad.reshape(-1) for p in model.parameters()])
    torch.testing.assert_close(grad, torch.zeros_like(grad), rtol=0.0, atol=5e-2)
    assert loss.item() == pytest.approx(best, abs=1e-9)
    losses = _adam(model, mll_class, 20, 1e-3)
    assert min(losses) >= best - 1e-6
    torch.testing.assert_close(_params(model), start, rtol=0.0, atol=2e-2)


@pytest.mark.parametrize("likelihood", [ProbitLikelihood(), LogisticLikelihood(noise=0.7)])
def test_pairwise_likelihood_methods_match_autograd(likelihood: ProbitLikelihood) -> None:
    X, comps = _problem(seed=1)
    model = PreferenceGP(X, comps)
    utility = torch.randn(
        X.shape[0], dtype=torch.float64, generator=torch.Generator().manual_seed(2)
    )
    D = model.D
    total = lambda u: -likelihood.log_p(u, D).sum()  # noqa: E731
    grad = torch.autograd.functional.jacobian(total, utility)
    hess = torch.autograd.functional.hessian(total, utility)
    torch.testing.assert_close(likelihood.negative_log_gradient_sum(utility, D), grad)
    torch.testing.assert_close(likelihood.negative_log_hessian_sum(utility, D), hess)
    torch.testing.assert_close(likelihood.p(utility, D), likelihood.log_p(utility, D).exp())


def test_botorch_probit_likelihood_p_means_the_same() -> None:
    from botorch.models.likelihoods.pairwise import PairwiseProbitLikelihood

    X, comps = _problem(seed=3)
    model = PreferenceGP(X, comps)
    utility = 0.5 * torch.randn(
        X.shape[0], dtype=torch.float64, generator=torch.Generator().manual_seed(4)
    )
    expected = PairwiseProbitLikelihood().p(utility, model.D)
    torch.testing.assert_close(model.likelihood.p(utility=utility, D=model.D), expected)


def test_botorch_mll_refuses_weighted_comparisons() -> None:
    X, comps = _problem(seed=5)
    weights = torch.full((comps.shape[0],), 2.0, dtype=torch.float64)
    model = PreferenceGP(X, comps)
    model.set_train_data(X, comps, weights=weights)
    model.train()
    mll = PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model)
    with pytest.raises(UnsupportedError, match="weights"):
        mll(model(*model.train_inputs), model.train_targets)
