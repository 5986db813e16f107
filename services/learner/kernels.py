"""Squared-exponential ARD kernel for the preference Gaussian process.

Paper: Tucker et al., ICRA 2021, Sec. IV-A (the prior ``U ~ GP(0, k)``); the paper's released
code uses ``k(x, y) = sigma_f^2 * prod_d exp(-0.5 * ((x_d - y_d) / l_d)^2)`` on raw action units,
plus a jitter ``sigma_n^2 I`` on the diagonal of every Gram matrix.

Inputs are whatever coordinates the caller uses (raw units for the paper configuration,
normalized ``[0, 1]`` units for ours); lengthscales are in the same units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.errors import InputError

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SquaredExponentialARD:
    """SE-ARD kernel.

    Attributes:
        signal_variance: ``sigma_f^2`` [utility^2].
        lengthscales: ``(d,)`` lengthscales, in the units of the inputs.
        jitter: ``sigma_n^2`` added to the diagonal of :meth:`gram` [utility^2].
    """

    signal_variance: float
    lengthscales: tuple[float, ...]
    jitter: float = 1e-5

    def __post_init__(self) -> None:
        if not (np.isfinite(self.signal_variance) and self.signal_variance > 0.0):
            raise InputError(
                "signal_variance", f"is {self.signal_variance}", "pass a positive finite number"
            )
        ls = np.asarray(self.lengthscales, dtype=float)
        if ls.ndim != 1 or ls.size == 0 or not np.all(np.isfinite(ls)) or np.any(ls <= 0.0):
            raise InputError(
                "lengthscales", f"is {self.lengthscales}", "pass positive finite lengthscales"
            )
        if not (np.isfinite(self.jitter) and self.jitter >= 0.0):
            raise InputError("jitter", f"is {self.jitter}", "pass a non-negative number")

    @property
    def dim(self) -> int:
        return len(self.lengthscales)

    @property
    def log_params(self) -> FloatArray:
        """``(d + 1,)``: ``log l_1 .. log l_d, log sigma_f^2`` (the hyperparameter vector)."""
        return np.log(np.r_[np.asarray(self.lengthscales, dtype=float), self.signal_variance])

    def with_log_params(self, theta: npt.ArrayLike) -> SquaredExponentialARD:
        """Same kernel with ``log_params`` replaced by ``theta`` (shape ``(d + 1,)``)."""
        t = np.asarray(theta, dtype=float)
        if t.shape != (self.dim + 1,):
            raise InputError("theta", f"has shape {t.shape}", f"pass {self.dim + 1} values")
        return SquaredExponentialARD(
            signal_variance=float(np.exp(t[-1])),
            lengthscales=tuple(float(v) for v in np.exp(t[:-1])),
            jitter=self.jitter,
        )

    def _scaled_sqdist(self, X: FloatArray, Y: FloatArray) -> FloatArray:
        ls = np.asarray(self.lengthscales, dtype=float)
        Xs = X / ls
        Ys = Y / ls
        d2 = (
            np.sum(Xs**2, axis=1)[:, None]
            + np.sum(Ys**2, axis=1)[None, :]
            - 2.0 * (Xs @ Ys.T)
        )
        return np.maximum(d2, 0.0)

    def __call__(self, X: npt.ArrayLike, Y: npt.ArrayLike) -> FloatArray:
        """Cross-covariance ``k(X, Y)``, shape ``(n, m)``, for ``X`` ``(n, d)``, ``Y`` ``(m, d)``.

        No jitter is added (use :meth:`gram` for a prior covariance).
        """
        Xa = np.atleast_2d(np.asarray(X, dtype=float))
        Ya = np.atleast_2d(np.asarray(Y, dtype=float))
        return self.signal_variance * np.exp(-0.5 * self._scaled_sqdist(Xa, Ya))

    def gram(self, X: npt.ArrayLike) -> FloatArray:
        """Prior covariance ``k(X, X) + jitter I``, shape ``(n, n)``."""
        Xa = np.atleast_2d(np.asarray(X, dtype=float))
        K = self(Xa, Xa)
        K[np.diag_indices_from(K)] = self.signal_variance + self.jitter
        return K

    def gram_gradients(self, X: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Gram matrix and its derivatives with respect to :attr:`log_params`.

        Returns:
            ``K`` ``(n, n)`` (with jitter) and ``dK`` ``(d + 1, n, n)``, where ``dK[j]`` is
            ``dK / d log l_j`` for ``j < d`` and ``dK / d log sigma_f^2`` for ``j = d``.
        """
        Xa = np.atleast_2d(np.asarray(X, dtype=float))
        ls = np.asarray(self.lengthscales, dtype=float)
        K0 = self(Xa, Xa)
        K0[np.diag_indices_from(K0)] = self.signal_variance
        dK = np.empty((self.dim + 1, *K0.shape))
        for j in range(self.dim):
            diff = (Xa[:, j][:, None] - Xa[:, j][None, :]) / ls[j]
            dK[j] = K0 * diff**2
        dK[self.dim] = K0
        K = K0.copy()
        K[np.diag_indices_from(K)] += self.jitter
        return K, dK
