from __future__ import annotations

import pandas as pd
import pytest

from prefopt.exceptions import InputDataError
from prefopt.rl import STUDIES, run_rl_study, summarize
from prefopt.rl.study import REFERENCE_DPS_RIVERSWIM


@pytest.mark.parametrize("method", ["dps", "epmc", "psrl"])
def test_study_writes_outputs(tmp_path, method):
    frame = run_rl_study(runs=2, iterations=3, out_dir=tmp_path, method=method, horizon=10)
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
    text = summarize(pd.DataFrame(rows), "dps", REFERENCE_DPS_RIVERSWIM[("blr", "logistic:1")])
    assert "iterations 101-200" in text and "9.14" in text and "635.00" in text
    assert "200.00" in text  # measured regret over 400 trajectories
    assert "within sampling error" in text


def test_summary_z_is_the_difference_in_standard_errors():
    # two runs: per-run regret 380 and 420 (sd 28.28), late return 9.0 and 9.2
    rows = [
        {
            "run": r,
            "iteration": t,
            "trajectories": 2 * t,
            "return": 9.0 + 0.2 * r,
            "regret": (380.0 + 40.0 * r) / 200,
        }
        for r in range(2)
        for t in range(1, 201)
    ]
    ref = (9.0, 9.0, 9.0, 9.5, 411.0)
    text = summarize(pd.DataFrame(rows), "dps", ref, reference_runs=20)
    sd = 40.0 / 2**0.5
    z_regret = (400.0 - 411.0) / (sd * (1 / 2 + 1 / 20) ** 0.5)
    sd_ret = 0.2 / 2**0.5
    z_late = (9.1 - 9.5) / (sd_ret * (1 / 2 + 1 / 20) ** 0.5)
    lines = {line.split("  ")[0]: line for line in text.splitlines()}
    assert lines["cumulative regret (400 trajectories)"].split()[-1] == f"{z_regret:.1f}"
    assert lines["return, iterations 101-200"].split()[-1] == f"{z_late:.1f}"
    with pytest.raises(InputDataError, match="reference_runs"):
        summarize(pd.DataFrame(rows), "dps", ref, reference_runs=0)


def test_names_and_bad_input(tmp_path):
    assert STUDIES["dps-riverswim"] == {"method": "dps", "env": "riverswim"}
    assert "psrl-mountain-car" in STUDIES
    with pytest.raises(InputDataError, match="method"):
        run_rl_study(method="sarsa", out_dir=tmp_path)
    with pytest.raises(InputDataError, match="environment"):
        run_rl_study(env="gridworld", out_dir=tmp_path)


def test_random_mdp_study_has_one_mdp_per_run(tmp_path):
    frame = run_rl_study(env="random-mdp", runs=2, iterations=2, out_dir=tmp_path, horizon=5)
    assert frame["run"].nunique() == 2
    assert "optimal expected return" in (tmp_path / "summary.txt").read_text()
