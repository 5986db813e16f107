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

Durability is a precondition (issue 12): a Redis without an append-only file loses every
experiment, acked preferences included, when it is killed or restarted. :meth:`check_durable`
(called by the service when it opens its experiment) refuses such a store with
:class:`StoreNotDurableError`: ``CONFIG GET appendonly`` must be ``yes`` and ``appendfsync``
``everysec`` or ``always``; a user not allowed ``CONFIG`` (the deployed ``learner`` ACL user,
``deploy/redis/users.acl``, has ``-@dangerous +info``) is checked by ``INFO persistence``
(``aof_enabled:1``; the fsync policy is then the server's, ``deploy/redis/redis.conf``:
``everysec``). A record that vanished while the experiment's id is still in the index set (or
its log still exists) is *lost*, never re-created: :meth:`load` and :meth:`save` raise
:class:`LostRecordError` (only :meth:`delete` forgets an experiment for good).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from shared.errors import GaitprefError, InputError, ServiceUnavailableError
from shared.keys import (
    EXPERIMENT_INDEX_KEY,
    EXPERIMENT_RECORD_PREFIX,
    experiment_telemetry_index_key,
    experiment_telemetry_key,
)
from shared.redis_client import TRANSIENT_REDIS_ERRORS, RedisSettings, redis_client
from shared.schemas.experiment import ExperimentRecord

T = TypeVar("T")

log = logging.getLogger("gaitpref.experiment")


class StaleRecordError(GaitprefError):
    """The stored record changed since it was read (another writer owns the experiment)."""


#: ``appendfsync`` policies that lose at most about a second of acknowledged writes.
DURABLE_FSYNC = ("everysec", "always")
#: How long an acknowledgement waits for Redis to write it to its append-only file [s] (Redis
#: holds a write back by at most 2 s under ``everysec``), and how often it looks [s].
AOF_WRITE_WAIT_S = 3.0
AOF_WRITE_POLL_S = 0.01
#: The override of the durability check (``ExperimentSettings.require_durable_store``).
REQUIRE_DURABLE_ENV = "GAITPREF_EXPERIMENT_REQUIRE_DURABLE_STORE"
_DURABLE_FIX = (
    "start redis-server with --appendonly yes --appendfsync everysec (deploy/redis/redis.conf "
    f"does), or set {REQUIRE_DURABLE_ENV}=false for a throwaway experiment"
)


class StoreNotDurableError(InputError):
    """The experiment store's Redis does not persist its writes (no append-only file, or an
    fsync policy weaker than ``everysec``): the service refuses to run on it."""


class LostRecordError(ServiceUnavailableError):
    """An experiment that existed (its id in the index set, or its log) has no record: the
    record was lost (a Redis restarted without its data, a key deleted by hand). Never
    re-created silently."""


class ExperimentStore:
    """Experiment records in Redis.

    Args:
        client: a ``redis.Redis`` (bytes or decoded responses), best from
            :func:`shared.redis_client.redis_client` (timeouts and ``Retry``); a client without
            a ``Retry`` is not retried.
        prefix: key prefix of the records.
        index_key: key of the set of experiment ids.
        require_durable: :meth:`check_durable` refuses a Redis without an append-only file
            (False: it only warns; ``ExperimentSettings.require_durable_store``).
    """

    def __init__(
        self,
        client: redis.Redis,
        *,
        prefix: str = EXPERIMENT_RECORD_PREFIX,
        index_key: str = EXPERIMENT_INDEX_KEY,
        require_durable: bool = True,
    ) -> None:
        self.client = client
        self.prefix = prefix
        self.index_key = index_key
        self.require_durable = require_durable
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

    def _where(self) -> str:
        kw = self.client.connection_pool.connection_kwargs
        return f"{kw.get('host', '?')}:{kw.get('port', '?')}/{kw.get('db', 0)}"

    # ---- durability ------------------------------------------------------------------------
    def persistence(self) -> dict[str, str]:
        """The store's persistence settings: ``appendonly`` and ``appendfsync`` from ``CONFIG
        GET``, or, for a user not allowed ``CONFIG``, ``aof_enabled`` from ``INFO
        persistence`` (``source`` says which).

        Raises:
            StoreNotDurableError: neither command is allowed (nothing can be checked).
        """
        def text(v: Any) -> str:
            return v.decode() if isinstance(v, bytes) else str(v)

        try:
            conf = self._call(lambda: self.client.config_get("append*"), "CONFIG GET")
            got = {text(k): text(v) for k, v in dict(conf).items()}
            return {"source": "CONFIG GET", "appendonly": got.get("appendonly", "?"),
                    "appendfsync": got.get("appendfsync", "?")}
        except redis.exceptions.ResponseError as config_exc:  # NOPERM, or CONFIG renamed
            try:
                info = self._call(lambda: self.client.info("persistence"), "INFO")
            except redis.exceptions.ResponseError as info_exc:
                raise StoreNotDurableError(
                    "redis.appendonly",
                    f"the persistence of the experiment store's Redis ({self._where()}) cannot "
                    f"be read: CONFIG GET refused ({config_exc}), INFO refused ({info_exc})",
                    "allow the store's user INFO (deploy/redis/users.acl gives the learner "
                    f"+info), or set {REQUIRE_DURABLE_ENV}=false for a throwaway experiment",
                ) from None
            return {"source": "INFO persistence",
                    "aof_enabled": text(dict(info).get("aof_enabled", "?"))}

    def check_durable(self) -> None:
        """Refuse a store that loses acknowledged writes when Redis restarts (module
        docstring); with ``require_durable`` False, log a warning instead.

        Raises:
            StoreNotDurableError: no append-only file, or ``appendfsync`` weaker than
                ``everysec``, naming the setting and the fix.
            ServiceUnavailableError: Redis unreachable.
        """
        found = self.persistence()
        problem = None
        if found["source"] == "CONFIG GET":
            if found["appendonly"] != "yes":
                problem = f"appendonly is {found['appendonly']}"
            elif found["appendfsync"] not in DURABLE_FSYNC:
                problem = (f"appendonly is yes but appendfsync is {found['appendfsync']} "
                           f"(needs one of {', '.join(DURABLE_FSYNC)})")
        elif found["aof_enabled"] != "1":
            problem = f"INFO persistence says aof_enabled:{found['aof_enabled']} (appendonly no)"
        if problem is None:
            return
        problem = (f"the experiment store's Redis ({self._where()}): {problem}; a restart or "
                   "crash of Redis would lose the experiment, acked preferences included")
        if self.require_durable:
            raise StoreNotDurableError("redis.appendonly", problem, _DURABLE_FIX)
        log.warning("%s (running anyway: %s=false)", problem, REQUIRE_DURABLE_ENV)

    def wait_written(self, *, timeout_s: float = AOF_WRITE_WAIT_S) -> bool:
        """Wait until Redis has written every command it acknowledged to its append-only file
        (``INFO persistence`` ``aof_buffer_length`` 0, the buffer being first in, first out):
        from then on a crash of the Redis process loses none of them. Under ``appendfsync
        everysec`` Redis holds that write back by up to 2 s while a background fsync is slow
        (a busy disk), and acknowledges meanwhile.

        Returns:
            True once written (at once without an append-only file: nothing to wait for),
            False after ``timeout_s``.

        Raises:
            ServiceUnavailableError: Redis unreachable.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            info = self._call(lambda: self.client.info("persistence"), "info")
            if (str(info.get("aof_enabled", 0)) != "1"
                    or int(info.get("aof_buffer_length", 0)) == 0):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(AOF_WRITE_POLL_S)

    # ---- reading ---------------------------------------------------------------------------
    def existed(self, experiment_id: str) -> bool:
        """Whether the experiment was ever stored and not deleted: its id is in the index set
        or its log exists (both written with its records, removed only by :meth:`delete`)."""
        def probe() -> tuple[Any, Any]:
            pipe = self.client.pipeline(transaction=False)
            pipe.sismember(self.index_key, experiment_id)
            pipe.exists(self.log_key(experiment_id))
            return tuple(pipe.execute())

        indexed, logged = self._call(probe, "existed")
        return bool(indexed) or bool(logged)

    def _lost(self, experiment_id: str, when: str) -> LostRecordError:
        n_log = self._call(lambda: self.client.llen(self.log_key(experiment_id)), "log")
        return LostRecordError(
            f"experiment {experiment_id}: its record is missing from the store "
            f"({self._where()}) {when}, but the experiment existed (its id is in "
            f"{self.index_key} or its log of {n_log} entries remains): the record was lost "
            "(Redis restarted without its data, or the key was deleted); it is not re-created. "
            "Fix: restore the Redis data (its append-only file or a backup) and run again, or "
            f"start another experiment id (to reuse this one, save its log "
            f"{self.log_key(experiment_id)}, then remove it and the id from {self.index_key})"
        )

    def load(self, experiment_id: str) -> ExperimentRecord | None:
        """The stored record, or None if the experiment does not exist.

        Raises:
            LostRecordError: the experiment existed (:meth:`existed`) but its record is gone.
        """
        def get() -> Any:
            return self._call(lambda: self.client.get(self.record_key(experiment_id)), "load")

        raw = get()
        if raw is None:
            if not self.existed(experiment_id):
                return None
            # created between the two reads (the record and its index entry are written in one
            # transaction): read once more before calling it lost
            raw = get()
            if raw is None:
                raise self._lost(experiment_id, "at load")
        return ExperimentRecord.model_validate_json(raw)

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
            LostRecordError: the record read at revision ``record.revision`` > 0 is gone, or a
                new record (revision 0) is for an experiment that existed (:meth:`existed`).
            ServiceUnavailableError: Redis unreachable through the client's retries.
        """
        new = record.model_copy(update={"revision": record.revision + 1})
        key = self.record_key(record.experiment_id)
        payload = new.model_dump_json()
        entries = [json.dumps(e) for e in log or []]

        def txn(pipe: Any) -> None:
            raw = pipe.get(key)
            if raw is None and (record.revision > 0 or self.existed(record.experiment_id)):
                raise self._lost(record.experiment_id, f"at revision {record.revision}")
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
        """Remove an experiment, its log and its recorded telemetry."""

        def drop() -> None:
            pipe = self.client.pipeline()
            pipe.delete(self.record_key(experiment_id), self.log_key(experiment_id))
            pipe.srem(self.index_key, experiment_id)
            pipe.execute()

        self._call(drop, "delete")
        self.delete_telemetry(experiment_id)

    # ---- recorded telemetry (services/learner/telemetry_recorder.py) -----------------------
    def telemetry_index_key(self, experiment_id: str) -> str:
        return experiment_telemetry_index_key(experiment_id, prefix=self.prefix)

    def telemetry_key(self, experiment_id: str, trial_id: str) -> str:
        return experiment_telemetry_key(experiment_id, trial_id, prefix=self.prefix)

    def append_telemetry(self, experiment_id: str, chunks: Mapping[str, Sequence[bytes]]
                         ) -> None:
        """Append recorded-telemetry ``chunks`` (trial id -> chunks, oldest first) in one round
        trip, and add the trials to the experiment's set of recorded trials."""
        def write() -> None:
            pipe = self.client.pipeline(transaction=False)
            for trial_id, parts in chunks.items():
                if parts:
                    pipe.rpush(self.telemetry_key(experiment_id, trial_id), *parts)
                    pipe.sadd(self.telemetry_index_key(experiment_id), trial_id)
            pipe.execute()

        self._call(write, "telemetry")

    def telemetry_trials(self, experiment_id: str) -> list[str]:
        """The trial ids whose telemetry was recorded, sorted (``SMEMBERS``)."""
        raw = self._call(
            lambda: self.client.smembers(self.telemetry_index_key(experiment_id)), "telemetry")
        return sorted(v.decode() if isinstance(v, bytes) else str(v) for v in raw)

    def load_telemetry(self, experiment_id: str, trial_id: str) -> list[bytes]:
        """The recorded-telemetry chunks of one trial, oldest first (``LRANGE``; empty if none).

        Raises:
            InputError: the store's client decodes responses (binary chunks need bytes).
        """
        raw = self._call(
            lambda: self.client.lrange(self.telemetry_key(experiment_id, trial_id), 0, -1),
            "telemetry")
        chunks = [v for v in raw if isinstance(v, bytes)]
        if len(chunks) != len(raw):
            raise InputError("redis client", "decodes responses to str",
                             "build the store's client with decode_responses=False")
        return chunks

    def delete_telemetry(self, experiment_id: str) -> None:
        """Remove every recorded trial's telemetry of an experiment, and its set."""
        trials = self.telemetry_trials(experiment_id)

        def drop() -> None:
            pipe = self.client.pipeline()
            for trial_id in trials:
                pipe.delete(self.telemetry_key(experiment_id, trial_id))
            pipe.delete(self.telemetry_index_key(experiment_id))
            pipe.execute()

        self._call(drop, "delete telemetry")
