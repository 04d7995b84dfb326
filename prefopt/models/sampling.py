r"""Joint posterior samples on a discrete candidate set, fast when the set is fixed.

For the Laplace posterior of :class:`~prefopt.models.preference_gp.PreferenceGP`
a joint sample on candidates :math:`X_*` is drawn pathwise (Matheron's rule):
the Laplace posterior is the exact posterior of the Gaussian pseudo-observations
:math:`y = \tilde A f + \varepsilon`, :math:`\varepsilon \sim N(0, \Lambda^{-1})`, so

.. math::
    f_*^{\text{post}} = \mu_* + f_*^{\text{prior}}
    - C^\top \Lambda^{1/2} B^{-1} \bigl(\Lambda^{1/2} \tilde A f^{\text{prior}} + \xi\bigr),
    \qquad \xi \sim N(0, I_m),

with :math:`C = \tilde A K(X, X_*)`. The prior draw needs a factor of
:math:`K(X_*, X_*)`, which :class:`~prefopt.models.candidates.CandidatePrior`
computes once and reuses while the candidates and hyperparameters stay fixed
(CoSpar's grid): an iteration then costs one ``N x N`` by ``N x s`` product and
``m x m`` triangular solves instead of an ``N x N`` Cholesky. When some
datapoints are not candidates, they are appended to the prior draw.

For any other BoTorch model, :func:`joint_samples` draws
``posterior.rsample_from_base_samples`` with base samples from the caller's
generator (for the linear models these are weight draws).

.. [Wilson2020pathwise] J. Wilson et al. Efficiently sampling functions from
   Gaussian process posteriors. ICML 2020.
"""

from __future__ import annotations

import torch
from botorch.models.model import Model
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.models import laplace
from prefopt.models.candidates import CandidatePrior, locate, psd_cholesky, transformed
from prefopt.models.preference_gp import PreferenceGP
from prefopt.random import GeneratorLike, randn, randn_where

__all__ = ["CandidatePrior", "joint_samples", "locate"]


def _observations(model: PreferenceGP) -> laplace.PairObservations:
    """The model's comparisons as index pairs with their likelihood scales.

    A model with rows that are not all pairs (an ``AnswerGP``'s label rows) gives
    its own through ``observation_rows()``.
    """
    rows = getattr(model, "observation_rows", None)
    if callable(rows):
        return rows()
    scale = model.likelihood.scale(model.kinds).to(model.datapoints)
    return laplace.PairObservations(model.comparisons, scale)


def joint_samples(
    model: Model,
    candidates: Tensor,
    num_samples: int,
    *,
    generator: GeneratorLike = None,
    prior: CandidatePrior | None = None,
    candidate_mask: Tensor | None = None,
) -> Tensor:
    r"""Joint posterior samples of the utility on a candidate set.

    Args:
        model: A BoTorch model with one output (pathwise for :class:`PreferenceGP`).
        candidates: `N x d` candidates shared by the model's batch, or
            `batch_shape x N x d`.
        num_samples: Number of joint draws ``s``.
        generator: Source of the standard normals (default: torch's global RNG).
        prior: A :class:`CandidatePrior` for ``candidates`` to reuse (shared `N x d`
            candidates only); recomputed if it does not match.
        candidate_mask: `batch_shape x N` bool, False for padding candidates
            (batched candidates only). Padding consumes no random numbers, so a
            run's samples do not depend on how much padding batching adds.

    Returns:
        `num_samples x batch_shape x N` samples.
    """
    if num_samples < 1:
        raise InputDataError(f"num_samples must be >= 1, got {num_samples}")
    if isinstance(model, PreferenceGP):
        if candidate_mask is not None and candidates.dim() > 2:
            return _pathwise_masked(model, candidates, candidate_mask, num_samples, generator)
        return _pathwise(model, candidates, num_samples, generator, prior)
    with torch.no_grad():
        post = model.posterior(candidates)
        base_shape = post.base_sample_shape
        base = randn((num_samples, *base_shape), generator, run_dim=1, dtype=candidates.dtype)
        base = base.to(candidates.device)
        samples = post.rsample_from_base_samples(torch.Size([num_samples]), base)
    return samples.squeeze(-1)  # num_samples x batch_shape x N


def _pathwise_masked(
    model: PreferenceGP, candidates: Tensor, mask: Tensor, s: int, generator: GeneratorLike
) -> Tensor:
    """Pathwise samples with each run's valid candidates moved to the front."""
    batch = model.batch_shape
    mask = mask.expand(*batch, mask.shape[-1])
    order = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)  # batch x N
    d = candidates.shape[-1]
    cand = candidates.expand(*batch, *candidates.shape[-2:])
    sorted_cand = cand.gather(-2, order.unsqueeze(-1).expand(*order.shape, d))
    sorted_mask = mask.gather(-1, order)
    out = _pathwise(model, sorted_cand, s, generator, None, sorted_mask)  # s x batch x N
    return torch.empty_like(out).scatter_(-1, order.expand_as(out), out)


def _pathwise(
    model: PreferenceGP,
    candidates: Tensor,
    s: int,
    generator: GeneratorLike,
    prior: CandidatePrior | None,
    valid: Tensor | None = None,
) -> Tensor:
    dtype, device = model.datapoints.dtype, model.datapoints.device
    batch = model.batch_shape
    with torch.no_grad():
        state = model.laplace_state()
        obs = _observations(model)
        X = model.datapoints  # batch x n x d
        K_all: Tensor | None = None
        idx: Tensor | None
        if candidates.dim() == 2:
            attached = model.candidate_prior
            if prior is None and attached is not None and attached.candidates is candidates:
                prior = attached
            if prior is None or not prior.matches(model, candidates):
                prior = CandidatePrior.compute(model, candidates)
            cand_all, root, K_all = candidates, prior.root, prior.covariance
            if prior is attached and model.candidate_index is not None:
                idx = model.candidate_index
            else:
                idx = locate(X, candidates)  # batch x n
        else:  # batched candidates: factor their prior now
            cand_all, idx, root = candidates, locate(X, candidates), None
        assert idx is not None
        if bool((idx < 0).any()):  # some datapoints are not candidates: draw them too
            cand_all = torch.cat([cand_all.expand(*batch, *cand_all.shape[-2:]), X], dim=-2)
            idx, root, K_all = None, None, None
        N = candidates.shape[-2]
        if root is None:
            Xc = transformed(model, cand_all)
            K_all = model.prior_covariance(Xc, Xc)  # batch x N' x N'
            root = psd_cholesky(K_all)
        assert K_all is not None
        # independent prior draws for every sample and every batch member; with a
        # valid-first candidate order, padding gets z = 0 and no random numbers
        Np = root.shape[-1]
        if valid is not None:
            pad = torch.ones(*batch, Np - N, dtype=torch.bool, device=valid.device)
            z = randn_where(torch.cat([valid, pad], dim=-1), s, generator, dtype=dtype)
        else:
            z = randn((s, *batch, Np), generator, run_dim=1, dtype=dtype)
        z = z.to(device)
        if root.dim() == 2:
            f_prior = (z.reshape(-1, Np) @ root.transpose(-1, -2)).view(z.shape)  # s x batch x N'
        else:
            f_prior = (root @ z.unsqueeze(-1)).squeeze(-1)  # s x batch x N'
        # only answered comparisons (weight > 0) draw noise: padding rows are inert
        xi = randn_where(model.weights > 0, s, generator, dtype=dtype).to(device)
        if idx is None:  # datapoints are the last n rows of cand_all
            n = X.shape[-2]
            idx = torch.arange(N, N + n, device=device).expand(*batch, n)
        obs_c = obs.remap(idx)  # observations in the index space of cand_all
        Af = obs_c.apply(f_prior)  # s x batch x m
        rhs = state.sqrt_lam * Af + xi  # s x batch x m
        sol = laplace.chol_solve(rhs.unsqueeze(-1), state.chol).squeeze(-1)  # s x batch x m
        w = state.beta.unsqueeze(0) - state.sqrt_lam * sol  # s x batch x m
        if K_all.dim() == 2 and prior is not None and model.candidate_prior is prior:
            update = model.candidate_adjoint_times(w)  # s x batch x N (cached K rows)
        elif K_all.dim() == 2:  # shared prior: K rows of the comparisons, or one GEMM
            update = obs_c.adjoint_times(w, K_all, N)  # s x batch x N
        else:
            u = obs_c.adjoint(w, K_all.shape[-1])  # s x batch x N'
            update = (K_all[..., :N, :] @ u.unsqueeze(-1)).squeeze(-1)  # s x batch x N
        return f_prior[..., :N] + update
