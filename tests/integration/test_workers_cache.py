"""The gait cache against a real redis-server: keys, storage, nearest neighbour, single flight."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import pytest
import redis

from services.optimizer_worker.cache import GaitCache, LockBusyError
from shared.action_space import ActionSpace
from shared.schemas.gait import EssentialValues, GaitResult, WarmStart

pytestmark = pytest.mark.integration

MODEL = "amber-test"
OPTS = "opts0"
A = [0.45, 0.5, 0.07, -0.5, 0.3]


def make_result(action: list[float], *, success: bool = True, tag: float = 0.0) -> GaitResult:
    """A well-formed result record (test data for the store; no solver involved)."""
    return GaitResult(
        model_id=MODEL, options_hash=OPTS, action=action, success=success,
        status="Solve_Succeeded" if success else "Infeasible_Problem_Detected",
        message="", iterations=10, wall_time_s=0.1, max_violation=1e-9,
        alpha=[[tag] * 6 for _ in range(4)], step_time_s=0.7, theta_plus=-0.1,
        theta_minus=0.1, x0=[0.0] * 14,
        essential=EssentialValues(
            velocity_mps=action[0], clearance_tau=action[1], min_clearance_m=action[2],
            impact_velocity_mps=action[3], step_length_m=action[4],
        ),
        mcot=0.3, peak_torque_nm=50.0, min_normal_force_n=20.0, max_friction_ratio=0.2,
        warm_start=WarmStart(x=[tag, 1.0, 2.0]),
    )


@pytest.fixture
def cache(redis_server: str) -> Iterator[GaitCache]:
    client = redis.Redis.from_url(redis_server)
    client.flushdb()
    yield GaitCache(client, space=ActionSpace.paper_default())
    client.flushdb()
    client.close()


def test_keys_quantize_float_noise_but_not_grid_steps(cache: GaitCache) -> None:
    k = cache.key(MODEL, OPTS, A)
    assert cache.key(MODEL, OPTS, [a + 1e-9 for a in A]) == k
    other = list(A)
    other[2] += 0.02
    assert cache.key(MODEL, OPTS, other) != k
    assert cache.key(MODEL, "opts1", A) != k
    assert cache.key(MODEL, OPTS, [0.45, 0.5, 0.07, -1e-12, 0.3]).action_key.count("-0") == 0
    assert GaitCache.parse_id(k.id) == k


def test_only_successes_are_cached(cache: GaitCache) -> None:
    k = cache.put(make_result(A, tag=1.0))
    got = cache.get(k)
    assert got is not None and got.alpha[0][0] == 1.0
    assert cache.warm_start(k.id) == WarmStart(x=[1.0, 1.0, 2.0])
    b = [0.5, 0.5, 0.07, -0.5, 0.3]
    kb = cache.put(make_result(b, success=False))
    assert cache.get(kb) is None
    assert cache.client.get(kb.last) is not None
    assert cache.get_many([k, kb]) == [got, None]


def test_nearest_uses_grid_steps_and_skips_self(cache: GaitCache) -> None:
    one_step = [0.5, 0.5, 0.07, -0.5, 0.3]  # +1 grid step in velocity
    two_steps = [0.45, 0.5, 0.11, -0.5, 0.3]  # +2 grid steps in clearance
    far = [0.6, 0.7, 0.19, -0.8, 0.4]
    for action in (one_step, two_steps, far):
        cache.put(make_result(action))
    near = cache.nearest(MODEL, OPTS, A, max_distance=4.0)
    assert near is not None
    assert near[0] == cache.key(MODEL, OPTS, one_step).id
    assert near[1] == pytest.approx(1.0)
    assert cache.nearest(MODEL, OPTS, A, max_distance=0.5) is None
    assert cache.nearest(MODEL, "other-options", A, max_distance=100.0) is None
    cache.put(make_result(A))
    near_self = cache.nearest(MODEL, OPTS, A, max_distance=4.0)
    assert near_self is not None and near_self[0] != cache.key(MODEL, OPTS, A).id


def test_concurrent_requests_are_solved_once(cache: GaitCache) -> None:
    key = cache.key(MODEL, OPTS, A)
    calls: list[str | None] = []

    def slow_solve(ws: str | None) -> GaitResult:
        calls.append(ws)
        time.sleep(0.5)
        return make_result(A, tag=7.0)

    outcomes: list[bool] = []

    def request(i: int) -> None:
        out = cache.get_or_solve(
            key, slow_solve, token=f"task-{i}", lock_ttl_s=10.0,
            deadline_s=time.monotonic() + 10.0, poll_s=0.01,
        )
        assert out.result.alpha[0][0] == 7.0
        outcomes.append(out.cache_hit)

    threads = [threading.Thread(target=request, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=20)
    assert len(calls) == 1
    assert sorted(outcomes) == [False] + [True] * 5
    assert cache.solve_count(key) == 1
    assert cache.stats(MODEL, OPTS) == {"solves": 1, "hits": 5, f"solves|{key.action_key}": 1}
    assert cache.lock_holder(key) is None
    # Served from the cache afterwards without a new solve.
    again = cache.get_or_solve(
        key, slow_solve, token="late", lock_ttl_s=10.0, deadline_s=time.monotonic() + 1
    )
    assert again.cache_hit and len(calls) == 1


def _solver(calls: list[str | None], action: list[float]) -> Callable[[str | None], GaitResult]:
    def solve(ws: str | None) -> GaitResult:
        calls.append(ws)
        return make_result(action, tag=3.0)

    return solve


def test_a_dead_holders_lock_expires(cache: GaitCache) -> None:
    key = cache.key(MODEL, OPTS, A)
    assert cache.acquire(key, "dead-task", ttl_s=0.4)
    calls: list[str | None] = []
    t0 = time.monotonic()
    out = cache.get_or_solve(
        key, _solver(calls, A), token="alive", lock_ttl_s=5.0,
        deadline_s=time.monotonic() + 5.0, poll_s=0.02, warm_start_id="ws-id",
    )
    assert 0.3 < time.monotonic() - t0 < 3.0
    assert calls == ["ws-id"] and not out.cache_hit and out.warm_start_id == "ws-id"


def test_a_redelivered_task_takes_over_its_own_lock(cache: GaitCache) -> None:
    key = cache.key(MODEL, OPTS, A)
    assert cache.acquire(key, "task-1", ttl_s=60.0)
    calls: list[str | None] = []
    t0 = time.monotonic()
    cache.get_or_solve(
        key, _solver(calls, A), token="task-1", lock_ttl_s=5.0,
        deadline_s=time.monotonic() + 5.0,
    )
    assert time.monotonic() - t0 < 1.0 and len(calls) == 1
    assert cache.lock_holder(key) is None


def test_a_waiter_gives_up_at_its_deadline(cache: GaitCache) -> None:
    key = cache.key(MODEL, OPTS, A)
    assert cache.acquire(key, "busy", ttl_s=30.0)
    calls: list[str | None] = []
    with pytest.raises(LockBusyError):
        cache.get_or_solve(
            key, _solver(calls, A), token="other", lock_ttl_s=5.0,
            deadline_s=time.monotonic() + 0.3, poll_s=0.02,
        )
    assert calls == []


def test_waiters_receive_a_failed_result_without_solving_again(cache: GaitCache) -> None:
    key = cache.key(MODEL, OPTS, A)
    calls: list[str | None] = []

    def failing(ws: str | None) -> GaitResult:
        calls.append(ws)
        time.sleep(0.4)
        return make_result(A, success=False)

    results: list[GaitResult] = []

    def request(i: int) -> None:
        out = cache.get_or_solve(
            key, failing, token=f"t{i}", lock_ttl_s=10.0,
            deadline_s=time.monotonic() + 10.0, poll_s=0.01,
        )
        results.append(out.result)

    threads = [threading.Thread(target=request, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
        time.sleep(0.05)
    for t in threads:
        t.join(timeout=20)
    assert len(calls) == 1
    assert [r.success for r in results] == [False, False, False]
    assert cache.get(key) is None
