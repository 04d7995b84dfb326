r"""The model chain of a session: the data and model after each active response.

:class:`ModelChain` keeps one link per active response: the comparisons,
weights and kinds so far, the visited actions (box), the buffer. The rows of
the pair Gram matrix :math:`\tilde A K \tilde A^\top` (and, on the grid, of
:math:`\tilde A K(X, X_{grid})`) are computed once, row by row, and kept in
growing buffers, so an answer adds one row.

The model of the first ``k`` responses is a pure function of them: every
``_CHECKPOINT`` responses it is fitted from scratch (a checkpoint), and in
between the Newton mode is warm-started from the last checkpoint's mode
(whose factor, bordered with the newer rows, drives cheap chord steps). So a
live session pays one warm-started fit per answer, an undo is a step back
along the chain, a session resumed in a new process needs two fits whatever
its length, and a replay from scratch reproduces every model bit for bit.

Memory stays bounded: models are fitted when asked for and kept only on the
tail and the link before it (an undo's target), with the prior covariance of
the visited actions (box); the modes of the newest checkpoints are kept, older
ones are refitted when an undo goes back that far.

What each response contributes (``w ≻ l`` rows; ``kinds`` per
:class:`~prefopt.data.ComparisonKind`):

- ``preference``: the winner of the pair over the loser;
- ``tie`` ("no preference"): the pair with weight 0, recorded, not yet
  modelled (there is no tie likelihood in :mod:`prefopt.models` yet);
- ``coactive``: the suggested action (the executed one with one parameter
  moved by a little or a lot of grid steps, or set to a value) over the
  executed action, with the coactive noise;
- ``continue``: no comparison, but the executed action becomes the buffer;
- ``skip`` and ``invalid``: nothing (they are not in the active list).

Actions are normalized to ``[0, 1]^d``; CoSpar's candidates are the config's
grid, LineCoSpar's the visited actions (the registry) plus a line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from prefopt.data import ComparisonKind
from prefopt.exceptions import InputDataError
from prefopt.models.candidates import CandidateCache, CandidatePrior
from prefopt.models.laplace import LaplaceState
from prefopt.models.likelihoods import LogisticLikelihood, ProbitLikelihood
from prefopt.models.preference_gp import PreferenceGP
from prefopt.session.config import SessionConfig
from prefopt.session.log import Response

__all__ = ["ModelChain", "coactive_target"]

_F64 = torch.float64
_MODELLED = ("preference", "tie", "coactive", "continue")


def coactive_target(
    config: SessionConfig, executed: list[float], answer: dict[str, Any]
) -> list[float]:
    """The normalized action a coactive answer suggests instead of ``executed``.

    Args:
        config: The session config.
        executed: `d` normalized executed action.
        answer: ``{"parameter", "direction": "more"|"less", "size": "little"|"lot"}``
            or ``{"parameter", "value": physical value}``.

    Returns:
        `d` normalized suggested action.

    Raises:
        InputDataError: On an unknown parameter, direction or size, a value
            outside the parameter's bounds, or a move past a bound.
    """
    name = answer.get("parameter")
    if not isinstance(name, str):
        raise InputDataError(f"a coactive answer needs 'parameter' (a name), got {name!r}")
    p = config.parameter(name)
    j = config.parameter_names.index(name)
    span = p.upper - p.lower
    out = list(executed)
    if "value" in answer:
        value = answer["value"]
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise InputDataError(f"coactive 'value' must be a finite number, got {value!r}")
        if not p.lower <= value <= p.upper:
            raise InputDataError(
                f"coactive value {value} of {name!r} is outside its bounds [{p.lower}, {p.upper}]"
            )
        out[j] = (float(value) - p.lower) / span
    else:
        direction, size = answer.get("direction"), answer.get("size", "little")
        if direction not in ("more", "less"):
            raise InputDataError(
                f"coactive 'direction' must be 'more' or 'less', got {direction!r}"
            )
        if size not in config.coactive_steps:
            raise InputDataError(f"coactive 'size' must be 'little' or 'lot', got {size!r}")
        sign = 1.0 if direction == "more" else -1.0
        step = p.step / span
        moved = executed[j] + sign * config.coactive_steps[size] * step
        top = (p.grid_size - 1) * step
        moved = min(max(moved, 0.0), top)
        if abs(moved - executed[j]) < 1e-12:
            bound = "upper" if sign > 0 else "lower"
            raise InputDataError(
                f"{name!r} is already at its {bound} bound "
                f"({p.upper if sign > 0 else p.lower} {p.unit}): cannot suggest {direction}"
            )
        out[j] = round(moved / step) * step
    return out


@dataclass
class _Link:
    """One step of the model chain: the data after a response, and its model."""

    event: int
    points: list[tuple[float, ...]]  # registry (box) or unused (grid)
    comps: list[tuple[int, int]]
    weights: list[float]
    kinds: list[int]
    buffer: list[tuple[float, ...]]
    model: PreferenceGP | None  # fitted when needed; kept on the tail and the link before it
    K: Tensor | None = None  # box, tail only: prior covariance of the registry (placeholder first)
    mean: Tensor | None = None  # box: posterior mean on the registry
    recommendation: tuple[Tensor, float, float] | None = None


#: Every ``_CHECKPOINT`` responses the model is fitted from scratch (a checkpoint);
#: the models between are warm-started from the last checkpoint's mode. The modes
#: of the newest ``_ANCHORS_KEPT`` checkpoints are kept (older ones are refitted).
_CHECKPOINT, _ANCHORS_KEPT = 10, 3


class ModelChain:
    """The model chain of one session config (kernel, likelihood, grid or box)."""

    def __init__(self, config: SessionConfig) -> None:
        """Prepare the kernel, likelihood, candidate grid (CoSpar) and box (LineCoSpar)."""
        self.config = config
        gp = config.gp_values()
        d = config.dim
        Lik = ProbitLikelihood if gp["link"] == "probit" else LogisticLikelihood
        kw: dict[str, Any] = {"sqrt2": True} if gp["link"] == "probit" else {}
        self.likelihood = Lik(gp["noise"], gp["coactive_noise"], **kw)
        from prefopt.models.presets import GPPreset

        self.preset = GPPreset(
            "session",
            gp["outputscale"],
            gp["lengthscale"],
            gp["nugget"],
            gp["noise"],
            gp["link"],
            gp["coactive_noise"],
        )
        self.kernel = self.preset.covar_module(d)
        self.nugget = float(gp["nugget"])
        self.steps = torch.tensor(
            [p.step / (p.upper - p.lower) for p in config.parameters], dtype=_F64
        )
        self.bounds = torch.stack([torch.zeros(d, dtype=_F64), torch.ones(d, dtype=_F64)])
        self.grid: Tensor | None = None
        self.prior: CandidatePrior | None = None
        self._probe = self._model(self._registry([]), [], [], [], None)
        if config.strategy == "cospar":
            axes = [
                torch.arange(p.grid_size, dtype=_F64) * s
                for p, s in zip(config.parameters, self.steps)
            ]
            self.grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)
            self.prior = CandidatePrior.compute(self._probe, self.grid)
            self._sizes = [p.grid_size for p in config.parameters]
        self._chain: list[_Link] = []
        self._anchors: dict[int, LaplaceState] = {}  # checkpoint link -> its mode
        self._empty: _Link | None = None
        # rows of the pair Gram matrix (and, on the grid, of A K(X, grid)) kept in
        # growing buffers, keyed by what each comparison compares
        self._keys: list[tuple] = []
        self._G = torch.zeros(0, 0, dtype=_F64)
        self._R: Tensor | None = (
            None if self.grid is None else torch.zeros(0, self.grid.shape[0], dtype=_F64)
        )

    # data ---------------------------------------------------------------------------
    def grid_index(self, x: list[float] | tuple[float, ...]) -> int:
        """Row of the normalized point ``x`` in the CoSpar grid (last parameter fastest)."""
        k = 0
        for j, size in enumerate(self._sizes):
            i = round(x[j] / float(self.steps[j]))
            k = k * size + min(max(i, 0), size - 1)
        return k

    def _model(
        self,
        X: Tensor,
        comps: list,
        weights: list,
        kinds: list,
        warm: LaplaceState | None,
        gram: Tensor | None = None,
        rows: Tensor | None = None,
    ) -> PreferenceGP:
        C = torch.tensor(comps, dtype=torch.long).view(-1, 2)
        W = torch.tensor(weights, dtype=_F64)
        Kd = torch.tensor(kinds, dtype=torch.long)
        options: dict[str, Any] = {}
        cache: dict[str, Any] = {}
        if warm is not None:
            beta = warm.beta
            extra = C.shape[0] - beta.shape[-1]
            options["warm_start"] = torch.cat([beta, beta.new_zeros(extra)])
            cache["warm_state"] = warm
        if gram is not None:
            cache["gram"] = gram
        if self.prior is not None:
            cache["prior"] = self.prior
            cache["index"] = torch.arange(X.shape[0])
            if rows is not None and rows.shape[0] <= rows.shape[1]:
                cache["rows"] = rows  # (the model would gather them itself)
        # always a cache: the session's index space is its own, never consolidated
        options["candidates"] = CandidateCache(**cache)
        return PreferenceGP(
            X,
            C,
            weights=W,
            kinds=Kd,
            likelihood=self.likelihood,
            covar_module=self.kernel,
            nugget=self.nugget,
            newton_tol=1e-6,
            **options,
        ).eval()

    def _root(self) -> _Link:
        if self._empty is None:
            X = self.grid if self.grid is not None else self._registry([])
            K = None if self.grid is not None else self._probe.prior_covariance(X, X)
            self._empty = _Link(0, [], [], [], [], [], self._model(X, [], [], [], None), K)
        return self._empty

    def _registry(self, points: list[tuple[float, ...]]) -> Tensor:
        # slot 0 is a masked placeholder, so the model always has a datapoint
        center = [0.5] * self.config.dim
        return torch.tensor([center, *points], dtype=_F64).view(-1, self.config.dim)

    def _index(self, link: _Link, x: tuple[float, ...]) -> int:
        if self.grid is not None:
            return self.grid_index(x)
        try:
            return 1 + link.points.index(x)
        except ValueError:
            link.points.append(x)
            return len(link.points)

    def _step(self, prev: _Link, r: Response) -> _Link:
        p = r.proposal
        items = [tuple(float(v) for v in it) for it in p.items]
        link = _Link(
            r.event,
            list(prev.points),
            list(prev.comps),
            list(prev.weights),
            list(prev.kinds),
            list(prev.buffer),
            prev.model,
            prev.K,
            prev.mean,
        )
        new = items[: p.num_new]
        for x in new:
            self._index(link, x)
        if r.kind in ("preference", "tie") and p.pairs:
            i, j = p.pairs[0]
            a, b = self._index(link, items[i]), self._index(link, items[j])
            if r.kind == "preference":
                w, l = (a, b) if int(r.answer["winner"]) == 0 else (b, a)
                link.comps.append((w, l))
                link.weights.append(1.0)
            else:
                link.comps.append((a, b))
                link.weights.append(0.0)
            link.kinds.append(int(ComparisonKind.PREFERENCE))
        elif r.kind == "coactive":
            item = int(r.answer.get("item", 0))
            target = tuple(coactive_target(self.config, list(items[item]), r.answer))
            s = self._index(link, target)
            link.comps.append((s, self._index(link, items[item])))
            link.weights.append(1.0)
            link.kinds.append(int(ComparisonKind.COACTIVE))
        link.buffer = (link.buffer + new)[-max(self.config.buffer_size, 1) :]
        if self.grid is None and len(link.points) > len(prev.points):
            link.K = self._bordered(prev.K, self._registry(link.points))
        link.model, link.mean, link.recommendation = None, None, None
        return link

    def _state(self, link: _Link) -> LaplaceState:
        return _tail(link).laplace_state()

    def _fit(self, link: _Link, K_box: Tensor | None, warm: LaplaceState | None) -> PreferenceGP:
        """The model of ``link``'s data, warm-started from ``warm`` (None: from scratch)."""
        X = self.grid if self.grid is not None else self._registry(link.points)
        K = self.prior.covariance if self.prior is not None else K_box
        assert K is not None
        if self.grid is None:
            K = K[: X.shape[0], : X.shape[0]]  # the registry is a prefix of K's
        gram, rows = self._pair_gram(K, link)
        return self._model(X, link.comps, link.weights, link.kinds, warm, gram, rows)

    def _anchor(self, c: int, K_box: Tensor | None) -> LaplaceState:
        """The mode of checkpoint link ``c``, fitted from scratch (cached)."""
        state = self._anchors.get(c)
        if state is None:
            state = self._fit(self._chain[c], K_box, None).laplace_state()
            self._keep_anchor(c, state)
        return state

    def _keep_anchor(self, c: int, state: LaplaceState) -> None:
        self._anchors[c] = state
        for old in sorted(self._anchors)[:-_ANCHORS_KEPT]:
            del self._anchors[old]

    def _fitted(self, i: int, K_box: Tensor | None) -> PreferenceGP:
        """The model of chain link ``i``: from scratch at a checkpoint (and before the
        first), else warm-started from the last checkpoint's mode."""
        link = self._chain[i]
        if link.model is None:
            c = (i + 1) // _CHECKPOINT * _CHECKPOINT - 1  # the last checkpoint <= i
            if c == i:
                link.model = self._fit(link, K_box, None)
                self._keep_anchor(c, link.model.laplace_state())
            else:
                warm = self._anchor(c, K_box) if c >= 0 else None
                link.model = self._fit(link, K_box, warm)
        return link.model

    def _retire(self, i: int) -> None:
        """Link ``i`` is no longer near the tail: drop its model and covariance."""
        if i >= 0:
            link = self._chain[i]
            link.model, link.K, link.mean, link.recommendation = None, None, None, None

    def _bordered(self, K: Tensor | None, X: Tensor) -> Tensor:
        """The prior covariance of ``X`` (`n x d`) from that of its leading rows."""
        assert K is not None
        n0, n = K.shape[-1], X.shape[-2]
        cross = self._probe.prior_covariance(X[n0:], X)  # (n - n0) x n
        out = X.new_zeros(n, n)
        out[:n0, :n0] = K
        out[n0:, :] = cross
        out[:n0, n0:] = cross[:, :n0].transpose(-1, -2)
        return out

    def _pair_gram(self, K: Tensor, link: _Link) -> tuple[Tensor, Tensor | None]:
        r""":math:`\tilde A K \tilde A^\top` of ``link``'s comparisons (rows scaled by
        ``1 / s_k``) and, on the grid, :math:`\tilde A K(X, X_{grid})`.

        Rows are cached in growing buffers keyed by the compared actions, so a
        link that extends the previous one computes only its new rows.
        """
        m = len(link.comps)
        keys = [
            (self._key(link, w), self._key(link, l), k) for (w, l), k in zip(link.comps, link.kinds)
        ]
        valid = 0
        limit = min(m, len(self._keys))
        while valid < limit and self._keys[valid] == keys[valid]:
            valid += 1
        if m > self._G.shape[0]:
            cap = max(16, 2 * m)
            G = self._G.new_zeros(cap, cap)
            G[: self._G.shape[0], : self._G.shape[0]] = self._G
            self._G = G
            if self._R is not None:
                R = self._R.new_zeros(cap, self._R.shape[-1])
                R[: self._R.shape[0]] = self._R
                self._R = R
        if valid < m:
            C = torch.tensor(link.comps, dtype=torch.long).view(-1, 2)
            inv = 1.0 / self.likelihood.scale(torch.tensor(link.kinds, dtype=torch.long)).to(K)
            w, l = C[:, 0], C[:, 1]
            for i in range(valid, m):  # row by row: the same bits however many are new
                Kw, Kl = K[w[i]], K[l[i]]  # n
                c = slice(0, i + 1)
                row = (Kw[w[c]] - Kw[l[c]] - Kl[w[c]] + Kl[l[c]]) * inv[i] * inv[c]  # i + 1
                self._G[i, c] = row
                self._G[c, i] = row
                if self._R is not None:
                    self._R[i] = (Kw - Kl) * inv[i]
            self._keys = keys  # else they extend these (a longer branch): keep them
        cand_rows = self._R[:m].clone() if self._R is not None else None
        return self._G[:m, :m].clone(), cand_rows

    def _key(self, link: _Link, i: int) -> int | tuple[float, ...]:
        """What index ``i`` stands for: a grid row, or a visited action (slot 0: none)."""
        if self.grid is not None:
            return i
        return link.points[i - 1] if i > 0 else ()

    @torch.no_grad()
    def link(self, responses: list[Response]) -> _Link:
        """The chain link after the active ``responses`` (cached along the chain)."""
        records = [r for r in responses if r.kind in _MODELLED]
        ids = [r.event for r in records]
        have = [link.event for link in self._chain]
        keep = min(len(ids), len(have))
        if ids[:keep] != have[:keep]:  # else the chain is a prefix of these records
            keep = next(i for i, (a, b) in enumerate(zip(ids, have)) if a != b)
        if keep < len(self._chain):
            K_box = self._chain[-1].K  # the tail's registry extends every other one
            del self._chain[keep:]
            for c in [c for c in self._anchors if c >= keep]:
                del self._anchors[c]
            if self._chain and self.grid is None and self._chain[-1].K is None:
                assert K_box is not None
                n = 1 + len(self._chain[-1].points)
                self._chain[-1].K = K_box[:n, :n].clone()
        prev = self._chain[-1] if self._chain else self._root()
        for r in records[keep:]:
            prev = self._step(prev, r)
            self._chain.append(prev)
            self._retire(len(self._chain) - 3)  # the tail and the link before it keep theirs
        if self._chain:
            self._fitted(len(self._chain) - 1, prev.K)
        return prev

    @torch.no_grad()
    def model(self, responses: list[Response]) -> PreferenceGP:
        """The model fitted on the active ``responses`` (in trial order)."""
        return _tail(self.link(responses))

    # proposals ----------------------------------------------------------------------


def _tail(link: _Link) -> PreferenceGP:
    assert link.model is not None, "only the chain's tail keeps its model"
    return link.model
