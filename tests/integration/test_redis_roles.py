"""Redis roles and Celery remote control with real processes: a redis-server loading the
deployment's ACL (deploy/redis/users.acl rendered by deploy/redis/render-acl.sh), a real
optimizer worker as the ``worker`` user and a client as the ``learner`` user.

A solve goes through with nothing denied (Redis's own ACL LOG, read by a test-only admin user),
the operator tools may only read experiment records, the default user is off, a broadcast
``shutdown`` does not stop the worker while ``revoke`` still works, and its heartbeat key is
there while it runs and expires after it is killed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
import redis
from pydantic import SecretStr

from services.local.harness import RedisServer, WorkerProcess
from services.local.healthcheck import worker_alive
from services.optimizer_worker.celery_app import HEARTBEAT_TTL_S
from services.optimizer_worker.client import make_client_app, submit_batch
from services.optimizer_worker.settings import WorkerSettings
from shared import keys
from shared.redis_client import RedisSettings
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

# A roles test, not a solver test: the coarse mesh alone and no certificate (as the other
# worker delivery tests), so that a solve stays far inside the 26 s task limit under load.
OPTIONS = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False)
ACTION = [0.44, 0.54, 0.076, -0.6, 0.32]


@pytest.fixture
def acl_redis(tmp_path: Path, deployed_acl: Any) -> Any:
    acl = deployed_acl(admin=True)  # with the test's own admin, to read the ACL LOG
    with RedisServer(tmp_path / "redis", persistent=True, acl_path=acl,
                     acl_user=("healthcheck", "pw-healthcheck-x")) as server:
        yield server


def role(server: RedisServer, name: str, db: int = 0) -> redis.Redis:
    password = "admin-pw" if name == "admin" else f"pw-{name}-x"
    return redis.Redis(port=server.port, db=db, username=name, password=password,
                       socket_timeout=5)


def settings_as(server: RedisServer, user: str) -> WorkerSettings:
    return WorkerSettings(
        redis=RedisSettings(url=server.url, username=user, password=SecretStr(f"pw-{user}-x"),
                            retry_budget_s=5.0),
        solver_options=OPTIONS, profile="deployed",
    )


def test_roles_remote_control_and_heartbeat(acl_redis: RedisServer, tmp_path: Path) -> None:
    server = acl_redis
    admin = role(server, "admin")
    assert admin.config_get("maxmemory-policy") == {"maxmemory-policy": "noeviction"}
    assert admin.config_get("maxmemory") == {"maxmemory": str(256 * 1024 * 1024)}
    with pytest.raises(redis.exceptions.AuthenticationError):
        redis.Redis(port=server.port, socket_timeout=5).ping()  # default user off

    worker = WorkerProcess(server.url, log_path=tmp_path / "worker.log",
                           solver_options=OPTIONS,
                           env={"GAITPREF_REDIS__USERNAME": "worker",
                                "GAITPREF_REDIS_PASSWORD": "pw-worker-x",
                                "GAITPREF_PROFILE": "deployed"})
    with worker:
        worker.wait_ready(timeout_s=150)
        learner = settings_as(server, "learner")
        app = make_client_app(learner)
        outcome = submit_batch([ACTION], app=app, settings=learner).results(timeout_s=150)[0]
        assert outcome.error is None and outcome.result is not None, outcome.error

        # A broadcast shutdown (and the rest of remote control but revoke) is ignored.
        app.control.shutdown()
        app.control.broadcast("cancel_consumer", arguments={"queue": keys.SOLVE_QUEUE})
        time.sleep(3.0)
        assert worker.running, worker.log()[-2000:]
        assert "pidbox command error: KeyError('shutdown')" in worker.log()
        # Still consuming, and revoke (the one command kept) works on these users: the
        # second of two new solves is revoked while the worker runs the first.
        handle = submit_batch([[0.45, 0.54, 0.076, -0.6, 0.32], [0.46, 0.54, 0.076, -0.6, 0.32]],
                              app=app, settings=learner)
        deadline = time.monotonic() + 60
        while handle.task_ids[0] not in worker.received() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert handle.task_ids[1] in handle.cancel()
        deadline = time.monotonic() + 120
        states: list[str] = []
        while time.monotonic() < deadline:
            states = [app.AsyncResult(t).state for t in handle.task_ids]
            if states == ["SUCCESS", "REVOKED"]:
                break
            time.sleep(0.2)
        assert states == ["SUCCESS", "REVOKED"]
        app.close()

        node = f"{worker.name}@localhost"
        hb = admin.get(keys.worker_heartbeat_key(node))
        assert hb is not None and abs(float(hb) - time.time()) < HEARTBEAT_TTL_S
        assert 0 < admin.pttl(keys.worker_heartbeat_key(node)) <= HEARTBEAT_TTL_S * 1000
        assert worker_alive(settings_as(server, "worker"), hostname="localhost") == [node]

        # Nothing the worker and the learner did was denied by their roles.
        denied = admin.acl_log()
        assert denied == [], denied

        worker.kill()  # SIGKILL, whole group: no clean shutdown deletes the key
    deadline = time.monotonic() + HEARTBEAT_TTL_S + 2
    while admin.exists(keys.worker_heartbeat_key(node)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not admin.exists(keys.worker_heartbeat_key(node))
    assert worker_alive(settings_as(server, "worker"), hostname="localhost") == []


def test_operator_reads_records_only_and_healthcheck_only_pings(acl_redis: RedisServer) -> None:
    server = acl_redis
    admin = role(server, "admin", db=2)
    admin.set(f"{keys.EXPERIMENT_RECORD_PREFIX}:e1", "{}")
    admin.rpush(f"{keys.EXPERIMENT_RECORD_PREFIX}:e1:log", "x")
    admin.sadd(keys.EXPERIMENT_INDEX_KEY, "e1")
    operator = role(server, "operator", db=2)
    assert operator.get(f"{keys.EXPERIMENT_RECORD_PREFIX}:e1") == b"{}"
    assert operator.lrange(f"{keys.EXPERIMENT_RECORD_PREFIX}:e1:log", 0, -1) == [b"x"]
    assert operator.smembers(keys.EXPERIMENT_INDEX_KEY) == {b"e1"}
    # the store's checks of a missing record (gaitpref experiment show / report of a bad id)
    assert operator.sismember(keys.EXPERIMENT_INDEX_KEY, "e2") == 0
    assert operator.llen(f"{keys.EXPERIMENT_RECORD_PREFIX}:e1:log") == 1
    broker = role(server, "operator", db=0)
    for forbidden in (
        lambda: operator.set(f"{keys.EXPERIMENT_RECORD_PREFIX}:e1", "forged"),
        lambda: operator.delete(f"{keys.EXPERIMENT_RECORD_PREFIX}:e1"),
        lambda: broker.lpush(keys.SOLVE_QUEUE, "task"),
        lambda: broker.get("celery-task-meta-1"),
        lambda: broker.publish("/0.celery.pidbox", "shutdown"),
        lambda: broker.keys("*"),
    ):
        with pytest.raises(redis.exceptions.NoPermissionError):
            forbidden()
    health = role(server, "healthcheck")
    assert health.ping()
    with pytest.raises(redis.exceptions.NoPermissionError):
        health.get(f"{keys.EXPERIMENT_RECORD_PREFIX}:e1")
    worker = role(server, "worker", db=2)
    with pytest.raises(redis.exceptions.NoPermissionError):
        worker.get(f"{keys.EXPERIMENT_RECORD_PREFIX}:e1")
    with pytest.raises(redis.exceptions.NoPermissionError):
        worker.flushdb()
    with pytest.raises(redis.exceptions.NoPermissionError):
        worker.config_get("*")
    learner = role(server, "learner", db=1)
    with pytest.raises(redis.exceptions.NoPermissionError):
        learner.set(f"{keys.CACHE_PREFIX}:m:h:g:a", "forged gait")  # the cache is read only
