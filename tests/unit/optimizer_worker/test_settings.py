"""WorkerSettings, OptimizerClientSettings and the Celery configurations built from them (pure:
nothing connects)."""

from __future__ import annotations

import ssl
from typing import Any

import pytest
from pydantic import SecretStr, ValidationError

from services.optimizer_worker.celery_app import celery_config, make_app
from services.optimizer_worker.client import client_config, make_client_app
from services.optimizer_worker.settings import OptimizerClientSettings, WorkerSettings
from shared.errors import InputError
from shared.keys import SOLVE_QUEUE, SOLVE_TASK_NAME
from shared.redis_client import TRANSIENT_REDIS_ERRORS, RedisSettings


def test_defaults_keep_the_timing_chain() -> None:
    s = WorkerSettings()
    assert s.solve_time_limit_s < s.solve_wall_bound_s < s.effective_task_time_limit_s
    assert s.effective_task_time_limit_s < s.visibility_timeout_s
    # Under load a solve keeps its whole budget up to max_slowdown: Celery's hard limit too.
    assert s.effective_task_time_limit_s == pytest.approx(s.max_slowdown * (12.0 + 14.0))
    # A SIGKILLed worker's task is re-queued once its lease expired, at the next sweep.
    assert s.lease_ttl_s + 2 * s.lease_period_s <= 30.0
    assert s.lease_period_s * 2 < s.lease_ttl_s
    assert s.concurrency >= 1


def test_visibility_timeout_must_exceed_the_task_limit() -> None:
    with pytest.raises(ValidationError, match="visibility_timeout_s"):
        WorkerSettings(solve_time_limit_s=20.0, visibility_timeout_s=25.0)
    with pytest.raises(ValidationError, match="visibility_timeout_s"):  # 3 x (20 + 14) = 102
        WorkerSettings(solve_time_limit_s=20.0, visibility_timeout_s=100.0)
    s = WorkerSettings(solve_time_limit_s=30.0, max_slowdown=1.0, visibility_timeout_s=60.0)
    assert s.effective_task_time_limit_s == pytest.approx(44.0)
    assert s.solve_wall_bound_s == pytest.approx(30.0)


def test_the_task_limit_must_exceed_the_wall_bound_of_a_solve() -> None:
    with pytest.raises(ValidationError, match="max_slowdown"):  # 3 x 12 s of wall time
        WorkerSettings(task_time_limit_s=30.0)
    s = WorkerSettings(task_time_limit_s=30.0, max_slowdown=2.0)
    assert s.solve_wall_bound_s == pytest.approx(24.0)


def test_the_lease_must_fit_the_recovery_budget() -> None:
    with pytest.raises(ValidationError, match="recovery_budget_s"):
        WorkerSettings(lease_ttl_s=28.0, lease_period_s=2.0)
    with pytest.raises(ValidationError, match="lease_period_s"):
        WorkerSettings(lease_ttl_s=4.0, lease_period_s=2.0)
    with pytest.raises(ValidationError, match="max_slowdown"):
        WorkerSettings(max_slowdown=0.5)
    s = WorkerSettings(lease_ttl_s=28.0, lease_period_s=2.0, recovery_budget_s=40.0)
    assert s.lease_ttl_s == 28.0


def test_environment_prefix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAITPREF_CONCURRENCY", "3")
    monkeypatch.setenv("GAITPREF_BROKER_URL", "redis://10.0.0.5:6380/2")
    monkeypatch.setenv("GAITPREF_SOLVER_OPTIONS", '{"n_nodes": 12}')
    s = WorkerSettings()
    assert s.concurrency == 3
    assert s.resolved_broker_url == "redis://10.0.0.5:6380/2"
    assert s.resolved_cache_url == "redis://10.0.0.5:6380/2"
    assert s.solver_options.n_nodes == 12


def test_deployed_profile_refuses_a_passwordless_redis() -> None:
    s = WorkerSettings(profile="deployed", redis=RedisSettings(url="redis://redis:6379/0"))
    with pytest.raises(InputError, match="broker_url") as info:
        s.check_safe()
    assert "password" in str(info.value)
    WorkerSettings(profile="dev", redis=RedisSettings(url="redis://redis:6379/0")).check_safe()
    WorkerSettings(profile="deployed", redis=RedisSettings(url="redis://:s3cret@redis:6379/0")).check_safe()
    with pytest.raises(InputError, match="result_backend_url"):
        WorkerSettings(
            profile="deployed",
            redis=RedisSettings(url="redis://:s3cret@redis:6379/0"),
            result_backend_url="redis://redis:6379/1",
        ).check_safe()


def test_password_is_injected_into_urls_without_one() -> None:
    s = WorkerSettings(
        profile="deployed",
        redis=RedisSettings(url="redis://redis:6379/0", password=SecretStr("p@ss/word")),
    )
    s.check_safe()
    assert s.resolved_broker_url == "redis://:p%40ss%2Fword@redis:6379/0"
    kept = WorkerSettings(
        redis=RedisSettings(url="redis://:other@redis:6379/0", password=SecretStr("x"))
    )
    assert kept.resolved_broker_url == "redis://:other@redis:6379/0"


def test_tls_options_for_rediss() -> None:
    s = WorkerSettings(
        redis=RedisSettings(url="rediss://:pw@redis:6380/0", tls_ca_certs_path="/ca.pem")
    )
    conf = celery_config(s)
    assert conf["broker_use_ssl"] == {"ssl_cert_reqs": ssl.CERT_REQUIRED, "ssl_ca_certs": "/ca.pem"}
    assert conf["redis_backend_use_ssl"] == conf["broker_use_ssl"]
    assert "broker_use_ssl" not in celery_config(WorkerSettings())
    with pytest.raises(InputError, match="tls_cert_reqs"):
        WorkerSettings(
            profile="deployed",
            redis=RedisSettings(url="rediss://:pw@redis:6380/0", tls_cert_reqs="none"),
        ).check_safe()


def test_celery_config_is_durable() -> None:
    s = WorkerSettings(concurrency=2)
    conf = celery_config(s)
    assert conf["task_acks_late"] is True
    assert conf["task_reject_on_worker_lost"] is True
    assert conf["worker_prefetch_multiplier"] == 1
    assert conf["worker_concurrency"] == 2
    assert conf["task_time_limit"] == s.effective_task_time_limit_s
    transport = conf["broker_transport_options"]
    assert transport["visibility_timeout"] == s.visibility_timeout_s
    assert transport["unacked_restore_interval"] == s.unacked_restore_interval_s
    assert transport["unacked_restore_throttle"] == 1
    assert conf["task_routes"][SOLVE_TASK_NAME]["queue"] == SOLVE_QUEUE
    assert conf["task_default_queue"] == SOLVE_QUEUE
    assert conf["accept_content"] == ["json"]


def test_redis_fields_are_nested_and_keep_their_flat_names(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAITPREF_REDIS_PASSWORD", "from-env")
    monkeypatch.setenv("GAITPREF_REDIS__SOCKET_TIMEOUT_S", "3")
    monkeypatch.setenv("GAITPREF_REDIS__URL", "redis://nested:6379/0")
    s = WorkerSettings()
    assert s.redis.url == "redis://nested:6379/0"
    assert s.redis.socket_timeout_s == 3.0
    assert s.resolved_broker_url == "redis://:from-env@nested:6379/0"
    monkeypatch.setenv("GAITPREF_BROKER_URL", "redis://flat:6379/0")
    assert WorkerSettings().redis.url == "redis://flat:6379/0"  # the flat name wins
    flat: dict[str, Any] = {"broker_url": "redis://kw:6379/0", "connect_timeout_s": 2.0}
    given = WorkerSettings(**flat)
    assert given.redis.url == "redis://kw:6379/0" and given.redis.retry_budget_s == 2.0


def test_client_settings_embed_only_the_connection() -> None:
    c = OptimizerClientSettings(
        redis=RedisSettings(url="redis://b:6379/0"), cache_url="redis://b:6379/1"
    )
    assert c.resolved_result_backend_url == "redis://b:6379/0"
    assert c.resolved_cache_url == "redis://b:6379/1"
    with pytest.raises(ValidationError, match="concurrency"):
        OptimizerClientSettings(concurrency=2)  # type: ignore[call-arg]


def test_worker_config_extends_the_client_config() -> None:
    s = WorkerSettings(redis=RedisSettings(socket_timeout_s=3.0, socket_connect_timeout_s=1.0))
    client, worker = client_config(s), celery_config(s)
    for key, value in client.items():
        if key != "broker_transport_options":
            assert worker[key] == value, key
    assert client["broker_transport_options"].items() <= worker["broker_transport_options"].items()
    assert client["broker_transport_options"]["socket_timeout"] == 3.0
    assert client["result_backend_transport_options"]["socket_connect_timeout"] == 1.0
    assert "visibility_timeout" not in client["broker_transport_options"]
    assert not {"task_acks_late", "worker_concurrency", "task_time_limit"} & client.keys()


def test_the_client_app_has_no_task_and_refuses_an_unsafe_profile() -> None:
    app = make_client_app(WorkerSettings())
    assert SOLVE_TASK_NAME not in app.tasks
    with pytest.raises(InputError, match="broker_url"):
        make_client_app(OptimizerClientSettings(profile="deployed"))


def test_transient_redis_errors_are_retried_by_celery_options() -> None:
    s = WorkerSettings(transient_max_retries=3, transient_backoff_s=2, transient_backoff_max_s=9)
    task = make_app(s).tasks[SOLVE_TASK_NAME]
    assert set(task.autoretry_for) == set(TRANSIENT_REDIS_ERRORS)
    assert (task.max_retries, task.retry_backoff, task.retry_backoff_max) == (3, 2, 9)
    assert task.retry_jitter is True
    assert task.acks_late and task.reject_on_worker_lost
