"""The ties and ordinal studies: pathwise posterior draws, bands by evidence, outputs."""

from __future__ import annotations

import pandas as pd
import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.experiments import answer_studies as studies
from prefopt.models import laplace
from prefopt.models.ordinal import AnswerLikelihood

f64 = torch.float64


def _rows(R: int = 1):
    g = torch.Generator().manual_seed(0)
    X = torch.rand(5, 1, dtype=f64, generator=g)
    K = torch.exp(-0.5 * (X - X.T).square() / 0.3**2) + 1e-6 * torch.eye(5, dtype=f64)
    runs = studies._Runs(R, 1)
    runs.X = X.expand(R, 5, 1)
    for c, a, lv in (([0, 1], 1, 0), ([2, 1], 0, 0), ([3, 3], 4, 2), ([4, 0], 0, 0)):
        runs.add(
            torch.tensor([c]).expand(R, 2),
            torch.full((R,), a),
            torch.full((R,), lv),
            torch.ones(R, dtype=f64),
        )
    lik = AnswerLikelihood(
        "probit", noise=0.3, band=0.2, thresholds=[-0.5, 0.0, 0.5], label_noise=0.3
    ).fix()
    return runs, lik, K.expand(R, 5, 5)


def test_pathwise_draws_have_the_laplace_posterior_moments():
    R = 40000
    runs, lik, K = _rows(R)
    state, obs, _ = studies._mode(runs, lik, K, None)
    gen = torch.Generator().manual_seed(1)
    f0 = (torch.linalg.cholesky(K[0]) @ torch.randn(R, 5, 1, dtype=f64, generator=gen)).squeeze(-1)
    draws = studies._draw(state, obs, K, f0, f0, gen)  # R x 5
    mean, cov = laplace.posterior_moments(state, obs.cross(K), K)
    torch.testing.assert_close(draws.mean(0), mean[0], rtol=0, atol=0.02)
    torch.testing.assert_close(draws.T.cov(), cov[0], rtol=0, atol=0.02)


def test_the_band_chosen_by_evidence_is_the_grid_maximum():
    runs, lik, K = _rows(2)
    scale = float(lik.scale(torch.zeros(1, dtype=torch.long)))
    chosen = studies._select_band(runs, lik, K, scale)
    evidence = []
    for b in studies.BAND_GRID:
        state, _, link = studies._mode(runs, lik, K, torch.full((2,), b * scale, dtype=f64))
        evidence.append(laplace.log_evidence(state.gram, state, link, runs.weights))
    best = torch.tensor(studies.BAND_GRID, dtype=f64)[torch.stack(evidence).argmax(0)] * scale
    torch.testing.assert_close(chosen, best)


@pytest.mark.parametrize("name", ["ties", "ordinal"])
def test_a_small_study_writes_its_table_plots_and_summary(name, tmp_path):
    frame = studies.run_answer_study(name, runs=2, trials=6, bands=(0.1,), seed=0, out=tmp_path)
    table = pd.read_csv(tmp_path / "results.csv")
    assert list(table.columns[:5]) == ["method", "run", "trial", "value", "normalized_value"]
    assert len(table) == len(frame) == 2 * 2 * 6 * 2  # problems x methods x trials x runs
    assert table.normalized_value.between(0, 1).all()
    assert (tmp_path / "learning_curves_cospar-2d.png").exists()
    summary = (tmp_path / "summary.txt").read_text()
    assert "t6" in summary
    # both methods of a block start from the same first action
    first = table[table.trial == 1].groupby(["problem", "run"]).value.nunique()
    assert (first == 1).all()


def test_a_wide_band_where_most_answers_are_ties_still_runs_with_ties_modelled():
    problem = studies._problems(2)["cospar-2d"]
    user = studies.SimulatedUser(lambda v: v, link="deterministic", band=0.5)
    # a wide band: most answers are ties, and "ties modelled" still runs
    values, normalized = studies._run(
        problem, user, runs=2, trials=5, model_ties=True, use_labels=False, seed=0
    )
    assert torch.isfinite(values).all() and normalized.shape == (2, 5)


def test_bad_study_options_raise_input_data_error():
    with pytest.raises(InputDataError):
        studies.run_answer_study("votes", runs=1, trials=2)
    with pytest.raises(InputDataError):
        studies.run_answer_study("ties", runs=101, trials=2)
    with pytest.raises(InputDataError):
        studies.run_answer_study("ties", runs=1, trials=2, bands=(1.5,))


@pytest.mark.parametrize("name", ["ties", "ordinal"])
def test_the_study_command_runs_the_answer_studies(name, tmp_path):
    from typer.testing import CliRunner

    from prefopt.cli import app

    args = ["study", name, "--runs", "1", "--trials", "3", "--out", str(tmp_path)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "results.csv").exists() and (tmp_path / "summary.txt").exists()
    assert (tmp_path / "learning_curves_linecospar-h6.png").exists()
