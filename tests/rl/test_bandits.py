from __future__ import annotations

import math

import pandas as pd
import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.models.linear import LinearPosterior
from prefopt.rl.bandit_study import information_ratio, run_bandit_study
from prefopt.rl.bandits import (
    BANDIT_CREDITS,
    BANDIT_METHODS,
    DuelingBandit,
    DuelingFeedback,
    box_actions,
    run_dueling_bandit,
    sphere_actions,
)

D = torch.float64


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _gens(seeds):
    return [_gen(s) for s in seeds]


def test_sphere_actions_are_unit_and_poisson_disk():
    A = sphere_actions(60, 3, min_distance=0.25, batch_shape=(4,), generator=_gen(0))
    assert A.shape == (4, 60, 3)
    assert torch.allclose(A.norm(dim=-1), torch.ones(4, 60, dtype=D))
    dist = torch.cdist(A, A) + 10 * torch.eye(60, dtype=D)
    assert dist.min() >= 0.25
    again = sphere_actions(60, 3, min_distance=0.25, batch_shape=(4,), generator=_gen(0))
    assert torch.equal(A, again)
    with pytest.raises(InputDataError, match="min_distance"):
        sphere_actions(100, 3, min_distance=1.5, generator=_gen(0), max_proposals=500)


def test_box_actions_inside_bounds():
    bounds = torch.tensor([[0.0, -2.0], [1.0, 2.0]], dtype=D)
    A = box_actions(50, bounds, batch_shape=(3,), generator=_gen(1))
    assert A.shape == (3, 50, 2)
    assert ((A - bounds[0]) >= 0).all() and ((bounds[1] - A) >= 0).all()
    with pytest.raises(InputDataError, match="upper > lower"):
        box_actions(5, bounds.flip(0))


@pytest.mark.parametrize("spec", ["logistic:2", "probit:0.5", "gaussian:0.3"])
def test_feedback_frequencies_match_probabilities(spec):
    fb = DuelingFeedback.parse(spec)
    diff = torch.full((20000,), 0.4, dtype=D)
    g = _gen(2)
    u, z = (
        torch.rand(20000, generator=g, dtype=D),
        torch.randn(20000, generator=g, dtype=D),
    )
    first, _ = fb.observe(diff, u, z)
    p = float(fb.prob_first(diff[:1]))
    assert abs(first.double().mean().item() - p) < 0.015
    if fb.kind != "logistic":  # probit and the sign of gaussian feedback agree
        assert math.isclose(p, float(torch.special.ndtr(torch.tensor(0.4 / fb.scale, dtype=D))))


@pytest.mark.parametrize(
    "kwargs",
    [{"method": "dps", "credit": c} for c in BANDIT_CREDITS]
    + [{"method": m} for m in BANDIT_METHODS if m != "dps"],
)
def test_batch_equals_loop(kwargs):
    problem = DuelingBandit.random(3, num_actions=20, feedback="logistic:2", generator=_gen(3))
    seeds = [11, 12, 13]
    batched = run_dueling_bandit(problem, iterations=15, generator=_gens(seeds), **kwargs)
    for i, s in enumerate(seeds):
        single = run_dueling_bandit(problem[i], iterations=15, generator=_gens([s]), **kwargs)
        assert torch.equal(batched.chosen[i], single.chosen[0])
        assert torch.allclose(batched.regret[i], single.regret[0], atol=1e-12)


def test_dps_beats_random_by_a_clear_margin():
    problem = DuelingBandit.random(
        20, num_actions=50, feedback="logistic:2", utility_var=1 / 3, generator=_gen(4)
    )
    final = {}
    for method in ("dps", "random", "sparring", "self-sparring"):
        res = run_dueling_bandit(
            problem,
            method,
            credit="logistic",
            iterations=60,
            prior_var=1 / 3,
            generator=_gen(5),
        )
        final[method] = res.cumulative_regret[:, -1].mean().item()
        assert (res.regret >= -1e-12).all()
    assert final["dps"] < 0.35 * final["random"]
    assert final["dps"] < final["sparring"] and final["dps"] < final["self-sparring"]


def test_blr_with_gaussian_feedback_concentrates_on_truth():
    problem = DuelingBandit.random(5, num_actions=30, feedback="gaussian:0.2", generator=_gen(6))
    res = run_dueling_bandit(problem, "dps", credit="blr", iterations=80, generator=_gen(7))
    err = (res.posterior(80).mean - problem.utility).norm(dim=-1)
    assert (err < 0.3 * problem.utility.norm(dim=-1)).all()


def test_results_frame_is_tidy():
    problem = DuelingBandit.random(2, num_actions=10, generator=_gen(8))
    res = run_dueling_bandit(problem, "dps", credit="blr", iterations=5, generator=_gen(9))
    df = res.to_frame()
    assert len(df) == 10
    assert {"run", "iteration", "regret", "cumulative_regret", "method"} <= set(df.columns)
    last = df[df["iteration"] == 5].sort_values("run")["cumulative_regret"].to_numpy()
    assert torch.allclose(torch.tensor(last), res.regret.sum(-1))


def test_information_ratio_below_d_and_two_estimates_agree():
    d = 3
    problem = DuelingBandit.random(
        10,
        num_actions=40,
        feedback="gaussian:0.3",
        utility_var=1 / d,
        generator=_gen(10),
    )
    res = run_dueling_bandit(
        problem, "dps", credit="blr", iterations=30, prior_var=1 / d, generator=_gen(11)
    )
    for t in (1, 10, 30):
        est = information_ratio(
            res.posterior(t),
            problem.actions,
            problem.feedback,
            num_samples=512,
            generator=_gen(t),
        )
        assert torch.isfinite(est.ratio).all() and (est.ratio < d).all()
        assert (est.information >= 0).all() and (est.regret >= 0).all()
    # at low signal-to-noise the gaussian-channel information is
    # Var(E[y | x*]) / (2 s^2): the grid integral against the closed form on the
    # same draws and duels
    post, s = res.posterior(1), 20.0
    est = information_ratio(
        post, problem.actions, f"gaussian:{s}", num_samples=256, generator=_gen(0)
    )
    var = est.regret**2 / est.variance_ratio
    assert torch.allclose(est.information, var / (2 * s**2), rtol=0.02)


def test_information_ratio_is_zero_when_the_posterior_is_certain():
    post = LinearPosterior(torch.tensor([[1.0, 0.0]], dtype=D), 1e-9 * torch.eye(2, dtype=D)[None])
    A = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]]], dtype=D)
    est = information_ratio(post, A, "logistic:1", num_samples=64, generator=_gen(0))
    assert est.ratio.item() == 0.0 and est.regret.item() == 0.0


def test_run_bandit_study_writes_outputs(tmp_path):
    study = run_bandit_study(
        credit="blr",
        noise="gaussian:0.5",
        runs=3,
        iterations=6,
        out_dir=tmp_path,
        num_actions=15,
        info_every=3,
        info_samples=64,
    )
    for key in ("results", "summary", "cumulative_regret", "information_plot"):
        assert study.paths[key].exists()
    assert set(study.results["method"]) == set(BANDIT_METHODS)
    assert "cumulative regret" in study.paths["summary"].read_text().lower()


def test_a_bandit_run_does_not_depend_on_the_number_of_runs(tmp_path):
    kw = dict(credit="blr", noise="gaussian:0.5", iterations=5, num_actions=10, info_every=0)
    one = run_bandit_study(runs=1, out_dir=tmp_path / "one", **kw).results
    three = run_bandit_study(runs=3, out_dir=tmp_path / "three", **kw).results
    first = three[three["run"] == 0].reset_index(drop=True)
    pd.testing.assert_frame_equal(one.reset_index(drop=True), first)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda p: run_dueling_bandit(p, "ucb"), "unknown method"),
        (lambda p: run_dueling_bandit(p, "dps", credit="nope"), "unknown credit"),
        (lambda p: run_dueling_bandit(p, iterations=0), "iterations"),
        (lambda p: run_dueling_bandit(p, prior_var=-1.0), "prior_var"),
        (lambda p: DuelingBandit(p.actions, p.utility[:, :2]), "runs x d"),
        (lambda p: DuelingBandit(p.actions * math.nan, p.utility), "finite"),
        (lambda p: DuelingFeedback.parse("cauchy:1"), "unknown feedback"),
        (lambda p: DuelingFeedback.parse("logistic:-1"), "positive"),
        (lambda p: DuelingFeedback.parse("logistic:abc"), "number"),
        (lambda p: DuelingBandit.random(2, action_set="torus"), "action_set"),
        (lambda p: sphere_actions(0), "num_actions"),
        (
            lambda p: information_ratio(
                LinearPosterior(torch.zeros(2, 3, dtype=D), torch.eye(3, dtype=D).expand(2, 3, 3)),
                p.actions[:, :, :2],
                "logistic:1",
            ),
            "actions",
        ),
    ],
)
def test_bad_input(call, match):
    problem = DuelingBandit.random(2, num_actions=5, generator=_gen(12))
    with pytest.raises(InputDataError, match=match):
        call(problem)


def test_sparring_ucb1_tries_every_arm_first_then_exploits():
    problem = DuelingBandit.random(2, num_actions=6, feedback="logistic:50", generator=_gen(13))
    res = run_dueling_bandit(problem, "sparring", iterations=80, generator=_gen(14))
    for learner in range(2):
        first_six = res.chosen[:, :6, learner].sort(-1).values
        assert torch.equal(first_six, torch.arange(6).expand(2, 6))
    best = problem.values.argmax(-1)  # near-deterministic feedback: the best arm dominates
    late = (res.chosen[:, 40:] == best[:, None, None]).double().mean()
    assert late > 0.4  # uniform play would give 1/6


@pytest.mark.parametrize("runs", [0, -1])
def test_run_bandit_study_refuses_no_runs(tmp_path, runs):
    with pytest.raises(InputDataError, match="runs"):
        run_bandit_study(runs=runs, out_dir=tmp_path)


@pytest.mark.parametrize("action_set", ["sphere", "box"])
def test_random_instances_with_run_generators_do_not_depend_on_the_other_runs(action_set):
    from prefopt.random import RunGenerators

    def draw(runs: int) -> DuelingBandit:
        gens = RunGenerators.from_seeds(list(range(runs)))
        return DuelingBandit.random(runs, action_set=action_set, generator=gens)

    five, two = draw(5), draw(2)
    assert torch.equal(five.actions[:2], two.actions) and torch.equal(five.utility[:2], two.utility)
