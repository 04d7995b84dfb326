r"""PairwiseGP's default kernel against ``prefopt_kernel``: held-out accuracy and fit health.

Run by hand:
``OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python benchmarks/bench_kernel_choice.py``
(``--seeds 5 --sizes 60 200`` by default).

Both models are ``PreferenceGP`` (the same Laplace solver and the same probit link,
BoTorch's :math:`\Phi((f_w - f_l) / \sqrt 2)`, evaluated exactly: ``ProbitLikelihood()``,
not the default's clamp, so that only the kernels differ), fitted with
``fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model.likelihood, model))``;
only the kernel's priors, constraints and initial values differ:

- ``default``: ``PairwiseGP``'s (SmoothedBox(0.01, 100) outputscale prior on
  ``[0.005, 200]``, Gamma(2.4, 2.7) lengthscale, outputscale 1 at the start);
- ``prefopt``: :func:`prefopt.models.prefopt_kernel` (Gamma(2, 0.2) outputscale
  prior on the log scale, outputscale 4 and lengthscale 0.5 at the start).

Problems: ``n`` points uniform in the unit cube, ``n / 2`` disjoint pairs labelled
by the utility plus Gaussian noise of standard deviation ``sigma`` per item, the
utility being Branin (``d = 2``, rescaled to the unit square, divided by 50, negated)
or negated Hartmann-6 (``d = 6``); ``sigma = 0.1`` (noisy) or ``0.01`` (nearly
noise-free, where the exact evidence keeps growing with the outputscale). Printed per
problem and kernel, over the seeds: held-out accuracy (fraction of 4,000 random test
pairs ordered as the noise-free utility orders them, by the posterior mean), the
mean held-out log predictive probability of those orderings
(:math:`\log\Phi(\Delta\mu / \sqrt{2 + \mathrm{Var}\,\Delta f})`), the fitted
outputscale (median), fit time, and the share of fits that warned or failed.
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch
from botorch.fit import fit_gpytorch_mll
from botorch.test_functions.synthetic import Branin, Hartmann

from prefopt.models import (
    LaplaceMarginalLogLikelihood,
    PreferenceGP,
    ProbitLikelihood,
    prefopt_kernel,
)

DT = torch.float64


def utility(name: str, X: torch.Tensor) -> torch.Tensor:
    """Noise-free utility (`n`) of points in the unit cube (`n x d`)."""
    if name == "branin":
        scaled = torch.stack([15 * X[:, 0] - 5, 15 * X[:, 1]], -1)
        return -Branin().to(DT)(scaled) / 50
    return -Hartmann(dim=6).to(DT)(X)


def problem(name: str, n: int, sigma: float, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    d = 2 if name == "branin" else 6
    X = torch.rand(n, d, generator=g, dtype=DT)
    noisy = utility(name, X) + sigma * torch.randn(n, generator=g, dtype=DT)
    pairs = torch.randperm(n, generator=g)[: 2 * (n // 2)].view(-1, 2)  # disjoint pairs
    better = noisy[pairs[:, 0]] > noisy[pairs[:, 1]]
    comps = torch.where(better.unsqueeze(-1), pairs, pairs.flip(-1))
    Xt = torch.rand(8000, d, generator=g, dtype=DT)
    return X, comps, Xt


def evaluate(model: PreferenceGP, name: str, Xt: torch.Tensor) -> tuple[float, float]:
    """Held-out accuracy and mean log predictive probability on 4,000 test pairs."""
    truth = utility(name, Xt)
    a, b = Xt[0::2], Xt[1::2]
    with torch.no_grad():
        post = model.posterior(torch.stack([a, b], -2))  # 4000 x 2 x 1
        mean = post.mean.squeeze(-1)  # 4000 x 2
        cov = post.covariance_matrix  # 4000 x 2 x 2
    delta = mean[:, 0] - mean[:, 1]
    var = cov[:, 0, 0] + cov[:, 1, 1] - 2 * cov[:, 0, 1]
    sign = torch.where(truth[0::2] > truth[1::2], 1.0, -1.0).to(DT)
    accuracy = ((delta * sign) > 0).double().mean().item()
    logp = torch.special.log_ndtr(sign * delta / torch.sqrt(2.0 + var.clamp_min(0))).mean()
    return accuracy, logp.item()


def fit(model: PreferenceGP) -> tuple[float, bool]:
    """Fit time and whether the fit warned or raised."""
    start = time.perf_counter()
    trouble = False
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model.likelihood, model))
        except Exception:  # a failed fit keeps the model's last values; count it
            trouble = True
    trouble = trouble or any("Optimization" in w.category.__name__ for w in caught)
    return time.perf_counter() - start, trouble


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[60, 200])
    args = parser.parse_args()
    torch.set_num_threads(1)
    header = (
        f"{'problem':<22} {'kernel':<8} {'accuracy':>9} {'log pred':>9} "
        f"{'outputscale':>11} {'fit s':>6} {'troubled':>8}"
    )
    print(header)
    print("-" * len(header))
    for name in ("branin", "hartmann6"):
        for sigma in (0.1, 0.01):
            for n in args.sizes:
                rows: dict[str, list[tuple[float, ...]]] = {"default": [], "prefopt": []}
                for seed in range(args.seeds):
                    X, comps, Xt = problem(name, n, sigma, seed)
                    for kernel in rows:
                        covar = None if kernel == "default" else prefopt_kernel(X.shape[-1])
                        model = PreferenceGP(X, comps, ProbitLikelihood(), covar_module=covar)
                        seconds, trouble = fit(model)
                        acc, logp = evaluate(model.eval(), name, Xt)
                        scale = float(model.covar_module.outputscale.detach())
                        rows[kernel].append((acc, logp, scale, seconds, float(trouble)))
                label = f"{name} s={sigma} n={n}"
                for kernel, values in rows.items():
                    t = torch.tensor(values, dtype=DT)
                    print(
                        f"{label:<22} {kernel:<8} {t[:, 0].mean():9.3f} {t[:, 1].mean():9.3f} "
                        f"{t[:, 2].median():11.2f} {t[:, 3].mean():6.2f} {t[:, 4].mean():8.0%}",
                        flush=True,
                    )


if __name__ == "__main__":
    main()
