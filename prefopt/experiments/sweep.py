r"""Sweeps of studies on a dask.distributed cluster.

:func:`run_sweep` turns a :class:`~prefopt.experiments.sweep_spec.SweepSpec`
into chunk tasks, skips those whose output already exists, submits the rest
(``Client.map`` with one distinct key per task, ``pure=False`` and Dask's own
``retries``; the largest chunks first, see :func:`submission_order`, so that
the last tasks to finish are short and no worker waits long for the others)
and writes every result as it arrives:

- ``DIR/results.parquet/``: a Parquet dataset, one file ``part-<task_id>.parquet``
  per task, written to a hidden temporary name and renamed (atomic), so a file
  is either complete or absent. Rerunning skips every task whose file exists;
  an interrupted sweep loses at most the tasks in flight.
- ``DIR/failures.csv``: the tasks that still raised after their retries (or
  whose workers kept dying), with the error; absent when none failed.
- ``DIR/summary.txt`` and ``DIR/plots/<configuration>.png``: per configuration,
  the mean (and standard error over runs) of the study's main measure, from
  every file of the dataset.

The client writes the files, so workers need no shared filesystem; a task
returns only its tidy rows. A worker that dies mid-task has its task rerun
elsewhere by the scheduler and the client receives exactly one result per
task, so nothing is lost or written twice. Without a scheduler address a
``LocalCluster(processes=True, threads_per_worker=1)`` of this machine's cores
(or ``workers``) is started and closed.
"""

from __future__ import annotations

import os
import time
import traceback
import uuid
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from prefopt.exceptions import InputDataError
from prefopt.experiments.sweep_spec import ChunkTask, SweepSpec
from prefopt.experiments.sweep_tasks import CONFIG_PREFIX, run_chunk
from prefopt.validation import check_count

__all__ = [
    "CONFIG_PREFIX",
    "SweepReport",
    "part_path",
    "read_results",
    "run_sweep",
    "submission_order",
]

RESULTS = "results.parquet"
FAILURES = "failures.csv"


@dataclass
class SweepReport:
    """What a sweep did.

    Attributes:
        total: Tasks of the spec.
        skipped: Tasks whose output existed already (not run).
        completed: Tasks run and written now.
        failed: Tasks that failed: rows of ``task``, ``configuration``,
            ``run_range``, ``error``.
        elapsed: Wall-clock seconds.
        out: The output folder.
    """

    total: int
    skipped: int
    completed: int
    failed: list[dict[str, str]] = field(default_factory=list)
    elapsed: float = 0.0
    out: Path = Path()

    @property
    def ok(self) -> bool:
        """Whether every task has its output."""
        return not self.failed


def part_path(out: Path, task: ChunkTask) -> Path:
    """The Parquet file of ``task`` under ``out``."""
    return out / RESULTS / f"part-{task.task_id}.parquet"


def _write_part(out: Path, task: ChunkTask, frame: pd.DataFrame) -> None:
    final = part_path(out, task)
    tmp = final.with_name(f".{final.name}.{uuid.uuid4().hex}.tmp")  # hidden from readers
    frame.to_parquet(tmp, index=False)
    os.replace(tmp, final)


def submission_order(tasks: list[ChunkTask]) -> list[ChunkTask]:
    """The tasks, largest first: runs of the chunk times its trials (or iterations).

    Dask starts tasks in the order they are submitted; starting the long ones
    first leaves the short ones (a configuration's last, smaller chunk; a
    configuration of fewer trials) to fill the workers at the end, the longest
    processing time first rule. Ties keep the spec's order.

    Args:
        tasks: The chunk tasks.

    Returns:
        The same tasks, reordered.
    """

    def size(task: ChunkTask) -> int:
        options = dict(task.options)
        steps = options.get("trials", options.get("iterations", 1))
        a, b = task.run_range
        return (b - a) * (steps if isinstance(steps, int) else 1)

    return sorted(tasks, key=size, reverse=True)


def read_results(out: str | Path) -> pd.DataFrame:
    """The whole results dataset of a sweep folder (empty if nothing is written)."""
    folder = Path(out) / RESULTS
    if not folder.is_dir() or not any(folder.glob("part-*.parquet")):
        return pd.DataFrame()
    return pd.read_parquet(folder)


def _client(stack: ExitStack, client: Any, workers: int | None, scheduler: str | None) -> Any:
    from distributed import Client, LocalCluster

    if client is not None:
        return client
    if scheduler is not None:
        return stack.enter_context(Client(scheduler))
    n = workers or os.cpu_count() or 1
    cluster = stack.enter_context(
        LocalCluster(n_workers=n, processes=True, threads_per_worker=1, dashboard_address=None)
    )
    return stack.enter_context(Client(cluster))


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    retries: int = 2,
    task: Callable[[ChunkTask], pd.DataFrame] = run_chunk,
    progress: bool = True,
) -> SweepReport:
    """Run every chunk of ``spec`` not yet done in ``out`` on a Dask cluster.

    Args:
        spec: The checked spec.
        out: The output folder (created).
        workers: Local worker processes (default: the machine's cores).
        scheduler: Address of an existing scheduler (``tcp://host:8786``).
        client: An existing ``distributed.Client`` to use (it is not closed).
        retries: Dask retries of a task that raises.
        task: The module-level task function (:func:`run_chunk`).
        progress: Show a progress bar (tasks done/total, failures, elapsed).

    Returns:
        The :class:`SweepReport`; ``failures.csv``, ``summary.txt`` and the
        plots are written too.

    Raises:
        InputDataError: On ``workers`` not an integer in ``[1, 4096]`` or ``retries < 0``.
    """
    from distributed import as_completed

    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise InputDataError(f"retries must be an integer >= 0, got {retries!r}")
    if workers is not None:
        check_count(workers, "workers", 1, high=4096)
    start = time.perf_counter()
    out = Path(out)
    (out / RESULTS).mkdir(parents=True, exist_ok=True)
    (out / FAILURES).unlink(missing_ok=True)
    tasks = spec.tasks()
    todo = submission_order([t for t in tasks if not part_path(out, t).exists()])
    report = SweepReport(len(tasks), len(tasks) - len(todo), 0, out=out)
    with ExitStack() as stack:
        bar = _bar(stack, report) if progress else None
        if todo:
            cl = _client(stack, client, workers, scheduler)
            token = uuid.uuid4().hex[:8]  # this sweep's keys: never another's futures
            futures = cl.map(
                task,
                todo,
                key=[f"prefopt-sweep-{t.task_id}-{token}" for t in todo],
                pure=False,
                retries=retries,
            )
            by_key = {f.key: t for f, t in zip(futures, todo, strict=True)}
            for future in as_completed(futures):
                chunk = by_key[future.key]
                if future.status == "finished":
                    _write_part(out, chunk, future.result())
                    report.completed += 1
                else:
                    report.failed.append(_failure(chunk, future))
                future.release()
                if bar is not None:
                    bar(report)
    report.elapsed = time.perf_counter() - start
    if report.failed:
        pd.DataFrame(report.failed).to_csv(out / FAILURES, index=False)
    from prefopt.experiments.sweep_report import write_summary

    write_summary(spec, out, read_results(out), report)
    return report


def _failure(chunk: ChunkTask, future: Any) -> dict[str, str]:
    try:
        exc = future.exception()
        error = "".join(traceback.format_exception_only(type(exc), exc)).strip()
    except Exception as err:  # a cancelled future has no exception to give
        error = f"{type(err).__name__}: {err}"
    return {
        "task": chunk.task_id,
        "configuration": chunk.label,
        "run_range": f"[{chunk.run_range[0]}, {chunk.run_range[1]})",
        "error": error,
    }


def _bar(stack: ExitStack, report: SweepReport) -> Callable[[SweepReport], None]:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    bar = stack.enter_context(
        Progress(
            TextColumn("[bold]sweep"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} tasks"),
            TextColumn("failures: {task.fields[failures]}"),
            TimeElapsedColumn(),
        )
    )
    done = report.skipped
    job = bar.add_task("sweep", total=report.total, completed=done, failures=0)

    def update(rep: SweepReport) -> None:
        finished = rep.skipped + rep.completed + len(rep.failed)
        bar.update(job, completed=finished, failures=len(rep.failed))

    return update
