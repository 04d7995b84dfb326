from __future__ import annotations

from collections import Counter

import pytest
import torch

from prefopt.data import ComparisonKind, PreferenceData
from prefopt.exceptions import InputDataError
from prefopt.experiments.loop import BoxDomain, GridDomain, history_frame, run_preference_loop
from prefopt.models.presets import COSPAR_2D, LINECOSPAR
from prefopt.random import RunGenerators
from prefopt.simulation import (
    CoSparGradientFeedback,
    GradientFeedback,
    SimulatedUser,
    hartmann,
    load_cospar_2d_objectives,
    sample_cospar_2d_functions,
)

USER = SimulatedUser(lambda v: v, link="deterministic")
SEEDS = [3, 4, 5]


def _grid(idx):
    obj = load_cospar_2d_objectives()[torch.tensor(idx)]
    return GridDomain(obj.points, obj.values, coactive=CoSparGradientFeedback(obj))


def test_grid_batch_equals_loop_of_single_runs():
    batched = run_preference_loop(
        _grid([0, 1, 2]),
        COSPAR_2D,
        USER,
        num_trials=24,
        num_samples=2,
        buffer_size=1,
        generator=RunGenerators.from_seeds(SEEDS),
    )
    for r in range(3):
        single = run_preference_loop(
            _grid([r]),
            COSPAR_2D,
            USER,
            num_trials=24,
            num_samples=2,
            buffer_size=1,
            generator=[torch.Generator().manual_seed(SEEDS[r])],
        )
        assert torch.equal(single.points[0], batched.points[r])
        assert torch.equal(single.num_preferences[0], batched.num_preferences[r])


def _box(R):
    H = hartmann(3)
    opt = torch.full((R,), float(H.optimal_value), dtype=torch.float64)
    step = torch.full((3,), 0.1, dtype=torch.float64)
    return BoxDomain(H.bounds, step, H, opt, coactive=GradientFeedback(H, H.bounds))


def test_box_batch_equals_loop_of_single_runs():
    batched = run_preference_loop(
        _box(3),
        LINECOSPAR,
        USER,
        num_trials=15,
        num_samples=1,
        buffer_size=1,
        runs=3,
        generator=RunGenerators.from_seeds(SEEDS),
    )
    for r in range(3):
        single = run_preference_loop(
            _box(1),
            LINECOSPAR,
            USER,
            num_trials=15,
            num_samples=1,
            buffer_size=1,
            runs=1,
            generator=[torch.Generator().manual_seed(SEEDS[r])],
        )
        assert torch.allclose(single.points[0], batched.points[r], atol=1e-12)


def _expected_pairs(executed, n, b):
    """Per iteration, the pairs CoSpar asks (new x new, new x last b executed), distinct items."""
    out, history = [], []
    for it in range(len(executed) // n):
        new = executed[it * n : (it + 1) * n]
        buf = history[-b:] if b else []
        pairs = [(new[i], new[j]) for i in range(n) for j in range(i + 1, n)]
        pairs += [(x, y) for x in new for y in buf]
        out.append(Counter(frozenset(p) for p in pairs if p[0] != p[1]))
        history += new
    return out


@pytest.mark.parametrize("n, b", [(1, 2), (1, 3), (2, 3), (2, 4), (3, 2)])
@pytest.mark.parametrize("domain", ["grid", "box"])
def test_buffer_larger_than_history_asks_the_right_pairs(domain, n, b):
    # while fewer than b actions were executed the strategy pads the buffer; each
    # new action must still meet every executed action of the buffer so far
    kw = dict(num_trials=4 * n, num_samples=n, buffer_size=b)
    gen = torch.Generator().manual_seed(1)
    if domain == "grid":
        h = run_preference_loop(_grid([0, 1]), COSPAR_2D, USER, generator=gen, **kw)
    else:
        h = run_preference_loop(_box(2), LINECOSPAR, USER, runs=2, generator=gen, **kw)
    coords, comps = h.model.datapoints, h.model.comparisons
    for r in range(2):
        expected = _expected_pairs([tuple(x.tolist()) for x in h.points[r]], n, b)
        asked = [
            frozenset(tuple(coords[r, i].tolist()) for i in c)
            for c, w, k in zip(comps[r], h.model.weights[r], h.model.kinds[r])
            if w > 0 and k == ComparisonKind.PREFERENCE
        ]
        sizes = [sum(e.values()) for e in expected]
        assert len(asked) == sum(sizes)
        chunks = torch.tensor([0, *sizes]).cumsum(0).tolist()
        for it, e in enumerate(expected):
            assert Counter(asked[chunks[it] : chunks[it + 1]]) == e
        assert h.num_preferences[r, n - 1 :: n].tolist() == chunks[1:]


def test_history_bookkeeping_and_tidy_frame():
    h = run_preference_loop(
        _grid([0, 1]),
        COSPAR_2D,
        USER,
        num_trials=10,
        num_samples=1,
        buffer_size=1,
        generator=torch.Generator().manual_seed(0),
    )
    assert h.values.shape == (2, 10) and h.points.shape == (2, 10, 2)
    assert ((h.normalized >= 0) & (h.normalized <= 1)).all()
    assert (h.num_preferences[:, -1] <= 9).all()  # n = 1, b = 1: at most T - 1 questions
    assert (h.num_preferences.diff(dim=1) >= 0).all()
    frame = history_frame(h, variant="x")
    assert list(frame.columns[:6]) == [
        "variant",
        "strategy",
        "run",
        "trial",
        "value",
        "normalized_value",
    ]
    assert (frame["strategy"] == "cospar").all()
    assert frame["trial"].min() == 1 and len(frame) == 20


def test_cospar_beats_random_querying_on_held_out_functions():
    funcs = sample_cospar_2d_functions(6, generator=torch.Generator().manual_seed(123))
    dom = GridDomain(funcs.points, funcs.values, coactive=CoSparGradientFeedback(funcs))
    h = run_preference_loop(
        dom,
        COSPAR_2D,
        USER,
        num_trials=40,
        num_samples=1,
        buffer_size=1,
        generator=torch.Generator().manual_seed(0),
    )
    late = h.normalized[:, -10:].mean()
    lo, hi = funcs.values.amin(-1, keepdim=True), funcs.values.amax(-1, keepdim=True)
    random_expected = ((funcs.values - lo) / (hi - lo)).mean()  # uniform random actions
    assert late > random_expected + 0.25


def test_bad_loop_input():
    with pytest.raises(InputDataError):
        run_preference_loop(_grid([0]), COSPAR_2D, USER, num_trials=0)
    with pytest.raises(InputDataError):
        run_preference_loop(_grid([0]), COSPAR_2D, USER, num_trials=5, num_samples=0)
    with pytest.raises(InputDataError):
        run_preference_loop(_box(1), LINECOSPAR, USER, num_trials=5, runs=None)


def test_preference_data_of_a_run_rebuilds_its_model():
    h = run_preference_loop(
        _grid([0, 1]),
        COSPAR_2D,
        USER,
        num_trials=8,
        num_samples=2,
        buffer_size=1,
        generator=RunGenerators.from_seeds(SEEDS[:2]),
    )
    for r in range(2):
        data = h.preference_data(r)
        assert (data.weights > 0).all() and data.num_points == 900
        kinds = data.kinds.tolist()
        assert kinds.count(ComparisonKind.PREFERENCE) == int(h.num_preferences[r, -1])
        assert kinds.count(ComparisonKind.COACTIVE) == int(h.num_suggestions[r, -1])
        alone = COSPAR_2D.make_model(
            data.datapoints, data.comparisons, weights=data.weights, kinds=data.kinds
        )
        with torch.no_grad():
            mean = alone.posterior(data.datapoints).mean.squeeze(-1)
        assert torch.allclose(mean, h.model.candidate_mean()[r], atol=1e-8)
    with pytest.raises(InputDataError, match="run must be"):
        h.preference_data(2)


@pytest.mark.parametrize("domain", ["grid", "box"])
def test_initial_data_continues_earlier_runs(domain):
    def make():
        return _grid([0, 1]) if domain == "grid" else _box(2)

    runs = None if domain == "grid" else 2
    first = run_preference_loop(
        make(),
        COSPAR_2D if domain == "grid" else LINECOSPAR,
        USER,
        num_trials=6,
        runs=runs,
        generator=RunGenerators.from_seeds(SEEDS[:2]),
    )
    earlier = [first.preference_data(r) for r in range(2)]
    more = run_preference_loop(
        make(),
        COSPAR_2D if domain == "grid" else LINECOSPAR,
        USER,
        num_trials=4,
        runs=runs,
        generator=RunGenerators.from_seeds(SEEDS[:2]),
        initial_data=earlier,
    )
    for r in range(2):
        after = more.preference_data(r)
        assert after.num_comparisons >= earlier[r].num_comparisons
        # the earlier comparisons are all there, between the same points
        old = earlier[r].datapoints[earlier[r].comparisons]  # m x 2 x d
        new = after.datapoints[after.comparisons]  # m' x 2 x d
        hits = (old.unsqueeze(1) == new.unsqueeze(0)).all(-1).all(-1).any(1)
        assert hits.all()
        assert int(more.num_preferences[r, 0]) >= int(first.num_preferences[r, -1])


def test_initial_data_is_checked():
    grid = _grid([0])
    off_grid = PreferenceData(
        torch.full((2, 2), 0.123, dtype=torch.float64), torch.tensor([[0, 1]])
    )
    with pytest.raises(InputDataError, match="grid points"):
        run_preference_loop(grid, COSPAR_2D, USER, num_trials=2, initial_data=[off_grid])
    with pytest.raises(InputDataError, match="one PreferenceData per run"):
        run_preference_loop(grid, COSPAR_2D, USER, num_trials=2, initial_data=[off_grid] * 2)


@pytest.mark.parametrize("strategy", ["dps", "random", "eubo"])
def test_cospar_schedule_given_to_another_strategy_is_refused(strategy):
    with pytest.raises(InputDataError, match="num_samples = 2, got 1"):
        run_preference_loop(
            _grid([0]), COSPAR_2D, USER, num_trials=4, num_samples=1, strategy=strategy
        )
    with pytest.raises(InputDataError, match="buffer_size = 0, got 1"):
        run_preference_loop(
            _grid([0]), COSPAR_2D, USER, num_trials=4, buffer_size=1, strategy=strategy
        )


def test_another_strategy_runs_without_a_schedule_and_with_its_own():
    gen = RunGenerators.from_seeds([3])
    a = run_preference_loop(
        _grid([0]), COSPAR_2D, USER, num_trials=4, strategy="dps", generator=gen
    )
    gen = RunGenerators.from_seeds([3])
    b = run_preference_loop(
        _grid([0]),
        COSPAR_2D,
        USER,
        num_trials=4,
        num_samples=2,
        buffer_size=0,
        strategy="dps",
        generator=gen,
    )
    assert torch.equal(a.points, b.points)
