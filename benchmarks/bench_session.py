"""Live-session speed: answer -> next proposal at trial 150, and replaying a session.

Run by hand (not a test):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_session.py [--trials 150] [--repeats 15]

For each shipped config (``cospar-2d``: CoSpar on 900 grid points; ``exo-gait``:
LineCoSpar over the six gait parameters) a session is driven to ``trials``
answered trials with scripted answers (a fixed synthetic utility, a coactive
suggestion every fifth trial); then ``repeats`` times one answer is recorded
and the next proposal made (``answer`` + ``open_trial``, the path of the page
and the API, durable commit included), each followed by an undo so the
session stays at trial ``trials``. The median is printed against its target.
Then the whole log is replayed in a fresh service (a cold engine rebuilding
every proposal) and checked bit for bit against the stored proposals; the
time to resume a session in a fresh process (the log folded, the model chain
rebuilt, the open trial shown) is printed too.
Targets: 20 ms (CoSpar), 50 ms (LineCoSpar), 2 s (replay).

Each figure is given as wall-clock time and as the process's CPU time (the
work is single-threaded): on a shared, loaded machine the wall-clock time
also counts the waits for a core, and the CPU time is what an idle machine
would show. The load average is printed first.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

torch.set_num_threads(1)

from prefopt.session.replay import replay_session  # noqa: E402
from prefopt.session.service import SessionService  # noqa: E402

TARGETS = {"cospar-2d": 0.020, "exo-gait": 0.050}


def scripted_answer(trial: dict, k: int) -> dict:
    """A fixed synthetic utility (closeness to 0.3 in every normalized parameter)."""
    if "coactive" in trial["answers"] and k % 5 == 4:
        name = trial["parameters"][k % len(trial["parameters"])]["name"]
        x = trial["points"][0][k % len(trial["parameters"])]
        return {
            "kind": "coactive",
            "parameter": name,
            "direction": "less" if x > 0.3 else "more",
            "size": "little",
        }
    if not trial["pairs"]:
        return {"kind": "continue"}
    i, j = trial["pairs"][0]
    u = [-sum((v - 0.3) ** 2 for v in trial["points"][t]) for t in (i, j)]
    return {"kind": "preference", "winner": 0 if u[0] >= u[1] else 1}


def clocks() -> tuple[float, float]:
    """Wall-clock and process CPU seconds, read together."""
    return time.perf_counter(), time.process_time()


def since(start: tuple[float, float]) -> tuple[float, float]:
    """Wall-clock and CPU seconds elapsed since ``start``."""
    wall, cpu = clocks()
    return wall - start[0], cpu - start[1]


def drive(svc: SessionService, sid: int, trials: int) -> None:
    k = 0
    while svc.status(sid)["trials_answered"] < trials:
        t = svc.open_trial(sid)
        try:
            svc.answer(sid, t["trial"], scripted_answer(t, k), f"bench-{t['event']}")
        except Exception:  # a coactive move past a bound: answer the pair instead
            svc.answer(sid, t["trial"], scripted_answer(t, 0), f"bench-{t['event']}")
        k += 1


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"load average (1, 5, 15 min): {load} on {os.cpu_count()} cores")
    folder = Path(tempfile.mkdtemp(prefix="bench-session-"))
    for name, target in TARGETS.items():
        store = folder / f"{name}.db"
        svc = SessionService(store)
        sid = svc.new_session(name, "bench")["session"]
        t0 = time.perf_counter()
        drive(svc, sid, args.trials)
        built = time.perf_counter() - t0
        walls, cpus = [], []
        for r in range(args.repeats):
            t = svc.open_trial(sid)
            answer = scripted_answer(t, 0)
            start = clocks()
            svc.answer(sid, t["trial"], answer, f"timed-{r}")
            svc.open_trial(sid)
            wall, cpu = since(start)
            walls.append(wall)
            cpus.append(cpu)
            svc.undo(sid)
        med, med_cpu = statistics.median(walls), statistics.median(cpus)
        print(
            f"{name}: answer -> next proposal at trial {args.trials}: median "
            f"{med * 1e3:.1f} ms wall, {med_cpu * 1e3:.1f} ms CPU over {args.repeats} "
            f"(target {target * 1e3:.0f} ms, ratio {med / target:.2f} wall, "
            f"{med_cpu / target:.2f} CPU); building the session took {built:.1f} s"
        )
        svc.close()
        fresh = SessionService(store)
        start = clocks()
        fresh.open_trial(sid)
        took, took_cpu = since(start)
        print(
            f"{name}: resume in a fresh process (log -> model chain -> open trial): "
            f"{took:.2f} s wall, {took_cpu:.2f} s CPU (target 2 s, ratio {took / 2.0:.2f} wall)"
        )
        fresh.close()
        fresh = SessionService(store)
        start = clocks()
        result = replay_session(fresh, sid)
        took, took_cpu = since(start)
        print(
            f"{name}: replay of {result['proposals']} proposals: {took:.2f} s wall, "
            f"{took_cpu:.2f} s CPU (target 2 s, ratio {took / 2.0:.2f} wall, "
            f"{took_cpu / 2.0:.2f} CPU); identical: {result['identical']}"
        )
        fresh.close()


if __name__ == "__main__":
    main()
