"""CoSpar speed: one iteration at N = 900 and m = 200, and batched 100-run studies.

Run by hand (not a test):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_cospar.py [--study] [--all-variants]

Part 1 times one CoSpar iteration (new data arrive, warm-started Laplace fit on
the 900-point grid with 200 comparisons, one joint posterior sample, argmax and
pairs) against the same iteration with BoTorch's PairwiseGP and
MaxPosteriorSampling, measured in this process. The reference code needs 7.7 s
for this step (docs/algorithms.md §6.1).
Part 2 (``--study``) times a 100-run cospar-2d variant; ``--all-variants`` runs
all six (600 runs).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import time

import torch

torch.set_num_threads(1)

from botorch.generation.sampling import MaxPosteriorSampling  # noqa: E402
from botorch.models.pairwise_gp import PairwiseGP  # noqa: E402

from prefopt.experiments.loop import GridDomain, run_preference_loop  # noqa: E402
from prefopt.experiments.studies import COSPAR_VARIANTS, cospar_2d  # noqa: E402
from prefopt.models.presets import COSPAR_2D  # noqa: E402
from prefopt.simulation import (  # noqa: E402
    CoSparGradientFeedback,
    SimulatedUser,
    load_cospar_2d_objectives,
)

ONE_ITERATION_SPLIT: dict[str, float] = {}


def _median(values: list[float]) -> float:
    return sorted(values)[len(values) // 2] if values else float("nan")


def one_iteration(repeats: int) -> tuple[float, float, int]:
    """Median time of the last iterations of a real single-run CoSpar study.

    The run (n = 1, b = 1, coactive, function 0, 150 trials + ``repeats`` more)
    reaches about 200 answered comparisons. An iteration draws a joint sample on
    the 900-point grid, selects the next action and pairs, gets the simulated
    answer and suggestion and updates the Gram matrix; when answers arrived in
    the previous iteration it starts from a new model whose Laplace mode is
    re-fitted (warm-started), otherwise the model is kept. Both kinds are also
    reported separately (``ONE_ITERATION_SPLIT``).
    """
    obj = load_cospar_2d_objectives()[torch.tensor([0])]
    domain = GridDomain(obj.points, obj.values, coactive=CoSparGradientFeedback(obj))
    stamps: list[float] = []
    user = SimulatedUser(lambda v: v, link="deterministic")
    hist = run_preference_loop(
        domain,
        COSPAR_2D,
        user,
        num_trials=150 + repeats,
        num_samples=1,
        buffer_size=1,
        generator=torch.Generator().manual_seed(0),
        progress=lambda i, n: stamps.append(time.perf_counter()),
    )
    T = len(stamps)  # one trial per iteration (n = 1)
    answered = (hist.num_preferences[0] + hist.num_suggestions[0]).tolist()  # after each
    last = range(T - repeats, T)  # 0-based iterations; step i ends at stamps[i]
    steps = {i: stamps[i] - stamps[i - 1] for i in last}
    refit = {i: answered[i - 1] != answered[i - 2] for i in last}  # new model in iteration i
    ours = _median(list(steps.values()))
    ONE_ITERATION_SPLIT.update(
        new=_median([steps[i] for i in last if refit[i]]),
        num_new=sum(refit.values()),
        same=_median([steps[i] for i in last if not refit[i]]),
        num_same=repeats - sum(refit.values()),
    )
    m = int((hist.model.weights > 0).sum())
    grid = obj.points
    comps = hist.model.comparisons[0][hist.model.weights[0] > 0]
    # the same iteration with BoTorch: PairwiseGP on the grid, a joint sample, its argmax
    k2 = COSPAR_2D.covar_module(2)
    # BoTorch's probit has unit noise (docs/algorithms.md §6.4)
    k2.outputscale = 1e-4 / (2 * 0.01**2)
    times = []
    for _ in range(3):
        t = time.perf_counter()
        ref = PairwiseGP(grid, comps, covar_module=k2).eval()
        with torch.no_grad():
            MaxPosteriorSampling(ref)(grid.unsqueeze(0), num_samples=1)
        times.append(time.perf_counter() - t)
    peer = sorted(times)[1]
    return ours, peer, m


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--study", action="store_true")
    parser.add_argument("--all-variants", action="store_true")
    parser.add_argument("--runs", type=int, default=100)
    args = parser.parse_args()
    ours, peer, m = one_iteration(args.repeats)
    print("| what | prefopt | BoTorch PairwiseGP + MaxPosteriorSampling | ratio | reference code |")
    print("|---|---|---|---|---|")
    print(
        f"| one CoSpar iteration, N = 900, m = {m} (median of the last {args.repeats}) | "
        f"{ours * 1e3:.2f} ms | {peer * 1e3:.0f} ms | {peer / ours:.0f}x | "
        "7.7 s (docs/algorithms.md §6.1) |"
    )
    sp = ONE_ITERATION_SPLIT
    print(
        f"| ... of which start from a new model (Laplace refit), median of {sp['num_new']:.0f} | "
        f"{sp['new'] * 1e3:.2f} ms | | {peer / sp['new']:.0f}x | |"
    )
    print(
        f"| ... of which keep the model (no new answers), median of {sp['num_same']:.0f} | "
        f"{sp['same'] * 1e3:.2f} ms | | | |"
    )
    if args.study or args.all_variants:
        variants = list(COSPAR_VARIANTS) if args.all_variants else ["n1_b1_coactive"]
        total = 0.0
        for v in variants:
            t = time.perf_counter()
            res = cospar_2d(v, args.runs)
            dt = time.perf_counter() - t
            total += dt
            agg = res.frame.groupby("trial")["normalized_value"].mean()
            print(
                f"| cospar-2d {v}, {args.runs} runs x 150 trials | {dt:.1f} s | | | "
                f"t=50: {agg[50]:.3f}, t=150: {agg[150]:.3f} |"
            )
        print(
            f"| total, {len(variants)} variant(s) | {total:.1f} s | | | "
            "about 100 CPU-hours for 600 runs |"
        )


if __name__ == "__main__":
    main()
