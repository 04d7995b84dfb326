"""The answer-study loop: prefopt's CoSpar and LineCoSpar on AnswerGP, per-run generators."""

from __future__ import annotations

import pytest
import torch

from prefopt.acquisition.linecospar import LineCoSpar
from prefopt.acquisition.posterior_sampling import CoSpar
from prefopt.exceptions import InputDataError
from prefopt.experiments import answer_loop as loop
from prefopt.models.candidates import CandidateCache

f64 = torch.float64
PROBLEMS = ["cospar-2d", "linecospar-h6"]


def _user(band: float = 0.1):
    return loop.SimulatedUser(
        lambda v: v,
        link="deterministic",
        band=band,
        label_thresholds=loop.LABEL_THRESHOLDS,
        label_noise=loop.LABEL_NOISE,
    )


@pytest.mark.parametrize("name", PROBLEMS)
def test_batch_equals_loop_every_run_is_reproducible_alone(name):
    # one band refit at t = 10; (a seed whose incumbents have no exact ties: two actions
    # with the same label and no comparison between them have equal posterior means, and
    # rounding, which may differ with the batch size, picks one)
    kw = dict(trials=12, model_ties=True, use_labels=True, seed=0)
    values, normalized = loop.run_method(loop.study_problems(3)[name], _user(), runs=3, **kw)
    for r in range(3):
        v, nv = loop.run_method(loop.study_problems([r])[name], _user(), runs=[r], **kw)
        torch.testing.assert_close(v[0], values[r], rtol=0, atol=1e-12)
        torch.testing.assert_close(nv[0], normalized[r], rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", PROBLEMS)
def test_the_first_action_is_the_strategy_query_of_the_prior_model(name):
    """The loop's first action is prefopt's CoSpar / LineCoSpar query on the prior model."""
    problem = loop.study_problems([0])[name]
    values, _ = loop.run_method(
        problem, _user(), runs=[0], trials=1, model_ties=False, use_labels=False, seed=5
    )
    gens = loop._run_generators(5, torch.tensor([0]))
    lik = loop._likelihood(problem.preset, False, None)
    rows = loop._Rows(1, problem.dim, problem.grid)
    if problem.grid is not None:
        cache = CandidateCache(index=torch.arange(len(problem.grid)).expand(1, -1))
        model = rows.model(lik, problem, CandidateCache())
        query = CoSpar(model, 1, 1)(problem.grid, buffer=rows.points[:, :0], generator=gens)
    else:
        cache = CandidateCache()
        model = rows.model(lik, problem, cache)
        assert problem.bounds is not None and problem.step is not None
        query = LineCoSpar(model, problem.bounds, problem.step, 1, 1)(
            rows.points, visited_mask=rows.valid, buffer=rows.points[:, :0], generator=gens
        )
    expected = problem.values(query.points)
    torch.testing.assert_close(values[:, 0], expected[:, 0])


def test_box_actions_lie_on_the_line_step_and_repeats_reuse_the_registry():
    problem = loop.study_problems([0])["linecospar-h6"]
    rows = loop._Rows(2, 6, None)
    x = torch.tensor([[0.1] * 6, [0.2] * 6], dtype=f64)
    assert rows.register(x).tolist() == [1, 1]
    assert rows.register(x.flip(0)).tolist() == [2, 2]
    assert rows.register(x).tolist() == [1, 1]
    assert rows.valid.sum().item() == 4 and rows.points.shape[1] == 3
    values, _ = loop.run_method(
        problem, _user(), runs=2, trials=8, model_ties=False, use_labels=False, seed=0
    )
    assert torch.isfinite(values).all()


def test_the_band_chosen_by_evidence_is_the_grid_maximum():
    problem = loop.study_problems(2)["cospar-2d"]
    rows = loop._Rows(2, 2, problem.grid)
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(0, len(problem.grid), (2, 6), generator=g)
    for j, a in enumerate([0, 1, 1, 0, 1]):  # strict and tie answers
        rows.add(
            torch.stack([idx[:, j], idx[:, j + 1]], -1),
            torch.full((2,), a),
            torch.zeros(2, dtype=torch.long),
            torch.ones(2, dtype=f64),
        )
    lik = loop._likelihood(problem.preset, False, None)
    cache = CandidateCache(index=torch.arange(len(problem.grid)).expand(2, -1))
    chosen = loop._select_band(rows, lik, problem, cache)
    assert lik.run_band is None  # restored
    scale = float(lik.scale(torch.zeros(1, dtype=torch.long)))
    evidence = []
    for b in loop.BAND_GRID:
        lik.run_band = torch.full((2,), b * scale, dtype=f64)
        with torch.no_grad():
            evidence.append(rows.model(lik, problem, cache).log_marginal_likelihood())
    best = torch.tensor(loop.BAND_GRID, dtype=f64)[torch.stack(evidence).argmax(0)] * scale
    torch.testing.assert_close(chosen, best)


def test_a_wide_band_where_most_answers_are_ties_still_runs_with_ties_modelled():
    problem = loop.study_problems(2)["cospar-2d"]
    values, normalized = loop.run_method(
        problem, _user(0.5), runs=2, trials=5, model_ties=True, use_labels=False, seed=0
    )
    assert torch.isfinite(values).all() and normalized.shape == (2, 5)


def test_bad_run_ids_raise_input_data_error():
    with pytest.raises(InputDataError, match="run ids"):
        loop.study_problems([100])
    with pytest.raises(InputDataError, match="run ids"):
        loop.study_problems(0)
