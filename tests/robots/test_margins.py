from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from prefopt.robots.evaluation import GaitEvaluation, GaitEvaluator
from prefopt.robots.gait_parameters import GaitParameters
from prefopt.robots.margins import _support_hull, gait_margins
from prefopt.robots.model import ExoskeletonModel


@pytest.fixture(scope="module")
def nominal(evaluator: GaitEvaluator) -> GaitEvaluation:
    return evaluator.evaluate(GaitParameters.nominal())


def test_support_hull_of_two_feet() -> None:
    half = np.array([0.13, 0.07])
    hull = _support_hull(np.array([0.0, 0.14]), np.array([-0.13, -0.14]), half)
    np.testing.assert_allclose(np.linalg.norm(hull[:, :2], axis=1), 1.0)
    inside = -(np.array([[-0.065, 0.0], [0.0, 0.14]]) @ hull[:, :2].T + hull[:, 2]).max(-1)
    assert (inside > 0).all()
    # the front edge of the leading foot is 0.13 m ahead of its centre
    outside = -(np.array([[0.2, 0.14]]) @ hull[:, :2].T + hull[:, 2]).max(-1)
    assert outside[0] == pytest.approx(-0.07)


def _args(ev: GaitEvaluation, residual: np.ndarray) -> tuple:
    return (ev.gait, ev.tau, ev.wrench, ev.trailing_wrench, residual, ev.zmp,
            ev.swing_sole, ev.ik_residual)  # fmt: skip


def test_unbalanced_wrench_makes_the_zmp_margin_negative(
    exo: ExoskeletonModel, evaluator: GaitEvaluator, nominal: GaitEvaluation
) -> None:
    kw = dict(
        min_clearance=evaluator.min_clearance,
        min_foot_gap=evaluator.min_foot_gap,
        ik_tol=evaluator.ik_tol,
    )
    K = nominal.gait.t.size
    same = gait_margins(exo, *_args(nominal, np.zeros(K)), **kw)
    assert same == pytest.approx(nominal.margins)  # two paths: evaluator vs function
    residual = np.where(nominal.gait.in_double_support, 500.0, 0.0)
    worse = gait_margins(exo, *_args(nominal, residual), **kw)
    assert worse["zmp"] < 0 < nominal.margins["zmp"]
    assert {k: v for k, v in worse.items() if k != "zmp"} == pytest.approx(
        {k: v for k, v in nominal.margins.items() if k != "zmp"}
    )
