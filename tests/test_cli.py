from __future__ import annotations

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


def test_demo_gp(tmp_path):
    result = runner.invoke(app, ["demo-gp", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "posterior.png").exists()
