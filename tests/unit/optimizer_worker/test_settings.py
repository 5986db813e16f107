"""WorkerSettings and the Celery configuration built from it (pure: nothing connects)."""

from __future__ import annotations

import ssl

import pytest
from pydantic import SecretStr, ValidationError

from services.optimizer_worker.celery_app import SOLVE_TASK_NAME, celery_config
from services.optimizer_worker.settings import WorkerSettings
from shared.errors import InputError
from shared.keys import SOLVE_QUEUE


def test_defaults_keep_the_timing_chain() -> None:
    s = WorkerSettings()
    assert s.solve_time_limit_s < s.effective_task_time_limit_s < s.visibility_timeout_s
    # A SIGKILLed worker's task is restored within one visibility timeout plus a sweep.
    assert s.visibility_timeout_s + 2 * s.unacked_restore_interval_s <= 30.0
    assert s.concurrency >= 1


def test_visibility_timeout_must_exceed_the_task_limit() -> None:
    with pytest.raises(ValidationError, match="visibility_timeout_s"):
        WorkerSettings(solve_time_limit_s=20.0, visibility_timeout_s=25.0)
    with pytest.raises(ValidationError, match="recovery_budget_s"):
        WorkerSettings(solve_time_limit_s=30.0, visibility_timeout_s=60.0)
    s = WorkerSettings(solve_time_limit_s=30.0, visibility_timeout_s=60.0, recovery_budget_s=70.0)
    assert s.effective_task_time_limit_s == pytest.approx(38.0)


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
    s = WorkerSettings(profile="deployed", broker_url="redis://redis:6379/0")
    with pytest.raises(InputError, match="broker_url") as info:
        s.check_safe()
    assert "password" in str(info.value)
    WorkerSettings(profile="dev", broker_url="redis://redis:6379/0").check_safe()
    WorkerSettings(profile="deployed", broker_url="redis://:s3cret@redis:6379/0").check_safe()
    with pytest.raises(InputError, match="result_backend_url"):
        WorkerSettings(
            profile="deployed",
            broker_url="redis://:s3cret@redis:6379/0",
            result_backend_url="redis://redis:6379/1",
        ).check_safe()


def test_password_is_injected_into_urls_without_one() -> None:
    s = WorkerSettings(
        profile="deployed", broker_url="redis://redis:6379/0", redis_password=SecretStr("p@ss/word")
    )
    s.check_safe()
    assert s.resolved_broker_url == "redis://:p%40ss%2Fword@redis:6379/0"
    kept = WorkerSettings(broker_url="redis://:other@redis:6379/0", redis_password=SecretStr("x"))
    assert kept.resolved_broker_url == "redis://:other@redis:6379/0"


def test_tls_options_for_rediss() -> None:
    s = WorkerSettings(broker_url="rediss://:pw@redis:6380/0", tls_ca_certs_path="/ca.pem")
    conf = celery_config(s)
    assert conf["broker_use_ssl"] == {"ssl_cert_reqs": ssl.CERT_REQUIRED, "ssl_ca_certs": "/ca.pem"}
    assert conf["redis_backend_use_ssl"] == conf["broker_use_ssl"]
    assert "broker_use_ssl" not in celery_config(WorkerSettings())
    with pytest.raises(InputError, match="tls_cert_reqs"):
        WorkerSettings(
            profile="deployed", broker_url="rediss://:pw@redis:6380/0", tls_cert_reqs="none"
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
