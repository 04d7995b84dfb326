r"""Benchmark: prefopt's PreferenceGP against BoTorch's PairwiseGP on identical data.

Replicates the setup of ``shared/reference/peers.md`` §4 in one process:
``n`` points uniform in ``[0, 1]^d``, ``m = n / 2`` disjoint pairs, utility
noisy Branin (``d = 2``: rescaled to the unit square, divided by 50, negated)
or negated Hartmann-6 (``d = 6``), comparison noise ``N(0, 0.1^2)`` on each
utility, float64, one thread. Both models get deep copies of the same kernel
(BoTorch's ``PairwiseGP`` default: ``ScaleKernel(RBFKernel(ard))`` with
Gamma(2.4, 2.7) lengthscale and SmoothedBox(0.01, 100) outputscale priors and
BoTorch's constraints) and the same probit link (``PreferenceGP``'s default, BoTorch's
link Phi(delta / sqrt 2) with its clamp at |z| <= 3, the same model as ``PairwiseGP``'s;
``--likelihood exact``: ``ProbitLikelihood(noise=1)``, the link without the clamp), and
``nugget=0``.

Measured per size: construction (incl. the first MAP), ``fit_gpytorch_mll``,
posterior mean + variance at 1,000 test points, analytic EUBO on a
``64 x 2 x d`` t-batch (after one warm-up call), peak memory, held-out pair
accuracy on 4,000 random test pairs and the fitted outputscale; and 100
independent models fitted as one batch vs one by one.

Each call runs first under a memory sampler: the peak resident set size
(``/proc/self/statm``, sampled every 2 ms by a thread) above the RSS at the
start of the call, i.e. the extra memory the call needed (``ru_maxrss`` deltas
are useless after the first big call in one process). The sampler thread
competes for the GIL and slows a call made of many small operations by 10-20%,
so the time is the minimum over up to ``--repeats`` - 1 further runs without it
(a fresh model per fit), repeating only while a call's runs total less than
``--repeat-budget`` seconds; a call too slow to repeat (PairwiseGP's fits at
2000 points, 3-10 minutes each, made of large LAPACK calls that the sampler
does not slow) keeps the time of its sampled run. On a shared machine the
time of a call of 50 ms varies by 30-50% from run to run, so the default takes
the minimum of up to 9 runs (``--repeats 10``), for both models alike.

Because the machine's speed drifts over the minutes between the two models'
measurements, the target cells are timed once more in alternation (ours,
theirs, theirs, ours, ...; after the main table, a "Paired" table): the fits
where PairwiseGP's takes under a third of ``--paired-fit-budget`` (the 100- and
400-point sizes) and the posterior at the test points, with both models fitted.
Its ratio of minima compares the two under the same machine state.

Repeated posteriors of one fitted model are what acquisition optimization
makes, and both models cache for them: PairwiseGP its covariance terms, prefopt
(on one thread, from 128 comparisons and 64 points a call on) its factor's
triangular inverse, formed at the call that brings the columns whitened to
twice the comparisons (``prefopt.models.laplace.INVERSE_AFTER``). The posterior's time, the fastest
repeat, is that of the later calls; at 2000 points (d = 6) the first call took
about 30 ms and the one forming the inverse 42-53 ms, against about 25 ms.

Usage (a few minutes without the large PairwiseGP fits)::

    OMP_NUM_THREADS=1 python benchmarks/bench_preference_gp.py \
        --sizes 100 400 2000 --skip-botorch-fit-above 400 --out bench.md
"""

# ruff: noqa: E402, E501  (threads pinned before importing torch; markdown table rows)
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import contextlib
import copy
import gc
import io
import math
import platform
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

torch.set_num_threads(1)

import botorch
import gpytorch
from botorch.acquisition.preference import AnalyticExpectedUtilityOfBestOption
from botorch.fit import fit_gpytorch_mll
from botorch.models.pairwise_gp import PairwiseGP, PairwiseLaplaceMarginalLogLikelihood
from botorch.test_functions import Branin, Hartmann
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.priors import GammaPrior, SmoothedBoxPrior
from torch import Tensor

from prefopt.models import (
    LaplaceMarginalLogLikelihood,
    PreferenceGP,
    ProbitLikelihood,
)

DTYPE = torch.float64
NUM_TEST_POINTS = 1000
NUM_EUBO_PAIRS = 64
NUM_TEST_PAIRS = 4000
PAGE = os.sysconf("SC_PAGE_SIZE")
NO_BATCH = torch.Size()


# ------------------------------------------------------------------ utilities
def _rss() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * PAGE


class PeakRSS:
    """Context manager: peak RSS above the starting RSS (bytes), sampled by a thread."""

    def __enter__(self) -> PeakRSS:
        gc.collect()
        self.base = _rss()
        self.peak = self.base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, _rss())

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss())

    @property
    def mb(self) -> float:
        return (self.peak - self.base) / 2**20


@dataclass
class Timing:
    """How calls are timed (set from the command line)."""

    repeats: int = 10
    repeat_budget: float = 30.0


TIMING = Timing()


def timed(
    fn: Callable[[], Any], setup: Callable[[], Any] | None = None
) -> tuple[Any, float, float]:
    """``(result, seconds, peak extra MB)`` of ``fn(setup())`` (or ``fn()``).

    See the module docstring: one run under :class:`PeakRSS` for the memory,
    then the minimum over the runs without it for the time (the sampled run's
    time when the call is too slow to repeat). The result is that of the last run.
    """

    def once() -> tuple[Any, float]:
        arg = setup() if setup is not None else None
        t0 = time.perf_counter()
        out = fn(arg) if setup is not None else fn()
        return out, time.perf_counter() - t0

    with PeakRSS() as mem:
        out, sampled = once()
    spent, times = sampled, []
    for _ in range(TIMING.repeats - 1):
        if spent >= TIMING.repeat_budget:
            break
        out, dt = once()
        times.append(dt)
        spent += dt
    return out, (min(times) if times else sampled), mem.mb


KERNEL = "prefopt"  # set by --kernel
LIKELIHOOD = "pairwise"  # set by --likelihood


def shared_kernel(d: int, batch_shape: torch.Size = NO_BATCH) -> ScaleKernel:
    """The kernel both models get (deep-copied): ``--kernel prefopt`` (default) is
    prefopt's default (Gamma lengthscale and outputscale priors); ``--kernel botorch``
    is PairwiseGP's default, whose SmoothedBox(0.01, 100) outputscale prior has a steep
    edge where, on nearly noise-free data, the optimum sits and L-BFGS-B's line search
    can fail (``ABNORMAL``), which ``fit_gpytorch_mll`` treats as a failed attempt."""
    if KERNEL == "prefopt":
        from prefopt.models import prefopt_kernel

        return prefopt_kernel(d, batch_shape)
    return botorch_default_kernel(d, batch_shape)


def botorch_default_kernel(d: int, batch_shape: torch.Size = NO_BATCH) -> ScaleKernel:
    """BoTorch's ``PairwiseGP`` default kernel, priors and constraints (v0.18)."""
    ls_prior = GammaPrior(concentration=2.4, rate=2.7)
    ls_mode = (2.4 - 1.0) / 2.7
    kernel = ScaleKernel(
        RBFKernel(
            batch_shape=batch_shape,
            ard_num_dims=d,
            lengthscale_prior=ls_prior,
            lengthscale_constraint=GreaterThan(1e-4, transform=None, initial_value=ls_mode),
        ),
        batch_shape=batch_shape,
        outputscale_prior=SmoothedBoxPrior(a=1e-2, b=1e2),
        outputscale_constraint=Interval(0.5e-2, 2e2, initial_value=1.0),
    )
    return kernel.to(DTYPE)


def utility(d: int) -> Callable[[Tensor], Tensor]:
    """Noise-free utility on ``[0, 1]^d``: ``-Branin/50`` (d=2) or ``-Hartmann6``."""
    if d == 2:
        f = Branin().to(DTYPE)
        lo, hi = f.bounds[0], f.bounds[1]
        return lambda X: -f(lo + (hi - lo) * X) / 50.0
    if d == 6:
        h = Hartmann(dim=6).to(DTYPE)
        return lambda X: -h(X)
    raise ValueError(f"d must be 2 or 6, got {d}")


def make_data(
    n: int, d: int, batch: tuple[int, ...] = (), *, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """``batch x n x d`` uniform points and ``batch x n/2 x 2`` disjoint noisy pairs."""
    u = utility(d)
    X = torch.rand(*batch, n, d, dtype=DTYPE, generator=generator)
    y = u(X) + 0.1 * torch.randn(*batch, n, dtype=DTYPE, generator=generator)
    first = torch.arange(0, n, 2)
    second = first + 1
    first_wins = y[..., first] >= y[..., second]  # batch x m
    w = torch.where(first_wins, first, second)
    l_ = torch.where(first_wins, second, first)
    return X, torch.stack([w, l_], dim=-1)


def posterior_mean(model: Any, X: Tensor, chunk: int = NUM_TEST_POINTS) -> Tensor:
    with torch.no_grad():
        parts = [
            model.posterior(X[i : i + chunk]).mean.squeeze(-1) for i in range(0, len(X), chunk)
        ]
    return torch.cat(parts)


def pair_accuracy(model: Any, d: int, *, generator: torch.Generator) -> float:
    """Fraction of random test pairs ordered correctly by the posterior mean."""
    X = torch.rand(2 * NUM_TEST_PAIRS, d, dtype=DTYPE, generator=generator)
    u = utility(d)(X)
    mu = posterior_mean(model, X)
    ok = torch.sign(mu[0::2] - mu[1::2]) == torch.sign(u[0::2] - u[1::2])
    return float(ok.double().mean())


def outputscale(model: Any) -> float:
    return float(model.covar_module.outputscale.detach().mean())


def fit(mll: Any) -> int:
    """Fit and return the number of warnings raised (retries, non-convergence)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fit_gpytorch_mll(mll)
    for w in caught:
        print(f"  fit warning: {w.category.__name__}: {str(w.message)[:160]}", flush=True)
    return len(caught)


# ----------------------------------------------------------- model adapters
def build_prefopt(X: Tensor, comps: Tensor, kernel: ScaleKernel) -> PreferenceGP:
    model = PreferenceGP(
        X,
        comps,
        likelihood=ProbitLikelihood(noise=1.0) if LIKELIHOOD == "exact" else None,
        covar_module=copy.deepcopy(kernel),
        nugget=0.0,
    )
    model.laplace_state()  # the first MAP solve (PreferenceGP is lazy)
    return model


def build_botorch(X: Tensor, comps: Tensor, kernel: ScaleKernel) -> PairwiseGP:
    return PairwiseGP(X, comps, covar_module=copy.deepcopy(kernel))


def mll_of(model: Any) -> Any:
    if isinstance(model, PairwiseGP):
        return PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model)
    return LaplaceMarginalLogLikelihood(model)


@dataclass
class Result:
    """Measurements of one model on one data set (seconds, MB)."""

    construct: float = math.nan
    fit: float = math.nan
    fitted: bool = False
    posterior: float = math.nan
    eubo: float = math.nan
    mem: float = 0.0
    accuracy: float = math.nan
    outputscale: float = math.nan
    warnings: int = 0
    notes: list[str] = field(default_factory=list)
    model: Any = field(default=None, repr=False)  # the (fitted) model, for the paired timings


def run_model(
    build: Callable[[Tensor, Tensor, ScaleKernel], Any],
    X: Tensor,
    comps: Tensor,
    kernel: ScaleKernel,
    Xtest: Tensor,
    Xeubo: Tensor,
    Xwarm: Tensor,
    *,
    do_fit: bool,
    seed: int,
) -> Result:
    r = Result()
    model, r.construct, mem = timed(lambda: build(X, comps, kernel))
    r.mem = max(r.mem, mem)
    if do_fit:

        def fit_fresh(fresh: Any) -> tuple[int, Any]:
            return fit(mll_of(fresh)), fresh

        (r.warnings, model), r.fit, mem = timed(fit_fresh, lambda: build(X, comps, kernel))
        r.mem, r.fitted = max(r.mem, mem), True
    model.eval()

    def post() -> tuple[Tensor, Tensor]:
        p = model.posterior(Xtest)
        return p.mean, p.variance

    (mean, var), r.posterior, mem = timed(post)
    r.mem = max(r.mem, mem)
    if not (torch.isfinite(mean).all() and torch.isfinite(var).all()):
        r.notes.append("non-finite posterior")
    acqf = AnalyticExpectedUtilityOfBestOption(pref_model=model)
    acqf(Xwarm)
    _, r.eubo, mem = timed(lambda: acqf(Xeubo))
    r.mem = max(r.mem, mem)
    gen = torch.Generator().manual_seed(seed + 7)
    r.accuracy = pair_accuracy(model, X.shape[-1], generator=gen)
    r.outputscale = outputscale(model)
    r.model = model
    return r


# ------------------------------------------------------------ paired timings
@dataclass
class Paired:
    """Interleaved timings of one call of both models: who was faster, side by side."""

    d: int
    n: int
    what: str
    rounds: int
    ours: float  # minimum over the rounds, s
    theirs: float
    median_ratio: float  # median over rounds of theirs / ours


def paired(
    d: int,
    n: int,
    what: str,
    ours: Callable[[Any], Any],
    theirs: Callable[[Any], Any],
    budget: float,
    setup: tuple[Callable[[], Any], Callable[[], Any]] | None = None,
) -> Paired:
    """Time ``ours`` and ``theirs`` alternately (after one warm-up call each).

    Both calls then see the same machine: on a shared machine the speed of a
    call drifts by 30-50% over minutes, so timings of the two models taken minutes
    apart (the main table) can move their ratio by as much. Rounds go on until
    ``budget`` seconds are spent (at least 3, at most ``TIMING.repeats``). Each
    call gets the result of its (untimed) ``setup`` function, e.g. a fresh model.
    """
    make_a, make_b = setup if setup is not None else (lambda: None, lambda: None)
    ours(make_a()), theirs(make_b())
    a: list[float] = []
    b: list[float] = []
    spent = 0.0
    while len(a) < max(3, TIMING.repeats) and (len(a) < 3 or spent < budget):
        calls = ((ours, make_a, a), (theirs, make_b, b))
        for fn, make, out in calls if len(a) % 2 == 0 else calls[::-1]:
            arg = make()
            t0 = time.perf_counter()
            fn(arg)
            dt = time.perf_counter() - t0
            out.append(dt)
            spent += dt
    ratios = sorted(y / x for x, y in zip(a, b))
    return Paired(d, n, what, len(a), min(a), min(b), ratios[len(ratios) // 2])


def paired_targets(
    d: int,
    n: int,
    X: Tensor,
    comps: Tensor,
    kernel: ScaleKernel,
    p: Result,
    b: Result,
    Xtest: Tensor,
    fit_budget: float,
) -> list[Paired]:
    """The target cells of size ``n`` timed in alternation: fits (where PairwiseGP's
    takes under ``fit_budget`` / 3 s) and the posterior at the test points."""
    out = []
    if b.fitted and b.fit < fit_budget / 3:
        with contextlib.redirect_stdout(io.StringIO()):  # fit warnings: reported above

            def fit_fresh(model: Any) -> None:  # the model is built untimed, as in the main table
                fit(mll_of(model))

            def builders() -> tuple[Callable[[], Any], Callable[[], Any]]:
                return (lambda: build_prefopt(X, comps, kernel)), (
                    lambda: build_botorch(X, comps, kernel)
                )

            out.append(
                paired(d, n, "fit_gpytorch_mll", fit_fresh, fit_fresh, fit_budget, builders())
            )

    def post(model: Any) -> Callable[[Any], Any]:
        def call(_: Any) -> Any:
            post = model.posterior(Xtest)
            return post.mean, post.variance

        return call

    out.append(
        paired(
            d, n, f"posterior mean+var at {NUM_TEST_POINTS} pts", post(p.model), post(b.model), 30.0
        )
    )
    return out


# ------------------------------------------------------------------- batches
@dataclass
class BatchResult:
    """100 models fitted as one batch vs one by one."""

    n: int
    num_models: int
    batch: float = math.nan
    batch_mem: float = 0.0
    loop: float = math.nan
    botorch_each: float = math.nan
    botorch_k: int = 0
    os_rel_diff: float = math.nan


def run_batch(d: int, n: int, num_models: int, botorch_k: int, seed: int) -> BatchResult:
    gen = torch.Generator().manual_seed(seed)
    X, comps = make_data(n, d, (num_models,), generator=gen)
    res = BatchResult(n=n, num_models=num_models, botorch_k=botorch_k)

    def batch_fit() -> PreferenceGP:
        kernel = shared_kernel(d, torch.Size([num_models]))
        model = build_prefopt(X, comps, kernel)
        fit(mll_of(model))
        return model

    model, res.batch, res.batch_mem = timed(batch_fit)

    def loop_fit() -> list[float]:
        out = []
        for i in range(num_models):
            mi = build_prefopt(X[i], comps[i], shared_kernel(d))
            fit(mll_of(mi))
            out.append(outputscale(mi))
        return out

    os_loop, res.loop, _ = timed(loop_fit)
    os_batch = model.covar_module.outputscale.detach()
    rel = (os_batch - torch.tensor(os_loop, dtype=DTYPE)).abs() / torch.tensor(os_loop, dtype=DTYPE)
    res.os_rel_diff = float(rel.median())
    if botorch_k > 0:

        def botorch_loop() -> None:
            for i in range(botorch_k):
                mi = build_botorch(X[i], comps[i], shared_kernel(d))
                fit(mll_of(mi))

        _, total, _ = timed(botorch_loop)
        res.botorch_each = total / botorch_k
    return res


# -------------------------------------------------------------------- report
def _f(x: float, digits: int = 3) -> str:
    if math.isnan(x):
        return "—"
    if x >= 100:
        return f"{x:.0f}"
    if x >= 1:
        return f"{x:.{max(digits - 1, 1)}f}" if x < 10 else f"{x:.1f}"
    return f"{x:.{digits}f}" if x >= 0.01 else f"{x:.2e}"


def _ratio(a: float, b: float) -> str:
    if math.isnan(a) or math.isnan(b) or b <= 0:
        return "—"
    return f"{a / b:.1f}x"


TARGETS = {("fit", 400): "≥ 50x", ("fit", 2000): "≥ 200x", ("posterior", 2000): "≥ 20x"}


def report(
    rows: list[tuple[int, int, Result, Result | None]],
    batches: list[tuple[int, BatchResult]],
    pairs: list[Paired] | None = None,
) -> str:
    lines = [
        "### Time (s): PairwiseGP / prefopt ratio (> 1 means prefopt is faster)",
        "",
        "| d | n / m | measurement | prefopt s | PairwiseGP s | ratio | target |",
        "|---|---|---|---|---|---|---|",
    ]
    for d, n, p, b in rows:
        for key in ("construct", "fit", "posterior", "eubo"):
            pt = getattr(p, key)
            bt = math.nan if b is None else getattr(b, key)
            label = {
                "construct": "construct (incl. first MAP)",
                "fit": "fit_gpytorch_mll",
                "posterior": f"posterior mean+var at {NUM_TEST_POINTS} pts",
                "eubo": f"EUBO on {NUM_EUBO_PAIRS} x 2 x d",
            }[key]
            if key in ("posterior", "eubo") and b is not None and not b.fitted:
                label += " (PairwiseGP unfitted: default hypers)"
            target = TARGETS.get((key, n), "no slower (≥ 1x)")
            lines.append(
                f"| {d} | {n} / {n // 2} | {label} | {_f(pt)} | {_f(bt)} | {_ratio(bt, pt)} | {target} |"
            )
    lines += [
        "",
        "### Sanity and memory (peak RSS above the call's starting RSS, max over the calls above)",
        "",
        "| d | n / m | model | peak extra MB | held-out pair acc. (4000) | fitted outputscale | fit warnings |",
        "|---|---|---|---|---|---|---|",
    ]
    for d, n, p, b in rows:
        for name, r in (("prefopt", p), ("PairwiseGP", b)):
            if r is None:
                continue
            fitted = "" if r.fitted else " (unfitted)"
            lines.append(
                f"| {d} | {n} / {n // 2} | {name}{fitted} | {r.mem:.0f} | {r.accuracy:.3f} | "
                f"{r.outputscale:.3g} | {r.warnings}{' ' + '; '.join(r.notes) if r.notes else ''} |"
            )
    if batches:
        lines += [
            "",
            "### Independent models: one batch vs one by one (construct + fit)",
            "",
            "| d | n / m | models | prefopt batch s | prefopt one-by-one s | one-by-one / batch | "
            "PairwiseGP one-by-one s | PairwiseGP / prefopt batch | prefopt batch peak extra MB | "
            "median rel. diff. outputscale batch vs loop |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for d, r in batches:
            if r.botorch_k:
                bt = r.botorch_each * r.num_models
                bcell = f"{_f(bt)} (extrapolated: {r.botorch_k} fits measured, {_f(r.botorch_each)} s each, x{r.num_models})"
            else:
                bt, bcell = math.nan, "—"
            lines.append(
                f"| {d} | {r.n} / {r.n // 2} | {r.num_models} | {_f(r.batch)} | {_f(r.loop)} | "
                f"{_ratio(r.loop, r.batch)} | {bcell} | {_ratio(bt, r.batch)} | {r.batch_mem:.0f} | "
                f"{r.os_rel_diff:.2g} |"
            )
    if pairs:
        lines += [
            "",
            "### Paired: the two models' calls timed alternately, same machine state",
            "",
            "| d | n / m | measurement | rounds | prefopt s (min) | PairwiseGP s (min) | ratio of minima | median ratio per round | target |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for q in pairs:
            key = "fit" if q.what.startswith("fit") else "posterior"
            target = TARGETS.get((key, q.n), "no slower (≥ 1x)")
            lines.append(
                f"| {q.d} | {q.n} / {q.n // 2} | {q.what} | {q.rounds} | {_f(q.ours)} | {_f(q.theirs)} | "
                f"{_ratio(q.theirs, q.ours)} | {q.median_ratio:.1f}x | {target} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=[100, 400, 2000],
        help="numbers of points n (m = n/2)",
    )
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 6], choices=[2, 6])
    ap.add_argument(
        "--kernel",
        choices=["prefopt", "botorch"],
        default="prefopt",
        help="the kernel and priors both models share (see shared_kernel)",
    )
    ap.add_argument(
        "--likelihood",
        choices=["pairwise", "exact"],
        default="pairwise",
        help="PreferenceGP's link: the default (PairwiseGP's clamped probit) or the exact probit",
    )
    ap.add_argument("--skip-botorch-above", type=int, default=None, help="no PairwiseGP for n > N")
    ap.add_argument(
        "--skip-botorch-fit-above",
        type=int,
        default=None,
        help="PairwiseGP for n > N without fit_gpytorch_mll (posterior/EUBO at default hypers)",
    )
    ap.add_argument("--batch-models", type=int, default=100, help="0 = skip the batch benchmark")
    ap.add_argument("--batch-points", type=int, default=100)
    ap.add_argument(
        "--botorch-batch-k",
        type=int,
        default=3,
        help="PairwiseGP one-by-one fits to time",
    )
    ap.add_argument(
        "--repeats", type=int, default=TIMING.repeats, help="timed runs per call (minimum taken)"
    )
    ap.add_argument(
        "--repeat-budget",
        type=float,
        default=TIMING.repeat_budget,
        help="stop repeating a call once its runs total this many seconds",
    )
    ap.add_argument(
        "--paired-fit-budget",
        type=float,
        default=60.0,
        help="seconds for the alternating fits of one size (0: no paired timings)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=str, default=None, help="write the markdown table here")
    args = ap.parse_args(argv)
    global KERNEL, LIKELIHOOD
    KERNEL = args.kernel
    LIKELIHOOD = args.likelihood
    TIMING.repeats = max(1, args.repeats)
    TIMING.repeat_budget = args.repeat_budget

    header = (
        f"prefopt PreferenceGP vs BoTorch PairwiseGP — python {platform.python_version()}, "
        f"torch {torch.__version__}, gpytorch {gpytorch.__version__}, botorch {botorch.__version__}, "
        f"threads {torch.get_num_threads()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, "
        f"seed {args.seed}, likelihood {args.likelihood}, {platform.processor() or platform.machine()}"
    )
    print(header, flush=True)
    rows: list[tuple[int, int, Result, Result | None]] = []
    pairs: list[Paired] = []
    for d in args.dims:
        for n in args.sizes:
            gen = torch.Generator().manual_seed(args.seed + 1000 * d + n)
            X, comps = make_data(n, d, generator=gen)
            Xtest = torch.rand(NUM_TEST_POINTS, d, dtype=DTYPE, generator=gen)
            Xeubo = torch.rand(NUM_EUBO_PAIRS, 2, d, dtype=DTYPE, generator=gen)
            Xwarm = torch.rand(NUM_EUBO_PAIRS, 2, d, dtype=DTYPE, generator=gen)
            kernel = shared_kernel(d)
            common = dict(Xtest=Xtest, Xeubo=Xeubo, Xwarm=Xwarm, seed=args.seed)
            p = run_model(build_prefopt, X, comps, kernel, do_fit=True, **common)
            print(f"d={d} n={n} prefopt: {p}", flush=True)
            b = None
            if args.skip_botorch_above is None or n <= args.skip_botorch_above:
                do_fit = args.skip_botorch_fit_above is None or n <= args.skip_botorch_fit_above
                b = run_model(build_botorch, X, comps, kernel, do_fit=do_fit, **common)
                print(f"d={d} n={n} PairwiseGP: {b}", flush=True)
                if args.paired_fit_budget > 0 and b.fitted:
                    for q in paired_targets(
                        d, n, X, comps, kernel, p, b, Xtest, args.paired_fit_budget
                    ):
                        print(f"d={d} n={n} paired: {q}", flush=True)
                        pairs.append(q)
            p.model = None  # (PairwiseGP at 2000 points holds about 2 GB)
            if b is not None:
                b.model = None
            rows.append((d, n, p, b))
    batches = []
    if args.batch_models > 0:
        for d in args.dims:
            r = run_batch(
                d,
                args.batch_points,
                args.batch_models,
                args.botorch_batch_k,
                args.seed + d,
            )
            print(f"d={d} batch: {r}", flush=True)
            batches.append((d, r))
    table = header + "\n\n" + report(rows, batches, pairs)
    print("\n" + table, flush=True)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(table + "\n")


if __name__ == "__main__":
    main()
