"""The simulator and model reproduce the paper's own released gaits (ICRA 2021, AMBER-3M).

Every successfully solved released gait (``ipopt.success == 1``) in ``icra2021/amber_p.json``
and ``amber_s.json`` is started from its ``x0`` with its Bezier coefficients and phase range
``[PHIP0, PHIPF]`` and walks 10 closed-loop steps (exact output linearization, eps = 15); the
first step, i.e. the released step itself, takes ``trajectory_params.T_v1`` within 1 %; the
Poincare map at the post-impact state after 10 steps has its leading eigenvalue below 1.

Gaits whose released data do not close on themselves are detected from the data alone
(:func:`simulate.closure_error`: the pre-impact pose ``(alpha[:, 5], pitch from PHIPF)``
relabelled vs. the pose of ``x0``); converged gaits close to <= 0.011 rad, the threshold is
0.015 rad. One released gait does not close (AMBER-P index 3, 0.020 rad): a property of the
data, asserted by :func:`test_the_released_gait_that_does_not_close_is_detected`, and it is
not walked.

Later steps are not held to the 1 %: the released ``x0`` is the fixed point of the paper's
13-node discretization, and the exact closed loop converges to its own fixed point nearby
(first-step return error 0.01-0.3); converged step times differ from ``T_v1`` by -3.4 to +15 %.

Cost: ~3 s per gait. A representative subset runs by default; the rest is ``slow``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from services.optimizer_worker import simulate as sim
from services.optimizer_worker.verify import result_from_released
from shared import released_gaits
from shared.robot_model import AmberParams

CLOSURE_THRESHOLD_RAD = 0.015
#: The released gaits whose data do not close on themselves (a property of the data).
NOT_CLOSING = {("amber_p", 3)}
#: Default-run subset: both a*, the worst-closing walking gait (AMBER-P 15) and the slowest
#: contracting gait (leading eigenvalue 0.84).
DEFAULT_SUBSET = {("amber_p", 19), ("amber_p", 15), ("amber_s", 26), ("amber_s", 9)}


def _all_gaits() -> list[tuple[str, dict[str, Any]]]:
    return [
        (name, g)
        for name in released_gaits.EXPERIMENTS
        for g in released_gaits.entries(name, converged_only=True)
    ]


def _cases() -> list[Any]:
    out = []
    for name, g in _all_gaits():
        if (name, g["index"]) in NOT_CLOSING:
            continue
        slow = (name, g["index"]) not in DEFAULT_SUBSET
        marks = [pytest.mark.slow] if slow else []
        out.append(pytest.param(name, g, id=f"{name}-{g['index']}", marks=marks))
    return out


def _closure(gait: dict[str, Any], params: AmberParams) -> float:
    res = result_from_released(gait, params)
    return sim.closure_error(res.alpha, res.theta_minus, res.x0, params)


@pytest.fixture(scope="module")
def params() -> AmberParams:
    return AmberParams()


def test_all_but_a_few_released_gaits_close_on_themselves(params: AmberParams) -> None:
    gaits = _all_gaits()
    assert len(gaits) == 54  # 22 AMBER-P + 32 AMBER-S converged solves
    errors = {(n, g["index"]): _closure(g, params) for n, g in gaits}
    open_ = {k for k, v in errors.items() if v > CLOSURE_THRESHOLD_RAD}
    assert open_ == NOT_CLOSING, open_
    closed = [v for v in errors.values() if v <= CLOSURE_THRESHOLD_RAD]
    assert float(np.median(closed)) < 2e-3
    assert max(closed) < 0.011


def test_the_released_gait_that_does_not_close_is_detected(params: AmberParams) -> None:
    """AMBER-P 3: its relabelled pre-impact pose misses x0 by 0.020 rad (released data)."""
    gait = released_gaits.entry("amber_p", 3)
    assert released_gaits.converged(gait)
    assert _closure(gait, params) == pytest.approx(0.0199, abs=5e-4)
    assert _closure(gait, params) > CLOSURE_THRESHOLD_RAD


@pytest.mark.parametrize(("name", "gait"), _cases())
def test_released_gait_walks_ten_steps(
    name: str, gait: dict[str, Any], params: AmberParams
) -> None:
    assert _closure(gait, params) <= CLOSURE_THRESHOLD_RAD
    res = result_from_released(gait, params)
    ctrl = sim.default_controller(params, res.alpha, res.theta_plus, res.theta_minus)
    walk = sim.simulate_walk(ctrl, res.x0, n_steps=10, nominal_step_time_s=res.step_time_s)
    assert not walk.fell, walk.fall_reason
    assert walk.n_completed == 10
    first = walk.steps[0]
    assert first.step_time_s == pytest.approx(res.step_time_s, rel=0.01)
    for step in walk.steps:
        assert step.min_normal_force_n > 0
        assert step.max_friction_ratio < params.friction_coefficient
    last = walk.steps[-1].x_plus
    assert last is not None
    pc = sim.poincare_eigenvalues(ctrl, last, central=False, nominal_step_time_s=res.step_time_s)
    assert pc.stable
    assert pc.max_abs_eigenvalue < 0.9
    assert abs(pc.eigenvalues[1]) < 0.01
