from __future__ import annotations

import pytest

pytest.importorskip("pinocchio")

from prefopt.robots import GaitEvaluator, build_exoskeleton
from prefopt.robots.model import ExoskeletonModel


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test of this folder needs the robots extra: ``-m "not robots"`` skips them."""
    for item in items:
        if "tests/robots/" in item.nodeid.replace("\\", "/"):
            item.add_marker(pytest.mark.robots)


@pytest.fixture(scope="session")
def exo() -> ExoskeletonModel:
    return build_exoskeleton()


@pytest.fixture(scope="session")
def evaluator(exo: ExoskeletonModel) -> GaitEvaluator:
    return GaitEvaluator(exo)
