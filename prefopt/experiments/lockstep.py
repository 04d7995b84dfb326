r"""The lockstep iterations of the preference loop, on a grid and in a box.

:func:`~prefopt.experiments.loop.run_preference_loop` builds one of these and
runs it: every iteration asks the strategy (through the protocol of
:mod:`prefopt.acquisition.protocol`), gets the simulated answers and coactive
suggestions of all runs, writes them into the comparison slots and builds the
next batched model from the cache of the last one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from prefopt.acquisition import Query
from prefopt.acquisition.candidates import check_in_box
from prefopt.acquisition.protocol import QueryContext, Strategy, stack_queries
from prefopt.data import ComparisonKind, PreferenceData
from prefopt.exceptions import InputDataError
from prefopt.experiments.domains import BoxDomain, GridDomain
from prefopt.experiments.history import History
from prefopt.experiments.reference_numerics import apply_reference_numerics
from prefopt.experiments.slots import ComparisonSlots
from prefopt.models import PreferenceGP
from prefopt.models.candidates import CandidateCache, CandidatePrior, locate
from prefopt.models.laplace import LaplaceState
from prefopt.models.presets import GPPreset
from prefopt.random import GeneratorLike, RunGenerators

__all__ = ["BoxLoop", "GridLoop", "LockstepLoop"]


class LockstepLoop:
    """``R`` runs of one strategy in lockstep; the domain-specific parts are abstract."""

    n: int
    b: int
    R: int
    kernel: object
    reference_numerics: bool = False
    collapsed: Tensor

    def __init__(self, preset: GPPreset, user: object, strategy: Strategy) -> None:
        self.preset, self.user, self.strategy = preset, user, strategy
        self.n, self.b = strategy.num_new, strategy.buffer_size
        self.likelihood = preset.likelihood()
        self.warm_state: LaplaceState | None = None  # the last model's mode (see warm)

    def run(
        self,
        T: int,
        generator: RunGenerators,
        progress: Callable[[int, int], None] | None,
        initial_data: Sequence[PreferenceData] | None = None,
    ) -> History:
        iters = -(-T // self.n)
        keys = (
            "points",
            "values",
            "normalized",
            "incumbent_values",
            "incumbent_normalized",
            "num_preferences",
            "num_suggestions",
            "collapsed",
        )
        rec: dict[str, list[Tensor]] = {k: [] for k in keys}
        self.collapsed = torch.zeros(self.R, dtype=torch.bool)
        self.data = ComparisonSlots(self.R, self.likelihood, self.shared_K())
        self.history_idx: list[Tensor] = []  # executed actions (domain indices), R x 1 each
        if initial_data is not None:
            self.add_initial(initial_data)
        model = self.make_model(None)
        built = self.model_version()
        for it in range(iters):
            query, inc_v, inc_vn = self.ask(model, generator)
            new_idx = self.executed_indices(query)  # R x n
            buf_idx = self.buffer_indices()  # R x b'
            items_idx = torch.cat([new_idx, buf_idx], dim=1)  # R x (n + b')
            values = self.values(items_idx)
            pairs, mask = self.asked_pairs(query, buf_idx.shape[1])
            ans = self.user.compare_values(values, pairs, generator=generator)  # type: ignore[attr-defined]
            comps = items_idx.gather(1, ans.comparisons.reshape(self.R, -1)).view(self.R, -1, 2)
            self.data.add(comps, ans.weights * mask, ComparisonKind.PREFERENCE)
            self.coactive(new_idx, query.points, generator)
            for j in range(self.n):
                self.history_idx.append(new_idx[:, j : j + 1])
            v = values[:, : self.n]
            rec["points"].append(query.points)
            rec["values"].append(v)
            rec["normalized"].append(self.normalize(v))
            rec["incumbent_values"].append(inc_v.unsqueeze(-1).expand(-1, self.n))
            rec["incumbent_normalized"].append(inc_vn.unsqueeze(-1).expand(-1, self.n))
            w, k = self.data.weights, self.data.kinds
            npref = ((w > 0) & (k == ComparisonKind.PREFERENCE)).sum(-1)
            nsug = ((w > 0) & (k == ComparisonKind.COACTIVE)).sum(-1)
            rec["num_preferences"].append(npref.unsqueeze(-1).expand(-1, self.n))
            rec["num_suggestions"].append(nsug.unsqueeze(-1).expand(-1, self.n))
            rec["collapsed"].append(self.collapsed.unsqueeze(-1).expand(-1, self.n))
            if self.model_version() != built:  # else: no new data, the model is current
                model = self.make_model(self.warm(model))
                built = self.model_version()
            if progress is not None:
                progress(it + 1, iters)
        out = {k: torch.cat(v, dim=1)[:, :T] for k, v in rec.items()}
        extra = {"collapsed": out["collapsed"]} if self.reference_numerics else {}
        return History(
            **{k: v for k, v in out.items() if k != "collapsed"},
            model=model,
            extra=extra,
            strategy=getattr(self.strategy, "name", type(self.strategy).__name__),
        )

    def add_initial(self, data: Sequence[PreferenceData]) -> None:
        """Write each run's earlier feedback (one :class:`PreferenceData` per run) into the slots.

        Its datapoints are mapped to the domain's indices (grid rows, or new
        registry entries in a box); they are not executed actions, so the buffer
        starts empty.

        Raises:
            InputDataError: On a count other than ``R`` or points off the grid.
        """
        if len(data) != self.R or not all(isinstance(x, PreferenceData) for x in data):
            raise InputDataError(
                f"initial_data must be one PreferenceData per run ({self.R}), got "
                f"{len(data)} item(s)"
            )
        n = max(x.num_points for x in data)
        m = max(x.num_comparisons for x in data)
        d = data[0].datapoints.shape[-1]
        points = torch.zeros(self.R, n, d, dtype=torch.float64)
        pmask = torch.zeros(self.R, n, dtype=torch.bool)
        comps = torch.zeros(self.R, m, 2, dtype=torch.long)
        weights = torch.zeros(self.R, m, dtype=torch.float64)
        kinds = torch.zeros(self.R, m, dtype=torch.long)
        for r, x in enumerate(data):
            assert x.weights is not None and x.kinds is not None
            points[r, : x.num_points] = x.datapoints
            pmask[r, : x.num_points] = True
            comps[r, : x.num_comparisons] = x.comparisons
            weights[r, : x.num_comparisons] = x.weights
            kinds[r, : x.num_comparisons] = x.kinds
        idx = self.point_indices(points, pmask)  # R x n domain indices
        mapped = idx.gather(1, comps.reshape(self.R, -1)).view(self.R, m, 2)
        for kind in ComparisonKind:
            self.data.add(mapped, weights * (kinds == kind), kind)

    def point_indices(self, points: Tensor, mask: Tensor) -> Tensor:
        """Domain indices of `R x n x d` points where ``mask`` (`R x n`) holds."""
        raise NotImplementedError

    def propose(self, context: QueryContext) -> Query:
        """The strategy's query, run by run for strategies that cannot batch; validated."""
        if self.strategy.batched:
            query = self.strategy.propose(context)
        else:
            query = stack_queries(
                [
                    self.strategy.propose(context.run(r, self.run_model(context.model, r)))
                    for r in range(self.R)
                ]
            )
        d = context.candidates.shape[-1]
        name = getattr(self.strategy, "name", type(self.strategy).__name__)
        if query.points.shape != (self.R, self.n, d):
            raise InputDataError(
                f"strategy {name!r} must return `R x k x d` = {(self.R, self.n, d)} points "
                f"(k = its num_new), got {tuple(query.points.shape)}"
            )
        items = query.items.shape[-2]
        p = query.pairs
        if p.shape[:1] != (self.R,) or p.shape[-1] != 2 or query.pair_mask.shape != p.shape[:-1]:
            raise InputDataError(
                f"strategy {name!r} must return `R x p x 2` pairs and an `R x p` mask, got "
                f"{tuple(p.shape)} and {tuple(query.pair_mask.shape)}"
            )
        if p.numel():
            lo, hi = torch.aminmax(p)
            if int(lo) < 0 or int(hi) >= items:
                raise InputDataError(f"strategy {name!r} returned pairs outside its {items} items")
        return query

    def run_model(self, model: Any, r: int) -> PreferenceGP:
        """Run ``r``'s model alone (unbatched, same hyperparameters and data).

        A run without comparisons gets one padding comparison (weight 0), which
        leaves the model unchanged: the posterior at batched inputs needs ``m >= 1``.
        """
        comps, weights, kinds = model.comparisons[r], model.weights[r], model.kinds[r]
        if comps.shape[0] == 0:
            comps = comps.new_zeros(1, 2)
            weights, kinds = weights.new_zeros(1), kinds.new_zeros(1)
        return PreferenceGP(
            model.datapoints[r],
            comps,
            weights=weights,
            kinds=kinds,
            covar_module=self.kernel,
            likelihood=self.likelihood,
            nugget=self.preset.nugget,
            newton_tol=1e-6,
        ).eval()

    def asked_pairs(self, query: Query, num_buffer: int) -> tuple[Tensor, Tensor]:
        """The query's pairs (`R x p x 2`) and mask (`R x p`) over ``[new..., buffered...]``.

        A strategy may pad a buffer of ``b' < b`` actions (the first iterations) on
        the left to ``b`` masked slots (as CoSpar does); the loop's items have no padding, so the
        pairs that involve a padding slot are dropped and the later buffer slots
        renumbered (the same for every run, which all have ``b'`` buffered actions).
        """
        pad = query.items.shape[-2] - query.num_new - num_buffer
        if pad <= 0:
            return query.pairs, query.pair_mask
        pattern = query.pairs.reshape(-1, *query.pairs.shape[-2:])[0]  # p x 2, shared
        keep = ((pattern < self.n) | (pattern >= self.n + pad)).all(-1)
        pattern = torch.where(pattern >= self.n + pad, pattern - pad, pattern)[keep]
        return pattern.expand(self.R, -1, 2), query.pair_mask[..., keep]

    def buffer_indices(self) -> Tensor:
        if self.b == 0 or not self.history_idx:
            return torch.zeros(self.R, 0, dtype=torch.long)
        return torch.cat(self.history_idx[-self.b :], dim=1)

    def warm(self, previous: PreferenceGP | None) -> Tensor | None:
        if previous is None:
            return None
        self.warm_state = previous.laplace_state()  # its factor, bordered, for the next
        beta = self.warm_state.beta
        extra = self.data.comps.shape[1] - beta.shape[-1]
        return torch.cat([beta, beta.new_zeros(self.R, extra)], dim=-1)

    def model_version(self) -> object:
        """Changes whenever the model of the next iteration would differ."""
        return self.data.version

    def model_options(self, warm: Tensor | None) -> dict[str, Any]:
        """The :class:`PreferenceGP` options both domains share."""
        return dict(
            weights=self.data.weights,
            kinds=self.data.kinds,
            covar_module=self.kernel,
            likelihood=self.likelihood,
            nugget=self.preset.nugget,
            warm_start=warm,
            newton_tol=1e-6,
        )

    def cache(self, warm: Tensor | None) -> CandidateCache:
        """What the next model reuses: the previous mode (with a warm start)."""
        return CandidateCache(warm_state=self.warm_state if warm is not None else None)

    # domain-specific
    def shared_K(self) -> Tensor | None:
        return None

    def make_model(self, warm: Tensor | None) -> PreferenceGP:
        raise NotImplementedError

    def ask(self, model: PreferenceGP, generator: GeneratorLike) -> tuple:
        raise NotImplementedError

    def executed_indices(self, query: Query) -> Tensor:
        raise NotImplementedError

    def values(self, idx: Tensor) -> Tensor:
        raise NotImplementedError

    def normalize(self, v: Tensor) -> Tensor:
        raise NotImplementedError

    def coactive(self, idx: Tensor, points: Tensor, generator: GeneratorLike) -> None:
        raise NotImplementedError


class GridLoop(LockstepLoop):
    """The loop on a fixed candidate set, whose prior factor is computed once."""

    def __init__(
        self, domain: GridDomain, preset: GPPreset, user: object, strategy: Strategy
    ) -> None:
        super().__init__(preset, user, strategy)
        self.domain = domain
        self.R, self.N = domain.values.shape
        d = domain.points.shape[-1]
        self.kernel = preset.covar_module(d)
        probe = PreferenceGP(
            domain.points,
            torch.zeros(0, 2, dtype=torch.long),
            covar_module=self.kernel,
            likelihood=self.likelihood,
            nugget=preset.nugget,
        )
        self.prior = CandidatePrior.compute(probe, domain.points)
        self.index = torch.arange(self.N)
        self.current = CandidateCache(prior=self.prior)
        lo = domain.values.amin(-1, keepdim=True)
        hi = domain.values.amax(-1, keepdim=True)
        self.lo, self.span = lo, (hi - lo).clamp_min(1e-300)

    def shared_K(self) -> Tensor | None:
        return self.prior.covariance

    def point_indices(self, points: Tensor, mask: Tensor) -> Tensor:
        """Grid rows of the points (they must be grid points)."""
        idx = locate(points, self.domain.points)  # R x n
        if bool(((idx < 0) & mask).any()):
            raise InputDataError(
                "on a grid, the datapoints of initial_data must be grid points; "
                f"{int(((idx < 0) & mask).sum())} are not"
            )
        return idx.clamp_min(0)

    def make_model(self, warm: Tensor | None) -> PreferenceGP:
        X = self.domain.points.expand(self.R, *self.domain.points.shape)
        self.current = CandidateCache(
            prior=self.prior,
            index=self.index.expand(self.R, self.N),
            gram=self.data.gram,
            rows=self.data.rows,
            warm_state=self.cache(warm).warm_state,
        )
        model = PreferenceGP(
            X, self.data.comps, **self.model_options(warm), candidates=self.current
        ).eval()
        if self.reference_numerics:
            self.collapsed = apply_reference_numerics(model, self.N)
        return model

    def ask(self, model: PreferenceGP, generator: GeneratorLike) -> tuple:
        buf = self.domain.points[self.buffer_indices()]  # R x b' x d
        context = QueryContext(
            model, self.domain.points, None, None, None, False, buf, generator, self.current
        )
        query = self.propose(context)
        if query.candidate_indices is None:
            raise InputDataError(
                "on a grid a strategy must return the candidate rows it chose "
                "(Query.candidate_indices), got None"
            )
        mean = model.candidate_mean()  # R x N
        inc = mean.argmax(-1, keepdim=True)  # R x 1
        inc_v = self.domain.values.gather(-1, inc).squeeze(-1)
        return query, inc_v, self.normalize(inc_v.unsqueeze(-1)).squeeze(-1)

    def executed_indices(self, query: Query) -> Tensor:
        assert query.candidate_indices is not None  # checked in ask
        return query.candidate_indices

    def values(self, idx: Tensor) -> Tensor:
        return self.domain.values.gather(-1, idx)

    def normalize(self, v: Tensor) -> Tensor:
        return (v - self.lo) / self.span

    def coactive(self, idx: Tensor, points: Tensor, generator: GeneratorLike) -> None:
        if self.domain.coactive is None:
            return
        fb = self.domain.coactive(idx, generator=generator)
        self.data.add(fb.index_comparisons(), fb.weights, ComparisonKind.COACTIVE)  # type: ignore[attr-defined]


class BoxLoop(LockstepLoop):
    """The loop in a box, over each run's registry of distinct visited actions."""

    def __init__(
        self, domain: BoxDomain, preset: GPPreset, user: object, strategy: Strategy, R: int
    ) -> None:
        super().__init__(preset, user, strategy)
        self.domain, self.R = domain, R
        d = domain.bounds.shape[-1]
        self.kernel = preset.covar_module(d)
        center = domain.bounds.mean(0)
        self.registry = center.expand(R, 1, d).clone()  # slot 0: unused placeholder
        self.valid = torch.zeros(R, 1, dtype=torch.bool)
        self.count = torch.ones(R, dtype=torch.long)

    def model_version(self) -> object:
        return (self.data.version, self.registry.shape[-2], int(self.count.sum()))

    def make_model(self, warm: Tensor | None) -> PreferenceGP:
        return PreferenceGP(
            self.registry, self.data.comps, **self.model_options(warm), candidates=self.cache(warm)
        ).eval()

    def ask(self, model: PreferenceGP, generator: GeneratorLike) -> tuple:
        buf = self.registry.gather(
            1, self.buffer_indices().unsqueeze(-1).expand(-1, -1, self.registry.shape[-1])
        )
        dom = self.domain
        context = QueryContext(
            model, self.registry, self.valid, dom.bounds, dom.step, dom.snap, buf, generator
        )
        query = self.propose(context)
        incumbent = getattr(query, "incumbent", None)  # LineCoSpar's, drawn with its line
        if incumbent is None:
            incumbent = self.incumbent(model)
        inc_v = self.domain.utility(incumbent.unsqueeze(-2)).squeeze(-1)
        return query, inc_v, self.normalize(inc_v.unsqueeze(-1)).squeeze(-1)

    def incumbent(self, model: PreferenceGP) -> Tensor:
        """Posterior-mean argmax over each run's visited actions (`R x d`; the box's center
        before any action)."""
        with torch.no_grad():
            mean = model.posterior(self.registry).mean.squeeze(-1)  # R x V
        mean = mean.masked_fill(~self.valid, float("-inf"))
        best = mean.argmax(-1)  # R
        x = self.registry[torch.arange(self.R), best]  # R x d
        center = self.domain.bounds.mean(0).expand_as(x)
        return torch.where(self.valid.any(-1, keepdim=True), x, center)

    def executed_indices(self, query: Query) -> Tensor:
        return self.register(query.points)

    def point_indices(self, points: Tensor, mask: Tensor) -> Tensor:
        """Registry indices of the points (registered as visited actions)."""
        check_in_box(points[mask], self.domain.bounds, "the datapoints of initial_data")
        return self.register(points, mask)

    def register(self, points: Tensor, mask: Tensor | None = None) -> Tensor:
        """Registry indices of `R x k x d` points, appending new ones (one index space).

        Where ``mask`` (`R x k`) is False nothing is registered and 0 is returned.
        """
        if mask is None:
            mask = torch.ones(points.shape[:2], dtype=torch.bool)
        out = []
        for j in range(points.shape[1]):
            p, use = points[:, j], mask[:, j]  # R x d, R
            eq = (self.registry == p.unsqueeze(1)).all(-1) & self.valid  # R x V
            found = eq.any(-1)
            new = use & ~found
            idx = torch.where(found, eq.to(torch.int8).argmax(-1), self.count)
            if bool(new.any()):
                self._grow(int(self.count.max()) + 1)
                rows = torch.arange(self.R)[new]
                self.registry[rows, self.count[new]] = p[new]
                self.valid[rows, self.count[new]] = True
                self.count = self.count + new.long()
            out.append(torch.where(use, idx, torch.zeros_like(idx)))
        return torch.stack(out, dim=1)

    def _grow(self, size: int) -> None:
        V = self.registry.shape[1]
        if size <= V:
            return
        extra = size - V
        pad = self.registry[:, :1].expand(-1, extra, -1)
        self.registry = torch.cat([self.registry, pad], dim=1)
        self.valid = torch.cat([self.valid, torch.zeros(self.R, extra, dtype=torch.bool)], 1)

    def values(self, idx: Tensor) -> Tensor:
        d = self.registry.shape[-1]
        X = self.registry.gather(1, idx.unsqueeze(-1).expand(*idx.shape, d))
        return self.domain.utility(X)

    def normalize(self, v: Tensor) -> Tensor:
        if self.domain.normalize is not None:
            return self.domain.normalize(v)
        return v / self.domain.optimum.unsqueeze(-1)

    def coactive(self, idx: Tensor, points: Tensor, generator: GeneratorLike) -> None:
        if self.domain.coactive is None:
            return
        fb = self.domain.coactive(points, generator=generator)
        s_idx = self.register(fb.suggested, fb.mask)  # type: ignore[attr-defined]
        comps = torch.stack([s_idx, idx], dim=-1)  # R x k x 2: suggested ≻ executed
        self.data.add(comps, fb.weights, ComparisonKind.COACTIVE)  # type: ignore[attr-defined]
