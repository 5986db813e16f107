"""Thompson draws: the posterior's mean and covariance (statistically), distinct batches;
the EUBO pair (closed form against Monte Carlo)."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.thompson import (
    draw,
    eubo_pair,
    expected_best_of_pair,
    posterior_sampler,
    self_sparring_batch,
)
from shared.errors import InputError


def test_draws_have_the_posterior_mean_and_covariance() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 4))
    cov = A @ A.T + 0.1 * np.eye(4)
    mean = rng.normal(size=4)
    N = 40_000
    x = draw(mean, posterior_sampler(mean, cov), np.random.default_rng(1), N)
    # standard errors: mean sqrt(S_ii / N); covariance sqrt((S_ij^2 + S_ii S_jj) / N)
    # (Gaussian fourth moments); a 5-sigma band fails with probability < 1e-5 per entry
    # for a correct sampler, while any factor error of a few percent fails it
    se_m = np.sqrt(np.diag(cov) / N)
    assert np.all(np.abs(x.mean(0) - mean) < 5 * se_m)
    d = np.diag(cov)
    se_c = np.sqrt((cov**2 + np.outer(d, d)) / N)
    assert np.all(np.abs(np.cov(x.T) - cov) < 5 * se_c)


def test_sampler_handles_singular_covariance() -> None:
    v = np.array([1.0, 1.0, 0.0])
    cov = np.outer(v, v)  # rank one
    F = posterior_sampler(np.zeros(3), cov)
    np.testing.assert_allclose(F @ F.T, cov, atol=1e-12)


def test_batch_is_distinct_and_favours_the_clear_winner() -> None:
    mean = np.array([0.0, 5.0, 0.0, 0.0])
    cov = 0.01 * np.eye(4)
    idx = self_sparring_batch(mean, cov, 3, np.random.default_rng(2))
    assert len(set(idx)) == 3
    assert idx[0] == 1


def test_batch_falls_back_to_the_mean_order_when_draws_repeat() -> None:
    mean = np.array([0.0, 10.0, 1.0])
    cov = 1e-8 * np.eye(3)  # every draw has the same argmax
    assert self_sparring_batch(mean, cov, 2, np.random.default_rng(3), max_draws=5) == [1, 2]


def test_batch_size_is_checked() -> None:
    with pytest.raises(InputError, match="n"):
        self_sparring_batch(np.zeros(2), np.eye(2), 3, np.random.default_rng(0))


def test_expected_best_of_pair_matches_monte_carlo() -> None:
    rng = np.random.default_rng(7)
    A = rng.normal(size=(4, 4))
    cov = A @ A.T * 0.1 + 0.01 * np.eye(4)
    mean = rng.normal(size=4)
    e = expected_best_of_pair(mean, cov)
    draws = rng.multivariate_normal(mean, cov, size=400_000)
    for i in range(4):
        assert e[i, i] == pytest.approx(mean[i])
        for j in range(4):
            if i != j:
                mc = np.maximum(draws[:, i], draws[:, j]).mean()
                assert e[i, j] == pytest.approx(mc, abs=5e-3)
    np.testing.assert_allclose(e, e.T, atol=1e-12)


def test_eubo_pair_values_uncertainty_and_respects_the_anchor() -> None:
    # equal means: the uncertain pair is worth more than the known one
    mean = np.array([1.0, 1.0, 0.9, 0.9])
    cov = np.diag([1e-6, 1e-6, 0.5, 0.5])
    assert sorted(eubo_pair(mean, cov)) == [2, 3]
    i, j = eubo_pair(mean, cov, anchor=0)
    assert i == 0 and j in (2, 3)
    with pytest.raises(InputError, match="mean"):
        eubo_pair(np.zeros(1), np.eye(1))
    with pytest.raises(InputError, match="cov"):
        eubo_pair(np.zeros(3), np.eye(2))
