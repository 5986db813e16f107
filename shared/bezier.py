"""Bezier virtual constraints and the state-based phase variable.

Paper Sec. II-A: the desired outputs are Bezier polynomials of degree M = 5 of the phase
``tau(q) = (theta(q) - theta_plus) / (theta_minus - theta_plus)``, ``theta = c q``::

    y_d(tau) = sum_k alpha[:, k] * C(M, k) tau^k (1 - tau)^(M - k)

Every function here uses only ``+ - * **`` and indexing, so it works on numpy floats/arrays and on
CasADi ``SX``/``MX`` symbols alike (the collocation builds its NLP from these same functions).
"""

from __future__ import annotations

from math import comb
from typing import Any

import numpy as np
import numpy.typing as npt

DEGREE = 5


def bernstein(tau: Any, degree: int = DEGREE) -> list[Any]:
    """Bernstein basis ``[b_0(tau), ..., b_M(tau)]`` (a list, so symbols work too)."""
    return [comb(degree, k) * tau**k * (1 - tau) ** (degree - k) for k in range(degree + 1)]


def _differentiate(lower: list[Any], degree: int) -> list[Any]:
    """``d/dtau`` of a degree-``degree`` Bernstein combination, from the degree-1-lower terms.

    ``b_k^M' = M (b_{k-1}^{M-1} - b_k^{M-1})`` applied termwise to ``lower`` (length ``degree``).
    """
    out = []
    for k in range(degree + 1):
        left = lower[k - 1] if k >= 1 else 0
        right = lower[k] if k <= degree - 1 else 0
        out.append(degree * (left - right))
    return out


def bernstein_d1(tau: Any, degree: int = DEGREE) -> list[Any]:
    """``d b_k / d tau`` of :func:`bernstein` (length ``degree + 1``)."""
    return _differentiate(bernstein(tau, degree - 1), degree)


def bernstein_d2(tau: Any, degree: int = DEGREE) -> list[Any]:
    """``d^2 b_k / d tau^2`` of :func:`bernstein` (length ``degree + 1``)."""
    return _differentiate(bernstein_d1(tau, degree - 1), degree)


def _combine(alpha: Any, basis: list[Any]) -> Any:
    """``alpha @ basis`` for an ``(ny, M+1)`` coefficient matrix, backend-agnostic."""
    rows = alpha.shape[0]
    if isinstance(alpha, np.ndarray) and all(np.ndim(b) == 0 for b in basis):
        return alpha @ np.array(basis, dtype=float)
    import casadi as ca

    n = len(basis)
    return ca.vertcat(*[sum(alpha[i, k] * basis[k] for k in range(n)) for i in range(rows)])


def evaluate(alpha: Any, tau: Any) -> Any:
    """Desired outputs ``y_d(tau)``: ``(ny,)`` for ``alpha`` of shape ``(ny, 6)``."""
    return _combine(alpha, bernstein(tau, alpha.shape[1] - 1))


def evaluate_d1(alpha: Any, tau: Any) -> Any:
    """``d y_d / d tau`` at ``tau``: ``(ny,)``."""
    return _combine(alpha, bernstein_d1(tau, alpha.shape[1] - 1))


def evaluate_d2(alpha: Any, tau: Any) -> Any:
    """``d^2 y_d / d tau^2`` at ``tau``: ``(ny,)``."""
    return _combine(alpha, bernstein_d2(tau, alpha.shape[1] - 1))


def phase(
    q: Any, c: npt.NDArray[np.float64], theta_plus: float | Any, theta_minus: float | Any
) -> Any:
    """Phase ``tau(q)`` [-]: ``q`` ``(nq,)`` [m, rad]; ``c`` ``(nq,)`` phase row [m/rad]."""
    theta = sum(float(c[i]) * q[i] for i in range(len(c)) if c[i] != 0.0)
    return (theta - theta_plus) / (theta_minus - theta_plus)


def paper_to_project_alpha(alpha_paper: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Reorder released coefficients (rows RK, RH, LH, LK) to project rows (LH, LK, RH, RK)."""
    a = np.asarray(alpha_paper, dtype=float)
    if a.shape != (4, DEGREE + 1):
        raise ValueError(f"alpha must be (4, {DEGREE + 1}), got {a.shape}")
    # project row i <-> q index 3 + i; paper rows are q indices [6, 5, 3, 4]
    paper_q = [6, 5, 3, 4]
    return np.stack([a[paper_q.index(3 + i)] for i in range(4)])
