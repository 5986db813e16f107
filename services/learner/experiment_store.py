"""Redis persistence of preference experiments: one record per experiment, atomic writes.

Layout (prefixes in :mod:`shared.keys`):

* ``gaitpref:experiment:<id>`` -- the :class:`~shared.schemas.experiment.ExperimentRecord`
  JSON, rewritten whole by every change;
* ``gaitpref:experiment:<id>:log`` -- an append-only list of every received preference payload
  (accepted or not) and every rejection, as JSON lines;
* ``gaitpref:experiments`` -- the set of experiment ids.

Every write is one ``MULTI``/``EXEC`` transaction under ``WATCH`` of the record key with a
revision check (optimistic concurrency): the stored revision must be the one the writer read,
so two services never interleave their writes to one experiment, and a write either lands whole
or not at all. The client comes from :func:`shared.redis_client.redis_client`: redis-py's
``Retry`` retries each command with backoff, and the same ``Retry`` runs each whole transaction
again on a connection error (redis-py does not retry a command under ``WATCH``); a Redis still
unreachable after that is raised as :class:`shared.errors.ServiceUnavailableError`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any, TypeVar

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from shared.errors import GaitprefError, ServiceUnavailableError
from shared.keys import EXPERIMENT_INDEX_KEY, EXPERIMENT_RECORD_PREFIX
from shared.redis_client import TRANSIENT_REDIS_ERRORS, RedisSettings, redis_client
from shared.schemas.experiment import ExperimentRecord

T = TypeVar("T")


class StaleRecordError(GaitprefError):
    """The stored record changed since it was read (another writer owns the experiment)."""


class ExperimentStore:
    """Experiment records in Redis.

    Args:
        client: a ``redis.Redis`` (bytes or decoded responses), best from
            :func:`shared.redis_client.redis_client` (timeouts and ``Retry``); a client without
            a ``Retry`` is not retried.
        prefix: key prefix of the records.
        index_key: key of the set of experiment ids.
    """

    def __init__(
        self,
        client: redis.Redis,
        *,
        prefix: str = EXPERIMENT_RECORD_PREFIX,
        index_key: str = EXPERIMENT_INDEX_KEY,
    ) -> None:
        self.client = client
        self.prefix = prefix
        self.index_key = index_key
        self._retry: Retry = client.get_retry() or Retry(NoBackoff(), 0)

    @classmethod
    def from_settings(cls, settings: RedisSettings, **kwargs: Any) -> ExperimentStore:
        """A store over :func:`shared.redis_client.redis_client` of ``settings``."""
        return cls(redis_client(settings), **kwargs)

    @classmethod
    def from_url(cls, url: str, **kwargs: Any) -> ExperimentStore:
        """A store over the Redis at ``url`` (default timeouts and retries)."""
        return cls.from_settings(RedisSettings(url=url), **kwargs)

    # ---- keys ------------------------------------------------------------------------------
    def record_key(self, experiment_id: str) -> str:
        return f"{self.prefix}:{experiment_id}"

    def log_key(self, experiment_id: str) -> str:
        return f"{self.prefix}:{experiment_id}:log"

    # ---- errors --------------------------------------------------------------------------
    def _call(self, fn: Callable[[], T], what: str) -> T:
        """``fn()``; a Redis unreachable through the client's retries is reported as
        :class:`ServiceUnavailableError`."""
        try:
            return fn()
        except TRANSIENT_REDIS_ERRORS as exc:
            raise ServiceUnavailableError(
                f"experiment store ({what}): Redis unreachable ({exc}). Fix: start redis-server "
                "or check --redis / GAITPREF_EXPERIMENT_REDIS__URL"
            ) from exc

    # ---- reading ---------------------------------------------------------------------------
    def load(self, experiment_id: str) -> ExperimentRecord | None:
        """The stored record, or None if the experiment does not exist."""
        raw = self._call(lambda: self.client.get(self.record_key(experiment_id)), "load")
        return None if raw is None else ExperimentRecord.model_validate_json(raw)

    def ids(self) -> list[str]:
        """Every stored experiment id, sorted."""
        raw = self._call(lambda: self.client.smembers(self.index_key), "ids")
        return sorted(v.decode() if isinstance(v, bytes) else str(v) for v in raw)

    def log(self, experiment_id: str) -> list[dict[str, Any]]:
        """The experiment's append-only log (received payloads, rejections), oldest first."""
        raw = self._call(lambda: self.client.lrange(self.log_key(experiment_id), 0, -1), "log")
        return [json.loads(v) for v in raw]

    # ---- writing ---------------------------------------------------------------------------
    def save(
        self, record: ExperimentRecord, *, log: list[dict[str, Any]] | None = None
    ) -> ExperimentRecord:
        """Write ``record`` atomically (with optional log entries) and return it with its new
        revision.

        The stored revision must equal ``record.revision`` (0 = the experiment must not exist
        yet); the stored copy gets ``record.revision + 1``.

        Raises:
            StaleRecordError: the stored revision differs (someone else wrote in between).
            ServiceUnavailableError: Redis unreachable through the client's retries.
        """
        new = record.model_copy(update={"revision": record.revision + 1})
        key = self.record_key(record.experiment_id)
        payload = new.model_dump_json()
        entries = [json.dumps(e) for e in log or []]

        def txn(pipe: Any) -> None:
            raw = pipe.get(key)
            stored = 0 if raw is None else int(json.loads(raw)["revision"])
            if stored != record.revision:
                raise StaleRecordError(
                    f"experiment {record.experiment_id}: stored revision {stored} != "
                    f"{record.revision} (another service wrote it). Fix: run one service per "
                    "experiment; restart this one to resume from the stored record"
                )
            pipe.multi()
            pipe.set(key, payload)
            pipe.sadd(self.index_key, record.experiment_id)
            if entries:
                pipe.rpush(self.log_key(record.experiment_id), *entries)

        # The whole WATCH/MULTI/EXEC again on a connection error, with the client's backoff.
        self._call(
            lambda: self._retry.call_with_retry(
                lambda: self.client.transaction(txn, key), lambda _error: None
            ),
            "save",
        )
        return new

    def append_log(self, experiment_id: str, entry: dict[str, Any]) -> None:
        """Append one entry to the experiment's log (no record change)."""
        text = json.dumps(entry)
        self._call(lambda: self.client.rpush(self.log_key(experiment_id), text), "log")

    def delete(self, experiment_id: str) -> None:
        """Remove an experiment and its log."""

        def drop() -> None:
            pipe = self.client.pipeline()
            pipe.delete(self.record_key(experiment_id), self.log_key(experiment_id))
            pipe.srem(self.index_key, experiment_id)
            pipe.execute()

        self._call(drop, "delete")
