"""Settings of the robot bridge and of the simulated robot (pydantic-settings).

Topology: the bridge is a zenoh *router* listening on explicit endpoints; the robot-side
controller (real or simulated) and the learner join it as *clients* (``connect``), so every
message between them is routed by the bridge's session.

Environment variables: ``GAITPREF_BRIDGE_*`` for :class:`BridgeSettings` and
``GAITPREF_BRIDGE_SIM_*`` for :class:`SimRobotSettings` (lists as JSON, e.g.
``GAITPREF_BRIDGE_LISTEN='["tcp/127.0.0.1:7447"]'``). Endpoints are explicit; multicast scouting
is off unless asked for (containers and CI cannot rely on multicast).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.robot_bridge.sim_core import SimOptions

RobotId = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-]+$")]


class ZenohSettings(BaseModel):
    """How a process joins the zenoh network."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Literal["peer", "client", "router"] = "peer"
    #: Endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``.
    listen: list[str] = Field(default_factory=list)
    #: Endpoints to connect to (peers or routers), e.g. ``tcp/127.0.0.1:7447``.
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False

    @model_validator(mode="after")
    def _check(self) -> ZenohSettings:
        if not self.listen and not self.connect and not self.multicast_scouting:
            raise ValueError(
                "no listen or connect endpoint and multicast scouting off: this process could "
                "never meet another one. Fix: set listen (e.g. ['tcp/127.0.0.1:7447']) on one "
                "side and connect on the other, or enable multicast_scouting"
            )
        return self


class BridgeSettings(BaseSettings):
    """The robot bridge (``gaitpref bridge``)."""

    model_config = SettingsConfigDict(env_prefix="GAITPREF_BRIDGE_", extra="forbid")

    robot_id: RobotId = "amber3m-sim"
    #: A router, so the controller and the learner (clients) reach each other through it.
    mode: Literal["peer", "client", "router"] = "router"
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    #: Abort a running trial when no telemetry arrived for this long [s].
    watchdog_timeout_s: Annotated[float, Field(gt=0, le=60)] = 0.5
    #: Abort a started trial whose first telemetry frame does not arrive within this time [s].
    start_timeout_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    #: After the controller's end status, wait this long for telemetry still in flight [s].
    end_grace_s: Annotated[float, Field(gt=0, le=10)] = 0.5
    watchdog_period_s: Annotated[float, Field(gt=0, le=1)] = 0.01
    #: The robot's model id; None = learn it from the robot (``robot/info``, status messages).
    robot_model_id: str | None = None
    info_timeout_s: Annotated[float, Field(gt=0)] = 2.0

    @property
    def zenoh(self) -> ZenohSettings:
        return ZenohSettings(
            mode=self.mode, listen=self.listen, connect=self.connect,
            multicast_scouting=self.multicast_scouting,
        )


class SimRobotSettings(BaseSettings):
    """The simulated AMBER-3M controller (``gaitpref sim-robot``)."""

    model_config = SettingsConfigDict(
        env_prefix="GAITPREF_BRIDGE_SIM_", env_nested_delimiter="__", extra="forbid"
    )

    robot_id: RobotId = "amber3m-sim"
    mode: Literal["peer", "client", "router"] = "client"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    multicast_scouting: bool = False
    #: 1.0 = paced in real time; k > 1 = k times faster; 0 = as fast as the CPU allows.
    real_time_factor: Annotated[float, Field(ge=0)] = 1.0
    #: Telemetry frames per zenoh message (10 = 100 messages/s at 1 kHz).
    frames_per_batch: Annotated[int, Field(ge=1, le=1000)] = 10
    sim: SimOptions = Field(default_factory=SimOptions)

    @property
    def zenoh(self) -> ZenohSettings:
        return ZenohSettings(
            mode=self.mode, listen=self.listen, connect=self.connect,
            multicast_scouting=self.multicast_scouting,
        )
