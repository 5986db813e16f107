"""The Celery task ``solve_gait``: a thin edge over the solver core (STYLE.md items 3, 12).

It validates the request (an invalid payload fails once, with an error naming the field), looks
the gait up in the cache, solves it at most once across all workers (single flight), warm-starts
from the nearest cached neighbour, caps IPOPT's wall time at the hard limit, stores the result
and returns it as a JSON dict (:class:`shared.schemas.gait.GaitResult`). Only transient Redis
errors are retried: first inside redis-py (the cache's client has redis-py's ``Retry``), then by
Celery (``autoretry_for`` with exponential ``retry_backoff``). Each worker process builds its NLP
once, at start-up (``worker_process_init``), and reuses it for every task.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from celery import Celery, Task
from celery.signals import worker_process_init
from pydantic import ValidationError

from services.optimizer_worker.cache import GaitCache, LockBusyError
from services.optimizer_worker.settings import WorkerSettings
from shared.action_space import ActionSpace
from shared.errors import InputError
from shared.keys import SOLVE_TASK_NAME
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

    def solver_for(self, options: SolverOptions) -> GaitSolver:
        """The process's solver for ``options`` (built on first use, then reused)."""
        key = options.options_hash()
        solver = self.solvers.get(key)
        if solver is None:
            from services.optimizer_worker.solver import GaitSolver

            capped = options.model_copy(
                update={
                    "max_wall_time_s": min(
                        options.max_wall_time_s, self.settings.solve_time_limit_s
                    )
                }
            )
            t0 = time.perf_counter()
            solver = GaitSolver(self.params, options=capped)
            log.info("built NLP %s in %.2f s (pid %d)", key, time.perf_counter() - t0, os.getpid())
            if len(self.solvers) >= _MAX_SOLVERS:
                self.solvers.pop(next(iter(self.solvers)))
            self.solvers[key] = solver
        return solver


_STATE: ProcessState | None = None


def init_process(settings: WorkerSettings) -> ProcessState:
    """Build this process's state: Redis client of the cache, and the default NLP."""
    global _STATE
    client = redis_client(settings.redis, settings.resolved_cache_url)
    state = ProcessState(
        settings=settings,
        params=AmberParams(),
        space=ActionSpace.paper_default(),
        cache=GaitCache(client, ttl_s=settings.cache_ttl_s),
    )
    state.solver_for(settings.solver_options)
    _STATE = state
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
    try:
        hit = cache.get(key)
        if hit is not None:  # the common fast path: no lock, no neighbour search
            cache.record_hit(key)
            return _reply(hit, cache_hit=True, request=request)
        if warm_start_id is None:
            near = cache.nearest(
                model_id,
                options.options_hash(),
                request.action,
                max_distance=settings.max_warm_start_distance,
            )
            warm_start_id = None if near is None else near[0]

        def solve(ws_id: str | None) -> GaitResult:
            warm = cache.warm_start(ws_id) if ws_id is not None else None
            solver = state.solver_for(options)
            try:
                result = solver.solve(request.action, warm_start=warm)
            except InputError as exc:  # the core's own validation of the action
                raise RejectedRequestError(exc.field, exc.problem, exc.fix) from None
            return result.model_copy(
                update={"warm_start_id": ws_id if warm is not None else None}
            )

        task_limit = settings.effective_task_time_limit_s
        outcome = cache.get_or_solve(
            key,
            solve,
            token=token,
            lock_ttl_s=task_limit,
            # Wait for a concurrent solve only as long as our own time limit leaves room to
            # solve afterwards; then re-queue instead.
            deadline_s=started + max(0.5, task_limit - settings.solve_time_limit_s - 1.0),
            warm_start_id=warm_start_id,
        )
    except LockBusyError as exc:
        # Not a failure: another worker is solving this gait. Come back when it may be done.
        raise task.retry(exc=exc, countdown=0.5, max_retries=_MAX_LOCK_RETRIES) from None
    return _reply(outcome.result, cache_hit=outcome.cache_hit, request=request)


def _reply(result: GaitResult, *, cache_hit: bool, request: GaitRequest) -> dict[str, Any]:
    """The task's result: the gait without its warm-start blob (ids, not blobs: the solution
    stays in the cache, under the id :meth:`GaitCache.key` gives)."""
    out = result.model_copy(
        update={"cache_hit": cache_hit, "request_id": request.request_id, "warm_start": None}
    )
    return out.model_dump(mode="json")


def register(app: Celery, settings: WorkerSettings) -> None:
    """Register ``solve_gait`` on ``app`` and the per-process NLP build at start-up."""

    def _on_process_init(**_: Any) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        init_process(settings)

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
