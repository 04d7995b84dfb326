r"""The GP demo behind ``prefopt demo-gp``: a PreferenceGP fitted to preferences on Branin."""

from __future__ import annotations

from pathlib import Path

import torch

from prefopt.models import (
    LaplaceMarginalLogLikelihood,
    PreferenceGP,
    ProbitLikelihood,
    prefopt_kernel,
)

__all__ = ["run_gp_demo"]


def _branin_utility(X: torch.Tensor) -> torch.Tensor:
    """Negated, rescaled Branin on [0, 1]^2 (maximum about 0.008 at three points)."""
    x1, x2 = 15 * X[..., 0] - 5, 15 * X[..., 1]
    b = (x2 - 5.1 / (4 * torch.pi**2) * x1**2 + 5 / torch.pi * x1 - 6) ** 2
    b = b + 10 * (1 - 1 / (8 * torch.pi)) * torch.cos(x1) + 10
    return -b / 50


def _lengthscales(model: PreferenceGP) -> list[float]:
    return model.covar_module.base_kernel.lengthscale.detach().reshape(-1).tolist()


def run_gp_demo(out: Path, *, seed: int = 0, num_points: int = 200) -> str:
    """Fit a PreferenceGP to noisy preferences on Branin, plot mean and sd, report the argmax."""
    from botorch.fit import fit_gpytorch_mll
    from matplotlib.figure import Figure

    g = torch.Generator().manual_seed(seed)
    X = torch.rand(num_points, 2, generator=g, dtype=torch.float64)
    noisy = _branin_utility(X) + 0.1 * torch.randn(num_points, generator=g, dtype=torch.float64)
    pairs = torch.randperm(num_points, generator=g).view(-1, 2)
    comps = torch.where(
        (noisy[pairs[:, 0]] > noisy[pairs[:, 1]]).unsqueeze(-1), pairs, pairs.flip(-1)
    )
    # prefopt's recommended option: its kernel with the exact probit link
    model = PreferenceGP(X, comps, ProbitLikelihood(), covar_module=prefopt_kernel(2), nugget=1e-6)
    fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model))
    axis = torch.linspace(0, 1, 60, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        post = model.posterior(grid)
        mean, sd = post.mean.squeeze(-1), post.variance.squeeze(-1).sqrt()
    truth = _branin_utility(grid)
    best, true_best = grid[mean.argmax()], grid[truth.argmax()]
    out.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(12, 3.6))
    for k, (vals, title) in enumerate(
        [(truth, "true utility"), (mean, "posterior mean"), (sd, "posterior sd")]
    ):
        ax = fig.add_subplot(1, 3, k + 1)
        im = ax.imshow(vals.view(60, 60).T.numpy(), origin="lower", extent=(0, 1, 0, 1))
        ax.set_title(title)
        fig.colorbar(im, ax=ax)
    fig.axes[1].plot(*best.tolist(), "r*", ms=12, label="posterior argmax")
    fig.axes[0].plot(*true_best.tolist(), "w*", ms=12, label="true argmax")
    fig.tight_layout()
    fig.savefig(out / "posterior.png", dpi=110)
    summary = (
        f"PreferenceGP on {num_points // 2} noisy Branin preferences\n"
        f"  fitted lengthscales {_lengthscales(model)}, "
        f"outputscale {float(model.covar_module.outputscale.detach()):.3g}\n"
        f"  posterior argmax {best.tolist()} (true utility {float(_branin_utility(best)):.4f})\n"
        f"  true argmax      {true_best.tolist()} (true utility {float(truth.max()):.4f})\n"
        f"  plot: {out / 'posterior.png'}"
    )
    (out / "summary.txt").write_text(summary + "\n")
    return summary
