"""Redelivery by lease (issue 12): a worker killed outright has its task re-queued and taken by
another worker within 30 s, even while that one is busy with a long solve, and however long
solves may run.

Real redis-server, real Celery workers (``services.local.harness.WorkerProcess``), real
IPOPT solves; the kill is SIGKILL of the victim's whole process group, mid-solve. (A survivor
with a single pool process, busy, takes the task only once its own solve ends: capacity, not
redelivery.)
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Callable
from datetime import datetime
from typing import Any

import pytest
import redis

from services.optimizer_worker.cache import GaitCache
from services.optimizer_worker.celery_app import Lease
from services.optimizer_worker.client import make_client_app, submit_batch
from services.optimizer_worker.settings import WorkerSettings
from shared.keys import held_key, lease_key
from shared.redis_client import RedisSettings
from shared.robot_model import AmberParams
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

#: The workers' NLP: coarse, no certificate (a solve of about a second).
OPTIONS = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False)
#: The survivor's long task: the deployed NLP (16 nodes, certified), which it builds inside
#: the task (15-60 s here).
LONG = SolverOptions()
MODEL_ID = AmberParams().model_id
A_STAR = [0.44, 0.54, 0.076, -0.6, 0.32]


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def test_reap_requeues_only_the_messages_of_an_expired_lease(redis_server: str) -> None:
    client = redis.Redis.from_url(redis_server)
    index = f"test-unacked-index-{os.getpid()}"
    restored: list[str] = []
    me = Lease(client, "me@h", unacked_index_key=index, restore=restored.append,
               ttl_s=5.0, period_s=1.0, held_ttl_s=60.0)
    alive = Lease(client, "alive@h", unacked_index_key=index, restore=restored.append,
                  ttl_s=5.0, period_s=1.0, held_ttl_s=60.0)
    dead = Lease(client, "dead@h", unacked_index_key=index, restore=restored.append,
                 ttl_s=0.2, period_s=0.05, held_ttl_s=60.0)
    try:
        for lease in (me, alive, dead):
            lease.renew()
        now = time.time()
        for tag, lease in (("t-me", me), ("t-alive", alive), ("t-dead", dead)):
            client.zadd(index, {tag: now})
            lease.hold(tag)
        client.zadd(index, {"t-unrecorded": now})  # taken, never recorded: kombu's backstop
        assert me.reap() == []  # every lease is live
        time.sleep(0.5)  # the dead one's lease expires (never renewed)
        assert not client.exists(lease_key(dead.instance))
        assert me.reap() == ["t-dead"]
        assert restored == ["t-dead"]
        # The next receiver of the re-queued message records it as its own.
        alive.hold("t-dead")
        assert client.get(held_key("t-dead")) == alive.instance.encode()
        assert me.reap() == []  # held by a live lease again
    finally:
        client.delete(index, *(held_key(t) for t in ("t-me", "t-alive", "t-dead")))
        for lease in (me, alive, dead):
            client.delete(lease.key)


def test_a_worker_reaps_only_once_its_own_lease_held_for_a_ttl(redis_server: str) -> None:
    client = redis.Redis.from_url(redis_server)
    index = f"test-unacked-index-tick-{os.getpid()}"
    now = [100.0]
    restored: list[str] = []
    me = Lease(client, "me@h", unacked_index_key=index, restore=restored.append,
               ttl_s=5.0, period_s=1.0, held_ttl_s=60.0, clock=lambda: now[0])
    try:
        client.zadd(index, {"t-gone": time.time()})
        client.set(held_key("t-gone"), "gone@h:1:abc", px=60_000)  # a lease never renewed
        assert me.tick() == []  # just (re)started: the others may not have renewed yet
        now[0] += 4.9
        assert me.tick() == []
        now[0] += 0.2
        assert me.tick() == ["t-gone"] and restored == ["t-gone"]
    finally:
        client.delete(index, held_key("t-gone"), me.key)


def test_a_restarted_node_name_does_not_revive_its_predecessors_lease(redis_server: str) -> None:
    client = redis.Redis.from_url(redis_server)
    a = Lease(client, "same@h", unacked_index_key="x", restore=lambda _t: None, ttl_s=5.0,
              period_s=1.0, held_ttl_s=5.0)
    b = Lease(client, "same@h", unacked_index_key="x", restore=lambda _t: None, ttl_s=5.0,
              period_s=1.0, held_ttl_s=5.0)
    assert a.instance != b.instance and a.key != b.key


@pytest.mark.slow  # a certified solve on the survivor, and a lease to expire
def test_a_killed_workers_task_is_solved_within_30_s_while_the_survivor_is_busy(
    redis_factory: Callable[..., Any], worker_factory: Callable[..., Any]
) -> None:
    url = redis_factory().url  # only these two workers consume from it
    # Two pool processes each (a deployed worker has one per core): the survivor's first
    # is busy with the long solve all along, its second takes the re-queued task.
    workers = [worker_factory(url, solver_options=OPTIONS, concurrency=2, wait=False)
               for _ in range(2)]
    for w in workers:
        w.wait_ready()
    settings = WorkerSettings(redis=RedisSettings(url=url, retry_budget_s=5.0),
                              solver_options=OPTIONS)
    # The defaults under test: the visibility timeout alone would re-queue after 120 s.
    assert settings.visibility_timeout_s > 60 and settings.lease_ttl_s <= 10
    app = make_client_app(settings)
    cache = GaitCache(redis.Redis.from_url(url))

    long_batch = submit_batch([[0.44, 0.54, 0.076, -0.6, 0.34]], options=LONG, app=app)
    long_id = long_batch.task_ids[0]
    deadline = time.monotonic() + 60
    survivor = None
    while survivor is None and time.monotonic() < deadline:
        survivor = next((w for w in workers if long_id in w.received()), None)
        time.sleep(0.02)
    assert survivor is not None, "no worker took the long solve"
    victim = next(w for w in workers if w is not survivor)

    # The short task goes to the victim: Redis serves the worker blocked longest first (the
    # survivor blocked again after taking the long one); if not, another one.
    for dc in (0.096, 0.086, 0.066):
        short_action = [0.44, 0.54, dc, -0.6, 0.32]
        short = submit_batch([short_action], app=app)
        short_id = short.task_ids[0]
        key = cache.key(MODEL_ID, OPTIONS.options_hash(), short_action)
        deadline = time.monotonic() + 60
        while cache.lock_holder(key) != short_id and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cache.lock_holder(key) == short_id, "nobody started the short solve"
        if short_id in victim.received():
            break
        short.results(timeout_s=60)
    assert short_id in victim.received(), "the busy worker took every short task"
    assert long_batch.pending, "the survivor is no longer busy: no test"
    t_kill = time.monotonic()
    wall_kill = time.time()
    victim.kill()  # SIGKILL, the whole process group

    out = short.results(timeout_s=60)[0]
    t_solved = time.monotonic() - t_kill
    busy_all_along = bool(long_batch.pending)
    assert out.error is None and out.result is not None and out.result.success, out.error
    long_out = long_batch.results(timeout_s=180)[0]
    requeued = re.findall(r"\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}): WARNING/MainProcess\] "
                          r"re-queued message \S+: its worker \S+ lost its lease", survivor.log())
    assert requeued, "the survivor never re-queued the killed worker's task"
    t_requeue = datetime.strptime(requeued[0], "%Y-%m-%d %H:%M:%S,%f").timestamp() - wall_kill
    t_rerun = (survivor.received_at(short_id) or float("nan")) - wall_kill
    print(f"\nkill -> re-queued {t_requeue:.1f} s -> taken by the survivor {t_rerun:.1f} s "
          f"-> solved {t_solved:.1f} s; the long solve still running then: {busy_all_along} "
          f"(load {_load()})")
    # Redelivered (re-queued and taken by the busy survivor's free process) within 30 s; its
    # solve then takes what the machine's load makes of it (1-3 s quiet, 24 s at load 11).
    assert t_requeue < 30.0 and t_rerun < 30.0
    assert t_solved < 90.0
    assert short_id in survivor.received()
    assert long_out.result is not None
    assert cache.solve_count(key) == 1  # the killed attempt never completed
