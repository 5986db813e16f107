"""Learner-side client of the optimizer workers: submit a batch of actions, collect the gaits.

:func:`submit_batch` serves what the gait cache already holds at once and sends the rest to the
solve queue; the returned :class:`BatchHandle` yields the gaits as they complete (with a progress
callback), returns them in submission order, waits with a timeout and cancels a stale batch.

The client never hangs on a dead Redis: every Redis client comes from
:func:`shared.redis_client.redis_client` (socket timeouts, redis-py's ``Retry`` with exponential
backoff for ``RedisSettings.retry_budget_s``), every publish uses Celery's own retry policy for
the same budget, a Redis that stays unreachable is reported as
:class:`shared.errors.ServiceUnavailableError`, and every wait has a deadline
(:class:`shared.errors.BatchTimeoutError`). If the broker restarts mid-batch (its ``run_id``
changes) the tasks not yet finished are published again with the same task ids: a broker
without persistence has lost them, and a duplicate of a task that did survive is served by the
cache's single flight, not solved twice.

Tasks are published by name (``send_task`` of :data:`shared.keys.SOLVE_TASK_NAME`) from a light
client app (:func:`make_client_app`: broker and backend only, no task module, no worker signal).

Speculative solves (``submit_batch(..., speculative=True)``: the pre-solved next batch of an
answer not given yet) never delay a real one. They go to the same queue at
:data:`shared.keys.SPECULATIVE_SOLVE_PRIORITY`, real ones at :data:`shared.keys.SOLVE_PRIORITY`:
kombu's Redis transport keeps one list per priority step and a worker's BRPOP names the lists
of every consumed queue step first, so whenever a worker process asks for its next task it
gets a real one if any is queued (separate queues would not do: kombu rotates the order of the
queues after every pop, a fair cycle). Workers reserve nothing ahead of their processes
(``acks_late``, prefetch multiplier 1, ``worker_disable_prefetch``), so a queued speculative
task cannot sit in a worker ahead of a later real one. :meth:`BatchHandle.cancel` of a
speculative batch revokes its queued tasks and sets the cooperative cancel flag
(:func:`shared.keys.solve_cancel_key`) of the running ones: the solve stops at its next IPOPT
iteration (checked every 0.2 s) unless another uncancelled task wants the same gait
(:func:`shared.keys.solve_wanted_key`: a real request for that action is served by that solve).
:meth:`BatchHandle.promote` turns a speculative batch whose answer was given into a real one:
its queued tasks move to the real priority list (atomically, by a script: no duplicate).
"""

from __future__ import annotations

import bisect
import contextlib
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import redis
from celery import Celery
from kombu.exceptions import OperationalError
from kombu.transport.redis import Channel as _RedisChannel

from services.optimizer_worker.cache import GaitCache
from services.optimizer_worker.settings import OptimizerClientSettings, WorkerSettings
from shared.action_space import ActionSpace
from shared.errors import BatchTimeoutError, ServiceUnavailableError
from shared.keys import (
    SOLVE_CONTROL_TTL_S,
    SOLVE_PRIORITY,
    SOLVE_PRIORITY_STEPS,
    SOLVE_QUEUE,
    SOLVE_TASK_NAME,
    SPECULATIVE_SOLVE_PRIORITY,
    feasibility_key,
    solve_cancel_key,
    solve_wanted_key,
)
from shared.redis_client import TRANSIENT_REDIS_ERRORS, redis_client
from shared.robot_model import AmberParams
from shared.schemas.feasibility import FeasibilityMap
from shared.schemas.gait import GaitRequest, GaitResult, SolverOptions

_UNAVAILABLE_ERRORS: tuple[type[Exception], ...] = (*TRANSIENT_REDIS_ERRORS, OperationalError)
#: Move the queued messages of some task ids from one of kombu's priority lists of the solve
#: queue (KEYS[1]) to another (KEYS[2], at its consuming end's far side: behind the tasks
#: queued there), their ``priority`` property set to ARGV[1] (a retry or a visibility-timeout
#: restore keeps it); ARGV[2..]: the task ids. Atomic: a message a worker popped meanwhile is
#: not there any more and is left alone (no duplicate). Returns the ids moved.
_PROMOTE_LUA = """
local want = {}
for i = 2, #ARGV do want[ARGV[i]] = true end
local moved = {}
for _, raw in ipairs(redis.call('LRANGE', KEYS[1], 0, -1)) do
  local ok, msg = pcall(cjson.decode, raw)
  if ok and type(msg) == 'table' and type(msg['headers']) == 'table'
      and type(msg['properties']) == 'table' then
    local id = msg['headers']['id']
    if id and want[id] then
      redis.call('LREM', KEYS[1], 1, raw)
      msg['properties']['priority'] = tonumber(ARGV[1])
      redis.call('LPUSH', KEYS[2], cjson.encode(msg))
      want[id] = nil
      table.insert(moved, id)
    end
  end
end
return moved
"""
_PENDING_STATES = frozenset({"PENDING", "RECEIVED", "STARTED", "RETRY"})


def client_config(settings: OptimizerClientSettings) -> dict[str, Any]:
    """Celery configuration of a client of the workers: broker, result backend, routes.

    The workers' :func:`services.optimizer_worker.celery_app.celery_config` extends it.
    """
    rs = settings.redis
    broker_url = settings.resolved_broker_url
    backend_url = settings.resolved_result_backend_url
    timeouts = {
        # A publish to a vanished broker fails instead of waiting forever on a dead socket.
        "socket_timeout": rs.socket_timeout_s,
        "socket_connect_timeout": rs.socket_connect_timeout_s,
    }
    conf: dict[str, Any] = {
        "broker_url": broker_url,
        "result_backend": backend_url,
        "broker_transport_options": {
            **timeouts,
            "socket_keepalive": True,
            "health_check_interval": 10,
            "retry_on_timeout": True,
            # Real solves before speculative ones (see the module docstring): the priority
            # lists, the same on clients (which list a task goes to) and workers (the BRPOP
            # order), and a fixed order of the queues (no round-robin rotation).
            "priority_steps": list(SOLVE_PRIORITY_STEPS),
            "queue_order_strategy": "priority",
        },
        "result_backend_transport_options": {
            **timeouts,
            "retry_policy": {"max_retries": 5, "interval_start": 0.2, "interval_step": 0.5},
        },
        "broker_connection_retry_on_startup": True,
        "task_serializer": "json",
        "result_serializer": "json",
        "accept_content": ["json"],
        "result_accept_content": ["json"],
        "task_default_queue": SOLVE_QUEUE,
        "task_routes": {SOLVE_TASK_NAME: {"queue": SOLVE_QUEUE}},
    }
    broker_ssl = rs.ssl_options(broker_url)
    if broker_ssl is not None:
        conf["broker_use_ssl"] = broker_ssl
    backend_ssl = rs.ssl_options(backend_url)
    if backend_ssl is not None:
        conf["redis_backend_use_ssl"] = backend_ssl
    return conf


def make_client_app(settings: OptimizerClientSettings) -> Celery:
    """A Celery app that only publishes to the workers and reads their results.

    Raises:
        InputError: ``settings`` is an unsafe deployed profile (see
            :meth:`OptimizerClientSettings.check_safe`).
    """
    settings.check_safe()
    app = Celery("gaitpref", set_as_current=False)
    app.conf.update(client_config(settings))
    app.gaitpref_settings = settings
    return app


def _publish_retry_policy(settings: OptimizerClientSettings) -> dict[str, float]:
    """kombu's publish retry policy: 0 s, then 0.2 s more per attempt up to 1 s, for
    ``retry_budget_s``."""
    start, step, cap = 0.0, 0.2, 1.0
    retries, waited = 0, 0.0
    while waited < settings.redis.retry_budget_s:
        waited += min(cap, start + retries * step)
        retries += 1
    return {
        "max_retries": retries, "interval_start": start, "interval_step": step,
        "interval_max": cap,
    }


@contextlib.contextmanager
def _reachable(what: str, settings: OptimizerClientSettings) -> Iterator[None]:
    """Report a Redis that stayed unreachable through redis-py's / kombu's retries."""
    try:
        yield
    except _UNAVAILABLE_ERRORS as exc:
        raise ServiceUnavailableError(
            f"{what}: Redis unreachable for {settings.redis.retry_budget_s:g} s ({exc}). Fix: "
            "start redis-server or check GAITPREF_BROKER_URL / GAITPREF_RESULT_BACKEND_URL "
            "and the password"
        ) from exc


@dataclass(frozen=True)
class GaitOutcome:
    """One gait of a batch: its result, or why there is none."""

    #: Position in the submitted batch.
    index: int
    action: tuple[float, ...]
    #: Celery task id (None if served from the cache by the client).
    task_id: str | None
    result: GaitResult | None
    #: ``"<ExceptionType>: message"`` of a failed task (e.g. the hard time limit), else None.
    error: str | None = None
    exception: BaseException | None = None

    @property
    def success(self) -> bool:
        """A converged gait."""
        return self.result is not None and self.result.success

    @property
    def cache_hit(self) -> bool:
        return self.result is not None and self.result.cache_hit

    @property
    def timed_out(self) -> bool:
        """No gait only for lack of time: the solve's budget ran out (``GaitResult.timed_out``)
        or Celery's hard time limit ended the task. Not a verdict on the action."""
        if self.result is not None:
            return self.result.timed_out
        return self.error is not None and TIME_LIMIT_ERROR in self.error


#: In ``GaitOutcome.error`` of a task Celery's hard time limit ended (its exception type).
TIME_LIMIT_ERROR = "TimeLimitExceeded"

ProgressCallback = Callable[[GaitOutcome, int, int], None]
"""``callback(outcome, n_done, n_total)``, called once per gait as it completes."""


_CLIENTS: dict[tuple[str, Any], redis.Redis] = {}


def _redis(url: str, settings: OptimizerClientSettings) -> redis.Redis:
    """A Redis client for ``url``, shared by the batches of this process (its pool reconnects)."""
    key = (url, settings.redis)
    client = _CLIENTS.get(key)
    if client is None:
        client = _CLIENTS[key] = redis_client(settings.redis, url)
    return client


def gait_cache(
    settings: OptimizerClientSettings, *, space: ActionSpace | None = None
) -> GaitCache:
    """The workers' gait cache (read side: cache hits, gait ids), over this process's client."""
    return GaitCache(_redis(settings.resolved_cache_url, settings), space=space)


def load_feasibility_map(client: redis.Redis, *, model_id: str,
                         options_hash: str) -> FeasibilityMap | None:
    """The feasibility map ``gaitpref precompute`` stored for one (model, solver options), or
    None if there is none."""
    raw = client.get(feasibility_key(model_id, options_hash))
    return None if raw is None else FeasibilityMap.model_validate_json(raw)


def feasibility_map_of(settings: OptimizerClientSettings, *,
                       params: AmberParams | None = None) -> FeasibilityMap | None:
    """The stored feasibility map of the gaits these settings request (the gait cache's Redis,
    the robot model, ``settings.solver_options``), or None.

    Raises:
        ServiceUnavailableError: the cache's Redis is unreachable.
    """
    with _reachable("feasibility map", settings):
        return load_feasibility_map(_redis(settings.resolved_cache_url, settings),
                                    model_id=(params or AmberParams()).model_id,
                                    options_hash=settings.solver_options.options_hash())


class BatchHandle:
    """A submitted batch of gait solves. Create with :func:`submit_batch`."""

    def __init__(
        self,
        *,
        app: Celery,
        settings: OptimizerClientSettings,
        requests: Sequence[GaitRequest],
        task_ids: Sequence[str | None],
        done: dict[int, GaitOutcome],
        on_progress: ProgressCallback | None,
        backend_client: redis.Redis,
        broker_client: redis.Redis,
        broker_run_id: str | None,
        speculative: bool = False,
        gait_ids: Sequence[str | None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.app = app
        self.settings = settings
        self.requests = list(requests)
        self.task_ids = list(task_ids)
        #: A speculative batch (published at :data:`shared.keys.SPECULATIVE_SOLVE_PRIORITY`).
        self.speculative = speculative
        #: Gait-cache id of each request (keys its :func:`shared.keys.solve_wanted_key`).
        self.gait_ids = list(gait_ids) if gait_ids is not None else [None] * len(self.requests)
        self._done: dict[int, GaitOutcome] = {}
        self._reported: set[int] = set()
        self._on_progress = on_progress
        self._backend_client = backend_client
        self._broker_client = broker_client
        self._run_id = broker_run_id
        self._clock = clock
        self._sleep = sleep
        self._cancelled = False
        self._last_broker_check = clock()
        #: Times pending tasks were published again after a broker restart.
        self.resubmissions = 0
        self._pubsub: Any = None
        backend = app.backend
        self._key_of = {t: backend.get_key_for_task(t) for t in self.task_ids if t is not None}
        self._index_of_key = {
            bytes(self._key_of[t]): i for i, t in enumerate(self.task_ids) if t is not None
        }
        # Subscribe before the tasks are published, so no result can slip past unnoticed.
        self._subscribe()
        for outcome in done.values():
            self._complete(outcome)

    # ---- state -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.requests)

    @property
    def n_done(self) -> int:
        return len(self._done)

    @property
    def pending(self) -> list[int]:
        """Indices of the gaits not finished yet."""
        return [i for i in range(len(self.requests)) if i not in self._done]

    def _complete(self, outcome: GaitOutcome) -> None:
        self._done[outcome.index] = outcome

    def _report_new(self) -> list[GaitOutcome]:
        new = [self._done[i] for i in sorted(self._done) if i not in self._reported]
        for outcome in new:
            self._reported.add(outcome.index)
            if self._on_progress is not None:
                self._on_progress(outcome, len(self._reported), len(self.requests))
        return new

    # ---- polling -----------------------------------------------------------------------------
    def _outcome_from_meta(self, index: int, meta: dict[str, Any]) -> GaitOutcome | None:
        status = meta.get("status")
        if status in _PENDING_STATES:
            return None
        action = tuple(self.requests[index].action)
        tid = self.task_ids[index]
        if status == "SUCCESS":
            result = GaitResult.model_validate(meta["result"])
            return GaitOutcome(index, action, tid, result)
        exc = meta.get("result")
        err = f"{type(exc).__name__}: {exc}" if isinstance(exc, BaseException) else str(exc)
        return GaitOutcome(
            index, action, tid, None, error=f"{status}: {err}",
            exception=exc if isinstance(exc, BaseException) else None,
        )

    def poll(self) -> list[GaitOutcome]:
        """Check once for finished gaits; return (and report) the newly finished ones."""
        pending = [i for i in self.pending if self.task_ids[i] is not None]
        if pending and not self._cancelled:
            backend = self.app.backend
            keys = [self._key_of[t] for i in pending if (t := self.task_ids[i]) is not None]
            with _reachable("gait batch", self.settings):
                raws = self._backend_client.mget(keys)
            for i, raw in zip(pending, raws, strict=True):
                if raw is None:
                    continue
                outcome = self._outcome_from_meta(i, backend.decode_result(raw))
                if outcome is not None:
                    self._complete(outcome)
            self._maybe_resubmit()
        return self._report_new()

    def _maybe_resubmit(self) -> None:
        """Publish the pending tasks again if the broker restarted (checked once a second)."""
        now = self._clock()
        if now - self._last_broker_check < 1.0:
            return
        self._last_broker_check = now
        with _reachable("gait batch", self.settings):
            run_id = _run_id(self._broker_client)
        if run_id == self._run_id:
            return
        self._run_id = run_id
        pending = [i for i in self.pending if self.task_ids[i] is not None]
        if pending:
            jobs = [(self.requests[i], self.task_ids[i]) for i in pending]
            self._want(pending)  # a restarted broker lost these sets too
            _publish(self.app, self.settings, jobs, priority=self.priority)
            self.resubmissions += 1

    @property
    def priority(self) -> int:
        """The broker priority of this batch's tasks (lower is served first, on Redis)."""
        return SPECULATIVE_SOLVE_PRIORITY if self.speculative else SOLVE_PRIORITY

    def _want(self, indices: Sequence[int]) -> None:
        """Add the tasks of ``indices`` to the wanted sets of their gaits (before publishing:
        a running solve of the same gait then knows it must not stop for a cancel)."""
        pairs = [
            (g, t) for i in indices
            if (t := self.task_ids[i]) is not None and (g := self.gait_ids[i]) is not None
        ]
        if not pairs:
            return
        with _reachable("submit_batch", self.settings):
            pipe = self._broker_client.pipeline(transaction=False)
            for gait_id, task_id in pairs:
                pipe.sadd(solve_wanted_key(gait_id), task_id)
                pipe.expire(solve_wanted_key(gait_id), SOLVE_CONTROL_TTL_S)
            pipe.execute()

    # ---- waiting -----------------------------------------------------------------------------
    def as_completed(self, *, timeout_s: float | None = None) -> Iterator[GaitOutcome]:
        """Yield each gait as it completes (cache hits first).

        Raises:
            BatchTimeoutError: not all gaits finished within ``timeout_s`` seconds.
            ServiceUnavailableError: Redis stayed unreachable (``connect_timeout_s``).
        """
        deadline = None if timeout_s is None else self._clock() + timeout_s
        yield from self._report_new()
        last_poll: float | None = None
        while len(self._reported) < len(self.requests) and not self._cancelled:
            now = self._clock()
            if (
                last_poll is None
                or self._pubsub is None
                or now - last_poll >= self.settings.poll_interval_s
            ):
                # The backstop: notifications can be missed (a reconnect, a broker restart).
                yield from self.poll()
                last_poll = now
            if len(self._reported) >= len(self.requests):
                break
            if deadline is not None and self._clock() >= deadline:
                raise BatchTimeoutError(
                    f"{len(self.pending)} of {len(self.requests)} gaits not finished after "
                    f"{timeout_s:g} s (indices {self.pending[:10]}). Fix: start more workers "
                    "(gaitpref worker), raise the timeout, or cancel() the batch"
                )
            wait_s = self.settings.poll_interval_s
            if deadline is not None:
                wait_s = max(0.0, min(wait_s, deadline - self._clock()))
            self._idle(wait_s)
            yield from self._report_new()
        self.close()

    # ---- result notifications ------------------------------------------------------------------
    def _subscribe(self) -> None:
        """Subscribe to the result channels of the pending tasks (Celery's Redis backend
        publishes each result on its key), so a finished gait wakes the waiter at once."""
        ids = [t for i in self.pending if (t := self.task_ids[i]) is not None]
        if not ids:
            return
        try:
            pubsub = self._backend_client.pubsub(ignore_subscribe_messages=True)
            pubsub.subscribe(*[self._key_of[t] for t in ids])
        except _UNAVAILABLE_ERRORS:
            return
        self._pubsub = pubsub

    def _idle(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for result notifications; take the results they carry."""
        if self._pubsub is None:
            self._subscribe()
        if self._pubsub is None:
            self._sleep(timeout_s)
            return
        try:
            message = self._pubsub.get_message(timeout=timeout_s)
            while message is not None:
                self._on_message(message)
                message = self._pubsub.get_message(timeout=0.0)
        except _UNAVAILABLE_ERRORS:
            self._close_pubsub()
            self._sleep(min(timeout_s, 0.1))

    def _on_message(self, message: dict[str, Any]) -> None:
        if message.get("type") != "message":
            return
        index = self._index_of_key.get(bytes(message["channel"]))
        if index is None or index in self._done:
            return
        outcome = self._outcome_from_meta(index, self.app.backend.decode_result(message["data"]))
        if outcome is not None:
            self._complete(outcome)

    def _close_pubsub(self) -> None:
        if self._pubsub is not None:
            with contextlib.suppress(*_UNAVAILABLE_ERRORS):
                self._pubsub.close()
            self._pubsub = None

    def close(self) -> None:
        """Release the handle's result subscription (the results stay available)."""
        self._close_pubsub()

    def wait(self, *, timeout_s: float | None = None) -> None:
        """Block until every gait finished (see :meth:`as_completed` for the errors)."""
        for _ in self.as_completed(timeout_s=timeout_s):
            pass

    def results(self, *, timeout_s: float | None = None) -> list[GaitOutcome]:
        """Every gait, in submission order, once all finished.

        Raises:
            BatchTimeoutError: not all gaits finished within ``timeout_s`` seconds.
            ServiceUnavailableError: Redis stayed unreachable.
        """
        self.wait(timeout_s=timeout_s)
        return [self._done[i] for i in range(len(self.requests)) if i in self._done]

    def promote(self) -> list[str]:
        """Make a speculative batch a real one (its answer was given): its tasks still queued
        move to the real priority, behind the real tasks queued already and before every
        speculative one; the batch is no longer speculative (:meth:`cancel` then stops no
        running solve unless asked, a broker restart re-publishes at the real priority).
        Returns the ids moved (a task a worker already took is not among them).

        Raises:
            ServiceUnavailableError: Redis unreachable.
        """
        if not self.speculative:
            return []
        ids = [t for i in self.pending if (t := self.task_ids[i]) is not None]
        self.speculative = False
        if not ids:
            return []
        script = self._broker_client.register_script(_PROMOTE_LUA)  # EVALSHA (the ACL's)
        with _reachable("promote", self.settings):
            moved = script(
                keys=[priority_list(SPECULATIVE_SOLVE_PRIORITY), priority_list(SOLVE_PRIORITY)],
                args=[SOLVE_PRIORITY, *ids],
            )
        return [m.decode() if isinstance(m, bytes) else str(m) for m in moved]

    def cancel(self, *, terminate: bool = False, stop_running: bool | None = None) -> list[str]:
        """Revoke the unfinished tasks of a stale batch; returns their task ids.

        The tasks leave the wanted sets of their gaits; with ``stop_running`` their cooperative
        cancel flags are set too, so a solve already running stops at its next check (within
        about 0.2 s plus one IPOPT iteration) and frees its worker process, unless another
        uncancelled task (e.g. a real batch's) wants the same gait: that solve then goes on and
        serves it. A stopped solve ends REVOKED, and nothing is cached for it.

        Args:
            terminate: also kill a solve already running (its worker process is replaced and
                must build its NLP again; prefer ``stop_running``).
            stop_running: stop the running solves cooperatively; None = only a speculative
                batch's.
        """
        if stop_running is None:
            stop_running = self.speculative
        pending = [i for i in self.pending if self.task_ids[i] is not None]
        ids = [t for i in pending if (t := self.task_ids[i]) is not None]
        if ids:
            with _reachable("cancel", self.settings):
                pipe = self._broker_client.pipeline(transaction=True)
                for i in pending:
                    task_id, gait_id = self.task_ids[i], self.gait_ids[i]
                    assert task_id is not None
                    if gait_id is not None:
                        pipe.srem(solve_wanted_key(gait_id), task_id)
                    if stop_running:
                        pipe.set(solve_cancel_key(task_id), b"1", ex=SOLVE_CONTROL_TTL_S)
                pipe.execute()
                self.app.control.revoke(ids, terminate=terminate)
        self._cancelled = True
        self.close()
        return ids


def priority_list(priority: int, queue: str = SOLVE_QUEUE) -> str:
    """The Redis list kombu keeps ``queue``'s messages of ``priority`` in (its
    ``Channel._q_for_pri`` with :data:`shared.keys.SOLVE_PRIORITY_STEPS` and its separator)."""
    step = SOLVE_PRIORITY_STEPS[bisect.bisect(SOLVE_PRIORITY_STEPS, priority) - 1]
    return f"{queue}{_RedisChannel.sep}{step}" if step else queue


def _run_id(client: redis.Redis) -> str | None:
    info: dict[str, Any] = client.info("server")
    rid = info.get("run_id")
    return None if rid is None else str(rid)


def _publish(
    app: Celery,
    settings: OptimizerClientSettings,
    jobs: Sequence[tuple[GaitRequest, str | None]],
    *,
    priority: int = SOLVE_PRIORITY,
) -> None:
    """Send one solve task per ``(request, task id)`` by name, on one producer, at the broker
    ``priority`` (:data:`shared.keys.SOLVE_PRIORITY` or ``SPECULATIVE_SOLVE_PRIORITY``).

    Raises:
        ServiceUnavailableError: the broker stayed unreachable through the publish retries.
    """
    policy = _publish_retry_policy(settings)
    with _reachable("publish", settings), app.producer_or_acquire() as producer:
        for request, task_id in jobs:
            app.send_task(
                SOLVE_TASK_NAME, args=[request.model_dump(mode="json")], task_id=task_id,
                producer=producer, retry=True, retry_policy=policy, priority=priority,
            )


def make_requests(
    actions: npt.ArrayLike | Sequence[Sequence[float]],
    *,
    options: SolverOptions,
    space: ActionSpace,
) -> list[GaitRequest]:
    """Validate ``(n, 5)`` actions into requests (raises InputError naming the bad field)."""
    arr = np.asarray(actions, dtype=float)
    if arr.ndim == 1:
        arr = arr.reshape(1, -1)
    requests = []
    for i, a in enumerate(arr):
        checked = space.check(a, field=f"actions[{i}]")
        requests.append(
            GaitRequest(action=[float(v) for v in checked], options=options, request_id=str(i))
        )
    return requests


def submit_batch(
    actions: npt.ArrayLike | Sequence[Sequence[float]],
    *,
    options: SolverOptions | None = None,
    app: Celery | None = None,
    settings: OptimizerClientSettings | None = None,
    params: AmberParams | None = None,
    space: ActionSpace | None = None,
    use_cache: bool = True,
    speculative: bool = False,
    on_progress: ProgressCallback | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> BatchHandle:
    """Submit ``(n, 5)`` actions (project order) for solving; return at once.

    Gaits already in the cache are served from it without a task; the rest are sent by name
    to the solve queue.

    Args:
        actions: ``(n, 5)`` essential-constraint targets (see :mod:`shared.action_space`).
        options: solver options; None = ``settings.solver_options`` (the workers' built NLP).
        app: Celery app (None = :func:`make_client_app` of ``settings``).
        settings: the workers' connection settings (None = ``app``'s, else
            :class:`WorkerSettings` from the environment).
        params: robot model of the workers (keys the cache); None = the default AMBER-3M.
        space: action space (bounds checked here; scales cache keys).
        use_cache: look the actions up in the cache before sending tasks.
        speculative: a pre-solve nobody waits for yet: its tasks are served only when no real
            task is queued, and :meth:`BatchHandle.cancel` stops those already running (see
            the module docstring).
        on_progress: called per completed gait, see :data:`ProgressCallback`.
        clock: monotonic clock [s]; sleep: sleep function (injectable for tests).

    Raises:
        InputError: an action outside the action space (the field names index and coordinate).
        ServiceUnavailableError: Redis unreachable for ``settings.redis.retry_budget_s``.
    """
    if settings is None:
        settings = app.gaitpref_settings if app is not None else WorkerSettings()
    app = app or make_client_app(settings)
    space = space or ActionSpace.paper_default()
    options = options or settings.solver_options
    requests = make_requests(actions, options=options, space=space)
    backend_client = _redis(settings.resolved_result_backend_url, settings)
    broker_client = _redis(settings.resolved_broker_url, settings)  # the same one if one URL
    with _reachable("submit_batch", settings):
        run_id = _run_id(broker_client)

    done: dict[int, GaitOutcome] = {}
    cache = gait_cache(settings, space=space)
    model_id = (params or AmberParams()).model_id
    keys = [cache.key(model_id, r.options.options_hash(), r.action) for r in requests]
    if use_cache and requests:
        with _reachable("submit_batch", settings):
            hits = cache.get_many(keys)
        for i, hit in enumerate(hits):
            if hit is not None:
                result = hit.model_copy(
                    update={"cache_hit": True, "request_id": str(i), "warm_start": None}
                )
                done[i] = GaitOutcome(i, tuple(requests[i].action), None, result)

    task_ids: list[str | None] = [
        None if i in done else str(uuid.uuid4()) for i in range(len(requests))
    ]
    handle = BatchHandle(
        app=app,
        settings=settings,
        requests=requests,
        task_ids=task_ids,
        done=done,
        on_progress=on_progress,
        backend_client=backend_client,
        broker_client=broker_client,
        broker_run_id=run_id,
        speculative=speculative,
        gait_ids=[k.id for k in keys],
        clock=clock,
        sleep=sleep,
    )
    jobs = [(r, t) for r, t in zip(requests, task_ids, strict=True) if t is not None]
    if jobs:
        try:
            handle._want([i for i, t in enumerate(task_ids) if t is not None])
            _publish(app, settings, jobs, priority=handle.priority)
        except ServiceUnavailableError:
            handle.close()
            raise
    return handle
