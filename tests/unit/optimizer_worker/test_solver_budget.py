"""The solve budget under load (issue 12): counted in CPU seconds with the wall time bounded by
``max_slowdown`` times it, so a worker given a fraction of its core still converges; a real
time-out is ``timed_out`` (not a verdict on the action), other failures are not.

A slowed worker is simulated by its wall clock: a clock that runs ``SLOW`` times as fast as
``time.perf_counter`` is what a solve sees when it gets ``1 / SLOW`` of its core (its CPU time,
and the work it does, unchanged). The budget is set from the IPOPT time of the same solve on the
real clock (``wall_time_s``).
"""

from __future__ import annotations

import time

import pytest

from services.optimizer_worker.solver import GaitSolver
from shared.errors import InputError
from shared.robot_model import AmberParams
from shared.schemas.gait import (
    TIMED_OUT_ERROR_PREFIX,
    TIMEOUT_STATUSES,
    SolverOptions,
    solve_timed_out,
)

#: Coarse mesh, no certificate: a cold solve of a fraction of a second.
OPTIONS = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False)
A_STAR = [0.44, 0.54, 0.076, -0.6, 0.32]
#: A gait that needs hundreds of iterations.
HARD = [0.6, 0.7, 0.05, -0.7, 0.25]
SLOW = 6.0


def _slow_clock() -> float:
    return SLOW * time.perf_counter()


@pytest.fixture(scope="module")
def solve_s() -> float:
    """IPOPT seconds of a cold solve of A_STAR on OPTIONS (the real clock)."""
    r = GaitSolver(AmberParams(), OPTIONS).solve(A_STAR)
    assert r.success, r.message
    return r.wall_time_s


def test_a_slowed_worker_solves_past_the_wall_cap_within_its_cpu_budget(solve_s: float) -> None:
    budget = OPTIONS.model_copy(update={"max_wall_time_s": 2.0 * solve_s})
    # The fixed wall-time cap (max_slowdown 1): a worker at a quarter of its core runs out.
    capped = GaitSolver(AmberParams(), budget, clock=_slow_clock)
    r = capped.solve(A_STAR)
    assert not r.success
    assert r.status == "Maximum_WallTime_Exceeded" and r.timed_out
    assert solve_timed_out(r)
    # Scaled: the same solve gets its CPU budget (the wall bound, 20 x, is far off).
    scaled = GaitSolver(AmberParams(), budget, max_slowdown=20.0, clock=_slow_clock)
    t0 = _slow_clock()
    r = scaled.solve(A_STAR)
    assert r.success, r.message
    assert not r.timed_out and not solve_timed_out(r)
    assert _slow_clock() - t0 > budget.max_wall_time_s  # on the slowed clock: past the cap
    # its CPU seconds are reported (one thread: at most its wall seconds, real clock)
    assert r.cpu_time_s is not None and 0 < r.cpu_time_s <= r.wall_time_s + 0.05


def test_a_genuine_time_out_is_marked_as_such() -> None:
    # A CPU budget of 50 ms, bounded in wall time at 4 x it: a hard gait runs out of either.
    short = GaitSolver(AmberParams(), OPTIONS.model_copy(update={"max_wall_time_s": 0.05}),
                       max_slowdown=4.0)
    t0 = time.perf_counter()
    r = short.solve(HARD)
    assert time.perf_counter() - t0 < 5.0
    assert not r.success
    assert r.status in TIMEOUT_STATUSES and r.timed_out, r.status
    assert "budget" in r.message


def test_a_solver_failure_is_not_a_time_out() -> None:
    few = GaitSolver(AmberParams(), OPTIONS.model_copy(update={"max_iter": 3}), max_slowdown=3.0)
    r = few.solve(HARD)
    assert not r.success and r.status == "Maximum_Iterations_Exceeded"
    assert not r.timed_out and not solve_timed_out(r)


def test_a_missing_result_is_a_time_out_only_by_its_error() -> None:
    assert solve_timed_out(None, TIMED_OUT_ERROR_PREFIX + "FAILURE: TimeLimitExceeded: 78 s")
    assert not solve_timed_out(None, "FAILURE: RejectedRequestError: request.action")
    assert not solve_timed_out(None, None)


def test_a_slowdown_bound_below_one_is_refused() -> None:
    with pytest.raises(InputError, match="max_slowdown"):
        GaitSolver(AmberParams(), OPTIONS, max_slowdown=0.5)
