"""The Celery application of the optimizer workers (Redis broker and result backend).

Durable delivery (Celery ``userguide/optimizing.rst``, ``tasks.rst``): a task is acknowledged
only after it ran (``acks_late``), is re-queued if its worker process dies
(``task_reject_on_worker_lost``), each process reserves one task at a time (prefetch 1), and
kombu's Redis transport re-queues the unacknowledged task of a worker killed outright after
``visibility_timeout`` (see :mod:`services.optimizer_worker.settings` for the timing chain).

Only the workers build this app; it registers the task of :mod:`services.optimizer_worker.tasks`
(which imports neither this module nor the app). Clients publish by name from the light app of
:func:`services.optimizer_worker.client.make_client_app`.
"""

from __future__ import annotations

from typing import Any

from celery import Celery

from services.optimizer_worker import tasks
from services.optimizer_worker.client import client_config, make_client_app
from services.optimizer_worker.settings import WorkerSettings


def celery_config(settings: WorkerSettings) -> dict[str, Any]:
    """The workers' Celery configuration for ``settings`` (a plain dict, for inspection and
    tests): the client's (:func:`services.optimizer_worker.client.client_config`) plus
    delivery, time limits and concurrency."""
    conf = client_config(settings)
    conf["broker_transport_options"] = {
        **conf["broker_transport_options"],
        "visibility_timeout": settings.visibility_timeout_s,
        "unacked_restore_interval": settings.unacked_restore_interval_s,
        # Scan on every sweep: the sweep period is then unacked_restore_interval alone.
        "unacked_restore_throttle": 1,
    }
    conf.update({
        "broker_connection_max_retries": None,
        # Keep a running solve when the broker connection drops: its result is stored once the
        # backend is back (the client re-publishes tasks a restarted broker lost).
        "worker_cancel_long_running_tasks_on_connection_loss": False,
        "result_backend_always_retry": True,
        "result_backend_max_retries": 20,
        "result_expires": settings.result_expires_s,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "task_acks_on_failure_or_timeout": True,
        "worker_prefetch_multiplier": 1,
        "task_track_started": True,
        "task_time_limit": settings.effective_task_time_limit_s,
        "worker_concurrency": settings.concurrency,
        "worker_proc_alive_timeout": settings.process_start_timeout_s,
        "worker_send_task_events": False,
        "worker_enable_remote_control": True,
    })
    return conf


def make_app(settings: WorkerSettings) -> Celery:
    """The workers' Celery app for ``settings``: the client app
    (:func:`services.optimizer_worker.client.make_client_app`, which clients use alone) with the
    workers' configuration and the ``solve_gait`` task registered.

    Raises:
        InputError: ``settings`` is an unsafe deployed profile (see
            :meth:`WorkerSettings.check_safe`).
    """
    app = make_client_app(settings)
    app.conf.update(celery_config(settings))
    tasks.register(app, settings)
    return app
