"""Configuration of the optimizer workers, the gait cache and the learner-side client.

One settings object for the service (pydantic-settings, environment prefix ``GAITPREF_``), built
in ``main()`` (the ``gaitpref worker`` command, the learner) and passed down; tests build it with
keyword arguments.

Delivery timing (Celery + kombu's Redis transport). A message a worker has taken but not yet
acknowledged sits in kombu's ``unacked`` hash with its delivery time in ``unacked_index``; every
worker sweeps that index every ``unacked_restore_interval_s`` and puts back on the queue any
message older than ``visibility_timeout_s``. A worker killed with SIGKILL never acknowledges, so
its task is run again by another worker at most ``visibility_timeout_s +
unacked_restore_interval_s`` (plus one broker poll) after the dead worker took it. The visibility
timeout must also exceed the longest a live task may run, or a slow solve would be handed to a
second worker while the first still works on it. Hence the chain, checked below::

    IPOPT max_wall_time (solve_time_limit_s) < Celery time_limit (task_time_limit_s)
        < visibility_timeout_s <= 30 s recovery budget

A deployment that allows longer solves raises all three and accepts a slower recovery.
"""

from __future__ import annotations

import os
from typing import Annotated, Any, Literal
from urllib.parse import quote, urlsplit, urlunsplit

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.errors import InputError
from shared.schemas.gait import SolverOptions

#: Seconds between the IPOPT wall-time limit and Celery's hard kill: room to wait briefly for a
#: concurrent solve of the same gait, fetch a warm start, serialize and store the result.
_TASK_OVERHEAD_S = 8.0


def _default_concurrency() -> int:
    return os.cpu_count() or 1


class WorkerSettings(BaseSettings):
    """Broker, result backend, cache and delivery knobs of the optimizer workers.

    Every field can be set from the environment, e.g. ``GAITPREF_BROKER_URL``,
    ``GAITPREF_CONCURRENCY``, ``GAITPREF_PROFILE=deployed``.
    """

    model_config = SettingsConfigDict(env_prefix="GAITPREF_", extra="ignore", frozen=True)

    #: ``dev`` allows a passwordless local Redis; ``deployed`` refuses one at start-up.
    profile: Literal["dev", "deployed"] = "dev"
    #: ``redis://[:password@]host:port/db`` or ``rediss://`` (TLS).
    broker_url: str = "redis://127.0.0.1:6379/0"
    #: Result backend; ``None`` = the broker URL.
    result_backend_url: str | None = None
    #: Redis of the gait cache; ``None`` = the result backend URL.
    cache_url: str | None = None
    #: Password injected into every URL that carries none (keeps it out of the URL strings).
    redis_password: SecretStr | None = None
    #: ``rediss://`` only: certificate verification of the Redis server.
    tls_cert_reqs: Literal["required", "optional", "none"] = "required"
    tls_ca_certs_path: str | None = None
    tls_certfile_path: str | None = None
    tls_keyfile_path: str | None = None

    #: Worker processes per ``gaitpref worker`` (one solve each at a time).
    concurrency: Annotated[int, Field(ge=1)] = Field(default_factory=_default_concurrency)
    #: Hard limit of one solve: passed to IPOPT as ``max_wall_time`` (a Python-level soft limit
    #: cannot interrupt IPOPT's C code), so a stuck solve ends as a failed result.
    solve_time_limit_s: Annotated[float, Field(gt=0)] = 12.0
    #: Celery's hard ``time_limit`` of a task (the process is killed past it); ``None`` =
    #: ``solve_time_limit_s`` + 8 s.
    task_time_limit_s: Annotated[float, Field(gt=0)] | None = None
    #: kombu Redis ``visibility_timeout``: an unacknowledged task older than this is re-queued.
    visibility_timeout_s: Annotated[float, Field(gt=0)] = 24.0
    #: kombu Redis ``unacked_restore_interval`` (with the throttle at 1): sweep period.
    unacked_restore_interval_s: Annotated[float, Field(gt=0)] = 1.0
    #: Budget for a killed worker's task to run again elsewhere (checked against the above).
    recovery_budget_s: Annotated[float, Field(gt=0)] = 30.0
    #: Results kept in the result backend [s].
    result_expires_s: Annotated[int, Field(ge=60)] = 24 * 3600
    #: Retries of a task on a transient (Redis connection) error, with exponential backoff.
    transient_max_retries: Annotated[int, Field(ge=0)] = 5
    transient_backoff_s: Annotated[float, Field(gt=0)] = 0.5

    #: Solver options of the NLP each worker process builds at start-up (requests with other
    #: structural options build, and keep, their own).
    solver_options: SolverOptions = Field(default_factory=SolverOptions)
    #: Warm-start from a cached neighbour at most this far away, in grid steps of the action
    #: space (Euclidean in the action space scaled by its discretization); ``0`` = never.
    max_warm_start_distance: Annotated[float, Field(ge=0)] = 4.0
    #: Expiry of cached gaits [s]; ``None`` = keep forever (a gait of a given model, options and
    #: action never changes).
    cache_ttl_s: Annotated[int, Field(gt=0)] | None = None

    #: Client: how long to keep retrying an unreachable Redis before giving up [s].
    connect_timeout_s: Annotated[float, Field(gt=0)] = 10.0
    #: Client: result polling period [s] (a backstop: results also arrive by notification).
    poll_interval_s: Annotated[float, Field(gt=0)] = 0.25

    worker_log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"

    @model_validator(mode="after")
    def _check_timing(self) -> WorkerSettings:
        task_limit = self.effective_task_time_limit_s
        if task_limit <= self.solve_time_limit_s:
            raise ValueError(
                f"task_time_limit_s ({task_limit:g}) must exceed solve_time_limit_s "
                f"({self.solve_time_limit_s:g}): Celery would kill a solve IPOPT would still stop"
            )
        if self.visibility_timeout_s <= task_limit:
            raise ValueError(
                f"visibility_timeout_s ({self.visibility_timeout_s:g}) must exceed the task time "
                f"limit ({task_limit:g} s), or a live solve is re-delivered to a second worker"
            )
        recovery = self.visibility_timeout_s + 2 * self.unacked_restore_interval_s
        if recovery > self.recovery_budget_s:
            raise ValueError(
                f"visibility_timeout_s + 2 x unacked_restore_interval_s = {recovery:g} s exceeds "
                f"recovery_budget_s ({self.recovery_budget_s:g}); lower the time limits or raise "
                "the budget"
            )
        return self

    # ---- derived values ----------------------------------------------------------------------
    @property
    def effective_task_time_limit_s(self) -> float:
        """Celery's hard time limit of one task [s]."""
        if self.task_time_limit_s is not None:
            return self.task_time_limit_s
        return self.solve_time_limit_s + _TASK_OVERHEAD_S

    def _with_password(self, url: str) -> str:
        if self.redis_password is None:
            return url
        parts = urlsplit(url)
        if parts.password:
            return url
        user = quote(parts.username or "", safe="")
        secret = quote(self.redis_password.get_secret_value(), safe="")
        netloc = f"{user}:{secret}@{parts.hostname or ''}"
        if parts.port is not None:
            netloc += f":{parts.port}"
        return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))

    @property
    def resolved_broker_url(self) -> str:
        return self._with_password(self.broker_url)

    @property
    def resolved_result_backend_url(self) -> str:
        return self._with_password(self.result_backend_url or self.broker_url)

    @property
    def resolved_cache_url(self) -> str:
        return self._with_password(self.cache_url or self.result_backend_url or self.broker_url)

    def ssl_options(self, url: str) -> dict[str, Any] | None:
        """TLS options for a ``rediss://`` URL (Celery's ``broker_use_ssl`` format), else None."""
        if urlsplit(url).scheme != "rediss":
            return None
        import ssl

        reqs = {
            "required": ssl.CERT_REQUIRED,
            "optional": ssl.CERT_OPTIONAL,
            "none": ssl.CERT_NONE,
        }[self.tls_cert_reqs]
        opts: dict[str, Any] = {"ssl_cert_reqs": reqs}
        if self.tls_ca_certs_path:
            opts["ssl_ca_certs"] = self.tls_ca_certs_path
        if self.tls_certfile_path:
            opts["ssl_certfile"] = self.tls_certfile_path
        if self.tls_keyfile_path:
            opts["ssl_keyfile"] = self.tls_keyfile_path
        return opts

    def redis_client_kwargs(self, url: str) -> dict[str, Any]:
        """Keyword arguments of ``redis.Redis.from_url`` for ``url`` (TLS options if rediss)."""
        ssl_opts = self.ssl_options(url)
        return dict(ssl_opts) if ssl_opts else {}

    def check_safe(self) -> None:
        """Refuse an unsafe deployed configuration; call at start-up.

        Raises:
            InputError: the ``deployed`` profile with a passwordless Redis URL, or with TLS
                certificate verification switched off.
        """
        if self.profile != "deployed":
            return
        for name, url in (
            ("broker_url", self.resolved_broker_url),
            ("result_backend_url", self.resolved_result_backend_url),
            ("cache_url", self.resolved_cache_url),
        ):
            parts = urlsplit(url)
            if parts.scheme not in ("redis", "rediss"):
                raise InputError(
                    name, f"scheme {parts.scheme!r} is not redis:// or rediss://",
                    "use a Redis URL",
                )
            if not parts.password:
                raise InputError(
                    name,
                    "the deployed profile refuses a Redis without a password",
                    "set GAITPREF_REDIS_PASSWORD or put the password in the URL "
                    "(redis://:PASSWORD@host:6379/0), and require it in redis.conf (requirepass)",
                )
            if parts.scheme == "rediss" and self.tls_cert_reqs == "none":
                raise InputError(
                    "tls_cert_reqs",
                    "the deployed profile refuses TLS without certificate verification",
                    "set GAITPREF_TLS_CERT_REQS=required and GAITPREF_TLS_CA_CERTS_PATH",
                )
