"""PreferenceGP keeps BoTorch PairwiseGP's contract.

The behaviours BoTorch's own tests check of ``PairwiseGP``
(``test/models/test_pairwise_gp.py``), checked of ``PreferenceGP``, and the
two models compared where they should agree: same posterior at equal
hyperparameters, same defaults, state dicts that load across, and acquisition
functions that give the same values.
"""

from __future__ import annotations

import copy
import inspect
import warnings

import pytest
import torch
from botorch.acquisition import (
    LearnedObjective,
    PairwiseMCPosteriorVariance,
    qNegIntegratedPosteriorVariance,
    qSimpleRegret,
)
from botorch.acquisition.objective import GenericMCObjective, ScalarizedPosteriorTransform
from botorch.acquisition.preference import (
    AnalyticExpectedUtilityOfBestOption,
    PairwiseBayesianActiveLearningByDisagreement,
    qExpectedUtilityOfBestOption,
)
from botorch.exceptions import UnsupportedError as BotorchUnsupportedError
from botorch.exceptions.warnings import InputDataWarning as BotorchInputDataWarning
from botorch.fit import fit_gpytorch_mll
from botorch.models import PairwiseGP, SingleTaskGP
from botorch.models.likelihoods.pairwise import (
    PairwiseLogitLikelihood,
    PairwiseProbitLikelihood,
)
from botorch.models.pairwise_gp import PairwiseLaplaceMarginalLogLikelihood
from botorch.models.transforms.input import Normalize
from botorch.optim import optimize_acqf
from botorch.posteriors import GPyTorchPosterior
from botorch.sampling import SobolQMCNormalSampler
from botorch.sampling.pairwise_samplers import PairwiseSobolQMCNormalSampler
from gpytorch.kernels import LinearKernel, RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean
from gpytorch.mlls import MarginalLogLikelihood
from gpytorch.priors import GammaPrior, SmoothedBoxPrior

from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.models import LaplaceMarginalLogLikelihood, PreferenceGP
from prefopt.models.likelihoods import LogisticLikelihood, ProbitLikelihood

DT = torch.float64
LIKELIHOODS = [PairwiseProbitLikelihood, PairwiseLogitLikelihood]


def _mini(batch=(), d=2, seed=0):
    """Two points per problem, the larger coordinate sum preferred (BoTorch's mini data)."""
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(*batch, 2, d, generator=g, dtype=DT)
    comps = torch.topk(X.sum(-1), k=2, dim=-1).indices.unsqueeze(-2)  # batch x 1 x 2
    return X, comps


def _data(n=16, m=24, d=2, seed=0, batch=()):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(*batch, n, d, generator=g, dtype=DT)
    util = torch.sin(3 * X).sum(-1)
    first = torch.randint(0, n, (*batch, m), generator=g)
    second = (first + torch.randint(1, n, (*batch, m), generator=g)) % n
    pairs = torch.stack([first, second], -1)
    better = util.gather(-1, first) >= util.gather(-1, second)
    return X, torch.where(better.unsqueeze(-1), pairs, pairs.flip(-1))


def _pair(X, comps, likelihood_cls=PairwiseProbitLikelihood, **kwargs):
    """A PairwiseGP and a PreferenceGP of the same data and (deep-copied) kernel."""
    ref = PairwiseGP(X, comps, likelihood=likelihood_cls(), **copy.deepcopy(kwargs))
    ours = PreferenceGP(X, comps, likelihood=likelihood_cls(), **copy.deepcopy(kwargs))
    return ref.eval(), ours.eval()


def _tame_kernel(d=2, batch=()):
    """Hyperparameters at which PairwiseGP's clamps (|z| <= 3 probit, 8 logit) do not bind."""
    k = ScaleKernel(RBFKernel(ard_num_dims=d, batch_shape=torch.Size(batch))).to(DT)
    k.base_kernel.lengthscale = 0.4
    k.outputscale = 0.8
    return k


# ------------------------------------------------------------------ constructor
def test_constructor_takes_pairwise_gps_arguments_in_its_order():
    ours = inspect.signature(PreferenceGP.__init__).parameters
    theirs = inspect.signature(PairwiseGP.__init__).parameters
    positional = [p for p in theirs if theirs[p].kind is inspect.Parameter.POSITIONAL_OR_KEYWORD]
    assert [p for p in ours][: len(positional)] == positional
    for name, param in theirs.items():
        assert name in ours and ours[name].kind == param.kind
        if name not in ("likelihood", "covar_module") and param.default is not param.empty:
            assert ours[name].default == param.default, name


@pytest.mark.parametrize("batch", [(), (2,)])
def test_defaults_are_pairwise_gps_model(batch):
    X, comps = _data(batch=batch)
    ref = PairwiseGP(X, comps)
    ours = PreferenceGP(X, comps)
    assert isinstance(ours.mean_module, ConstantMean)
    assert type(ours.covar_module) is ScaleKernel
    assert type(ours.covar_module.base_kernel) is RBFKernel
    assert isinstance(ours.covar_module.base_kernel.lengthscale_prior, GammaPrior)
    assert isinstance(ours.covar_module.outputscale_prior, SmoothedBoxPrior)
    assert ours.num_outputs == 1 and ours.batch_shape == torch.Size(batch)
    theirs = ref.state_dict()
    for key, value in ours.state_dict().items():
        if key.startswith(("covar_module", "mean_module")):
            assert torch.equal(value, theirs[key]) and value.dtype == theirs[key].dtype, key
    with torch.no_grad():
        Xt = torch.rand(*batch, 5, 2, dtype=DT, generator=torch.Generator().manual_seed(1))
        assert torch.allclose(ours.posterior(Xt).mean, ref.posterior(Xt).mean, atol=1e-8)


def test_custom_kernels_are_accepted():
    X, comps = _mini()
    model = PreferenceGP(X, comps, covar_module=ScaleKernel(LinearKernel()))
    assert isinstance(model.covar_module.base_kernel, LinearKernel)
    with torch.no_grad():
        assert torch.isfinite(model.eval().posterior(X).mean).all()


@pytest.mark.parametrize("likelihood_cls", LIKELIHOODS)
def test_botorch_likelihoods_mean_what_they_mean_in_botorch(likelihood_cls):
    model = PreferenceGP(*_mini(), likelihood=likelihood_cls())
    probit = likelihood_cls is PairwiseProbitLikelihood
    expected = ProbitLikelihood if probit else LogisticLikelihood
    assert isinstance(model.likelihood, expected)  # the clamped PairwiseProbit / PairwiseLogit
    # the probability of a comparison at utility difference 0.7, as BoTorch computes it
    utility = torch.tensor([0.7, 0.0], dtype=DT)
    D = torch.tensor([[1.0, -1.0]], dtype=DT)
    theirs = likelihood_cls().p(utility, D)
    z = 0.7 / model.likelihood.scale(torch.zeros(1, dtype=torch.long))
    assert torch.allclose(model.likelihood.probability(z), theirs, atol=1e-12)


def test_an_unknown_pairwise_likelihood_is_refused():
    class Custom(PairwiseProbitLikelihood):
        pass

    with pytest.raises(UnsupportedError, match="PairwiseProbitLikelihood"):
        PreferenceGP(*_mini(), likelihood=Custom())


# -------------------------------------------------------------------- posterior
@pytest.mark.parametrize("likelihood_cls", LIKELIHOODS)
@pytest.mark.parametrize("batch", [(), (2,)])
def test_posterior_equals_pairwise_gps_at_equal_hyperparameters(likelihood_cls, batch):
    X, comps = _data(batch=batch, seed=3)
    ref, ours = _pair(X, comps, likelihood_cls, covar_module=_tame_kernel(batch=batch))
    Xt = torch.cat([X, torch.rand(*batch, 7, 2, dtype=DT)], -2)
    with torch.no_grad():
        pr, po = ref.posterior(Xt), ours.posterior(Xt)
        assert torch.allclose(ours.utility, ref.utility, atol=1e-7)
        assert torch.allclose(po.mean, pr.mean, atol=1e-7)
        assert torch.allclose(po.covariance_matrix, pr.covariance_matrix, atol=1e-7)


@pytest.mark.parametrize("batch", [(), (2,)])
def test_initial_utility_orders_the_compared_items(batch):
    X, comps = _mini(batch)
    model = PreferenceGP(X, comps)
    order = torch.topk(model.utility, k=2, dim=-1).indices.unsqueeze(-2)
    assert torch.equal(order, comps)


@pytest.mark.parametrize("batch", [(), (2,)])
def test_posterior_shapes_transform_and_output_indices(batch):
    model = PreferenceGP(*_mini(batch)).eval()
    X = torch.rand(*batch, 3, 2, dtype=DT)
    post = model.posterior(X)
    assert isinstance(post, GPyTorchPosterior)
    assert post.mean.shape == post.variance.shape == (*batch, 3, 1)
    scalarized = model.posterior(X, posterior_transform=ScalarizedPosteriorTransform(torch.ones(1)))
    assert torch.equal(scalarized.mean, post.mean)
    assert model.posterior(torch.rand(4, *batch, 3, 2, dtype=DT)).mean.shape == (4, *batch, 3, 1)
    with pytest.raises(BotorchUnsupportedError):  # prefopt's error, caught as BoTorch's
        model.posterior(X, output_indices=[1])


def test_input_transform_keeps_the_untransformed_datapoints():
    X, comps = _mini()
    tf = Normalize(d=2, bounds=torch.tensor([[0.0, 0.0], [0.5, 1.5]], dtype=DT))
    model = PreferenceGP(X, comps, input_transform=tf)
    assert torch.equal(model.datapoints, X)


# ------------------------------------------------------------- prior-only model
def test_none_none_is_a_prior_only_model():
    X, comps = _mini()
    prior = PreferenceGP(None, None)
    assert prior.datapoints is None and prior.utility is None
    assert prior.batch_shape == torch.Size()
    with pytest.raises(InputDataError, match="without datapoints"):
        prior(X)  # training mode: nothing to fit
    post = prior.eval().posterior(X)
    theirs = PairwiseGP(None, None).to(DT).eval().posterior(X)
    assert torch.allclose(post.mean, theirs.mean)
    assert torch.allclose(post.covariance_matrix, theirs.covariance_matrix)
    conditioned = prior.condition_on_observations(X, comps)
    assert conditioned.datapoints is X and conditioned.comparisons is comps


def test_set_train_data_replaces_the_data_and_strict_guards_shapes():
    X, comps = _data(seed=1)
    model = PreferenceGP(X[:8], comps[comps.max(-1).values < 8])
    model.set_train_data(X, comps, update_model=True)
    fresh = PreferenceGP(X, comps)
    with torch.no_grad():
        assert torch.allclose(model.eval().posterior(X).mean, fresh.eval().posterior(X).mean)
    with pytest.raises(InputDataError, match="strict"):
        model.set_train_data(X.unsqueeze(0), comps.unsqueeze(0), strict=True)
    with pytest.raises(InputDataError, match="strict"):
        model.set_train_data(X, comps[:-1], strict=True)
    model.set_train_data(X, comps, strict=True)  # the same shapes: accepted


# ---------------------------------------------------------------- consolidation
@pytest.mark.parametrize("batch", [(), (2,)])
def test_duplicate_datapoints_are_consolidated_as_pairwise_gp_does(batch):
    X, comps = _mini(batch)
    n = X.shape[-2]
    dup_X = torch.cat([X, X[..., :2, :]], -2)
    extra = torch.tensor([[n, n + 1]]).expand(*batch, 1, 2)
    dup_comps = torch.cat([comps, extra], -2)
    ref = PairwiseGP(dup_X, dup_comps)
    model = PreferenceGP(dup_X, dup_comps)
    assert model.unconsolidated_datapoints is dup_X
    assert model.unconsolidated_comparisons is dup_comps
    assert torch.equal(model.datapoints, ref.consolidated_datapoints)
    assert torch.equal(model.comparisons, ref.consolidated_comparisons)
    if batch:  # no consolidation in a batch
        assert model.datapoints is dup_X and model.consolidated_indices is None
        assert model.unconsolidated_utility.shape == model.utility.shape
    else:
        assert model.n == n and model.unconsolidated_utility.shape == (n + 2,)
        utility = model.utility
        assert torch.equal(model.unconsolidated_utility, utility[ref.consolidated_indices])
    mll = LaplaceMarginalLogLikelihood(model.likelihood, model)
    assert torch.isfinite(mll())


# ------------------------------------------------------------------- MLL, fitting
def test_both_mll_orders_and_pairwise_laplace_mll_fit_the_same():
    X, comps = _data(n=30, m=40, seed=2)
    fitted = []
    for make in (
        lambda m: LaplaceMarginalLogLikelihood(m),
        lambda m: LaplaceMarginalLogLikelihood(m.likelihood, m),
        lambda m: LaplaceMarginalLogLikelihood(likelihood=m.likelihood, model=m),
        lambda m: PairwiseLaplaceMarginalLogLikelihood(m.likelihood, m),
    ):
        model = PreferenceGP(X, comps)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the fit converges cleanly
            fit_gpytorch_mll(make(model))
        fitted.append(torch.cat([p.detach().reshape(-1) for p in model.parameters()]))
    assert abs(float(model.covar_module.outputscale) - 1.0) > 1e-2  # moved from its start
    for other in fitted[1:]:
        assert torch.allclose(other, fitted[0], rtol=1e-6, atol=1e-9)


def test_an_mll_that_cannot_fit_a_preference_gp_says_what_to_use():
    model = PreferenceGP(*_mini())
    with pytest.raises(UnsupportedError, match="LaplaceMarginalLogLikelihood"):
        fit_gpytorch_mll(MarginalLogLikelihood(model.likelihood, model))
    with pytest.raises(UnsupportedError, match="log_marginal_likelihood"):
        gp = SingleTaskGP(torch.rand(3, 1, dtype=DT), torch.rand(3, 1, dtype=DT))
        LaplaceMarginalLogLikelihood(gp)


# ---------------------------------------------------------------- state dicts
@pytest.mark.parametrize("batch", [(), (2,)])
def test_state_dicts_load_across_and_loading_recomputes_the_mode(batch):
    X, comps = _data(batch=batch, seed=4)
    ref = PairwiseGP(X, comps)
    ref.covar_module.outputscale = torch.full(batch, 0.7, dtype=DT)
    ref.covar_module.base_kernel.lengthscale = 0.3
    ref.set_train_data(X, comps, update_model=True)
    ours = PreferenceGP(X, comps)
    assert ours.utility is not None  # the mode at the initial hyperparameters, cached
    ours.load_state_dict(ref.state_dict())  # PairwiseGP's data buffers are skipped
    assert ours.covar_module.raw_outputscale.shape == torch.Size(batch)  # one per member
    assert ours._cache_valid(ours._key())  # the mode was recomputed for the loaded values
    with torch.no_grad():
        assert torch.allclose(ours.utility, ref.utility, atol=1e-7)
    back = PairwiseGP(X, comps)
    back.load_state_dict(ours.state_dict())
    with torch.no_grad():
        Xt = torch.rand(*batch, 4, 2, dtype=DT)
        assert torch.allclose(back.posterior(Xt).mean, ours.eval().posterior(Xt).mean, atol=1e-7)
    result = ours.load_state_dict(ours.state_dict(), strict=True)
    assert not result.missing_keys and not result.unexpected_keys


def test_a_batch_member_loads_into_an_unbatched_model():
    X, comps = _data(batch=(2,), seed=5)
    batched = PreferenceGP(X, comps)
    batched.covar_module.outputscale = torch.tensor([0.5, 2.0], dtype=DT)
    single = PreferenceGP(X[1], comps[1])
    state = batched.state_dict()
    for key in ("covar_module.raw_outputscale", "covar_module.base_kernel.raw_lengthscale"):
        state[key] = state[key][1]  # the hyperparameters of member 1
    single.load_state_dict(state)
    with torch.no_grad():
        Xt = torch.rand(5, 2, dtype=DT)
        assert torch.allclose(
            single.eval().posterior(Xt).mean, batched.eval().posterior(Xt).mean[1], atol=1e-10
        )


# ------------------------------------------------------- conditioning, fantasies
@pytest.mark.parametrize("batch", [(), (2,)])
def test_fantasies_broadcast_and_equal_a_loop_over_batch_members(batch):
    X, comps = _mini(batch)
    model = PreferenceGP(X, comps, likelihood=PairwiseLogitLikelihood()).eval()
    X_f, comps_f = _mini((2, *batch), seed=7)
    with pytest.raises(BotorchUnsupportedError):
        model.condition_on_observations(X_f, comps_f[..., 0])
    cm = model.condition_on_observations(X_f[0], comps_f)  # same inputs for every fantasy
    assert cm is not model
    for Xt in (
        torch.rand(4, 2, dtype=DT),
        torch.rand(*batch, 4, 2, dtype=DT),
        torch.rand(2, *batch, 4, 2, dtype=DT),
    ):
        post = cm.posterior(Xt)
        assert post.mean.shape == (2, *batch, 4, 1)
    if batch:
        Xt = torch.rand(4, 2, dtype=DT)
        single = PreferenceGP(X[0], comps[0], likelihood=PairwiseLogitLikelihood()).eval()
        state = model.state_dict()
        for key in ("covar_module.raw_outputscale", "covar_module.base_kernel.raw_lengthscale"):
            state[key] = state[key][0]
        single.load_state_dict(state)
        cs = single.condition_on_observations(X_f[0][0], comps_f[:, 0])
        assert torch.allclose(cm.posterior(Xt).mean[:, 0], cs.posterior(Xt).mean, atol=1e-8)


def test_fantasize_with_a_pairwise_sampler_gives_a_preference_gp():
    X, comps = _data()
    model = PreferenceGP(X, comps).eval()
    sampler = PairwiseSobolQMCNormalSampler(sample_shape=torch.Size([3]), seed=0)
    for noise in (None, False):
        fant = model.fantasize(torch.rand(4, 2, dtype=DT), sampler, observation_noise=noise)
        assert isinstance(fant, PreferenceGP) and fant.batch_shape == (3,)


# ------------------------------------------------------------- acquisitions
def test_acquisition_functions_give_pairwise_gps_values():
    X, comps = _data(n=20, m=30, seed=6)
    ref, ours = _pair(X, comps, covar_module=_tame_kernel())
    Xq = torch.rand(6, 2, 2, dtype=DT, generator=torch.Generator().manual_seed(2))
    mc = torch.rand(32, 2, dtype=DT, generator=torch.Generator().manual_seed(3))

    def values(model):
        out = {
            "eubo": AnalyticExpectedUtilityOfBestOption(pref_model=model)(Xq),
            "qeubo": qExpectedUtilityOfBestOption(
                pref_model=model, sampler=SobolQMCNormalSampler(torch.Size([64]), seed=0)
            )(Xq),
            "mc_variance": PairwiseMCPosteriorVariance(
                model,
                objective=GenericMCObjective(lambda Y, X=None: torch.sigmoid(Y).squeeze(-1)),
                sampler=SobolQMCNormalSampler(torch.Size([64]), seed=0),
            )(Xq),
            "qnipv": qNegIntegratedPosteriorVariance(
                model, mc_points=mc, sampler=PairwiseSobolQMCNormalSampler(torch.Size([1]), seed=0)
            )(Xq),
            "simple_regret": qSimpleRegret(
                model, sampler=SobolQMCNormalSampler(torch.Size([64]), seed=0)
            )(Xq),
        }
        torch.manual_seed(0)  # BALD draws its samples from the global generator
        out["bald"] = PairwiseBayesianActiveLearningByDisagreement(pref_model=model)(Xq)
        return out

    with torch.no_grad():
        theirs, mine = values(ref), values(ours)
    for name in theirs:
        assert torch.allclose(mine[name], theirs[name], atol=1e-6, rtol=1e-5), name


def test_learned_objective_and_optimize_acqf_run_as_with_pairwise_gp():
    # BOPE: a preference model over 2 outcomes, used as the objective of outcome samples
    Y, comps = _data(n=12, m=16, seed=8)
    ref, ours = _pair(Y, comps, covar_module=_tame_kernel())
    samples = torch.rand(8, 5, 3, 2, dtype=DT)  # sample_shape x batch x q x m
    values = []
    for model in (ref, ours):
        torch.manual_seed(0)  # the objective's sampler seeds itself from the global generator
        objective = LearnedObjective(pref_model=model, sample_shape=torch.Size([4]))
        values.append(objective(samples))
    assert values[0].shape == values[1].shape == (32, 5, 3)
    assert torch.allclose(values[0], values[1], atol=1e-6)
    eubo = AnalyticExpectedUtilityOfBestOption(pref_model=ours)
    bounds = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=DT)
    cand, value = optimize_acqf(eubo, bounds=bounds, q=2, num_restarts=2, raw_samples=16)
    assert cand.shape == (2, 2) and torch.isfinite(value)


# ------------------------------------------------------------- errors, warnings
def test_errors_and_warnings_are_botorchs_classes():
    with pytest.warns(BotorchInputDataWarning, match="float32"):
        PreferenceGP(torch.rand(4, 2), torch.tensor([[0, 1]]))
    model = PreferenceGP(*_mini()).eval()
    with pytest.raises(BotorchUnsupportedError):
        model.condition_on_observations(torch.rand(2, 2, dtype=DT), torch.rand(1, 2, dtype=DT))
    with pytest.raises(UnsupportedError):  # the same error, caught as prefopt's
        model.condition_on_observations(torch.rand(2, 2, dtype=DT), torch.rand(1, 2, dtype=DT))


def test_pairwise_gps_solver_options_have_their_documented_meaning():
    X, comps = _data()
    model = PreferenceGP(X, comps, xtol=1e-4, maxfev=7, jitter=1e-5, consolidate_atol=0.0)
    assert (model.newton_tol, model.max_newton_iter, model._jitter) == (1e-4, 7, 1e-5)
    assert PreferenceGP(X, comps).newton_tol == 1e-10  # None: prefopt's tighter default
    for option in ("jitter", "consolidate_atol", "consolidate_rtol", "nugget"):
        with pytest.raises(InputDataError, match=option):
            PreferenceGP(X, comps, **{option: -1.0})
