"""Configuration of the optimizer workers, the gait cache and the learner-side client.

One settings object for the service (pydantic-settings, environment prefix ``GAITPREF_``), built
in ``main()`` (the ``gaitpref worker`` command, the learner) and passed down; tests build it with
keyword arguments.

Delivery timing (Celery + kombu's Redis transport). A message a worker has taken but not yet
acknowledged sits in kombu's ``unacked`` hash with its delivery time in ``unacked_index``; every
worker sweeps that index every ``unacked_restore_interval_s`` and puts back on the queue any
message older than ``visibility_timeout_s``. The visibility timeout must exceed the longest a
live task may run, or a slow solve would be handed to a second worker while the first still
works on it; so it cannot also be the failure detector of a 30 s recovery budget once solves
may take longer under load (issue 12: 47.9 s with a busy survivor).

Failure detection is therefore a lease, not a task age (``celery_app.Heartbeat``): every
worker's main process holds a lease key (TTL ``lease_ttl_s``, renewed every
``lease_period_s``) and, when it receives a task, records under the message's delivery tag that
the lease holds it. Every ``lease_period_s`` each worker re-queues (kombu's own
``restore_by_tag``) any unacknowledged message held by a lease that has expired: a worker killed
outright has its task running again elsewhere ``lease_ttl_s + lease_period_s`` (plus one broker
poll) after its death, however long solves may run. kombu's visibility timeout stays as the
backstop (a message taken but not yet recorded when its worker died). The chain, checked
below::

    solve budget (solve_time_limit_s, CPU seconds; wall <= max_slowdown x it)
        < Celery time_limit (max_slowdown x (solve_time_limit_s + 14 s))
        < visibility_timeout_s (backstop)
    lease_ttl_s + 2 x lease_period_s <= recovery_budget_s (30 s)
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from shared.redis_client import RedisSettings
from shared.schemas.gait import SolverOptions

#: Seconds between the IPOPT wall-time limit and Celery's hard kill: the gait certificate (its
#: simulations may start up to ``solver.CERTIFY_GRACE_S`` = 6 s past the solve's deadline, and
#: the last one runs to its end: 1-3 s on a quiet core), and room to wait briefly for a
#: concurrent solve of the same gait, fetch a warm start, serialize and store the result.
_TASK_OVERHEAD_S = 14.0

#: Flat names of the :class:`RedisSettings` fields (keyword arguments and ``GAITPREF_<NAME>``
#: environment variables), kept from before the fields were nested under ``redis``.
_FLAT_REDIS_FIELDS = {
    "broker_url": "url",
    "redis_password": "password",
    "tls_cert_reqs": "tls_cert_reqs",
    "tls_ca_certs_path": "tls_ca_certs_path",
    "tls_certfile_path": "tls_certfile_path",
    "tls_keyfile_path": "tls_keyfile_path",
    "connect_timeout_s": "retry_budget_s",
}


def fold_flat_fields(data: Any, nested: str, model: type[BaseModel],
                     names: Mapping[str, str]) -> Any:
    """Move the flat keys ``names`` of the input ``data`` of a model into its field ``nested``
    (a dict or a ``model``), under their names there (``names[flat]``); a
    ``mode="before"`` validator's body. ``data`` without those keys is returned as it is."""
    if not isinstance(data, dict) or not names.keys() & data.keys():
        return data
    data = dict(data)
    value = data.get(nested, {})
    value = dict(value.model_dump() if isinstance(value, model) else value)
    for flat, name in names.items():
        if flat in data:
            value[name] = data.pop(flat)
    data[nested] = value
    return data


def _default_concurrency() -> int:
    return os.cpu_count() or 1


class OptimizerClientSettings(BaseModel):
    """What a client of the optimizer workers needs: their Redis and the NLP they built.

    Embedded in the settings of every client (the learner's ``ExperimentSettings``); the
    workers' :class:`WorkerSettings` extends it. The broker is ``redis.url``; ``broker_url``,
    ``redis_password``, ``tls_*`` and ``connect_timeout_s`` are accepted as flat aliases of the
    ``redis`` fields.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    #: ``dev`` allows a passwordless local Redis; ``deployed`` refuses one at start-up.
    profile: Literal["dev", "deployed"] = "dev"
    #: The broker (``redis.url``), with the password, TLS and timeouts of every URL below.
    redis: RedisSettings = RedisSettings()
    #: Result backend; ``None`` = the broker URL.
    result_backend_url: str | None = None
    #: Redis of the gait cache; ``None`` = the result backend URL.
    cache_url: str | None = None
    #: Solver options of the NLP each worker process builds at start-up (requests with other
    #: structural options build, and keep, their own).
    solver_options: SolverOptions = Field(default_factory=SolverOptions)
    #: Client: result polling period [s] (a backstop: results also arrive by notification).
    poll_interval_s: Annotated[float, Field(gt=0)] = 0.25

    @model_validator(mode="before")
    @classmethod
    def _fold_flat_redis_fields(cls, data: Any) -> Any:
        return fold_flat_fields(data, "redis", RedisSettings, _FLAT_REDIS_FIELDS)

    @property
    def resolved_broker_url(self) -> str:
        return self.redis.resolve()

    @property
    def resolved_result_backend_url(self) -> str:
        return self.redis.resolve(self.result_backend_url)

    @property
    def resolved_cache_url(self) -> str:
        return self.redis.resolve(self.cache_url or self.result_backend_url)

    def check_safe(self) -> None:
        """Refuse an unsafe deployed configuration; call at start-up.

        Raises:
            InputError: the ``deployed`` profile with a passwordless Redis URL, or with TLS
                certificate verification switched off.
        """
        if self.profile == "deployed":
            self.redis.check_safe((
                ("broker_url", self.resolved_broker_url),
                ("result_backend_url", self.resolved_result_backend_url),
                ("cache_url", self.resolved_cache_url),
            ))


class _FlatRedisEnv(PydanticBaseSettingsSource):
    """``GAITPREF_BROKER_URL``, ``GAITPREF_REDIS_PASSWORD``, ``GAITPREF_TLS_*``: the flat
    environment names of the ``redis`` fields (folded in by
    :meth:`OptimizerClientSettings._fold_flat_redis_fields`)."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return None, field_name, False

    def __call__(self) -> dict[str, Any]:
        env = {k.upper(): v for k, v in os.environ.items()}
        return {
            flat: env[f"GAITPREF_{flat.upper()}"]
            for flat in _FLAT_REDIS_FIELDS
            if f"GAITPREF_{flat.upper()}" in env
        }


class WorkerSettings(OptimizerClientSettings, BaseSettings):
    """Broker, result backend, cache and delivery knobs of the optimizer workers.

    Every field can be set from the environment, e.g. ``GAITPREF_BROKER_URL`` (or
    ``GAITPREF_REDIS__URL``), ``GAITPREF_REDIS_PASSWORD``, ``GAITPREF_CONCURRENCY``,
    ``GAITPREF_PROFILE=deployed``.
    """

    model_config = SettingsConfigDict(
        env_prefix="GAITPREF_", env_nested_delimiter="__", extra="ignore", frozen=True
    )

    #: Worker processes per ``gaitpref worker`` (one solve each at a time).
    concurrency: Annotated[int, Field(ge=1)] = Field(default_factory=_default_concurrency)
    #: Budget of one solve, in seconds of an unloaded core: the solving process's CPU time
    #: (IPOPT's ``max_cpu_time`` and the solver's iteration callback; a Python-level soft limit
    #: cannot interrupt IPOPT's C code), so a stuck solve ends as a failed result
    #: (``timed_out``). Its wall time is bounded by ``max_slowdown`` times it.
    solve_time_limit_s: Annotated[float, Field(gt=0)] = 12.0
    #: Largest slowdown (wall / CPU time: a worker given a share ``1/s`` of its core) at which
    #: a solve still gets its whole budget: the wall-time bound of a solve, its certificate's
    #: grace and Celery's hard limit are this many times their unloaded values. 1: a fixed
    #: wall-time cap (before issue 12). 3 (benchmarks/deadline_bench.py: 3 experiments x 2
    #: batches of 4 certified solves on 2 workers plus 2 CPU hogs of a shared 2-core machine,
    #: two runs): 6 of 48 solves timed out at load 8-12, against 26 of 48 with the fixed cap at
    #: load 3-13 (raise it on a host shared more than that).
    max_slowdown: Annotated[float, Field(ge=1, le=10)] = 3.0
    #: Celery's hard ``time_limit`` of a task (the process is killed past it); ``None`` =
    #: ``max_slowdown`` x (``solve_time_limit_s`` + 14 s).
    task_time_limit_s: Annotated[float, Field(gt=0)] | None = None
    #: kombu Redis ``visibility_timeout``: an unacknowledged task older than this is re-queued
    #: (the backstop of the lease below: it must exceed the task time limit).
    visibility_timeout_s: Annotated[float, Field(gt=0)] = 120.0
    #: kombu Redis ``unacked_restore_interval`` (with the throttle at 1): sweep period.
    unacked_restore_interval_s: Annotated[float, Field(gt=0)] = 1.0
    #: Lifetime of a worker's lease [s]: its unacknowledged tasks are re-queued by the others
    #: once it has not renewed the lease for this long (the main process renews it every
    #: ``lease_period_s``; a busy pool process does not delay it).
    lease_ttl_s: Annotated[float, Field(gt=0)] = 10.0
    lease_period_s: Annotated[float, Field(gt=0)] = 2.0
    #: Budget for a killed worker's task to run again elsewhere (checked against the above).
    recovery_budget_s: Annotated[float, Field(gt=0)] = 30.0
    #: Results kept in the result backend [s].
    result_expires_s: Annotated[int, Field(ge=60)] = 24 * 3600
    #: Retries of a task on a transient (Redis connection) error: Celery's ``max_retries`` and
    #: ``retry_backoff`` (countdown ``transient_backoff_s * 2**retries``, with full jitter, up to
    #: ``transient_backoff_max_s``).
    transient_max_retries: Annotated[int, Field(ge=0)] = 5
    transient_backoff_s: Annotated[int, Field(ge=1)] = 1
    transient_backoff_max_s: Annotated[int, Field(ge=1)] = 10

    #: Warm-start from a cached neighbour at most this far away, in grid steps of the action
    #: space (Euclidean in the action space scaled by its discretization); ``0`` = never.
    #: 3: over 20 warm starts of a seeded 60-action draw (benchmarks/solver_tail_bench.py),
    #: a neighbour 3.2-3.9 steps away took more iterations than cold in 5 of 8, one within 2.65
    #: steps in 3 of 12.
    max_warm_start_distance: Annotated[float, Field(ge=0)] = 3.0
    #: Start a solve from the committed seed library's nearest entry
    #: (``services/optimizer_worker/seeds.py``) when it is nearer than any cached neighbour and
    #: within ``max_seed_distance`` grid steps (the library covers the grid within 2.24); used
    #: only for the NLP it was built for (other options start from neighbours or cold).
    seed_library: bool = True
    max_seed_distance: Annotated[float, Field(ge=0)] = 3.0
    #: Expiry of cached gaits [s]; ``None`` = keep forever (a gait of a given model, options and
    #: action never changes).
    cache_ttl_s: Annotated[int, Field(gt=0)] | None = None

    #: Celery's ``worker_proc_alive_timeout``: how long a new pool process may take to report
    #: up. When each process built its NLP at start-up (2-3.5 s on a quiet core, 13 s at load
    #: 8), Celery's default of 4 s killed every replacement of a lost process before it was
    #: up, in an endless loop, so the worker never solved again. The NLP is now built once in
    #: the worker's main process and inherited by fork (``tasks.prebuild``): a process only
    #: opens its Redis clients (well under a second); the bound is a backstop for a process
    #: that needs to build the default NLP itself (a pool started without ``prebuild``).
    process_start_timeout_s: Annotated[float, Field(gt=0)] = 60.0

    worker_log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"

    @model_validator(mode="after")
    def _check_timing(self) -> WorkerSettings:
        task_limit = self.effective_task_time_limit_s
        if task_limit <= self.solve_wall_bound_s:
            raise ValueError(
                f"task_time_limit_s ({task_limit:g}) must exceed max_slowdown x "
                f"solve_time_limit_s ({self.solve_wall_bound_s:g}): Celery would kill a solve "
                "IPOPT would still stop; raise it, or lower max_slowdown"
            )
        if self.visibility_timeout_s <= task_limit:
            raise ValueError(
                f"visibility_timeout_s ({self.visibility_timeout_s:g}) must exceed the task time "
                f"limit ({task_limit:g} s), or a live solve is re-delivered to a second worker"
            )
        if self.lease_period_s * 2 >= self.lease_ttl_s:
            raise ValueError(
                f"lease_period_s ({self.lease_period_s:g}) must be under half of lease_ttl_s "
                f"({self.lease_ttl_s:g}): a live worker's lease would lapse between renewals"
            )
        recovery = self.lease_ttl_s + 2 * self.lease_period_s
        if recovery > self.recovery_budget_s:
            raise ValueError(
                f"lease_ttl_s + 2 x lease_period_s = {recovery:g} s exceeds recovery_budget_s "
                f"({self.recovery_budget_s:g}); shorten the lease or raise the budget"
            )
        return self

    # ---- derived values ----------------------------------------------------------------------
    @property
    def effective_task_time_limit_s(self) -> float:
        """Celery's hard time limit of one task [s]."""
        if self.task_time_limit_s is not None:
            return self.task_time_limit_s
        return self.max_slowdown * (self.solve_time_limit_s + _TASK_OVERHEAD_S)

    @property
    def solve_wall_bound_s(self) -> float:
        """The longest wall time of one solve [s]: ``max_slowdown`` x its budget."""
        return self.max_slowdown * self.solve_time_limit_s

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (
            init_settings, env_settings, _FlatRedisEnv(settings_cls), dotenv_settings,
            file_secret_settings,
        )
