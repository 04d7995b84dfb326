from __future__ import annotations

import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.random import RunGenerators, make_run_generators, rand, randint, randn, randn_where


def test_per_run_draws_equal_single_draws():
    gens = RunGenerators.from_seeds([1, 2, 3])
    batched = randn((4, 3, 5), gens, run_dim=1)  # samples x runs x n
    for r, seed in enumerate([1, 2, 3]):
        single = torch.randn(
            4, 5, generator=torch.Generator().manual_seed(seed), dtype=torch.float64
        )
        assert torch.equal(batched[:, r], single)
    u = rand((3, 2), RunGenerators.from_seeds([7, 8, 9]))
    assert u.shape == (3, 2) and ((u >= 0) & (u < 1)).all()
    k = randint(0, 4, (3, 6), RunGenerators.from_seeds([7, 8, 9]))
    assert k.dtype == torch.long and ((k >= 0) & (k < 4)).all()


def test_randn_where_draws_only_for_true_entries():
    mask = torch.tensor([[True, False, True, False], [False, False, False, False]])
    out = randn_where(mask, 2, RunGenerators.from_seeds([5, 6]))
    assert out.shape == (2, 2, 4)
    assert (out[:, :, 1] == 0).all() and (out[:, 1] == 0).all()
    ref = torch.randn(2, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    assert torch.equal(out[:, 0, [0, 2]], ref)
    # no entries at all (e.g. no comparisons yet)
    assert randn_where(torch.zeros(3, 0, dtype=torch.bool), 2, None).shape == (2, 3, 0)


def test_make_run_generators():
    gens = make_run_generators(3, torch.Generator().manual_seed(0))
    again = make_run_generators(3, torch.Generator().manual_seed(0))
    assert [g.initial_seed() for g in gens.generators] == [
        g.initial_seed() for g in again.generators
    ]
    with pytest.raises(InputDataError, match="one per run"):
        make_run_generators(3, [torch.Generator()])
    with pytest.raises(InputDataError, match="positive"):
        make_run_generators(0)


def test_draws_refuse_generators_of_other_types_with_a_clear_error():
    import pytest

    from prefopt import random as prandom
    from prefopt.exceptions import InputDataError

    for bad in (0, 0.5, "0", [torch.Generator()]):
        with pytest.raises(InputDataError, match="Generator, a RunGenerators or None"):
            prandom.rand((2,), bad)  # type: ignore[arg-type]
        with pytest.raises(InputDataError, match="Generator, a RunGenerators or None"):
            prandom.randint(0, 3, (2,), bad)  # type: ignore[arg-type]
    with pytest.raises(InputDataError, match="Generator, a RunGenerators or None"):
        prandom.randn_where(torch.ones(2, dtype=torch.bool), 1, 3)  # type: ignore[arg-type]


def test_run_generators_from_an_int_seed_equal_those_from_its_generator():
    from prefopt import random as prandom

    a = prandom.make_run_generators(3, 11)
    b = prandom.make_run_generators(3, torch.Generator().manual_seed(11))
    assert torch.equal(a.rand(4), b.rand(4))
