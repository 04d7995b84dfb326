from __future__ import annotations

import pandas as pd
import pytest

from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.experiments.studies import run_study


@pytest.mark.parametrize(
    ("name", "options"),
    [
        ("cospar-2d", {"variant": "n1_b1_coactive", "runs": 2, "trials": 12}),
        ("compass-gait", {"runs": 2, "trials": 12}),
        ("linecospar-hartmann", {"function": "h3", "variant": "n3_b0", "runs": 2, "trials": 12}),
        ("exo-polynomials", {"runs": 2, "trials": 8}),
    ],
)
def test_studies_write_results_plot_and_summary(tmp_path, name, options):
    result = run_study(name, out=tmp_path, **options)
    frame = pd.read_csv(tmp_path / "results.csv")
    assert {"run", "trial", "value", "normalized_value"} <= set(frame.columns)
    assert frame["trial"].min() == 1 and frame["run"].nunique() == options["runs"]
    assert (tmp_path / "summary.txt").read_text().strip() == result.summary.strip()
    assert any(p.suffix == ".png" and p.stat().st_size > 0 for p in tmp_path.iterdir())


def test_cospar_summary_has_the_reference_numbers(tmp_path):
    from prefopt.experiments.results import cospar_2d_reference_table

    result = run_study("cospar-2d", variant="n2_b0", runs=2, trials=12, out=tmp_path)
    # the reference over the same two functions, at t = 10 and at the last trial
    ref = cospar_2d_reference_table([10, 12], runs=2).loc["n2_b0"]
    assert f"{ref[10]:.3f}" in result.summary and f"{ref[12]:.3f}" in result.summary
    assert "on functions 0-1" in result.summary
    assert abs(cospar_2d_reference_table([10]).loc["n2_b0", 10] - 0.502) < 5e-4  # all 100


@pytest.mark.parametrize(
    ("name", "options", "match"),
    [
        ("nope", {}, "unknown study"),
        ("cospar-2d", {"variant": "n9_b9"}, "unknown cospar-2d variant"),
        ("cospar-2d", {"runs": 101}, "runs"),
        ("compass-gait", {"runs": -1}, "runs"),
        ("exo-polynomials", {"runs": 0}, "runs"),
        ("linecospar-hartmann", {"trials": 0}, "trials"),
        ("linecospar-hartmann", {"function": "h4"}, "h3"),
        ("linecospar-hartmann", {"variant": "n2_b2"}, "variant"),
    ],
)
def test_bad_study_input(name, options, match):
    with pytest.raises(InputDataError, match=match):
        run_study(name, **options)


def test_linecospar_summary_has_reference_errors_and_tail_statistics():
    result = run_study("linecospar-hartmann", function="h3", variant="n1_b1", runs=3, trials=12)
    text = result.summary
    assert "h3_n1_b1_coactive (3 runs, seed 0)" in text
    assert "0.578" in text and "0.058" in text  # reference mean and SE (0.319 / sqrt 30)
    assert "trials 3-12: mean" in text and "below 0.5" in text
    frame = result.frame
    last = frame[frame["trial"] > 2].groupby("run")["normalized_value"].mean().mean()
    assert f"{last:.3f}" in text


def test_linecospar_redraws_avoid_repeating_the_last_action():
    result = run_study(
        "linecospar-hartmann", function="h3", variant="n1_b1", runs=3, trials=15, max_redraws=20
    )
    frame = result.frame
    assert set(frame["variant"]) == {"h3_n1_b1_coactive_redraws20"}
    assert "0.578" in result.summary  # still compared with the h3 coactive reference
    xs = frame.sort_values(["run", "trial"])[["run", "x0", "x1", "x2"]]
    step = xs.groupby("run")[["x0", "x1", "x2"]].diff().dropna()  # first trials have no step
    assert len(step) == 3 * 14
    assert bool((step.abs().sum(axis=1) > 0).all())  # no action repeats the one before


@pytest.mark.parametrize(
    ("name", "options"),
    [
        ("cospar-2d", {"variant": "n1_b1_coactive", "trials": 6}),
        ("compass-gait", {"trials": 6}),
        ("linecospar-hartmann", {"function": "h3", "variant": "n1_b1", "trials": 6}),
        ("exo-polynomials", {"trials": 6}),
    ],
)
def test_a_run_does_not_depend_on_the_number_of_runs(name, options):
    one = run_study(name, runs=1, **options).frame
    three = run_study(name, runs=3, **options).frame
    first = three[three["run"] == 0].reset_index(drop=True)
    pd.testing.assert_frame_equal(one.reset_index(drop=True), first)


def test_summaries_end_at_the_last_trial():
    result = run_study("exo-polynomials", runs=2, trials=8)
    assert "      8  " in result.summary  # fewer trials than the first mark (10)


@pytest.mark.parametrize(
    ("name", "options", "default"),
    [
        ("cospar-2d", {"variant": "n1_b1"}, "cospar"),
        ("compass-gait", {}, "cospar"),
        ("linecospar-hartmann", {"function": "h3", "coactive": False}, "linecospar"),
        ("exo-polynomials", {"coactive": False}, "linecospar"),
    ],
)
def test_studies_compare_strategies_on_the_same_runs(name, options, default):
    base = run_study(name, runs=2, trials=4, **options).frame
    assert (base["strategy"] == default).all()
    named = run_study(name, runs=2, trials=4, strategy=default, **options).frame
    assert named.equals(base)  # the default is the named strategy
    other = run_study(name, runs=2, trials=4, strategy="random", **options).frame
    assert (other["strategy"] == "random").all() and len(other) == len(base)
    assert not other["value"].equals(base["value"])


def test_cospar_in_a_box_study_means_linecospar():
    a = run_study("linecospar-hartmann", function="h3", runs=1, trials=4, strategy="cospar")
    b = run_study("linecospar-hartmann", function="h3", runs=1, trials=4)
    assert a.frame.equals(b.frame)
    with pytest.raises(UnsupportedError, match="box"):
        run_study("cospar-2d", runs=1, trials=2, strategy="qeubo")


def test_cospar_variants_all_is_refused_with_another_strategy():
    with pytest.raises(InputDataError, match="variant 'all'"):
        run_study("cospar-2d", variant="all", runs=1, trials=2, strategy="dps")


def test_a_variant_selects_only_coactive_feedback_for_another_strategy():
    a = run_study("cospar-2d", variant="n1_b1", runs=2, trials=4, strategy="dps").frame
    b = run_study("cospar-2d", variant="n2_b0", runs=2, trials=4, strategy="dps").frame
    assert a["value"].equals(b["value"])  # n and b are CoSpar's: the same study
    c = run_study("cospar-2d", variant="n1_b1_coactive", runs=2, trials=4, strategy="dps").frame
    assert len(c) == len(a)
