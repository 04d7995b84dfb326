from __future__ import annotations

import math

import pytest
import torch

from prefopt.data import AnswerType, ComparisonKind
from prefopt.exceptions import InputDataError
from prefopt.simulation import SimulatedUser, hartmann

DT = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _sum_utility(X: torch.Tensor) -> torch.Tensor:
    return X.sum(-1)


def _pairs_from_deltas(
    deltas: torch.Tensor, reps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Items [0, delta_1, 0, delta_2, ...] and pairs (2i, 2i+1) repeated."""
    values = torch.zeros(2 * len(deltas), dtype=DT)
    values[0::2] = deltas
    pairs = torch.stack(
        [torch.arange(0, 2 * len(deltas), 2), torch.arange(1, 2 * len(deltas), 2)], -1
    )
    return values.expand(reps, -1), pairs  # reps x 2D, D x 2


def test_deterministic_higher_wins_and_orientation():
    gen = _gen(0)
    X = torch.rand(5, 8, 3, dtype=DT, generator=gen)
    pairs = torch.randint(0, 8, (5, 20, 2), generator=gen)
    pairs = pairs[..., :1].expand(-1, -1, 2).clone()
    pairs[..., 1] = (
        pairs[..., 0] + 1 + torch.randint(0, 7, (5, 20), generator=gen)
    ) % 8
    user = SimulatedUser(_sum_utility, "deterministic")
    res = user.compare(X, pairs, generator=gen)
    assert res.comparisons.shape == (5, 20, 2) and res.answered.all()
    u = X.sum(-1)
    winner = u.gather(-1, res.comparisons[..., 0])
    loser = u.gather(-1, res.comparisons[..., 1])
    assert (winner > loser).all()
    # same unordered pair as asked
    assert torch.equal(res.comparisons.sort(-1).values, pairs.sort(-1).values)
    assert torch.equal(res.weights, torch.ones(5, 20, dtype=DT))
    assert (res.kinds == int(ComparisonKind.PREFERENCE)).all()


def test_same_generator_same_answers():
    user = SimulatedUser(_sum_utility, "logistic", 0.3, mistake_probability=0.1)
    X = torch.rand(4, 6, 2, dtype=DT, generator=_gen(1))
    pairs = torch.tensor([[0, 1], [2, 3], [4, 5], [1, 2]])
    a = user.compare(X, pairs, generator=_gen(7))
    b = user.compare(X, pairs, generator=_gen(7))
    assert torch.equal(a.comparisons, b.comparisons)
    many_a = user.compare(X.expand(50, 4, 6, 2), pairs, generator=_gen(7))
    many_c = user.compare(X.expand(50, 4, 6, 2), pairs, generator=_gen(8))
    assert not torch.equal(many_a.comparisons, many_c.comparisons)


def test_exact_ties_broken_uniformly():
    values = torch.zeros(40000, 2, dtype=DT)
    pairs = torch.tensor([[0, 1]])
    res = SimulatedUser(_sum_utility, "deterministic").compare_values(
        values, pairs, generator=_gen(2)
    )
    assert res.answered.all() and not res.tied.any()
    first = (res.comparisons[..., 0] == 0).double().mean().item()
    assert abs(first - 0.5) < 4 * math.sqrt(0.25 / 40000)


@pytest.mark.parametrize(
    ("link", "noise", "prob"),
    [
        (
            "probit",
            0.1,
            lambda d: 0.5 * math.erfc(-d / (math.sqrt(2) * 0.1) / math.sqrt(2)),
        ),
        ("logistic", 0.2, lambda d: 1 / (1 + math.exp(-d / 0.2))),
        ("linear-clipped", 0.5, lambda d: min(1.0, max(0.0, 0.5 + d / 0.5))),
    ],
)
def test_link_probabilities_match_closed_forms(link, noise, prob):
    deltas = torch.tensor([-0.3, -0.1, 0.0, 0.05, 0.2, 0.6], dtype=DT)
    reps = 20000
    values, pairs = _pairs_from_deltas(deltas, reps)
    user = SimulatedUser(_sum_utility, link, noise)
    res = user.compare_values(values, pairs, generator=_gen(3))
    freq = (res.comparisons[..., 0] == pairs[:, 0]).double().mean(0)
    for d, f, p_link in zip(
        deltas.tolist(), freq.tolist(), res.prob_first[0].tolist(), strict=True
    ):
        p = prob(d)
        assert abs(p_link - p) < 1e-12
        assert abs(f - p) <= 4 * math.sqrt(max(p * (1 - p), 1e-6) / reps) + 1e-9


def test_mistakes_flip_answers():
    values = torch.tensor([[1.0, 0.0]], dtype=DT).expand(30000, 2)
    user = SimulatedUser(_sum_utility, "deterministic", mistake_probability=0.2)
    res = user.compare_values(values, torch.tensor([[0, 1]]), generator=_gen(4))
    flipped = (res.comparisons[..., 0] == 1).double().mean().item()
    assert abs(flipped - 0.2) < 4 * math.sqrt(0.16 / 30000)


def test_indifference_ties_are_records_not_half_labels():
    values = torch.tensor([[0.0, 0.05, 0.2, 0.2]], dtype=DT)
    pairs = torch.tensor([[0, 1], [0, 2], [2, 3]])
    user = SimulatedUser(_sum_utility, "deterministic", tie_tolerance=0.1)
    res = user.compare_values(values[0], pairs, generator=_gen(5))
    assert res.tied.tolist() == [True, False, True]
    assert res.answered.tolist() == [False, True, False]
    assert res.weights.tolist() == [0.0, 1.0, 0.0]
    assert res.preferences().tolist() == [[2, 0]]
    assert res.ties().tolist() == [[0, 1], [2, 3]]
    exact = SimulatedUser(_sum_utility, "deterministic", tie_tolerance=0.0)
    res0 = exact.compare_values(values[0], pairs, generator=_gen(5))
    assert res0.tied.tolist() == [False, False, True]


def test_skips():
    values = torch.rand(20000, 2, dtype=DT, generator=_gen(6))
    pairs = torch.tensor([[0, 1]])
    res = SimulatedUser(
        _sum_utility, "deterministic", skip_probability=0.3
    ).compare_values(values, pairs, generator=_gen(6))
    rate = res.skipped.double().mean().item()
    assert abs(rate - 0.3) < 4 * math.sqrt(0.21 / 20000)
    assert not (res.answered & res.skipped).any()
    assert torch.equal(
        res.comparisons[res.skipped], pairs.expand(20000, 1, 2)[res.skipped]
    )
    low = SimulatedUser(_sum_utility, "deterministic", skip_below=0.5).compare_values(
        values, pairs, generator=_gen(6)
    )
    both_low = (values < 0.5).all(-1, keepdim=True)
    assert torch.equal(low.skipped, both_low)


def test_batch_equals_loop():
    user = SimulatedUser(
        _sum_utility,
        "probit",
        0.2,
        tie_tolerance=0.01,
        mistake_probability=0.1,
        skip_probability=0.1,
    )
    X = torch.rand(6, 5, 2, dtype=DT, generator=_gen(9))
    pairs = torch.randint(0, 5, (6, 7, 2), generator=_gen(10))
    pairs[..., 1] = (pairs[..., 0] + 1) % 5
    batched = user.compare(X, pairs, generator=_gen(11))
    gen = _gen(11)
    for r in range(6):
        single = user.compare(X[r], pairs[r], generator=gen)
        assert torch.equal(single.comparisons, batched.comparisons[r])
        assert torch.equal(single.tied, batched.tied[r])
        assert torch.equal(single.skipped, batched.skipped[r])


def test_compare_points_equals_compare_values():
    h = hartmann(3)
    user = SimulatedUser(h, "logistic", 0.5)
    X = torch.rand(3, 4, 3, dtype=DT, generator=_gen(12))
    pairs = torch.tensor([[0, 1], [2, 3], [3, 0]])
    a = user.compare(X, pairs, generator=_gen(13))
    b = user.compare_values(h(X), pairs, generator=_gen(13))
    assert torch.equal(a.comparisons, b.comparisons)


def test_bad_inputs():
    with pytest.raises(InputDataError):
        SimulatedUser(_sum_utility, "gumbel")
    with pytest.raises(InputDataError):
        SimulatedUser(_sum_utility, "probit", 0.0)
    with pytest.raises(InputDataError):
        SimulatedUser(_sum_utility, mistake_probability=1.5)
    with pytest.raises(InputDataError):
        SimulatedUser(_sum_utility, tie_tolerance=-1.0)
    with pytest.raises(InputDataError):
        SimulatedUser("not callable")  # type: ignore[arg-type]
    user = SimulatedUser(_sum_utility, "deterministic")
    X = torch.rand(4, 2, dtype=DT)
    with pytest.raises(InputDataError):
        user.compare(X, torch.tensor([[0, 4]]))
    with pytest.raises(InputDataError):
        user.compare(X, torch.tensor([[0.0, 1.0]]))
    with pytest.raises(InputDataError):
        user.compare(X, torch.tensor([0, 1]))
    with pytest.raises(InputDataError):
        user.compare(
            torch.tensor([[float("nan"), 0.0], [0.0, 0.0]], dtype=DT),
            torch.tensor([[0, 1]]),
        )
    with pytest.raises(InputDataError):
        user.compare(X.expand(3, 4, 2), torch.zeros(2, 1, 2, dtype=torch.long))
    with pytest.raises(InputDataError):
        user.compare(torch.rand(4, dtype=DT), torch.tensor([[0, 1]]))
    batched = user.compare(X.expand(2, 4, 2), torch.tensor([[0, 1]]))
    with pytest.raises(InputDataError):
        batched.preferences()


def test_user_coactive_rule_and_float32_warning():
    from prefopt.exceptions import InputDataWarning, UnsupportedError
    from prefopt.simulation import GradientFeedback

    h = hartmann(3)
    user = SimulatedUser(h, coactive=GradientFeedback(h, h.bounds))
    assert user.link == "probit"
    X = torch.rand(2, 5, 3, dtype=DT, generator=_gen(14))
    fb = user.suggest(X, generator=_gen(15))
    assert torch.equal(fb.suggested, GradientFeedback(h, h.bounds)(X).suggested)
    with pytest.raises(UnsupportedError):
        SimulatedUser(h).suggest(X)
    with pytest.warns(InputDataWarning):
        user.compare_values(torch.rand(3), torch.tensor([[0, 1]]), generator=_gen(0))


def _answer_frequencies(user, delta, n=20000, seed=0):
    values = torch.stack([delta, torch.zeros_like(delta)], -1)  # k = 2 per batch row
    values = values.unsqueeze(-2).expand(delta.shape[0], n, 2).reshape(-1, 2)
    pairs = torch.tensor([[0, 1]])
    comps, answers = user.answer_values(
        values, pairs, generator=torch.Generator().manual_seed(seed)
    )
    first = (comps[..., 0, 0] == 0).reshape(delta.shape[0], n)
    answers = answers[..., 0].reshape(delta.shape[0], n)
    return first, answers


@pytest.mark.parametrize("link", ["probit", "logistic"])
def test_ties_and_grades_follow_the_answer_likelihood(link):
    from prefopt.models.ordinal import AnswerLikelihood

    c, band, cut = 0.5, 0.3, 0.9
    user = SimulatedUser(lambda v: v, link=link, noise=c, band=band, grade_cut=cut)
    delta = torch.tensor([-1.0, 0.0, 0.4, 1.5], dtype=torch.float64)
    first, answers = _answer_frequencies(user, delta)
    lik = AnswerLikelihood(link, noise=c, band=band, grade_gap=cut - band)
    z = delta / lik.scale(torch.zeros(4, dtype=torch.long))
    for answer in (AnswerType.TIE, AnswerType.SLIGHT, AnswerType.CLEAR):
        row = lik.bind(torch.full((4,), int(answer)), torch.zeros(4, dtype=torch.long),
                       torch.zeros(4, dtype=torch.long))
        expected = row.link_terms(z)[0].exp()
        seen = ((answers == answer) & (first | (answers == AnswerType.TIE))).double().mean(-1)
        torch.testing.assert_close(seen, expected.detach(), rtol=0, atol=0.015)


def test_labels_follow_their_thresholds_and_noise():
    user = SimulatedUser(lambda v: v, label_thresholds=[-0.5, 0.5], label_noise=0.4)
    values = torch.tensor([[-1.0, 0.0, 0.7]], dtype=torch.float64).expand(20000, 3)
    levels = user.label_values(values, generator=torch.Generator().manual_seed(1))
    nd = torch.special.ndtr
    v = values[0]
    expected = torch.stack(
        [nd((-0.5 - v) / 0.4), nd((0.5 - v) / 0.4) - nd((-0.5 - v) / 0.4), 1 - nd((0.5 - v) / 0.4)]
    )  # levels x items
    seen = torch.stack([(levels == k).double().mean(0) for k in range(3)])
    torch.testing.assert_close(seen, expected, rtol=0, atol=0.015)


def test_a_batched_answer_call_equals_a_loop_of_runs():
    user = SimulatedUser(lambda v: v, noise=0.2, band=0.1, grade_cut=0.5)
    g = torch.Generator().manual_seed(2)
    values = torch.rand(3, 5, dtype=torch.float64, generator=g)
    pairs = torch.tensor([[0, 1], [2, 3], [4, 0]])
    comps, answers = user.answer_values(values, pairs, generator=torch.Generator().manual_seed(3))
    loop = torch.Generator().manual_seed(3)
    for r in range(3):
        c, a = user.answer_values(values[r], pairs, generator=loop)
        assert torch.equal(c, comps[r]) and torch.equal(a, answers[r])


def test_the_deterministic_user_ties_inside_the_band_only():
    user = SimulatedUser(lambda v: v, link="deterministic", band=0.2)
    values = torch.tensor([[0.0, 0.1, 0.5]], dtype=torch.float64)
    comps, answers = user.answer_values(values, torch.tensor([[0, 1], [2, 0], [0, 2]]))
    assert answers.tolist() == [[int(AnswerType.TIE), 0, 0]]
    assert comps[0, 1:].tolist() == [[2, 0], [2, 0]]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"band": -0.1},
        {"band": 0.5, "grade_cut": 0.4},
        {"label_thresholds": [1.0, 0.0]},
        {"label_noise": -1.0},
    ],
)
def test_bad_answer_models_raise_input_data_error(kwargs):
    with pytest.raises(InputDataError):
        SimulatedUser(lambda v: v, **kwargs)
