from __future__ import annotations

import math

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from prefopt.exceptions import InputDataError, PrefoptError  # noqa: E402
from prefopt.robots.model import (  # noqa: E402
    ExoskeletonModel,
    ExoskeletonSpec,
    build_exoskeleton,
    exoskeleton_urdf,
)


def _random_state(exo: ExoskeletonModel, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    model = exo.model
    q = pin.neutral(model)
    q[:3] = rng.normal(size=3)
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    q[7:] = rng.uniform(exo.lower_limits, exo.upper_limits)
    v = rng.normal(size=model.nv)
    a = rng.normal(size=model.nv)
    return q, v, a


def test_pinocchio_is_the_real_one() -> None:
    # the PyPI package `pinocchio` is an unrelated nose plugin that shadows `pin`
    assert hasattr(pin, "rnea")


def test_dimensions_and_names(exo: ExoskeletonModel) -> None:
    assert exo.model.nq == 19
    assert exo.model.nv == 18
    assert len(exo.joint_names) == 12
    assert exo.joint_names[:6] == tuple(
        f"left_{j}"
        for j in (
            "hip_yaw",
            "hip_roll",
            "hip_pitch",
            "knee",
            "ankle_pitch",
            "ankle_roll",
        )
    )
    assert exo.leg_slice("right") == slice(6, 12)


def test_total_mass_is_wearer_plus_device() -> None:
    spec = ExoskeletonSpec(body_mass=62.0, device_mass=55.0)
    exo = build_exoskeleton(spec)
    assert math.isclose(exo.total_mass, 117.0, rel_tol=1e-9)
    masses = sum(inertia.mass for inertia in exo.model.inertias)
    assert math.isclose(masses, exo.total_mass, rel_tol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rnea_equals_crba_times_a_plus_nle(exo: ExoskeletonModel, seed: int) -> None:
    q, v, a = _random_state(exo, seed)
    data = exo.model.createData()
    tau = pin.rnea(exo.model, data, q, v, a).copy()
    M = pin.crba(exo.model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    nle = pin.nonLinearEffects(exo.model, data, q, v)
    np.testing.assert_allclose(tau, M @ a + nle, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("seed", [3, 4])
def test_aba_inverts_rnea(exo: ExoskeletonModel, seed: int) -> None:
    q, v, a = _random_state(exo, seed)
    data = exo.model.createData()
    tau = pin.rnea(exo.model, data, q, v, a).copy()
    np.testing.assert_allclose(pin.aba(exo.model, data, q, v, tau), a, atol=1e-8)


def test_neutral_soles_below_hips(exo: ExoskeletonModel) -> None:
    data = exo.model.createData()
    pin.framesForwardKinematics(exo.model, data, pin.neutral(exo.model))
    spec = exo.spec
    left = data.oMf[exo.sole_frames[0]].translation
    expected = spec.thigh_length + spec.shank_length + spec.ankle_height
    np.testing.assert_allclose(left, [0, spec.hip_width / 2, -expected], atol=1e-12)


def test_urdf_is_deterministic_and_meshless() -> None:
    xml = exoskeleton_urdf()
    assert xml == exoskeleton_urdf(ExoskeletonSpec())
    assert "mesh" not in xml
    assert "<transmission" not in xml


@pytest.mark.parametrize(
    "kwargs",
    [
        {"height": 0.0},
        {"height": -1.7},
        {"height": float("nan")},
        {"body_mass": 0.0},
        {"body_mass": -70.0},
        {"device_mass": float("inf")},
        {"pelvis_share": 1.5},
        {"foot_width": 0.0},
    ],
)
def test_bad_spec_raises(kwargs: dict[str, float]) -> None:
    with pytest.raises(InputDataError, match="Expected"):
        ExoskeletonSpec(**kwargs)
    with pytest.raises(PrefoptError):
        ExoskeletonSpec(**kwargs)
    with pytest.raises(ValueError):
        ExoskeletonSpec(**kwargs)


def test_bad_joint_limits_raise() -> None:
    from prefopt.robots.model import JOINT_SUFFIXES

    good = dict(ExoskeletonSpec().joint_limits)
    bad = {k: (1.0, -1.0, 4.0, 100.0) for k in JOINT_SUFFIXES}  # lower > upper
    with pytest.raises(InputDataError, match="lower < upper"):
        ExoskeletonSpec(joint_limits=bad)
    with pytest.raises(InputDataError, match="finite"):
        ExoskeletonSpec(joint_limits={**good, JOINT_SUFFIXES[0]: (0.0, float("nan"), 1.0, 1.0)})
    with pytest.raises(InputDataError, match="unknown joint kinds"):
        ExoskeletonSpec(joint_limits={**good, "tail": (0.0, 1.0, 1.0, 1.0)})

