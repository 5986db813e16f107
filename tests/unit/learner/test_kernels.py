"""SE-ARD kernel: values, symmetry/PSD, and derivatives against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.kernels import SquaredExponentialARD
from shared.errors import InputError


def test_values_match_the_product_formula() -> None:
    k = SquaredExponentialARD(0.005, (0.03, 0.05, 0.04, 0.2, 0.05), 1e-5)
    rng = np.random.default_rng(0)
    X, Y = rng.random((4, 5)), rng.random((3, 5))
    ls = np.array(k.lengthscales)
    ref = np.array(
        [[0.005 * np.prod(np.exp(-0.5 * ((x - y) / ls) ** 2)) for y in Y] for x in X]
    )
    np.testing.assert_allclose(k(X, Y), ref, rtol=1e-12, atol=1e-300)


def test_gram_symmetric_positive_definite_with_jitter() -> None:
    k = SquaredExponentialARD(1.0, (0.5, 0.5), 1e-6)
    X = np.random.default_rng(1).random((30, 2))
    K = k.gram(X)
    np.testing.assert_array_equal(K, K.T)
    np.testing.assert_allclose(np.diag(K), 1.0 + 1e-6)
    assert np.linalg.eigvalsh(K).min() > 0.0


def test_gram_gradients_finite_differences() -> None:
    k = SquaredExponentialARD(0.3, (0.2, 0.7, 0.4), 1e-5)
    X = np.random.default_rng(2).random((8, 3))
    K, dK = k.gram_gradients(X)
    np.testing.assert_allclose(K, k.gram(X))
    th = k.log_params
    h = 1e-6
    for j in range(th.size):
        e = np.zeros_like(th)
        e[j] = h
        fd = (k.with_log_params(th + e).gram(X) - k.with_log_params(th - e).gram(X)) / (2 * h)
        np.testing.assert_allclose(dK[j], fd, rtol=1e-6, atol=1e-9)


def test_bad_hyperparameters_are_rejected() -> None:
    with pytest.raises(InputError, match="lengthscales"):
        SquaredExponentialARD(1.0, (0.1, -1.0))
    with pytest.raises(InputError, match="signal_variance"):
        SquaredExponentialARD(0.0, (0.1,))
    with pytest.raises(InputError, match="theta"):
        SquaredExponentialARD(1.0, (0.1,)).with_log_params([0.0, 0.0, 0.0])
