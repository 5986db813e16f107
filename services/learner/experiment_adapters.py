"""Edges of the experiment service onto the optimizer workers (Celery on Redis).

:class:`CelerySolveClient` implements :class:`services.learner.experiment.SolveClient` with
:func:`services.optimizer_worker.client.submit_batch`: cached gaits come back at once, the rest
are solved by the worker pool (tasks sent by name from a light client app). The gait id of a
solve is its gait-cache key (:func:`services.optimizer_worker.client.gait_cache`), so the record
names every gait without copying it. Only the optimizer's client API is imported here. A
solve that failed only for lack of time is told apart from a genuine failure
(:func:`shared.schemas.gait.solve_timed_out`). The robot side needs no adapter:
:class:`shared.robot_client.RobotClient` is a :class:`services.learner.experiment.TrialRunner`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence

from services.learner.experiment import SolvedGait
from services.optimizer_worker.client import (
    BatchHandle,
    feasibility_map_of,
    gait_cache,
    make_client_app,
    submit_batch,
)
from services.optimizer_worker.settings import OptimizerClientSettings
from shared.action_space import ActionSpace
from shared.robot_model import AmberParams
from shared.schemas.gait import TIMED_OUT_ERROR_PREFIX

log = logging.getLogger("gaitpref.experiment")


class CeleryBatch:
    """A submitted batch (wraps :class:`BatchHandle`)."""

    def __init__(self, handle: BatchHandle, gait_ids: list[str]) -> None:
        self.handle = handle
        self.gait_ids = gait_ids

    def as_completed(self, *, timeout_s: float) -> Iterator[SolvedGait]:
        """Each solve as it finishes. A task Celery's hard time limit ended has its error
        prefixed with :data:`TIMED_OUT_ERROR_PREFIX`, so that :func:`solve_timed_out` tells it
        (like a result with ``timed_out``) from a genuine failure."""
        for out in self.handle.as_completed(timeout_s=timeout_s):
            error = out.error
            if error is not None and out.result is None and out.timed_out:
                error = TIMED_OUT_ERROR_PREFIX + error
            yield SolvedGait(
                index=out.index,
                result=out.result,
                gait_id=self.gait_ids[out.index] if out.success else None,
                error=error,
            )

    def cancel(self) -> None:
        """Revoke the queued solves; a speculative batch's running ones stop cooperatively."""
        self.handle.cancel()

    def promote(self) -> None:
        """A speculative batch becomes real (its answer was given): its queued solves move
        ahead of every speculative one (:meth:`BatchHandle.promote`)."""
        self.handle.promote()


class CelerySolveClient:
    """Solve client over the Celery optimizer workers.

    Args:
        settings: the workers' connection settings (broker, backend, cache, solver options: the
            requests carry ``settings.solver_options``, which must be the workers' to use their
            NLP).
        space: the action space (bounds checked, cache keys scaled).
        params: the robot model (keys the cache); None = the default AMBER-3M.
    """

    def __init__(
        self,
        settings: OptimizerClientSettings,
        *,
        space: ActionSpace | None = None,
        params: AmberParams | None = None,
    ) -> None:
        self.settings = settings
        self.space = space or ActionSpace.paper_default()
        self.params = params or AmberParams()
        self.app = make_client_app(settings)
        self._cache = gait_cache(settings, space=self.space)

    def gait_id(self, action: Sequence[float]) -> str:
        """The gait-cache id a successful solve of ``action`` is stored under."""
        key = self._cache.key(
            self.params.model_id, self.settings.solver_options.options_hash(), list(action)
        )
        return key.id

    def known_infeasible(self) -> list[list[float]]:
        """The actions ``gaitpref precompute`` found infeasible for the gaits this client
        requests (failed to solve or failed their certificate; never those that only timed
        out): the stored :class:`~shared.schemas.feasibility.FeasibilityMap` of this robot
        model and these solver options. Empty without a map, or with a map of another action
        space (logged).

        Raises:
            ServiceUnavailableError: the cache's Redis is unreachable.
        """
        fmap = feasibility_map_of(self.settings, params=self.params)
        if fmap is None:
            return []
        if fmap.space != self.space:
            log.warning("the feasibility map %s is of another action space: not used",
                        fmap.options_hash)
            return []
        return [list(map(float, a)) for a in fmap.infeasible_actions]

    def submit(
        self, actions: Sequence[Sequence[float]], *, speculative: bool = False
    ) -> CeleryBatch:
        """Submit ``actions``; ``speculative``: a pre-solve, served after every real solve and
        stopped even while running by :meth:`CeleryBatch.cancel` (unless a real batch wants the
        same gait), see :func:`services.optimizer_worker.client.submit_batch`."""
        handle = submit_batch(
            [list(a) for a in actions],
            app=self.app,
            settings=self.settings,
            params=self.params,
            space=self.space,
            speculative=speculative,
        )
        return CeleryBatch(handle, [self.gait_id(a) for a in actions])
