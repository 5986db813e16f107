"""Bezier virtual constraints: derivatives, endpoints, backends and the released-data ordering."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import bezier, released_gaits
from shared.robot_model import NQ, AmberParams, swap_legs


def _released(name: str) -> list[dict[str, Any]]:
    return released_gaits.entries(name, converged_only=True)


def _alpha(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(4, 6))


taus = st.floats(min_value=-0.2, max_value=1.2, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(tau=taus, seed=st.integers(0, 10_000))
def test_first_and_second_derivative_match_finite_differences(tau: float, seed: int) -> None:
    alpha = _alpha(seed)
    h = 1e-6
    fd1 = (bezier.evaluate(alpha, tau + h) - bezier.evaluate(alpha, tau - h)) / (2 * h)
    fd2 = (bezier.evaluate_d1(alpha, tau + h) - bezier.evaluate_d1(alpha, tau - h)) / (2 * h)
    scale1 = 1.0 + float(np.abs(fd1).max())
    scale2 = 1.0 + float(np.abs(fd2).max())
    np.testing.assert_allclose(bezier.evaluate_d1(alpha, tau), fd1, rtol=0, atol=1e-6 * scale1)
    np.testing.assert_allclose(bezier.evaluate_d2(alpha, tau), fd2, rtol=0, atol=1e-5 * scale2)


@settings(max_examples=30, deadline=None)
@given(tau=taus, degree=st.integers(1, 7))
def test_bernstein_basis_is_a_partition_of_unity(tau: float, degree: int) -> None:
    assert sum(bezier.bernstein(tau, degree)) == pytest.approx(1.0, abs=1e-12)
    assert sum(bezier.bernstein_d1(tau, degree)) == pytest.approx(0.0, abs=1e-10)
    assert sum(bezier.bernstein_d2(tau, degree)) == pytest.approx(0.0, abs=1e-9)


def test_endpoint_values_and_slopes() -> None:
    alpha = _alpha(0)
    np.testing.assert_allclose(bezier.evaluate(alpha, 0.0), alpha[:, 0], atol=1e-15)
    np.testing.assert_allclose(bezier.evaluate(alpha, 1.0), alpha[:, 5], atol=1e-15)
    np.testing.assert_allclose(bezier.evaluate_d1(alpha, 0.0), 5 * (alpha[:, 1] - alpha[:, 0]))
    np.testing.assert_allclose(bezier.evaluate_d1(alpha, 1.0), 5 * (alpha[:, 5] - alpha[:, 4]))
    np.testing.assert_allclose(
        bezier.evaluate_d2(alpha, 0.0), 20 * (alpha[:, 2] - 2 * alpha[:, 1] + alpha[:, 0])
    )


def test_constant_coefficients_give_a_constant_curve() -> None:
    alpha = np.repeat(np.arange(4.0)[:, None], 6, axis=1)
    for tau in (0.0, 0.3, 1.0):
        np.testing.assert_allclose(bezier.evaluate(alpha, tau), np.arange(4.0), atol=1e-14)
        np.testing.assert_allclose(bezier.evaluate_d1(alpha, tau), 0.0, atol=1e-13)


@pytest.mark.parametrize("kind", ["SX", "MX"])
def test_numpy_and_casadi_agree(kind: str) -> None:
    sym = getattr(ca, kind)
    alpha_sym = sym.sym("alpha", 4, 6)
    tau_sym = sym.sym("tau")
    fun = ca.Function(
        "yd",
        [alpha_sym, tau_sym],
        [
            bezier.evaluate(alpha_sym, tau_sym),
            bezier.evaluate_d1(alpha_sym, tau_sym),
            bezier.evaluate_d2(alpha_sym, tau_sym),
        ],
    )
    rng = np.random.default_rng(3)
    for _ in range(20):
        alpha = rng.normal(size=(4, 6))
        tau = float(rng.uniform(-0.1, 1.1))
        out = fun(alpha, tau)
        for got, want in zip(
            out,
            (
                bezier.evaluate(alpha, tau),
                bezier.evaluate_d1(alpha, tau),
                bezier.evaluate_d2(alpha, tau),
            ),
            strict=True,
        ):
            np.testing.assert_allclose(np.asarray(got).ravel(), want, atol=1e-12)


def test_phase_numpy_and_casadi_agree() -> None:
    params = AmberParams()
    c = params.phase_coefficients()
    q_sym = ca.SX.sym("q", NQ)
    fun = ca.Function("tau", [q_sym], [bezier.phase(q_sym, c, -0.18, 0.15)])
    q = np.random.default_rng(4).normal(size=NQ)
    assert float(fun(q)) == pytest.approx(bezier.phase(q, c, -0.18, 0.15), abs=1e-14)
    assert bezier.phase(q, c, -0.18, 0.15) == pytest.approx((c @ q + 0.18) / 0.33, abs=1e-14)


@pytest.mark.parametrize("name", ["amber_p", "amber_s"])
def test_paper_to_project_ordering_against_released_x0(name: str) -> None:
    """Project row i is q[3 + i]: alpha_0 equals the joints of x0 (to the data's 1e-4)."""
    params = AmberParams()
    c = params.phase_coefficients()
    for gait in _released(name):
        alpha = bezier.paper_to_project_alpha(gait["bezier"]["matrix"])
        x0 = np.asarray(gait["x0"])
        np.testing.assert_allclose(alpha[:, 0], x0[3:7], atol=2e-4, err_msg=str(gait["index"]))
        # the phase of x0 is 0: tau(x0) = 0 with theta_plus = PHIP0
        tau0 = released_gaits.bezier_gait(gait).phase(x0[:NQ], c)
        assert abs(tau0) < 1e-3, gait["index"]
        # y_d(1) relabelled is close to the start pose (the gait closes on itself)
        end = np.zeros(NQ)
        end[3:7] = alpha[:, 5]
        np.testing.assert_allclose(swap_legs(end)[3:7], x0[3:7], atol=0.05)


def test_a_wrong_ordering_would_be_caught() -> None:
    gait = next(g for g in _released("amber_p") if g["index"] == 19)
    x0 = np.asarray(gait["x0"])
    raw = np.asarray(gait["bezier"]["matrix"])
    assert np.abs(raw[:, 0] - x0[3:7]).max() > 0.1
    assert np.abs(bezier.paper_to_project_alpha(raw)[:, 0] - x0[3:7]).max() < 1e-4


def test_paper_to_project_rejects_bad_shape() -> None:
    with pytest.raises(ValueError, match=r"\(4, 6\)"):
        bezier.paper_to_project_alpha(np.zeros((4, 5)))
