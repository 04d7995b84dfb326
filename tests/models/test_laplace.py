from __future__ import annotations

import pytest
import torch

from prefopt.models import laplace
from prefopt.models.likelihoods import LogisticLikelihood, ProbitLikelihood


def _problem(n=25, m=30, d=2, ls=0.2, var=1.0, nugget=1e-6, seed=0, batch=()):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(*batch, n, d, generator=g, dtype=torch.float64)
    K = var * torch.exp(-0.5 * torch.cdist(X, X) ** 2 / ls**2)
    K = K + nugget * torch.eye(n, dtype=torch.float64)
    first = torch.randint(0, n, (*batch, m), generator=g)
    offset = torch.randint(1, n, (*batch, m), generator=g)
    comps = torch.stack([first, (first + offset) % n], dim=-1)
    return K, comps


def _dense_A(comps, n, scale):
    m = comps.shape[-2]
    A = torch.zeros(*comps.shape[:-1], n, dtype=torch.float64)
    A.scatter_(-1, comps[..., :1], 1.0)
    A.scatter_add_(-1, comps[..., 1:], -torch.ones(*comps.shape[:-1], 1, dtype=torch.float64))
    assert A.shape[-2] == m
    return A / scale.unsqueeze(-1)


def _dense_solution(K, A, lik, w):
    """Independent dense computation: Newton in f-space with explicit K^-1."""
    n = K.shape[-1]
    f = torch.zeros(n, dtype=torch.float64)
    Kinv = torch.linalg.inv(K)
    for _ in range(200):
        _, g1, g2 = lik.link_terms(A @ f)
        grad = -Kinv @ f + A.T @ (w * g1)
        H = Kinv + A.T @ torch.diag(w * g2) @ A
        f = f + torch.linalg.solve(H, grad)
        if grad.abs().max() < 1e-13:
            break
    _, _, g2 = lik.link_terms(A @ f)
    cov = torch.linalg.inv(Kinv + A.T @ torch.diag(w * g2) @ A)
    return f, cov


@pytest.mark.parametrize("lik", [ProbitLikelihood(noise=0.5), LogisticLikelihood(noise=0.3)])
def test_mode_and_moments_match_dense_newton(lik):
    K, comps = _problem()
    n, m = K.shape[-1], comps.shape[-2]
    scale = lik.scale(torch.zeros(m, dtype=torch.long))
    w = torch.ones(m, dtype=torch.float64)
    obs = laplace.PairObservations(comps, scale)
    state = laplace.find_mode(obs.gram(K), lik, w)
    mean, cov = laplace.posterior_moments(state, obs.cross(K), K)
    f_ref, cov_ref = _dense_solution(K, _dense_A(comps, n, scale), lik, w)
    assert state.converged
    assert torch.allclose(mean, f_ref, atol=1e-9, rtol=1e-8)
    assert torch.allclose(cov, cov_ref, atol=1e-9, rtol=1e-7)


def test_gradient_of_log_posterior_at_mode_is_tiny():
    K, comps = _problem(n=40, m=60)
    lik = ProbitLikelihood(noise=0.1)
    m = comps.shape[-2]
    scale = lik.scale(torch.zeros(m, dtype=torch.long))
    w = torch.ones(m, dtype=torch.float64)
    obs = laplace.PairObservations(comps, scale)
    state = laplace.find_mode(obs.gram(K), lik, w)
    f_hat, _ = laplace.posterior_moments(state, obs.cross(K), K)
    A = _dense_A(comps, K.shape[-1], scale)
    grad = -torch.linalg.solve(K, f_hat) + A.T @ (w * lik.link_terms(A @ f_hat)[1])
    assert grad.abs().max() < 1e-8


def test_dense_and_pair_observations_agree():
    K, comps = _problem()
    lik = LogisticLikelihood(noise=0.2)
    m = comps.shape[-2]
    scale = lik.scale(torch.zeros(m, dtype=torch.long))
    w = torch.ones(m, dtype=torch.float64)
    pair = laplace.PairObservations(comps, scale)
    dense = laplace.DenseObservations(
        _dense_A(comps, K.shape[-1], torch.ones(m, dtype=torch.float64)), scale
    )
    assert torch.allclose(pair.gram(K), dense.gram(K), atol=1e-12)
    f = torch.randn(K.shape[-1], dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(pair.apply(f), dense.apply(f), atol=1e-12)
    s1 = laplace.find_mode(pair.gram(K), lik, w)
    s2 = laplace.find_mode(dense.gram(K), lik, w)
    assert torch.allclose(s1.beta, s2.beta, atol=1e-10)


def test_batch_equals_loop_and_padding_is_inert():
    K, comps = _problem(batch=(3,), m=20)
    lik = ProbitLikelihood(noise=0.3)
    w = torch.ones(3, 20, dtype=torch.float64)
    w[1, 15:] = 0.0  # padding rows in run 1
    scale = lik.scale(torch.zeros(3, 20, dtype=torch.long))
    obs = laplace.PairObservations(comps, scale)
    state = laplace.find_mode(obs.gram(K), lik, w)
    mean, cov = laplace.posterior_moments(state, obs.cross(K), K)
    for b in range(3):
        keep = w[b] > 0
        ob = laplace.PairObservations(comps[b, keep], scale[b, keep])
        sb = laplace.find_mode(ob.gram(K[b]), lik, w[b, keep])
        mb, cb = laplace.posterior_moments(sb, ob.cross(K[b]), K[b])
        assert torch.allclose(mean[b], mb, atol=1e-10)
        assert torch.allclose(cov[b], cb, atol=1e-10)
    ev = laplace.log_evidence(obs.gram(K), state, lik, w)
    assert ev.shape == (3,) and torch.isfinite(ev).all()


@pytest.mark.parametrize("ls", [1e-3, 1e-1, 1e1, 1e3])
@pytest.mark.parametrize("noise", [1e-4, 1e-2, 1.0, 10.0])
@pytest.mark.parametrize("link", [ProbitLikelihood, LogisticLikelihood])
@pytest.mark.parametrize("reuse", [500, 0])  # 0: the large-m path (float32 directions)
def test_newton_converges_over_extreme_hyperparameters(ls, noise, link, reuse):
    K, comps = _problem(n=30, m=45, ls=ls, nugget=1e-8)
    lik = link(noise=noise)
    m = comps.shape[-2]
    w = torch.ones(m, dtype=torch.float64)
    obs = laplace.PairObservations(comps, lik.scale(torch.zeros(m, dtype=torch.long)))
    M = obs.gram(K)
    state = laplace.find_mode(M, lik, w, reuse_factor_above=reuse)
    assert state.chol.dtype == torch.float64
    mean, cov = laplace.posterior_moments(state, obs.cross(K), K)
    assert state.converged
    assert torch.isfinite(mean).all() and torch.isfinite(cov).all()
    resid = w * lik.link_terms(state.z)[1] - state.beta
    assert resid.abs().max() <= 1e-6 * (1 + state.beta.abs().max())
    assert torch.isfinite(laplace.log_evidence(M, state, lik, w)).all()


def test_newton_converges_with_1000_duplicated_points():
    g = torch.Generator().manual_seed(3)
    base = torch.rand(10, 2, generator=g, dtype=torch.float64)
    X = base.repeat(100, 1)  # 1000 points, each location 100 times
    K = torch.exp(-0.5 * torch.cdist(X, X) ** 2 / 0.3**2)  # singular without a nugget
    first = torch.randint(0, 1000, (400,), generator=g)
    comps = torch.stack(
        [first, (first + 1 + torch.randint(0, 998, (400,), generator=g)) % 1000], -1
    )
    lik = ProbitLikelihood(noise=0.05)
    w = torch.ones(400, dtype=torch.float64)
    obs = laplace.PairObservations(comps, lik.scale(torch.zeros(400, dtype=torch.long)))
    state = laplace.find_mode(obs.gram(K), lik, w)
    mean, _ = laplace.posterior_moments(state, obs.cross(K[:, :10]), K[:10, :10])
    assert state.converged and torch.isfinite(mean).all()
    # duplicates share one latent value
    full, _ = laplace.posterior_moments(state, obs.cross(K), K)
    assert torch.allclose(full.view(100, 10), full[:10].expand(100, 10), atol=1e-8)


def test_warm_start_reaches_the_same_mode_in_fewer_steps():
    K, comps = _problem(n=30, m=40)
    lik = ProbitLikelihood(noise=0.05)
    w = torch.ones(40, dtype=torch.float64)
    obs = laplace.PairObservations(comps, lik.scale(torch.zeros(40, dtype=torch.long)))
    M = obs.gram(K)
    cold = laplace.find_mode(M, lik, w)
    warm = laplace.find_mode(M, lik, w, init=cold.beta)
    assert warm.num_iter <= 2 and torch.allclose(warm.beta, cold.beta, atol=1e-10)


@pytest.mark.parametrize("lik", [ProbitLikelihood(noise=0.3), LogisticLikelihood(noise=0.2)])
def test_analytic_evidence_gradient_matches_autograd_and_finite_differences(lik):
    g = torch.Generator().manual_seed(0)
    n, m = 25, 30
    X = torch.rand(n, 2, generator=g, dtype=torch.float64)
    first = torch.randint(0, n, (m,), generator=g)
    comps = torch.stack([first, (first + torch.randint(1, n, (m,), generator=g)) % n], -1)
    w = torch.ones(m, dtype=torch.float64)
    w[::6] = 0.0  # padding rows

    def gram(theta):
        K = theta[1] * torch.exp(-0.5 * torch.cdist(X, X) ** 2 / theta[0] ** 2)
        K = K + 1e-6 * torch.eye(n, dtype=torch.float64)
        obs = laplace.PairObservations(comps, lik.scale(torch.zeros(m, dtype=torch.long)))
        return obs.gram(K)

    theta = torch.tensor([0.3, 1.5], dtype=torch.float64, requires_grad=True)
    value, state = laplace.laplace_evidence(gram(theta), lik, w)
    (analytic,) = torch.autograd.grad(value, theta)
    M = gram(theta)
    auto_state = laplace.differentiable_state(M, state, lik, w)
    (auto,) = torch.autograd.grad(laplace.log_evidence(M, auto_state, lik, w), theta)
    assert torch.allclose(analytic, auto, rtol=1e-8, atol=1e-10)
    eps = 1e-6
    for i in range(2):
        up, down = theta.detach().clone(), theta.detach().clone()
        up[i] += eps
        down[i] -= eps
        fd = (
            laplace.laplace_evidence(gram(up), lik, w)[0]
            - laplace.laplace_evidence(gram(down), lik, w)[0]
        ) / (2 * eps)
        assert abs(fd.item() - analytic[i].item()) < 1e-5 * max(1.0, abs(fd.item()))


def _padded_probit_problem(batch):
    """``(M, likelihood, weights)``: 40 probit comparisons, every 7th a padding row."""
    K, comps = _problem(n=30, m=40, batch=batch)
    lik = ProbitLikelihood(noise=0.05)
    w = torch.ones(*batch, 40, dtype=torch.float64)
    w[..., ::7] = 0.0  # padding rows
    obs = laplace.PairObservations(comps, lik.scale(torch.zeros(40, dtype=torch.long)))
    return obs.gram(K), lik, w


@pytest.mark.parametrize("batch", [(), (1,), (3,)])
def test_chord_steps_from_a_previous_mode_reach_the_same_mode(batch):
    M, lik, w = _padded_probit_problem(batch)
    old = laplace.find_mode(M, lik, w)
    assert old.gram is not None
    for factor in (1.02, 1.5, 20.0):  # nearby (chord converges) to far (Newton takes over)
        M_new = factor * M
        # both paths stop at the default tolerance 1e-10: compare with a tighter mode
        exact = laplace.find_mode(M_new, lik, w, init=old.beta, tol=1e-14)
        chord = laplace.find_mode(M_new, lik, w, init=old.beta, previous=old)
        assert chord.converged
        assert torch.allclose(chord.beta, exact.beta, rtol=0, atol=1e-10)
        assert torch.allclose(chord.chol, exact.chol, rtol=1e-8, atol=1e-10)
    nearby = laplace.find_mode(1.02 * M, lik, w, init=old.beta, previous=old)
    assert nearby.num_iter == 1  # converged by chord steps alone: no Newton step
    # a previous state of another shape is ignored
    other = laplace.find_mode(M[..., :20, :20], lik, w[..., :20])
    same = laplace.find_mode(M, lik, w, init=old.beta, previous=other)
    assert torch.allclose(same.beta, old.beta, atol=1e-10)


@pytest.mark.parametrize("batch", [(), (3,)])
def test_the_previous_problem_itself_reuses_its_factor(batch, monkeypatch):
    M, lik, w = _padded_probit_problem(batch)
    old = laplace.find_mode(M, lik, w)
    calls = []
    factor = laplace._cholesky_B
    monkeypatch.setattr(laplace.solver, "_cholesky_B", lambda *a: calls.append(1) or factor(*a))
    again = laplace.find_mode(M.clone(), lik, w, init=old.beta, previous=old)
    assert not calls and again.chol is old.chol  # no factorization
    assert torch.equal(again.beta, old.beta) and torch.equal(again.z, old.z)
    assert torch.equal(again.sqrt_lam, old.sqrt_lam)
    # any change of the problem factorizes again
    nearby = laplace.find_mode(M * (1 + 1e-12), lik, w, init=old.beta, previous=old)
    assert calls and torch.allclose(nearby.chol, old.chol, atol=1e-10)


@pytest.mark.parametrize("batch", [(), (3,)])
def test_reusing_the_newton_factor_reaches_the_same_mode_with_fewer_factorizations(batch):
    M, lik, w = _padded_probit_problem(batch)
    exact = laplace.find_mode(M, lik, w, tol=1e-14, reuse_factor_above=10**9)
    plain = laplace.find_mode(M, lik, w, reuse_factor_above=10**9)
    reuse = laplace.find_mode(M, lik, w, reuse_factor_above=0)  # on for any m
    assert reuse.converged and reuse.num_iter < plain.num_iter
    assert torch.allclose(reuse.beta, exact.beta, rtol=0, atol=1e-10)
    # both modes are within tol of the exact one; the factor follows z = M beta
    assert torch.allclose(reuse.chol, exact.chol, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("batch", [(), (3,)])
def test_float32_newton_directions_reach_the_float64_mode(batch, monkeypatch):
    M, lik, w = _padded_probit_problem(batch)
    low = []
    factor = laplace._cholesky_B_low
    monkeypatch.setattr(
        laplace.solver, "_cholesky_B_low", lambda *a: low.append(factor(*a)) or low[-1]
    )
    exact = laplace.find_mode(M, lik, w, tol=1e-14, reuse_factor_above=10**9)
    assert not low  # below reuse_factor_above every factor is float64
    mixed = laplace.find_mode(M, lik, w, reuse_factor_above=0)
    assert low and all(f is not None and f.dtype == torch.float32 for f in low)
    assert mixed.converged
    resid = w * lik.link_terms(mixed.z)[1] - mixed.beta
    assert resid.abs().max() <= 1e-10 * (1 + mixed.beta.abs().max())
    assert torch.allclose(mixed.beta, exact.beta, rtol=0, atol=1e-10)
    # the state's factor is the float64 one at the returned mode
    assert mixed.chol.dtype == torch.float64
    assert torch.equal(mixed.chol, laplace._cholesky_B(M, mixed.sqrt_lam))


def test_float32_factor_solves_in_float64_and_is_refused_when_inaccurate():
    M, _, _ = _padded_probit_problem(())
    s = torch.rand(40, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    L64, L32 = laplace._cholesky_B(M, s), laplace._cholesky_B_low(M, s)
    assert L32 is not None and L32.dtype == torch.float32
    rhs = torch.randn(40, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    x64, x32 = laplace.chol_solve(rhs, L64), laplace.chol_solve(rhs, L32)
    assert x32.dtype == torch.float64
    assert (x32 - x64).norm() <= laplace._LOW_PRECISION_ERROR * x64.norm()
    # trace(B) * eps32 above the bound (a huge curvature): no float32 factor
    assert laplace._cholesky_B_low(M, 1e4 * s) is None
    # not positive definite in float32: no factor either
    assert laplace._cholesky_B_low(-M, s) is None


@pytest.mark.parametrize("batch", [(), (3,)])
def test_bordered_factor_of_appended_comparisons_is_the_exact_factor(batch):
    M, lik, w = _padded_probit_problem(batch)
    m0 = 33
    old = laplace.find_mode(M[..., :m0, :m0], lik, w[..., :m0])
    init = torch.cat([old.beta, torch.zeros(*batch, 40 - m0, dtype=torch.float64)], -1)
    ext = laplace._bordered(old, M, lik, w, init)
    assert ext is not None and ext.chol.shape == M.shape
    # the Cholesky factor of I + S M S with the old rows' curvature and the new rows' at init
    z = (M @ init.unsqueeze(-1)).squeeze(-1)
    s_new = (w * lik.link_terms(z)[2]).sqrt()[..., m0:]
    assert torch.equal(ext.sqrt_lam[..., :m0], old.sqrt_lam)
    assert torch.allclose(ext.sqrt_lam[..., m0:], s_new, rtol=1e-12, atol=0)
    assert torch.allclose(ext.chol, laplace._cholesky_B(M, ext.sqrt_lam), rtol=0, atol=1e-12)
    # nothing appended, or shapes that do not fit: no border
    assert laplace._bordered(old, M[..., :m0, :m0], lik, w[..., :m0], old.beta) is None


@pytest.mark.parametrize("batch", [(), (1,), (3,)])
@pytest.mark.parametrize("m0", [30, 39])
def test_appended_comparisons_reach_the_same_mode_from_the_bordered_factor(batch, m0, monkeypatch):
    M, lik, w = _padded_probit_problem(batch)
    old = laplace.find_mode(M[..., :m0, :m0], lik, w[..., :m0])
    init = torch.cat([old.beta, torch.zeros(*batch, 40 - m0, dtype=torch.float64)], -1)
    exact = laplace.find_mode(M, lik, w, tol=1e-14)
    calls = []
    factor = laplace._cholesky_B
    monkeypatch.setattr(laplace.solver, "_cholesky_B", lambda *a: calls.append(1) or factor(*a))
    laplace.find_mode(M, lik, w, init=init)
    newton = len(calls)
    calls.clear()
    warm = laplace.find_mode(M, lik, w, init=init, previous=old)
    assert warm.converged
    assert torch.allclose(warm.beta, exact.beta, rtol=0, atol=1e-10)
    if m0 == 39:  # one answer appended: chord steps replace a Newton step
        assert len(calls) < newton
    # a previous state that does not match (other hyperparameters) costs work, not accuracy
    other = laplace.find_mode(5.0 * M[..., :m0, :m0], lik, w[..., :m0])
    far = laplace.find_mode(M, lik, w, init=init, previous=other)
    assert far.converged and torch.allclose(far.beta, exact.beta, rtol=0, atol=1e-10)


def test_a_batch_of_one_takes_the_single_problem_path_to_the_same_mode():
    """A batch of one runs the Python-float tests of a single problem: same iterates."""
    M, lik, w = _padded_probit_problem(())
    m0 = 35
    old = laplace.find_mode(M[:m0, :m0], lik, w[:m0])
    init = torch.cat([old.beta, torch.zeros(40 - m0, dtype=torch.float64)])
    one = laplace.LaplaceState(
        old.beta[None], old.z[None], old.sqrt_lam[None], old.chol[None], gram=old.gram[None]
    )
    for kwargs, kwargs1 in [
        ({}, {}),  # Newton from zero
        ({"reuse_factor_above": 0}, {"reuse_factor_above": 0}),  # with chord steps
        ({"init": init, "previous": old}, {"init": init[None], "previous": one}),  # bordered
    ]:
        single = laplace.find_mode(M, lik, w, **kwargs)
        batched = laplace.find_mode(M[None], lik, w[None], **kwargs1)
        assert batched.beta.shape == (1, 40) and batched.num_iter == single.num_iter
        # (batched and unbatched BLAS kernels round differently)
        assert torch.allclose(batched.beta[0], single.beta, rtol=0, atol=1e-12)
        assert torch.allclose(batched.chol[0], single.chol, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("batch", [(), (3,)])
def test_whitening_in_the_right_hand_sides_memory_equals_the_plain_solve(batch):
    M, lik, w = _padded_probit_problem(batch)
    state = laplace.find_mode(M, lik, w)
    gen = torch.Generator().manual_seed(3)
    rhs = torch.randn(*batch, 40, 7, dtype=torch.float64, generator=gen)
    plain = laplace.whiten(state, rhs)
    assert not torch.equal(plain, rhs)  # the default leaves rhs alone
    expected = torch.linalg.solve_triangular(state.chol, rhs, upper=False)
    assert torch.allclose(plain, expected, rtol=1e-12, atol=1e-12)
    work = rhs.clone()
    inplace = laplace.whiten(state, work, overwrite_rhs=True)
    assert inplace is work and torch.allclose(inplace, plain, rtol=1e-12, atol=1e-14)
    # in the autograd graph: an intermediate is overwritten, with the plain solve's
    # gradient; a leaf that needs a gradient never is
    leaf = rhs.clone().requires_grad_(True)
    graph = leaf * 1.0
    out = laplace.whiten(state, graph, overwrite_rhs=True)
    assert out is graph and torch.allclose(out, plain, rtol=1e-12, atol=1e-14)
    weights = torch.randn(rhs.shape, dtype=torch.float64, generator=gen)
    (grad,) = torch.autograd.grad((out * weights).sum(), leaf)
    other = rhs.clone().requires_grad_(True)
    ref = torch.linalg.solve_triangular(state.chol, other, upper=False)
    (expected_grad,) = torch.autograd.grad((ref * weights).sum(), other)
    assert torch.allclose(grad, expected_grad, rtol=1e-12, atol=1e-13)
    kept = laplace.whiten(state, leaf, overwrite_rhs=True)
    assert kept is not leaf and torch.equal(leaf.detach(), rhs)
    assert torch.allclose(kept, plain, rtol=1e-12, atol=1e-14)


def test_in_place_whitening_differentiates_in_the_factor_too():
    gen = torch.Generator().manual_seed(4)
    A = torch.randn(6, 6, dtype=torch.float64, generator=gen)
    U0 = torch.linalg.cholesky(A @ A.T + 6 * torch.eye(6, dtype=torch.float64), upper=True)
    R0 = torch.randn(6, 4, dtype=torch.float64, generator=gen)

    def in_place(U: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        return laplace._WhitenInPlace.apply(U.triu(), R * 1.0)

    args = (U0.clone().requires_grad_(True), R0.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(in_place, args)
    assert torch.autograd.gradgradcheck(in_place, args)
    plain = torch.linalg.solve_triangular(U0.mT, R0, upper=False)
    assert torch.allclose(in_place(*args), plain, rtol=1e-13, atol=1e-14)
