"""Sweep and gait-lattice speed on local Dask clusters of 1 and 2 worker processes.

Run by hand (not a test):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_sweep.py [--trials 150]
        [--runs-per-task 20] [--lattice-levels 5,4,3,3,3,3 | --full-lattice]

Part 1 runs the six-variant, 100-run ``cospar-2d`` sweep (30 tasks of 20 runs
by default) on a LocalCluster of 1 worker and then of 2 workers, in this run,
each into a fresh folder, after warming the workers up (imports), and prints
the speed-up (1-worker wall time over 2-worker wall time; target >= 1.8x on 2
cores) and the scheduling overhead per task: the 1-worker wall time minus the
time spent inside the tasks (Dask's task stream), over the number of tasks
(target <= 50 ms). Part 2 evaluates a coarse sub-lattice of the gait grid (or
the whole 162,000-gait grid) on 2 workers and prints gaits per second per
worker. Other processes on the machine slow both parts; ``uptime`` is printed.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _cluster(n: int):
    from distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=n, processes=True, threads_per_worker=1, dashboard_address=None
    )
    client = Client(cluster)
    # imports are a cost per worker, not per task
    client.run(__import__, "prefopt.experiments.sweep_tasks")
    return cluster, client


def _sweep(n: int, trials: int, runs_per_task: int, out: Path) -> tuple[float, float, int]:
    """(wall seconds, seconds inside tasks, tasks) of the sweep on ``n`` workers."""
    from distributed import get_task_stream

    from prefopt.experiments.studies import COSPAR_VARIANTS
    from prefopt.experiments.sweep import run_sweep
    from prefopt.experiments.sweep_spec import parse_spec

    spec = parse_spec(
        {
            "study": "cospar-2d",
            "runs": 100,
            "runs_per_task": runs_per_task,
            "trials": trials,
            "grid": {"variant": list(COSPAR_VARIANTS)},
        }
    )
    cluster, client = _cluster(n)
    try:
        with get_task_stream(client) as stream:
            report = run_sweep(spec, out, client=client, progress=False)
        wall = report.elapsed  # until the last result is written (not the summary)
        assert report.ok and report.completed == report.total
        inside = sum(
            ss["stop"] - ss["start"]
            for rec in stream.data
            for ss in rec["startstops"]
            if ss["action"] == "compute"
        )
    finally:
        client.close()
        cluster.close()
    return wall, inside, report.total


def _lattice(levels: tuple[int, ...] | None, out: Path) -> None:
    from prefopt.robots.lattice import run_lattice

    cluster, client = _cluster(2)
    try:
        client.run(__import__, "prefopt.robots.lattice")
        start = time.perf_counter()
        report = run_lattice(out, levels=levels, block_size=200, client=client)
        wall = time.perf_counter() - start
    finally:
        client.close()
        cluster.close()
    print(
        f"gait lattice ({'whole grid' if levels is None else f'levels {levels}'}): "
        f"{report.gaits} gaits, {report.blocks} blocks on {report.workers} workers, "
        f"{wall:.1f} s wall -> {report.gaits / wall / report.workers:.0f} gaits/s/worker "
        f"(wall), {report.gaits_per_second_per_worker:.0f} gaits/s/worker (inside tasks)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=150)
    parser.add_argument("--runs-per-task", type=int, default=20)
    parser.add_argument("--lattice-levels", default="5,4,3,3,3,3")
    parser.add_argument("--full-lattice", action="store_true")
    parser.add_argument("--skip-sweep", action="store_true")
    args = parser.parse_args()
    print("load:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        if not args.skip_sweep:
            one, inside, tasks = _sweep(1, args.trials, args.runs_per_task, Path(tmp) / "w1")
            two, _, _ = _sweep(2, args.trials, args.runs_per_task, Path(tmp) / "w2")
            print(
                f"cospar-2d sweep, 6 variants x 100 runs, {args.trials} trials, {tasks} tasks "
                f"of {args.runs_per_task} runs:"
            )
            print(f"  1 worker: {one:.1f} s; 2 workers: {two:.1f} s; speed-up {one / two:.2f}x")
            print(
                f"  scheduling overhead (1 worker): {(one - inside) / tasks * 1e3:.1f} ms/task "
                f"({one - inside:.2f} s outside {inside:.1f} s of tasks)"
            )
            print(
                "load:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
            )
        levels = (
            None if args.full_lattice else tuple(int(v) for v in args.lattice_levels.split(","))
        )
        _lattice(levels, Path(tmp) / "lattice.parquet")
    print("load:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())


if __name__ == "__main__":
    main()
