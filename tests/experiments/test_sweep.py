"""Sweeps on a real LocalCluster of two worker processes."""

from __future__ import annotations

import functools
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

pytest.importorskip("distributed")  # the sweep extra
pytest.importorskip("pyarrow")
import cloudpickle  # comes with distributed

from prefopt.cli import app
from prefopt.exceptions import InputDataError, PrefoptError
from prefopt.experiments.studies import run_study
from prefopt.experiments.sweep import FAILURES, RESULTS, read_results, run_sweep
from prefopt.experiments.sweep_spec import load_spec, parse_spec
from prefopt.experiments.sweep_tasks import run_chunk, study_frame
from prefopt.rl.study import run_rl_study

# the task wrappers below travel to the workers by value (workers cannot import tests)
cloudpickle.register_pickle_by_value(sys.modules[__name__])

SPEC = {
    "study": "cospar-2d",
    "runs": 6,
    "runs_per_task": 2,
    "trials": 8,
    "grid": {"variant": ["n1_b1_coactive", "n2_b0"], "seed": [0, 5]},
}


@pytest.fixture(scope="session")
def client():
    """Two worker processes, one thread each (spawned: safe under any ``__main__``)."""
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
        ) as cluster,
        Client(cluster) as c,
    ):
        yield c


def _study_part(frame: pd.DataFrame, **config: object) -> pd.DataFrame:
    """The rows of one configuration, as the study gives them (sweep columns dropped)."""
    mask = pd.Series(True, index=frame.index)
    for key, value in config.items():
        mask &= frame[key] == value
    part = frame[mask].sort_values(["run", "trial"]).reset_index(drop=True)
    return part.drop(
        columns=[c for c in part.columns if c.startswith("sweep_")] + ["trials", "seed"]
    )


@functools.cache
def _serial(variant: str, seed: int) -> pd.DataFrame:
    return run_study("cospar-2d", runs=6, trials=8, variant=variant, seed=seed).frame


def _assert_equals_serial(frame: pd.DataFrame) -> None:
    for variant in SPEC["grid"]["variant"]:
        for seed in SPEC["grid"]["seed"]:
            serial = _serial(variant, seed)
            got = _study_part(frame, variant=variant, seed=seed)
            got.insert(0, "variant", got.pop("variant"))
            pd.testing.assert_frame_equal(got, serial, check_exact=True)


def test_sweep_equals_serial_studies_bit_for_bit_and_writes_summary_and_plots(client, tmp_path):
    report = run_sweep(parse_spec(SPEC), tmp_path, client=client, progress=False)
    assert (report.total, report.completed, report.skipped, report.failed) == (12, 12, 0, [])
    assert len(list((tmp_path / RESULTS).glob("part-*.parquet"))) == 12
    frame = read_results(tmp_path)
    assert not frame.duplicated(["variant", "seed", "run", "trial"]).any()
    _assert_equals_serial(frame)
    summary = (tmp_path / "summary.txt").read_text()
    assert "seed=5 trials=8 variant=n2_b0: 6 runs" in summary
    assert len(list((tmp_path / "plots").glob("*.png"))) == 4
    assert not (tmp_path / FAILURES).exists()


def test_rerun_skips_completed_tasks_and_reruns_only_missing_ones(client, tmp_path):
    spec = parse_spec({**SPEC, "grid": {"seed": [1]}})
    first = run_sweep(spec, tmp_path, client=client, progress=False)
    assert (first.total, first.completed, first.skipped) == (3, 3, 0)
    before = read_results(tmp_path).sort_values(["run", "trial"]).reset_index(drop=True)
    again = run_sweep(spec, tmp_path, client=client, progress=False)
    assert (again.completed, again.skipped) == (0, 3)
    victim = sorted((tmp_path / RESULTS).glob("part-*.parquet"))[0]
    victim.unlink()
    third = run_sweep(spec, tmp_path, client=client, progress=False)
    assert (third.completed, third.skipped) == (1, 2)
    after = read_results(tmp_path).sort_values(["run", "trial"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(after, before, check_exact=True)


def _fail_one(task, *, bad_range):
    if task.run_range == bad_range and dict(task.options)["seed"] == 1:
        raise RuntimeError("injected failure")
    return run_chunk(task)


def test_a_raising_task_is_reported_and_the_others_finish(client, tmp_path):
    spec = parse_spec({**SPEC, "grid": {"seed": [1, 2]}})
    task = functools.partial(_fail_one, bad_range=(2, 4))
    report = run_sweep(spec, tmp_path, client=client, retries=1, task=task, progress=False)
    assert (report.total, report.completed, len(report.failed)) == (6, 5, 1)
    failures = pd.read_csv(tmp_path / FAILURES)
    assert failures["run_range"].tolist() == ["[2, 4)"]
    assert "injected failure" in failures["error"].iloc[0]
    assert "seed=1" in failures["configuration"].iloc[0]
    frame = read_results(tmp_path)
    runs = frame.groupby("seed")["run"].unique().map(sorted)
    assert runs[1] == [0, 1, 4, 5] and runs[2] == list(range(6))
    assert "4 runs (of 6; see failures.csv)" in (tmp_path / "summary.txt").read_text()


def _hang_first_attempt(task, *, marker: str):
    """The first attempt of runs [0, 2) writes its pid and waits to be killed."""
    if task.run_range == (0, 2) and not os.path.exists(marker):
        with open(marker + ".tmp", "w") as f:
            f.write(str(os.getpid()))
        os.replace(marker + ".tmp", marker)
        time.sleep(120)
    return run_chunk(task)


def test_a_worker_killed_during_a_task_loses_and_duplicates_nothing(client, tmp_path):
    marker = str(tmp_path / "pid")
    killed: list[int] = []

    def kill_when_running() -> None:
        deadline = time.monotonic() + 60
        while not os.path.exists(marker) and time.monotonic() < deadline:
            time.sleep(0.05)
        if os.path.exists(marker):
            pid = int(Path(marker).read_text())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    killer = threading.Thread(target=kill_when_running, daemon=True)
    killer.start()
    spec = parse_spec(SPEC)
    task = functools.partial(_hang_first_attempt, marker=marker)
    report = run_sweep(spec, tmp_path / "out", client=client, task=task, progress=False)
    killer.join(timeout=5)
    assert len(killed) == 1
    assert (report.completed, report.failed) == (12, [])
    frame = read_results(tmp_path / "out")
    assert len(frame) == 4 * 6 * 8
    assert not frame.duplicated(["variant", "seed", "run", "trial"]).any()
    _assert_equals_serial(frame)
    client.wait_for_workers(2, timeout=60)  # the nanny restarted the killed worker


@pytest.mark.parametrize(
    ("name", "options"),
    [
        ("cospar-2d", {"variant": "n1_b1_coactive", "trials": 8}),
        ("compass-gait", {"trials": 6}),
        ("linecospar-hartmann", {"function": "h3", "variant": "n1_b1", "trials": 6}),
        ("exo-polynomials", {"trials": 6}),
    ],
)
def test_run_range_chunks_equal_the_whole_study_bit_for_bit(name, options):
    whole = run_study(name, runs=5, seed=3, **options).frame
    chunks = [run_study(name, runs=5, seed=3, run_range=r, **options).frame for r in CHUNKS]
    pd.testing.assert_frame_equal(pd.concat(chunks, ignore_index=True), whole, check_exact=True)


CHUNKS = [(0, 2), (2, 3), (3, 5)]


@pytest.mark.parametrize("run_range", [(0, 0), (3, 2), (-1, 2), (0, 6)])
def test_bad_run_range_is_refused(run_range):
    with pytest.raises(InputDataError, match="run_range must satisfy"):
        run_study("compass-gait", runs=5, trials=2, run_range=run_range)


def test_cli_exits_1_naming_the_failed_tasks(tmp_path, monkeypatch):
    import prefopt.experiments.sweep as sweep_module

    def fake_run_sweep(spec, out, **kwargs):
        report = sweep_module.SweepReport(3, 0, 2, out=Path(out))
        report.failed = [
            {"task": "abc", "configuration": "seed=1", "run_range": "[2, 4)", "error": "boom"}
        ]
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "summary.txt").write_text("summary\n")
        return report

    monkeypatch.setattr(sweep_module, "run_sweep", fake_run_sweep)
    spec = tmp_path / "spec.toml"
    spec.write_text('study = "compass-gait"\nruns = 4\n[grid]\nseed = [0, 1]\n')
    result = CliRunner().invoke(app, ["sweep", str(spec), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1
    assert "1 of 3 tasks failed" in result.output and "seed=1 runs [2, 4): boom" in result.output


def test_rl_chunks_equal_the_whole_study():
    spec = parse_spec(
        {
            "study": "dps-riverswim",
            "runs": 5,
            "runs_per_task": 2,
            "iterations": 4,
            "grid": {"seed": [3]},
        }
    )
    parts = pd.concat([study_frame(t) for t in spec.tasks()], ignore_index=True)
    whole = run_rl_study(env="riverswim", method="dps", runs=5, iterations=4, seed=3)
    pd.testing.assert_frame_equal(parts, whole, check_exact=True)


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ({**SPEC, "study": "cospar-3d"}, "unknown study"),
        ({**SPEC, "colour": "red"}, "unknown sweep spec key 'colour'"),
        ({**SPEC, "grid": {"speed": [1]}}, "unknown sweep spec key 'speed'"),
        ({**SPEC, "iterations": 5}, "does not apply to study 'cospar-2d'"),
        ({**SPEC, "grid": {"variant": ["n9_b9"]}}, "variant must be one of"),
        ({**SPEC, "trials": 0}, "trials must be an integer >= 1"),
        ({**SPEC, "grid": {}}, "non-empty \\[grid\\]"),
        ({**SPEC, "grid": {"seed": []}}, "non-empty list"),
        ({**SPEC, "grid": {"seed": [0, 0]}}, "repeats a value"),
        ({**SPEC, "grid": {"trials": [3]}}, "both a fixed option and a \\[grid\\] key"),
        ({**SPEC, "runs_per_task": 0}, "runs_per_task must be an integer >= 1"),
        ({**SPEC, "runs": 101}, "100 functions"),
        ({"study": "dps-bandit", "runs": 4, "runs_per_task": 2, "grid": {"seed": [0]}}, "one task"),
        (
            {"study": "dps-riverswim", "noise": "loud", "grid": {"seed": [0]}},
            "is not a noise model",
        ),
    ],
)
def test_bad_specs_raise_a_prefopt_error(spec, match):
    with pytest.raises(InputDataError, match=match) as info:
        parse_spec(spec)
    assert isinstance(info.value, PrefoptError)


def test_cli_refuses_a_bad_spec_before_starting_anything(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text('study = "cospar-2d"\nruns_per_task = 0\n[grid]\nseed = [0]\n')
    result = CliRunner().invoke(app, ["sweep", str(spec), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert "runs_per_task must be an integer >= 1" in result.output
    assert not (tmp_path / "out").exists()
    (tmp_path / "bad.toml").write_text("study = \n")
    with pytest.raises(InputDataError, match="not valid TOML"):
        load_spec(tmp_path / "bad.toml")


def test_cli_runs_a_sweep_on_a_given_scheduler(client, tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(
        'study = "compass-gait"\nruns = 4\nruns_per_task = 2\ntrials = 4\n[grid]\nseed = [0]\n'
    )
    address = client.scheduler.address
    args = ["sweep", str(spec), "--out", str(tmp_path / "out"), "--scheduler", address]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    frame = read_results(tmp_path / "out")
    serial = run_study("compass-gait", runs=4, trials=4).frame
    assert frame["run"].nunique() == 4 and len(frame) == len(serial)
