"""Settings of the experiment service (``gaitpref experiment run``), pydantic-settings.

Environment variables ``GAITPREF_EXPERIMENT_*`` (lists as JSON, e.g.
``GAITPREF_EXPERIMENT_CONNECT='["tcp/127.0.0.1:7447"]'``); the optimizer workers' own settings
(broker, solver options: ``GAITPREF_BROKER_URL``, ``GAITPREF_SOLVER_OPTIONS``) come from
:class:`services.optimizer_worker.settings.WorkerSettings`. Topology: the service joins the robot
bridge's zenoh router as a client (explicit endpoint, multicast scouting off), like the operator
clients that send preferences.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.optimizer_worker.settings import WorkerSettings
from services.robot_bridge.settings import ZenohSettings
from shared.schemas.experiment import ExperimentConfig, ExperimentId


class ExperimentSettings(BaseSettings):
    """The experiment service."""

    model_config = SettingsConfigDict(env_prefix="GAITPREF_EXPERIMENT_", extra="forbid")

    experiment_id: ExperimentId = "default"
    #: Redis of the experiment records.
    redis_url: str = "redis://127.0.0.1:6379/0"
    #: Broker of the optimizer workers (None = ``GAITPREF_BROKER_URL`` / its default).
    broker_url: str | None = None
    mode: Literal["peer", "client", "router"] = "client"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    multicast_scouting: bool = False
    robot_id: Annotated[str, Field(min_length=1, max_length=64)] = "amber3m-sim"
    n_per_iteration: Annotated[int, Field(ge=2, le=26)] = 2
    random_seed: int = 0
    learner: Literal["default", "paper"] = "default"
    trial_steps: Annotated[int, Field(ge=1)] = 10
    max_iterations: Annotated[int, Field(ge=1)] | None = None
    solve_timeout_s: Annotated[float, Field(gt=0)] = 600.0
    trial_timeout_s: Annotated[float, Field(gt=0)] = 300.0
    presolve_next: bool = False

    @property
    def zenoh(self) -> ZenohSettings:
        return ZenohSettings(
            mode=self.mode, listen=self.listen, connect=self.connect,
            multicast_scouting=self.multicast_scouting,
        )

    def experiment_config(self) -> ExperimentConfig:
        """The configuration of a new experiment (a stored one keeps its own)."""
        return ExperimentConfig(
            n_per_iteration=self.n_per_iteration, random_seed=self.random_seed,
            learner=self.learner, robot_id=self.robot_id, trial_steps=self.trial_steps,
            max_iterations=self.max_iterations, solve_timeout_s=self.solve_timeout_s,
            trial_timeout_s=self.trial_timeout_s, presolve_next=self.presolve_next,
        )

    def worker_settings(self, **overrides: Any) -> WorkerSettings:
        """The optimizer workers' settings (environment), with this service's broker."""
        if self.broker_url is not None:
            overrides.setdefault("broker_url", self.broker_url)
        return WorkerSettings(**overrides)
