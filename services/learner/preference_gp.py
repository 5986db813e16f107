"""Preference Gaussian process with the Laplace approximation.

Paper: Tucker et al., ICRA 2021, Sec. IV-A/B, after Chu & Ghahramani, "Preference learning with
Gaussian processes", ICML 2005. With the prior ``f ~ N(0, K)`` over the executed actions ``E``
and comparisons ``k`` ("``w_k`` preferred to ``l_k``", weight ``c_k``), the negative
log-posterior (up to a constant) is

    psi(f) = 1/2 f^T K^{-1} f - sum_k c_k log p(z_k),   z_k = (f[w_k] - f[l_k]) / s

(``p`` and ``s`` from the link, :mod:`services.learner.likelihoods`). The Laplace approximation
is ``N(f_hat, (K^{-1} + W)^{-1})`` with ``f_hat = argmin psi`` (Newton's method) and
``W = -d^2 log-likelihood / df^2`` at ``f_hat``. Every solve uses Cholesky factors of ``K`` and of
the well-conditioned ``B = I + L^T W L`` (``K = L L^T``), never an explicit inverse of ``K``
(Rasmussen & Williams, GPML, Sec. 3.4, generalised to a non-diagonal ``W``).

The approximate log evidence (GPML Eq. 3.32) and its exact gradient with respect to the kernel
hyperparameters, including the implicit dependence through ``f_hat`` (GPML Eq. 5.23), are
provided for type-II maximum likelihood (:mod:`services.learner.hyperparameters`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt
from scipy.linalg import cho_solve, cholesky, solve_triangular

from services.learner.likelihoods import Link
from services.learner.ordinal import OrdinalTerm, ordinal_terms
from shared.errors import InputError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Comparisons:
    """Pairwise preferences over ``n`` points.

    Attributes:
        winners: ``(m,)`` index of the preferred point of each comparison.
        losers: ``(m,)`` index of the other point.
        weights: ``(m,)`` non-negative weight of each likelihood term (1 = one comparison).
        is_tie: ``(m,)`` the term is a "no preference" between the two points, with the
            likelihood ``tie_term`` (``None``: no tie terms).
        tie_term: the tie likelihood (e.g. :class:`services.learner.likelihoods.DavidsonTie`).
        ordinal: ordinal labels of the points (:class:`services.learner.ordinal.OrdinalTerm`,
            ordinal-probit terms: a diagonal added to ``W``); ``None``: no labels.
    """

    winners: IntArray
    losers: IntArray
    weights: FloatArray
    is_tie: npt.NDArray[np.bool_] | None = None
    tie_term: TieTerm | None = None
    ordinal: OrdinalTerm | None = None

    @classmethod
    def from_pairs(
        cls,
        pairs: list[tuple[int, int]] | npt.ArrayLike,
        weights: npt.ArrayLike | None = None,
        *,
        ties: list[tuple[int, int]] | npt.ArrayLike | None = None,
        tie_weights: npt.ArrayLike | None = None,
        tie_term: TieTerm | None = None,
    ) -> Comparisons:
        """Build from ``(winner, loser)`` pairs; ``weights`` default to 1.

        ``ties`` (pairs of points with no preference, weights ``tie_weights``, default 1) need
        a ``tie_term``; they are appended after the preferences.
        """
        arr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        w = np.ones(len(arr)) if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (len(arr),):
            raise InputError("weights", f"has shape {w.shape}", f"pass {len(arr)} weights")
        t_arr = np.asarray([] if ties is None else ties, dtype=np.int64).reshape(-1, 2)
        tw = np.ones(len(t_arr)) if tie_weights is None else np.asarray(tie_weights, dtype=float)
        if tw.shape != (len(t_arr),):
            raise InputError("tie_weights", f"has shape {tw.shape}", f"pass {len(t_arr)} weights")
        if len(t_arr) and tie_term is None:
            raise InputError("tie_term", "is None but ties were given", "pass a tie likelihood")
        w = np.r_[w, tw]
        if np.any(w < 0.0) or not np.all(np.isfinite(w)):
            raise InputError("weights", "has negative or non-finite entries", "pass weights >= 0")
        if np.any(arr[:, 0] == arr[:, 1]) or np.any(t_arr[:, 0] == t_arr[:, 1]):
            raise InputError("pairs", "contains a pair (i, i)", "compare two different points")
        both = np.vstack([arr, t_arr])
        is_tie = np.r_[np.zeros(len(arr), bool), np.ones(len(t_arr), bool)] if len(t_arr) else None
        return cls(
            winners=both[:, 0].copy(), losers=both[:, 1].copy(), weights=w, is_tie=is_tie,
            tie_term=tie_term if len(t_arr) else None,
        )

    def __len__(self) -> int:
        return int(self.winners.size)

    def check(self, n: int) -> None:
        """Raise :class:`InputError` if an index is outside ``[0, n)``."""
        for name, idx in (("winners", self.winners), ("losers", self.losers)):
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise InputError(name, f"index outside [0, {n})", "index the executed actions")
        if self.ordinal is not None:
            self.ordinal.labels.check(n)


class TieTerm(Protocol):
    """Log-likelihood of a "no preference" as a function of ``z`` (symmetric, log-concave)."""

    def log_lik(self, z: FloatArray) -> FloatArray: ...

    def derivatives(self, z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]: ...


def _z(f: FloatArray, comps: Comparisons, scale: float) -> FloatArray:
    return (f[comps.winners] - f[comps.losers]) / scale


def _log_lik(z: FloatArray, comps: Comparisons, link: Link) -> FloatArray:
    """``(m,)`` unweighted log-likelihood of each term."""
    ll = np.asarray(link.log_lik(z), dtype=float)
    if comps.is_tie is not None and comps.tie_term is not None:
        t = comps.is_tie
        ll = np.where(t, 0.0, ll)
        ll[t] = comps.tie_term.log_lik(z[t])
    return ll


def _derivatives(
    z: FloatArray, comps: Comparisons, link: Link
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(d1, d2, d3)`` of each term's log-likelihood in ``z``, ``(m,)`` each."""
    d1, d2, d3 = (np.array(d, dtype=float) for d in link.derivatives(z))
    if comps.is_tie is not None and comps.tie_term is not None:
        t = comps.is_tie
        d1[t], d2[t], d3[t] = comps.tie_term.derivatives(z[t])
    return d1, d2, d3


def likelihood_terms(
    f: FloatArray, comps: Comparisons, link: Link
) -> tuple[float, FloatArray, FloatArray]:
    """Log-likelihood, its gradient and ``W`` (negative Hessian) at ``f``.

    Args:
        f: ``(n,)`` latent utilities.
        comps: comparisons over the ``n`` points.
        link: the pairwise link.

    Returns:
        ``(log_lik, grad (n,), W (n, n))``.
    """
    n = f.size
    s = link.scale
    z = _z(f, comps, s)
    d1, d2, _ = _derivatives(z, comps, link)
    c = comps.weights
    ll = float(np.sum(c * _log_lik(z, comps, link)))
    g = np.zeros(n)
    gk = c * d1 / s
    np.add.at(g, comps.winners, gk)
    np.add.at(g, comps.losers, -gk)
    W = np.zeros((n, n))
    wk = -c * d2 / s**2
    np.add.at(W, (comps.winners, comps.winners), wk)
    np.add.at(W, (comps.losers, comps.losers), wk)
    np.add.at(W, (comps.winners, comps.losers), -wk)
    np.add.at(W, (comps.losers, comps.winners), -wk)
    if comps.ordinal is not None:  # ordinal labels: a diagonal of W
        o = comps.ordinal
        ll_o, g_o, w_o, _ = ordinal_terms(f, o.labels, o.thresholds, o.noise)
        ll += ll_o
        g += g_o
        W[np.diag_indices(n)] += w_o
    return ll, g, W


def neg_log_posterior(
    f: npt.ArrayLike, *, K: FloatArray, comparisons: Comparisons, link: Link
) -> tuple[float, FloatArray, FloatArray]:
    """``psi(f)``, its gradient ``(n,)`` and Hessian ``(n, n)`` (up to an additive constant).

    Args:
        f: ``(n,)`` latent utilities.
        K: ``(n, n)`` prior covariance (positive definite).
        comparisons: comparisons over the ``n`` points.
        link: the pairwise link.
    """
    fa = np.asarray(f, dtype=float)
    L = cholesky(K, lower=True)
    alpha = cho_solve((L, True), fa)
    ll, g, W = likelihood_terms(fa, comparisons, link)
    Kinv = cho_solve((L, True), np.eye(fa.size))
    return 0.5 * float(fa @ alpha) - ll, alpha - g, Kinv + W


@dataclass(frozen=True)
class LaplacePosterior:
    """Laplace approximation ``N(mean, (K^{-1} + W)^{-1})`` over the training points.

    Attributes:
        mean: ``(n,)`` posterior mode ``f_hat`` [utility].
        alpha: ``(n,)`` ``K^{-1} f_hat``.
        chol_k: ``(n, n)`` lower Cholesky factor ``L`` of ``K``.
        chol_b: ``(n, n)`` lower Cholesky factor of ``B = I + L^T W L``.
        W: ``(n, n)`` negative log-likelihood Hessian at the mode.
        log_evidence: Laplace approximation of ``log p(data | hyperparameters)``.
        converged: whether Newton's method met its tolerance.
        iterations: Newton iterations used.
        newton_decrement: last ``grad^T Hess^{-1} grad`` (convergence measure).
    """

    mean: FloatArray
    alpha: FloatArray
    chol_k: FloatArray
    chol_b: FloatArray
    W: FloatArray
    log_evidence: float
    converged: bool
    iterations: int
    newton_decrement: float

    def covariance(self) -> FloatArray:
        """``(n, n)`` posterior covariance ``(K^{-1} + W)^{-1} = L B^{-1} L^T``."""
        X = solve_triangular(self.chol_b, self.chol_k.T, lower=True)
        return X.T @ X

    def predict(
        self, K_xs: FloatArray, K_ss: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray | None]:
        """Posterior mean and covariance at new points.

        Args:
            K_xs: ``(n, s)`` prior cross-covariance between the training and new points.
            K_ss: ``(s, s)`` prior covariance of the new points (with jitter), or ``None`` to
                skip the covariance.

        Returns:
            ``mean (s,)`` and ``cov (s, s)`` (or ``None``).
        """
        mean = K_xs.T @ self.alpha
        if K_ss is None:
            return mean, None
        A = solve_triangular(self.chol_k, K_xs, lower=True)
        C = solve_triangular(self.chol_b, A, lower=True)
        cov = K_ss - A.T @ A + C.T @ C
        return mean, 0.5 * (cov + cov.T)


def _factor_b(L: FloatArray, W: FloatArray) -> FloatArray:
    B = L.T @ W @ L
    B[np.diag_indices_from(B)] += 1.0
    return cholesky(B, lower=True)


def laplace_fit(
    K: FloatArray,
    comparisons: Comparisons,
    link: Link,
    *,
    f0: FloatArray | None = None,
    tol: float = 1e-20,
    max_iter: int = 100,
) -> LaplacePosterior:
    """Posterior mode by damped Newton's method, and the Laplace approximation there.

    The objective is strictly convex (log-concave links), so the mode is unique; the step is
    halved until ``psi`` decreases. Stops when the Newton decrement
    ``lambda^2 = grad^T Hess^{-1} grad`` drops below ``tol`` (affine invariant: ``lambda^2 / 2``
    bounds ``psi(f) - psi(f_hat)`` near the optimum) or the step stops changing ``f``.

    Args:
        K: ``(n, n)`` prior covariance over the training points (jitter included).
        comparisons: comparisons over the ``n`` points.
        link: the pairwise link.
        f0: ``(n,)`` starting point; zeros by default (as the paper's code).
        tol: Newton decrement tolerance [utility-objective units].
        max_iter: Newton iteration cap.
    """
    n = K.shape[0]
    comparisons.check(n)
    L = cholesky(K, lower=True)
    f = np.zeros(n) if f0 is None else np.array(f0, dtype=float)

    ordinal = comparisons.ordinal

    def psi(fv: FloatArray) -> tuple[float, FloatArray]:
        a = cho_solve((L, True), fv)
        z = _z(fv, comparisons, link.scale)
        value = 0.5 * float(fv @ a) - float(np.sum(comparisons.weights * _log_lik(
            z, comparisons, link)))
        if ordinal is not None:
            value -= ordinal_terms(fv, ordinal.labels, ordinal.thresholds, ordinal.noise)[0]
        return value, a

    value, alpha = psi(f)
    converged = False
    decrement = np.inf
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (iteration count is reported)
        _, g, W = likelihood_terms(f, comparisons, link)
        LB = _factor_b(L, W)
        # Newton target: f_new = (K^{-1} + W)^{-1} (W f + g) = L B^{-1} L^T (W f + g)
        b = W @ f + g
        f_new = L @ cho_solve((LB, True), L.T @ b)
        step = f_new - f
        grad = alpha - g
        decrement = float(-grad @ step)  # grad^T Hess^{-1} grad
        if decrement < tol:
            converged = True
            break
        t = 1.0
        while True:
            cand = f + t * step
            v_new, a_new = psi(cand)
            if v_new <= value + 1e-4 * t * (-decrement) or t < 1e-10:
                break
            t *= 0.5
        if np.max(np.abs(cand - f)) <= 1e-15 * (1.0 + np.max(np.abs(f))):
            f, value, alpha = cand, v_new, a_new
            converged = True
            break
        f, value, alpha = cand, v_new, a_new
    ll, _, W = likelihood_terms(f, comparisons, link)
    LB = _factor_b(L, W)
    log_ev = -0.5 * float(f @ alpha) + ll - float(np.sum(np.log(np.diag(LB))))
    return LaplacePosterior(
        mean=f,
        alpha=alpha,
        chol_k=L,
        chol_b=LB,
        W=W,
        log_evidence=log_ev,
        converged=converged,
        iterations=it,
        newton_decrement=decrement,
    )


def log_evidence_gradient(
    post: LaplacePosterior, dK: FloatArray, comparisons: Comparisons, link: Link
) -> FloatArray:
    """Gradient of :attr:`LaplacePosterior.log_evidence` w.r.t. kernel hyperparameters.

    ``d log q / d theta_j = 1/2 alpha^T dK_j alpha - 1/2 tr(R dK_j) + q^T dK_j alpha``, with
    ``R = K^{-1} - K^{-1} Sigma K^{-1}`` and the implicit term ``q = K^{-1} Sigma u``,
    ``u = d(-1/2 log|B|)/d f_hat`` (through ``W(f_hat)``; GPML Eq. 5.22-5.23).

    Args:
        post: the Laplace fit at these hyperparameters.
        dK: ``(p, n, n)`` derivatives of ``K`` w.r.t. the ``p`` hyperparameters.
        comparisons: the comparisons the fit used.
        link: the link the fit used.

    Returns:
        ``(p,)`` gradient.
    """
    L, LB, f, alpha = post.chol_k, post.chol_b, post.mean, post.alpha
    n = f.size
    s = link.scale
    eye = np.eye(n)
    Binv = cho_solve((LB, True), eye)
    # R = L^{-T} (I - B^{-1}) L^{-1}
    X = solve_triangular(L, eye - Binv, lower=True, trans="T")
    R = solve_triangular(L, X.T, lower=True, trans="T").T
    # Sigma = L B^{-1} L^T; per-comparison variance of f_w - f_l
    Y = solve_triangular(LB, L.T, lower=True)
    Sigma = Y.T @ Y
    wi, li = comparisons.winners, comparisons.losers
    var_k = Sigma[wi, wi] + Sigma[li, li] - 2.0 * Sigma[wi, li]
    z = _z(f, comparisons, s)
    _, _, d3 = _derivatives(z, comparisons, link)
    coef = -0.5 * var_k * (-comparisons.weights * d3 / s**3)
    u = np.zeros(n)
    np.add.at(u, wi, coef)
    np.add.at(u, li, -coef)
    if comparisons.ordinal is not None:  # W_ii += -d2_i: dW_ii / df_i = -d3_i
        o = comparisons.ordinal
        _, _, _, d3o = ordinal_terms(f, o.labels, o.thresholds, o.noise, third=True)
        assert d3o is not None
        u += -0.5 * np.diag(Sigma) * (-d3o)
    q = solve_triangular(L, cho_solve((LB, True), L.T @ u), lower=True, trans="T")
    v = 0.5 * alpha + q
    grad = np.einsum("i,pij,j->p", v, dK, alpha) - 0.5 * np.einsum("ij,pij->p", R, dK)
    return np.asarray(grad, dtype=float)
