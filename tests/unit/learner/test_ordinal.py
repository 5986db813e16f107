"""Ordinal-probit labels: likelihood values against direct integration, derivatives against
finite differences, and learned thresholds against the ones that generated the labels."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from services.learner.ordinal import (
    OrdinalLabels,
    default_thresholds,
    fit_thresholds,
    ordinal_terms,
    theta_of,
    threshold_gradient,
    thresholds_of,
)
from shared.errors import InputError

B = np.array([-0.1, -0.03, 0.03, 0.1])
NOISE = 0.04


def _labels() -> tuple[np.ndarray, OrdinalLabels]:
    rng = np.random.default_rng(3)
    f = rng.normal(0.0, 0.08, 7)
    pairs = [(i % 7, 1 + (i % 5)) for i in range(12)]
    return f, OrdinalLabels.from_pairs(pairs)


def test_log_likelihood_is_the_probability_of_the_labels_interval() -> None:
    f, lab = _labels()
    ll, *_ = ordinal_terms(f, lab, B, NOISE)
    ext = np.concatenate([[-np.inf], B, [np.inf]])
    want = sum(
        np.log(norm.cdf((ext[y] - f[i]) / NOISE) - norm.cdf((ext[y - 1] - f[i]) / NOISE))
        for i, y in zip(lab.points, lab.labels, strict=True)
    )
    assert ll == pytest.approx(want, rel=1e-9)  # (the direct form loses digits)


def test_probabilities_of_all_levels_sum_to_one() -> None:
    f = np.array([-0.2, 0.0, 0.05, 0.3])
    total = np.zeros(f.size)
    for y in range(1, 6):
        for i in range(f.size):
            lab = OrdinalLabels.from_pairs([(i, y)])
            total[i] += np.exp(ordinal_terms(f, lab, B, NOISE)[0])
    np.testing.assert_allclose(total, 1.0, atol=1e-12)


def test_gradient_hessian_and_third_derivative_match_finite_differences() -> None:
    f, lab = _labels()
    _, g, w, d3 = ordinal_terms(f, lab, B, NOISE, third=True)
    assert d3 is not None
    h = 1e-6
    for i in range(f.size):
        e = np.zeros(f.size)
        e[i] = h
        lp = ordinal_terms(f + e, lab, B, NOISE, third=True)
        lm = ordinal_terms(f - e, lab, B, NOISE, third=True)
        assert g[i] == pytest.approx((lp[0] - lm[0]) / (2 * h), rel=1e-5, abs=1e-6)
        assert -w[i] == pytest.approx((lp[1][i] - lm[1][i]) / (2 * h), rel=1e-5, abs=1e-4)
        assert lp[3] is not None and lm[3] is not None
        assert d3[i] == pytest.approx((-lp[2][i] + lm[2][i]) / (2 * h), rel=1e-4, abs=1e-2)
    assert np.all(w >= 0.0)  # concave in f


def test_the_tails_stay_finite_and_accurate() -> None:
    # a top label far below its threshold, a bottom label far above: p tiny, not 0
    f = np.array([-3.0, 3.0])
    lab = OrdinalLabels.from_pairs([(0, 5), (1, 1)])
    ll, g, w, _ = ordinal_terms(f, lab, B, NOISE)
    assert np.isfinite(ll) and np.all(np.isfinite(g)) and np.all(np.isfinite(w))
    # P(5 | f) = 1 - Phi((b_4 - f) / s) = Phi((f - b_4) / s); the other is its mirror image
    assert ll == pytest.approx(2 * norm.logcdf((f[0] - B[-1]) / NOISE), rel=1e-9)
    assert g[0] > 0 and g[1] < 0  # pulled towards their intervals


def test_threshold_gradient_matches_finite_differences() -> None:
    f, lab = _labels()
    theta = theta_of(B)
    _, grad = threshold_gradient(f, lab, theta, NOISE)
    h = 1e-7
    for j in range(theta.size):
        e = np.zeros(theta.size)
        e[j] = h
        fd = (threshold_gradient(f, lab, theta + e, NOISE)[0]
              - threshold_gradient(f, lab, theta - e, NOISE)[0]) / (2 * h)
        assert grad[j] == pytest.approx(fd, rel=1e-5, abs=1e-6)


def test_thresholds_round_trip_and_stay_ordered() -> None:
    np.testing.assert_allclose(thresholds_of(theta_of(B)), B, rtol=1e-14)
    assert np.all(np.diff(thresholds_of(np.array([0.0, -5.0, 3.0, -1.0]))) > 0)
    with pytest.raises(InputError, match="strictly increasing"):
        theta_of([0.1, 0.0])


def test_learned_thresholds_recover_the_generating_ones() -> None:
    rng = np.random.default_rng(11)
    f = rng.uniform(-0.2, 0.2, 400)
    ext = np.concatenate([[-np.inf], B, [np.inf]])
    noisy = f + NOISE * rng.standard_normal(f.size)
    y = np.searchsorted(ext, noisy)  # label k where b_{k-1} < f + noise <= b_k
    lab = OrdinalLabels.from_pairs(np.column_stack([np.arange(f.size), y]))
    fit = fit_thresholds(f, lab, NOISE, prior_thresholds=default_thresholds(5, 0.15))
    assert fit.converged
    np.testing.assert_allclose(fit.thresholds, B, atol=0.012)
    # and it explains the labels better than the prior's centre does
    prior_ll, _ = threshold_gradient(f, lab, theta_of(default_thresholds(5, 0.15)), NOISE)
    assert fit.log_lik > prior_ll


def test_bad_labels_name_the_field_and_the_fix() -> None:
    with pytest.raises(InputError, match=r"label.*rate the gait 1\.\.5"):
        OrdinalLabels.from_pairs([(0, 6)])
    with pytest.raises(InputError, match="label"):
        OrdinalLabels.from_pairs([(0, 0)])
    with pytest.raises(InputError, match="points"):
        OrdinalLabels.from_pairs([(3, 2)]).check(2)
