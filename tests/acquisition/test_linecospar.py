from __future__ import annotations

import pytest
import torch
from scipy import stats

from prefopt.acquisition import LineCoSpar, random_line_candidates, snap_to_grid
from prefopt.exceptions import InputDataError
from prefopt.models.presets import LINECOSPAR
from prefopt.random import RunGenerators

DT = torch.float64
BOX = torch.tensor([[0.0] * 4, [1.0] * 4], dtype=DT)


@pytest.mark.parametrize("aligned", [False, True])
def test_lines_stay_in_the_box_and_pass_through_the_anchor(aligned):
    g = torch.Generator().manual_seed(0)
    anchor = torch.rand(50, 4, generator=g, dtype=DT)
    step = torch.tensor([0.1, 0.05, 0.2, 0.1], dtype=DT)
    pts, mask, u = random_line_candidates(
        anchor, BOX, step, coordinate_aligned=aligned, generator=g
    )
    L = pts.shape[1]
    assert torch.equal(pts[:, L // 2], anchor) and mask[:, L // 2].all()
    assert ((pts >= 0) & (pts <= 1)).all()
    # valid points are anchor + k * step * u for consecutive integers k
    k = torch.arange(L, dtype=DT) - L // 2
    expected = anchor.unsqueeze(1) + k.view(1, -1, 1) * (step * u).unsqueeze(1)
    assert torch.allclose(pts[mask], expected[mask], atol=1e-12)
    # walking one more step leaves the box on both ends
    kmin = torch.where(mask, k, torch.tensor(1e9, dtype=DT)).amin(1)
    kmax = torch.where(mask, k, torch.tensor(-1e9, dtype=DT)).amax(1)
    for kk in (kmin - 1, kmax + 1):
        out = anchor + kk.unsqueeze(-1) * step * u
        assert (((out < -1e-9) | (out > 1 + 1e-9)).any(-1)).all()
    if aligned:
        assert ((u != 0).sum(-1) == 1).all()


def test_snap_to_grid():
    step = torch.tensor([0.25, 0.5], dtype=DT)
    X = torch.tensor([[0.3, 0.74], [0.99, -0.1]], dtype=DT)
    out = snap_to_grid(X, torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=DT), step)
    assert out.tolist() == [[0.25, 0.5], [1.0, 0.0]]


def test_linecospar_query_is_on_visited_or_line_and_in_box():
    g = torch.Generator().manual_seed(1)
    X = torch.rand(3, 6, 4, generator=g, dtype=DT)
    comps = torch.tensor([[0, 1], [2, 3], [4, 5]]).expand(3, 3, 2)
    model = LINECOSPAR.make_model(X, comps)
    strategy = LineCoSpar(model, BOX, 0.1, num_samples=2, buffer_size=1)
    q = strategy(X, buffer=X[:, :1], generator=g)
    assert q.points.shape == (3, 2, 4)
    mean = model.posterior(X).mean.squeeze(-1)
    assert torch.equal(q.incumbent, X[torch.arange(3), mean.argmax(-1)])
    for r in range(3):
        for p in q.points[r]:
            on_line = ((q.line[r][q.line_mask[r]] - p).abs().max(-1).values < 1e-12).any()
            visited = ((X[r] - p).abs().max(-1).values < 1e-12).any()
            assert on_line or visited
    assert ((q.points >= 0) & (q.points <= 1)).all()


def test_linecospar_without_visited_actions_uses_a_random_incumbent():
    X = torch.rand(1, 4, dtype=DT, generator=torch.Generator().manual_seed(9))
    model = LINECOSPAR.make_model(X, torch.zeros(0, 2, dtype=torch.long))
    strategy = LineCoSpar(model, BOX, 0.1, num_samples=2, buffer_size=0)
    none = torch.zeros(0, 4, dtype=DT)
    q = strategy(none, generator=torch.Generator().manual_seed(0))
    assert q.points.shape == (2, 4) and torch.isfinite(q.points).all()
    assert torch.equal(
        q.incumbent, strategy.incumbent(none, generator=torch.Generator().manual_seed(0))
    )
    # uniform on the box: over 400 generators, each coordinate passes a KS test against
    # U(0, 1), the draws are distinct, and a generator reproduces its draw
    draws = torch.stack(
        [strategy.incumbent(none, generator=torch.Generator().manual_seed(s)) for s in range(400)]
    )  # 400 x 4
    assert len(torch.unique(draws, dim=0)) == 400
    for j in range(4):
        assert stats.kstest(draws[:, j].numpy(), "uniform").pvalue > 1e-3
    assert abs(float(torch.corrcoef(draws.T)[0, 1])) < 0.2  # coordinates independent
    again = strategy.incumbent(none, generator=torch.Generator().manual_seed(7))
    assert torch.equal(again, draws[7])


def test_runs_without_visited_actions_get_independent_random_incumbents():
    X = torch.rand(3, 1, 4, dtype=DT, generator=torch.Generator().manual_seed(9))
    model = LINECOSPAR.make_model(X, torch.zeros(3, 0, 2, dtype=torch.long))
    strategy = LineCoSpar(model, BOX, 0.1, num_samples=1, buffer_size=1)
    visited = torch.rand(3, 2, 4, dtype=DT)
    mask = torch.tensor([[False, False], [True, False], [False, False]])
    inc = strategy.incumbent(visited, mask, generator=RunGenerators.from_seeds([1, 2, 3]))
    assert torch.equal(inc[1], visited[1, 0])  # a run with a visited action takes it
    assert not torch.equal(inc[0], inc[2])  # the others draw from their own generators
    for r in (0, 2):
        alone = strategy.incumbent(visited, mask, generator=RunGenerators.from_seeds([r + 1] * 3))
        assert torch.equal(alone[r], inc[r])


def test_bad_input():
    model = LINECOSPAR.make_model(torch.rand(2, 4, dtype=DT), torch.tensor([[0, 1]]))
    with pytest.raises(InputDataError, match="step"):
        LineCoSpar(model, BOX, 0.0)
    with pytest.raises(InputDataError, match="bounds"):
        LineCoSpar(model, torch.tensor([[1.0] * 4, [0.0] * 4], dtype=DT), 0.1)
    with pytest.raises(InputDataError, match="x 4"):
        LineCoSpar(model, BOX, 0.1)(torch.rand(3, 5, dtype=DT))
    with pytest.raises(InputDataError, match="step must be a scalar or `4` values"):
        LineCoSpar(model, BOX, torch.tensor([0.1, 0.1, 0.1], dtype=DT))
    with pytest.raises(InputDataError, match="buffer must be `batch x b x 4`"):
        LineCoSpar(model, BOX, 0.1)(torch.rand(3, 4, dtype=DT), buffer=torch.rand(1, 1, 3))
    with pytest.raises(InputDataError, match="buffer must be finite"):
        LineCoSpar(model, BOX, 0.1)(
            torch.rand(3, 4, dtype=DT), buffer=torch.full((1, 4), float("nan"), dtype=DT)
        )
    outside = torch.rand(3, 4, dtype=DT)
    outside[1, 2] = 1.5
    with pytest.raises(InputDataError, match="inside the box"):
        LineCoSpar(model, BOX, 0.1)(outside)
    # a padding row outside the box is ignored
    mask = torch.tensor([True, False, True])
    q = LineCoSpar(model, BOX, 0.1)(outside, visited_mask=mask, buffer=outside[:1])
    assert ((q.points >= 0) & (q.points <= 1)).all()


@pytest.mark.parametrize(
    ("anchor", "step", "match"),
    [
        (torch.full((2, 4), float("nan"), dtype=DT), 0.1, "anchor must be finite"),
        (torch.full((2, 4), 2.0, dtype=DT), 0.1, "inside the box"),
        (torch.rand(2, 4, dtype=DT), torch.ones(2, 4, dtype=DT), "scalar or `4` values"),
        (torch.rand(2, 4, dtype=DT), -0.1, "positive"),
    ],
)
def test_bad_line_input(anchor, step, match):
    with pytest.raises(InputDataError, match=match):
        random_line_candidates(anchor, BOX, step)


def test_redraws_skip_repeated_actions_on_handmade_samples():
    from prefopt.acquisition.linecospar import _without_repeats

    cand = torch.tensor([[0.0], [0.25], [0.5], [0.75]], dtype=DT).expand(3, 4, 1)
    cmask = torch.ones(3, 4, dtype=torch.bool)
    buffer = torch.tensor([[[0.0]], [[0.0]], [[0.5]]], dtype=DT)  # batch x 1 x 1
    # argmax per draw (S = 5 draws, n = 2: the try limit is position 3):
    # run 0: 0, 2, 2, 3, 1; run 1: always 0; run 2: 1, 1, 3, 2, 0
    top = torch.tensor([[0, 0, 1], [2, 0, 1], [2, 0, 3], [3, 0, 2], [1, 0, 0]])
    samples = torch.nn.functional.one_hot(top, 4).to(DT)  # S x batch x N
    out = _without_repeats(samples, cand, cmask, buffer, None, n=2, b=1)
    chosen = out.argmax(-1)  # n x batch
    # run 0: draw 0 repeats the buffer, draw 1 (0.5) is kept; slot 2 skips draw 2
    # (a repeat of slot 1) and keeps draw 3. Run 1: every draw repeats, so the
    # draws from the try limit on are kept. Run 2: draws 0 and 2.
    assert chosen.tolist() == [[2, 0, 1], [3, 0, 3]]
    # batch == loop
    for r in range(3):
        single = _without_repeats(samples[:, r], cand[r], cmask[r], buffer[r], None, n=2, b=1)
        assert torch.equal(single, out[:, r])
    # a masked buffer slot is not a repeat
    free = _without_repeats(samples, cand, cmask, buffer, torch.zeros(3, 1, dtype=torch.bool), 2, 1)
    assert free.argmax(-1).tolist() == [[0, 0, 1], [2, 0, 3]]


def test_redraws_avoid_repeating_the_buffered_incumbent():
    g = torch.Generator().manual_seed(3)
    R = 16
    X = torch.rand(R, 6, 4, generator=g, dtype=DT)
    # action 0 beat every other one twice: the posterior is sure it is the best
    comps = torch.tensor([[0, j] for j in range(1, 6)] * 2).expand(R, 10, 2)
    model = LINECOSPAR.make_model(X, comps)
    buffer = X[:, :1]
    plain = LineCoSpar(model, BOX, 0.1, num_samples=1, buffer_size=1)
    redraw = LineCoSpar(model, BOX, 0.1, num_samples=1, buffer_size=1, max_redraws=50)
    q0 = plain(X, buffer=buffer, generator=torch.Generator().manual_seed(0))
    q1 = redraw(X, buffer=buffer, generator=torch.Generator().manual_seed(0))
    repeat0 = (q0.points == buffer).all(-1).squeeze(-1)
    repeat1 = (q1.points == buffer).all(-1).squeeze(-1)
    assert repeat0.sum() >= R // 4 and not repeat1.any()
    assert torch.equal(q1.incumbent, q0.incumbent) and q1.pair_mask.all()
    # max_redraws = 0 is the default behaviour, draw for draw
    q2 = LineCoSpar(model, BOX, 0.1, 1, 1, max_redraws=0)(
        X, buffer=buffer, generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(q2.points, q0.points)
    with pytest.raises(InputDataError, match="max_redraws"):
        LineCoSpar(model, BOX, 0.1, max_redraws=-1)


def test_shared_visited_actions_with_a_batched_mask():
    X = torch.rand(5, 4, dtype=DT, generator=torch.Generator().manual_seed(3))
    comps = torch.tensor([[0, 1], [2, 3]]).expand(2, 2, 2)
    model = LINECOSPAR.make_model(X.expand(2, 5, 4), comps)
    mask = torch.tensor([[True, True, True, True, False], [True, True, True, True, True]])
    q = LineCoSpar(model, BOX, 0.1)(X, visited_mask=mask, buffer=X[:1].expand(2, 1, 4))
    assert q.points.shape == (2, 1, 4)
