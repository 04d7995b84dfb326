"""``prefopt study`` and ``prefopt gait`` given generated bad options: exit status 2
with a message, never a traceback, a hang or an allocation that cannot fit."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st
from typer.testing import CliRunner

from prefopt.cli import ALL_STUDIES, app

runner = CliRunner()

BAD_VALUES = {
    "--runs": st.sampled_from(["0", "-3", "abc", "1.5", "1000000000", str(10**30)]),
    "--seed": st.sampled_from([str(2**64), str(-1), str(10**40), "x", "1e3"]),
    "--trials": st.sampled_from(["0", "-1", "two"]),
    "--iterations": st.sampled_from(["0", "-5"]),
}


@st.composite
def bad_study_call(draw):
    name = draw(st.sampled_from(ALL_STUDIES))
    flag = draw(st.sampled_from(sorted(BAD_VALUES)))
    return ["study", name, flag, draw(BAD_VALUES[flag])]


@pytest.mark.slow  # each input is a CLI invocation
@given(args=bad_study_call())
def test_bad_study_options_exit_2_with_a_message(bounded, args, tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    with bounded():
        result = runner.invoke(app, [*args, "--out", str(out)])
    text = result.output
    if result.exit_code == 2 and "does not apply" in " ".join(text.split()):
        return  # (a flag the study does not take: refused as such)
    assert result.exit_code == 2, (args, text)
    assert "Traceback" not in text and text.strip(), (args, text)
    assert not (out / "results.csv").exists()


GAIT = st.sampled_from(
    ["--step-length", "--step-duration", "--step-width", "--height", "--body-mass"]
)


@pytest.mark.robots
@given(GAIT, st.sampled_from(["nan", "inf", "-inf", "-1", "0", "1e308", "abc"]))
def test_bad_gait_options_exit_2_with_a_message(bounded, flag, value):
    pytest.importorskip("pinocchio")
    if flag == "--body-mass" and value == "1e308":
        return  # (a finite positive mass: no upper bound is specified)
    with bounded():
        result = runner.invoke(app, ["gait", "evaluate", flag, value])
    assert result.exit_code == 2, (flag, value, result.output)
    assert "Traceback" not in result.output
