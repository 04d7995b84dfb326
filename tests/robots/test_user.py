from __future__ import annotations

import pytest
import torch

pytest.importorskip("pinocchio")

from prefopt.exceptions import InputDataError
from prefopt.robots.evaluation import GaitEvaluator
from prefopt.robots.gait_parameters import GaitParameters, snap_normalized
from prefopt.robots.user import ExoskeletonUtility

SMALL = (2, 2, 1, 1, 1, 1)


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    """An empty lattice cache: ``optimum()`` is the hill-climb, never the user's cache."""
    monkeypatch.setenv("PREFOPT_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def subject(evaluator: GaitEvaluator) -> ExoskeletonUtility:
    return ExoskeletonUtility(seed=0, evaluator=evaluator)


def test_shapes_and_batch_equals_loop(subject: ExoskeletonUtility) -> None:
    gen = torch.Generator().manual_seed(0)
    X = torch.rand(4, 3, 6, generator=gen, dtype=torch.float64)
    u = subject(X)
    assert u.shape == (4, 3)
    assert u.dtype == torch.float64
    for i in range(4):
        for j in range(3):
            assert subject(X[i, j].unsqueeze(0)).item() == pytest.approx(u[i, j].item())


def test_utility_is_a_function_of_the_grid_point(subject: ExoskeletonUtility) -> None:
    gen = torch.Generator().manual_seed(1)
    X = torch.rand(5, 6, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(subject(X), subject(snap_normalized(X)))


def test_cache_by_grid_index(evaluator: GaitEvaluator) -> None:
    subject = ExoskeletonUtility(seed=3, evaluator=evaluator)
    before = subject.num_evaluations
    x = torch.full((1, 6), 0.31, dtype=torch.float64)
    subject(x)
    subject(x)
    subject(x + 1e-4)  # same grid point
    assert subject.num_evaluations == before + 1
    params = GaitParameters.from_normalized(x[0])
    assert subject.evaluate(params) is subject.evaluate(params)


def test_subjects_are_seeded_and_differ(evaluator: GaitEvaluator) -> None:
    a = ExoskeletonUtility(seed=1, evaluator=evaluator)
    b = ExoskeletonUtility(seed=1, evaluator=evaluator)
    c = ExoskeletonUtility(seed=2, evaluator=evaluator)
    torch.testing.assert_close(a.preferred, b.preferred)
    assert not torch.allclose(a.preferred, c.preferred)
    gen = torch.Generator().manual_seed(7)
    d = ExoskeletonUtility(generator=gen, evaluator=evaluator)
    assert not torch.allclose(d.preferred, c.preferred)
    x_a, u_a = a.optimum(coarse_levels=SMALL, top_k=5)
    x_c, _ = c.optimum(coarse_levels=SMALL, top_k=5)
    assert not torch.allclose(x_a, x_c)
    assert u_a == pytest.approx(a(x_a.unsqueeze(0)).item())


def test_optimum_beats_random_gaits(subject: ExoskeletonUtility) -> None:
    x_star, u_star = subject.optimum(coarse_levels=SMALL, top_k=5)
    assert x_star.shape == (6,)
    assert ((x_star >= 0) & (x_star <= 1)).all()
    gen = torch.Generator().manual_seed(2)
    X = torch.rand(40, 6, generator=gen, dtype=torch.float64)
    assert u_star >= subject(X).max().item()
    # a local optimum on the grid: no single-step neighbour is better
    assert (
        u_star
        >= subject(snap_normalized((x_star + 0.07).clamp(0, 1)).unsqueeze(0)).item()
    )


@pytest.mark.parametrize(
    "X",
    [
        torch.full((2, 5), 0.5, dtype=torch.float64),
        torch.full((2, 6), 1.5, dtype=torch.float64),
        torch.full((2, 6), float("nan"), dtype=torch.float64),
    ],
)
def test_bad_input(subject: ExoskeletonUtility, X: torch.Tensor) -> None:
    with pytest.raises(InputDataError):
        subject(X)


def test_bad_optimum_arguments(subject: ExoskeletonUtility) -> None:
    with pytest.raises(InputDataError):
        subject.optimum(coarse_levels=(2, 2))


def test_optimum_says_which_it_is(subject: ExoskeletonUtility) -> None:
    import pickle

    from prefopt.robots.user import SubjectOptimum

    best = subject.optimum(coarse_levels=SMALL, top_k=3)
    assert isinstance(best, SubjectOptimum)
    assert best.source == "hill_climb"  # no lattice cached: the hill-climb, by default
    forced = subject.optimum(method="hill_climb", coarse_levels=SMALL, top_k=3)
    assert forced.source == "hill_climb" and forced.utility == best.utility
    x_star, u_star = best
    assert x_star is best.x and u_star == best.utility
    again = pickle.loads(pickle.dumps(best))
    assert again.source == best.source and again.utility == best.utility


def test_physics_term_from_metrics_equals_the_utility(subject: ExoskeletonUtility) -> None:
    # two paths: the utility of a grid point versus preference + physics_term of
    # its stored metrics
    x = torch.full((6,), 0.4, dtype=torch.float64)
    params = GaitParameters.from_normalized(x)
    ev = subject.evaluate(params)
    physics = subject.physics_term(ev.cot, ev.metrics()["collision_energy"], ev.margins)
    xs = params.to_normalized()
    pref = -((xs - subject.preferred) ** 2 * subject.weights).sum()
    assert subject(xs.unsqueeze(0)).item() == pytest.approx(float(pref) + physics, rel=1e-12)


def test_utility_feels_effort_impact_and_limits(subject: ExoskeletonUtility) -> None:
    margins = dict(subject.evaluate(GaitParameters.nominal()).margins)
    base = subject.physics_term(subject.cot_nominal, subject.collision_nominal, margins)
    assert base == pytest.approx(
        subject.zmp_weight * min(margins["zmp"], 0.05) / 0.05
        + subject.torque_weight * min(margins["torque"], 0.3) / 0.3
    )
    assert subject.physics_term(
        1.2 * subject.cot_nominal, subject.collision_nominal, margins
    ) < base
    assert subject.physics_term(
        subject.cot_nominal, 2 * subject.collision_nominal, margins
    ) < base
    over = dict(margins, torque=-0.1)
    assert subject.physics_term(subject.cot_nominal, subject.collision_nominal, over) < base - 4
