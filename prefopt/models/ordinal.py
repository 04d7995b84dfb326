r"""Ties, graded preferences and ordinal labels: interval likelihoods on the latent utility.

Every answer observes a noisy latent value falling in an interval. For a pair
row with :math:`d = f_i - f_j` and scale :math:`s` (:math:`\sqrt 2 c` for the
probit link, :math:`c` for the logistic one), :math:`z = d / s` and

- strict ``i ≻ j``: :math:`P = G(z - t_1)`;
- tie: :math:`P = G(z + t_1) - G(z - t_1)` (symmetric in :math:`i, j`);
- graded "a little better": :math:`G(z - t_1) - G(z - t_2)`, "a lot better":
  :math:`G(z - t_2)`,

with :math:`t_k = \tau_k / s` (the band :math:`\tau_1 \ge 0` and the cut
:math:`\tau_2 > \tau_1`, in latent units). :math:`G = \Phi` is the ordered probit
(:math:`P(\text{tie}) = \Phi((\tau - d)/s) - \Phi((-\tau - d)/s)`); :math:`G =
\sigma` is Rao-Kupper (:math:`P(\text{tie}) = 1 - \sigma(z - \eta) - \sigma(-z -
\eta)`). With :math:`\tau_1 = 0` the strict rows are exactly today's
:class:`~prefopt.models.likelihoods.ProbitLikelihood` /
:class:`~prefopt.models.likelihoods.LogisticLikelihood` rows and tie rows carry
no information (they are dropped, as a strict model drops them).

An ordinal label :math:`k` of item :math:`i` (row :math:`a = e_i`, :math:`z = f_i`)
has :math:`P = G((b_{k+1} - z)/c_o) - G((b_k - z)/c_o)` with ordered thresholds
:math:`-\infty = b_0 < b_1 < \dots < b_{K-1} < b_K = \infty` and its own noise
:math:`c_o`.

All of these are :math:`P(z) = \int_l^u \rho\, g(\rho (y - z))\,dy`, a log-concave
density :math:`g` integrated over an interval, hence log-concave in :math:`z`
(Prékopa) and in :math:`f`: the Laplace mode stays unique and Newton with a line
search converges. Everything is evaluated in log space: ``log G(a) +
log1mexp(log G(b) - log G(a))`` on the side of the interval where both tails are
small, so no probability is formed by subtracting two numbers near 1.

.. [Agresti2010] A. Agresti. Analysis of Ordinal Categorical Data, ch. 3 and 9.
   Wiley, 2010.
.. [RaoKupper1967] P. V. Rao and L. L. Kupper. Ties in paired-comparison
   experiments: a generalization of the Bradley-Terry model. JASA 62, 1967.
"""

from __future__ import annotations

import math

import torch
from gpytorch.module import Module as GPyTorchModule
from gpytorch.priors import GammaPrior, NormalPrior
from torch import Tensor
from torch.nn import Parameter

from prefopt.data import AnswerType
from prefopt.exceptions import InputDataError
from prefopt.models.intervals import RowLink
from prefopt.models.likelihoods import (
    ComparisonLikelihood,
    LogisticLikelihood,
    ProbitLikelihood,
)

__all__ = ["AnswerLikelihood"]

# a fitted band, gap, threshold step or label noise stays within this factor of
# its initial value (on the log scale, e^8 ~ 3000): an optimizer's trial step to a
# noise of 1e-50 would make B = I + S M S too ill-conditioned to factor
_LOG_RANGE = 8.0


def _bounded_exp(raw: Tensor, center: Tensor) -> Tensor:
    """``exp(raw)`` with ``raw`` clamped to ``center ± _LOG_RANGE``."""
    return torch.minimum(torch.maximum(raw, center - _LOG_RANGE), center + _LOG_RANGE).exp()


class AnswerLikelihood(ComparisonLikelihood, GPyTorchModule):
    r"""Strict, tie, graded and label answers with fitted bands, cuts and thresholds.

    The band :math:`\tau_1`, the grade cut :math:`\tau_2 = \tau_1 + \delta`, the
    label thresholds :math:`b_1 < \dots < b_{K-1}` (:math:`b_{k+1} = b_k +
    \delta_k`) and the label noise :math:`c_o` are hyperparameters on the log
    scale of their positive parts (so they stay ordered), with Gamma priors whose
    mode is the initial value (a normal prior on :math:`b_1`), each kept within a
    factor :math:`e^8` of that value: fitted by
    ``fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model))``, or fixed by
    :meth:`fix` (a preset). The pair noise :math:`c` per kind is a fixed buffer,
    as in :class:`~prefopt.models.likelihoods.ComparisonLikelihood`.
    """

    band_center: Tensor
    gap_center: Tensor
    steps_center: Tensor
    label_noise_center: Tensor

    def __init__(
        self,
        link: str = "probit",
        noise: float = 1.0,
        coactive_noise: float | None = None,
        *,
        band: float = 0.0,
        grade_gap: float | None = None,
        thresholds: list[float] | tuple[float, ...] | Tensor | None = None,
        label_noise: float = 1.0,
        sqrt2: bool = True,
    ) -> None:
        r"""Create the likelihood.

        Args:
            link: ``"probit"`` (ordered probit) or ``"logistic"`` (Rao-Kupper).
            noise: Pair noise :math:`c > 0` of answered preferences.
            coactive_noise: Pair noise of coactive suggestions (default ``noise``).
            band: Indifference band :math:`\tau_1 \ge 0` in latent units (0: ties
                carry no information and are dropped; not fitted).
            grade_gap: :math:`\tau_2 - \tau_1 > 0` for graded answers (None: no
                graded rows allowed).
            thresholds: ``K - 1`` increasing label thresholds (None: no labels).
            label_noise: :math:`c_o > 0` of labels.
            sqrt2: Probit pair scale :math:`\sqrt 2 c` (as :class:`ProbitLikelihood`).

        Raises:
            InputDataError: On an unknown link, a negative or non-finite band,
                a non-positive gap or label noise, or thresholds that are not
                strictly increasing and finite.
        """
        if link not in ("probit", "logistic"):
            raise InputDataError(f"link must be 'probit' or 'logistic', got {link!r}")
        ComparisonLikelihood.__init__(self, noise, coactive_noise)
        self.base = (
            ProbitLikelihood(noise, coactive_noise, sqrt2=sqrt2)
            if link == "probit"
            else LogisticLikelihood(noise, coactive_noise)
        )
        self.name, self.scale_factor = self.base.name, self.base.scale_factor
        f64 = torch.float64
        if not (isinstance(band, int | float) and math.isfinite(band) and band >= 0):
            raise InputDataError(f"band must be a finite float >= 0, got {band!r}")
        self.has_band = band > 0
        if self.has_band:
            self.raw_band = Parameter(torch.tensor(math.log(band), dtype=f64))
            self.register_buffer("band_center", self.raw_band.detach().clone())
            GPyTorchModule.register_prior(
                self, "band_prior", GammaPrior(2.0, 1.0 / band), lambda m: m.band
            )
        self.has_grades = grade_gap is not None
        if grade_gap is not None:
            if not (math.isfinite(grade_gap) and grade_gap > 0):
                raise InputDataError(f"grade_gap must be a positive float, got {grade_gap!r}")
            if not self.has_band:
                raise InputDataError("graded answers need a band > 0 below their cut")
            self.raw_gap = Parameter(torch.tensor(math.log(grade_gap), dtype=f64))
            self.register_buffer("gap_center", self.raw_gap.detach().clone())
            GPyTorchModule.register_prior(
                self, "gap_prior", GammaPrior(2.0, 1.0 / grade_gap), lambda m: m.gap
            )
        self.num_levels = 0
        if thresholds is not None:
            b = torch.as_tensor(thresholds, dtype=f64).reshape(-1)
            if b.numel() < 1 or not bool(torch.isfinite(b).all()):
                raise InputDataError(
                    f"thresholds must be >= 1 finite values, got {b.tolist()} "
                    f"(shape {tuple(b.shape)})"
                )
            steps = b[1:] - b[:-1]
            if bool((steps <= 0).any()):
                raise InputDataError(f"thresholds must be strictly increasing, got {b.tolist()}")
            if not (math.isfinite(label_noise) and label_noise > 0):
                raise InputDataError(f"label_noise must be a positive float, got {label_noise!r}")
            self.num_levels = b.numel() + 1
            spread = float(b[-1] - b[0]) if b.numel() > 1 else 1.0
            self.raw_first = Parameter(b[:1].clone())
            self.raw_steps = Parameter(steps.log())
            self.raw_label_noise = Parameter(torch.tensor(math.log(label_noise), dtype=f64))
            self.register_buffer("steps_center", steps.log())
            self.register_buffer("label_noise_center", self.raw_label_noise.detach().clone())
            GPyTorchModule.register_prior(
                self, "first_prior", NormalPrior(float(b[0]), spread), lambda m: m.raw_first
            )
            if steps.numel():
                GPyTorchModule.register_prior(
                    self,
                    "steps_prior",
                    GammaPrior(2.0, 1.0 / steps),
                    lambda m: _bounded_exp(m.raw_steps, m.steps_center),
                )
            GPyTorchModule.register_prior(
                self,
                "label_noise_prior",
                GammaPrior(2.0, 1.0 / label_noise),
                lambda m: m.label_noise,
            )

    # ----------------------------------------------------------- hyperparameters
    @property
    def band(self) -> Tensor:
        r"""The indifference band :math:`\tau_1` (latent units)."""
        if not self.has_band:
            return torch.zeros((), dtype=self.noise.dtype, device=self.noise.device)
        return _bounded_exp(self.raw_band, self.band_center)

    @property
    def gap(self) -> Tensor:
        r""":math:`\tau_2 - \tau_1`."""
        if not self.has_grades:
            raise InputDataError("this likelihood has no graded answers (grade_gap=None)")
        return _bounded_exp(self.raw_gap, self.gap_center)

    @property
    def thresholds(self) -> Tensor:
        """`K - 1` increasing label thresholds."""
        if not self.num_levels:
            raise InputDataError("this likelihood has no labelling scale (thresholds=None)")
        steps = _bounded_exp(self.raw_steps, self.steps_center)
        return torch.cat([self.raw_first, self.raw_first + steps.cumsum(0)])

    @property
    def label_noise(self) -> Tensor:
        r"""The label noise :math:`c_o`."""
        if not self.num_levels:
            raise InputDataError("this likelihood has no labelling scale (thresholds=None)")
        return _bounded_exp(self.raw_label_noise, self.label_noise_center)

    def fix(self) -> AnswerLikelihood:
        """Freeze every hyperparameter (a preset: nothing is fitted); returns ``self``."""
        for p in self.parameters():
            p.requires_grad_(False)
        return self

    # --------------------------------------------------------------------- links
    def link_terms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The strict link (the rows of a plain preference)."""
        return self.base.link_terms(z)

    def curvature_terms(self, z: Tensor) -> tuple[Tensor, Tensor]:
        return self.base.curvature_terms(z)

    def row_scale(self, kinds: Tensor, answers: Tensor) -> Tensor:
        """`batch x m` scales of the observation rows: the pair scale, 1 on label rows."""
        s = self.scale(kinds)
        return torch.where(answers == AnswerType.LABEL, torch.ones_like(s), s)

    def bind(
        self, answers: Tensor, levels: Tensor, kinds: Tensor, band: Tensor | None = None
    ) -> RowLink:
        """The likelihood of rows with these answers, label levels and kinds.

        Args:
            answers: `batch x m` long :class:`~prefopt.data.AnswerType` values.
            levels: `batch x m` long label levels (read on label rows).
            kinds: `batch x m` long kinds (pair noise).
            band: `batch` positive bands, one per problem, in place of :attr:`band`
                (e.g. to compare the evidence of several bands in one batch).

        Raises:
            InputDataError: On graded rows without a grade cut, label rows without a
                scale, or a level outside ``[0, K)``.
        """
        graded = (answers == AnswerType.SLIGHT) | (answers == AnswerType.CLEAR)
        label = answers == AnswerType.LABEL
        if bool(graded.any()) and not self.has_grades:
            raise InputDataError("graded answers need a likelihood with a grade_gap")
        if bool(label.any()):
            if not self.num_levels:
                raise InputDataError("label rows need a likelihood with thresholds")
            lv = levels[label]
            if int(lv.min()) < 0 or int(lv.max()) >= self.num_levels:
                raise InputDataError(
                    f"label levels must lie in [0, {self.num_levels}), got "
                    f"[{int(lv.min())}, {int(lv.max())}]"
                )
        s = self.scale(kinds)
        dtype = s.dtype
        inf = torch.tensor(math.inf, dtype=dtype, device=s.device)
        if band is not None and not bool((band > 0).all()):
            raise InputDataError(f"bands must be positive, got min {float(band.min())}")
        tau = self.band if band is None else band.unsqueeze(-1)
        t1 = tau / s
        t2 = (tau + self.gap) / s if self.has_grades else inf.expand_as(s)
        lower = torch.where(answers == AnswerType.TIE, -t1, t1)
        lower = torch.where(answers == AnswerType.CLEAR, t2, lower)
        upper = torch.where(answers == AnswerType.TIE, t1, inf)
        upper = torch.where(answers == AnswerType.SLIGHT, t2, upper)
        rho = torch.ones_like(s)
        if self.num_levels:
            ext = torch.cat([-inf.reshape(1), self.thresholds.to(s), inf.reshape(1)])
            k = torch.where(label, levels, 0).clamp(0, self.num_levels - 1)
            lower = torch.where(label, ext[k], lower)
            upper = torch.where(label, ext[k + 1], upper)
            rho = torch.where(label, 1.0 / self.label_noise.to(s), rho)
        tied = self.has_band or band is not None
        active = (answers != AnswerType.TIE) | torch.tensor(tied, device=s.device)
        return RowLink(self.base, lower, upper, rho, active)

    def extra_repr(self) -> str:
        parts = [f"link={self.name}", f"noise={self.noise.tolist()}"]
        if self.has_band:
            parts.append(f"band={float(self.band.detach()):.4g}")
        if self.has_grades:
            parts.append(f"gap={float(self.gap.detach()):.4g}")
        if self.num_levels:
            parts.append(f"thresholds={[round(v, 4) for v in self.thresholds.detach().tolist()]}")
        return ", ".join(parts)
