"""The Celery task ``solve_gait``: a thin edge over the solver core (STYLE.md items 3, 12).

It validates the request (an invalid payload fails once, with an error naming the field), looks
the gait up in the cache, solves it at most once across all workers (single flight), warm-starts
from the nearest cached neighbour, caps the solve's budget at the solve limit (CPU seconds; its
wall time bounded by ``max_slowdown`` times it, see :mod:`services.optimizer_worker.solver`),
stores the result and returns it as a JSON dict (:class:`shared.schemas.gait.GaitResult`). A
solve whose task was cancelled (its cooperative cancel flag,
:func:`shared.keys.solve_cancel_key`) while no other task wants its gait
(:func:`shared.keys.solve_wanted_key`) stops between IPOPT iterations (:class:`CancelProbe`,
Redis read at most every :data:`CANCEL_POLL_S`, and once more before its gait is stored, so
one cancelled during its certificate is not stored either): nothing is cached, and the task
ends REVOKED, like a task revoked before it started. Only transient Redis errors are retried:
first inside redis-py (the cache's client has redis-py's ``Retry``), then by Celery
(``autoretry_for`` with exponential ``retry_backoff``).

The default NLP (``WorkerSettings.solver_options``) is built once per worker, in its main
process before the pool forks (``celeryd_after_setup``, :func:`prebuild`); every pool process
inherits it by fork and reuses it for every task, so a replacement of a lost process (SIGKILL,
Celery's hard time limit) starts with it instead of rebuilding it (13 s at load 8 for the
16-node NLP). A process builds the NLP of other structural options on first use and keeps it.

The start of a solve without a request's ``warm_start_id``: the nearer, in grid steps, of the
nearest cached neighbour and the seed library's nearest entry
(:mod:`services.optimizer_worker.seeds`, ``WorkerSettings.seed_library``), else cold.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import redis
from celery import Celery, Task
from celery.exceptions import Ignore
from celery.signals import celeryd_after_setup, worker_process_init
from pydantic import ValidationError

from services.optimizer_worker.cache import GaitCache, LockBusyError
from services.optimizer_worker.seeds import neighbour_first
from services.optimizer_worker.settings import WorkerSettings
from shared.action_space import ActionSpace
from shared.errors import InputError
from shared.keys import SOLVE_TASK_NAME, solve_cancel_key, solve_wanted_key
from shared.redis_client import TRANSIENT_REDIS_ERRORS, redis_client
from shared.robot_model import AmberParams
from shared.schemas.gait import GaitRequest, GaitResult, SolverOptions

if TYPE_CHECKING:
    from services.optimizer_worker.solver import GaitSolver

log = logging.getLogger(__name__)

#: Solvers (built NLPs) kept per worker process, one per distinct options hash.
_MAX_SOLVERS = 4
#: Re-queues of a task waiting for another worker's solve of the same gait (bounded in practice
#: by the lock expiry).
_MAX_LOCK_RETRIES = 1000
#: Period of a running solve's reads of its cancel flag [s] (the probe runs every IPOPT
#: iteration, 10-50 ms apart, and reads Redis at most this often).
CANCEL_POLL_S = 0.2


class SolveCancelledError(Exception):
    """A solve stopped by its cancel flag, nobody else wanting its gait: not a failure (nothing
    is cached; the task ends REVOKED)."""


class CancelProbe:
    """The ``should_stop`` hook of one task's solve (:meth:`GaitSolver.solve`).

    True once the task's cancel flag is set and no other task wants the gait; then True for
    good. Reads Redis (one round trip) on the first call and then at most every ``period_s``;
    a Redis error reads as "go on".

    Args:
        client: a redis-py client of the broker database.
        task_id: the solving task's id.
        gait_id: the gait-cache id of its action (:attr:`CacheKey.id`).
    """

    def __init__(self, client: redis.Redis, *, task_id: str, gait_id: str,
                 period_s: float = CANCEL_POLL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.client = client
        self.task_id = task_id
        self.cancel_key = solve_cancel_key(task_id)
        self.wanted_key = solve_wanted_key(gait_id)
        self.period_s = period_s
        self._clock = clock
        self._last: float | None = None
        self.stopped = False

    def check(self) -> bool:
        """Read Redis now: the flag is set and no other task wants the gait."""
        pipe = self.client.pipeline(transaction=False)
        pipe.exists(self.cancel_key)
        pipe.smembers(self.wanted_key)
        flagged, members = pipe.execute()
        others = {m.decode() if isinstance(m, bytes) else str(m) for m in members}
        others.discard(self.task_id)
        return bool(flagged) and not others

    def __call__(self) -> bool:
        if self.stopped:
            return True
        now = self._clock()
        if self._last is not None and now - self._last < self.period_s:
            return False
        return self.read()

    def read(self) -> bool:
        """Read Redis now, whenever it was last read (a Redis error reads as "go on")."""
        self._last = self._clock()
        try:
            self.stopped = self.check()
        except TRANSIENT_REDIS_ERRORS as exc:
            log.warning("cancel flag of %s not read: %s", self.task_id, exc)
        return self.stopped


class RejectedRequestError(InputError):
    """A task payload that is not a valid :class:`GaitRequest`; never retried.

    Its ``args`` are ``(field, problem, fix)`` so Celery's JSON result backend rebuilds the same
    exception (with the field) on the client.
    """

    def __init__(self, field: str, problem: str, fix: str) -> None:
        super().__init__(field, problem, fix)
        self.args = (field, problem, fix)

    def __str__(self) -> str:
        return f"{self.field}: {self.problem}. Fix: {self.fix}"


def validate_request(payload: Any, *, space: ActionSpace) -> GaitRequest:
    """Parse a task payload into a :class:`GaitRequest` with its action inside ``space``.

    Raises:
        RejectedRequestError: the first invalid field, named ``request.<field>``.
    """
    try:
        request = GaitRequest.model_validate(payload)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise RejectedRequestError(
            f"request.{loc}" if loc else "request",
            f"{err['msg']} (got {err.get('input')!r:.80})",
            "send a GaitRequest as defined in shared/schemas/gait.py",
        ) from None
    try:
        space.check(request.action, field="request.action")
    except InputError as exc:
        raise RejectedRequestError(exc.field, exc.problem, exc.fix) from None
    return request


@dataclass
class ProcessState:
    """What one worker process keeps between tasks: settings, cache, built solvers."""

    settings: WorkerSettings
    params: AmberParams
    space: ActionSpace
    cache: GaitCache
    solvers: dict[str, GaitSolver] = field(default_factory=dict)
    #: Client of the broker database (cancel flags and wanted sets); None: no cancellation.
    control: redis.Redis | None = None

    def solver_for(self, options: SolverOptions) -> GaitSolver:
        """The process's solver for ``options`` (built on first use, then reused)."""
        key = options.options_hash()
        solver = self.solvers.get(key)
        if solver is None:
            solver = build_solver(self.settings, self.params, options)
            if len(self.solvers) >= _MAX_SOLVERS:
                self.solvers.pop(next(iter(self.solvers)))
            self.solvers[key] = solver
        return solver


def build_solver(settings: WorkerSettings, params: AmberParams,
                 options: SolverOptions) -> GaitSolver:
    """Build the NLP of ``options`` (its budget capped at the solve limit, counted in CPU
    seconds with the wall time bounded by ``settings.max_slowdown`` times it; the seed
    library of its options if enabled); logs ``built NLP <options hash> in <s> s``."""
    from services.optimizer_worker.seeds import library_for
    from services.optimizer_worker.solver import GaitSolver

    capped = options.model_copy(
        update={"max_wall_time_s": min(options.max_wall_time_s, settings.solve_time_limit_s)}
    )
    library = library_for(params.model_id, capped) if settings.seed_library else None
    t0 = time.perf_counter()
    solver = GaitSolver(params, options=capped, seed_library=library,
                        max_slowdown=settings.max_slowdown)
    log.info("built NLP %s in %.2f s (pid %d)", options.options_hash(),
             time.perf_counter() - t0, os.getpid())
    return solver


_STATE: ProcessState | None = None
#: NLPs built by :func:`prebuild` in the worker's main process, by options hash: inherited by
#: every pool process it forks (copy-on-write), so none of them builds its own.
_PREBUILT: dict[str, GaitSolver] = {}


def prebuild(settings: WorkerSettings) -> None:
    """Build the default NLP (``settings.solver_options``) in this process, the worker's
    main process before it forks its pool (Celery's ``celeryd_after_setup``: logging is set
    up, the pool not started yet).

    A pool process (:func:`init_process`) then starts with it instead of building it, so
    Celery's ``worker_proc_alive_timeout`` counts only opening the Redis clients, and a process
    that replaces a lost one (SIGKILL, the hard time limit) takes the next task at once. Only
    NLP objects are kept here; the Redis clients are each pool process's own (never shared
    across a fork).
    """
    options = settings.solver_options
    key = options.options_hash()
    if key not in _PREBUILT:
        _PREBUILT[key] = build_solver(settings, AmberParams(), options)


def init_process(settings: WorkerSettings) -> ProcessState:
    """Build this process's state: the Redis clients of the cache and the broker, and the
    default NLP (inherited from :func:`prebuild` when the worker's main process ran it, else
    built here); logs ``solver process <pid> up``."""
    global _STATE
    client = redis_client(settings.redis, settings.resolved_cache_url)
    state = ProcessState(
        settings=settings,
        params=AmberParams(),
        space=ActionSpace.paper_default(),
        cache=GaitCache(client, ttl_s=settings.cache_ttl_s),
        solvers=dict(_PREBUILT),
        control=redis_client(settings.redis, settings.resolved_broker_url),
    )
    inherited = settings.solver_options.options_hash() in state.solvers
    state.solver_for(settings.solver_options)
    _STATE = state
    log.info("solver process %d up (default NLP %s)", os.getpid(),
             "inherited" if inherited else "built")
    return state


def _check_warm_start_id(warm_start_id: str, *, namespace: str) -> None:
    try:
        ws_key = GaitCache.parse_id(warm_start_id)
    except ValueError as exc:
        raise RejectedRequestError(
            "request.warm_start_id", str(exc), "pass an id returned by the gait cache, or None"
        ) from None
    if ws_key.namespace != namespace:
        raise RejectedRequestError(
            "request.warm_start_id",
            f"{warm_start_id!r} belongs to another model or solver options",
            "pass a cache id of the same model id and options hash, or None",
        )


def _state(settings: WorkerSettings) -> ProcessState:
    return _STATE if _STATE is not None else init_process(settings)


def run_solve(task: Task, payload: Any, settings: WorkerSettings) -> dict[str, Any]:
    """Body of ``solve_gait`` (see the module docstring); returns a GaitResult JSON dict."""
    started = time.monotonic()
    state = _state(settings)
    request = validate_request(payload, space=state.space)
    options = request.options
    model_id = state.params.model_id
    cache = state.cache
    key = cache.key(model_id, options.options_hash(), request.action)
    token = str(task.request.id or f"local-{os.getpid()}-{time.time_ns()}")
    warm_start_id = request.warm_start_id
    if warm_start_id is not None:
        _check_warm_start_id(warm_start_id, namespace=key.namespace)
    probe = (
        CancelProbe(state.control, task_id=str(task.request.id), gait_id=key.id)
        if task.request.id is not None and state.control is not None else None
    )
    try:
        hit = cache.get(key)
        if hit is not None:  # the common fast path: no lock, no neighbour search
            cache.record_hit(key)
            _unwant(state, key.id, token)
            return _reply(hit, cache_hit=True, request=request)
        # The start: the request's warm start, else the nearer of the nearest cached neighbour
        # and the seed library's nearest entry, else cold (GaitSolver.choose_start).
        auto_start = warm_start_id is None
        if auto_start:
            near = cache.nearest(
                model_id,
                options.options_hash(),
                request.action,
                max_distance=settings.max_warm_start_distance,
            )
            seed_d = state.solver_for(options).seed_distance(request.action)
            if near is not None and neighbour_first(
                near[1], seed_d, max_distance=settings.max_seed_distance
            ):
                warm_start_id = near[0]

        def solve(ws_id: str | None) -> GaitResult:
            from services.optimizer_worker.solver import CANCELLED_STATUS

            if probe is not None and probe():  # cancelled while queued, revoke missed
                raise SolveCancelledError(token)
            warm = cache.warm_start(ws_id) if ws_id is not None else None
            solver = state.solver_for(options)
            seed_note = ""
            if warm is None and auto_start:  # no (or an expired) neighbour: the library
                start = solver.choose_start(
                    request.action, max_distance=settings.max_seed_distance
                )
                warm = start.warm_start
                if start.source == "library":
                    seed_note = (
                        f" (started from the seed library's entry {list(start.action or ())} "
                        f"at {start.distance:.2f} grid steps)"
                    )
            try:
                result = solver.solve(request.action, warm_start=warm, should_stop=probe)
            except InputError as exc:  # the core's own validation of the action
                raise RejectedRequestError(exc.field, exc.problem, exc.fix) from None
            # cancelled, or cancelled during the certificate's seconds (read again now): raised
            # through the cache, so a cancelled solve never stores a gait
            if result.status == CANCELLED_STATUS or (probe is not None and probe.read()):
                raise SolveCancelledError(token)
            return result.model_copy(update={
                "warm_start_id": ws_id if warm is not None and not seed_note else None,
                "message": result.message + seed_note,
            })

        task_limit = settings.effective_task_time_limit_s
        outcome = cache.get_or_solve(
            key,
            solve,
            token=token,
            lock_ttl_s=task_limit,
            # Wait for a concurrent solve only as long as our own time limit leaves room to
            # solve afterwards; then re-queue instead.
            deadline_s=started + max(0.5, task_limit - settings.solve_wall_bound_s - 1.0),
            warm_start_id=warm_start_id,
        )
    except LockBusyError as exc:
        # Not a failure: another worker is solving this gait. Come back when it may be done.
        raise task.retry(exc=exc, countdown=0.5, max_retries=_MAX_LOCK_RETRIES) from None
    except SolveCancelledError:
        log.info("solve %s cancelled after %.2f s: nobody wants %s", token,
                 time.monotonic() - started, key.id)
        task.backend.mark_as_revoked(
            token, "cancelled: its batch was cancelled and no other task wants this gait",
            request=task.request,
        )
        raise Ignore() from None  # acknowledged; the REVOKED state stays
    _unwant(state, key.id, token)
    return _reply(outcome.result, cache_hit=outcome.cache_hit, request=request)


def _unwant(state: ProcessState, gait_id: str, token: str) -> None:
    """Take a finished task out of its gait's wanted set (best effort: the set expires)."""
    if state.control is not None:
        try:
            state.control.srem(solve_wanted_key(gait_id), token)
        except TRANSIENT_REDIS_ERRORS as exc:
            log.warning("wanted set of %s not updated: %s", gait_id, exc)


def _reply(result: GaitResult, *, cache_hit: bool, request: GaitRequest) -> dict[str, Any]:
    """The task's result: the gait without its warm-start blob (ids, not blobs: the solution
    stays in the cache, under the id :meth:`GaitCache.key` gives)."""
    out = result.model_copy(
        update={"cache_hit": cache_hit, "request_id": request.request_id, "warm_start": None}
    )
    return out.model_dump(mode="json")


def register(app: Celery, settings: WorkerSettings) -> None:
    """Register ``solve_gait`` on ``app``, the NLP build in a worker's main process
    (:func:`prebuild`, before its pool forks) and each pool process's start-up
    (:func:`init_process`)."""

    def _on_worker_setup(instance: Any = None, **_: Any) -> None:
        if getattr(instance, "app", None) is app:  # a worker of this app, not a mere client
            os.environ.setdefault("OMP_NUM_THREADS", "1")
            prebuild(settings)

    def _on_process_init(**_: Any) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        init_process(settings)

    celeryd_after_setup.connect(_on_worker_setup, weak=False,
                                dispatch_uid=f"gaitpref.prebuild-{id(app)}")
    worker_process_init.connect(_on_process_init, weak=False, dispatch_uid="gaitpref.init")

    @app.task(
        bind=True,
        shared=False,  # this app's task only: every app built by make_app gets its own
        name=SOLVE_TASK_NAME,
        acks_late=True,
        reject_on_worker_lost=True,
        time_limit=settings.effective_task_time_limit_s,
        # A Redis still unreachable after redis-py's own retries: run the task again later.
        autoretry_for=TRANSIENT_REDIS_ERRORS,
        max_retries=settings.transient_max_retries,
        retry_backoff=settings.transient_backoff_s,
        retry_backoff_max=settings.transient_backoff_max_s,
        retry_jitter=True,
        typing=False,
    )
    def solve_gait(self: Task, request: Any) -> dict[str, Any]:
        """Solve (or fetch from the cache) the gait of ``request`` (a GaitRequest dict)."""
        return run_solve(self, request, settings)
