"""Preference GP: log-posterior derivatives, Laplace mode vs scipy, prediction, evidence."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from services.learner.kernels import SquaredExponentialARD
from services.learner.likelihoods import LogisticLink, ProbitLink
from services.learner.preference_gp import (
    Comparisons,
    laplace_fit,
    log_evidence_gradient,
    neg_log_posterior,
)
from shared.errors import InputError

LINKS = [ProbitLink(0.1), LogisticLink(0.1)]


def random_problem(
    seed: int, n: int = 12, m: int = 20, d: int = 3
) -> tuple[np.ndarray, SquaredExponentialARD, Comparisons]:
    rng = np.random.default_rng(seed)
    X = rng.random((n, d))
    kern = SquaredExponentialARD(0.4, tuple(rng.uniform(0.2, 0.6, d)), 1e-5)
    pairs = [tuple(int(v) for v in rng.choice(n, 2, replace=False)) for _ in range(m)]
    weights = rng.uniform(0.5, 1.5, m)
    return X, kern, Comparisons.from_pairs(pairs, weights)


@pytest.mark.parametrize("link", LINKS)
def test_gradient_and_hessian_finite_differences(link: ProbitLink | LogisticLink) -> None:
    X, kern, comps = random_problem(0)
    K = kern.gram(X)
    f = np.asarray(np.random.default_rng(1).normal(0.0, 0.3, size=X.shape[0]), dtype=float)
    _, g, H = neg_log_posterior(f, K=K, comparisons=comps, link=link)
    h = 1e-6
    n = X.shape[0]
    g_fd = np.empty(n)
    H_fd = np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        vp, gp, _ = neg_log_posterior(f + e, K=K, comparisons=comps, link=link)
        vm, gm, _ = neg_log_posterior(f - e, K=K, comparisons=comps, link=link)
        g_fd[i] = (vp - vm) / (2 * h)
        H_fd[:, i] = (gp - gm) / (2 * h)
    scale = np.max(np.abs(g))
    np.testing.assert_allclose(g, g_fd, atol=1e-6 * scale)
    np.testing.assert_allclose(H, H_fd, rtol=1e-5, atol=1e-5 * np.max(np.abs(H)))
    np.testing.assert_allclose(H, H.T)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("link", LINKS)
def test_laplace_mode_matches_scipy(seed: int, link: ProbitLink | LogisticLink) -> None:
    X, kern, comps = random_problem(seed, n=15, m=30)
    K = kern.gram(X)
    post = laplace_fit(K, comps, link)
    assert post.converged
    res = minimize(
        lambda f: neg_log_posterior(f, K=K, comparisons=comps, link=link)[:2],
        np.zeros(X.shape[0]),
        jac=True,
        method="BFGS",
        options={"gtol": 1e-10, "maxiter": 10_000},
    )
    v_newton = neg_log_posterior(post.mean, K=K, comparisons=comps, link=link)[0]
    assert v_newton <= res.fun + 1e-10
    np.testing.assert_allclose(post.mean, res.x, atol=1e-5 * np.max(np.abs(res.x)))
    # covariance is the inverse Hessian at the mode
    H = neg_log_posterior(post.mean, K=K, comparisons=comps, link=link)[2]
    np.testing.assert_allclose(post.covariance() @ H, np.eye(X.shape[0]), atol=1e-7)


def test_predict_equals_the_joint_laplace_fit() -> None:
    """Posterior over S from the fit over E = the paper's refit over V = E u L."""
    X, kern, comps = random_problem(3, n=10, m=15)
    link = ProbitLink(0.1)
    Xs = np.random.default_rng(4).random((6, X.shape[1]))
    post = laplace_fit(kern.gram(X), comps, link)
    K_xs = kern(X, np.vstack([X, Xs]))
    K_xs[:, : X.shape[0]] += kern.jitter * np.eye(X.shape[0])  # S contains E itself
    mean, cov = post.predict(K_xs, kern.gram(np.vstack([X, Xs])))
    joint = laplace_fit(kern.gram(np.vstack([X, Xs])), comps, link)
    assert cov is not None
    np.testing.assert_allclose(mean, joint.mean, atol=1e-9)
    np.testing.assert_allclose(cov, joint.covariance(), atol=1e-9)


@pytest.mark.parametrize("link", LINKS)
def test_log_evidence_gradient_finite_differences(link: ProbitLink | LogisticLink) -> None:
    X, kern, comps = random_problem(5, n=14, m=25)
    K, dK = kern.gram_gradients(X)
    g = log_evidence_gradient(laplace_fit(K, comps, link), dK, comps, link)
    th = kern.log_params
    h = 1e-5
    for j in range(th.size):
        e = np.zeros_like(th)
        e[j] = h
        lp = laplace_fit(kern.with_log_params(th + e).gram(X), comps, link).log_evidence
        lm = laplace_fit(kern.with_log_params(th - e).gram(X), comps, link).log_evidence
        assert g[j] == pytest.approx((lp - lm) / (2 * h), rel=1e-5, abs=1e-7)


def test_no_data_gives_the_prior() -> None:
    X, kern, _ = random_problem(6)
    post = laplace_fit(kern.gram(X), Comparisons.from_pairs([]), ProbitLink(0.1))
    np.testing.assert_array_equal(post.mean, 0.0)
    np.testing.assert_allclose(post.covariance(), kern.gram(X), atol=1e-12)


def test_zero_weight_terms_do_nothing() -> None:
    X, kern, comps = random_problem(7)
    link = ProbitLink(0.1)
    base = laplace_fit(kern.gram(X), comps, link)
    extra = Comparisons.from_pairs(
        np.vstack([np.c_[comps.winners, comps.losers], [[1, 0]]]), np.r_[comps.weights, 0.0]
    )
    np.testing.assert_allclose(laplace_fit(kern.gram(X), extra, link).mean, base.mean)


def test_comparisons_validation() -> None:
    with pytest.raises(InputError, match="pairs"):
        Comparisons.from_pairs([(1, 1)])
    with pytest.raises(InputError, match="weights"):
        Comparisons.from_pairs([(0, 1)], [-1.0])
    with pytest.raises(InputError, match="winners"):
        laplace_fit(np.eye(2), Comparisons.from_pairs([(2, 0)]), ProbitLink(0.1))
