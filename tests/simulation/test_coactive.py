from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from prefopt.data import ComparisonKind
from prefopt.exceptions import InputDataError
from prefopt.simulation import (
    BoxFeedback,
    CoSparGradientFeedback,
    GradientFeedback,
    GridObjective,
    RandomStepFeedback,
    cospar_2d_grid,
    gradient_thresholds,
    hartmann,
    load_cospar_2d_objectives,
)

DT = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _grid_with_gradients(gradients: torch.Tensor) -> GridObjective:
    return GridObjective(
        cospar_2d_grid(),
        torch.zeros(900, dtype=DT),
        gradients=gradients,
        grid_shape=(30, 30),
    )


@pytest.fixture(scope="module")
def handmade() -> GridObjective:
    k = torch.arange(900, dtype=DT)
    g0 = k / 899  # |g0| percentiles: 0.5 and 0.75
    g1 = -0.5 * (899 - k) / 899  # |g1| percentiles: 0.25 and 0.375
    return _grid_with_gradients(torch.stack([g0, g1]))


def test_thresholds_match_numpy():
    obj = load_cospar_2d_objectives()
    thr = gradient_thresholds(obj.gradients)  # 100 x 2 x 2
    assert thr.shape == (100, 2, 2)
    g = obj.gradients.numpy()
    for r in (0, 17, 99):
        for d in range(2):
            ref = np.percentile(np.abs(g[r, d]), [50, 75])
            assert np.allclose(thr[r, :, d].numpy(), ref, rtol=1e-14, atol=0)
    assert abs(thr[0, 0, 0].item() - 1.28) < 0.005 and abs(thr[0, 1, 0].item() - 2.27) < 0.005


def test_cospar_rule_exact_on_handmade_gradients(handmade):
    rule = CoSparGradientFeedback(handmade)
    assert torch.allclose(rule.thresholds[:, 0], torch.tensor([0.5, 0.75], dtype=DT))
    assert torch.allclose(rule.thresholds[:, 1], torch.tensor([0.25, 0.375], dtype=DT))
    assert rule.increments.tolist() == [[2, 2], [3, 3]]
    cases = {
        30 * 10 + 10: None,  # |g0| = 0.345 < p50: no feedback
        30 * 20 + 5: 30 * 22 + 5,  # p50 <= |g0| < p75: +2 cells along x
        30 * 28 + 3: 30 * 29 + 3,  # |g0| >= p75: +3 cells, clipped to the edge
        30 * 29 + 3: None,  # already at the edge: unchanged, no feedback
        30 * 2 + 7: 30 * 2 + 4,  # |g1| = 0.463 >= p75 wins, sign(g1) < 0: -3 along y
    }
    executed = torch.tensor(list(cases))
    fb = rule(executed, generator=_gen(0))
    for i, (k, expected) in enumerate(cases.items()):
        assert bool(fb.mask[i]) == (expected is not None), k
        assert int(fb.suggested[i]) == (k if expected is None else expected)
    rows = fb.index_comparisons()
    assert torch.equal(rows[..., 0], fb.suggested) and torch.equal(rows[..., 1], executed)
    assert (fb.kinds == int(ComparisonKind.COACTIVE)).all()
    assert fb.weights.tolist() == [0.0, 1.0, 1.0, 0.0, 1.0]


def test_cospar_rule_zero_gradient_sign_and_tie_break():
    rule = CoSparGradientFeedback(_grid_with_gradients(torch.zeros(2, 900, dtype=DT)))
    # all thresholds are 0, so |g| = 0 >= p75: move 3 cells with sign -1 along a
    # dimension drawn uniformly among the tied ones
    executed = torch.full((4000, 1), 30 * 10 + 10)
    fb = rule(executed, generator=_gen(1))
    assert fb.mask.all()
    along_x = fb.suggested == 30 * 7 + 10
    along_y = fb.suggested == 30 * 10 + 7
    assert (along_x | along_y).all()
    share = along_x.double().mean().item()
    assert abs(share - 0.5) < 4 * math.sqrt(0.25 / 4000)


def _reference_rule(grad: np.ndarray, thr: np.ndarray, k: int) -> int | None:
    """A loop transcription of the published rule (no ties on real data)."""
    i, j = divmod(k, 30)
    g = np.array([grad[0, i, j], grad[1, i, j]])
    d = int(np.argmax(np.abs(g)))
    bins = np.append([0.0], thr[:, d])
    b = int(np.max(np.where(abs(g[d]) >= bins)[0]))
    if b == 0:
        return None
    step = [2, 3][b - 1]
    sign = 1 if g[d] > 0 else -1
    coord = [i, j]
    new = min(max(coord[d] + sign * step, 0), 29)
    if new == coord[d]:
        return None
    coord[d] = new
    return 30 * coord[0] + coord[1]


def test_cospar_rule_matches_loop_transcription_on_shipped_functions():
    obj = load_cospar_2d_objectives()[torch.arange(4)]
    rule = CoSparGradientFeedback(obj)
    executed = torch.arange(900).expand(4, 900)
    fb = rule(executed, generator=_gen(2))
    grads = obj.gradients.reshape(4, 2, 30, 30).numpy()
    for r in range(4):
        thr = np.stack([np.percentile(np.abs(grads[r, d]), [50, 75]) for d in range(2)], 1)
        for k in range(0, 900, 7):
            expected = _reference_rule(grads[r], thr, k)
            assert bool(fb.mask[r, k]) == (expected is not None)
            if expected is not None:
                assert int(fb.suggested[r, k]) == expected


def test_cospar_rule_batch_equals_loop():
    obj = load_cospar_2d_objectives()[torch.arange(3)]
    executed = torch.randint(0, 900, (3, 11), generator=_gen(3))
    batched = CoSparGradientFeedback(obj)(executed, generator=_gen(4))
    gen = _gen(4)
    for r in range(3):
        single = CoSparGradientFeedback(obj[r])(executed[r], generator=gen)
        assert torch.equal(single.suggested, batched.suggested[r])
        assert torch.equal(single.mask, batched.mask[r])


class _Linear:
    def __init__(self, w: list[float]) -> None:
        self.w = torch.tensor(w, dtype=DT)

    def __call__(self, X: torch.Tensor) -> torch.Tensor:
        return X @ self.w


def test_gradient_rule_exact():
    bounds = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=DT)
    rule = GradientFeedback(_Linear([3.0, -0.5]), bounds)
    X = torch.tensor([[0.5, 0.5], [0.95, 0.2], [1.0, 0.2]], dtype=DT)
    fb = rule(X)
    assert fb.mask.tolist() == [True, True, False]
    expected = torch.tensor([[0.6, 0.5], [1.0, 0.2], [1.0, 0.2]], dtype=DT)
    assert torch.allclose(fb.suggested, expected, atol=1e-15)
    # |g_j| <= threshold: no feedback
    assert not GradientFeedback(_Linear([0.9, 0.1]), bounds)(X).mask.any()
    # dropping instead of clipping: the move 0.95 -> 1.05 leaves the box
    dropped = GradientFeedback(_Linear([3.0, -0.5]), bounds, out_of_bounds="drop")(X)
    assert dropped.mask.tolist() == [True, False, False]
    assert torch.equal(dropped.suggested[0], fb.suggested[0])
    assert torch.equal(dropped.suggested[1:], X[1:])

    def narrow(Z: torch.Tensor) -> torch.Tensor:  # the step overshoots: not better
        return -100 * (Z[..., 0] - 0.52) ** 2

    fb2 = GradientFeedback(narrow, bounds)(torch.tensor([[0.5, 0.5], [0.1, 0.5]], dtype=DT))
    assert fb2.mask.tolist() == [False, True]


def test_gradient_rule_autograd_equals_finite_differences():
    h = hartmann(6)
    X = torch.rand(3, 20, 6, dtype=DT, generator=_gen(5))
    a = GradientFeedback(h, h.bounds)
    b = GradientFeedback(h, h.bounds, method="finite-difference")
    assert torch.allclose(a.gradient(X), b.gradient(X), atol=1e-5)
    fa, fb = a(X), b(X)
    assert torch.equal(fa.mask, fb.mask) and fa.mask.any()
    assert torch.allclose(fa.suggested, fb.suggested)
    assert (h(fa.suggested)[fa.mask] > h(X)[fa.mask]).all()
    diff = (fa.suggested - X)[fa.mask]
    assert ((diff != 0).sum(-1) == 1).all()  # one coordinate moved
    assert torch.allclose(diff.abs().amax(-1), torch.full((diff.shape[0],), 0.1, dtype=DT))
    for r in range(3):  # batch == loop
        single = a(X[r])
        assert torch.equal(single.suggested, fa.suggested[r])
    rows = fa.local_comparisons()
    assert rows.shape == (3, 20, 2) and rows[0, 4].tolist() == [24, 4]


def test_box_rule_linear_distances_on_candidates():
    x = torch.arange(65, dtype=DT) / 64
    line = GridObjective(x.unsqueeze(-1), x, grid_shape=(65,))  # u(x) = x on [0, 1]
    rule = BoxFeedback(line, line.bounds, candidates=line.points)
    X = torch.tensor([[8 / 64], [32 / 64], [45 / 64], [1.0]], dtype=DT)
    fb = rule(X)
    assert fb.mask.tolist() == [True, True, False, False]
    # normalized 0.125 < 0.3: box half-width 0.2 -> 0.3125; 0.5 < 0.6: 0.1 -> 0.59375
    assert fb.suggested[:, 0].tolist() == [20 / 64, 38 / 64, 45 / 64, 1.0]


def test_box_rule_random_candidates():
    h = hartmann(3)
    X = torch.rand(2, 30, 3, dtype=DT, generator=_gen(6))
    rule = BoxFeedback(h, h.bounds, num_samples=64)
    fa = rule(X, generator=_gen(7))
    fb = rule(X, generator=_gen(7))
    assert torch.equal(fa.suggested, fb.suggested) and fa.mask.any()
    norm = h.normalize(h(X))
    assert not fa.mask[norm >= 0.6].any()
    width = torch.where(norm < 0.3, 0.2, 0.1).unsqueeze(-1)
    inside = ((fa.suggested - X).abs() <= width + 1e-12).all(-1)
    assert inside.all()
    assert (h(fa.suggested)[fa.mask] > h(X)[fa.mask]).all()
    assert ((fa.suggested >= 0) & (fa.suggested <= 1)).all()


def test_bad_inputs(handmade):
    with pytest.raises(InputDataError):
        CoSparGradientFeedback(GridObjective(cospar_2d_grid(), torch.zeros(900, dtype=DT)))
    rule = CoSparGradientFeedback(handmade)
    with pytest.raises(InputDataError):
        rule(torch.tensor([900]))
    with pytest.raises(InputDataError):
        rule(torch.tensor([0.5]))
    batched = CoSparGradientFeedback(load_cospar_2d_objectives()[torch.arange(2)])
    with pytest.raises(InputDataError):
        batched(torch.zeros(3, 1, dtype=torch.long))
    h = hartmann(3)
    with pytest.raises(InputDataError):
        GradientFeedback(h, h.bounds, method="adjoint")
    with pytest.raises(InputDataError, match="out_of_bounds"):
        GradientFeedback(h, h.bounds, out_of_bounds="wrap")
    with pytest.raises(InputDataError):
        GradientFeedback(h, h.bounds)(torch.rand(2, 4, dtype=DT))
    with pytest.raises(InputDataError):
        BoxFeedback(lambda X: X.sum(-1), h.bounds)  # no normalizer
    with pytest.raises(InputDataError):
        BoxFeedback(h, h.bounds)(torch.tensor([[float("nan"), 0.0, 0.0]], dtype=DT))
    with pytest.raises(InputDataError):
        GradientFeedback(h, h.bounds)(torch.rand(2, 3, dtype=DT)).index_comparisons()


@pytest.mark.parametrize(
    ("variant", "per_run"),
    [("n2_b0_coactive", 70.8), ("n3_b0_coactive", 55.6), ("n1_b1_coactive", 54.5)],
)
def test_cospar_rule_reproduces_reference_suggestion_counts(variant, per_run):
    # docs/algorithms.md §2.2: suggestions per run measured from the shipped result
    # files. The executed grid points are recovered from their (unique) values.
    from prefopt.simulation import load_cospar_2d_reference_results

    obj = load_cospar_2d_objectives()
    values = load_cospar_2d_reference_results()[variant]  # 100 x 150
    match = values.unsqueeze(-1) == obj.values.unsqueeze(1)  # 100 x 150 x 900
    assert (match.sum(-1) == 1).all()
    executed = match.double().argmax(-1)  # 100 x 150
    fb = CoSparGradientFeedback(obj)(executed, generator=_gen(0))
    assert abs(fb.num_suggestions.double().mean().item() - per_run) < 0.05


def test_gradient_rule_by_finite_differences_on_the_box_edge():
    h = hartmann(3)
    X = torch.tensor([[[1.0, 0.5, 0.5], [0.0, 1.0, 0.2]]], dtype=DT)
    fd = GradientFeedback(h, h.bounds, method="finite-difference").gradient(X)
    ad = GradientFeedback(h, h.bounds).gradient(X)
    assert torch.allclose(fd, ad, atol=1e-5)


def test_random_step_rule_near_the_edge_and_bad_input():
    h = hartmann(3)
    rule = RandomStepFeedback(h, h.bounds, torch.full((3,), 0.1, dtype=DT))
    X = torch.tensor([[[0.95, 0.5, 0.5], [0.0, 0.02, 1.0]]], dtype=DT)
    fb = rule(X, generator=torch.Generator().manual_seed(0))  # tries leave the box: no error
    inside = (fb.suggested >= 0) & (fb.suggested <= 1)
    assert inside.all()
    with pytest.raises(InputDataError, match="num_tries"):
        RandomStepFeedback(h, h.bounds, 0.1, num_tries=0)
    with pytest.raises(InputDataError, match="step"):
        RandomStepFeedback(h, h.bounds, torch.ones(2, dtype=DT))
    with pytest.raises(InputDataError, match="x 3"):
        rule(torch.rand(1, 2, 2, dtype=DT))


def test_box_rule_keeps_grid_points_on_the_box_edge():
    grid = torch.linspace(0, 1, 21, dtype=DT).unsqueeze(-1)  # step 0.05

    class Identity:
        def __call__(self, X):
            return X[..., 0]

        def normalize(self, v):
            return v

    rule = BoxFeedback(Identity(), torch.tensor([[0.0], [1.0]], dtype=DT), candidates=grid)
    fb = rule(torch.tensor([[[0.25]]], dtype=DT))  # normalized 0.25 < 0.3: half-width 0.2
    assert fb.mask.all() and fb.suggested.item() == pytest.approx(0.45)
    fb = rule(torch.tensor([[[0.35]]], dtype=DT))  # < 0.6: half-width 0.1, edge point 0.45
    assert fb.suggested.item() == pytest.approx(0.45)

