"""Sweep and gait-lattice speed on local Dask clusters of 1 and 2 worker processes.

Run by hand (not a test):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_sweep.py [--trials 150]
        [--runs-per-task 20] [--runs 100] [--variants n1_b1,n2_b0] [--repeats 1]
        [--lattice-levels 5,4,3,3,3,3 | --full-lattice | --skip-lattice]

Part 1 runs the six-variant, 100-run ``cospar-2d`` sweep (30 tasks of 20 runs
by default) on a LocalCluster of 1 worker and then of 2 workers, in this run,
each into a fresh folder, after warming the workers up (imports, a tiny chunk), and prints
the speed-up (1-worker wall time over 2-worker wall time; target >= 1.8x on 2
cores) and the scheduling overhead per task: the 1-worker wall time minus the
time spent inside the tasks (Dask's task stream), over the number of tasks
(target <= 50 ms). ``--repeats`` alternates the two cluster sizes and keeps
the fastest run of each.

Other processes on a shared machine take cores from the workers, so the
speed-up is also split into what the sweep controls and what it does not:
the busy share (time inside tasks over wall time times workers: below 1 when
workers wait for tasks), the CPU seconds the workers used (more with 2 workers
would mean extra work from splitting) and the cores they obtained (worker CPU
seconds over wall time: 1 and 2 on an idle machine). The speed-up is exactly
the work ratio (1-worker over 2-worker CPU seconds) times the cores ratio.
``uptime`` is printed before each part.

Part 2 evaluates a coarse sub-lattice of the gait grid (or the whole
162,000-gait grid) on 2 workers and prints gaits per second per worker.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def _cluster(n: int):
    from distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=n, processes=True, threads_per_worker=1, dashboard_address=None
    )
    client = Client(cluster)
    from prefopt.experiments.sweep_spec import parse_spec
    from prefopt.experiments.sweep_tasks import run_chunk

    # imports, data and first calls are a cost per worker, not per task: one tiny chunk
    tiny = parse_spec({"study": "cospar-2d", "runs": 1, "trials": 2, "grid": {"seed": [0]}})
    client.run(run_chunk, tiny.tasks()[0])
    return cluster, client


@dataclass
class _Timing:
    """One sweep on ``n`` workers: wall and task seconds, worker CPU seconds, tasks."""

    n: int
    wall: float
    inside: float
    cpu: float
    tasks: int

    @property
    def busy(self) -> float:
        return self.inside / (self.n * self.wall)

    @property
    def cores(self) -> float:
        return self.cpu / self.wall


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def _sweep(n: int, spec_dict: dict, out: Path) -> _Timing:
    """The sweep of ``spec_dict`` on a fresh cluster of ``n`` workers, timed."""
    from distributed import get_task_stream

    from prefopt.experiments.sweep import run_sweep
    from prefopt.experiments.sweep_spec import parse_spec

    spec = parse_spec(spec_dict)
    cluster, client = _cluster(n)
    try:
        cpu_before = client.run(time.process_time)
        with get_task_stream(client) as stream:
            report = run_sweep(spec, out, client=client, progress=False)
        cpu_after = client.run(time.process_time)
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
    cpu = sum(cpu_after[w] - cpu_before[w] for w in cpu_after)
    return _Timing(n, wall, inside, cpu, report.total)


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


def _report(one: _Timing, two: _Timing, label: str) -> None:
    print(label)
    print(
        f"  1 worker: {one.wall:.1f} s; 2 workers: {two.wall:.1f} s; "
        f"speed-up {one.wall / two.wall:.2f}x"
    )
    print(
        f"  scheduling overhead (1 worker): {(one.wall - one.inside) / one.tasks * 1e3:.1f} "
        f"ms/task ({one.wall - one.inside:.2f} s outside {one.inside:.1f} s of tasks)"
    )
    for t in (one, two):
        print(
            f"  {t.n} worker(s): busy share {t.busy:.2f}, worker CPU {t.cpu:.1f} s, "
            f"cores obtained {t.cores:.2f}"
        )
    print(
        f"  speed-up = work ratio {one.cpu / two.cpu:.2f} x cores ratio {two.cores / one.cores:.2f}"
    )


def main() -> None:
    from prefopt.experiments.studies import COSPAR_VARIANTS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=150)
    parser.add_argument("--runs-per-task", type=int, default=20)
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--variants", default=",".join(COSPAR_VARIANTS))
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--lattice-levels", default="5,4,3,3,3,3")
    parser.add_argument("--full-lattice", action="store_true")
    parser.add_argument("--skip-sweep", action="store_true")
    parser.add_argument("--skip-lattice", action="store_true")
    args = parser.parse_args()
    variants = args.variants.split(",")
    spec = {
        "study": "cospar-2d",
        "runs": args.runs,
        "runs_per_task": args.runs_per_task,
        "trials": args.trials,
        "grid": {"variant": variants},
    }
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        if not args.skip_sweep:
            best: dict[int, _Timing] = {}
            for i in range(args.repeats):
                for n in (1, 2):
                    print("load:", _uptime(), flush=True)
                    t = _sweep(n, spec, Path(tmp) / f"w{n}-{i}")
                    if n not in best or t.wall < best[n].wall:
                        best[n] = t
            _report(
                best[1],
                best[2],
                f"cospar-2d sweep, {len(variants)} variants x {args.runs} runs, {args.trials} "
                f"trials, {best[1].tasks} tasks of {args.runs_per_task} runs"
                + (f" (fastest of {args.repeats})" if args.repeats > 1 else "")
                + ":",
            )
        if not args.skip_lattice:
            print("load:", _uptime(), flush=True)
            levels = (
                None if args.full_lattice else tuple(int(v) for v in args.lattice_levels.split(","))
            )
            _lattice(levels, Path(tmp) / "lattice.parquet")
    print("load:", _uptime())


if __name__ == "__main__":
    main()
