"""Real optimizer workers on a real redis-server: batches, cache, lost workers, broker restarts.

Worker processes are real Celery workers started as subprocesses (``OMP_NUM_THREADS=1``), each
building the real NLP at start-up; every gait is a real IPOPT solve (a coarse mesh keeps them
short). Solve counts come from the cache's counters, never from a clock.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import pytest
import redis

from services.optimizer_worker.cache import GaitCache
from services.optimizer_worker.client import (
    BatchHandle,
    GaitOutcome,
    make_client_app,
    submit_batch,
)
from services.optimizer_worker.settings import WorkerSettings
from services.optimizer_worker.tasks import RejectedRequestError
from shared.errors import BatchTimeoutError, InputError, ServiceUnavailableError
from shared.keys import SOLVE_TASK_NAME
from shared.redis_client import RedisSettings
from shared.robot_model import AmberParams
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

#: A coarse mesh: real solves of about a second on this machine.
# Delivery tests (queues, caches, lost workers): the coarse 10-node mesh alone and no
# certificate, so that a solve stays far inside the time limits on a loaded machine. The
# certified solve path is tested in tests/unit/optimizer_worker/test_certify.py and end to end
# in tests/integration/test_experiment.py and tests/e2e.
OPTIONS = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False)
MODEL_ID = AmberParams().model_id
#: The paper's AMBER-P a* and grid neighbours (project action order).
A_STAR = [0.44, 0.54, 0.076, -0.6, 0.32]


def neighbour(dv: float = 0.0, dl: float = 0.0, dc: float = 0.0) -> list[float]:
    a = list(A_STAR)
    a[0] = round(a[0] + dv, 6)
    a[2] = round(a[2] + dc, 6)
    a[4] = round(a[4] + dl, 6)
    return a


def settings_for(url: str) -> WorkerSettings:
    return WorkerSettings(
        redis=RedisSettings(url=url, retry_budget_s=5.0), solver_options=OPTIONS
    )


def cache_for(url: str) -> GaitCache:
    return GaitCache(redis.Redis.from_url(url))


def solve_counts(cache: GaitCache, actions: list[list[float]]) -> list[int]:
    h = OPTIONS.options_hash()
    return [cache.solve_count(cache.key(MODEL_ID, h, a)) for a in actions]


@pytest.fixture(scope="module")
def pool(redis_server: str, module_worker_factory: Callable[..., Any]) -> list[Any]:
    """Two single-process workers on the session redis, shared by the tests of this module."""
    workers = [module_worker_factory(redis_server, solver_options=OPTIONS, wait=False)
               for _ in range(2)]
    for w in workers:
        w.wait_ready()
    return workers


def test_batch_of_four_in_submission_order_then_served_from_cache(
    redis_server: str, pool: list[Any]
) -> None:
    actions = [neighbour(), neighbour(dv=0.05), neighbour(dl=-0.05), neighbour(dv=0.05, dl=-0.05)]
    cache = cache_for(redis_server)
    assert solve_counts(cache, actions) == [0, 0, 0, 0]
    app = make_client_app(settings_for(redis_server))
    progress: list[tuple[int, int, int]] = []

    def on_progress(outcome: GaitOutcome, done: int, total: int) -> None:
        progress.append((outcome.index, done, total))

    handle = submit_batch(actions, app=app, on_progress=on_progress)
    results = handle.results(timeout_s=150)

    assert [o.index for o in results] == [0, 1, 2, 3]
    for outcome, action in zip(results, actions, strict=True):
        assert outcome.error is None, outcome.error
        assert outcome.result is not None
        assert outcome.result.action == action
        assert outcome.result.model_id == MODEL_ID
        assert outcome.result.options_hash == OPTIONS.options_hash()
        assert not outcome.result.cache_hit
    assert sorted(i for i, _, _ in progress) == [0, 1, 2, 3]
    assert [d for _, d, _ in progress] == [1, 2, 3, 4]
    assert solve_counts(cache, actions) == [1, 1, 1, 1]
    assert all(o.success for o in results), [o.result.status for o in results if o.result]
    # Two workers, four gaits: the last two start after a neighbour is cached -> warm starts.
    assert sum(1 for o in results if o.result is not None and o.result.warm_start_id) >= 2

    # The same actions again, through the workers (client-side lookup off) and the client.
    via_workers = submit_batch(
        [actions[0], actions[2], actions[0]], app=app, use_cache=False
    ).results(timeout_s=60)
    assert [o.cache_hit for o in via_workers] == [True, True, True]
    assert all(o.task_id is not None for o in via_workers)
    direct = submit_batch([actions[1]], app=app).results(timeout_s=5)
    assert direct[0].cache_hit and direct[0].task_id is None
    assert direct[0].result is not None and results[1].result is not None
    assert direct[0].result.alpha == results[1].result.alpha
    assert solve_counts(cache, actions) == [1, 1, 1, 1]


def test_concurrent_requests_for_one_action_are_solved_once(
    redis_server: str, pool: list[Any]
) -> None:
    action = neighbour(dv=-0.05, dl=-0.05)
    cache = cache_for(redis_server)
    assert solve_counts(cache, [action]) == [0]
    app = make_client_app(settings_for(redis_server))
    # Two workers take the two copies at once: one solves, the other waits on the lock.
    results = submit_batch([action, action], app=app).results(timeout_s=90)
    assert all(o.result is not None and o.error is None for o in results)
    assert solve_counts(cache, [action]) == [1]
    assert sorted(o.cache_hit for o in results) == [False, True]
    a, b = (o.result for o in results)
    assert a is not None and b is not None and a.alpha == b.alpha


def test_malformed_payload_is_rejected_once_naming_the_field(
    redis_server: str, pool: list[Any]
) -> None:
    app = make_client_app(settings_for(redis_server))
    bad = app.send_task(SOLVE_TASK_NAME, args=[{"action": [0.44, 0.54]}])
    with pytest.raises(RejectedRequestError) as info:
        bad.get(timeout=30)
    assert info.value.field == "request.action"
    assert "5 items" in str(info.value) or "at least 5" in str(info.value)
    outside = app.send_task(SOLVE_TASK_NAME, args=[{"action": [0.9, 0.54, 0.076, -0.6, 0.32]}])
    with pytest.raises(RejectedRequestError, match=r"request\.action\.velocity_mps"):
        outside.get(timeout=30)
    assert bad.state == "FAILURE" and outside.state == "FAILURE"
    time.sleep(1.0)  # a retry would have been received again by now
    received = [tid for w in pool for tid in w.received()]
    assert received.count(bad.id) == 1 and received.count(outside.id) == 1
    # The client refuses bad actions before anything is sent, naming index and coordinate.
    with pytest.raises(InputError, match=r"actions\[1\]\.step_length_m"):
        submit_batch([A_STAR, [0.44, 0.54, 0.076, -0.6, 0.9]], app=app)


@pytest.mark.slow  # >= 10 s by design: the survivor re-queues once the victim's lease lapsed
def test_sigkilled_worker_mid_solve_batch_completes_each_action_once(
    redis_factory: Callable[..., Any], worker_factory: Callable[..., Any]
) -> None:
    redis_server = redis_factory().url  # only these two workers consume from it
    victim, survivor = (
        worker_factory(redis_server, solver_options=OPTIONS, wait=False) for _ in range(2)
    )
    victim.wait_ready()
    survivor.wait_ready()
    actions = [neighbour(dc=0.02), neighbour(dc=0.02, dv=-0.05), neighbour(dc=0.04),
               neighbour(dc=0.04, dl=0.05)]
    cache = cache_for(redis_server)
    assert solve_counts(cache, actions) == [0, 0, 0, 0]
    app = make_client_app(settings_for(redis_server))
    handle = submit_batch(actions, app=app)

    # Kill the victim while it holds the solve lock of its task (i.e. mid-solve).
    deadline = time.monotonic() + 60
    killed_task: str | None = None
    while killed_task is None and time.monotonic() < deadline:
        for tid in victim.received():
            if tid in handle.task_ids:
                idx = handle.task_ids.index(tid)
                key = cache.key(MODEL_ID, OPTIONS.options_hash(), actions[idx])
                if cache.lock_holder(key) == tid:
                    killed_task = tid
        time.sleep(0.02)
    assert killed_task is not None, "the victim never started a solve"
    t_kill = time.monotonic()
    wall_kill = time.time()
    victim.kill()

    results = handle.results(timeout_s=120)
    assert [o.index for o in results] == [0, 1, 2, 3]
    assert all(o.error is None and o.result is not None for o in results)
    assert [o.result.action for o in results if o.result] == actions
    rerun_at = survivor.received_at(killed_task)
    assert rerun_at is not None, "the killed worker's task never ran again"
    # The survivor re-queues it once the victim's lease (10 s) lapsed, at its next sweep (2 s);
    # the visibility timeout (120 s) is only the backstop.
    assert rerun_at - wall_kill < 30.0
    assert "lost its lease" in survivor.log()
    assert time.monotonic() - t_kill < 90
    # Exactly one solve per action: the killed attempt never completed, its rerun did.
    assert solve_counts(cache, actions) == [1, 1, 1, 1]


def _restart_batch(handle: BatchHandle, server_restart: Callable[[], None]) -> list[GaitOutcome]:
    first = next(handle.as_completed(timeout_s=90))
    assert first.result is not None
    server_restart()
    return handle.results(timeout_s=120)


def test_redis_restart_mid_batch_client_reconnects_and_completes(
    redis_factory: Callable[..., Any], worker_factory: Callable[..., Any]
) -> None:
    server = redis_factory()  # its own, non-persistent: a restart loses queue and results
    url: str = server.url
    worker_factory(url, solver_options=OPTIONS)
    actions = [neighbour(dl=0.05), neighbour(dl=0.05, dv=0.05), neighbour(dl=0.05, dc=0.02)]
    app = make_client_app(settings_for(url))
    handle = submit_batch(actions, app=app)
    t0 = time.monotonic()
    results = _restart_batch(handle, lambda: server.restart(down_s=1.0))
    assert time.monotonic() - t0 < 130
    assert [o.index for o in results] == [0, 1, 2]
    assert all(o.result is not None for o in results), [o.error for o in results]
    assert handle.resubmissions >= 1


def test_unreachable_redis_fails_clearly_and_does_not_hang(
    redis_factory: Callable[..., Any],
) -> None:
    server = redis_factory()
    url: str = server.url
    server.stop()
    settings = WorkerSettings(
        redis=RedisSettings(url=url, retry_budget_s=2.0), solver_options=OPTIONS
    )
    t0 = time.monotonic()
    with pytest.raises(ServiceUnavailableError, match="Redis unreachable"):
        submit_batch([A_STAR], app=make_client_app(settings))
    assert time.monotonic() - t0 < 15


def test_batch_timeout_and_cancel_without_workers(redis_factory: Callable[..., Any]) -> None:
    server = redis_factory()
    url: str = server.url
    app = make_client_app(settings_for(url))
    handle = submit_batch([A_STAR, neighbour(dv=0.05)], app=app)
    t0 = time.monotonic()
    with pytest.raises(BatchTimeoutError, match="2 of 2 gaits"):
        handle.results(timeout_s=1.0)
    assert time.monotonic() - t0 < 5
    revoked = handle.cancel()
    assert sorted(revoked) == sorted(t for t in handle.task_ids if t)
    assert list(handle.as_completed(timeout_s=1.0)) == []


def test_a_solve_past_the_hard_limit_ends_as_a_failed_result(
    redis_factory: Callable[..., Any], worker_factory: Callable[..., Any]
) -> None:
    url = redis_factory().url
    # The solve budget comes from the solve limit: 50 ms of CPU stops any cold solve.
    worker_factory(url, solver_options=OPTIONS, env={"GAITPREF_SOLVE_TIME_LIMIT_S": "0.05"})
    app = make_client_app(settings_for(url))
    t0 = time.monotonic()
    out = submit_batch([A_STAR], app=app).results(timeout_s=60)[0]
    assert time.monotonic() - t0 < 30
    assert out.error is None and out.result is not None
    assert not out.result.success
    assert "time" in out.result.status.lower(), out.result.status
    assert out.result.timed_out and out.timed_out  # a time-out, not a verdict on the action
    cache = cache_for(url)
    key = cache.key(MODEL_ID, OPTIONS.options_hash(), A_STAR)
    assert cache.get(key) is None and cache.solve_count(key) == 1  # failures are not cached


def test_cancel_revokes_the_unstarted_gaits_of_a_stale_batch(
    redis_factory: Callable[..., Any], worker_factory: Callable[..., Any]
) -> None:
    url = redis_factory().url
    worker = worker_factory(url, solver_options=OPTIONS)
    app = make_client_app(settings_for(url))
    actions = [neighbour(dv=-0.1), neighbour(dv=-0.1, dl=0.05), neighbour(dv=-0.1, dc=0.02)]
    handle = submit_batch(actions, app=app)
    deadline = time.monotonic() + 60
    while not worker.received() and time.monotonic() < deadline:
        time.sleep(0.02)
    revoked = handle.cancel()
    assert handle.task_ids[1] in revoked and handle.task_ids[2] in revoked
    # The running solve finishes; the worker then discards the revoked ones, unsolved.
    deadline = time.monotonic() + 60
    states: list[str] = []
    while time.monotonic() < deadline:
        states = [app.AsyncResult(t).state for t in handle.task_ids[1:]]
        if states == ["REVOKED", "REVOKED"]:
            break
        time.sleep(0.1)
    assert states == ["REVOKED", "REVOKED"]
    assert solve_counts(cache_for(url), actions)[1:] == [0, 0]
