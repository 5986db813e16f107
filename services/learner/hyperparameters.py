"""Kernel hyperparameters by evidence maximization (type-II maximum a posteriori).

Maximizes ``log q(D | theta) + log p(theta)`` over ``theta = (log l_1 .. log l_d, log sigma_f^2)``
with the Laplace evidence and its exact gradient (:func:`services.learner.preference_gp.
log_evidence_gradient`; Rasmussen & Williams, GPML, Sec. 5.5.1) and log-normal priors that keep
the fit sane on a few dozen comparisons: lengthscales near a fraction of each range, the signal
standard deviation a few times the preference noise (the two are only identified through their
ratio). L-BFGS-B in log space, box-bounded, warm-started from the previous estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize

from services.learner.kernels import SquaredExponentialARD
from services.learner.likelihoods import Link
from services.learner.preference_gp import Comparisons, laplace_fit, log_evidence_gradient
from shared.errors import InputError

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class HyperPrior:
    """Independent log-normal priors and box bounds on the hyperparameters.

    Attributes:
        lengthscale_median: ``(d,)`` prior medians of the lengthscales (input units).
        lengthscale_log_sd: standard deviation of ``log l``.
        signal_variance_median: prior median of ``sigma_f^2`` [utility^2].
        signal_variance_log_sd: standard deviation of ``log sigma_f^2``.
        log_bound_width: bounds are ``median * exp(+-log_bound_width)`` per parameter.
    """

    lengthscale_median: tuple[float, ...]
    lengthscale_log_sd: float = 0.5
    signal_variance_median: float = 0.005
    signal_variance_log_sd: float = 1.0
    log_bound_width: float = 2.5

    @property
    def mean(self) -> FloatArray:
        """``(d + 1,)`` prior mean of ``theta``."""
        return np.log(np.r_[np.asarray(self.lengthscale_median), self.signal_variance_median])

    @property
    def sd(self) -> FloatArray:
        d = len(self.lengthscale_median)
        return np.r_[np.full(d, self.lengthscale_log_sd), self.signal_variance_log_sd]

    def log_density(self, theta: FloatArray) -> tuple[float, FloatArray]:
        """Log prior (up to a constant) and its gradient at ``theta`` ``(d + 1,)``."""
        r = (theta - self.mean) / self.sd
        return -0.5 * float(r @ r), -r / self.sd

    def bounds(self) -> list[tuple[float, float]]:
        m = self.mean
        return [(float(v - self.log_bound_width), float(v + self.log_bound_width)) for v in m]


@dataclass(frozen=True)
class HyperFit:
    """Result of :func:`fit_hyperparameters` (scipy ``OptimizeResult`` style).

    Attributes:
        kernel: the kernel at the estimate.
        log_objective: ``log q(D | theta) + log p(theta)`` there.
        success: optimizer status.
        iterations: optimizer iterations.
        evaluations: Laplace fits used.
        message: optimizer message.
    """

    kernel: SquaredExponentialARD
    log_objective: float
    success: bool
    iterations: int
    evaluations: int
    message: str


def log_objective(
    theta: FloatArray,
    X: FloatArray,
    comparisons: Comparisons,
    link: Link,
    prior: HyperPrior,
    *,
    base: SquaredExponentialARD,
    f0: FloatArray | None = None,
) -> tuple[float, FloatArray, FloatArray]:
    """Log evidence + log prior, its gradient in ``theta``, and the posterior mode used."""
    kern = base.with_log_params(theta)
    K, dK = kern.gram_gradients(X)
    post = laplace_fit(K, comparisons, link, f0=f0)
    grad = log_evidence_gradient(post, dK, comparisons, link)
    lp, glp = prior.log_density(theta)
    return post.log_evidence + lp, grad + glp, post.mean


def fit_hyperparameters(
    X: FloatArray,
    comparisons: Comparisons,
    link: Link,
    prior: HyperPrior,
    *,
    start: SquaredExponentialARD,
    max_iter: int = 30,
) -> HyperFit:
    """MAP hyperparameters of the SE-ARD kernel for the given data.

    Args:
        X: ``(n, d)`` training inputs (the executed actions, in the kernel's units).
        comparisons: comparisons over the ``n`` points.
        link: the pairwise link (its noise is fixed).
        prior: priors and bounds.
        start: kernel whose ``log_params`` start the search (and whose jitter is kept).
        max_iter: L-BFGS-B iteration cap (warm starts converge in a few).
    """
    if X.shape[1] != len(prior.lengthscale_median):
        raise InputError(
            "prior.lengthscale_median",
            f"has {len(prior.lengthscale_median)} entries for {X.shape[1]}-D inputs",
            "give one median per action parameter",
        )
    bounds = prior.bounds()
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    theta0 = np.clip(start.log_params, lo, hi)
    warm: dict[str, FloatArray | None] = {"f": None}
    count = {"n": 0}

    def fun(theta: FloatArray) -> tuple[float, FloatArray]:
        count["n"] += 1
        val, grad, f = log_objective(
            theta, X, comparisons, link, prior, base=start, f0=warm["f"]
        )
        warm["f"] = f
        return -val, -grad

    res = minimize(
        fun,
        theta0,
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options={"maxiter": max_iter, "gtol": 1e-5},
    )
    theta = np.asarray(res.x, dtype=float)
    return HyperFit(
        kernel=start.with_log_params(theta),
        log_objective=float(-res.fun),
        success=bool(res.success),
        iterations=int(res.nit),
        evaluations=count["n"],
        message=str(res.message),
    )
