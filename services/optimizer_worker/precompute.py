"""``gaitpref precompute``: fill the gait cache for the grid, or a region of it, across the pool.

Three parts, each usable alone:

* **planning** (pure): :func:`region_around` (a point and a radius in grid cells, one for all
  dimensions or one each), :func:`region_from_ranges` (per-dimension value ranges),
  :func:`whole_grid`, and :meth:`Region.actions` (the region's grid actions, C order);
* **bookkeeping** (pure): :func:`classify` (a batch outcome as ``solved`` / ``failed`` /
  ``uncertified`` / ``timed_out`` / ``error``, :mod:`shared.schemas.feasibility`) and
  :func:`feasibility_map` (outcomes -> per-dimension counts and the known-infeasible actions);
* **the run** (:func:`run_precompute`): looks every planned action up first and skips what is
  done -- a gait in the cache, or a recorded failure or uncertified gait (unless
  ``retry_failed``) -- adopts the tasks a killed earlier run left in flight (it waits for their
  results instead of solving them again), and submits the rest through
  :func:`services.optimizer_worker.client.submit_batch` in a bounded window (at most
  ``window`` tasks queued or running, so the pool stays busy while a real batch from an
  experiment never waits behind thousands of precompute tasks; the tasks are published at the
  speculative priority, :data:`shared.keys.SPECULATIVE_SOLVE_PRIORITY`, so a worker takes any
  queued real task first). Each outcome is recorded in
  Redis as it arrives, so a run killed at any point resumes where it stopped and solves
  nothing twice; the stored :class:`~shared.schemas.feasibility.FeasibilityMap` is rebuilt
  from every recorded outcome at the end.

A time-out (IPOPT's wall-time budget, a certificate check not run for lack of time, Celery's
hard limit, or no result within ``task_timeout_s``) is recorded as ``timed_out``: it is not
evidence of infeasibility, is not in the map's ``infeasible_actions``, and the next run tries it
again.

The command (:func:`register`) draws a rich progress bar (done / failed / ETA; off when stdout
is not a terminal) and ends with the per-dimension summary table.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
import numpy.typing as npt
import typer

from shared.action_space import ActionSpace
from shared.errors import InputError, ServiceUnavailableError, WorkFailedError
from shared.keys import (
    feasibility_key,
    precompute_inflight_key,
    precompute_outcomes_key,
    worker_heartbeat_key,
)
from shared.schemas.feasibility import (
    INFEASIBLE_KINDS,
    OUTCOME_KINDS,
    DimensionFeasibility,
    FeasibilityMap,
    InflightTask,
    OutcomeCounts,
    OutcomeKind,
    PrecomputeOutcome,
    ValueFeasibility,
)
from shared.schemas.gait import UNCERTIFIED_STATUS, GaitResult, SolverOptions

if TYPE_CHECKING:
    import redis
    from celery import Celery
    from rich.console import Console
    from rich.table import Table

    from services.optimizer_worker.client import BatchHandle, GaitOutcome
    from services.optimizer_worker.settings import OptimizerClientSettings, WorkerSettings

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

#: IPOPT statuses of a solve stopped by a budget, not by the problem.
TIMEOUT_STATUSES = frozenset({"Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded"})
#: In a result's message: a budget ran out (the solver's message for
#: ``Maximum_WallTime_Exceeded`` and the certificate's check "not run: the solve's wall-time
#: budget ran out" both contain it).
TIMEOUT_MARKER = "wall-time budget"
#: Task errors that are a time-out (Celery's hard and soft time limits).
TIMEOUT_ERRORS = ("TimeLimitExceeded", "SoftTimeLimitExceeded")


# ---- planning --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Region:
    """A box of grid indices, ``lower[i] <= k[i] <= upper[i]`` per dimension (inclusive)."""

    space: ActionSpace
    lower: tuple[int, ...]
    upper: tuple[int, ...]

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(u - lo + 1 for lo, u in zip(self.lower, self.upper, strict=True))

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def actions(self) -> FloatArray:
        """``(size, dim)`` grid actions of the region [raw units], C order (last fastest)."""
        axes = [np.arange(lo, u + 1) for lo, u in zip(self.lower, self.upper, strict=True)]
        idx = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], axis=1)
        return np.round(self.space.lower + idx * self.space.discretization, 12)

    def describe(self) -> str:
        """``name [lo, hi] unit`` per dimension, for the command's header."""
        parts = []
        for p, lo, u in zip(self.space.parameters, self.lower, self.upper, strict=True):
            vals = p.grid_values
            parts.append(f"{p.name} [{vals[lo]:g}, {vals[u]:g}] {p.unit}")
        return "; ".join(parts)


def whole_grid(space: ActionSpace) -> Region:
    """Every grid action of ``space``."""
    return Region(space, (0,) * space.dim, tuple(m - 1 for m in space.grid_shape))


def _grid_index(space: ActionSpace, action: FloatArray) -> IntArray:
    k = np.round((action - space.lower) / space.discretization).astype(np.int64)
    return np.asarray(np.clip(k, 0, np.array(space.grid_shape) - 1), dtype=np.int64)


def region_around(
    space: ActionSpace, center: npt.ArrayLike, radius: int | Sequence[int], *,
    center_field: str = "--around", radius_field: str = "--radius",
) -> Region:
    """The grid cells within ``radius`` grid steps of ``center`` per dimension (a box, clipped
    to the grid; ``center`` is snapped to its nearest grid action).

    Args:
        space: the action space.
        center: ``(dim,)`` a point inside the space [raw units, project order].
        radius: grid steps on each side, one for every dimension or one per dimension (>= 0).
        center_field, radius_field: the names the errors use (the command's options).

    Raises:
        InputError: ``center`` outside the space or malformed, ``radius`` negative or not a
            whole number, or of the wrong length; the message names the field and the fix.
    """
    c = space.check(center, field=center_field)
    radii = _radii(space, radius, radius_field)
    k = _grid_index(space, c)
    top = np.array(space.grid_shape) - 1
    lower = np.clip(k - radii, 0, top)
    upper = np.clip(k + radii, 0, top)
    return Region(space, tuple(int(v) for v in lower), tuple(int(v) for v in upper))


def _radii(space: ActionSpace, radius: int | Sequence[int], field: str) -> IntArray:
    raw = [radius] if isinstance(radius, int | float | str) else list(radius)
    fix = (f"pass a whole number of grid cells >= 0 (e.g. {field} 1), or {space.dim} of them "
           f"separated by commas, one per dimension ({', '.join(space.names)})")
    if len(raw) not in (1, space.dim):
        raise InputError(field, f"has {len(raw)} values", fix)
    out = []
    for r in raw:
        try:
            value = float(r)
        except (TypeError, ValueError):
            raise InputError(field, f"{r!r} is not a number", fix) from None
        if not math.isfinite(value) or value < 0 or value != int(value) or isinstance(r, bool):
            raise InputError(field, f"{r!r} is not a whole number >= 0", fix)
        out.append(int(value))
    return np.asarray(out * space.dim if len(out) == 1 else out, dtype=np.int64)


def region_from_ranges(
    space: ActionSpace, ranges: Mapping[str, tuple[float, float]], *, field: str = "--range"
) -> Region:
    """The grid actions whose value of each named dimension is in its ``[lo, hi]`` range (the
    other dimensions span their whole grid).

    Raises:
        InputError: an unknown dimension name, ``lo > hi``, a range outside the dimension's
            bounds, or one that holds no grid value; the message names the field and the fix.
    """
    lower = [0] * space.dim
    upper = [m - 1 for m in space.grid_shape]
    for name, (lo, hi) in ranges.items():
        if name not in space.names:
            raise InputError(field, f"{name!r} is not a dimension",
                             f"use one of {', '.join(space.names)}")
        i = space.names.index(name)
        p = space.parameters[i]
        where = f"{field}.{name}"
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise InputError(where, f"[{lo:g}, {hi:g}] is not a range",
                             f"pass {name}=LO:HI with LO <= HI")
        if hi < p.lower - 1e-9 or lo > p.upper + 1e-9:
            raise InputError(where, f"[{lo:g}, {hi:g}] {p.unit} is outside [{p.lower:g}, "
                             f"{p.upper:g}]", f"choose a range within the bounds of {name}")
        vals = p.grid_values
        inside = np.flatnonzero((vals >= lo - 1e-9) & (vals <= hi + 1e-9))
        if inside.size == 0:
            raise InputError(where, f"[{lo:g}, {hi:g}] {p.unit} holds no grid value "
                             f"(grid step {p.discretization:g})",
                             f"widen it to include one of {', '.join(f'{v:g}' for v in vals)}")
        lower[i], upper[i] = int(inside[0]), int(inside[-1])
    return Region(space, tuple(lower), tuple(upper))


def parse_ranges(specs: Sequence[str], *, field: str = "--range") -> dict[str, tuple[float, float]]:
    """``["velocity_mps=0.3:0.45", ...]`` -> ``{"velocity_mps": (0.3, 0.45)}`` (a single value
    ``name=V`` is the range ``[V, V]``).

    Raises:
        InputError: a spec that is not ``NAME=LO:HI`` or ``NAME=V``, or a name given twice.
    """
    out: dict[str, tuple[float, float]] = {}
    fix = "pass NAME=LO:HI (e.g. --range velocity_mps=0.3:0.45) or NAME=VALUE"
    for spec in specs:
        name, sep, rest = spec.partition("=")
        name = name.strip()
        lo_s, colon, hi_s = rest.partition(":")
        try:
            lo = float(lo_s)
            hi = float(hi_s) if colon else lo
        except ValueError:
            raise InputError(field, f"{spec!r} is not NAME=LO:HI", fix) from None
        if not sep or not name:
            raise InputError(field, f"{spec!r} is not NAME=LO:HI", fix)
        if name in out:
            raise InputError(field, f"{name} is given twice", "give each dimension once")
        out[name] = (lo, hi)
    return out


def parse_point(text: str, *, field: str = "--around") -> list[float]:
    """``"0.45,0.5,0.09,-0.5,0.3"`` -> floats (the bounds are checked by the space).

    Raises:
        InputError: not a comma-separated list of numbers.
    """
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise InputError(field, f"{text!r} is not a comma-separated list of numbers",
                         "pass the five values, e.g. --around 0.45,0.5,0.09,-0.5,0.3") from None


# ---- bookkeeping -----------------------------------------------------------------------------
def classify_result(result: GaitResult) -> OutcomeKind:
    """The outcome kind of a solve's result (see :mod:`shared.schemas.feasibility`)."""
    if result.success:
        return "solved"
    if result.status in TIMEOUT_STATUSES:
        return "timed_out"
    if result.status == UNCERTIFIED_STATUS:
        # a check the certificate could not run for lack of time says nothing about the gait
        return "timed_out" if TIMEOUT_MARKER in result.message else "uncertified"
    return "failed"


def classify(outcome: GaitOutcome, *, now_s: float) -> PrecomputeOutcome:
    """The record of one batch outcome (a result, or a task error)."""
    action = [float(v) for v in outcome.action]
    result = outcome.result
    if result is not None:
        return PrecomputeOutcome(
            action=action, kind=classify_result(result), status=result.status,
            message=result.message[:500], cached=result.cache_hit,
            wall_time_s=None if result.cache_hit else result.wall_time_s, recorded_at_s=now_s,
        )
    error = outcome.error or "unknown error"
    timed_out = any(name in error for name in TIMEOUT_ERRORS)
    return PrecomputeOutcome(
        action=action, kind="timed_out" if timed_out else "error",
        status=type(outcome.exception).__name__ if outcome.exception is not None else "error",
        message=error[:500], recorded_at_s=now_s,
    )


def feasibility_map(
    space: ActionSpace, outcomes: Iterable[PrecomputeOutcome], *, model_id: str,
    options_hash: str, now_s: float,
) -> FeasibilityMap:
    """Per dimension and grid value, the counts of each outcome kind over ``outcomes``.

    Every grid value of every dimension has a row (zero counts where nothing was computed).
    """
    rows = [
        [ValueFeasibility(value=float(v)) for v in p.grid_values] for p in space.parameters
    ]
    totals = OutcomeCounts()
    infeasible: list[list[float]] = []
    timed_out: list[list[float]] = []
    for o in outcomes:
        k = _grid_index(space, np.asarray(o.action, dtype=float))
        for i, ki in enumerate(k):
            rows[i][int(ki)].counts.add(o.kind)
        totals.add(o.kind)
        if o.kind in INFEASIBLE_KINDS:
            infeasible.append(list(o.action))
        elif o.kind == "timed_out":
            timed_out.append(list(o.action))
    dims = [
        DimensionFeasibility(name=p.name, unit=p.unit, values=r)
        for p, r in zip(space.parameters, rows, strict=True)
    ]
    return FeasibilityMap(
        model_id=model_id, options_hash=options_hash, space=space, totals=totals,
        dimensions=dims, infeasible_actions=sorted(infeasible), timed_out_actions=sorted(timed_out),
        updated_at_s=now_s,
    )


def summary_table(fmap: FeasibilityMap, *, title: str = "feasibility per dimension") -> Table:
    """The map as a rich table: one row per dimension and grid value with computed actions."""
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=escape(title))
    table.add_column("dimension")
    table.add_column("value", justify="right")
    for kind in OUTCOME_KINDS:
        table.add_column(kind.replace("_", " "), justify="right")
    for dim in fmap.dimensions:
        first = True
        for row in dim.values:
            if row.counts.total == 0:
                continue
            table.add_row(
                escape(f"{dim.name} [{dim.unit}]") if first else "", f"{row.value:g}",
                *(str(getattr(row.counts, kind)) for kind in OUTCOME_KINDS),
            )
            first = False
        if not first:
            table.add_section()
    table.add_row("all", "", *(str(getattr(fmap.totals, k)) for k in OUTCOME_KINDS))
    return table


# ---- the run ---------------------------------------------------------------------------------
@dataclass
class PrecomputeProgress:
    """What the run has done so far (passed to the progress callback)."""

    #: Actions to solve in this run (planned minus skipped).
    total: int = 0
    done: int = 0
    counts: OutcomeCounts = field(default_factory=OutcomeCounts)


@dataclass
class PrecomputeReport:
    """What :func:`run_precompute` did."""

    planned: int
    #: Already in the gait cache (no task).
    skipped_cached: int
    #: A failed or uncertified outcome recorded by an earlier run (not tried again).
    skipped_recorded: int
    #: Tasks of a killed earlier run whose results this run waited for instead of solving.
    adopted: int
    #: Actions this run submitted.
    submitted: int
    #: This run's region, one outcome per planned action (planned order).
    outcomes: list[PrecomputeOutcome]
    #: The stored map (every outcome recorded in this namespace so far).
    stored_map: FeasibilityMap
    #: The map of this run's region alone.
    region_map: FeasibilityMap
    wall_time_s: float

    @property
    def incomplete(self) -> int:
        """Actions that timed out or errored (the next run tries them again)."""
        return sum(o.kind in ("timed_out", "error") for o in self.outcomes)


ProgressFn = Callable[[PrecomputeProgress, PrecomputeOutcome | None], None]


def live_workers(client: redis.Redis) -> list[str] | None:
    """The Celery nodes whose heartbeat key is in the broker (``name@host``); None when the
    Redis user may not read them (an ACL user without ``gaitpref:worker:*``)."""
    from redis.exceptions import NoPermissionError

    prefix = worker_heartbeat_key("")
    try:
        return sorted(
            (k.decode() if isinstance(k, bytes) else str(k)).removeprefix(prefix)
            for k in client.scan_iter(match=worker_heartbeat_key("*"), count=1000)
        )
    except NoPermissionError:
        return None


def run_precompute(
    actions: FloatArray,
    *,
    settings: OptimizerClientSettings,
    app: Celery | None = None,
    options: SolverOptions | None = None,
    space: ActionSpace | None = None,
    window: int = 16,
    task_timeout_s: float = 600.0,
    retry_failed: bool = False,
    require_workers: bool = True,
    on_progress: ProgressFn | None = None,
    clock: Callable[[], float] = time.monotonic,
    wall_clock: Callable[[], float] = time.time,
    sleep: Callable[[float], None] = time.sleep,
) -> PrecomputeReport:
    """Precompute the gaits of ``actions`` on the worker pool (see the module docstring).

    Args:
        actions: ``(n, dim)`` grid actions (e.g. :meth:`Region.actions`).
        settings: the workers' connection settings (broker, backend, cache, solver options).
        app: Celery client app (None = :func:`~services.optimizer_worker.client.make_client_app`).
        options: solver options (None = ``settings.solver_options``, the workers' NLP, which
            is what an experiment solves with and so the cache namespace it reads).
        space: the action space (None = the paper's).
        window: at most this many tasks queued or running at once (>= 1).
        task_timeout_s: a task without a result this long after its submission is recorded
            ``timed_out`` [s].
        retry_failed: solve the actions recorded ``failed`` / ``uncertified`` again.
        require_workers: refuse to start when no worker heartbeat is in the broker (not
            checked when the Redis user may not read the heartbeat keys).
        on_progress: called once at the start (outcome None) and after every outcome.
        clock: monotonic clock [s]; wall_clock: epoch clock [s] (records); sleep: injectable.

    Raises:
        InputError: an action outside the space, ``window`` < 1 or ``task_timeout_s`` <= 0.
        ServiceUnavailableError: Redis unreachable, or no worker is up.
    """
    from services.optimizer_worker.client import (
        BatchHandle,
        gait_cache,
        make_client_app,
        make_requests,
        submit_batch,
    )
    from shared.redis_client import TRANSIENT_REDIS_ERRORS, redis_client
    from shared.robot_model import AmberParams

    if window < 1:
        raise InputError("window", f"is {window}", "pass a window of at least 1 task")
    if not task_timeout_s > 0:
        raise InputError("task_timeout_s", f"is {task_timeout_s}", "pass a positive time-out")
    t_start = clock()
    space = space or ActionSpace.paper_default()
    options = options or settings.solver_options
    app = app or make_client_app(settings)
    planned = np.atleast_2d(np.asarray(actions, dtype=float))
    make_requests(planned, options=options, space=space)  # bounds, with the field named
    model_id = AmberParams().model_id
    ohash = options.options_hash()
    out_key = precompute_outcomes_key(model_id, ohash)
    inflight_key = precompute_inflight_key(model_id, ohash)

    try:
        cache = gait_cache(settings, space=space)
        r = cache.client
        broker = redis_client(settings.redis, settings.resolved_broker_url)
        if require_workers and live_workers(broker) == []:
            raise ServiceUnavailableError(
                "precompute: no optimizer worker is up (no heartbeat key "
                f"{worker_heartbeat_key('*')} in the broker). Fix: start one with "
                "`gaitpref worker` against the same GAITPREF_BROKER_URL"
            )
        broker_run_id = str(broker.info("server").get("run_id") or "") or None
        keys = [cache.key(model_id, ohash, a) for a in planned]
        akeys = [k.action_key for k in keys]
        hits = cache.get_many(keys)
        raw_recorded = r.hmget(out_key, akeys) if akeys else []
        raw_inflight = r.hmget(inflight_key, akeys) if akeys else []
    except TRANSIENT_REDIS_ERRORS as exc:
        raise ServiceUnavailableError(
            f"precompute: Redis unreachable ({exc}). Fix: start redis-server or check "
            "GAITPREF_BROKER_URL / GAITPREF_CACHE_URL"
        ) from exc

    now = wall_clock()
    region: dict[int, PrecomputeOutcome] = {}
    skipped_cached = skipped_recorded = 0
    fresh: dict[str, str] = {}
    adopt: list[tuple[int, InflightTask]] = []
    todo: list[int] = []
    for i, (hit, rec_raw, inf_raw) in enumerate(zip(hits, raw_recorded, raw_inflight,
                                                   strict=True)):
        if hit is not None:
            region[i] = PrecomputeOutcome(
                action=planned[i].tolist(), kind="solved", status=hit.status, cached=True,
                recorded_at_s=now,
            )
            fresh[akeys[i]] = region[i].model_dump_json()
            skipped_cached += 1
            continue
        if rec_raw is not None and not retry_failed:
            rec = PrecomputeOutcome.model_validate_json(rec_raw)
            if rec.kind in INFEASIBLE_KINDS:
                region[i] = rec
                skipped_recorded += 1
                continue
        if inf_raw is not None:
            adopt.append((i, InflightTask.model_validate_json(inf_raw)))
            continue
        todo.append(i)
    if fresh:  # cached: recorded solved, and no longer in flight (a killed run's task done)
        pipe = r.pipeline()
        pipe.hset(out_key, mapping=fresh)  # type: ignore[arg-type]
        pipe.hdel(inflight_key, *fresh)
        pipe.execute()

    progress = PrecomputeProgress(total=len(adopt) + len(todo))
    if on_progress is not None:
        on_progress(progress, None)

    # index into `planned` of each batch position, per open handle; submission times
    handles: list[tuple[BatchHandle, list[int]]] = []
    submitted_at: dict[int, float] = {}
    #: per handle, the batch positions given up on after ``task_timeout_s``
    abandoned: dict[BatchHandle, set[int]] = {}

    def record(i: int, rec: PrecomputeOutcome) -> None:
        previous = region.get(i)
        region[i] = rec
        pipe = r.pipeline()
        pipe.hset(out_key, akeys[i], rec.model_dump_json())
        pipe.hdel(inflight_key, akeys[i])
        pipe.execute()
        if previous is None:
            progress.done += 1
        else:  # a late result of a task given up on: it replaces the time-out
            setattr(progress.counts, previous.kind, getattr(progress.counts, previous.kind) - 1)
        progress.counts.add(rec.kind)
        if on_progress is not None:
            on_progress(progress, rec)

    if adopt:
        # A killed run's tasks: wait for their results (queued, running or already finished)
        # under their own ids; a broker restarted since has lost them, and the handle
        # publishes them again, under the same ids (its broker_run_id is theirs).
        by_run: dict[str | None, list[tuple[int, InflightTask]]] = {}
        for item in adopt:
            by_run.setdefault(item[1].broker_run_id, []).append(item)
        for run_id, items in by_run.items():
            idx = [i for i, _ in items]
            requests = make_requests(planned[idx], options=options, space=space)
            handles.append((BatchHandle(
                app=app, settings=settings, requests=requests,
                task_ids=[t.task_id for _, t in items], done={}, on_progress=None,
                backend_client=redis_client(settings.redis, settings.resolved_result_backend_url),
                broker_client=broker, broker_run_id=run_id, speculative=True,
                gait_ids=[keys[i].id for i in idx], clock=clock, sleep=sleep,
            ), idx))
            for i in idx:  # the wait for a result starts now (the dead run's wait is over)
                submitted_at[i] = clock()

    queue = list(todo)
    submitted = 0
    try:
        while queue or handles:
            in_flight = sum(len(set(h.pending) - abandoned.get(h, set())) for h, _ in handles)
            if queue and in_flight <= window // 2:
                chunk, queue = queue[: window - in_flight], queue[window - in_flight:]
                handle = submit_batch(
                    planned[chunk], options=options, app=app, settings=settings, space=space,
                    speculative=True, clock=clock, sleep=sleep,
                )
                t_sub, wall_sub = clock(), wall_clock()
                entries = {
                    akeys[i]: InflightTask(
                        task_id=tid, action=planned[i].tolist(), broker_run_id=broker_run_id,
                        submitted_at_s=wall_sub,
                    ).model_dump_json()
                    for i, tid in zip(chunk, handle.task_ids, strict=True) if tid is not None
                }
                if entries:
                    r.hset(inflight_key, mapping=entries)  # type: ignore[arg-type]
                for i in chunk:
                    submitted_at[i] = t_sub
                handles.append((handle, chunk))
                submitted += len(chunk)
            progressed = False
            for handle, idx in list(handles):
                for outcome in handle.poll():
                    record(idx[outcome.index], classify(outcome, now_s=wall_clock()))
                    progressed = True
                given_up = abandoned.setdefault(handle, set())
                for j in handle.pending:
                    i = idx[j]
                    if j not in given_up and clock() - submitted_at[i] > task_timeout_s:
                        given_up.add(j)
                        record(i, PrecomputeOutcome(
                            action=planned[i].tolist(), kind="timed_out", status="NoResult",
                            message=f"no result within {task_timeout_s:g} s of its submission "
                                    "(queue wait included)",
                            recorded_at_s=wall_clock(),
                        ))
                if set(handle.pending) <= given_up:
                    handle.close()
                    handles.remove((handle, idx))
                    abandoned.pop(handle)
            if not progressed and handles:
                sleep(settings.poll_interval_s)
        all_raw: dict[bytes, bytes] = r.hgetall(out_key)  # type: ignore[assignment]
    except TRANSIENT_REDIS_ERRORS as exc:  # what is recorded stays: the next run resumes
        raise ServiceUnavailableError(
            f"precompute: Redis unreachable ({exc}). Fix: start redis-server, then run the "
            "same command again (it resumes)"
        ) from exc
    finally:
        for handle, _ in handles:
            handle.close()

    everything = [PrecomputeOutcome.model_validate_json(v) for v in all_raw.values()]
    now = wall_clock()
    stored = feasibility_map(space, everything, model_id=model_id, options_hash=ohash, now_s=now)
    try:
        r.set(feasibility_key(model_id, ohash), stored.model_dump_json())
    except TRANSIENT_REDIS_ERRORS as exc:
        raise ServiceUnavailableError(
            f"precompute: the feasibility map was not stored, Redis unreachable ({exc}). Fix: "
            "run the same command again once Redis is back (nothing is solved twice)"
        ) from exc
    ordered = [region[i] for i in range(len(planned))]
    return PrecomputeReport(
        planned=len(planned), skipped_cached=skipped_cached, skipped_recorded=skipped_recorded,
        adopted=len(adopt), submitted=submitted, outcomes=ordered, stored_map=stored,
        region_map=feasibility_map(space, ordered, model_id=model_id, options_hash=ohash,
                                   now_s=now),
        wall_time_s=clock() - t_start,
    )


# ---- the command -----------------------------------------------------------------------------
def _progress_columns() -> list[Any]:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return [
        TextColumn("[bold]precompute"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[counts]}"), TimeElapsedColumn(), TextColumn("ETA"),
        TimeRemainingColumn(),
    ]


def _counts_text(c: OutcomeCounts) -> str:
    return (f"[green]{c.solved} solved[/] [red]{c.failed + c.uncertified} failed[/] "
            f"[yellow]{c.timed_out} timed out[/] {c.error} errors")


def precompute_command(
    *, around: str | None, radius: str | None, ranges: Sequence[str], window: int,
    task_timeout_s: float, retry_failed: bool, broker: str | None,
    console: Console | None = None, settings: WorkerSettings | None = None,
) -> None:
    """The body of ``gaitpref precompute`` (planning, the run, the summary).

    ``console`` (default: stdout's; the progress bar only on a terminal) and ``settings``
    (default: from the environment and ``broker``) are injectable for tests.
    """
    from rich.console import Console
    from rich.progress import Progress

    from services.optimizer_worker.settings import WorkerSettings
    from shared.cli import build_settings, given

    space = ActionSpace.paper_default()
    if around is not None and ranges:
        raise InputError("--around", "is given with --range",
                         "pass either --around POINT --radius K or --range NAME=LO:HI")
    if around is None and radius is not None:
        raise InputError("--radius", "is given without --around",
                         "pass --around POINT with it (e.g. --around 0.45,0.5,0.09,-0.5,0.3)")
    if around is not None:
        if radius is None:
            raise InputError("--radius", "is missing",
                             "pass --radius K (grid cells on each side, e.g. --radius 1)")
        radii: list[str] = [s.strip() for s in radius.split(",")]
        region = region_around(space, parse_point(around), radii)  # type: ignore[arg-type]
    elif ranges:
        region = region_from_ranges(space, parse_ranges(ranges))
    else:
        region = whole_grid(space)
    if settings is None:
        settings = build_settings(WorkerSettings, given(broker_url=broker))
    console = console or Console()
    console.print(f"precompute: {region.size} grid actions: {region.describe()}",
                  highlight=False, soft_wrap=True)
    with Progress(*_progress_columns(), console=console,
                  disable=not console.is_terminal) as bar:
        task = bar.add_task("precompute", total=None, counts="")

        def show(p: PrecomputeProgress, _: PrecomputeOutcome | None) -> None:
            bar.update(task, total=p.total, completed=p.done, counts=_counts_text(p.counts))

        report = run_precompute(
            region.actions(), settings=settings, space=space, window=window,
            task_timeout_s=task_timeout_s, retry_failed=retry_failed, on_progress=show,
        )
    console.print(summary_table(report.region_map,
                                title=f"feasibility per dimension ({region.size} actions)"))
    ohash = report.stored_map.options_hash
    console.print(
        f"{report.skipped_cached} already cached, {report.skipped_recorded} known failures "
        f"skipped, {report.adopted} adopted from an earlier run, {report.submitted} submitted; "
        f"{report.wall_time_s:.1f} s. Feasibility map: "
        f"{feasibility_key(report.stored_map.model_id, ohash)} "
        f"({report.stored_map.totals.total} actions, "
        f"{len(report.stored_map.infeasible_actions)} known infeasible)",
        highlight=False, soft_wrap=True,
    )
    if report.incomplete:
        raise WorkFailedError(
            f"{report.incomplete} actions timed out or errored (not evidence of infeasibility); "
            "run the same command again to retry them"
        )


def register(app: typer.Typer) -> None:
    """Add ``gaitpref precompute`` to the project's CLI."""

    @app.command("precompute")
    def precompute(
        around: Annotated[str | None, typer.Option(
            "--around", help="center of the region: v,tau,clearance,impact,step_length "
                             "(project order, raw units)")] = None,
        radius: Annotated[str | None, typer.Option(
            "--radius", help="grid cells on each side of --around: one K for all dimensions, "
                             "or five, comma-separated")] = None,
        ranges: Annotated[list[str] | None, typer.Option(
            "--range", help="NAME=LO:HI per dimension (repeat; others span the grid)")] = None,
        window: Annotated[int, typer.Option(
            "--window", min=1, help="tasks queued or running at once")] = 16,
        task_timeout_s: Annotated[float, typer.Option(
            "--task-timeout-s", min=1.0,
            help="record a task without a result after this long as timed out [s]")] = 600.0,
        retry_failed: Annotated[bool, typer.Option(
            "--retry-failed", help="solve actions recorded as failed or uncertified again")
        ] = False,
        broker: Annotated[str | None, typer.Option(
            "--broker", help="broker URL (default: GAITPREF_BROKER_URL)")] = None,
    ) -> None:
        """Fill the gait cache for the whole grid or a region on every worker of the pool;
        resumable; ends with the feasibility per dimension (stored for the learner)."""
        precompute_command(
            around=around, radius=radius, ranges=ranges or [], window=window,
            task_timeout_s=task_timeout_s, retry_failed=retry_failed, broker=broker,
        )


def main(argv: list[str] | None = None) -> None:
    """``python -m services.optimizer_worker.precompute``: the command, standalone."""
    from shared.cli import exit_commands

    exit_commands(register, argv, help="gaitpref precompute.")


if __name__ == "__main__":
    main()

