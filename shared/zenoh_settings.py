"""How a process joins the zenoh network: the one :class:`ZenohSettings` type.

Every service embeds it as its nested ``zenoh`` field (the bridge, the simulated robot, the
experiment service), so it is validated when the service's settings are built. Environment
variables use the service's prefix and ``__`` as the nesting delimiter, lists as JSON, e.g.
``GAITPREF_BRIDGE_ZENOH__LISTEN='["tcp/127.0.0.1:7447"]'`` or
``GAITPREF_EXPERIMENT_ZENOH__CONNECT='["tcp/127.0.0.1:7447"]'``. A service's defaults (a router
listening on 7447, a client connecting to it) are kept for every key the environment or the
command line does not set (:func:`service_defaults`).

Authentication and TLS (the locked-down deployment, :mod:`shared.zenoh_acl`): ``username`` with
``password`` (``GAITPREF_..._ZENOH__PASSWORD``) or ``password_file`` (a secret file, e.g.
``/run/secrets/zenoh_learner``), never a command-line option; a session with credentials is a
client of ``gaitpref router``. TLS when ``tls_root_ca_path`` (or a certificate) is set: every
endpoint is then ``tls/host:port``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, SecretStr, model_validator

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
    #: User name this session authenticates with (zenoh usrpwd): its role in the router's ACL
    #: (``learner``, ``bridge``, ``robot``, ``operator-<name>``); ``None`` = no authentication.
    username: str | None = None
    #: Its password; prefer ``password_file``. Never logged (``SecretStr``).
    password: SecretStr | None = None
    #: A file holding the password (its first line), e.g. a Docker/Kubernetes secret.
    password_file: Path | None = None
    #: CA certificate (PEM) that verifies the other side's TLS certificate.
    tls_root_ca_path: Path | None = None
    #: This node's certificate and private key (PEM): a router's listening certificate, or a
    #: client's own certificate for mutual TLS.
    tls_certificate_path: Path | None = None
    tls_private_key_path: Path | None = None
    #: Mutual TLS: a router requires, and a client presents, a certificate signed by the CA.
    tls_mutual: bool = False

    @model_validator(mode="after")
    def _check(self) -> ZenohSettings:
        if not self.listen and not self.connect and not self.multicast_scouting:
            raise ValueError(
                "no listen or connect endpoint and multicast scouting off: this process could "
                "never meet another one. Fix: set listen (e.g. ['tcp/127.0.0.1:7447']) on one "
                "side and connect on the other, or enable multicast_scouting"
            )
        self._check_credentials()
        self._check_tls()
        return self

    def _check_credentials(self) -> None:
        if self.password is not None and self.password_file is not None:
            raise ValueError("both password and password_file are set. Fix: set only one")
        has_password = self.password is not None or self.password_file is not None
        if has_password and not self.username:
            raise ValueError("a password without a username. Fix: set username (the role)")
        if self.username is None:
            return
        if not self.username or ":" in self.username or self.username != self.username.strip():
            raise ValueError(
                f"username {self.username!r} is empty, has a ':' or surrounding spaces. Fix: "
                "use the role name, e.g. 'learner' or 'operator-alice'"
            )
        if not has_password:
            raise ValueError(
                f"username {self.username!r} without a password. Fix: set password_file (a "
                "secret file) or the password in the environment (..._ZENOH__PASSWORD)"
            )
        if self.mode != "client":
            raise ValueError(
                f"a {self.mode} with credentials: a router or peer relays the sessions that "
                "join it under its own user name, past the router's access control. Fix: mode "
                "client, connected to gaitpref router"
            )
        if self.password_file is not None:
            self.secret()  # readable and not empty, now rather than at the first session

    def _check_tls(self) -> None:
        if (self.tls_certificate_path is None) != (self.tls_private_key_path is None):
            raise ValueError(
                "tls_certificate_path and tls_private_key_path go together. Fix: set both or "
                "neither"
            )
        if self.tls_mutual and (self.tls_root_ca_path is None
                                or self.tls_certificate_path is None):
            raise ValueError(
                "tls_mutual needs tls_root_ca_path, tls_certificate_path and "
                "tls_private_key_path. Fix: set all three"
            )
        if self.mode == "router" and self.tls_root_ca_path is not None \
                and self.tls_certificate_path is None:
            raise ValueError(
                "a TLS router needs its certificate. Fix: set tls_certificate_path and "
                "tls_private_key_path"
            )
        tls = self.tls
        for field, endpoints in (("listen", self.listen), ("connect", self.connect)):
            for ep in endpoints:
                if tls != ep.startswith("tls/"):
                    raise ValueError(
                        f"{field} endpoint {ep!r} with TLS {'on' if tls else 'off'}. Fix: with "
                        "TLS certificates set every endpoint is tls/host:port; without, tcp/"
                    )
        for field in ("tls_root_ca_path", "tls_certificate_path", "tls_private_key_path"):
            path = getattr(self, field)
            if path is not None and not path.is_file():
                raise ValueError(f"{field}: {path} is not a readable file. Fix: give the PEM file")

    @property
    def tls(self) -> bool:
        """Whether this session's links are TLS."""
        return self.tls_root_ca_path is not None or self.tls_certificate_path is not None

    def secret(self) -> SecretStr | None:
        """The password (from ``password`` or the first line of ``password_file``), or None.

        Raises:
            InputError: the password file cannot be read or its first line is empty.
        """
        from shared.errors import InputError

        if self.password_file is None:
            return self.password
        try:
            lines = self.password_file.read_text(encoding="utf-8").splitlines()
        except OSError as exc:
            raise InputError("password_file", f"{self.password_file}: {exc.strerror}",
                             "mount the secret file there, readable by this process") from None
        if not lines or not lines[0].strip():
            raise InputError("password_file", f"{self.password_file} is empty",
                             "write the password on its first line")
        # the router trims the passwords of its dictionary: so does the client
        return SecretStr(lines[0].strip())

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
