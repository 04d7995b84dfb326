"""Session page speed: answer -> next proposal over HTTP at trial 150, against the service alone.

Run by hand (not a test):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_session_page.py [--trials 150]

For each shipped config a session is driven to ``trials`` answered trials
(the scripted answers of ``bench_session.py``), then served by uvicorn on a
loopback port. ``repeats`` times, one answer is posted and the next proposal
fetched, each followed by an undo so the session stays at trial ``trials``,
along three paths measured in the same run:

- ``service``: ``SessionService.answer`` + ``open_trial`` in process (the peer);
- ``api``: ``POST /api/sessions/ID/answers`` + ``GET /api/sessions/ID/trial``;
- ``page``: ``POST`` the answer + ``GET /sessions/ID/panel``, what the page's
  script does after a click before the next trial shows (the panel also
  renders the recommendation and the answer history);
- ``page+plots``: the same, then ``GET /sessions/ID/plots``, the posterior along
  every parameter, which the script fetches after showing the panel.

Medians are printed with their ratio to the service path and to the target of
the answer -> next proposal latency (20 ms CoSpar, 50 ms LineCoSpar), as
wall-clock time and as the process's CPU time. The server runs in a thread
of this process, so the CPU time of the HTTP paths counts the client's work
(building and parsing the requests) too: it is an upper bound of what the
server spends, and on a loaded machine the wall-clock time also counts the
waits for a core.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import torch

torch.set_num_threads(1)
sys.path.insert(0, str(Path(__file__).parent))

from bench_session import TARGETS, drive, scripted_answer  # noqa: E402

from prefopt.session.service import SessionService  # noqa: E402
from prefopt.session.web import create_app  # noqa: E402
from prefopt.session.web.server import serve_in_thread  # noqa: E402


def timed(
    repeats: int, step: Callable[[int], None], undo: Callable[[], None]
) -> tuple[float, float]:
    """Median wall-clock and CPU seconds of ``step(r)`` over ``repeats`` runs, each undone."""
    walls, cpus = [], []
    for r in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        step(r)
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - start_cpu)
        undo()
    return statistics.median(walls), statistics.median(cpus)


def bench(
    name: str, trials: int, repeats: int, folder: Path
) -> dict[str, tuple[float, float]]:
    """Median wall-clock and CPU seconds of the four paths for the shipped config ``name``."""
    store = folder / f"{name}.db"
    svc = SessionService(store)
    sid = svc.new_session(name, "bench")["session"]
    drive(svc, sid, trials)

    def service_step(r: int) -> None:
        t = svc.open_trial(sid)
        svc.answer(sid, t["trial"], scripted_answer(t, 0), f"svc-{r:06d}")
        svc.open_trial(sid)

    medians = {"service": timed(repeats, service_step, lambda: svc.undo(sid))}
    api = f"/api/sessions/{sid}"
    with serve_in_thread(create_app(store, service=svc)) as url, httpx.Client(
        base_url=url, timeout=30
    ) as http:
        shown = {"trial": http.get(f"{api}/trial").json()}

        def http_step(r: int, label: str, *paths: str) -> None:
            t = shown["trial"]
            answer = scripted_answer(t, 0)
            body = {"trial": t["trial"], "answer": answer, "token": f"{label}-{r:06d}"}
            http.post(f"{api}/answers", json=body).raise_for_status()
            for path in paths:
                http.get(path).raise_for_status()

        def http_undo() -> None:
            http.post(f"{api}/undo", json={}).raise_for_status()
            shown["trial"] = http.get(f"{api}/trial").json()

        page = f"/sessions/{sid}"
        medians["api"] = timed(repeats, lambda r: http_step(r, "api", f"{api}/trial"), http_undo)
        medians["page"] = timed(
            repeats, lambda r: http_step(r, "page", f"{page}/panel"), http_undo
        )
        medians["page+plots"] = timed(
            repeats, lambda r: http_step(r, "plots", f"{page}/panel", f"{page}/plots"), http_undo
        )
    svc.close()
    return medians


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"load average (1, 5, 15 min): {load} on {os.cpu_count()} cores")
    folder = Path(tempfile.mkdtemp(prefix="bench-session-page-"))
    for name, target in TARGETS.items():
        medians = bench(name, args.trials, args.repeats, folder)
        base, base_cpu = medians["service"]
        for path, (med, med_cpu) in medians.items():
            print(
                f"{name} at trial {args.trials}, {path}: median {med * 1e3:.1f} ms wall "
                f"(x{med / base:.2f} the service), {med_cpu * 1e3:.1f} ms CPU "
                f"(x{med_cpu / base_cpu:.2f}) over {args.repeats}; target "
                f"{target * 1e3:.0f} ms, ratio {med / target:.2f} wall, {med_cpu / target:.2f} CPU"
            )


if __name__ == "__main__":
    main()
