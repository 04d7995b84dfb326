from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import nnls

pin = pytest.importorskip("pinocchio")

from prefopt.exceptions import InputDataError  # noqa: E402
from prefopt.robots.contact import friction_pyramid, split_contact_wrench  # noqa: E402
from prefopt.robots.gait import GRAVITY  # noqa: E402
from prefopt.robots.model import ExoskeletonModel  # noqa: E402


@pytest.fixture(scope="module")
def standing(exo: ExoskeletonModel) -> tuple[np.ndarray, np.ndarray]:
    model, data = exo.model, exo.model.createData()
    q = pin.neutral(model)
    q[2] = 0.9275  # soles on the ground
    zero = np.zeros(model.nv)
    tau = pin.rnea(model, data, q, zero, zero)
    pin.computeJointJacobians(model, data, q)
    J = np.stack(
        [pin.getFrameJacobian(model, data, f, pin.ReferenceFrame.LOCAL) for f in exo.sole_frames]
    )
    return tau[:6], J


def _feasible(w: np.ndarray, length: float, width: float, mu: float) -> bool:
    fz = w[2]
    return bool(
        fz >= -1e-9
        and abs(w[0]) + abs(w[1]) <= mu * fz + 1e-9
        and abs(w[4]) <= length / 2 * fz + 1e-9
        and abs(w[3]) <= width / 2 * fz + 1e-9
    )


def test_weight_transfer_follows_the_shares(
    exo: ExoskeletonModel, standing: tuple[np.ndarray, np.ndarray]
) -> None:
    tau_b, J = standing
    spec = exo.spec
    G = friction_pyramid(spec.foot_length, spec.foot_width, spec.friction)
    shares = np.array([[1.0, 1.0], [0.9, 0.1], [0.1, 0.9]])
    w, residual = split_contact_wrench(np.tile(tau_b, (3, 1)), np.stack([J] * 3), G, shares)
    weight = spec.total_mass * GRAVITY
    np.testing.assert_allclose(w[:, :, 2].sum(-1), weight, rtol=1e-9)
    np.testing.assert_allclose(residual, 0.0, atol=1e-6)
    assert w[0, 0, 2] == pytest.approx(w[0, 1, 2], rel=1e-9)  # symmetric
    # the balance (combined CoP under the CoM) limits how far the load can move
    assert w[1, 0, 2] > 0.6 * weight and w[2, 1, 2] > 0.6 * weight
    for k in range(3):
        for foot in range(2):
            assert _feasible(w[k, foot], spec.foot_length, spec.foot_width, spec.friction)


def test_fast_path_equals_nnls(
    exo: ExoskeletonModel, standing: tuple[np.ndarray, np.ndarray]
) -> None:
    # two paths: the batched dual closed form (with its NNLS fallback) versus
    # scipy's NNLS on the stacked regularized system, for random base wrenches
    tau_b, J = standing
    spec = exo.spec
    G = friction_pyramid(spec.foot_length, spec.foot_width, spec.friction)
    rng = np.random.default_rng(0)
    n = 12
    tau = tau_b + rng.normal(scale=[40, 40, 100, 20, 20, 5], size=(n, 6))
    shares = rng.uniform(0.1, 1.0, size=(n, 2))
    w, residual = split_contact_wrench(tau, np.stack([J] * n), G, shares)
    A = np.hstack([Ji[:, :6].T @ G for Ji in J])
    for k in range(n):
        d_inv = np.repeat(shares[k] / shares[k].max(), 16)
        reg = np.diag(np.sqrt(1e-12 / d_inv))
        lam = nnls(np.vstack([A, reg]), np.concatenate([tau[k], np.zeros(32)]))[0]
        np.testing.assert_allclose(w[k], (G @ lam.reshape(2, 16).T).T, atol=1e-6)
        assert residual[k] == pytest.approx(np.linalg.norm(A @ lam - tau[k]), abs=1e-6)
        for foot in range(2):
            assert _feasible(w[k, foot], spec.foot_length, spec.foot_width, spec.friction)


def test_unreachable_wrench_leaves_a_residual(
    exo: ExoskeletonModel, standing: tuple[np.ndarray, np.ndarray]
) -> None:
    tau_b, J = standing
    spec = exo.spec
    G = friction_pyramid(spec.foot_length, spec.foot_width, spec.friction)
    pull = tau_b.copy()
    pull[0] += 2.0 * spec.friction * spec.total_mass * GRAVITY  # beyond friction
    lift = -tau_b  # the feet cannot pull the body down
    w, residual = split_contact_wrench(np.stack([pull, lift]), np.stack([J, J]), G)
    assert (residual > 100.0).all()
    assert (w[..., 2] >= -1e-9).all()


def test_split_refuses_bad_input(standing: tuple[np.ndarray, np.ndarray]) -> None:
    tau_b, J = standing
    G = friction_pyramid(0.26, 0.14, 0.7)
    with pytest.raises(InputDataError, match="batch x 6"):
        split_contact_wrench(tau_b, J[None], G)
    with pytest.raises(InputDataError, match="shares"):
        split_contact_wrench(tau_b[None], J[None], G, np.array([[1.0, -1.0]]))
    with pytest.raises(InputDataError, match="finite"):
        split_contact_wrench(np.full((1, 6), np.nan), J[None], G)
    with pytest.raises(InputDataError, match="positive"):
        friction_pyramid(0.26, 0.14, 0.0)


def test_non_numbers_are_refused() -> None:
    with pytest.raises(InputDataError, match="foot length must be a real number"):
        friction_pyramid("0.2", 0.14, 0.7)  # type: ignore[arg-type]
    with pytest.raises(InputDataError, match="batch x 6"):
        split_contact_wrench(1.0, 2.0, 3.0)  # type: ignore[arg-type]
    with pytest.raises(InputDataError, match="tau_base"):
        split_contact_wrench("x", np.zeros((1, 1, 6, 6)), friction_pyramid(0.26, 0.14, 0.7))  # type: ignore[arg-type]
