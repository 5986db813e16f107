"""Bezier virtual constraints and the state-based phase variable.

Paper Sec. II-A: the desired outputs are Bezier polynomials of degree M = 5 of the phase
``tau(q) = (theta(q) - theta_plus) / (theta_minus - theta_plus)``, ``theta = c q``::

    y_d(tau) = sum_k alpha[:, k] * C(M, k) tau^k (1 - tau)^(M - k)

Every function here uses only ``+ - * **`` and indexing, so it works on numpy floats/arrays and on
CasADi ``SX``/``MX`` symbols alike (the collocation builds its NLP from these same functions).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.errors import InputError
from shared.robot_model import ACTUATED, NU, NX, PAPER_OUTPUT_ORDER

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
    """Phase ``tau(q)`` [-]: ``q`` ``(nq,)`` [m, rad]; ``c`` ``(nq,)`` phase row [m/rad].

    The one definition of the phase: a float for a numeric ``q`` ``(nq,)``, ``(n,)`` for
    ``(nq, n)`` columns of configurations, a symbol for a CasADi ``q``.
    """
    if isinstance(q, np.ndarray):
        tau = (c @ q - theta_plus) / (theta_minus - theta_plus)
        return float(tau) if np.ndim(tau) == 0 else tau
    theta = sum(float(c[i]) * q[i] for i in range(len(c)) if c[i] != 0.0)
    return (theta - theta_plus) / (theta_minus - theta_plus)


def paper_to_project_alpha(alpha_paper: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Reorder released coefficients (rows RK, RH, LH, LK) to project rows (LH, LK, RH, RK)."""
    a = np.asarray(alpha_paper, dtype=float)
    if a.shape != (NU, DEGREE + 1):
        raise ValueError(f"alpha must be ({NU}, {DEGREE + 1}), got {a.shape}")
    # project row i <-> q index ACTUATED[i]; paper row k <-> q index PAPER_OUTPUT_ORDER[k]
    return np.stack([a[PAPER_OUTPUT_ORDER.index(j)] for j in ACTUATED])


@dataclass(frozen=True)
class BezierGait:
    """One HZD gait: the Bezier virtual constraints, the phase range, the fixed point, the period.

    The one gait type of the project: the optimizer produces it, the wire schemas carry its
    fields (:class:`shared.schemas.gait.BezierGaitFields`), both simulators and the trial summary
    run it.

    Attributes:
        alpha: ``(4, 6)`` Bezier coefficients, row ``i`` = actuated joint ``q[3 + i]`` (left hip,
            left knee, right hip, right knee) with the right leg in stance [rad].
        theta_plus: phase variable ``c q`` at the start of the step [m].
        theta_minus: phase variable at the end of the step [m].
        x0: ``(14,)`` post-impact state ``[q; v]`` (right leg in stance) [m, rad, m/s, rad/s].
        step_time_s: duration of one step [s].

    Raises:
        InputError: on a wrong shape, a non-finite value or an empty phase range.
    """

    alpha: npt.NDArray[np.float64]
    theta_plus: float
    theta_minus: float
    x0: npt.NDArray[np.float64]
    step_time_s: float

    def __post_init__(self) -> None:
        alpha = np.array(self.alpha, dtype=float)
        x0 = np.array(self.x0, dtype=float)
        if alpha.shape != (NU, DEGREE + 1):
            raise InputError(
                "alpha", f"has shape {alpha.shape}",
                f"pass ({NU}, {DEGREE + 1}) Bezier coefficients, rows in q order",
            )
        if x0.shape != (NX,):
            raise InputError("x0", f"has shape {x0.shape}", f"pass a ({NX},) state [q; v]")
        if not (np.all(np.isfinite(alpha)) and np.all(np.isfinite(x0))):
            raise InputError("alpha/x0", "are not finite", "pass finite coefficients and state")
        if self.theta_minus == self.theta_plus:
            raise InputError("theta_minus", "equals theta_plus", "pass a non-empty phase range")
        alpha.setflags(write=False)
        x0.setflags(write=False)
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "theta_plus", float(self.theta_plus))
        object.__setattr__(self, "theta_minus", float(self.theta_minus))
        object.__setattr__(self, "step_time_s", float(self.step_time_s))

    @property
    def phase_range(self) -> float:
        """``theta_minus - theta_plus`` [m]."""
        return self.theta_minus - self.theta_plus

    def phase(self, q: Any, c: npt.NDArray[np.float64]) -> Any:
        """Phase ``tau(q)`` [-] (:func:`phase`); ``c`` ``(nq,)`` the phase row [m/rad]."""
        return phase(q, c, self.theta_plus, self.theta_minus)

    def wire_fields(self) -> dict[str, Any]:
        """The gait as the JSON-ready fields of the wire schemas (lists and floats)."""
        return {
            "alpha": self.alpha.tolist(),
            "step_time_s": self.step_time_s,
            "theta_plus": self.theta_plus,
            "theta_minus": self.theta_minus,
            "x0": self.x0.tolist(),
        }
