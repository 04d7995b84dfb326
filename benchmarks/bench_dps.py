"""Speed of DPS in RiverSwim (batched runs) against the reference code's timings.

Run by hand: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_dps.py``
(``--runs 100 --iterations 200`` by default; ``--credit blr logistic`` picks models).

Reference timings (docs/algorithms.md §6.1, one BLAS thread, per 200-iteration run):
BLR 0.8-2.6 s, GP regression about 1.5 s, GP preference 5-7 s, logistic 15-19 s.

Measured regrets of the logistic credit model's variants (:mod:`prefopt.rl.credit`),
RiverSwim, 100 runs (seeds 0-99), cumulative regret over 400 trajectories:

- link scale ``c = 2`` (default) vs ``c = 1``: 494 ± 13 vs 501 ± 11 for slope 1,
  563 ± 15 vs 572 ± 13 for slope 0.5, 803 ± 43 vs 1061 ± 79 for slope 1000;
- ``curvature_scale=4`` (the reference code's Hessian): 353 ± 9 for slope 1,
  405 ± 16 for slope 0.5, 898 ± 85 for slope 1000 (reference table, 20 runs:
  411, 413, 816; the reference code rerun over seeds 0-59: 377 ± 17 for slope 1).
"""

from __future__ import annotations

import argparse
import time

import torch

from prefopt.rl import riverswim, run_dps

REFERENCE_S_PER_RUN = {"blr": 0.8, "logistic": 14.6, "gpr": 1.4, "gp-preference": 5.3}
TARGET_TOTAL_S = {"blr": 30.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--credit", nargs="+", default=["blr", "logistic"])
    parser.add_argument("--noise", default="logistic:1")
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = riverswim()
    print(
        f"DPS in RiverSwim, {args.runs} runs x {args.iterations} iterations, "
        f"noise {args.noise}, torch threads {torch.get_num_threads()}"
    )
    header = (
        f"{'credit':<14} {'total s':>8} {'s/run':>7} {'ref s/run':>10} "
        f"{'speed-up':>9} {'return 101-200':>15}"
    )
    print(header)
    print("-" * len(header))
    for credit in args.credit:
        start = time.perf_counter()
        trace = run_dps(
            env,
            credit=credit,
            noise=args.noise,
            iterations=args.iterations,
            runs=args.runs,
            generator=torch.Generator().manual_seed(0),
        )
        total = time.perf_counter() - start
        per_run = total / args.runs
        ref = REFERENCE_S_PER_RUN.get(credit, float("nan"))
        late = float("nan")
        if args.iterations > 100:
            late = trace.returns[:, 100:].mean().item()
        print(
            f"{credit:<14} {total:8.1f} {per_run:7.3f} {ref:10.1f} "
            f"{ref / per_run:8.1f}x {late:15.2f}"
        )
        if credit in TARGET_TOTAL_S:
            ok = "met" if total <= TARGET_TOTAL_S[credit] else "MISSED"
            print(f"  target total <= {TARGET_TOTAL_S[credit]:.0f} s: {ok}")


if __name__ == "__main__":
    main()
