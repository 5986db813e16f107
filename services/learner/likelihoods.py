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

A "no preference" can carry Davidson's tie likelihood (R. R. Davidson, "On extending the
Bradley-Terry model to accommodate ties in paired comparison experiments", JASA 1970):
``P(tie) = nu / (2 cosh(kappa z / 2) + nu)``, ``kappa z`` the Bradley-Terry (logit) difference
(``kappa = 1`` for the logistic link, 1.702 for the probit, whose ``Phi(z)`` is close to
``sigma(1.702 z)``). It is symmetric, largest at equal utilities and log-concave in ``z``
(``d^2/dz^2 log P = -kappa^2 (1 + nu cosh(h) / 2) / (2 cosh(h) + nu)^2 < 0``, ``h = kappa z / 2``),
so the Laplace objective stays strictly convex.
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


@dataclass(frozen=True)
class DavidsonTie:
    """``log P(tie | z) = log nu - log(2 cosh(kappa z / 2) + nu)``, elementwise on ``(m,)``.

    Attributes:
        nu: Davidson's tie parameter (``P(tie)`` at ``z = 0`` is ``nu / (2 + nu)``).
        kappa: the link's logit slope (1 logistic, 1.702 probit).
    """

    nu: float = 1.0
    kappa: float = 1.0

    def __post_init__(self) -> None:
        for field, v in (("nu", self.nu), ("kappa", self.kappa)):
            if not (np.isfinite(v) and v > 0.0):
                raise InputError(f"tie.{field}", f"is {v}", "pass a positive finite value")

    def _parts(self, z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(e, sign, D)``: ``e = exp(-|h|)``, ``sign(h)`` and ``D = 1 + e^2 + nu e``,
        so that ``2 cosh(h) + nu = D / e`` without overflow."""
        h = 0.5 * self.kappa * np.asarray(z, dtype=float)
        e = np.exp(-np.abs(h))
        return e, np.sign(h), 1.0 + e * e + self.nu * e

    def log_lik(self, z: FloatArray) -> FloatArray:
        _, _, D = self._parts(z)
        h = 0.5 * self.kappa * np.abs(np.asarray(z, dtype=float))
        # log(2 cosh h + nu) = |h| + log(D)
        return np.asarray(np.log(self.nu) - h - np.log(D), dtype=float)

    def probability(self, z: FloatArray) -> FloatArray:
        return np.exp(self.log_lik(z))

    def derivatives(self, z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(d/dz, d^2/dz^2, d^3/dz^3)`` of :meth:`log_lik`."""
        e, sg, D = self._parts(z)
        k, nu = self.kappa, self.nu
        e2 = e * e
        # with g = 2 cosh h + nu = D / e:  sinh h / g = sg (1 - e^2) / (2 D)
        d1 = -k * sg * (1.0 - e2) / (2.0 * D)
        # (1 + nu cosh(h) / 2) / g^2 = (e^2 + nu e (1 + e^2) / 4) / D^2
        d2 = -(k**2) * (e2 + 0.25 * nu * e * (1.0 + e2)) / D**2
        # d3 = -kappa^3 sinh(h) (nu^2 / 4 - 2 - nu cosh(h) / 2) / g^3, in e-form:
        # sinh h / g^3 = sg (1 - e^2) e^2 / (2 D^3); cosh h sinh h / g^3 = sg (1 - e^4) e / (4 D^3)
        sh_g3 = sg * (1.0 - e2) * e2 / (2.0 * D**3)
        chsh_g3 = sg * (1.0 - e2 * e2) * e / (4.0 * D**3)
        d3 = -(k**3) * ((0.25 * nu**2 - 2.0) * sh_g3 - 0.5 * nu * chsh_g3)
        return d1, d2, d3


def davidson_tie(link_name: str, nu: float = 1.0) -> DavidsonTie:
    """Davidson's tie term matched to a link (``kappa`` 1 logistic, 1.702 probit)."""
    if link_name not in ("probit", "logistic"):
        raise InputError("link", f"unknown link {link_name!r}", "use 'probit' or 'logistic'")
    return DavidsonTie(nu=nu, kappa=1.702 if link_name == "probit" else 1.0)


def make_link(name: str, preference_noise: float) -> ProbitLink | LogisticLink:
    """Link by name (``"probit"`` or ``"logistic"``)."""
    if name == "probit":
        return ProbitLink(preference_noise=preference_noise)
    if name == "logistic":
        return LogisticLink(preference_noise=preference_noise)
    raise InputError("link", f"unknown link {name!r}", "use 'probit' or 'logistic'")
