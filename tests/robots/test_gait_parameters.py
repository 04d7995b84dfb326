from __future__ import annotations

import math
import warnings

import pytest
import torch

pytest.importorskip("pinocchio")

from prefopt.exceptions import InputDataError, InputDataWarning
from prefopt.robots.gait_parameters import (
    GAIT_BOUNDS,
    GAIT_GRID_SIZES,
    GAIT_PARAMETER_NAMES,
    GAIT_STEPS,
    GaitParameters,
    indices_to_normalized,
    normalized_to_indices,
    snap_normalized,
)


def test_constants() -> None:
    assert GAIT_BOUNDS.shape == (2, 6)
    assert GAIT_BOUNDS.dtype == torch.float64
    assert GAIT_STEPS.shape == (6,)
    assert len(GAIT_PARAMETER_NAMES) == 6
    assert GAIT_GRID_SIZES == (15, 10, 6, 5, 6, 6)
    assert math.prod(GAIT_GRID_SIZES) == 162_000


def test_normalized_round_trip() -> None:
    gen = torch.Generator().manual_seed(0)
    for x in torch.rand(20, 6, generator=gen, dtype=torch.float64):
        params = GaitParameters.from_normalized(x, snap=False)
        torch.testing.assert_close(params.to_normalized(), x)
        torch.testing.assert_close(
            GaitParameters.from_tensor(params.to_tensor()).to_tensor(),
            params.to_tensor(),
        )


def test_nominal_is_default_and_on_grid() -> None:
    nominal = GaitParameters.nominal()
    assert nominal == GaitParameters()
    assert nominal.snap() == nominal
    assert nominal.grid_index() == (7, 5, 3, 2, 2, 2)


def test_snap_is_idempotent_and_matches_batch() -> None:
    gen = torch.Generator().manual_seed(1)
    X = torch.rand(7, 3, 6, generator=gen, dtype=torch.float64)
    snapped = snap_normalized(X)
    torch.testing.assert_close(snap_normalized(snapped), snapped)
    assert (normalized_to_indices(X) == normalized_to_indices(snapped)).all()
    for i in range(7):
        for j in range(3):
            p = GaitParameters.from_normalized(X[i, j])
            torch.testing.assert_close(p.to_normalized(), snapped[i, j])
    k = normalized_to_indices(X)
    assert (k >= 0).all()
    assert (k < torch.tensor(GAIT_GRID_SIZES)).all()
    torch.testing.assert_close(indices_to_normalized(k), snapped)


def test_grid_corners() -> None:
    low = GaitParameters.from_normalized(torch.zeros(6, dtype=torch.float64))
    assert low.to_tensor().tolist() == pytest.approx(GAIT_BOUNDS[0].tolist())
    high = GaitParameters.from_normalized(torch.ones(6, dtype=torch.float64))
    assert high.grid_index() == tuple(n - 1 for n in GAIT_GRID_SIZES)


@pytest.mark.parametrize(
    "values",
    [
        [0.5, 1.0, 0.28, 0.07, 7.0, 12.0],  # step length too long
        [0.13, 0.5, 0.28, 0.07, 7.0, 12.0],  # duration too short
        [0.13, 1.0, 0.28, 0.07, 7.0, 30.0],  # pitch too large
        [float("nan"), 1.0, 0.28, 0.07, 7.0, 12.0],
        [0.13, float("inf"), 0.28, 0.07, 7.0, 12.0],
    ],
)
def test_bad_values_raise(values: list[float]) -> None:
    with pytest.raises(InputDataError, match="Expected"):
        GaitParameters(*values)
    with pytest.raises(InputDataError):
        GaitParameters.from_tensor(torch.tensor(values, dtype=torch.float64))


@pytest.mark.parametrize("shape", [(5,), (7,), (2, 6), ()])
def test_wrong_length_raises(shape: tuple[int, ...]) -> None:
    with pytest.raises(InputDataError, match="shape"):
        GaitParameters.from_tensor(torch.full(shape, 0.5, dtype=torch.float64))
    with pytest.raises(InputDataError):
        GaitParameters.from_normalized(torch.full(shape, 0.5, dtype=torch.float64))


def test_normalized_out_of_range_and_types() -> None:
    with pytest.raises(InputDataError, match=r"\[0, 1\]"):
        GaitParameters.from_normalized(torch.full((6,), 1.5, dtype=torch.float64))
    with pytest.raises(InputDataError):
        normalized_to_indices(torch.full((3, 6), -0.2, dtype=torch.float64))
    with pytest.raises(InputDataError):
        normalized_to_indices(torch.full((3, 5), 0.2, dtype=torch.float64))
    with pytest.raises(InputDataError):
        GaitParameters(step_length="long")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        GaitParameters(step_length=True)  # type: ignore[arg-type]


def test_float32_warns_and_is_converted() -> None:
    x = torch.full((6,), 0.5, dtype=torch.float32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        params = GaitParameters.from_normalized(x)
    assert any(issubclass(w.category, InputDataWarning) for w in caught)
    assert params == GaitParameters.nominal()


def test_numpy_scalars_are_real_numbers_and_grid_indices_are_checked():
    import numpy as np

    from prefopt.exceptions import InputDataError
    from prefopt.robots.gait_parameters import indices_to_normalized

    values = np.array([0.1297, 1.0165, 0.28, 0.07, 7, 12], dtype=np.float32)
    p = GaitParameters(*values)
    assert abs(p.step_length - 0.1297) < 1e-7 and p.pelvis_roll == 7.0
    GaitParameters(*values.astype(np.float64)[:4], np.int64(7), np.int64(12))
    with pytest.raises(InputDataError, match="real number"):
        GaitParameters(np.bool_(True))
    with pytest.raises(InputDataError, match="grid indices"):
        indices_to_normalized(torch.tensor([[20, 0, 0, 0, 0, 0]]))
    with pytest.raises(InputDataError, match="grid indices"):
        indices_to_normalized(torch.tensor([[-1, 0, 0, 0, 0, 0]]))
    with pytest.raises(InputDataError, match="x 6"):
        indices_to_normalized(torch.tensor([[0, 0]]))


def test_outside_study_box_keeps_values_and_checks_them() -> None:
    from prefopt.exceptions import InputDataError

    p = GaitParameters.outside_study_box(step_length=0.3, step_duration=2.0)
    assert (p.step_length, p.step_duration) == (0.3, 2.0)
    assert p.step_width == GaitParameters.nominal().step_width
    with pytest.raises(InputDataError, match="Unknown"):
        GaitParameters.outside_study_box(speed=1.0)
    with pytest.raises(InputDataError, match="positive"):
        GaitParameters.outside_study_box(step_length=float("nan"))
    with pytest.raises(InputDataError):
        GaitParameters(step_length=0.3)  # the study box still binds the constructor
