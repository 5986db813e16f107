"""Davidson's tie likelihood: derivatives, log-concavity, the GP with tie terms (gradients
and the evidence gradient against finite differences) and the learner's ``tie_model``."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.config import LearnerConfig
from services.learner.kernels import SquaredExponentialARD
from services.learner.likelihoods import DavidsonTie, ProbitLink, davidson_tie
from services.learner.linecospar import LineCoSparNLP
from services.learner.preference_gp import (
    Comparisons,
    laplace_fit,
    log_evidence_gradient,
    neg_log_posterior,
)
from shared.action_space import ActionSpace
from shared.errors import InputError

TIES = [DavidsonTie(1.0, 1.0), DavidsonTie(0.3, 1.702), DavidsonTie(4.0, 1.702)]


@pytest.mark.parametrize("tie", TIES)
def test_davidson_derivatives_finite_differences(tie: DavidsonTie) -> None:
    z = np.r_[np.linspace(-12.0, 12.0, 41) + 0.013, -0.2, 0.0, 0.2]
    h = 1e-5
    d1, d2, d3 = tie.derivatives(z)
    np.testing.assert_allclose(d1, (tie.log_lik(z + h) - tie.log_lik(z - h)) / (2 * h),
                               rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(
        d2, (tie.derivatives(z + h)[0] - tie.derivatives(z - h)[0]) / (2 * h),
        rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(
        d3, (tie.derivatives(z + h)[1] - tie.derivatives(z - h)[1]) / (2 * h),
        rtol=1e-5, atol=1e-9)
    assert np.all(d2 < 0.0)  # log-concave: the Laplace objective stays strictly convex


def test_davidson_is_the_formula_symmetric_and_stable() -> None:
    tie = DavidsonTie(nu=1.5, kappa=1.702)
    z = np.array([-2.0, -0.3, 0.0, 0.7, 3.0])
    expected = 1.5 / (2.0 * np.cosh(1.702 * z / 2.0) + 1.5)
    np.testing.assert_allclose(tie.probability(z), expected, rtol=1e-13)
    np.testing.assert_allclose(tie.log_lik(z), tie.log_lik(-z), rtol=1e-14)
    assert tie.probability(np.array([0.0]))[0] == pytest.approx(1.5 / 3.5)
    far = tie.derivatives(np.array([-1e4, 1e4]))
    assert all(np.all(np.isfinite(d)) for d in far)
    assert np.all(np.isfinite(tie.log_lik(np.array([-1e6, 1e6]))))
    assert davidson_tie("probit").kappa == 1.702 and davidson_tie("logistic").kappa == 1.0
    with pytest.raises(InputError, match=r"tie\.nu"):
        DavidsonTie(nu=0.0)
    with pytest.raises(InputError, match="link"):
        davidson_tie("cauchit")


def _problem(seed: int) -> tuple[np.ndarray, SquaredExponentialARD, Comparisons]:
    rng = np.random.default_rng(seed)
    n, m, t, d = 12, 14, 6, 3
    X = rng.random((n, d))
    kern = SquaredExponentialARD(0.4, tuple(rng.uniform(0.2, 0.6, d)), 1e-5)
    pairs = [tuple(int(v) for v in rng.choice(n, 2, replace=False)) for _ in range(m)]
    ties = [tuple(int(v) for v in rng.choice(n, 2, replace=False)) for _ in range(t)]
    return X, kern, Comparisons.from_pairs(
        pairs, rng.uniform(0.5, 1.5, m), ties=ties, tie_weights=rng.uniform(0.5, 1.5, t),
        tie_term=DavidsonTie(1.2, 1.702),
    )


def test_gp_with_ties_gradient_and_hessian_finite_differences() -> None:
    X, kern, comps = _problem(0)
    link = ProbitLink(0.1)
    K = kern.gram(X)
    f = np.random.default_rng(1).normal(0.0, 0.3, size=X.shape[0])
    _, g, H = neg_log_posterior(f, K=K, comparisons=comps, link=link)
    h = 1e-6
    n = f.size
    g_fd, H_fd = np.empty(n), np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        vp, gp, _ = neg_log_posterior(f + e, K=K, comparisons=comps, link=link)
        vm, gm, _ = neg_log_posterior(f - e, K=K, comparisons=comps, link=link)
        g_fd[i] = (vp - vm) / (2 * h)
        H_fd[:, i] = (gp - gm) / (2 * h)
    np.testing.assert_allclose(g, g_fd, atol=1e-6 * np.max(np.abs(g)))
    np.testing.assert_allclose(H, H_fd, rtol=1e-5, atol=1e-5 * np.max(np.abs(H)))


def test_gp_with_ties_evidence_gradient_finite_differences() -> None:
    X, kern, comps = _problem(2)
    link = ProbitLink(0.1)
    K, dK = kern.gram_gradients(X)
    post = laplace_fit(K, comps, link)
    assert post.converged
    g = log_evidence_gradient(post, dK, comps, link)
    th, h = kern.log_params, 1e-5
    for j in range(th.size):
        e = np.zeros_like(th)
        e[j] = h
        lp = laplace_fit(kern.with_log_params(th + e).gram(X), comps, link).log_evidence
        lm = laplace_fit(kern.with_log_params(th - e).gram(X), comps, link).log_evidence
        assert g[j] == pytest.approx((lp - lm) / (2 * h), rel=1e-5, abs=1e-7)


def test_a_tie_pulls_two_utilities_together() -> None:
    K = SquaredExponentialARD(0.5, (0.3,), 1e-5).gram(np.array([[0.0], [1.0], [2.0]]))
    link = ProbitLink(0.1)
    base = laplace_fit(K, Comparisons.from_pairs([(0, 1), (0, 2)]), link).mean
    tied = laplace_fit(K, Comparisons.from_pairs(
        [(0, 1), (0, 2)], ties=[(0, 1)], tie_term=DavidsonTie()), link).mean
    assert abs(tied[0] - tied[1]) < abs(base[0] - base[1])
    with pytest.raises(InputError, match="tie_term"):
        Comparisons.from_pairs([(0, 1)], ties=[(1, 2)])
    with pytest.raises(InputError, match="pairs"):
        Comparisons.from_pairs([(0, 1)], ties=[(2, 2)], tie_term=DavidsonTie())


def test_learner_davidson_ties_change_the_posterior_and_round_trip() -> None:
    space = ActionSpace.paper_default()
    cfg = LearnerConfig(tie_weight=1.0, tie_model="davidson")
    tied = LineCoSparNLP(space, random_seed=3, config=cfg)
    plain = LineCoSparNLP(space, random_seed=3)
    for learner in (tied, plain):
        learner.ask()
        learner.tell([(0, 1)])
        learner.ask()
        learner.tell([], ties=[(0, 1)])
    assert not np.allclose(tied.posterior().mean, plain.posterior().mean)
    again = LineCoSparNLP.from_json(tied.to_json())
    np.testing.assert_allclose(again.posterior().mean, tied.posterior().mean, rtol=0, atol=0)
