from __future__ import annotations

import pytest
from typer.testing import CliRunner

from prefopt.cli import app

runner = CliRunner()


def test_help_lists_the_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for word in ("demo", "study", "gait"):
        assert word in result.output


def test_study_command_writes_outputs(tmp_path):
    result = runner.invoke(
        app,
        [
            "study",
            "cospar-2d",
            "--variant",
            "n2_b0",
            "--runs",
            "2",
            "--trials",
            "6",
            "--out",
            str(tmp_path),
        ],
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "results.csv").exists() and (tmp_path / "summary.txt").exists()


def test_unknown_study_is_a_clear_error(tmp_path):
    result = runner.invoke(app, ["study", "nope", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "unknown study" in result.output


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["compass-gait", "--function", "h3"], "--function does not apply"),
        (["compass-gait", "--no-coactive"], "--coactive does not apply"),
        (["cospar-2d", "--redraws", "50"], "--redraws does not apply"),
        (["exo-polynomials", "--variant", "n3_b0"], "--variant does not apply"),
        (["linecospar-hartmann", "--reference-numerics"], "--reference-numerics does not"),
        (["linecospar-hartmann", "--credit", "gpr"], "--credit does not apply"),
        (["dps-riverswim", "--trials", "5"], "--trials does not apply"),
        (["dps-bandit", "--method", "psrl"], "--method does not apply"),
        (["compass-gait", "--runs", "-1"], "--runs must be >= 1"),
        (["cospar-2d", "--trials", "0"], "--trials must be >= 1"),
    ],
)
def test_study_refuses_options_it_does_not_use(tmp_path, args, match):
    result = runner.invoke(app, ["study", *args, "--out", str(tmp_path)])
    assert result.exit_code == 2, result.output
    assert match in " ".join(result.output.split())
    assert not (tmp_path / "results.csv").exists()


def test_study_options_that_apply_are_used(tmp_path):
    result = runner.invoke(
        app,
        ["study", "linecospar-hartmann", "--function", "h3", "--variant", "n3_b0", "--no-coactive"]
        + ["--redraws", "2", "--runs", "1", "--trials", "6", "--out", str(tmp_path)],
    )
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())  # rich wraps long lines
    assert "h3_n3_b0_redraws2" in text and "suggestions per run: 0.0" in text


def test_flag_pairs_accept_their_negative_form(tmp_path):
    result = runner.invoke(
        app,
        ["study", "cospar-2d", "--variant", "n2_b0", "--no-reference-numerics", "--runs", "1"]
        + ["--trials", "4", "--out", str(tmp_path)],
    )
    assert result.exit_code == 0, result.output


def test_demo_gp(tmp_path):
    result = runner.invoke(app, ["demo-gp", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "posterior.png").exists()


@pytest.mark.parametrize(
    ("study", "strategy", "extra"),
    [
        ("cospar-2d", "dps", ["--variant", "n1_b1"]),
        ("cospar-2d", "random", ["--variant", "n2_b0"]),
        ("exo-polynomials", "random", ["--no-coactive"]),
    ],
)
def test_study_takes_a_strategy_and_records_it(tmp_path, study, strategy, extra):
    import pandas as pd

    result = runner.invoke(
        app,
        ["study", study, "--strategy", strategy, "--runs", "2", "--trials", "4"]
        + [*extra, "--out", str(tmp_path)],
    )
    assert result.exit_code == 0, result.output
    frame = pd.read_csv(tmp_path / "results.csv")
    assert (frame["strategy"] == strategy).all() and len(frame) == 8


def test_study_refuses_an_unknown_or_misplaced_strategy(tmp_path):
    result = runner.invoke(
        app, ["study", "cospar-2d", "--strategy", "nope", "--out", str(tmp_path)]
    )
    assert result.exit_code == 2 and "unknown strategy" in " ".join(result.output.split())
    result = runner.invoke(
        app, ["study", "cospar-2d", "--strategy", "qeubo", "--out", str(tmp_path)]
    )
    assert result.exit_code == 2 and "box" in result.output
    result = runner.invoke(app, ["study", "dps-riverswim", "--strategy", "dps"])
    assert result.exit_code == 2 and "--strategy does not apply" in " ".join(result.output.split())
