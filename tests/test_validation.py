"""The shared validators, and the bad and extreme inputs that once failed, as regressions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from prefopt.exceptions import InputDataError, InputDataWarning, PrefoptError
from prefopt.random import RunGenerators
from prefopt.validation import (
    MAX_SEED,
    as_finite_tensor,
    as_generator,
    as_index_tensor,
    as_tensor,
    broadcast_batch,
    check_batch_memory,
    check_count,
    check_kernel_dims,
    check_mask,
    check_number,
    check_numbers,
    check_real,
    check_sample_memory,
    check_seed,
    validate_points,
)

D = torch.float64


def _data(n=8, d=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, d, dtype=D, generator=g)
    C = torch.tensor([[0, 1], [2, 3], [4, 5], [6, 7], [1, 2]])
    return X, C


# ------------------------------------------------------------------ validators
def test_array_likes_become_float64_or_long_tensors():
    assert as_tensor([[1, 2], [3, 4]], "x").dtype == D
    assert torch.equal(as_tensor(np.ones((2, 3)), "x"), torch.ones(2, 3, dtype=D))
    idx = as_index_tensor([[0, 1], [2, 3]], "comparisons")
    assert idx.dtype == torch.long and idx.shape == (2, 2)
    t = torch.ones(2, dtype=torch.float32)
    assert as_tensor(t, "x") is t  # tensors keep their dtype


@pytest.mark.parametrize(
    "value, match",
    [("rbf", "string"), ([[1, 2], [3]], "rectangular"), ([True, False], "numbers"), (None, "got")],
)
def test_non_numeric_values_are_refused_with_what_came(value, match):
    with pytest.raises(InputDataError, match=match):
        as_tensor(value, "x")


def test_indices_refuse_floats_and_bools():
    for bad in ([[0.5, 1.0]], torch.tensor([[0.0, 1.0]]), torch.tensor([[True, False]])):
        with pytest.raises(InputDataError, match="integer"):
            as_index_tensor(bad, "comparisons")


def test_half_precision_points_are_promoted_to_float64_with_a_warning():
    X = torch.rand(4, 2).half()
    with pytest.warns(InputDataWarning, match="float16"):
        out = validate_points(X)
    assert out.dtype == D and torch.equal(out, X.double())
    with pytest.warns(InputDataWarning, match="bfloat16"):
        assert validate_points(X.bfloat16()).dtype == D


def test_validate_points_names_shapes_and_counts_of_bad_values():
    X = torch.zeros(3, 2, dtype=D)
    X[1, 0] = float("nan")
    with pytest.raises(InputDataError, match=r"1 of 6 entries, shape \(3, 2\)"):
        validate_points(X)
    with pytest.raises(InputDataError, match=r"got shape \(3,\)"):
        validate_points(torch.zeros(3, dtype=D))
    with pytest.raises(InputDataError, match="floating"):
        validate_points(torch.zeros(3, 2, dtype=torch.long))


@pytest.mark.parametrize(
    "value, kwargs, match",
    [
        (float("nan"), {}, "finite"),
        (float("inf"), {}, "finite"),
        (True, {}, "real number"),
        ("0.1", {}, "string"),
        (-1.0, {"low": 0.0}, ">= 0.0"),
        (0.0, {"low": 0.0, "low_inclusive": False}, "> 0.0"),
        (2.0, {"high": 1.0}, "<= 1.0"),
    ],
)
def test_check_number_refuses_non_numbers_and_values_out_of_range(value, kwargs, match):
    with pytest.raises(InputDataError, match=match):
        check_number(value, "x", **kwargs)


def test_check_number_accepts_numpy_scalars_and_one_element_tensors():
    assert check_number(np.float32(0.5), "x") == 0.5
    assert check_number(torch.tensor([2.0]), "x", low=0.0) == 2.0
    check_numbers(a=(None, 0.0, 1.0), b=(0.5, 0.0, 1.0))
    with pytest.raises(InputDataError, match=r"b must be <= 1\.0"):
        check_numbers(a=(None, 0.0, 1.0), b=(1.5, 0.0, 1.0))
    check_real(a=float("nan"), b=3)  # range (and NaN) left to the caller
    with pytest.raises(InputDataError, match="b must be a real number"):
        check_real(a=1.0, b="3")


def test_integers_beyond_float_range_are_refused_not_overflowed():
    for value in (10**400, -(10**400)):
        with pytest.raises(InputDataError, match="value must be finite, got int"):
            check_number(value, "value")
    assert check_count(10, "runs", high=10) == 10
    with pytest.raises(InputDataError, match="runs must be an int <= 10, got int 1000"):
        check_count(10**400, "runs", high=10)


def test_counts_are_ints_not_floats_or_bools():
    assert check_count(np.int64(3), "runs") == 3
    for bad in (1.5, True, "3", 0):
        with pytest.raises(InputDataError, match="runs must be an int >= 1"):
            check_count(bad, "runs")


def test_shapes_that_do_not_broadcast_name_every_shape():
    assert broadcast_batch(a=(3, 1), b=(4,)) == (3, 4)
    with pytest.raises(InputDataError, match=r"datapoints \(3,\), comparisons \(2,\)"):
        broadcast_batch(datapoints=(3,), comparisons=(2,))


def test_masks_must_be_bool_and_fit():
    assert check_mask(torch.ones(1, dtype=torch.bool), (2, 3), "m").shape == (2, 3)
    with pytest.raises(InputDataError, match="bool tensor"):
        check_mask(torch.ones(1), (2, 3), "buffer_mask")
    with pytest.raises(InputDataError, match=r"shape \(2, 3\)"):
        check_mask(torch.ones(4, dtype=torch.bool), (2, 3), "buffer_mask")


def test_generators_and_int_seeds():
    g = torch.Generator()
    assert as_generator(g) is g and as_generator(None) is None
    runs = RunGenerators.from_seeds([1, 2])
    assert as_generator(runs) is runs
    a, b = as_generator(7), torch.Generator().manual_seed(7)
    assert torch.equal(torch.rand(3, generator=a), torch.rand(3, generator=b))
    assert as_generator(MAX_SEED).initial_seed() == MAX_SEED
    for bad, match in ((2**64, r"\[0, 2\^64\)"), (-1, r"\[0, 2\^64\)"), (0.5, "int seed"),
                       ("0", "int seed"), (True, "int seed")):  # fmt: skip
        with pytest.raises(InputDataError, match=match):
            as_generator(bad)
    with pytest.raises(InputDataError, match="64-bit"):
        check_seed(2**70, "--seed")


def test_prefopt_random_refuses_an_int_seed_at_a_draw():
    from prefopt import random as prandom

    with pytest.raises(InputDataError, match="as_generator"):
        prandom.randn((2,), 0)  # type: ignore[arg-type]
    assert len(prandom.make_run_generators(3, 5)) == 3  # a seed for the whole batch


def test_kernel_dimensions_must_match_the_data():
    from gpytorch.kernels import RBFKernel, ScaleKernel

    check_kernel_dims(ScaleKernel(RBFKernel(ard_num_dims=3)), 3)
    check_kernel_dims(ScaleKernel(RBFKernel()), 5)  # one shared lengthscale
    with pytest.raises(InputDataError, match="ard_num_dims=3 but the data have d = 2"):
        check_kernel_dims(ScaleKernel(RBFKernel(ard_num_dims=3)), 2)
    with pytest.raises(InputDataError, match="gpytorch Kernel"):
        check_kernel_dims("rbf", 2)


def test_finite_tensors_refuse_nan_inf_and_strings():
    assert as_finite_tensor(0.1, "x").dtype == D
    for bad in (float("inf"), torch.tensor([float("nan")]), "0.1", True):
        with pytest.raises(InputDataError):
            as_finite_tensor(bad, "step_length")


def test_a_batch_beyond_the_memory_is_refused_before_allocating():
    check_batch_memory(2, 1000, "study")
    with pytest.raises(InputDataError, match=r"need about .* GiB.*use at most \d+ runs"):
        check_batch_memory(10**9, 10**9, "study 'x'")


def test_samples_beyond_the_memory_are_refused_before_allocating(monkeypatch):
    import prefopt.memory as memory

    monkeypatch.setattr(memory, "available_memory", lambda: 24 * 1000 * 50)
    check_sample_memory(50, 1000)  # exactly fits
    with pytest.raises(InputDataError, match=r"51 joint samples of 1000 .*at most 50 samples"):
        check_sample_memory(51, 1000)


def test_cospar_with_1e11_samples_is_refused_before_drawing():
    from prefopt.acquisition import CoSpar
    from prefopt.models import PreferenceGP

    X, C = _data()
    cands = torch.rand(5, 2, dtype=D, generator=torch.Generator().manual_seed(1))
    strategy = CoSpar(PreferenceGP(X, C), num_samples=10**11, buffer_size=1)
    with pytest.raises(InputDataError, match=r"100000000000 joint samples of 5 values need about"):
        strategy(cands, generator=0)


# --------------------------------------------------------- regression cases
def test_preference_gp_takes_list_comparisons_and_refuses_bad_options():
    from prefopt.models import PreferenceGP

    X, C = _data()
    m = PreferenceGP(X, C.tolist())
    ref = PreferenceGP(X, C)
    assert torch.allclose(m.posterior(X).mean, ref.posterior(X).mean)
    with pytest.raises(InputDataError, match="Kernel"):
        PreferenceGP(X, C, covar_module="rbf")
    with pytest.raises(InputDataError, match="newton_tol must be finite"):
        PreferenceGP(X, C, newton_tol=float("nan"))
    with pytest.raises(InputDataError, match="max_newton_iter"):
        PreferenceGP(X, C, max_newton_iter=1.5)
    from prefopt.models import prefopt_kernel

    with pytest.raises(InputDataError, match="ard_num_dims=3"):
        PreferenceGP(X, C, covar_module=prefopt_kernel(3))


def test_float16_points_give_the_posterior_of_their_float64_values():
    from prefopt.models import PreferenceGP

    X, C = _data()
    with pytest.warns(InputDataWarning, match="float16"):
        m = PreferenceGP(X.half(), C)
        post = m.posterior(X[:3].half())
    ref = PreferenceGP(X.half().double(), C).posterior(X[:3].half().double())
    assert torch.allclose(post.mean, ref.mean) and torch.allclose(post.variance, ref.variance)


def test_preference_data_append_takes_list_weights():
    from prefopt.data import PreferenceData

    X, C = _data()
    data = PreferenceData(X, C).append(torch.rand(1, 2, dtype=D), [[8, 0]], weights=[0.5])
    assert data.weights is not None and float(data.weights[-1]) == 0.5
    assert data.comparisons[-1].tolist() == [8, 0]


def test_strategies_take_an_int_seed_as_its_generator_and_refuse_float_masks():
    from prefopt.acquisition import CoSpar
    from prefopt.models import PreferenceGP

    X, C = _data()
    cands = torch.rand(20, 2, dtype=D, generator=torch.Generator().manual_seed(1))
    strategy = CoSpar(PreferenceGP(X, C), num_samples=1, buffer_size=1)
    seeded = strategy(cands, generator=3)
    same = strategy(cands, generator=torch.Generator().manual_seed(3))
    assert torch.equal(seeded.points, same.points)
    with pytest.raises(InputDataError, match=r"torch\.Generator"):
        strategy(cands, generator="3")
    buffer = cands[:1]  # 1 x d (the model is not batched)
    with pytest.raises(InputDataError, match="buffer_mask must be a bool tensor"):
        strategy(cands, buffer=buffer, buffer_mask=torch.ones(1))
    with pytest.raises(InputDataError, match="buffer_mask must have shape"):
        strategy(cands, buffer=buffer, buffer_mask=torch.ones(3, dtype=torch.bool))
    with pytest.raises(InputDataError, match=r"broadcasts to \(\)"):
        strategy(cands, buffer=buffer.expand(3, 1, 2))


@pytest.mark.timeout(30)
@pytest.mark.parametrize("strategy", ["CoSpar", "DuelingPosteriorSampling"])
def test_a_nan_lengthscale_raises_instead_of_hanging(strategy):
    from prefopt import acquisition
    from prefopt.models import PreferenceGP, prefopt_kernel

    X, C = _data()
    k = prefopt_kernel(2)
    k.base_kernel.raw_lengthscale.data.fill_(float("nan"))
    cands = torch.rand(30, 2, dtype=D, generator=torch.Generator().manual_seed(1))
    with pytest.raises(PrefoptError) as info:
        getattr(acquisition, strategy)(PreferenceGP(X, C, covar_module=k))(cands, generator=0)
    assert str(info.value)


@pytest.mark.timeout(30)
def test_a_nan_lengthscale_with_a_candidate_prior_raises_instead_of_hanging():
    """The candidate prior's jitter loop never ended on NaN entries."""
    from prefopt.acquisition import CoSpar
    from prefopt.models import PreferenceGP, prefopt_kernel
    from prefopt.models.sampling import CandidatePrior

    X, C = _data()
    k = prefopt_kernel(2)
    k.base_kernel.raw_lengthscale.data.fill_(float("nan"))
    model = PreferenceGP(X, C, covar_module=k)
    cands = torch.cat([X, torch.rand(20, 2, dtype=D, generator=torch.Generator().manual_seed(1))])
    with pytest.raises(InputDataError, match="NaN or inf"):
        CandidatePrior.compute(model, cands)
    with pytest.raises(InputDataError, match="raw_lengthscale"):
        CoSpar(model, num_samples=2, buffer_size=0)(cands, generator=0)


def test_simulated_users_and_objectives_refuse_strings_and_nan():
    from prefopt.simulation.objectives import compass_gait_cot, compass_gait_objective
    from prefopt.simulation.users import SimulatedUser

    def utility(x):
        return x.sum(-1)

    with pytest.raises(InputDataError, match="mistake_probability must be a real number"):
        SimulatedUser(utility, mistake_probability="0.1")  # type: ignore[arg-type]
    with pytest.raises(InputDataError, match="skip_below must be finite"):
        SimulatedUser(utility, skip_below=float("nan"))
    with pytest.raises(InputDataError, match="num_points"):
        compass_gait_objective("24")  # type: ignore[arg-type]
    with pytest.raises(InputDataError, match="step_length must be finite"):
        compass_gait_cot(torch.tensor([float("inf")]))
    assert torch.equal(compass_gait_cot(0.13), compass_gait_cot(torch.tensor(0.13, dtype=D)))


def test_the_cot_polynomial_refuses_step_lengths_where_it_is_no_cost():
    from prefopt.simulation.objectives import COMPASS_GAIT_STEP_RANGE, compass_gait_cot

    lo, hi = COMPASS_GAIT_STEP_RANGE
    inside = torch.linspace(lo, hi, 301, dtype=D)
    assert bool((compass_gait_cot(inside) > 0).all())  # positive on the whole range
    for bad in (0.4, 1e300, -0.01):  # negative beyond 0.366 m, -inf far out
        with pytest.raises(InputDataError, match=r"step_length must be in \[0.0, 0.3\] m"):
            compass_gait_cot([0.13, bad])


def test_compass_gait_grids_beyond_their_caps_are_refused_at_once():
    from prefopt.simulation.objectives import (
        MAX_GRID_POINTS,
        MAX_SIMULATED_POINTS,
        compass_gait_objective,
        simulated_compass_gait_objective,
    )

    with pytest.raises(InputDataError, match=f"at most {MAX_GRID_POINTS}"):
        compass_gait_objective(10**9)
    with pytest.raises(InputDataError, match=f"at most {MAX_SIMULATED_POINTS} simulated"):
        simulated_compass_gait_objective(10**9)


def test_run_generators_from_seeds_check_every_seed():
    a = RunGenerators.from_seeds([3, np.int64(4), 2**64 - 1]).rand(2)[:2]
    b = RunGenerators.from_seeds(torch.tensor([3, 4])).rand(2)
    c = RunGenerators.from_seeds(np.array([3, 4])).rand(2)
    assert torch.equal(a, b) and torch.equal(b, c)  # the same seeds give the same draws
    for seeds, match in [
        ([2**64], r"seeds\[0\] must be in \[0, 2\^64\)"),
        ([0, -1], r"seeds\[1\] must be in"),
        ([1.5], r"seeds\[0\] must be an integer, got float"),
        ([True], r"must be an integer"),
        ("12", "must be a sequence of integer seeds, got str"),
        (torch.tensor([1.0]), "must be integers, got a torch.float32 tensor"),
        (np.array([0.5]), r"seeds\[0\] must be an integer, got float"),
    ]:
        with pytest.raises(InputDataError, match=match):
            RunGenerators.from_seeds(seeds)  # type: ignore[arg-type]


def test_robots_refuse_strings_and_nan_options():
    pytest.importorskip("pinocchio")
    from prefopt.robots import ExoskeletonSpec, GaitEvaluator, build_exoskeleton

    with pytest.raises(InputDataError, match="height must be a real number"):
        ExoskeletonSpec(height="1.75")  # type: ignore[arg-type]
    exo = build_exoskeleton()
    for key in ("min_clearance", "ik_tol"):
        with pytest.raises(InputDataError, match=f"{key} must be finite"):
            GaitEvaluator(exo, **{key: float("nan")})


# -------------------------------------------------------- extreme but valid
def test_lengthscale_1000_on_a_batched_6d_model_fits_to_a_finite_posterior():
    from botorch.fit import fit_gpytorch_mll

    from prefopt.models import LaplaceMarginalLogLikelihood, PreferenceGP, prefopt_kernel

    g = torch.Generator().manual_seed(0)
    X = torch.rand(3, 40, 6, dtype=D, generator=g)
    C = torch.stack([torch.randperm(40, generator=g)[:30].view(15, 2) for _ in range(3)])
    k = prefopt_kernel(6, torch.Size([3]))
    k.base_kernel.lengthscale = torch.tensor(1000.0, dtype=D)
    m = PreferenceGP(X, C, covar_module=k)
    fit_gpytorch_mll(LaplaceMarginalLogLikelihood(m))
    post = m.posterior(X[:, :5])
    assert torch.isfinite(post.mean).all() and bool((post.variance >= 0).all())


def test_500_repeated_comparisons_at_noise_1e3_in_the_logistic_utility():
    from prefopt.models import BayesianLogisticUtility, LogisticLikelihood

    X = torch.rand(10, 3, dtype=D, generator=torch.Generator().manual_seed(0))
    for C in (torch.tensor([[0, 1]]).repeat(500, 1), torch.tensor([[0, 1], [1, 0]]).repeat(250, 1)):
        m = BayesianLogisticUtility(X, C, likelihood=LogisticLikelihood(noise=1e-3))
        post = m.posterior(X)
        assert torch.isfinite(post.mean).all() and bool((post.variance >= 0).all())


def test_eubo_on_a_linear_utility_with_no_data_is_finite():
    from botorch.acquisition.preference import AnalyticExpectedUtilityOfBestOption

    from prefopt.models import BayesianLinearRegressionUtility, BayesianLogisticUtility

    pairs = torch.rand(4, 2, 3, dtype=D, generator=torch.Generator().manual_seed(0))
    for cls in (BayesianLinearRegressionUtility, BayesianLogisticUtility):
        value = AnalyticExpectedUtilityOfBestOption(cls(torch.zeros(0, 3, dtype=D)))(pairs)
        assert value.shape == (4,) and torch.isfinite(value).all()


@pytest.mark.parametrize("kernel", ["rbf", "matern"])
def test_no_comparisons_with_batched_test_points_give_the_prior(kernel):
    from gpytorch.kernels import MaternKernel, ScaleKernel

    from prefopt.models import PreferenceGP

    X, _ = _data()
    k = ScaleKernel(MaternKernel(nu=2.5)).double() if kernel == "matern" else None
    m = PreferenceGP(X, torch.zeros(0, 2, dtype=torch.long), covar_module=k)
    Xt = torch.rand(4, 3, 2, dtype=D, generator=torch.Generator().manual_seed(1))
    post = m.posterior(Xt)
    assert post.mean.shape == (4, 3, 1) and bool((post.mean == 0).all())
    prior = m.covar_module.outputscale + m.nugget
    assert torch.allclose(post.variance, prior.expand(4, 3, 1))
    assert post.rsample(torch.Size([2])).shape == (2, 4, 3, 1)


# ------------------------------------------------------------------ the CLI
@pytest.mark.parametrize(
    "args, match",
    [
        (["--seed", str(2**65)], "64-bit"),
        (["--runs", "1000000000"], "GiB"),
        (["--seed", str(2**64 - 10)], r"10\^6 \+ runs"),
    ],
)
def test_study_refuses_seeds_beyond_64_bits_and_workloads_beyond_memory(args, match, tmp_path):
    from typer.testing import CliRunner

    from prefopt.cli import app

    study = "dps-riverswim" if "10" in match else "compass-gait"
    result = CliRunner().invoke(app, ["study", study, *args, "--out", str(tmp_path)])
    assert result.exit_code == 2, result.output
    import re

    assert re.search(match, " ".join(result.output.split())), result.output
    assert not (tmp_path / "results.csv").exists()


def test_run_study_refuses_a_seed_beyond_64_bits_and_a_batch_beyond_memory(tmp_path):
    from prefopt.experiments.studies import run_study

    with pytest.raises(InputDataError, match="64-bit"):
        run_study("compass-gait", runs=2, trials=2, seed=2**64, out=tmp_path)
    with pytest.raises(InputDataError, match="GiB"):
        run_study("compass-gait", runs=10**9, trials=2, out=tmp_path)
    assert not (tmp_path / "results.csv").exists()
