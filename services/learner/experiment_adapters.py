"""Edges of the experiment service onto the optimizer workers (Celery on Redis).

:class:`CelerySolveClient` implements :class:`services.learner.experiment.SolveClient` with
:func:`services.optimizer_worker.client.submit_batch`: cached gaits come back at once, the rest
are solved by the worker pool as one Celery group. The gait id of a solve is its gait-cache key
(:class:`services.optimizer_worker.cache.GaitCache`), so the record names every gait without
copying it. The robot side needs no adapter: :class:`services.robot_bridge.client.RobotClient`
is a :class:`services.learner.experiment.TrialRunner`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import redis

from services.learner.experiment import SolvedGait
from services.optimizer_worker.cache import GaitCache
from services.optimizer_worker.celery_app import make_app
from services.optimizer_worker.client import BatchHandle, submit_batch
from services.optimizer_worker.settings import WorkerSettings
from shared.action_space import ActionSpace
from shared.robot_model import AmberParams


class CeleryBatch:
    """A submitted batch (wraps :class:`BatchHandle`)."""

    def __init__(self, handle: BatchHandle, gait_ids: list[str]) -> None:
        self.handle = handle
        self.gait_ids = gait_ids

    def as_completed(self, *, timeout_s: float) -> Iterator[SolvedGait]:
        for out in self.handle.as_completed(timeout_s=timeout_s):
            yield SolvedGait(
                index=out.index,
                result=out.result,
                gait_id=self.gait_ids[out.index] if out.success else None,
                error=out.error,
            )

    def cancel(self) -> None:
        self.handle.cancel()


class CelerySolveClient:
    """Solve client over the Celery optimizer workers.

    Args:
        settings: the workers' settings (broker, backend, cache, solver options: the requests
            carry ``settings.solver_options``, which must be the workers' to use their NLP).
        space: the action space (bounds checked, cache keys scaled).
        params: the robot model (keys the cache); None = the default AMBER-3M.
    """

    def __init__(
        self,
        settings: WorkerSettings,
        *,
        space: ActionSpace | None = None,
        params: AmberParams | None = None,
    ) -> None:
        self.settings = settings
        self.space = space or ActionSpace.paper_default()
        self.params = params or AmberParams()
        self.app = make_app(settings)
        url = settings.resolved_cache_url
        self._cache = GaitCache(
            redis.Redis.from_url(url, **settings.redis_client_kwargs(url)), space=self.space
        )

    def gait_id(self, action: Sequence[float]) -> str:
        """The gait-cache id a successful solve of ``action`` is stored under."""
        key = self._cache.key(
            self.params.model_id, self.settings.solver_options.options_hash(), list(action)
        )
        return key.id

    def submit(self, actions: Sequence[Sequence[float]]) -> CeleryBatch:
        handle = submit_batch(
            [list(a) for a in actions],
            app=self.app,
            settings=self.settings,
            params=self.params,
            space=self.space,
        )
        return CeleryBatch(handle, [self.gait_id(a) for a in actions])
