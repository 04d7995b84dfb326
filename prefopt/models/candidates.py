r"""The candidate-set cache: what a loop keeps between the models of its iterations.

A loop on a fixed candidate set (CoSpar's grid) with fixed hyperparameters
rebuilds its model every iteration from data that only grow. Much of each model
is the same as the last one's and is kept in one :class:`CandidateCache`,
handed to :class:`~prefopt.models.preference_gp.PreferenceGP` as
``candidates=``:

- ``prior``: a :class:`CandidatePrior`, the prior covariance :math:`K` of the
  kernel on the candidates and its Cholesky factor (computed once), from which
  the model reads prior covariances and the samplers draw prior paths;
- ``index``: the row of every datapoint in the candidate set;
- ``gram``: :math:`\tilde A K \tilde A^\top` for the current comparisons,
  updated row by row as answers arrive;
- ``rows``: :math:`\tilde A K(X, X_c)`, the candidate-covariance rows of the
  comparisons (posterior means and samples on the candidates from them);
- ``warm_state``: the previous model's Laplace state, whose factor the next
  Newton solve borders with the new rows.

Every field is optional: a box loop (no fixed candidates) keeps only the warm
state. The model checks what it is given against its own data and
hyperparameters, and stops using the cached kernel values (with a warning) once
its hyperparameters change.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from prefopt.data import equal_points
from prefopt.exceptions import InputDataError

__all__ = ["CandidateCache", "CandidatePrior", "locate", "psd_cholesky", "transformed"]


def transformed(model: Any, X: Tensor) -> Tensor:
    """``X`` through the model's input transform (if any), as the model sees it (`... x d`)."""
    tf = getattr(model, "input_transform", None)
    return X if tf is None else tf.preprocess_transform(X)


def hyperparameter_key(model: Any) -> tuple:
    """The kernel's and input transform's values (and the nugget), to detect any change."""
    values = [p.detach().cpu() for p in model.covar_module.parameters()]
    tf = getattr(model, "input_transform", None)
    if tf is not None:
        values += [b.detach().cpu() for b in tf.buffers()]
    return tuple(tuple(v.reshape(-1).tolist()) for v in values) + (model.nugget,)


def psd_cholesky(K: Tensor) -> Tensor:
    """Lower Cholesky factor of a PSD `batch x N x N` matrix, with the least jitter that works.

    Raises:
        InputDataError: On NaN or infinite entries (e.g. a NaN lengthscale), or if
            even a jitter of 1e-3 of the largest variance fails.
    """
    if not bool(torch.isfinite(K).all()):  # (NaN jitter would never stop growing)
        raise InputDataError(
            "prior covariance on the candidates has NaN or inf entries: check the kernel's "
            "hyperparameters"
        )
    L, info = torch.linalg.cholesky_ex(K)
    jitter = 1e-12 * K.diagonal(dim1=-2, dim2=-1).mean().clamp_min(1e-300).item()
    eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
    while bool((info > 0).any()):
        if jitter > 1e-3 * K.diagonal(dim1=-2, dim2=-1).abs().max().item():
            raise InputDataError("prior covariance on the candidates is not positive definite")
        L, info = torch.linalg.cholesky_ex(K + jitter * eye)
        jitter *= 10.0
    return L


def locate(datapoints: Tensor, candidates: Tensor) -> Tensor:
    """Index of each datapoint in ``candidates`` (-1 if absent): `batch x n`."""
    eq = equal_points(datapoints, candidates)  # batch x n x N
    found = eq.any(-1)
    idx = eq.to(torch.int8).argmax(-1)
    return torch.where(found, idx, torch.full_like(idx, -1))


@dataclass
class CandidatePrior:
    r"""A cached prior factor on a fixed candidate set.

    Attributes:
        candidates: `N x d` (untransformed) candidate points.
        covariance: `batch x N x N` prior covariance of the model's kernel there.
        root: `batch x N x N` lower Cholesky factor of ``covariance``.
        key: The model hyperparameter key the factor was computed for.
    """

    candidates: Tensor
    covariance: Tensor
    root: Tensor
    key: tuple

    @classmethod
    def compute(cls, model: Any, candidates: Tensor) -> CandidatePrior:
        """Factor the prior of ``model`` (a ``PreferenceGP``) on ``candidates`` (`N x d`)."""
        with torch.no_grad():
            Xc = transformed(model, candidates)
            K = model.prior_covariance(Xc, Xc)  # batch x N x N
            root = psd_cholesky(K)
        return cls(candidates, K, root, hyperparameter_key(model))

    def matches(self, model: Any, candidates: Tensor) -> bool:
        """Whether this factor is valid for ``model`` on ``candidates``."""
        return (
            self.candidates.shape == candidates.shape
            and (self.candidates is candidates or torch.equal(self.candidates, candidates))
            and self.matches_hyperparameters(model)
        )

    def matches_hyperparameters(self, model: Any) -> bool:
        """Whether this factor was computed with ``model``'s kernel values."""
        return self.key == hyperparameter_key(model)


@dataclass
class CandidateCache:
    r"""What a loop keeps between consecutive models (see the module docstring).

    Attributes:
        prior: The prior factor on the fixed candidate set, or None.
        index: `batch x n` rows of the datapoints in ``prior.candidates`` (located
            by exact match when None).
        gram: `batch x m x m` :math:`\tilde A K \tilde A^\top` for exactly the
            model's comparisons, kinds and (fixed) hyperparameters; rows of
            weight 0 may be stale. Used whenever gradients are off.
        rows: `batch x m x N` :math:`\tilde A K(X, X_c)` on the candidates
            (needs ``prior``).
        warm_state: The Laplace state of a model of the leading comparisons of
            the new model under the same hyperparameters (e.g. the previous
            iteration's); with a ``warm_start`` its factor, bordered with the
            new rows, drives cheap chord steps. Only the work differs.
    """

    prior: CandidatePrior | None = None
    index: Tensor | None = None
    gram: Tensor | None = None
    rows: Tensor | None = None
    warm_state: Any = None

    @classmethod
    def for_candidates(cls, model: Any, candidates: Tensor) -> CandidateCache:
        """A cache with the prior of ``model``'s kernel on ``candidates`` (`N x d`)."""
        return cls(prior=CandidatePrior.compute(model, candidates))
