"""The Celery application of the optimizer workers (Redis broker and result backend).

Durable delivery (Celery ``userguide/optimizing.rst``, ``tasks.rst``): a task is acknowledged
only after it ran (``acks_late``), is re-queued if its worker process dies
(``task_reject_on_worker_lost``), each process reserves one task at a time (prefetch 1), and
kombu's Redis transport re-queues the unacknowledged task of a worker killed outright after
``visibility_timeout`` (see :mod:`services.optimizer_worker.settings` for the timing chain).

Remote control is restricted (issue 10): a worker answers only the commands of
:data:`REMOTE_CONTROL_COMMANDS` (``revoke``: the experiment service cancels stale pre-solves), so
a broker client cannot ``shutdown`` workers, stop their consumers or resize their pools; who may
publish on the broker at all is the Redis ACL's (``deploy/redis/users.acl``). Liveness is not a
Celery ``ping`` but a heartbeat key the worker's main process refreshes
(:func:`shared.keys.worker_heartbeat_key`, :class:`Heartbeat`), read by
:mod:`services.local.healthcheck`.

A worker killed outright (its whole process group, SIGKILL) never acknowledges its task:
kombu's Redis transport re-queues it only after the visibility timeout, which must exceed the
longest solve. Redelivery within the 30 s budget rests on a lease instead (:class:`Lease`,
issue 12): each worker's main process renews its lease key and records every task it receives
under the message's delivery tag; every worker re-queues, with kombu's ``restore_by_tag``, the
unacknowledged messages of an expired lease (timing in :mod:`services.optimizer_worker.settings`).

Only the workers build this app; it registers the task of :mod:`services.optimizer_worker.tasks`
(which imports neither this module nor the app). Clients publish by name from the light app of
:func:`services.optimizer_worker.client.make_client_app`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any, Self

from celery import Celery, signals
from celery.worker import control

from services.optimizer_worker import tasks
from services.optimizer_worker.client import client_config, make_client_app
from services.optimizer_worker.settings import WorkerSettings
from shared import keys
from shared.redis_client import TRANSIENT_REDIS_ERRORS, redis_client

log = logging.getLogger(__name__)

#: The remote-control commands a worker answers; every other one (``shutdown``,
#: ``cancel_consumer``, ``pool_shrink``, ``rate_limit``, ...) is unknown to it.
REMOTE_CONTROL_COMMANDS = frozenset({"revoke"})
#: Period of the heartbeat writes and lifetime of the heartbeat key [s]: the key is gone
#: ``HEARTBEAT_TTL_S`` after the worker's main process stopped (or hung).
HEARTBEAT_PERIOD_S = 2.0
HEARTBEAT_TTL_S = 10.0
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
        # Never hold a task no pool process is free for (Redis only): a reserved speculative
        # task would otherwise wait in this worker ahead of a real one queued later (the
        # broker serves real ones first, :mod:`services.optimizer_worker.client`).
        "worker_disable_prefetch": True,
        "task_track_started": True,
        "task_time_limit": settings.effective_task_time_limit_s,
        "worker_concurrency": settings.concurrency,
        "worker_proc_alive_timeout": settings.process_start_timeout_s,
        "worker_send_task_events": False,
        # on for `revoke` only (restrict_remote_control, at worker start-up)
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
    _connect_worker_signals(app, settings)
    return app


def restrict_remote_control(handlers: dict[str, Any] | None = None) -> list[str]:
    """Remove every remote-control command but :data:`REMOTE_CONTROL_COMMANDS` from
    ``handlers`` (None = Celery's registry, which a worker's mailbox reads); the removed names.
    Called in a worker's main process before it starts consuming."""
    table = control.Panel.data if handlers is None else handlers
    removed = sorted(set(table) - REMOTE_CONTROL_COMMANDS)
    for name in removed:
        del table[name]
    return removed


class _LiveKey:
    """A thread of the main process that sets ``key`` to the time every ``period_s`` seconds
    with a TTL (:meth:`tick`; a broker away is logged and retried next period, the key then
    expires), deleted on :meth:`stop`."""

    #: What the key is, for the log.
    what = "key"

    def __init__(self, client: Any, key: str, *, period_s: float, ttl_s: float) -> None:
        self.client = client
        self.key = key
        self.period_s = period_s
        self.ttl_ms = max(1, int(ttl_s * 1000))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"gaitpref-{self.what}",
                                        daemon=True)

    def beat(self) -> None:
        self.client.set(self.key, f"{time.time():.3f}", px=self.ttl_ms)

    def tick(self) -> object:
        """One period's work: set the key."""
        self.beat()
        return None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except TRANSIENT_REDIS_ERRORS as exc:  # the broker is away: retried next period
                log.warning("%s %s not written: %s", self.what, self.key, exc)
            self._stop.wait(self.period_s)

    def start(self) -> Self:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=self.period_s + 5)
        with contextlib.suppress(*TRANSIENT_REDIS_ERRORS):
            self.client.delete(self.key)


class Heartbeat(_LiveKey):
    """A thread that sets :func:`shared.keys.worker_heartbeat_key` of ``node`` to the time
    every ``period_s`` seconds, with a TTL of ``ttl_s`` (deleted on :meth:`stop`).

    Args:
        client: a redis-py client of the broker database.
        node: the Celery node name (``name@host``).
    """

    what = "heartbeat"

    def __init__(self, client: Any, node: str, *, period_s: float = HEARTBEAT_PERIOD_S,
                 ttl_s: float = HEARTBEAT_TTL_S) -> None:
        super().__init__(client, keys.worker_heartbeat_key(node), period_s=period_s,
                         ttl_s=ttl_s)


class Lease(_LiveKey):
    """A worker instance's lease, its record of the messages it received, and the re-queueing
    of the unacknowledged messages of expired leases (a thread of the main process).

    Every ``period_s``: renew the lease (TTL ``ttl_s``), then :meth:`reap` -- but only once
    its own renewals have succeeded for ``ttl_s`` on end (at start-up and after the broker was
    away, the other workers' leases may have lapsed only because they could not renew them
    either). The instance id is the node name, pid and a random suffix: a worker restarted
    under the same node name (a container) does not revive the lease of its dead predecessor.

    Args:
        client: a redis-py client of the broker database.
        node: the Celery node name (``name@host``).
        unacked_index_key: kombu's index of unacknowledged messages (``unacked_index``).
        restore: re-queues one unacknowledged message by delivery tag (kombu's
            ``channel.qos.restore_by_tag``); called from this thread only.
        held_ttl_s: lifetime of a received-message record (the visibility timeout: past it
            kombu's own sweep re-queues the message).
    """

    what = "lease"

    def __init__(self, client: Any, node: str, *, unacked_index_key: str,
                 restore: Callable[[str], None], ttl_s: float, period_s: float,
                 held_ttl_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self.ttl_s = ttl_s
        #: ``clock()`` of the first of the unbroken run of successful renewals (None: the last
        #: one failed).
        self._renewed_since: float | None = None
        self.instance = f"{node}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.unacked_index_key = unacked_index_key
        self.restore = restore
        self.held_ms = max(1, int(held_ttl_s * 1000))
        super().__init__(client, keys.lease_key(self.instance), period_s=period_s, ttl_s=ttl_s)

    def renew(self) -> None:
        self.beat()

    def hold(self, delivery_tag: str) -> None:
        """Record that this instance received the message ``delivery_tag`` (best effort: an
        unrecorded message falls back to kombu's visibility timeout)."""
        try:
            self.client.set(keys.held_key(delivery_tag), self.instance, px=self.held_ms)
        except TRANSIENT_REDIS_ERRORS as exc:
            log.warning("receipt of message %s not recorded: %s", delivery_tag, exc)

    def reap(self) -> list[str]:
        """Re-queue every unacknowledged message held by another instance whose lease has
        expired; the delivery tags re-queued."""
        raw = self.client.zrange(self.unacked_index_key, 0, -1)
        tags = [t.decode() if isinstance(t, bytes) else str(t) for t in raw]
        if not tags:
            return []
        holders = self.client.mget([keys.held_key(t) for t in tags])
        held = {
            t: h.decode() if isinstance(h, bytes) else str(h)
            for t, h in zip(tags, holders, strict=True)
            if h is not None
        }
        others = sorted({h for h in held.values() if h != self.instance})
        if not others:
            return []
        pipe = self.client.pipeline(transaction=False)
        for h in others:
            pipe.exists(keys.lease_key(h))
        alive = {h for h, ok in zip(others, pipe.execute(), strict=True) if ok}
        restored = []
        for tag, holder in held.items():
            if holder != self.instance and holder not in alive:
                # (the record stays: the next receiver of the message overwrites it)
                self.restore(tag)
                restored.append(tag)
                log.warning("re-queued message %s: its worker %s lost its lease", tag, holder)
        return restored

    def tick(self) -> list[str]:
        """One period: renew, then reap when renewals have held for ``ttl_s``; the delivery
        tags re-queued."""
        try:
            self.renew()
        except TRANSIENT_REDIS_ERRORS:
            self._renewed_since = None
            raise
        now = self._clock()
        if self._renewed_since is None:
            self._renewed_since = now
        if now - self._renewed_since < self.ttl_s:
            return []
        return self.reap()



def _kombu_restorer(app: Celery) -> tuple[str, Callable[[str], None]]:
    """kombu's unacked index key and its ``restore_by_tag`` on a connection of ``app`` (its
    own: the lease thread's), with the app's transport options (the priority steps)."""
    conn = app.connection_for_write()
    channel = conn.default_channel
    qos = channel.qos

    def restore(tag: str) -> None:
        qos.restore_by_tag(tag)

    return str(channel.unacked_index_key), restore


def _connect_worker_signals(app: Celery, settings: WorkerSettings) -> None:
    """In a worker of ``app`` (not in a process that only builds it): restrict remote control
    at start-up, beat and hold a lease while it consumes, record each message it receives,
    stop at shutdown."""
    beats: list[Heartbeat] = []
    leases: list[Lease] = []

    def on_init(sender: Any = None, **_: Any) -> None:
        if getattr(sender, "app", None) is app:
            restrict_remote_control()

    def on_ready(sender: Any = None, **_: Any) -> None:
        if getattr(sender, "app", None) is app:
            client = redis_client(settings.redis, settings.resolved_broker_url)
            beats.append(Heartbeat(client, sender.hostname).start())
            index_key, restore = _kombu_restorer(app)
            leases.append(Lease(
                client, sender.hostname, unacked_index_key=index_key, restore=restore,
                ttl_s=settings.lease_ttl_s, period_s=settings.lease_period_s,
                held_ttl_s=settings.visibility_timeout_s,
            ).start())

    def on_received(sender: Any = None, request: Any = None, **_: Any) -> None:
        if leases and getattr(sender, "app", None) is app and request is not None:
            tag = getattr(request.message, "delivery_tag", None)
            if tag is not None:
                leases[0].hold(str(tag))

    def on_shutdown(**_: Any) -> None:
        while beats:
            beats.pop().stop()
        while leases:
            leases.pop().stop()

    uid = f"gaitpref-{id(app)}"
    signals.worker_init.connect(on_init, weak=False, dispatch_uid=f"{uid}-init")
    signals.worker_ready.connect(on_ready, weak=False, dispatch_uid=f"{uid}-ready")
    signals.task_received.connect(on_received, weak=False, dispatch_uid=f"{uid}-received")
    signals.worker_shutdown.connect(on_shutdown, weak=False, dispatch_uid=f"{uid}-shutdown")
