"""Ax's modular BoTorch generator drives PreferenceGP: preferential BO and BOPE."""

from __future__ import annotations

import pytest

pytest.importorskip(
    "ax", reason="Ax is not installed: `pip install prefopt-hf[ax]` runs these tests"
)

import torch
from ax.adapter.torch import TorchAdapter
from ax.core.auxiliary import AuxiliaryExperiment, AuxiliaryExperimentPurpose
from ax.core.metric import Metric
from ax.core.objective import MultiObjective, Objective
from ax.core.optimization_config import (
    OptimizationConfig,
    PreferenceOptimizationConfig,
)
from ax.generators.torch.botorch_modular.generator import BoTorchGenerator
from ax.generators.torch.botorch_modular.surrogate import (
    ModelConfig,
    Surrogate,
    SurrogateSpec,
)
from ax.utils.common.constants import Keys
from ax.utils.testing.mock import mock_botorch_optimize_context_manager
from ax.utils.testing.preference_stubs import (
    get_pbo_experiment,
    pairwise_pref_metric_eval,
)
from botorch.acquisition import LearnedObjective
from botorch.acquisition.preference import qExpectedUtilityOfBestOption
from botorch.models.transforms.input import Normalize
from botorch.utils.datasets import RankingDataset

from prefopt.models import LaplaceMarginalLogLikelihood, PreferenceGP

PREF = Keys.PAIRWISE_PREFERENCE_QUERY.value
GEN_OPTIONS = {"optimizer_kwargs": {"num_restarts": 2, "raw_samples": 32}}


def _preference_spec(**options):
    """PreferenceGP for the preference metric (Ax's fallback there is PairwiseGP)."""
    config = ModelConfig(
        botorch_model_class=PreferenceGP,
        mll_class=LaplaceMarginalLogLikelihood,
        input_transform_classes=[Normalize],
        **options,
    )
    return SurrogateSpec(metric_to_model_configs={PREF: [config]})


def _preference_model(adapter):
    model = adapter.generator.surrogate._submodels[(PREF,)]
    assert isinstance(model, PreferenceGP)
    return model


def test_preferential_bo_loop_fits_and_asks_with_preference_gp():
    torch.manual_seed(0)  # Ax's stubs and samplers draw from the global generators
    experiment = get_pbo_experiment(
        num_parameters=2,
        num_experimental_metrics=0,
        num_experimental_trials=0,
        num_preference_trials=3,
        num_preference_trials_w_repeated_arm=0,
        include_sq=False,
    )
    objective = OptimizationConfig(Objective(metric=Metric(PREF), minimize=False))
    for step in range(2):
        adapter = TorchAdapter(
            experiment=experiment,
            generator=BoTorchGenerator(
                botorch_acqf_class=qExpectedUtilityOfBestOption,
                surrogate=Surrogate(surrogate_spec=_preference_spec()),
            ),
            optimization_config=objective,
            fit_tracking_metrics=False,
        )
        model = _preference_model(adapter)
        # every comparison so far, fitted: the outputscale left its initial value 1
        assert (model.n, model.m) == (6 + 2 * step, 3 + step)
        assert abs(float(model.covar_module.outputscale) - 1.0) > 1e-3
        run = adapter.gen(n=2, model_gen_options=GEN_OPTIONS)
        assert len(run.arms) == 2
        for arm in run.arms:
            assert all(10.0 <= v <= 30.0 for v in arm.parameters.values())
        trial = experiment.new_batch_trial(generator_run=run)
        trial.attach_batch_trial_data(
            raw_data=pairwise_pref_metric_eval({a.name: a.parameters for a in trial.arms})
        )
        trial.mark_running(no_runner_required=True)
        trial.mark_completed()
    assert len(experiment.trials) == 5


def test_bope_loop_uses_preference_gp_as_the_learned_objective():
    torch.manual_seed(0)
    outcomes = ["metric1", "metric2"]
    exploration = get_pbo_experiment(
        num_parameters=2,
        num_experimental_metrics=0,
        parameter_names=outcomes,
        num_experimental_trials=0,
        num_preference_trials=3,
        num_preference_trials_w_repeated_arm=3,
        unbounded_search_space=True,
        experiment_name="pe_exp",
    )
    config = PreferenceOptimizationConfig(
        objective=MultiObjective(
            objectives=[Objective(metric=Metric(name=m), minimize=False) for m in outcomes]
        ),
        preference_profile_name=exploration.name,
    )
    experiment = get_pbo_experiment(
        num_parameters=2,
        num_experimental_metrics=2,
        tracking_metric_names=outcomes,
        num_experimental_trials=4,
        num_preference_trials=0,
        num_preference_trials_w_repeated_arm=0,
        experiment_name="bo_exp",
        optimization_config=config,
    )
    experiment.add_auxiliary_experiment(
        purpose=AuxiliaryExperimentPurpose.PE_EXPERIMENT,
        auxiliary_experiment=AuxiliaryExperiment(experiment=exploration),
    )
    # few optimizer steps for the outcome GPs and the acquisition (Ax's own test mocks)
    with mock_botorch_optimize_context_manager():
        adapter = TorchAdapter(
            experiment=experiment,
            data=experiment.lookup_data(),
            generator=BoTorchGenerator(surrogate_spec=_preference_spec()),
        )
        run = adapter.gen(n=2)
    model = _preference_model(adapter)
    # 3 fresh pairs and 3 among earlier arms: 6 comparisons of the distinct arms
    compared = {arm.name for trial in exploration.trials.values() for arm in trial.arms}
    assert (model.n, model.m) == (len(compared), 6)
    objective = adapter.generator._acquisition.acqf.objective
    assert isinstance(objective, LearnedObjective) and objective.pref_model is model
    assert len(run.arms) == 2


def test_construct_inputs_reads_a_ranking_dataset_as_pairwise_gp_does():
    from botorch.models import PairwiseGP
    from botorch.utils.containers import SliceContainer

    values = torch.rand(4, 2, dtype=torch.float64)
    indices = torch.tensor([[0, 1], [2, 3], [1, 3]])
    ranks = torch.tensor([[1, 0], [0, 1], [1, 0]])  # rank 0 = the winner
    dataset = RankingDataset(
        X=SliceContainer(values=values, indices=indices, event_shape=torch.Size([4])),
        Y=ranks,
        feature_names=["x0", "x1"],
        outcome_names=[PREF],
    )
    ours = PreferenceGP.construct_inputs(dataset, xtol=1e-8)
    theirs = PairwiseGP.construct_inputs(dataset)
    assert torch.equal(ours["datapoints"], theirs["datapoints"])
    assert torch.equal(ours["comparisons"], theirs["comparisons"])
    assert ours["xtol"] == 1e-8  # further constructor options pass through


@pytest.mark.parametrize("mll_name", ["laplace", "pairwise_laplace", "exact"])
def test_axs_fitting_dispatch_fits_a_preference_gp_with_a_laplace_evidence(mll_name):
    from ax.generators.torch.botorch_modular.utils import fit_botorch_model
    from botorch.models.pairwise_gp import PairwiseLaplaceMarginalLogLikelihood
    from gpytorch.mlls import ExactMarginalLogLikelihood

    mll_class = {
        "laplace": LaplaceMarginalLogLikelihood,
        "pairwise_laplace": PairwiseLaplaceMarginalLogLikelihood,
        "exact": ExactMarginalLogLikelihood,  # Ax's default for classes not PairwiseGP
    }[mll_name]
    g = torch.Generator().manual_seed(0)
    X = torch.rand(20, 2, generator=g, dtype=torch.float64)
    comps = torch.arange(20).view(10, 2)
    comps = torch.where(
        (X[comps[:, 0]].sum(-1) > X[comps[:, 1]].sum(-1)).unsqueeze(-1), comps, comps.flip(-1)
    )
    model = PreferenceGP(X, comps)
    reference = PreferenceGP(X, comps)
    from botorch.fit import fit_gpytorch_mll

    fit_gpytorch_mll(LaplaceMarginalLogLikelihood(reference.likelihood, reference))
    fit_botorch_model(model, mll_class=mll_class)
    assert torch.allclose(
        model.covar_module.outputscale, reference.covar_module.outputscale, rtol=1e-6
    )
