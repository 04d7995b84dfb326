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
    metrics = payload["metrics"]
    assert 0.05 < metrics["cost_of_transport"] < 1.6  # published mechanical COTs
    for name in ("collision_energy", "push_off_work", "positive_work", "negative_work"):
        assert metrics[name] > 0
    # every term of the COT is reported: it is rebuilt from them (defaults)
    weight_distance = 140.0 * 9.81 * 0.15
    assert metrics["cost_of_transport"] == pytest.approx(
        (metrics["positive_work"] + metrics["negative_work"] + metrics["collision_energy"])
        / weight_distance,
        rel=1e-6,
    )
    assert set(payload["margins"]) >= {"zmp", "torque", "friction"}


def test_evaluate_json_with_regeneration() -> None:
    plain = json.loads(runner.invoke(gait_app, ["evaluate", "--json"]).output)["metrics"]
    result = runner.invoke(
        gait_app, ["evaluate", "--json", "--negative-efficiency", "1", "--regeneration", "1"]
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.output)["metrics"]
    # full regeneration: negative work is free
    assert metrics["cost_of_transport"] == pytest.approx(
        plain["cost_of_transport"]
        - plain["negative_work"] / (140.0 * 9.81 * 0.1297),
        rel=1e-6,
    )


@pytest.mark.parametrize(
    "args",
    [
        ["--step-length", "0.5"],
        ["--pelvis-roll", "nan"],
        ["--body-mass", "-3"],
        ["--push-off", "1.5"],
        ["--regeneration", "-1"],
    ],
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


def test_command_defaults_are_the_nominal_gait() -> None:
    from dataclasses import asdict

    from prefopt.robots import GaitParameters
    from prefopt.robots.cli import _NOMINAL

    assert asdict(GaitParameters.nominal()) == _NOMINAL
