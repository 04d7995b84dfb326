from __future__ import annotations

import pytest

pytest.importorskip("pinocchio")

from prefopt.robots import GaitEvaluator, build_exoskeleton
from prefopt.robots.model import ExoskeletonModel


@pytest.fixture(scope="session")
def exo() -> ExoskeletonModel:
    return build_exoskeleton()


@pytest.fixture(scope="session")
def evaluator(exo: ExoskeletonModel) -> GaitEvaluator:
    return GaitEvaluator(exo)
