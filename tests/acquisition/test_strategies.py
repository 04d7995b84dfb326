"""The named strategies behind the loop's protocol, on grid and box domains."""

from __future__ import annotations

import pytest
import torch

from prefopt import random as prandom
from prefopt.acquisition import (
    STRATEGY_NAMES,
    CoSparStrategy,
    Query,
    QueryContext,
    RandomStrategy,
    Strategy,
    make_strategy,
    pair_with_buffer,
)
from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.experiments.loop import BoxDomain, GridDomain, history_frame, run_preference_loop
from prefopt.models.presets import COSPAR_2D, LINECOSPAR
from prefopt.random import RunGenerators
from prefopt.simulation import (
    CoSparGradientFeedback,
    GradientFeedback,
    SimulatedUser,
    hartmann,
    load_cospar_2d_objectives,
)

USER = SimulatedUser(lambda v: v, link="deterministic")
SEEDS = [11, 12, 13]


def _grid(idx, coactive=True):
    obj = load_cospar_2d_objectives()[torch.tensor(idx)]
    return GridDomain(
        obj.points, obj.values, coactive=CoSparGradientFeedback(obj) if coactive else None
    )


def _box(R, snap=False):
    H = hartmann(3)
    opt = torch.full((R,), float(H.optimal_value), dtype=torch.float64)
    step = torch.full((3,), 0.1, dtype=torch.float64)
    return BoxDomain(H.bounds, step, H, opt, coactive=GradientFeedback(H, H.bounds), snap=snap)


def _loop(domain, strategy, trials=8, runs=None, seeds=SEEDS):
    return run_preference_loop(
        domain,
        COSPAR_2D if isinstance(domain, GridDomain) else LINECOSPAR,
        USER,
        num_trials=trials,
        runs=runs,
        generator=RunGenerators.from_seeds(seeds),
        strategy=strategy,
    )


@pytest.mark.parametrize("name", ["cospar", "dps", "eubo", "random"])
def test_grid_strategies_execute_grid_points_and_record_their_name(name):
    domain = _grid([0, 1, 2])
    h = _loop(domain, name)
    assert h.points.shape == (3, 8, 2)
    on_grid = (h.points.unsqueeze(-2) == domain.points).all(-1).any(-1)
    assert on_grid.all()
    assert (history_frame(h)["strategy"] == name).all()
    assert (h.num_preferences[:, -1] > 0).all()


@pytest.mark.parametrize("name", ["linecospar", "dps", "eubo", "random"])
def test_box_strategies_stay_in_the_box(name):
    h = _loop(_box(3, snap=True), name, runs=3)
    lb, ub = hartmann(3).bounds
    assert ((h.points >= lb) & (h.points <= ub)).all()
    on_steps = torch.round((h.points - lb) / 0.1) * 0.1 + lb
    assert torch.allclose(h.points, on_steps, atol=1e-12)  # the box snaps
    assert torch.isfinite(h.incumbent_values).all()


def test_qeubo_runs_per_run_in_a_box():
    strategy = make_strategy("qeubo", "box")
    strategy.options.update(num_restarts=1, raw_samples=8, mc_samples=8)
    h = _loop(_box(2), strategy, trials=4, runs=2, seeds=SEEDS[:2])
    assert h.points.shape == (2, 4, 3) and strategy.batched is False
    assert (h.num_preferences[:, -1] > 0).all()


@pytest.mark.parametrize("name", ["dps", "random", "eubo"])
def test_batched_runs_equal_the_same_runs_alone(name):
    batched = _loop(_grid([0, 1, 2]), name)
    for r in range(3):
        alone = _loop(_grid([r]), name, seeds=[SEEDS[r]])
        assert torch.equal(alone.points[0], batched.points[r])


class _PerRun(RandomStrategy):
    batched = False


@pytest.mark.parametrize("domain", ["grid", "box"])
def test_per_run_calls_equal_the_batched_call(domain):
    def make(R):
        return _grid([0, 1, 2]) if domain == "grid" else _box(R)

    runs = None if domain == "grid" else 3
    batched = _loop(make(3), RandomStrategy(), runs=runs)
    per_run = _loop(make(3), _PerRun(), runs=runs)
    assert torch.equal(batched.points, per_run.points)
    assert torch.equal(batched.num_preferences, per_run.num_preferences)


def test_the_default_is_cospar_and_named_cospar_is_identical():
    default = run_preference_loop(
        _grid([0, 1]), COSPAR_2D, USER, num_trials=10, generator=RunGenerators.from_seeds(SEEDS[:2])
    )
    for strategy in ("cospar", CoSparStrategy(1, 1)):
        named = _loop(_grid([0, 1]), strategy, trials=10, seeds=SEEDS[:2])
        assert torch.equal(named.points, default.points)
        assert torch.equal(named.values, default.values)


def test_strategies_refuse_domains_they_do_not_run_on():
    with pytest.raises(UnsupportedError, match="box"):
        make_strategy("qeubo", "grid")
    with pytest.raises(InputDataError, match="linecospar"):
        make_strategy("cospar", "box")
    with pytest.raises(InputDataError, match="cospar"):
        make_strategy("linecospar", "grid")
    with pytest.raises(InputDataError, match="unknown strategy"):
        make_strategy("nope", "grid")
    with pytest.raises(UnsupportedError):
        _loop(_grid([0]), "qeubo", seeds=SEEDS[:1])
    assert set(STRATEGY_NAMES) == {"cospar", "linecospar", "dps", "eubo", "qeubo", "random"}


class _Greedy(Strategy):
    """The argmax of independent marginal draws, compared with the last action."""

    name, num_new, buffer_size, domains = "greedy", 1, 1, ("grid",)

    def propose(self, context: QueryContext) -> Query:
        with torch.no_grad():
            post = context.model.posterior(context.candidates)
        mean, sd = post.mean.squeeze(-1), post.variance.squeeze(-1).sqrt()  # R x N
        z = prandom.randn(mean.shape, context.generator)  # one row per run
        return pair_with_buffer(context, (mean + sd * z).argmax(-1, keepdim=True))


class _Broken(Strategy):
    name, num_new = "broken", 2

    def propose(self, context: QueryContext) -> Query:
        q = RandomStrategy().propose(context)
        return Query(q.points[..., :1, :], q.candidate_indices, q.items, q.pairs, q.pair_mask)


class _OutOfRange(Strategy):
    name, num_new = "out-of-range", 2

    def propose(self, context: QueryContext) -> Query:
        q = RandomStrategy().propose(context)
        return Query(q.points, q.candidate_indices, q.items, q.pairs + 5, q.pair_mask)


def test_a_user_written_strategy_runs_in_the_batched_loop():
    h = _loop(_grid([0, 1, 2], coactive=False), _Greedy(), trials=6)
    assert h.points.shape == (3, 6, 2) and (history_frame(h)["strategy"] == "greedy").all()
    # from the second trial on, each action is compared with the previous one
    assert h.num_preferences[:, 0].eq(0).all() and (h.num_preferences[:, -1] >= 1).all()
    alone = _loop(_grid([1], coactive=False), _Greedy(), trials=6, seeds=SEEDS[1:2])
    assert torch.equal(alone.points[0], h.points[1])


def test_a_query_that_breaks_the_protocol_is_refused():
    with pytest.raises(InputDataError, match="R x k x d"):
        _loop(_grid([0, 1]), _Broken(), seeds=SEEDS[:2])
    with pytest.raises(InputDataError, match="outside its 2 items"):
        _loop(_grid([0, 1]), _OutOfRange(), seeds=SEEDS[:2])
    with pytest.raises(InputDataError, match="num_new"):
        bad = _Greedy()
        bad.num_new = 0
        _loop(_grid([0]), bad, seeds=SEEDS[:1])
    with pytest.raises(InputDataError, match="Strategy"):
        _loop(_grid([0]), object(), seeds=SEEDS[:1])
