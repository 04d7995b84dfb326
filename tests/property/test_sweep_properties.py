"""Sweep specs over generated values: a spec is checked whole before any task
starts, so every value either gives consistent chunk tasks or a PrefoptError with
a message, and never a raw exception or a hang."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from prefopt.exceptions import PrefoptError
from prefopt.experiments.sweep_spec import parse_spec, sweep_studies

ALL_STUDIES = sweep_studies()

ANY_VALUE = (
    st.none()
    | st.booleans()
    | st.integers(-5, 200)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8)
    | st.sampled_from(["n1_b1", "n2_b0", "h3", "blr", "logistic:1", "cospar"])
    | st.lists(st.integers(0, 3), max_size=3)
)
SEEDS = st.lists(st.integers(0, 2**63), min_size=1, max_size=3, unique=True)
OPTIONS = ("seed", "trials", "iterations", "variant", "function", "coactive", "redraws", "noise")


@st.composite
def specs(draw: st.DrawFn) -> dict[str, object]:
    """A small valid spec (a study, runs, chunks, a grid of seeds), or one with a value
    replaced by any value or an option added with any values."""
    raw: dict[str, object] = {
        "study": draw(st.sampled_from(ALL_STUDIES)),
        "runs": draw(st.integers(1, 40)),
        "runs_per_task": draw(st.integers(1, 50)),
        "grid": {"seed": draw(SEEDS)},
    }
    if raw["study"] == "dps-bandit":
        raw["runs_per_task"] = raw["runs"]
    mutation = draw(st.integers(0, 4))
    if mutation == 1:
        raw[draw(st.sampled_from(["study", "runs", "runs_per_task", "grid"]))] = draw(ANY_VALUE)
    elif mutation == 2:
        raw[draw(st.sampled_from(OPTIONS))] = draw(ANY_VALUE)
    elif mutation == 3:
        values = draw(st.lists(ANY_VALUE, min_size=0, max_size=3) | ANY_VALUE)
        raw["grid"] = {**raw["grid"], draw(st.sampled_from(OPTIONS)): values}  # type: ignore[dict-item]
    return raw


@given(specs())
def test_a_spec_gives_consistent_tasks_or_is_refused(bounded, raw):
    try:
        with bounded():
            spec = parse_spec(raw)
            tasks = spec.tasks()
    except PrefoptError as err:
        assert str(err)
        return
    configurations = spec.configurations()
    assert len(configurations) >= 1 and 1 <= spec.runs_per_task <= spec.runs
    per_config = -(-spec.runs // spec.runs_per_task)
    assert len(tasks) == per_config * len(configurations)
    assert len({t.task_id for t in tasks}) == len(tasks)  # a chunk is recognised by its id
    for config in configurations:
        assert isinstance(config["seed"], int) and config["seed"] >= 0
        covered = sorted(t.run_range for t in tasks if dict(t.options) == config)
        assert covered[0][0] == 0 and covered[-1][1] == spec.runs
        assert all(a[1] == b[0] for a, b in itertools.pairwise(covered))


def test_a_seed_beyond_64_bits_is_refused_by_the_spec():
    with pytest.raises(PrefoptError, match="seed"):
        parse_spec({"study": "cospar-2d", "runs": 2, "grid": {"seed": [2**64]}})


def test_a_spec_that_is_not_a_table_is_refused():
    with pytest.raises(PrefoptError, match="spec"):
        parse_spec([1])  # type: ignore[arg-type]


def test_a_spec_of_a_billion_chunks_is_refused_at_once():
    # (only the parse: building the tasks of such a spec runs for minutes)
    raw = {"study": "linecospar-hartmann", "runs": 10**9, "runs_per_task": 1, "grid": {"seed": [0]}}
    with pytest.raises(PrefoptError, match="runs"):
        parse_spec(raw)
