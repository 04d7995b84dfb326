"""Interval likelihoods of ties, graded answers and ordinal labels."""

from __future__ import annotations

import pytest
import torch

from prefopt.data import AnswerType
from prefopt.exceptions import InputDataError
from prefopt.models.likelihoods import LogisticLikelihood, ProbitLikelihood
from prefopt.models.ordinal import AnswerLikelihood

f64 = torch.float64
LINKS = ("probit", "logistic")
PAIR_ANSWERS = (AnswerType.STRICT, AnswerType.TIE, AnswerType.SLIGHT, AnswerType.CLEAR)


def _lik(link: str, **kw: object) -> AnswerLikelihood:
    opts: dict = dict(band=0.4, grade_gap=0.7, thresholds=[-1.0, 0.2, 1.5], label_noise=0.6)
    opts.update(kw)
    return AnswerLikelihood(link, noise=0.5, **opts)


def _rows(answer: AnswerType, m: int, level: int = 0) -> tuple[torch.Tensor, ...]:
    answers = torch.full((m,), int(answer))
    return answers, torch.full((m,), level), torch.zeros(m, dtype=torch.long)


def _all_rows(m: int) -> list[tuple[AnswerType, int]]:
    return [(a, 0) for a in PAIR_ANSWERS] + [(AnswerType.LABEL, k) for k in range(4)]


@pytest.mark.parametrize("link", LINKS)
def test_derivatives_match_autograd_and_finite_differences(link):
    lik = _lik(link)
    z = torch.linspace(-6.0, 6.0, 25, dtype=f64)
    for answer, level in _all_rows(25):
        row = lik.bind(*_rows(answer, 25, level))
        zz = z.clone().requires_grad_(True)
        log_p, g1, g2 = row.link_terms(zz)
        (d1,) = torch.autograd.grad(log_p.sum(), zz, create_graph=True)
        (d2,) = torch.autograd.grad(d1.sum(), zz)
        torch.testing.assert_close(g1.detach(), d1.detach(), rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(g2.detach(), -d2, rtol=1e-7, atol=1e-9)
        h = 1e-5
        lp = lambda x, row=row: row.link_terms(x)[0].detach()  # noqa: E731
        fd1 = (lp(z + h) - lp(z - h)) / (2 * h)
        fd2 = (lp(z + h) - 2 * lp(z) + lp(z - h)) / h**2
        torch.testing.assert_close(g1.detach(), fd1, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(g2.detach(), -fd2, rtol=1e-3, atol=1e-3)
        curv, d_curv = row.curvature_terms(z)
        c = lambda x, row=row: row.curvature_terms(x)[0]  # noqa: E731
        fd_c = (c(z + h) - c(z - h)) / (2 * h)
        torch.testing.assert_close(curv, g2.detach(), rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(d_curv, fd_c, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("link", LINKS)
def test_probabilities_over_all_outcomes_sum_to_one(link):
    lik = _lik(link)
    z = torch.linspace(-8.0, 8.0, 41, dtype=f64)
    m = z.numel()

    def p(answer: AnswerType, zz: torch.Tensor, level: int = 0) -> torch.Tensor:
        return lik.bind(*_rows(answer, m, level)).link_terms(zz)[0].exp()

    graded = p(AnswerType.CLEAR, z) + p(AnswerType.SLIGHT, z) + p(AnswerType.TIE, z)
    graded = graded + p(AnswerType.SLIGHT, -z) + p(AnswerType.CLEAR, -z)
    ties = p(AnswerType.STRICT, z) + p(AnswerType.TIE, z) + p(AnswerType.STRICT, -z)
    labels = sum(p(AnswerType.LABEL, z, k) for k in range(lik.num_levels))
    for total in (graded, ties, labels):
        torch.testing.assert_close(total, torch.ones_like(z), rtol=0, atol=1e-12)


@pytest.mark.parametrize("link", LINKS)
def test_every_row_is_log_concave_and_finite_at_extremes(link):
    for kw in ({}, {"band": 1e-6}, {"band": 50.0, "grade_gap": 100.0}):
        lik = _lik(link, **kw)
        z = torch.cat([torch.linspace(-40.0, 40.0, 81, dtype=f64), torch.tensor([-1e4, 1e4])])
        for answer, level in _all_rows(z.numel()):
            log_p, g1, g2 = lik.bind(*_rows(answer, z.numel(), level)).link_terms(z)
            assert torch.isfinite(log_p).all() and torch.isfinite(g1).all()
            assert torch.isfinite(g2).all() and (g2 >= 0).all()
            assert (log_p <= 1e-15).all()


@pytest.mark.parametrize("link", LINKS)
def test_zero_band_gives_exactly_the_strict_link_and_drops_ties(link):
    base = ProbitLikelihood(0.5) if link == "probit" else LogisticLikelihood(0.5)
    lik = AnswerLikelihood(link, noise=0.5)
    z = torch.linspace(-30.0, 30.0, 61, dtype=f64)
    row = lik.bind(*_rows(AnswerType.STRICT, z.numel()))
    for ours, theirs in zip(row.link_terms(z), base.link_terms(z)):
        assert torch.equal(ours, theirs)
    tie = lik.bind(*_rows(AnswerType.TIE, z.numel()))
    assert all(bool((t == 0).all()) for t in tie.link_terms(z))
    assert not bool(tie.active.any())
    torch.testing.assert_close(
        lik.scale(torch.zeros(3, dtype=torch.long)), base.scale(torch.zeros(3, dtype=torch.long))
    )


def test_rao_kupper_and_ordered_probit_match_their_closed_forms():
    d = torch.linspace(-3.0, 3.0, 13, dtype=f64)
    m = d.numel()
    eta, c = 0.4, 0.5
    logistic = AnswerLikelihood("logistic", noise=c, band=eta * c)  # z = d / c, t = eta
    z = d / c
    p_tie = logistic.bind(*_rows(AnswerType.TIE, m)).link_terms(z)[0].exp()
    p_win = logistic.bind(*_rows(AnswerType.STRICT, m)).link_terms(z)[0].exp()
    torch.testing.assert_close(p_win, torch.sigmoid(z - eta))
    torch.testing.assert_close(p_tie, 1 - torch.sigmoid(z - eta) - torch.sigmoid(-z - eta))
    tau, s = 0.3, 2**0.5 * c
    probit = AnswerLikelihood("probit", noise=c, band=tau)
    p_tie = probit.bind(*_rows(AnswerType.TIE, m)).link_terms(d / s)[0].exp()
    nd = torch.special.ndtr
    torch.testing.assert_close(p_tie, nd((tau - d) / s) - nd((-tau - d) / s))


def test_thresholds_stay_ordered_for_any_raw_value():
    lik = _lik("probit")
    with torch.no_grad():
        lik.raw_steps.fill_(-30.0)
        lik.raw_first.fill_(5.0)
    b = lik.thresholds
    assert bool((b[1:] > b[:-1]).all())


@pytest.mark.parametrize(
    "kwargs",
    [
        {"band": -0.1},
        {"band": float("nan")},
        {"thresholds": [0.0, -1.0]},
        {"thresholds": [0.0, 0.0]},
        {"thresholds": [0.0, float("inf")]},
        {"label_noise": 0.0, "thresholds": [0.0]},
        {"grade_gap": 0.5},
        {"link": "cauchy"},
    ],
)
def test_bad_hyperparameters_raise_input_data_error(kwargs):
    with pytest.raises(InputDataError):
        AnswerLikelihood(**kwargs)


def test_rows_the_likelihood_cannot_score_raise_input_data_error():
    lik = AnswerLikelihood(band=0.1, thresholds=[0.0, 1.0])
    with pytest.raises(InputDataError, match="levels"):
        lik.bind(*_rows(AnswerType.LABEL, 2, level=3))
    with pytest.raises(InputDataError, match="grade"):
        lik.bind(*_rows(AnswerType.SLIGHT, 2))
    with pytest.raises(InputDataError, match="thresholds"):
        AnswerLikelihood().bind(*_rows(AnswerType.LABEL, 2))

