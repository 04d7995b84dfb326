"""The ``prefopt demo`` gait-tuning session and its coactive rule."""

from __future__ import annotations

import math

import pytest
import torch

from prefopt.acquisition import snap_to_grid
from prefopt.exceptions import InputDataError
from prefopt.experiments.demos import AxisSuggestion

BOX = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=torch.float64)


def linear(X: torch.Tensor) -> torch.Tensor:
    return X[..., 0] - 0.5 * X[..., 1]


def pts(*rows: tuple[float, float]) -> torch.Tensor:
    return torch.tensor([rows], dtype=torch.float64)  # 1 x k x 2


def test_axis_suggestion_moves_in_grid_steps() -> None:
    rule = AxisSuggestion(linear, BOX, 0.1)
    assert rule.move_steps.tolist() == [[1, 1], [2, 2]]
    assert rule.moves.shape == (8, 2)
    assert rule.grid_sizes.tolist() == [11, 11]
    # a range that is not a whole number of steps: grid 0, 0.3, 0.6, 0.9
    coarse = AxisSuggestion(linear, BOX, 0.3)
    assert coarse.grid_sizes.tolist() == [4, 4]
    assert coarse.move_steps.tolist() == [[1, 1], [2, 2]]  # "a lot" > "a little"


def test_axis_suggestion_exact_on_a_linear_utility() -> None:
    X = pts((0.3, 0.5), (1.0, 0.5), (0.9, 0.0), (1.0, 0.0))
    fb = AxisSuggestion(linear, BOX, 0.1, threshold=0.05)(X)
    assert fb.mask.tolist() == [[True, True, True, False]]
    expected = pts((0.5, 0.5), (1.0, 0.3), (1.0, 0.0), (1.0, 0.0))
    torch.testing.assert_close(fb.suggested, expected)
    assert fb.weights.dtype == torch.float64
    assert fb.weights.tolist() == [[1.0, 1.0, 1.0, 0.0]]
    # suggestions lie exactly on the grid that LineCoSpar snaps to
    assert torch.equal(
        fb.suggested,
        snap_to_grid(fb.suggested, BOX, torch.tensor(0.1, dtype=torch.float64)),
    )
    # a larger threshold keeps only the big improvement (+0.2 on x0)
    fb = AxisSuggestion(linear, BOX, 0.1, threshold=0.15)(X)
    assert fb.mask.tolist() == [[True, False, False, False]]
    torch.testing.assert_close(fb.suggested[0, 1:], X[0, 1:])


def test_axis_suggestion_clips_to_the_last_grid_point() -> None:
    fb = AxisSuggestion(lambda X: X[..., 0], BOX, 0.3, threshold=0.0)(pts((0.6, 0.3)))
    assert fb.mask.item()
    torch.testing.assert_close(fb.suggested, pts((0.9, 0.3)))  # not 1.0 (off grid)


def test_axis_suggestion_batch_equals_loop() -> None:
    g = torch.Generator().manual_seed(0)
    k = torch.randint(0, 11, (3, 4, 2), generator=g)
    X = k.to(torch.float64) / 10

    def bumpy(X: torch.Tensor) -> torch.Tensor:
        return torch.sin(5 * X[..., 0]) * torch.cos(3 * X[..., 1])

    rule = AxisSuggestion(bumpy, BOX, 0.1, threshold=0.01)
    fb = rule(X)
    for r in range(3):
        one = rule(X[r : r + 1])
        assert torch.equal(one.mask, fb.mask[r : r + 1])
        assert torch.equal(one.suggested, fb.suggested[r : r + 1])
    # every suggestion improves by more than the threshold, along one axis
    gain = bumpy(fb.suggested) - bumpy(X)
    assert bool((gain[fb.mask] > 0.01).all())
    assert bool(((fb.suggested != X).sum(-1)[fb.mask] == 1).all())


@pytest.mark.parametrize(
    ("kwargs", "X"),
    [
        ({}, torch.zeros(1, 2, 3, dtype=torch.float64)),
        ({}, torch.full((1, 1, 2), math.nan, dtype=torch.float64)),
        ({"fractions": (0.2, 0.1)}, None),
        ({"threshold": -1.0}, None),
    ],
)
def test_axis_suggestion_bad_input(kwargs: dict, X: torch.Tensor | None) -> None:
    with pytest.raises(InputDataError):
        rule = AxisSuggestion(linear, BOX, 0.1, **kwargs)
        rule(X if X is not None else pts((0.5, 0.5)))


def test_gait_moves() -> None:
    robots = pytest.importorskip("prefopt.robots")
    lo, hi = robots.GAIT_BOUNDS
    rule = AxisSuggestion(linear, torch.stack([lo * 0, hi * 0 + 1]), robots.GAIT_STEPS / (hi - lo))
    assert rule.grid_sizes.tolist() == list(robots.GAIT_GRID_SIZES)
    assert rule.move_steps.tolist() == [[1] * 6, [3, 2, 2, 2, 2, 2]]


def test_demo_writes_its_outputs(tmp_path) -> None:
    pytest.importorskip("pinocchio")
    pd = pytest.importorskip("pandas")
    from prefopt.experiments.demos import run_exoskeleton_demo

    calls: list[tuple[int, int]] = []
    summary = run_exoskeleton_demo(
        tmp_path / "demo", trials=6, seed=1, progress=lambda d, t: calls.append((d, t))
    )
    out = tmp_path / "demo"
    for name in (
        "trials.csv",
        "summary.txt",
        "utility_by_parameter.png",
        "trial_sequence.png",
        "joint_trajectories.png",
        "zmp_path.png",
    ):
        assert (out / name).is_file(), name
    # the optimum is named by how it was found, never called the true one
    assert "optimum (hill_climb)" in summary and "true optimum" not in summary
    assert (out / "summary.txt").read_text().strip() == summary.strip()
    assert calls[-1] == (6, 6)
    frame = pd.read_csv(out / "trials.csv")
    assert len(frame) == 6
    assert frame.trial.tolist() == list(range(1, 7))
    for col in (
        "step_length",
        "pelvis_pitch",
        "utility",
        "normalized_utility",
        "incumbent_utility",
        "num_preferences",
        "num_suggestions",
    ):
        assert col in frame.columns
    assert frame.num_preferences.is_monotonic_increasing
    assert frame.step_length.between(0.08, 0.18).all()
