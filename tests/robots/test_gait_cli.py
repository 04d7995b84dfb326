from __future__ import annotations

import json

import pytest

pytest.importorskip("pinocchio")

from typer.testing import CliRunner

from prefopt.robots.cli import gait_app

runner = CliRunner()


def test_evaluate_table() -> None:
    result = runner.invoke(gait_app, ["evaluate"])
    assert result.exit_code == 0, result.output
    assert "cost_of_transport" in result.output
    assert "feasible" in result.output


def test_evaluate_json() -> None:
    result = runner.invoke(gait_app, ["evaluate", "--step-length", "0.15", "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.output)
    assert payload["parameters"]["step_length"] == pytest.approx(0.15)
    assert payload["feasible"] is True
    assert 0 < payload["metrics"]["cost_of_transport"] < 2
    assert set(payload["margins"]) >= {"zmp", "torque", "friction"}


@pytest.mark.parametrize(
    "args",
    [["--step-length", "0.5"], ["--pelvis-roll", "nan"], ["--body-mass", "-3"]],
)
def test_bad_input_exits_with_message(args: list[str]) -> None:
    result = runner.invoke(gait_app, ["evaluate", *args])
    assert result.exit_code == 2
    assert "Expected" in result.output


def test_mounts_as_a_sub_command() -> None:
    import typer

    app = typer.Typer()

    @app.callback()
    def main() -> None:
        """Parent."""

    app.add_typer(gait_app, name="gait")
    result = runner.invoke(app, ["gait", "evaluate", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["feasible"] is True
