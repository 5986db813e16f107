"""Pairwise preference likelihoods (links): probit and logistic.

Paper: Tucker et al., ICRA 2021, Sec. IV-A. A comparison "``w`` preferred to ``l``" has
likelihood ``P(w > l | U) = link((U(w) - U(l)) / scale)`` with

* probit (the paper's released code; Chu & Ghahramani 2005): ``Phi(z)``,
  ``scale = sqrt(2) * c_p``;
* logistic (the paper's text): ``sigma(z) = 1 / (1 + exp(-z))``, ``scale = c_p``.

The paper's printed likelihood has the sign reversed (a typo): here it is always
``U(winner) - U(loser)``. Every link gives ``P(a > b) + P(b > a) = 1``.

A link provides ``log link(z)`` and its first three derivatives in ``z``; the Laplace
approximation needs two, the evidence gradient three.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt
from scipy.special import expit, log_expit, log_ndtr

from shared.errors import InputError

FloatArray = npt.NDArray[np.float64]

LinkName = Literal["probit", "logistic"]

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


class Link(Protocol):
    """``log p(z)`` of a pairwise link and its derivatives, all elementwise on ``(m,)``."""

    @property
    def name(self) -> str: ...

    @property
    def preference_noise(self) -> float: ...

    @property
    def scale(self) -> float:
        """Divisor of the utility difference: ``z = (U(w) - U(l)) / scale``."""
        ...

    def probability(self, z: FloatArray) -> FloatArray: ...

    def log_lik(self, z: FloatArray) -> FloatArray: ...

    def derivatives(self, z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(d/dz, d^2/dz^2, d^3/dz^3)`` of :meth:`log_lik`."""
        ...


def _check_noise(preference_noise: float) -> None:
    if not (np.isfinite(preference_noise) and preference_noise > 0.0):
        raise InputError(
            "preference_noise", f"is {preference_noise}", "pass a positive finite c_p"
        )


@dataclass(frozen=True)
class ProbitLink:
    """``P(w > l) = Phi((U(w) - U(l)) / (sqrt(2) c_p))``."""

    preference_noise: float = 0.02
    name: str = "probit"

    def __post_init__(self) -> None:
        _check_noise(self.preference_noise)

    @property
    def scale(self) -> float:
        return float(np.sqrt(2.0) * self.preference_noise)

    def probability(self, z: FloatArray) -> FloatArray:
        return np.exp(log_ndtr(np.asarray(z, dtype=float)))

    def log_lik(self, z: FloatArray) -> FloatArray:
        return np.asarray(log_ndtr(np.asarray(z, dtype=float)), dtype=float)

    def derivatives(self, z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        z = np.asarray(z, dtype=float)
        # inverse Mills ratio r = phi(z) / Phi(z), computed in log space (stable for z << 0)
        r = np.exp(-0.5 * z**2 - log_ndtr(z)) * _INV_SQRT_2PI
        d1 = r
        d2 = -r * (z + r)
        # d r / dz = -r (z + r); d2 = -(r z + r^2) -> d3 = -(r' z + r + 2 r r')
        dr = d2
        d3 = -(dr * z + r + 2.0 * r * dr)
        return d1, d2, d3


@dataclass(frozen=True)
class LogisticLink:
    """``P(w > l) = sigma((U(w) - U(l)) / c_p)``."""

    preference_noise: float = 0.02
    name: str = "logistic"

    def __post_init__(self) -> None:
        _check_noise(self.preference_noise)

    @property
    def scale(self) -> float:
        return float(self.preference_noise)

    def probability(self, z: FloatArray) -> FloatArray:
        return np.asarray(expit(np.asarray(z, dtype=float)), dtype=float)

    def log_lik(self, z: FloatArray) -> FloatArray:
        return np.asarray(log_expit(np.asarray(z, dtype=float)), dtype=float)

    def derivatives(self, z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        z = np.asarray(z, dtype=float)
        s = expit(z)
        sm = expit(-z)  # 1 - s, without cancellation
        d1 = sm
        d2 = -s * sm
        d3 = -s * sm * (sm - s)
        return d1, d2, d3


def make_link(name: str, preference_noise: float) -> ProbitLink | LogisticLink:
    """Link by name (``"probit"`` or ``"logistic"``)."""
    if name == "probit":
        return ProbitLink(preference_noise=preference_noise)
    if name == "logistic":
        return LogisticLink(preference_noise=preference_noise)
    raise InputError("link", f"unknown link {name!r}", "use 'probit' or 'logistic'")
