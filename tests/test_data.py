from __future__ import annotations

import pytest
import torch

from prefopt.data import AnswerType, PreferenceData, equal_points
from prefopt.exceptions import InputDataError


def _dense(A, B):
    return (A.unsqueeze(-2) == B.unsqueeze(-3)).all(-1)


@pytest.mark.parametrize(
    ("shape_a", "shape_b"),
    [((30, 3), (20, 3)), ((2, 30, 3), (20, 3)), ((2, 1, 30, 3), (4, 20, 3)), ((30, 1), (20, 1))],
)
def test_equal_points_matches_the_comparison_of_all_coordinates(shape_a, shape_b):
    gen = torch.Generator().manual_seed(0)
    # coordinates on a coarse grid: many first coordinates agree, some whole points do
    A = torch.randint(0, 3, shape_a, generator=gen).double() / 2
    B = torch.randint(0, 3, shape_b, generator=gen).double() / 2
    out = equal_points(A, B)
    expected = _dense(A, B)
    assert out.shape == expected.shape and out.dtype == torch.bool
    assert torch.equal(out, expected)
    assert expected.any() and not expected.all()  # the case is not trivial
    # no first coordinate in common: all False
    C = torch.rand(*shape_b, dtype=torch.float64, generator=gen) + 5.0
    assert torch.equal(equal_points(A, C), _dense(A, C)) and not equal_points(A, C).any()
    # a point set against itself: at least the diagonal
    assert torch.equal(equal_points(A, A), _dense(A, A))


def test_preference_data_refuses_bad_weights_kinds_and_appended_comparisons():
    from prefopt.data import PreferenceData

    X = torch.rand(4, 2, dtype=torch.float64)
    with pytest.raises(InputDataError, match="integer"):
        PreferenceData(X, torch.tensor([[0, 1]]), kinds=torch.tensor([0.5]))
    with pytest.raises(InputDataError, match=r"weights must have shape \(2,\)"):
        PreferenceData(
            X, torch.tensor([[0, 1], [2, 3]]), weights=torch.ones(3, dtype=torch.float64)
        )
    data = PreferenceData(X, torch.tensor([[0, 1]]))
    with pytest.raises(InputDataError, match="long"):  # not truncated to [4, 0]
        data.append(torch.rand(1, 2, dtype=torch.float64), torch.tensor([[4.7, 0.2]]))
    assert (
        data.append(torch.rand(1, 2, dtype=torch.float64), torch.tensor([[4, 0]])).num_comparisons
        == 2
    )


def test_preference_data_refuses_comparisons_that_are_not_a_tensor():
    from prefopt.data import PreferenceData

    with pytest.raises(InputDataError, match="m x 2"):
        PreferenceData(torch.rand(3, 2, dtype=torch.float64), [[0, 1]])  # type: ignore[arg-type]


def test_appending_a_tie_or_a_label_is_one_call():
    X = torch.rand(3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    data = PreferenceData(X, torch.tensor([[0, 1]]))
    data = data.append_tie(1, 2).append_label(0, 3)
    new_point = torch.tensor([0.5, 0.5], dtype=torch.float64)
    data = data.append_answer(new_point, 0, AnswerType.SLIGHT).append_label(new_point, 1)
    assert data.comparisons.tolist() == [[0, 1], [1, 2], [0, 0], [3, 0], [3, 3]]
    assert data.answers.tolist() == [0, 1, 4, 2, 4]
    assert data.levels.tolist() == [0, 0, 3, 0, 1]
    assert data.num_points == 4  # the new point appended once, then found again
    assert data.weights.tolist() == [1.0] * 5


def test_bad_answers_raise_input_data_error():
    X = torch.rand(3, 2, dtype=torch.float64)
    data = PreferenceData(X)
    with pytest.raises(InputDataError, match="itself"):
        data.append_tie(1, 1)
    with pytest.raises(InputDataError, match="level"):
        data.append_label(0, -1)
    with pytest.raises(InputDataError, match="append_label"):
        data.append_answer(0, 1, AnswerType.LABEL)
    with pytest.raises(InputDataError, match="index"):
        data.append_tie(0, 5)
    with pytest.raises(InputDataError, match="label row"):
        PreferenceData(X, torch.tensor([[0, 1]]), answers=torch.tensor([4]))
    with pytest.raises(InputDataError, match="AnswerType"):
        PreferenceData(X, torch.tensor([[0, 1]]), answers=torch.tensor([9]))
