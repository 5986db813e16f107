"""How a process joins the zenoh network: the one :class:`ZenohSettings` type.

Every service embeds it as its nested ``zenoh`` field (the bridge, the simulated robot, the
experiment service), so it is validated when the service's settings are built. Environment
variables use the service's prefix and ``__`` as the nesting delimiter, lists as JSON, e.g.
``GAITPREF_BRIDGE_ZENOH__LISTEN='["tcp/127.0.0.1:7447"]'`` or
``GAITPREF_EXPERIMENT_ZENOH__CONNECT='["tcp/127.0.0.1:7447"]'``. A service's defaults (a router
listening on 7447, a client connecting to it) are kept for every key the environment or the
command line does not set (:func:`service_defaults`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

#: The endpoint of the robot bridge's router on one machine.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class ZenohSettings(BaseModel):
    """How a process joins the zenoh network (explicit endpoints, multicast scouting off)."""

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

    @classmethod
    def client(cls, connect: list[str] | None = None) -> ZenohSettings:
        """A client of the router at ``connect`` (default :data:`DEFAULT_ENDPOINT`)."""
        return cls(mode="client", connect=connect or [DEFAULT_ENDPOINT])


def service_defaults(default: ZenohSettings) -> BeforeValidator:
    """Validator of a service's nested ``zenoh`` field: keys not given keep ``default``'s value.

    Use as ``zenoh: Annotated[ZenohSettings, service_defaults(D)] = D``; a partial mapping (from
    ``GAITPREF_..._ZENOH__CONNECT`` or a command-line override) is merged onto ``D``.
    """

    def merge(value: Any) -> Any:
        if isinstance(value, Mapping):
            return {**default.model_dump(), **value}
        return value

    return BeforeValidator(merge)
