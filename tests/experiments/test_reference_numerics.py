from __future__ import annotations

import math

import pytest
import torch
from scipy.stats import norm

from prefopt.exceptions import UnsupportedError
from prefopt.experiments.loop import BoxDomain, GridDomain, run_preference_loop
from prefopt.experiments.reference_numerics import Z_UNDERFLOW, collapsed
from prefopt.models.presets import COSPAR_2D, LINECOSPAR
from prefopt.random import RunGenerators
from prefopt.simulation import SimulatedUser, hartmann, load_cospar_2d_objectives

USER = SimulatedUser(lambda v: v, link="deterministic")
S = math.sqrt(2) * 0.01  # the CoSpar 2-D link scale


def test_underflow_constant_is_where_scipy_norm_cdf_reaches_zero():
    assert norm.cdf(-Z_UNDERFLOW + 1e-6) > 0.0
    assert norm.cdf(-Z_UNDERFLOW - 1e-6) == 0.0


def _comps(pairs):
    return torch.tensor(pairs).unsqueeze(0)


def test_collapse_rule_on_hand_made_histories():
    # item 0 beat items 1..k once each (net 0: k, others: -1), then lost to item 5
    def case(k, loses):
        pairs = [[0, i] for i in range(1, k + 1)] + ([[k + 1, 0]] if loses else [])
        c = _comps(pairs)
        w = torch.ones(1, len(pairs), dtype=torch.float64)
        return bool(collapsed(c, w, torch.full((1, len(pairs)), S), k + 2)[0])

    # net = (k-1, -1 x k, +1): ||net|| ~ k, gap (net_0 - net_{k+1}) / ||net|| -> 1 > 37.68 S
    assert case(30, loses=True)
    assert not case(30, loses=False)  # no comparison has its loser ahead
    assert not case(1, loses=True)  # a short history: the first trial point is moderate
    # weight-0 rows do not count
    c = _comps([[0, i] for i in range(1, 31)] + [[31, 0]])
    w = torch.ones(1, 31, dtype=torch.float64)
    w[0, -1] = 0.0
    assert not bool(collapsed(c, w, torch.full((1, 31), S), 32)[0])
    # a wide link never collapses: gap / ||net|| <= sqrt 2
    assert not bool(collapsed(c, torch.ones(1, 31), torch.full((1, 31), 0.04), 32)[0])


def test_reference_numerics_in_the_loop_only_changes_collapsed_runs():
    # run 54 of `prefopt study cospar-2d --variant n1_b1 --reference-numerics`
    # (seed 0) collapses first, at trial 53; the run alone, with its own generator
    seeds = torch.randint(0, 2**62, (100,), generator=torch.Generator().manual_seed(0))
    obj = load_cospar_2d_objectives()[torch.tensor([54])]
    runs = {}
    for flag in (False, True):
        runs[flag] = run_preference_loop(
            GridDomain(obj.points, obj.values),
            COSPAR_2D,
            USER,
            num_trials=70,
            num_samples=1,
            buffer_size=1,
            generator=RunGenerators.from_seeds([int(seeds[54])]),
            reference_numerics=flag,
        )
    flags = runs[True].extra["collapsed"][0]
    assert flags.dtype == torch.bool and bool(flags.any())
    first = int(flags.nonzero()[0])
    assert first == 52  # trial 53, 0-based
    # the flag marks trials chosen by a collapsed model: the same actions before
    assert torch.equal(runs[False].points[0, :first], runs[True].points[0, :first])
    assert not torch.equal(runs[False].points[0], runs[True].points[0])
    assert "collapsed" not in runs[False].extra


def test_reference_numerics_is_grid_only():
    H = hartmann(3)
    box = BoxDomain(H.bounds, torch.full((3,), 0.1, dtype=torch.float64), H, torch.ones(1))
    with pytest.raises(UnsupportedError, match="grid"):
        run_preference_loop(box, LINECOSPAR, USER, num_trials=3, runs=1, reference_numerics=True)
