from __future__ import annotations

import pandas as pd
import pytest

from prefopt.exceptions import InputDataError
from prefopt.rl import STUDIES, run_rl_study, summarize
from prefopt.rl.study import REFERENCE_DPS_RIVERSWIM


@pytest.mark.parametrize("method", ["dps", "epmc", "psrl"])
def test_study_writes_outputs(tmp_path, method):
    frame = run_rl_study(
        runs=2, iterations=3, out_dir=tmp_path, method=method, horizon=10
    )
    assert (tmp_path / "results.png").stat().st_size > 0
    csv = pd.read_csv(tmp_path / "results.csv")
    for col in ("run", "iteration", "return", "regret", "cumulative_regret"):
        assert col in csv.columns
    assert len(csv) == len(frame) == 2 * (6 if method == "psrl" else 3)
    assert "cumulative regret" in (tmp_path / "summary.txt").read_text()


def test_summary_beside_reference():
    rows = [
        {"run": r, "iteration": t, "trajectories": 2 * t, "return": 9.0, "regret": 1.0}
        for r in range(2)
        for t in range(1, 201)
    ]
    text = summarize(
        pd.DataFrame(rows), "dps", REFERENCE_DPS_RIVERSWIM[("blr", "logistic:1")]
    )
    assert "iterations 101-200" in text and "9.14" in text and "635.00" in text
    assert "200.00" in text  # measured regret over 400 trajectories


def test_names_and_bad_input(tmp_path):
    assert STUDIES["dps-riverswim"] == {"method": "dps", "env": "riverswim"}
    assert "psrl-mountain-car" in STUDIES
    with pytest.raises(InputDataError, match="method"):
        run_rl_study(method="sarsa", out_dir=tmp_path)
    with pytest.raises(InputDataError, match="environment"):
        run_rl_study(env="gridworld", out_dir=tmp_path)


def test_random_mdp_study_has_one_mdp_per_run(tmp_path):
    frame = run_rl_study(
        env="random-mdp", runs=2, iterations=2, out_dir=tmp_path, horizon=5
    )
    assert frame["run"].nunique() == 2
    assert "optimal expected return" in (tmp_path / "summary.txt").read_text()
