"""Settings of the experiment service (``gaitpref experiment run``), pydantic-settings.

Environment variables ``GAITPREF_EXPERIMENT_*``, nested fields with ``__``, lists as JSON, e.g.
``GAITPREF_EXPERIMENT_ZENOH__CONNECT='["tcp/127.0.0.1:7447"]'`` (the nested ``zenoh`` field is
:class:`shared.zenoh_settings.ZenohSettings`); the Redis of the records is the nested ``redis``
(:class:`shared.redis_client.RedisSettings`, e.g. ``GAITPREF_EXPERIMENT_REDIS__URL``), the
optimizer workers the service sends solves to the nested ``optimizer``
(:class:`services.optimizer_worker.settings.OptimizerClientSettings`: broker, backend, cache,
solver options, e.g. ``GAITPREF_EXPERIMENT_OPTIMIZER__REDIS__URL``,
``GAITPREF_EXPERIMENT_OPTIMIZER__CACHE_URL``). Topology: the service joins the robot
bridge's zenoh router as a client (explicit endpoint, multicast scouting off), like the operator
clients that send preferences.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.optimizer_worker.settings import OptimizerClientSettings, fold_flat_fields
from shared.errors import InputError
from shared.redis_client import RedisSettings
from shared.schemas.experiment import ExperimentConfig, ExperimentId
from shared.zenoh_settings import ZenohSettings, service_defaults

#: The service joins the robot bridge's router as a client.
EXPERIMENT_ZENOH = ZenohSettings.client()


class ExperimentSettings(BaseSettings):
    """The experiment service."""

    model_config = SettingsConfigDict(
        env_prefix="GAITPREF_EXPERIMENT_", env_nested_delimiter="__", extra="forbid"
    )

    experiment_id: ExperimentId = "default"
    #: Redis of the experiment records (``redis_url=`` is accepted for ``redis.url``).
    redis: RedisSettings = RedisSettings()
    #: The optimizer workers (``broker_url=`` is accepted for ``optimizer.redis.url``).
    optimizer: OptimizerClientSettings = OptimizerClientSettings()
    zenoh: Annotated[ZenohSettings, service_defaults(EXPERIMENT_ZENOH)] = EXPERIMENT_ZENOH
    robot_id: Annotated[str, Field(min_length=1, max_length=64)] = "amber3m-sim"
    n_per_iteration: Annotated[int, Field(ge=2, le=26)] = 2
    random_seed: int = 0
    learner: Literal["default", "paper"] = "default"
    trial_steps: Annotated[int, Field(ge=1)] = 10
    max_iterations: Annotated[int, Field(ge=1)] | None = None
    solve_timeout_s: Annotated[float, Field(gt=0)] = 600.0
    #: None = a few times the longest trial (``ExperimentConfig.trial_timeout_limit_s``: 60 s
    #: for 10 steps); a lost link aborts a trial at once whatever this is.
    trial_timeout_s: Annotated[float, Field(gt=0)] | None = None
    #: Pre-solve the next batch of every possible answer (see ExperimentConfig.presolve_next).
    presolve_next: bool = True
    #: Operator override: also run gaits that failed their certificate (or have none); needs
    #: ``uncertified_override_by`` (see ExperimentConfig.allow_uncertified_gaits).
    allow_uncertified_gaits: bool = False
    uncertified_override_by: Annotated[str, Field(min_length=1, max_length=128)] | None = None
    #: Refuse to run on a Redis of the records without an append-only file fsynced at least
    #: every second (``ExperimentStore.check_durable``); False only for a throwaway experiment.
    require_durable_store: bool = True
    #: A new experiment leaves out of its proposals the actions the feasibility map of
    #: ``gaitpref precompute`` (same robot model and solver options) records as infeasible
    #: (``LineCoSparNLP.set_known_infeasible``); a resumed experiment keeps its own set.
    use_feasibility_map: bool = True
    #: Once the experiment is finished, how long the service keeps answering before it exits
    #: [s]: the last answer's acknowledgement gets out, a repeat of it is acknowledged again.
    finished_linger_s: Annotated[float, Field(ge=0)] = 2.0

    def check_safe(self) -> None:
        """Refuse an unsafe deployed profile at start-up: the ``deployed`` profile of the
        optimizer client (``GAITPREF_EXPERIMENT_OPTIMIZER__PROFILE``) is the service's, and
        covers the experiment store as well as the broker, backend and cache.

        Raises:
            InputError: a passwordless (or unverified TLS) Redis of the records (field
                ``redis.url``) or of the optimizer (see
                :meth:`OptimizerClientSettings.check_safe`).
        """
        if self.optimizer.profile != "deployed":
            return
        try:
            self.redis.check_safe()
        except InputError as exc:
            raise InputError(
                f"redis.{exc.field}", exc.problem,
                "set GAITPREF_EXPERIMENT_REDIS__PASSWORD (or ..._PASSWORD_FILE in a container) "
                "and GAITPREF_EXPERIMENT_REDIS__USERNAME, or put them in the URL",
            ) from exc
        self.optimizer.check_safe()

    def experiment_config(self) -> ExperimentConfig:
        """The configuration of a new experiment (a stored one keeps its own)."""
        return ExperimentConfig(
            n_per_iteration=self.n_per_iteration, random_seed=self.random_seed,
            learner=self.learner, robot_id=self.robot_id, trial_steps=self.trial_steps,
            max_iterations=self.max_iterations, solve_timeout_s=self.solve_timeout_s,
            trial_timeout_s=self.trial_timeout_s, presolve_next=self.presolve_next,
            allow_uncertified_gaits=self.allow_uncertified_gaits,
            uncertified_override_by=self.uncertified_override_by,
        )

    @model_validator(mode="after")
    def _override_is_signed(self) -> ExperimentSettings:
        if self.allow_uncertified_gaits and not self.uncertified_override_by:
            raise ValueError(
                "allow_uncertified_gaits needs uncertified_override_by: set "
                "GAITPREF_EXPERIMENT_UNCERTIFIED_OVERRIDE_BY to the operator who allows gaits "
                "without a passed certificate on the robot"
            )
        return self

    @model_validator(mode="before")
    @classmethod
    def _fold_flat_urls(cls, data: Any) -> Any:
        """``redis_url`` -> ``redis.url``, ``broker_url`` -> ``optimizer.redis.url``."""
        data = fold_flat_fields(data, "redis", RedisSettings, {"redis_url": "url"})
        return fold_flat_fields(data, "optimizer", OptimizerClientSettings,
                                {"broker_url": "broker_url"})
