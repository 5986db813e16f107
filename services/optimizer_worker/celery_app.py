"""The Celery application of the optimizer workers (Redis broker and result backend).

Durable delivery (Celery ``userguide/optimizing.rst``, ``tasks.rst``): a task is acknowledged
only after it ran (``acks_late``), is re-queued if its worker process dies
(``task_reject_on_worker_lost``), each process reserves one task at a time (prefetch 1), and
kombu's Redis transport re-queues the unacknowledged task of a worker killed outright after
``visibility_timeout`` (see :mod:`services.optimizer_worker.settings` for the timing chain).
"""

from __future__ import annotations

from typing import Any

from celery import Celery

from services.optimizer_worker.settings import WorkerSettings
from shared.keys import SOLVE_QUEUE

#: Registered name of the one task.
SOLVE_TASK_NAME = "gaitpref.solve_gait"


def celery_config(settings: WorkerSettings) -> dict[str, Any]:
    """The Celery configuration for ``settings`` (a plain dict, for inspection and tests)."""
    broker_url = settings.resolved_broker_url
    backend_url = settings.resolved_result_backend_url
    transport: dict[str, Any] = {
        "visibility_timeout": settings.visibility_timeout_s,
        "unacked_restore_interval": settings.unacked_restore_interval_s,
        # Scan on every sweep: the sweep period is then unacked_restore_interval alone.
        "unacked_restore_throttle": 1,
        # A publish to a vanished broker fails instead of waiting forever on a dead socket.
        "socket_timeout": 10.0,
        "socket_connect_timeout": 5.0,
        "socket_keepalive": True,
        "health_check_interval": 10,
        "retry_on_timeout": True,
    }
    conf: dict[str, Any] = {
        "broker_url": broker_url,
        "result_backend": backend_url,
        "broker_transport_options": transport,
        "result_backend_transport_options": {
            "socket_timeout": 10.0,
            "socket_connect_timeout": 5.0,
            "retry_policy": {"max_retries": 5, "interval_start": 0.2, "interval_step": 0.5},
        },
        "broker_connection_retry_on_startup": True,
        "broker_connection_max_retries": None,
        # Keep a running solve when the broker connection drops: its result is stored once the
        # backend is back (the client re-publishes tasks a restarted broker lost).
        "worker_cancel_long_running_tasks_on_connection_loss": False,
        "result_backend_always_retry": True,
        "result_backend_max_retries": 20,
        "task_serializer": "json",
        "result_serializer": "json",
        "accept_content": ["json"],
        "result_accept_content": ["json"],
        "result_expires": settings.result_expires_s,
        "task_default_queue": SOLVE_QUEUE,
        "task_routes": {SOLVE_TASK_NAME: {"queue": SOLVE_QUEUE}},
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "task_acks_on_failure_or_timeout": True,
        "worker_prefetch_multiplier": 1,
        "task_track_started": True,
        "task_time_limit": settings.effective_task_time_limit_s,
        "worker_concurrency": settings.concurrency,
        "worker_send_task_events": False,
        "worker_enable_remote_control": True,
    }
    broker_ssl = settings.ssl_options(broker_url)
    if broker_ssl is not None:
        conf["broker_use_ssl"] = broker_ssl
    backend_ssl = settings.ssl_options(backend_url)
    if backend_ssl is not None:
        conf["redis_backend_use_ssl"] = backend_ssl
    return conf


def make_app(settings: WorkerSettings) -> Celery:
    """Build the Celery app for ``settings`` with the ``solve_gait`` task registered.

    Raises:
        InputError: ``settings`` is an unsafe deployed profile (see
            :meth:`WorkerSettings.check_safe`).
    """
    settings.check_safe()
    app = Celery("gaitpref", set_as_current=False)
    app.conf.update(celery_config(settings))
    app.gaitpref_settings = settings

    from services.optimizer_worker import tasks

    tasks.register(app, settings)
    return app
