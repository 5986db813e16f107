"""Links: P(a > b) + P(b > a) = 1 (hypothesis), derivatives, and the paper's probit scale."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import norm

from services.learner.likelihoods import LogisticLink, ProbitLink, make_link
from shared.errors import InputError

finite = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(ua=finite, ub=finite, cp=st.floats(min_value=1e-3, max_value=10.0),
       name=st.sampled_from(["probit", "logistic"]))
def test_probabilities_of_both_orders_sum_to_one(
    ua: float, ub: float, cp: float, name: str
) -> None:
    link = make_link(name, cp)
    z = np.array([(ua - ub) / link.scale])
    p_ab = link.probability(z)[0]
    p_ba = link.probability(-z)[0]
    assert p_ab + p_ba == pytest.approx(1.0, abs=1e-12)
    assert 0.0 <= p_ab <= 1.0


def test_probit_is_the_paper_formula() -> None:
    link = ProbitLink(0.02)
    diff = np.array([-0.05, 0.0, 0.01, 0.08])
    np.testing.assert_allclose(
        link.probability(diff / link.scale), norm.cdf(diff / (np.sqrt(2) * 0.02)), rtol=1e-12
    )


@pytest.mark.parametrize("link", [ProbitLink(0.3), LogisticLink(0.3)])
def test_derivatives_finite_differences(link: ProbitLink | LogisticLink) -> None:
    # central differences lose digits far in the tail (|z| > 10: z + r cancels), so stay inside
    z = np.linspace(-10.0, 8.0, 77)
    d1, d2, d3 = link.derivatives(z)
    h = 1e-5
    f = link.log_lik
    np.testing.assert_allclose(d1, (f(z + h) - f(z - h)) / (2 * h), rtol=1e-6, atol=1e-9)
    g1 = lambda x: link.derivatives(x)[0]  # noqa: E731
    g2 = lambda x: link.derivatives(x)[1]  # noqa: E731
    np.testing.assert_allclose(d2, (g1(z + h) - g1(z - h)) / (2 * h), rtol=1e-6, atol=1e-9)
    h3 = 1e-4  # larger step: d2 carries more rounding in the tail (truncation ~ h^2 |d5|)
    np.testing.assert_allclose(d3, (g2(z + h3) - g2(z - h3)) / (2 * h3), rtol=1e-5, atol=1e-7)


def test_log_lik_stable_far_in_the_tail() -> None:
    for link in (ProbitLink(1.0), LogisticLink(1.0)):
        v = link.log_lik(np.array([-200.0]))
        assert np.isfinite(v).all()
        assert np.all(np.isfinite(link.derivatives(np.array([-200.0]))))
    # probit asymptotics: log Phi(z) ~ -z^2/2, so d1 ~ -z and d2 -> -1 as z -> -inf
    d1, d2, _ = ProbitLink(1.0).derivatives(np.array([-200.0]))
    assert d1[0] == pytest.approx(200.0, rel=1e-4)
    assert d2[0] == pytest.approx(-1.0, rel=1e-3)


def test_unknown_link_and_bad_noise() -> None:
    with pytest.raises(InputError, match="link"):
        make_link("cauchy", 0.1)
    with pytest.raises(InputError, match="preference_noise"):
        ProbitLink(0.0)
