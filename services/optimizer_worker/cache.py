"""The gait cache in Redis: solved gaits, single-flight solves, nearest-neighbour warm starts.

Layout (all keys under :data:`shared.keys.CACHE_PREFIX`, ``<ns> = <prefix>:<model_id>:<options
hash>``, ``<akey>`` = the action quantized to ``resolution`` grid steps)::

    <ns>:g:<akey>        a successful GaitResult (JSON, with its warm-start solution)
    <ns>:last:<akey>     the latest *failed* result (JSON, short expiry: waiters take it)
    <ns>:lock:<akey>     single-flight lock (SET NX PX, token = the solving task's id)
    <ns>:index           hash akey -> action (JSON list): the cached successful actions
    <ns>:stats           hash: ``solves``, ``hits``, ``solves|<akey>`` counters

Only successful gaits are cached: a failure can depend on the warm start or on the machine's
load (the wall-time limit), so it is handed to concurrent waiters but solved again later.
Gaits are warm-started from the nearest cached solution of the same model and options, the
distance measured in the action space scaled by its discretization (1 = one grid step).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import redis

from shared.action_space import ActionSpace
from shared.keys import CACHE_PREFIX
from shared.redis_client import TRANSIENT_REDIS_ERRORS
from shared.schemas.gait import GaitResult, WarmStart

_RELEASE_LUA = """
if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) end
return 0
"""


class LockBusyError(Exception):
    """Another worker still solves this gait; try again later (not an input error)."""

    def __init__(self, lock_key: str, holder: str | None) -> None:
        super().__init__(lock_key, holder)
        self.lock_key = lock_key
        self.holder = holder

    def __str__(self) -> str:
        return f"{self.lock_key} is held by {self.holder}"


@dataclass(frozen=True)
class CacheKey:
    """Where one (model, options, action) lives in the cache."""

    namespace: str
    action_key: str

    @property
    def gait(self) -> str:
        return f"{self.namespace}:g:{self.action_key}"

    @property
    def last(self) -> str:
        return f"{self.namespace}:last:{self.action_key}"

    @property
    def lock(self) -> str:
        return f"{self.namespace}:lock:{self.action_key}"

    @property
    def index(self) -> str:
        return f"{self.namespace}:index"

    @property
    def stats(self) -> str:
        return f"{self.namespace}:stats"

    @property
    def id(self) -> str:
        """The cache id sent in task payloads (``GaitRequest.warm_start_id``)."""
        return self.gait


@dataclass(frozen=True)
class SolveOutcome:
    """What :meth:`GaitCache.get_or_solve` did."""

    result: GaitResult
    cache_hit: bool
    #: Cache id of the warm start used (None = cold or not solved here).
    warm_start_id: str | None


class GaitCache:
    """Gait cache over a Redis client.

    Args:
        client: a ``redis.Redis`` (``decode_responses=False``).
        space: action space whose discretization scales the warm-start distance and quantizes
            cache keys.
        prefix: key prefix.
        resolution: quantum of a cached action, in grid steps (``1e-3``: two actions closer
            than a thousandth of a grid step share a gait).
        ttl_s: expiry of cached gaits [s]; None = never.
        failure_ttl_s: how long a failed result stays visible to waiters [s].
    """

    def __init__(
        self,
        client: redis.Redis,
        *,
        space: ActionSpace | None = None,
        prefix: str = CACHE_PREFIX,
        resolution: float = 1e-3,
        ttl_s: int | None = None,
        failure_ttl_s: int = 120,
    ) -> None:
        self.client = client
        self.space = space or ActionSpace.paper_default()
        self.prefix = prefix
        self.resolution = resolution
        self.ttl_s = ttl_s
        self.failure_ttl_s = failure_ttl_s
        self._release = client.register_script(_RELEASE_LUA)

    # ---- keys --------------------------------------------------------------------------------
    def quantize(self, action: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """``(dim,)`` action rounded to ``resolution`` grid steps."""
        a = np.asarray(action, dtype=float).reshape(-1)
        quantum = self.space.discretization * self.resolution
        return np.round(np.round(a / quantum) * quantum, 10)

    def key(self, model_id: str, options_hash: str, action: npt.ArrayLike) -> CacheKey:
        """Cache key of a gait of ``model_id`` solved with options ``options_hash``."""
        q = self.quantize(action)
        akey = ",".join(format(float(v) + 0.0, ".10g") for v in q)  # + 0.0: no "-0"
        return CacheKey(f"{self.prefix}:{model_id}:{options_hash}", akey)

    @staticmethod
    def parse_id(cache_id: str) -> CacheKey:
        """The :class:`CacheKey` of a cache id (``GaitRequest.warm_start_id``)."""
        namespace, sep, akey = cache_id.rpartition(":g:")
        if not sep or not namespace or not akey:
            raise ValueError(f"not a gait cache id: {cache_id!r}")
        return CacheKey(namespace, akey)

    # ---- reads -------------------------------------------------------------------------------
    def get(self, key: CacheKey) -> GaitResult | None:
        """The cached successful gait at ``key``, or None."""
        raw = self.client.get(key.gait)
        return None if raw is None else GaitResult.model_validate_json(raw)

    def get_many(self, keys: Sequence[CacheKey]) -> list[GaitResult | None]:
        """Cached gaits of ``keys`` in one round trip (None where missing)."""
        if not keys:
            return []
        raws = self.client.mget([k.gait for k in keys])
        return [None if r is None else GaitResult.model_validate_json(r) for r in raws]

    def warm_start(self, cache_id: str) -> WarmStart | None:
        """The solution stored under ``cache_id`` as a warm start, or None if absent."""
        result = self.get(self.parse_id(cache_id))
        return None if result is None else result.warm_start

    def nearest(
        self,
        model_id: str,
        options_hash: str,
        action: npt.ArrayLike,
        *,
        max_distance: float,
    ) -> tuple[str, float] | None:
        """Cache id and distance [grid steps] of the nearest cached gait within ``max_distance``.

        The action itself (distance 0) is excluded: that would be a cache hit, not a warm start.
        """
        if max_distance <= 0:
            return None
        key = self.key(model_id, options_hash, action)
        entries: dict[bytes, bytes] = self.client.hgetall(key.index)  # type: ignore[assignment]
        best: tuple[str, float] | None = None
        target = self.space.scaled(self.quantize(action))
        for akey_raw, action_raw in entries.items():
            akey = akey_raw.decode()
            if akey == key.action_key:
                continue
            other = self.space.scaled(np.asarray(json.loads(action_raw), dtype=float))
            dist = float(np.linalg.norm(other - target))
            if dist <= max_distance and (best is None or dist < best[1]):
                best = (CacheKey(key.namespace, akey).id, dist)
        return best

    # ---- writes ------------------------------------------------------------------------------
    def put(self, result: GaitResult) -> CacheKey:
        """Store ``result``: a success in the cache and index, a failure briefly for waiters."""
        key = self.key(result.model_id, result.options_hash, result.action)
        blob = result.model_dump_json()
        pipe = self.client.pipeline()
        if result.success:
            pipe.set(key.gait, blob, ex=self.ttl_s)
            pipe.hset(key.index, key.action_key, json.dumps(self.quantize(result.action).tolist()))
        else:
            pipe.set(key.last, blob, ex=self.failure_ttl_s)
        pipe.execute()
        return key

    def record_solve(self, key: CacheKey) -> None:
        """Count one solve actually performed for ``key``."""
        pipe = self.client.pipeline()
        pipe.hincrby(key.stats, "solves", 1)
        pipe.hincrby(key.stats, f"solves|{key.action_key}", 1)
        pipe.execute()

    def record_hit(self, key: CacheKey) -> None:
        self.client.hincrby(key.stats, "hits", 1)

    def stats(self, model_id: str, options_hash: str) -> dict[str, int]:
        """Counters of one (model, options): ``solves``, ``hits``, ``solves|<action key>``."""
        raw: dict[bytes, bytes] = self.client.hgetall(  # type: ignore[assignment]
            f"{self.prefix}:{model_id}:{options_hash}:stats"
        )
        return {k.decode(): int(v) for k, v in raw.items()}

    def solve_count(self, key: CacheKey) -> int:
        """How many times the gait at ``key`` was solved (not served from the cache)."""
        raw = self.client.hget(key.stats, f"solves|{key.action_key}")
        return 0 if raw is None else int(raw)

    # ---- single flight -----------------------------------------------------------------------
    def acquire(self, key: CacheKey, token: str, *, ttl_s: float) -> bool:
        """Take the solve lock of ``key`` for ``ttl_s`` seconds; False if someone holds it."""
        return bool(self.client.set(key.lock, token, nx=True, px=max(1, int(ttl_s * 1000))))

    def release(self, key: CacheKey, token: str) -> bool:
        """Release the lock if ``token`` still holds it."""
        return bool(self._release(keys=[key.lock], args=[token]))

    def lock_holder(self, key: CacheKey) -> str | None:
        raw = self.client.get(key.lock)
        if raw is None:
            return None
        return raw.decode() if isinstance(raw, bytes) else str(raw)

    def get_or_solve(
        self,
        key: CacheKey,
        solve: Callable[[str | None], GaitResult],
        *,
        token: str,
        lock_ttl_s: float,
        deadline_s: float,
        warm_start_id: str | None = None,
        poll_s: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> SolveOutcome:
        """Return the cached gait of ``key`` or solve it exactly once across all workers.

        The first caller takes the lock and calls ``solve(warm_start_id)``; concurrent callers
        wait for its result (a success from the cache, a failure from ``<ns>:last``). If the
        holder dies, its lock expires after ``lock_ttl_s`` and a waiter takes over. A redelivered
        task whose token (task id) still holds the lock takes it over at once: its previous
        run is dead (its Celery time limit is shorter than the visibility timeout).

        Raises:
            LockBusyError: another solve still holds the lock at ``deadline_s`` (the caller
                re-queues itself rather than spend its own time limit waiting).

        Args:
            key: cache key of the gait.
            solve: performs the solve, given the warm-start cache id; returns the result.
            token: unique id of this attempt (the Celery task id).
            lock_ttl_s: lock expiry [s]; at least the longest allowed solve.
            deadline_s: ``clock()`` value after which a waiter gives up (:class:`LockBusyError`).
            warm_start_id: warm start to pass to ``solve``.
            poll_s: waiter's polling period [s].
            clock: monotonic clock [s] (injectable for tests).
            sleep: sleep function (injectable for tests).
        """
        while True:
            cached = self.get(key)
            if cached is not None:
                self.record_hit(key)
                return SolveOutcome(cached, True, None)
            acquired = self.acquire(key, token, ttl_s=lock_ttl_s)
            if not acquired and self.lock_holder(key) == token:  # a redelivery of our task
                acquired = bool(self.client.pexpire(key.lock, max(1, int(lock_ttl_s * 1000))))
            if acquired:
                return self._solve_locked(key, solve, token=token, warm_start_id=warm_start_id)
            # Someone else is solving it: wait for their result or for the lock to go.
            while self.lock_holder(key) is not None and clock() < deadline_s:
                sleep(poll_s)
                cached = self.get(key)
                if cached is not None:
                    self.record_hit(key)
                    return SolveOutcome(cached, True, None)
            failed = self.client.get(key.last)
            if failed is not None and self.lock_holder(key) is None:
                return SolveOutcome(GaitResult.model_validate_json(failed), True, None)
            if clock() >= deadline_s:
                raise LockBusyError(key.lock, self.lock_holder(key))

    def _store_solved(self, key: CacheKey, result: GaitResult) -> None:
        """Count and store a fresh solve.

        A solve costs seconds: it is not thrown away because Redis blinked (a client from
        :func:`shared.redis_client.redis_client` retries a hiccup itself). If Redis stays away
        the result is returned uncached (the task's result backend retries on its own).
        """
        with contextlib.suppress(*TRANSIENT_REDIS_ERRORS):
            self.record_solve(key)
            self.put(result)

    def _solve_locked(
        self,
        key: CacheKey,
        solve: Callable[[str | None], GaitResult],
        *,
        token: str,
        warm_start_id: str | None,
    ) -> SolveOutcome:
        try:
            cached = self.get(key)  # solved between our miss and the lock
            if cached is not None:
                self.record_hit(key)
                return SolveOutcome(cached, True, None)
            self.client.delete(key.last)
            result = solve(warm_start_id)
            self._store_solved(key, result)
            return SolveOutcome(result, False, warm_start_id)
        finally:
            with contextlib.suppress(*TRANSIENT_REDIS_ERRORS):  # else the lock expires itself
                self.release(key, token)

