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
from prefopt.experiments import studies
from prefopt.experiments.studies import StudyResult, run_study
from prefopt.experiments.sweep import (
    FAILURES,
    RESULTS,
    SweepReport,
    read_results,
    run_sweep,
    submission_order,
)
from prefopt.experiments.sweep_report import write_summary
from prefopt.experiments.sweep_spec import chunkable, load_spec, parse_spec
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
        ({**SPEC, "grid": {"strategy": ["cospar", "qeubo"]}}, "'qeubo' does not run in cospar-2d"),
        (
            {**SPEC, "study": "compass-gait", "strategy": "linecospar"},
            "does not run in compass-gait",
        ),
        ({**SPEC, "grid": {"strategy": ["greedy"]}}, "strategy must be one of"),
        ({**SPEC, "objective": "simulated"}, "'objective' does not apply to study 'cospar-2d'"),
        ({"study": "compass-gait", "grid": {"objective": ["exact"]}}, "objective must be one of"),
        ({"study": "dps-riverswim", "grid": {"strategy": ["dps"]}}, "'strategy' does not apply"),
    ],
)
def test_bad_specs_raise_a_prefopt_error(spec, match):
    with pytest.raises(InputDataError, match=match) as info:
        parse_spec(spec)
    assert isinstance(info.value, PrefoptError)


@pytest.mark.parametrize(
    "spec, match",
    [
        ({**SPEC, "trials": 10**12}, "trials must be an int <= 1000000"),
        ({**SPEC, "grid": {"seed": [2**64]}}, "seed must be in"),
        (
            {"study": "linecospar-hartmann", "runs": 1000, "runs_per_task": 1,
             "grid": {"seed": list(range(101))}},
            "101000 tasks",
        ),
    ],
)  # fmt: skip
def test_oversized_specs_are_refused(spec, match):
    with pytest.raises(InputDataError, match=match):
        parse_spec(spec)


@pytest.mark.parametrize("workers", ["2", 1.5, 0, True])
def test_ill_typed_workers_are_refused(tmp_path, workers):
    with pytest.raises(InputDataError, match="workers must be an int"):
        run_sweep(parse_spec(SPEC), tmp_path, workers=workers, progress=False)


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


def test_strategy_and_objective_reach_the_study_and_chunks_equal_the_whole_study(monkeypatch):
    import prefopt.simulation.objectives as objectives

    built: list[int] = []

    def fast_simulated():  # the walker's objective costs minutes; the polynomial stands in
        built.append(1)
        return studies.compass_gait_objective()

    monkeypatch.setattr(objectives, "simulated_compass_gait_objective", fast_simulated)
    spec = parse_spec(
        {
            "study": "compass-gait",
            "runs": 3,
            "runs_per_task": 2,
            "trials": 4,
            "objective": "simulated",
            "grid": {"strategy": ["random", "eubo"]},
        }
    )
    frame = pd.concat([run_chunk(t) for t in spec.tasks()], ignore_index=True)
    assert len(built) == 4  # every chunk asked for the simulated objective
    assert set(frame["objective"]) == {"simulated"}
    for strategy in ("random", "eubo"):
        got = frame[frame["strategy"] == strategy].reset_index(drop=True)
        whole = run_study(
            "compass-gait", runs=3, trials=4, objective="simulated", strategy=strategy
        ).frame
        got = got[whole.columns]
        pd.testing.assert_frame_equal(got, whole, check_exact=True)


@pytest.mark.parametrize("strategy", ["dps", "random"])
def test_box_study_chunks_with_a_strategy_equal_the_whole_study(strategy):
    options = {"function": "h3", "trials": 3, "strategy": strategy}
    whole = run_study("linecospar-hartmann", runs=3, seed=2, **options).frame
    spec = parse_spec(
        {
            "study": "linecospar-hartmann",
            "runs": 3,
            "runs_per_task": 2,
            **options,
            "grid": {"seed": [2]},
        }
    )
    parts = pd.concat([study_frame(t) for t in spec.tasks()], ignore_index=True)
    pd.testing.assert_frame_equal(parts, whole, check_exact=True)


def test_qeubo_in_a_box_is_refused_in_chunks_and_runs_whole():
    base = {"study": "linecospar-hartmann", "runs": 3, "trials": 3, "function": "h3"}
    with pytest.raises(InputDataError, match="strategy 'qeubo' in linecospar-hartmann"):
        parse_spec({**base, "runs_per_task": 2, "grid": {"strategy": ["dps", "qeubo"]}})
    spec = parse_spec({**base, "grid": {"strategy": ["dps", "qeubo"]}})
    assert [t.run_range for t in spec.tasks()] == [(0, 3), (0, 3)]
    grid = parse_spec({**base, "runs_per_task": 2, "grid": {"strategy": ["qeubo"]}, "runs": 2})
    assert [t.run_range for t in grid.tasks()] == [(0, 2)]


def _methods_study(runs=100, *, trials=150, seed=0, out=None, progress=None):
    """A study drawing its runs together (no ``run_range``) and comparing two methods."""
    frames = []
    for variant in ("n1_b1", "n2_b0"):
        frame = run_study("cospar-2d", runs=runs, trials=trials, seed=seed, variant=variant).frame
        frames.append(frame.drop(columns="variant").assign(method=variant))
    return StudyResult(pd.concat(frames, ignore_index=True), "", [])


def test_a_study_without_run_range_is_refused_in_chunks_and_run_whole(monkeypatch, tmp_path):
    monkeypatch.setitem(studies.STUDIES, "two-methods", _methods_study)
    assert not chunkable("two-methods") and chunkable("cospar-2d")
    base = {"study": "two-methods", "runs": 4, "trials": 3, "grid": {"seed": [1]}}
    with pytest.raises(InputDataError, match=r"cannot be cut into chunks.*runs_per_task must"):
        parse_spec({**base, "runs_per_task": 2})
    with pytest.raises(InputDataError, match="'strategy' does not apply to study 'two-methods'"):
        parse_spec({**base, "strategy": "random"})
    spec = parse_spec(base)
    (task,) = spec.tasks()
    assert task.run_range == (0, 4)
    frame = run_chunk(task)
    whole = _methods_study(4, trials=3, seed=1).frame
    pd.testing.assert_frame_equal(frame[whole.columns], whole, check_exact=True)
    write_summary(spec, tmp_path, frame, SweepReport(1, 0, 1))
    summary = (tmp_path / "summary.txt").read_text()
    assert "  n1_b1: trial 1:" in summary and "  n2_b0: trial 1:" in summary


def test_submission_order_starts_the_largest_chunks_first():
    spec = parse_spec(
        {"study": "cospar-2d", "runs": 5, "runs_per_task": 2, "grid": {"trials": [3, 6]}}
    )
    tasks = spec.tasks()
    order = submission_order(tasks)
    assert sorted(t.task_id for t in order) == sorted(t.task_id for t in tasks)
    sizes = [(dict(t.options)["trials"], t.run_range[1] - t.run_range[0]) for t in order]
    assert sizes == [(6, 2), (6, 2), (3, 2), (3, 2), (6, 1), (3, 1)]
