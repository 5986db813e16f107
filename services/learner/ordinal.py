"""Ordinal labels: the ordinal-probit likelihood of a 1..K rating of a walked gait.

POLAR (Tucker et al., "Human preference-based learning for high-dimensional optimization of
exoskeleton walking gaits", IROS 2020) and ROIAL (Li et al., ICRA 2021) let the operator rate
the gait just walked on a coarse scale besides comparing it. After Chu & Ghahramani,
"Gaussian processes for ordinal regression" (JMLR 2005), a label ``y`` in ``1..K`` of a point
with latent utility ``f`` has likelihood

    P(y | f) = Phi((b_y - f) / s) - Phi((b_{y-1} - f) / s),   b_0 = -inf, b_K = +inf,

with ordered thresholds ``b_1 < ... < b_{K-1}`` and label noise ``s``. The log-likelihood is
concave in ``f`` (log-concave density integrated over an interval), so adding it to the
pairwise terms keeps the Laplace objective strictly convex; its Hessian in ``f`` is diagonal.

The thresholds are learned: :func:`fit_thresholds` maximizes the labels' log-likelihood at the
posterior mode plus a Gaussian prior on the free parameters ``theta`` (``b_1 = theta_0``,
``b_k = b_{k-1} + exp(theta_k)``: ordered by construction), centred on evenly spaced
thresholds (:func:`default_thresholds`).

Pure numerics: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize
from scipy.special import log_ndtr

from shared.errors import InputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Ratings of the operator's scale: 1 (bad) .. 5 (good).
N_LEVELS = 5

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)


@dataclass(frozen=True)
class OrdinalLabels:
    """Ordinal labels over ``n`` points.

    Attributes:
        points: ``(m,)`` index of the labelled point (a point may carry several labels).
        labels: ``(m,)`` label in ``1..levels``.
        levels: ``K``, the number of levels.
    """

    points: IntArray
    labels: IntArray
    levels: int = N_LEVELS

    @classmethod
    def from_pairs(
        cls, pairs: list[tuple[int, int]] | npt.ArrayLike, *, levels: int = N_LEVELS
    ) -> OrdinalLabels:
        """Build from ``(point, label)`` pairs.

        Raises:
            InputError: a label outside ``1..levels`` (or fewer than 2 levels).
        """
        if levels < 2:
            raise InputError("levels", f"is {levels}", "use at least 2 ordinal levels")
        arr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        labels = arr[:, 1]
        if labels.size and (labels.min() < 1 or labels.max() > levels):
            bad = int(labels[(labels < 1) | (labels > levels)][0])
            raise InputError("label", f"is {bad}", f"rate the gait 1..{levels}")
        return cls(points=arr[:, 0].copy(), labels=labels.copy(), levels=levels)

    def __len__(self) -> int:
        return int(self.points.size)

    def check(self, n: int) -> None:
        """Raise :class:`InputError` if a point index is outside ``[0, n)``."""
        if self.points.size and (self.points.min() < 0 or self.points.max() >= n):
            raise InputError("points", f"index outside [0, {n})", "index the executed actions")


def default_thresholds(levels: int, utility_sd: float) -> FloatArray:
    """``(levels - 1,)`` evenly spaced thresholds over +-1.5 prior sd of the utility."""
    if levels < 2:
        raise InputError("levels", f"is {levels}", "use at least 2 ordinal levels")
    return np.linspace(-1.5, 1.5, levels - 1) * utility_sd if levels > 2 else np.zeros(1)


def thresholds_of(theta: npt.ArrayLike) -> FloatArray:
    """Thresholds ``b`` from the free parameters ``theta`` (ordered by construction)."""
    th = np.asarray(theta, dtype=float)
    return np.cumsum(np.concatenate([th[:1], np.exp(th[1:])]))


def theta_of(thresholds: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`thresholds_of`.

    Raises:
        InputError: thresholds not strictly increasing.
    """
    b = np.asarray(thresholds, dtype=float)
    gaps = np.diff(b)
    if np.any(gaps <= 0.0) or not np.all(np.isfinite(b)):
        raise InputError("thresholds", f"are {b.tolist()}", "give strictly increasing thresholds")
    return np.concatenate([b[:1], np.log(gaps)])


def _bounds(labels: IntArray, thresholds: FloatArray) -> tuple[FloatArray, FloatArray]:
    ext = np.concatenate([[-np.inf], thresholds, [np.inf]])
    return ext[labels - 1], ext[labels]


def _ratio(z: FloatArray, logp: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(z, phi(z) / p)`` with an infinite bound's ``z`` and ratio both set to 0 (its terms
    ``z^k phi(z)`` vanish)."""
    finite = np.isfinite(z)
    zf = np.where(finite, z, 0.0)
    return zf, np.exp(np.where(finite, -0.5 * zf * zf - _LOG_SQRT_2PI - logp, -np.inf))


def _log_interval(z_hi: FloatArray, z_lo: FloatArray) -> FloatArray:
    """``log(Phi(z_hi) - Phi(z_lo))`` for ``z_hi > z_lo``, accurate in both tails (an interval
    mostly right of 0 is computed by symmetry in the lower tail)."""
    flip = (z_hi + z_lo) > 0.0
    a = np.where(flip, -z_lo, z_hi)  # the larger argument of the lower-tail form
    b = np.where(flip, -z_hi, z_lo)
    la, lb = log_ndtr(a), log_ndtr(b)
    with np.errstate(divide="ignore"):
        return np.asarray(la + np.log1p(-np.exp(lb - la)), dtype=float)


def ordinal_terms(
    f: FloatArray, labels: OrdinalLabels, thresholds: FloatArray, noise: float,
    *, third: bool = False,
) -> tuple[float, FloatArray, FloatArray, FloatArray | None]:
    """Log-likelihood of the labels at ``f`` and its derivatives in ``f``.

    Args:
        f: ``(n,)`` latent utilities.
        labels: the labels over the ``n`` points.
        thresholds: ``(levels - 1,)`` increasing thresholds [utility].
        noise: ``s`` > 0, the label noise [utility].
        third: also return the third derivative (the evidence gradient needs it).

    Returns:
        ``(log_lik, grad (n,), w (n,), d3 (n,) or None)``; ``w = -d^2 log_lik / df^2`` is the
        diagonal of the (diagonal) negative Hessian, ``w >= 0``.
    """
    n = f.size
    g = np.zeros(n)
    w = np.zeros(n)
    d3n = np.zeros(n) if third else None
    if len(labels) == 0:
        return 0.0, g, w, d3n
    fi = f[labels.points]
    lo, hi = _bounds(labels.labels, np.asarray(thresholds, dtype=float))
    z_hi, z_lo = (hi - fi) / noise, (lo - fi) / noise
    logp = _log_interval(z_hi, z_lo)
    (z_hi, r_hi), (z_lo, r_lo) = _ratio(z_hi, logp), _ratio(z_lo, logp)
    zr_hi, zr_lo = z_hi * r_hi, z_lo * r_lo
    p1 = (r_lo - r_hi) / noise  # p'/p
    p2 = (zr_lo - zr_hi) / noise**2  # p''/p
    d1 = p1
    d2 = p2 - p1 * p1
    np.add.at(g, labels.points, d1)
    np.add.at(w, labels.points, -d2)
    if d3n is not None:
        z2r_hi, z2r_lo = (z_hi * z_hi - 1.0) * r_hi, (z_lo * z_lo - 1.0) * r_lo
        p3 = (z2r_lo - z2r_hi) / noise**3  # p'''/p
        np.add.at(d3n, labels.points, p3 - 3.0 * p2 * p1 + 2.0 * p1**3)
    return float(np.sum(logp)), g, w, d3n


def threshold_gradient(
    f: FloatArray, labels: OrdinalLabels, theta: FloatArray, noise: float
) -> tuple[float, FloatArray]:
    """Log-likelihood of the labels and its gradient in the threshold parameters ``theta``."""
    b = thresholds_of(theta)
    if len(labels) == 0:
        return 0.0, np.zeros_like(theta)
    fi = f[labels.points]
    lo, hi = _bounds(labels.labels, b)
    z_hi, z_lo = (hi - fi) / noise, (lo - fi) / noise
    logp = _log_interval(z_hi, z_lo)
    (_, r_hi), (_, r_lo) = _ratio(z_hi, logp), _ratio(z_lo, logp)
    # d log p / d b_j: +r_hi/s where b_j is the label's upper bound, -r_lo/s where its lower
    db = np.zeros(b.size)
    y = labels.labels
    upper = y <= b.size  # the label's upper bound is b_{y}, index y - 1
    np.add.at(db, y[upper] - 1, r_hi[upper] / noise)
    lower = y >= 2  # its lower bound is b_{y-1}, index y - 2
    np.add.at(db, y[lower] - 2, -r_lo[lower] / noise)
    # chain rule through b = cumsum([theta_0, exp(theta_1..)]): db_j/dtheta_i = [i <= j] e_i
    tail = np.cumsum(db[::-1])[::-1]  # sum_{j >= i} db_j
    jac = np.concatenate([[1.0], np.exp(theta[1:])])
    return float(np.sum(logp)), tail * jac


@dataclass(frozen=True)
class ThresholdFit:
    """Learned thresholds."""

    thresholds: FloatArray
    theta: FloatArray
    log_lik: float
    converged: bool


def fit_thresholds(
    f: FloatArray, labels: OrdinalLabels, noise: float, *, prior_thresholds: FloatArray,
    prior_sd: float = 0.5, start: FloatArray | None = None,
) -> ThresholdFit:
    """MAP thresholds at the utilities ``f`` (e.g. the posterior mode).

    The prior is ``theta ~ N(theta_of(prior_thresholds), prior_sd^2 I)``: ``theta_0`` in
    utility units scaled by the spread of the prior thresholds, the gaps' logs in nats.

    Args:
        f: ``(n,)`` utilities of the points.
        labels: the labels.
        noise: label noise [utility].
        prior_thresholds: the prior's centre (:func:`default_thresholds`).
        prior_sd: prior sd of each ``theta`` (``theta_0`` in units of the mean gap).
        start: starting thresholds (default the prior's centre).
    """
    mu = theta_of(prior_thresholds)
    gap = float(np.mean(np.diff(prior_thresholds))) if prior_thresholds.size > 1 else 1.0
    scale = np.concatenate([[prior_sd * gap], np.full(mu.size - 1, prior_sd)])
    x0 = theta_of(start) if start is not None else mu.copy()

    def objective(theta: FloatArray) -> tuple[float, FloatArray]:
        ll, grad = threshold_gradient(f, labels, theta, noise)
        r = (theta - mu) / scale
        return -(ll - 0.5 * float(r @ r)), -(grad - r / scale)

    res = minimize(objective, x0, jac=True, method="L-BFGS-B",
                   options={"maxiter": 200, "gtol": 1e-9})
    theta = np.asarray(res.x, dtype=float)
    ll, _ = threshold_gradient(f, labels, theta, noise)
    return ThresholdFit(thresholds=thresholds_of(theta), theta=theta, log_lik=ll,
                        converged=bool(res.success))


@dataclass(frozen=True)
class OrdinalTerm:
    """The ordinal labels of a Laplace fit (:class:`~services.learner.preference_gp.Comparisons`
    ``ordinal``): the labels, the thresholds and the label noise."""

    labels: OrdinalLabels
    thresholds: FloatArray
    noise: float
