"""Evidence maximization: objective gradient, improvement, prior pull, and a recovery check."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtr

from services.learner.hyperparameters import HyperPrior, fit_hyperparameters, log_objective
from services.learner.kernels import SquaredExponentialARD
from services.learner.likelihoods import ProbitLink
from services.learner.preference_gp import Comparisons
from shared.errors import InputError


def synthetic(seed: int, n: int, m: int, lengthscale: float) -> tuple[np.ndarray, Comparisons]:
    """Comparisons of a smooth 2-D utility answered with probit noise."""
    rng = np.random.default_rng(seed)
    X = rng.random((n, 2))
    c = rng.random(2)
    u = np.exp(-0.5 * np.sum(((X - c) / lengthscale) ** 2, axis=1))
    pairs = []
    for _ in range(m):
        a, b = rng.choice(n, 2, replace=False)
        p = ndtr((u[a] - u[b]) / (np.sqrt(2) * 0.05))
        pairs.append((a, b) if rng.random() < p else (b, a))
    return X, Comparisons.from_pairs(pairs)


def test_objective_gradient_finite_differences() -> None:
    X, comps = synthetic(0, 15, 30, 0.3)
    link = ProbitLink(0.05)
    prior = HyperPrior(lengthscale_median=(0.3, 0.3), signal_variance_median=0.05)
    base = SquaredExponentialARD(0.05, (0.3, 0.3), 1e-5)
    th = np.log([0.25, 0.4, 0.08])
    _, g, _ = log_objective(th, X, comps, link, prior, base=base)
    h = 1e-5
    for j in range(th.size):
        e = np.zeros(3)
        e[j] = h
        vp = log_objective(th + e, X, comps, link, prior, base=base)[0]
        vm = log_objective(th - e, X, comps, link, prior, base=base)[0]
        assert g[j] == pytest.approx((vp - vm) / (2 * h), rel=1e-5, abs=1e-7)


def test_fit_improves_the_objective_and_stays_in_bounds() -> None:
    X, comps = synthetic(1, 25, 60, 0.35)
    link = ProbitLink(0.05)
    prior = HyperPrior(lengthscale_median=(0.35, 0.35), signal_variance_median=0.05)
    start = SquaredExponentialARD(0.01, (1.5, 0.08), 1e-5)
    fit = fit_hyperparameters(X, comps, link, prior, start=start, max_iter=50)
    v0 = log_objective(start.log_params, X, comps, link, prior, base=start)[0]
    assert fit.log_objective > v0 + 1.0
    lo = np.array([b[0] for b in prior.bounds()])
    hi = np.array([b[1] for b in prior.bounds()])
    assert np.all(fit.kernel.log_params >= lo - 1e-12)
    assert np.all(fit.kernel.log_params <= hi + 1e-12)
    assert fit.evaluations >= 2


def test_fitted_lengthscale_follows_the_data() -> None:
    """Same prior, same design: a narrower hidden utility yields clearly shorter lengthscales."""
    link = ProbitLink(0.05)
    prior = HyperPrior(
        lengthscale_median=(0.5, 0.5), lengthscale_log_sd=1.0, signal_variance_median=0.05
    )
    fitted = []
    for width in (0.12, 0.5):
        X, comps = synthetic(2, 60, 250, width)
        fit = fit_hyperparameters(
            X, comps, link, prior, start=SquaredExponentialARD(0.05, (0.5, 0.5)), max_iter=60
        )
        assert fit.success
        fitted.append(float(np.exp(np.mean(np.log(fit.kernel.lengthscales)))))
    assert fitted[0] < 0.7 * fitted[1]
    assert fitted[0] < 0.5  # below the prior median


def test_prior_dimension_mismatch_is_an_input_error() -> None:
    X, comps = synthetic(3, 10, 10, 0.3)
    with pytest.raises(InputError, match="lengthscale_median"):
        fit_hyperparameters(
            X,
            comps,
            ProbitLink(0.05),
            HyperPrior(lengthscale_median=(0.3,)),
            start=SquaredExponentialARD(0.05, (0.3, 0.3)),
        )
