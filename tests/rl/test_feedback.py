from __future__ import annotations

import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.rl import PreferenceNoise, parse_noise


def test_parse():
    assert parse_noise("logistic:1") == PreferenceNoise("logistic", 1.0)
    assert parse_noise("linear:0.01") == PreferenceNoise("linear", 0.01)
    assert parse_noise("deterministic").kind == "deterministic"
    assert str(parse_noise("logistic:1000")) == "logistic:1000"
    assert str(parse_noise(" Linear:0.5 ")) == "linear:0.5"


@pytest.mark.parametrize(
    "spec",
    [
        "probit:1",
        "logistic",
        "logistic:abc",
        "logistic:-1",
        "deterministic:3",
        "linear:0",
    ],
)
def test_parse_bad(spec):
    with pytest.raises(InputDataError):
        parse_noise(spec)


def test_probabilities():
    a = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)
    b = torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(
        PreferenceNoise("logistic", 2.0).prob_second(a, b), torch.sigmoid(2.0 * (b - a))
    )
    torch.testing.assert_close(
        PreferenceNoise("linear", 0.3).prob_second(a, b),
        torch.tensor([0.8, 0.5, 0.0], dtype=torch.float64),
    )
    det = PreferenceNoise("deterministic")
    torch.testing.assert_close(
        det.prob_second(a, b), torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64)
    )
    second, tie = det.sample(a, b, torch.zeros(3, dtype=torch.float64))
    assert second.tolist() == [True, False, False] and tie.tolist() == [
        False,
        True,
        False,
    ]


def test_sampling_frequency():
    g = torch.Generator().manual_seed(0)
    n = 20000
    a, b = (
        torch.zeros(n, dtype=torch.float64),
        torch.full((n,), 0.5, dtype=torch.float64),
    )
    u = torch.rand(n, generator=g, dtype=torch.float64)
    second, tie = PreferenceNoise("logistic", 1.0).sample(a, b, u)
    assert not tie.any()
    assert second.double().mean().item() == pytest.approx(
        torch.sigmoid(torch.tensor(0.5)).item(), abs=0.01
    )
