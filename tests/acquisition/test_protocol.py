"""The loop's strategy protocol: the context a strategy receives and the helpers."""

from __future__ import annotations

import pytest
import torch

from prefopt.acquisition import (
    QueryContext,
    RandomStrategy,
    box_candidates,
    pair_with_buffer,
    stack_queries,
)
from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.models import PreferenceGP
from prefopt.random import RunGenerators

DT = torch.float64
BOUNDS = torch.tensor([[0.0, 0.0], [1.0, 2.0]], dtype=DT)
STEP = torch.tensor([0.25, 0.5], dtype=DT)


def _model(R=2):
    X = torch.rand(R, 4, 2, dtype=DT, generator=torch.Generator().manual_seed(0))
    return PreferenceGP(X, torch.tensor([[0, 1], [2, 3]]).expand(R, 2, 2)).eval()


def _box_context(snap=True, R=2, seeds=(1, 2)):
    visited = torch.tensor([[[0.5, 1.0], [0.0, 0.0]], [[0.25, 0.5], [0.0, 0.0]]], dtype=DT)
    mask = torch.tensor([[True, False], [True, True]])
    return QueryContext(
        _model(R),
        visited,
        mask,
        BOUNDS,
        STEP,
        snap,
        torch.zeros(R, 0, 2, dtype=DT),
        RunGenerators.from_seeds(seeds),
    )


def test_box_candidates_are_the_visited_actions_then_snapped_uniform_points():
    ctx = _box_context()
    cand, mask = box_candidates(ctx, 50)
    assert cand.shape == (2, 52, 2) and mask.shape == (2, 52)
    assert torch.equal(cand[:, :2], ctx.candidates) and torch.equal(mask[:, :2], ctx.candidate_mask)
    pts = cand[:, 2:]
    assert ((pts >= BOUNDS[0]) & (pts <= BOUNDS[1])).all() and mask[:, 2:].all()
    assert torch.equal(pts, torch.round(pts / STEP) * STEP)  # on the step grid
    assert len(torch.unique(pts[0], dim=0)) > 10  # random, not one point
    # run r's points come from generator r alone
    alone = box_candidates(ctx.run(1, _model(1)), 50, generator=torch.Generator().manual_seed(2))
    assert torch.equal(alone[0], cand[1])
    with pytest.raises(InputDataError, match="num_random"):
        box_candidates(ctx, 0)


def test_a_run_context_is_that_run_alone():
    ctx = _box_context()
    single = ctx.run(1, "model of run 1")
    assert single.model == "model of run 1" and single.cache is None
    assert torch.equal(single.candidates, ctx.candidates[1])
    assert torch.equal(single.candidate_mask, ctx.candidate_mask[1])
    assert isinstance(single.generator, torch.Generator) and ctx.domain == "box"
    assert ctx.num_runs == 2


def test_pair_with_buffer_asks_new_pairs_and_new_against_the_buffer():
    grid = torch.rand(6, 2, dtype=DT, generator=torch.Generator().manual_seed(1))
    ctx = QueryContext(
        _model(),
        grid,
        None,
        None,
        None,
        False,
        grid[torch.tensor([[5], [2]])],
        RunGenerators.from_seeds([1, 2]),
    )
    q = pair_with_buffer(ctx, torch.tensor([[0, 1], [2, 3]]))
    assert q.pairs[0].tolist() == [[0, 1], [0, 2], [1, 2]]
    assert torch.equal(q.items[1], grid[[2, 3, 2]])
    assert q.pair_mask.tolist() == [[True, True, True], [True, False, True]]  # 2 vs 2 masked
    with pytest.raises(UnsupportedError, match="grid"):
        pair_with_buffer(_box_context(), torch.tensor([[0], [1]]))


def test_stack_queries_stacks_runs_and_refuses_nothing():
    ctx = _box_context(snap=False)
    queries = [RandomStrategy().propose(ctx.run(r, None)) for r in range(2)]
    stacked = stack_queries(queries)
    assert stacked.points.shape == (2, 2, 2) and stacked.candidate_indices is None
    assert torch.equal(stacked.points[1], queries[1].points)
    with pytest.raises(InputDataError, match="at least one"):
        stack_queries([])
