"""The ties and ordinal studies: their table, plots, summary and command."""

from __future__ import annotations

import pandas as pd
import pytest

from prefopt.exceptions import InputDataError
from prefopt.experiments import answer_studies as studies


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


def test_bad_study_options_raise_input_data_error():
    with pytest.raises(InputDataError):
        studies.run_answer_study("votes", runs=1, trials=2)
    with pytest.raises(InputDataError):
        studies.run_answer_study("ties", runs=101, trials=2)
    with pytest.raises(InputDataError):
        studies.run_answer_study("ties", runs=1, trials=2, bands=(1.5,))
    with pytest.raises(InputDataError, match="trials"):
        studies.run_answer_study("ties", runs=1, trials=0)
    with pytest.raises(InputDataError, match="problems"):
        studies.run_answer_study("ordinal", runs=1, trials=2, problems=())


@pytest.mark.parametrize("name", ["ties", "ordinal"])
def test_the_study_command_runs_the_answer_studies(name, tmp_path):
    from typer.testing import CliRunner

    from prefopt.cli import app

    args = ["study", name, "--runs", "1", "--trials", "3", "--out", str(tmp_path)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "results.csv").exists() and (tmp_path / "summary.txt").exists()
    assert (tmp_path / "learning_curves_linecospar-h6.png").exists()
