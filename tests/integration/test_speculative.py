"""Speculative solves on a real redis-server and one real Celery worker process.

A pre-solve (``submit_batch(..., speculative=True)``) must never delay a real batch: the broker
serves real tasks first (kombu's priority lists), the worker reserves nothing ahead of its
process, and ``cancel()`` stops a speculative solve already running (a cooperative flag read
between IPOPT iterations) unless a real request for the same gait waits on it. The worker has
one pool process, so "who runs next" is the broker's and the worker's choice alone. Solves
are real IPOPT solves on the coarse 10-node mesh, without the certificate; the long ones are
actions whose iteration counts (deterministic, measured: 142, 250 and 500 iterations) make
them last seconds on any machine.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from celery import Celery
from pydantic import SecretStr

from services.local.harness import RedisServer, WorkerProcess
from services.optimizer_worker.cache import GaitCache
from services.optimizer_worker.client import BatchHandle, make_client_app, submit_batch
from services.optimizer_worker.settings import WorkerSettings
from services.optimizer_worker.tasks import CancelProbe
from shared import keys
from shared.redis_client import RedisSettings
from shared.robot_model import AmberParams
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

OPTIONS = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False, poincare_stability=False)
MODEL_ID = AmberParams().model_id
#: Short cold solves (60-80 IPOPT iterations) around the paper's a* gait.
SHORT = [
    [0.44, 0.54, 0.076, -0.6, 0.32],
    [0.49, 0.54, 0.076, -0.6, 0.32],
    [0.34, 0.54, 0.076, -0.6, 0.32],
    [0.34, 0.54, 0.076, -0.6, 0.37],
]
#: 142 iterations, converges.
MEDIUM = [0.6, 0.54, 0.076, -0.6, 0.22]
#: 250 iterations, converges.
LONG = [0.44, 0.54, 0.116, -0.6, 0.2]
#: Runs to IPOPT's 500-iteration cap (about 10-30 s): a solve that only a cancel ends early.
ENDLESS = [0.34, 0.54, 0.076, -0.6, 0.2]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    with RedisServer(tmp_path_factory.mktemp("redis-speculative")) as srv:
        yield srv


@pytest.fixture(scope="module")
def worker(
    server: RedisServer, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[WorkerProcess]:
    """One worker with one pool process; no warm starts (each solve as cold as measured)."""
    proc = WorkerProcess(
        server.url, log_path=tmp_path_factory.mktemp("worker") / "worker.log",
        solver_options=OPTIONS,
        env={"GAITPREF_MAX_WARM_START_DISTANCE": "0", "GAITPREF_SEED_LIBRARY": "false"},
    )
    with proc:
        proc.wait_ready(timeout_s=150)
        yield proc


@pytest.fixture
def app(server: RedisServer, worker: WorkerProcess) -> Iterator[Celery]:
    """A client app; the gait cache is emptied before each test (the queue is idle)."""
    settings = WorkerSettings(
        redis=RedisSettings(url=server.url, retry_budget_s=5.0), solver_options=OPTIONS
    )
    client = redis.Redis.from_url(settings.resolved_cache_url)
    for key in client.scan_iter(match=f"{keys.CACHE_PREFIX}:*"):
        client.delete(key)
    client.close()
    application = make_client_app(settings)
    yield application
    application.close()


def cache_of(server: RedisServer) -> GaitCache:
    return GaitCache(redis.Redis.from_url(server.url))


def gait_key(cache: GaitCache, action: list[float]) -> Any:
    return cache.key(MODEL_ID, OPTIONS.options_hash(), action)


def wait_until(predicate: Callable[[], bool], *, timeout_s: float, what: str) -> float:
    """Poll ``predicate`` every 10 ms; the wall-clock time it became true."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return time.time()
        time.sleep(0.01)
    raise AssertionError(f"not within {timeout_s:g} s: {what}")


def state(app: Celery, task_id: str | None) -> str:
    assert task_id is not None
    return str(app.AsyncResult(task_id).state)


def task_id(handle: BatchHandle, index: int = 0) -> str:
    tid = handle.task_ids[index]
    assert tid is not None, "served from the cache, not sent"
    return tid


def settle(app: Celery, *handles: BatchHandle) -> None:
    """Cancel what is left and wait until the worker finished or discarded all of it."""
    for handle in handles:
        handle.cancel(stop_running=True)
    ids = [t for h in handles for t in h.task_ids if t is not None]
    wait_until(
        lambda: all(state(app, t) in ("SUCCESS", "FAILURE", "REVOKED") for t in ids),
        timeout_s=90, what="the worker is idle again",
    )


def test_a_real_batch_is_solved_before_queued_speculative_ones(
    app: Celery, worker: WorkerProcess
) -> None:
    spec = submit_batch([MEDIUM, SHORT[0], SHORT[1]], app=app, speculative=True)
    first = task_id(spec, 0)
    wait_until(lambda: state(app, first) == "STARTED", timeout_s=60, what="s1 started")
    real = submit_batch([SHORT[2]], app=app)
    assert state(app, first) == "STARTED", "s1 ended before the real batch was queued"
    # The worker holds nothing but the running solve (no speculative task reserved ahead).
    assert [t for t in worker.received() if t in spec.task_ids] == [first]

    outcome = real.results(timeout_s=90)[0]
    assert outcome.success, outcome.error or (outcome.result and outcome.result.message)
    assert state(app, first) == "SUCCESS"
    ours = {*spec.task_ids, *real.task_ids}
    order = [t for t in worker.received() if t in ours]
    # s1 was running; the real one came next, before s2 and s3 queued before it.
    assert order[:2] == [first, task_id(real)], order
    settle(app, spec, real)


def test_a_promoted_speculative_batch_overtakes_the_other_speculative_ones(
    app: Celery, worker: WorkerProcess
) -> None:
    spec = submit_batch([MEDIUM, SHORT[0], SHORT[1]], app=app, speculative=True)
    first = task_id(spec, 0)
    wait_until(lambda: state(app, first) == "STARTED", timeout_s=60, what="s1 started")
    adopted = submit_batch([SHORT[3]], app=app, speculative=True)  # queued after s2, s3
    assert adopted.promote() == [task_id(adopted)]
    assert state(app, first) == "STARTED", "s1 ended before the promotion"
    assert not adopted.speculative and adopted.promote() == []

    outcome = adopted.results(timeout_s=90)[0]
    assert outcome.success, outcome.error or (outcome.result and outcome.result.message)
    ours = {*spec.task_ids, *adopted.task_ids}
    order = [t for t in worker.received() if t in ours]
    assert order[:2] == [first, task_id(adopted)], order
    settle(app, spec, adopted)


def test_cancel_stops_a_running_speculative_solve_and_the_worker_takes_the_next_task(
    app: Celery, worker: WorkerProcess, server: RedisServer
) -> None:
    spec = submit_batch([ENDLESS, SHORT[3]], app=app, speculative=True)
    running = task_id(spec, 0)
    wait_until(lambda: state(app, running) == "STARTED", timeout_s=60, what="solve started")
    real = submit_batch([SHORT[0]], app=app)  # queued behind the running speculative solve
    time.sleep(0.5)  # well inside the solve (10-30 s uncancelled)
    assert state(app, running) == "STARTED"

    cancelled_at = time.time()
    assert set(spec.cancel()) == {running, task_id(spec, 1)}
    stopped_at = wait_until(
        lambda: state(app, running) == "REVOKED", timeout_s=10, what="the solve stopped"
    )
    wait_until(lambda: worker.received_at(task_id(real)) is not None, timeout_s=10,
               what="the real task taken")
    received = worker.received_at(task_id(real))
    assert received is not None
    assert stopped_at - cancelled_at < 1.5, f"stopped {stopped_at - cancelled_at:.2f} s after"
    # log stamps have millisecond resolution; the real task waited for the stop only
    assert received - cancelled_at < 1.5, f"taken {received - cancelled_at:.2f} s after"
    outcome = real.results(timeout_s=60)[0]
    assert outcome.success and not outcome.cache_hit

    # Nothing of the cancelled solve is cached, neither as a gait nor as a failure.
    cache = cache_of(server)
    key = gait_key(cache, ENDLESS)
    assert cache.get(key) is None
    assert cache.client.get(key.last) is None
    assert cache.solve_count(key) == 0
    # The speculative task queued behind it was discarded unsolved.
    wait_until(lambda: state(app, task_id(spec, 1)) == "REVOKED", timeout_s=10,
               what="s2 revoked")
    # (the worker may still receive its message and discard it: a revoke does not unqueue it)
    s2 = gait_key(cache, SHORT[3])
    assert cache.get(s2) is None and cache.solve_count(s2) == 0
    assert "cancelled after" in worker.log()
    settle(app, spec, real)


def test_a_real_request_keeps_the_in_flight_speculative_solve_of_its_gait(
    app: Celery, worker: WorkerProcess, server: RedisServer
) -> None:
    cache = cache_of(server)
    key = gait_key(cache, LONG)
    spec = submit_batch([LONG], app=app, speculative=True)
    running = task_id(spec)
    wait_until(lambda: state(app, running) == "STARTED", timeout_s=60, what="solve started")
    real = submit_batch([LONG], app=app)  # the same gait, for real: waits on that solve
    time.sleep(0.5)
    spec.cancel()  # the loser's cancel must not stop the solve the real batch needs
    assert state(app, running) == "STARTED", "the solve ended before the cancel"

    outcome = real.results(timeout_s=90)[0]
    assert outcome.success, outcome.error or (outcome.result and outcome.result.message)
    assert outcome.cache_hit  # served by the speculative solve, through the cache
    assert state(app, running) == "SUCCESS"
    assert cache.solve_count(key) == 1
    # Its wanted set is empty again: every task that wanted the gait is done or cancelled.
    assert not server.client().exists(keys.solve_wanted_key(key.id))
    settle(app, spec, real)


def test_speculative_tasks_go_to_the_lowest_priority_list(server: RedisServer) -> None:
    """No worker reads this server's db 3: the tasks stay where the client put them."""
    url = server.url.rsplit("/", 1)[0] + "/3"
    settings = WorkerSettings(
        redis=RedisSettings(url=url, retry_budget_s=5.0), solver_options=OPTIONS
    )
    app = make_client_app(settings)
    client = redis.Redis.from_url(url)
    try:
        real = submit_batch([SHORT[0]], app=app, use_cache=False)
        spec = submit_batch([SHORT[1], SHORT[0]], app=app, use_cache=False, speculative=True)
        low = f"{keys.SOLVE_QUEUE}\x06\x16{keys.SPECULATIVE_SOLVE_PRIORITY}"
        assert client.llen(keys.SOLVE_QUEUE) == 1
        assert client.llen(low) == 2
        gait = gait_key(GaitCache(client), SHORT[0])
        assert client.smembers(keys.solve_wanted_key(gait.id)) == {
            task_id(real).encode(), task_id(spec, 1).encode()
        }
        spec.cancel()
        assert client.smembers(keys.solve_wanted_key(gait.id)) == {task_id(real).encode()}
        assert client.exists(keys.solve_cancel_key(task_id(spec, 1)))
        real.cancel()  # a real batch: no cooperative flag unless asked
        assert not client.exists(keys.solve_cancel_key(task_id(real)))
        # A promotion moves the queued message itself (same id, now priority 0), no copy.
        adopted = submit_batch([SHORT[2]], app=app, use_cache=False, speculative=True)
        assert adopted.promote() == [task_id(adopted)]
        assert client.llen(low) == 2 and client.llen(keys.SOLVE_QUEUE) == 2
        moved = json.loads(client.lindex(keys.SOLVE_QUEUE, 0))
        assert moved["headers"]["id"] == task_id(adopted)
        assert moved["properties"]["priority"] == keys.SOLVE_PRIORITY
        assert adopted.promote() == []
    finally:
        client.flushdb()
        client.close()
        app.close()


def test_cancel_probe_stops_only_a_flagged_task_nobody_else_wants(server: RedisServer) -> None:
    client = redis.Redis.from_url(server.url.rsplit("/", 1)[0] + "/4")
    now = [100.0]
    probe = CancelProbe(client, task_id="t1", gait_id="g", period_s=0.2, clock=lambda: now[0])
    try:
        client.sadd(keys.solve_wanted_key("g"), "t1", "t2")
        assert not probe()
        client.set(keys.solve_cancel_key("t1"), 1)
        now[0] += 0.25
        assert not probe()  # t2 still wants the gait
        client.srem(keys.solve_wanted_key("g"), "t2")
        now[0] += 0.1
        assert not probe()  # not read again within the period
        assert probe.read()  # unless read now (a solve about to store its gait does)
        now[0] += 0.15
        assert probe()
        client.delete(keys.solve_cancel_key("t1"))
        assert probe()  # stopped for good
    finally:
        client.flushdb()
        client.close()


def test_speculative_submit_is_a_keyword_of_the_learners_solve_client(
    server: RedisServer, tmp_path: Path
) -> None:
    from services.learner.experiment_adapters import CelerySolveClient

    url = server.url.rsplit("/", 1)[0] + "/5"
    settings = WorkerSettings(redis=RedisSettings(url=url, retry_budget_s=5.0),
                              solver_options=OPTIONS)
    client = CelerySolveClient(settings)
    raw = redis.Redis.from_url(url)
    try:
        batch = client.submit([SHORT[2]], speculative=True)
        assert batch.handle.speculative
        assert raw.llen(f"{keys.SOLVE_QUEUE}\x06\x16{keys.SPECULATIVE_SOLVE_PRIORITY}") == 1
        batch.cancel()
        assert raw.exists(keys.solve_cancel_key(task_id(batch.handle)))
    finally:
        raw.flushdb()
        raw.close()
        client.app.close()


def test_the_learner_and_worker_roles_may_cancel_and_probe(
    tmp_path: Path, deployed_acl: Callable[..., Path]
) -> None:
    """The deployment's ACL (deploy/redis/users.acl) allows the cancel traffic: Redis's ACL LOG
    stays empty while the learner submits and cancels a speculative batch and the worker's
    probe reads the flag and the wanted set."""
    acl = deployed_acl(admin=True)  # with the test's own admin, to read the ACL LOG
    with RedisServer(tmp_path / "redis", acl_path=acl,
                     acl_user=("healthcheck", "pw-healthcheck-x")) as srv:
        def as_role(user: str) -> WorkerSettings:
            return WorkerSettings(
                redis=RedisSettings(url=srv.url, username=user,
                                    password=SecretStr(f"pw-{user}-x"), retry_budget_s=5.0),
                solver_options=OPTIONS, profile="deployed",
            )

        learner = as_role("learner")
        app = make_client_app(learner)
        worker_client = redis.Redis(port=srv.port, username="worker", password="pw-worker-x")
        admin = redis.Redis(port=srv.port, username="admin", password="admin-pw")
        try:
            batch = submit_batch([SHORT[0]], app=app, settings=learner, speculative=True)
            gait = gait_key(GaitCache(admin), SHORT[0])
            probe = CancelProbe(worker_client, task_id=task_id(batch), gait_id=gait.id)
            assert not probe()
            adopted = submit_batch([SHORT[1]], app=app, settings=learner, speculative=True)
            assert adopted.promote() == [task_id(adopted)]  # EVALSHA, SCRIPT LOAD
            batch.cancel()
            assert probe.check()
            worker_client.srem(keys.solve_wanted_key(gait.id), task_id(batch))
            assert admin.acl_log() == []
        finally:
            app.close()
            worker_client.close()
            admin.close()
