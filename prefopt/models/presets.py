r"""The reference hyperparameters of CoSpar, LineCoSpar and DPS as fixed presets.

Values are those hard-coded in the reference code (``docs/algorithms.md`` §1.4 and
§5.3). A GP preset fixes the prior
:math:`\Sigma[i, j] = \sigma_f^2 \exp(-\tfrac12 \|(x_i - x_j)/l\|^2) + \sigma_n^2 \delta_{ij}`
and the likelihood (link and noise :math:`c`); nothing is fitted.

Example:
    >>> model = COSPAR_2D.make_model(X, comparisons)   # probit, c = 0.01
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from torch import Tensor

from prefopt.models.kernels import KroneckerDeltaKernel
from prefopt.models.likelihoods import (
    ComparisonLikelihood,
    LogisticLikelihood,
    ProbitLikelihood,
)
from prefopt.models.preference_gp import PreferenceGP

__all__ = [
    "COSPAR_2D",
    "COSPAR_COMPASS_GAIT",
    "DPS_BLR",
    "DPS_GPR",
    "DPS_GP_PREFERENCE",
    "DPS_LOGISTIC",
    "LINECOSPAR",
    "LINECOSPAR_EXOSKELETON",
    "PRESETS",
    "GPPreset",
    "LinearPreset",
]


@dataclass(frozen=True)
class GPPreset:
    r"""Fixed hyperparameters of a preference GP.

    Attributes:
        name: Identifier.
        outputscale: :math:`\sigma_f^2`.
        lengthscale: :math:`l` (one value for all dimensions).
        nugget: :math:`\sigma_n^2`.
        noise: Preference noise :math:`c`.
        link: ``"probit"`` (:math:`\Phi(\Delta / (\sqrt 2 c))`) or ``"logistic"``
            (:math:`\sigma(\Delta / c)`).
        coactive_noise: Noise of coactive suggestions (default ``noise``; the
            reference code uses the same).
        source: Where the values come from.
    """

    name: str
    outputscale: float
    lengthscale: float
    nugget: float
    noise: float
    link: str
    coactive_noise: float | None = None
    source: str = ""

    def likelihood(self) -> ComparisonLikelihood:
        """The preset's comparison likelihood."""
        if self.link == "probit":
            return ProbitLikelihood(self.noise, self.coactive_noise, sqrt2=True)
        return LogisticLikelihood(self.noise, self.coactive_noise)

    def covar_module(self, dim: int, batch_shape: torch.Size = torch.Size()) -> ScaleKernel:
        """A ``ScaleKernel(RBFKernel)`` with the preset values, frozen (no gradients).

        Lengthscale 0 means a Kronecker delta (``ScaleKernel(KroneckerDeltaKernel)``).
        The values are set in float64 (GPyTorch's setters would round a Python
        float through float32).
        """
        f64 = torch.float64
        base = (
            KroneckerDeltaKernel() if self.lengthscale == 0 else RBFKernel(batch_shape=batch_shape)
        )
        kernel = ScaleKernel(base, batch_shape=batch_shape).to(f64)
        if self.lengthscale != 0:
            kernel.base_kernel.lengthscale = torch.tensor(self.lengthscale, dtype=f64)
        kernel.outputscale = torch.tensor(self.outputscale, dtype=f64)
        for p in kernel.parameters():
            p.requires_grad_(False)
        return kernel

    def make_model(self, datapoints: Tensor, comparisons: Tensor, **kwargs: Any) -> PreferenceGP:
        """A :class:`PreferenceGP` with this preset (extra kwargs go to the model)."""
        kwargs.setdefault("likelihood", self.likelihood())
        kwargs.setdefault("covar_module", self.covar_module(datapoints.shape[-1]))
        kwargs.setdefault("nugget", self.nugget)
        # only exactly equal points are one item (which changes nothing, the prior
        # being singular there): the reference codes merge no near-duplicates
        kwargs.setdefault("consolidate_atol", 0.0)
        return PreferenceGP(datapoints, comparisons, **kwargs).eval()


@dataclass(frozen=True)
class LinearPreset:
    """Fixed hyperparameters of a DPS credit-assignment model (``docs/algorithms.md`` §5.3)."""

    name: str
    params: dict[str, float] = field(default_factory=dict)
    source: str = ""


COSPAR_2D = GPPreset(
    "cospar-2d",
    1e-4,
    0.15,
    1e-5,
    0.01,
    "probit",
    source="CoSpar 2-D synthetic functions, 30x30 grid of [0,1]^2",
)
COSPAR_COMPASS_GAIT = GPPreset(
    "cospar-compass-gait",
    1e-4,
    0.025,
    1e-8,
    0.01,
    "probit",
    source="CoSpar compass-gait simulation, step length in metres",
)
LINECOSPAR = GPPreset(
    "linecospar",
    1e-4,
    0.15,
    1e-5,
    0.005,
    "logistic",
    source="LineCoSpar synthetic (Hartmann 3/6) on [0,1]^d",
)
LINECOSPAR_EXOSKELETON = GPPreset(
    "linecospar-exoskeleton",
    1e-4,
    0.15,
    1e-5,
    0.005,
    "logistic",
    source="deployed LineCoSpar, here on gait parameters normalized to [0,1]^6",
)
DPS_GP_PREFERENCE = GPPreset(
    "dps-gp-preference",
    1.0,
    0.0,
    1e-3,
    2.0,
    "logistic",
    source="DPS GP-preference credit assignment (lengthscale 0 = Kronecker delta)",
)
DPS_BLR = LinearPreset(
    "dps-blr",
    {"noise_std": 0.5, "prior_precision": 0.1},
    source="DPS Bayesian linear regression",
)
DPS_LOGISTIC = LinearPreset(
    "dps-logistic", {"prior_cov": 1.0}, source="DPS Bayesian logistic regression"
)
DPS_GPR = LinearPreset(
    "dps-gpr",
    {"kernel_variance": 0.1, "kernel_noise": 1e-3, "noise_var": 1e-5},
    source="DPS GP regression credit assignment",
)

PRESETS: dict[str, GPPreset | LinearPreset] = {
    p.name: p
    for p in (
        COSPAR_2D,
        COSPAR_COMPASS_GAIT,
        LINECOSPAR,
        LINECOSPAR_EXOSKELETON,
        DPS_GP_PREFERENCE,
        DPS_BLR,
        DPS_LOGISTIC,
        DPS_GPR,
    )
}
