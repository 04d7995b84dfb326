from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.experiments import (
    DEFAULT_TRIALS,
    aggregate,
    compare_to_reference,
    cospar_2d_reference_results_frame,
    cospar_2d_reference_table,
    plot_learning_curves,
    results_frame,
    runs_by_trials,
)

# The table of shared/data/README.md (docs/algorithms.md §2.3).
README_TABLE = {
    "n2_b0": [0.502, 0.578, 0.657, 0.752, 0.801, 0.877],
    "n3_b0": [0.561, 0.642, 0.814, 0.866, 0.899, 0.927],
    "n1_b1": [0.581, 0.656, 0.787, 0.901, 0.899, 0.890],
    "n2_b0_coactive": [0.550, 0.633, 0.803, 0.861, 0.882, 0.926],
    "n3_b0_coactive": [0.557, 0.711, 0.847, 0.890, 0.926, 0.939],
    "n1_b1_coactive": [0.574, 0.699, 0.874, 0.917, 0.933, 0.932],
}


@pytest.fixture(scope="module")
def reference_frame() -> pd.DataFrame:
    return cospar_2d_reference_results_frame()


def test_results_frame_layout():
    values = torch.arange(12, dtype=torch.float64).reshape(3, 4)
    df = results_frame(
        values,
        values / 11,
        extra={"num_preferences": torch.ones(3, 4, dtype=torch.long)},
        variant="v",
        first_run=5,
    )
    assert list(df.columns) == [
        "run",
        "trial",
        "value",
        "normalized_value",
        "num_preferences",
        "variant",
    ]
    assert len(df) == 12
    assert df["trial"].tolist()[:4] == [1, 2, 3, 4]
    assert df["run"].tolist()[::4] == [5, 6, 7]
    row = df[(df.run == 6) & (df.trial == 3)].iloc[0]
    assert row.value == values[1, 2].item()
    assert torch.equal(runs_by_trials(df, "value"), values)
    assert results_frame(np.zeros((2, 3)))["normalized_value"].isna().all()


def test_aggregate_matches_numpy():
    rng = np.random.default_rng(0)
    v = rng.random((7, 5))
    agg = aggregate(results_frame(v, v))
    assert agg["trial"].tolist() == [1, 2, 3, 4, 5]
    assert np.allclose(agg["mean"], v.mean(0))
    # the sample SD and the usual standard error of the mean
    assert np.allclose(agg["std"], v.std(0, ddof=1))
    assert np.allclose(agg["sem"], v.std(0, ddof=1) / np.sqrt(7))
    assert (agg["count"] == 7).all()
    agg0 = aggregate(results_frame(v, v), ddof=0)  # numpy's (the reference tables' SD)
    assert np.allclose(agg0["std"], v.std(0))
    one = aggregate(results_frame(v[:1], v[:1]))
    assert one["sem"].isna().all()  # one run: no standard error


def test_reference_table_reproduces_readme():
    table = cospar_2d_reference_table()
    assert list(table.columns) == list(DEFAULT_TRIALS)
    for variant, row in README_TABLE.items():
        assert np.allclose(table.loc[variant].to_numpy(), row, atol=5e-4), variant
    assert abs(table.loc["n1_b1_coactive", 50] - 0.874) < 5e-4
    assert abs(table.loc["n1_b1_coactive", 150] - 0.932) < 5e-4
    sd = cospar_2d_reference_table(statistic="std")
    assert abs(sd.loc["n2_b0", 10] - 0.221) < 5e-4  # docs/algorithms.md §2.3
    assert abs(sd.loc["n1_b1_coactive", 150] - 0.173) < 5e-4


def test_compare_to_reference(reference_frame):
    df = reference_frame[reference_frame.variant == "n1_b1_coactive"]
    ref = dict(zip(DEFAULT_TRIALS, README_TABLE["n1_b1_coactive"], strict=True))
    table = compare_to_reference(df, ref, tolerance=0.04)
    assert table["trial"].tolist() == list(DEFAULT_TRIALS)
    assert (table["difference"].abs() < 5e-4).all()
    assert table["within_tolerance"].all()
    with pytest.raises(InputDataError):
        compare_to_reference(df, {151: 0.9})


def test_plot_writes_png(tmp_path, reference_frame):
    two = reference_frame[reference_frame.variant.isin(["n1_b1", "n1_b1_coactive"])]
    path = plot_learning_curves(
        two, tmp_path / "sub" / "curves.png", reference=two, title="CoSpar 2-D"
    )
    assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    single = results_frame(np.random.default_rng(1).random((3, 10)))
    p2 = plot_learning_curves(single, tmp_path / "one.png", column="value", ylim=None)
    assert p2.stat().st_size > 1000


def test_bad_inputs():
    with pytest.raises(InputDataError):
        results_frame(np.zeros(3))
    with pytest.raises(InputDataError):
        results_frame(np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(InputDataError):
        results_frame(np.zeros((2, 3)), extra={"value": np.zeros((2, 3))})
    with pytest.raises(InputDataError):
        aggregate(results_frame(np.zeros((2, 3))), column="missing")
    with pytest.raises(InputDataError):
        cospar_2d_reference_results_frame(["n4_b0"])
    with pytest.raises(InputDataError):
        cospar_2d_reference_table(statistic="median")
    with pytest.raises(InputDataError):
        plot_learning_curves(results_frame(np.zeros((2, 3))), "/tmp/x.png", band="iqr")
