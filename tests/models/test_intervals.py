"""Interval likelihood kernels: finite everywhere."""

from __future__ import annotations

import pytest
import torch

from prefopt.models.intervals import interval_terms

f64 = torch.float64


@pytest.mark.parametrize("link", ["probit", "logistic"])
def test_interval_terms_stay_finite_for_steep_slopes_and_far_values(link):
    z = torch.tensor([-1e12, -1e6, -1e2, 0.0, 1e2, 1e6, 1e12], dtype=f64)
    lower, upper = torch.tensor(-0.1, dtype=f64), torch.tensor(0.2, dtype=f64)
    for rho in (1.0, 1e4, 1e8):
        out = interval_terms(z, lower, upper, torch.tensor(rho, dtype=f64), link)
        assert all(bool(torch.isfinite(t).all()) for t in out)
        assert bool((out[2] >= 0).all())
