"""The one way to make a Redis client: :class:`RedisSettings` and :func:`redis_client`.

Every client this project builds (the gait cache of a worker, the batch client, the experiment
store) has socket timeouts, so a vanished Redis never hangs a call, and redis-py's own
:class:`redis.retry.Retry` with exponential backoff, so a restarting Redis is retried inside
redis-py for ``retry_budget_s`` seconds before the error reaches the caller. The same settings
give Celery's broker and result backend their timeouts and TLS options.

A user name and password set in :attr:`RedisSettings.username` / :attr:`RedisSettings.password`
are injected into every URL that carries none (keeps them out of URL strings in configuration
files); the deployed Redis has one ACL user per role (``deploy/redis/users.acl``).
"""

from __future__ import annotations

import ssl
from collections.abc import Iterable
from typing import Annotated, Any, Literal
from urllib.parse import quote, urlsplit, urlunsplit

import redis
from pydantic import BaseModel, ConfigDict, Field, SecretStr
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from shared.errors import InputError

#: Transient Redis errors: worth a retry, never a reason to fail a gait or lose a record.
TRANSIENT_REDIS_ERRORS: tuple[type[Exception], ...] = (
    redis.exceptions.ConnectionError,
    redis.exceptions.TimeoutError,
    redis.exceptions.BusyLoadingError,
)

#: First and longest pause between two attempts of a failed Redis call [s].
_BACKOFF_BASE_S = 0.05
_BACKOFF_CAP_S = 1.0


class RedisSettings(BaseModel):
    """Connection to one Redis: URL, credentials, TLS, timeouts and retry budget.

    Embedded (not copied) in each service's settings, e.g. ``GAITPREF_REDIS__URL``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    #: ``redis://[:password@]host:port/db`` or ``rediss://`` (TLS).
    url: str = "redis://127.0.0.1:6379/0"
    #: Redis ACL user (``deploy/redis/users.acl``: worker, learner, operator, healthcheck),
    #: injected with the password into every URL that carries no credentials; None = the
    #: ``default`` user (a password alone, ``requirepass``).
    username: str | None = Field(default=None, min_length=1, max_length=64,
                                 pattern=r"^[A-Za-z0-9_.-]+$")
    #: Password injected into every URL that carries none.
    password: SecretStr | None = None
    #: ``rediss://`` only: certificate verification of the Redis server.
    tls_cert_reqs: Literal["required", "optional", "none"] = "required"
    tls_ca_certs_path: str | None = None
    tls_certfile_path: str | None = None
    tls_keyfile_path: str | None = None
    #: Longest wait for one reply [s].
    socket_timeout_s: Annotated[float, Field(gt=0)] = 5.0
    #: Longest wait for a TCP (and TLS) connection [s].
    socket_connect_timeout_s: Annotated[float, Field(gt=0)] = 2.0
    #: How long a client keeps retrying an unreachable Redis before the error surfaces [s].
    retry_budget_s: Annotated[float, Field(ge=0)] = 10.0

    def resolve(self, url: str | None = None) -> str:
        """``url`` (None = :attr:`url`) with :attr:`username` and :attr:`password` injected if
        it carries no password (a user name in the URL wins over :attr:`username`)."""
        url = self.url if url is None else url
        if self.password is None and self.username is None:
            return url
        parts = urlsplit(url)
        if parts.password:
            return url
        user = quote(parts.username or self.username or "", safe="")
        netloc = user
        if self.password is not None:
            netloc += ":" + quote(self.password.get_secret_value(), safe="")
        netloc += f"@{parts.hostname or ''}"
        if parts.port is not None:
            netloc += f":{parts.port}"
        return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))

    def ssl_options(self, url: str | None = None) -> dict[str, Any] | None:
        """TLS options of a ``rediss://`` URL (redis-py / Celery ``*_use_ssl`` keys), else None."""
        if urlsplit(self.url if url is None else url).scheme != "rediss":
            return None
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

    def retry(self) -> Retry:
        """redis-py's :class:`Retry`: exponential backoff (50 ms doubling to 1 s) for
        :attr:`retry_budget_s`, on connection errors and timeouts."""
        backoff = ExponentialBackoff(cap=_BACKOFF_CAP_S, base=_BACKOFF_BASE_S)
        retries, waited = 0, 0.0
        while waited < self.retry_budget_s:
            retries += 1
            waited += backoff.compute(retries)
        return Retry(backoff, retries, supported_errors=TRANSIENT_REDIS_ERRORS)

    def check_safe(self, urls: Iterable[tuple[str, str]] | None = None) -> None:
        """Refuse a passwordless or unverified Redis (call in a deployed profile, at start-up).

        Args:
            urls: ``(field name, URL)`` pairs to check; None = ``("url", url)``.

        Raises:
            InputError: a URL that is not ``redis://``/``rediss://``, has no password (here or
                in :attr:`password`), or uses TLS without certificate verification.
        """
        for name, url in urls if urls is not None else (("url", self.url),):
            parts = urlsplit(self.resolve(url))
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


def redis_client(settings: RedisSettings, url: str | None = None) -> redis.Redis:
    """A ``redis.Redis`` (bytes responses) for ``url`` (None = ``settings.url``).

    The password of ``settings`` is injected, TLS options apply to ``rediss://``, every call has
    ``settings``' socket timeouts and is retried by redis-py's :class:`Retry` (see
    :meth:`RedisSettings.retry`); idle pooled connections are health-checked.
    """
    resolved = settings.resolve(url)
    return redis.Redis.from_url(
        resolved,
        socket_timeout=settings.socket_timeout_s,
        socket_connect_timeout=settings.socket_connect_timeout_s,
        health_check_interval=10,
        retry=settings.retry(),
        retry_on_error=list(TRANSIENT_REDIS_ERRORS),
        **(settings.ssl_options(resolved) or {}),
    )
