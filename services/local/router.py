"""``gaitpref router``: the zenoh router every gaitpref session joins, and its health check.

It replaces the ``eclipse/zenoh`` router image with a session of the project's own zenoh
(``eclipse-zenoh``, pinned in ``requirements.lock``) in *router* mode, so every image of the
deployment is built locally. Endpoints are explicit and multicast scouting is off
(:class:`shared.zenoh_settings.ZenohSettings`); a zenoh JSON5 configuration file
(``config_path``, e.g. ``deploy/zenoh/router.json5``) is the place of what the settings do not
model (access control, authentication, TLS), and the settings override its mode, endpoints and
scouting.

``gaitpref router --check`` (or, lighter for a container health check, ``python -m
services.local.router --check``) is the health check of a deployment: it opens a client session
against the router within ``timeout_s`` (the router's check) and, with ``--alive bridge`` or
``--alive robot``, also requires that robot's liveliness token (the bridge's and the robot
controller's checks); with ``--experiment ID``, an answer of that experiment's state queryable
(the experiment service's check).

Locked down (:mod:`shared.zenoh_acl`): ``users_file`` (``GAITPREF_ROUTER_USERS_FILE``, a
secret file of ``user:password`` lines) makes every session authenticate, and ``access``
(``GAITPREF_ROUTER_ACCESS='{"operators": {"alice": ["amber-2026-01"]}}'``) loads the access
control built from the project's key expressions; TLS comes from the zenoh settings
(``GAITPREF_ROUTER_ZENOH__TLS_CERTIFICATE_PATH``, ...). ``--check`` authenticates with
``GAITPREF_CHECK_ZENOH__USERNAME`` and ``GAITPREF_CHECK_ZENOH__PASSWORD_FILE`` (and TLS with
``GAITPREF_CHECK_ZENOH__TLS_ROOT_CA_PATH``) when they are set.

Environment: ``GAITPREF_ROUTER_*``, nested with ``__``, e.g.
``GAITPREF_ROUTER_ZENOH__LISTEN='["tcp/0.0.0.0:7447"]'``, ``GAITPREF_ROUTER_CONFIG_PATH``.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, cast

import typer
from pydantic import model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared import keys
from shared.cli import build_settings, given, run_service
from shared.errors import InputError, ServiceUnavailableError
from shared.zenoh_acl import AccessPolicy
from shared.zenoh_settings import DEFAULT_ENDPOINT, ZenohSettings, service_defaults

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("gaitpref.router")

_ROUTER_DEFAULT = ZenohSettings(mode="router", listen=[DEFAULT_ENDPOINT])
_ALIVE_LEAVES = {"bridge": keys.ALIVE_BRIDGE_LEAF, "robot": keys.ALIVE_ROBOT_LEAF}


class RouterSettings(BaseSettings):
    """The zenoh router (``gaitpref router``)."""

    model_config = SettingsConfigDict(
        env_prefix="GAITPREF_ROUTER_", env_nested_delimiter="__", extra="forbid", frozen=True
    )

    zenoh: Annotated[ZenohSettings, service_defaults(_ROUTER_DEFAULT)] = _ROUTER_DEFAULT
    #: A zenoh JSON5 configuration file applied first (ACL, authentication, TLS); ``None`` = none.
    config_path: Path | None = None
    #: The user/password dictionary (a secret file, one ``user:password`` a line): every session
    #: must authenticate with one of its users. ``None`` = no authentication (development).
    users_file: Path | None = None
    #: Who may publish what (:func:`shared.zenoh_acl.access_control`); needs ``users_file``.
    access: AccessPolicy | None = None

    @model_validator(mode="after")
    def _check_security(self) -> RouterSettings:
        if self.access is not None and self.users_file is None:
            raise ValueError(
                "access without users_file: the access control tells roles apart by their "
                "authenticated user names. Fix: set users_file (GAITPREF_ROUTER_USERS_FILE)"
            )
        return self


class CheckSettings(BaseSettings):
    """How ``gaitpref router --check`` authenticates (``GAITPREF_CHECK_ZENOH__USERNAME``,
    ``..._PASSWORD_FILE``, ``..._TLS_ROOT_CA_PATH``); its endpoints come from ``--connect``."""

    model_config = SettingsConfigDict(
        env_prefix="GAITPREF_CHECK_", env_nested_delimiter="__", extra="forbid", frozen=True
    )

    zenoh: Annotated[ZenohSettings, service_defaults(ZenohSettings.client())] = (
        ZenohSettings.client()
    )


def router_config(settings: RouterSettings) -> zenoh.Config:
    """The router's :class:`zenoh.Config`: ``config_path`` if given, completed by the zenoh
    settings (:func:`shared.transport.zenoh_config`: mode, endpoints, scouting, TLS).

    Raises:
        InputError: a mode other than router, no listen endpoint, or an unreadable config file.
    """
    import zenoh

    zs = settings.zenoh
    if zs.mode != "router":
        raise InputError("zenoh.mode", f"is {zs.mode!r}", "a router runs in mode 'router'")
    if not zs.listen:
        raise InputError("zenoh.listen", "is empty",
                         "give the endpoint sessions connect to, e.g. tcp/0.0.0.0:7447")
    if settings.config_path is None:
        cfg = zenoh.Config()
    else:
        try:
            cfg = zenoh.Config.from_file(str(settings.config_path))
        except Exception as exc:  # zenoh raises its own ZError for missing or malformed files
            raise InputError("config_path", f"{settings.config_path}: {exc}",
                             "pass a readable zenoh JSON5 configuration file") from None
    from shared.transport import zenoh_config
    from shared.zenoh_acl import secure_router_config

    zenoh_config(zs, base=cfg)
    if settings.users_file is not None:
        users = secure_router_config(cfg, users_file=settings.users_file,
                                     policy=settings.access)
        log.info("router: %d users; access control %s", len(users),
                 "on (deny by default)" if settings.access is not None else "off")
    return cfg


def run(*, settings: RouterSettings, stop: threading.Event | None = None) -> None:
    """Run the router until ``stop`` is set (or SIGTERM / Ctrl-C in the main thread)."""
    import zenoh

    from shared.transport import stop_on_signals

    stop = stop or threading.Event()
    stop_on_signals(stop)
    with zenoh.open(router_config(settings)) as session:
        log.info("zenoh router %s listening on %s", session.info.zid(),
                 ", ".join(settings.zenoh.listen))
        stop.wait()
    log.info("zenoh router stopped")


def check(
    *,
    connect: list[str],
    alive: Literal["bridge", "robot"] | None = None,
    robot_id: str = "amber3m-sim",
    experiment: str | None = None,
    timeout_s: float = 3.0,
    client: ZenohSettings | None = None,
) -> str:
    """Open a client session against the router and, if asked, find a liveliness token.

    Args:
        connect: the router's endpoints.
        alive: also require the liveliness token of this robot's bridge or controller.
        robot_id: the robot of ``alive``.
        experiment: also require an answer of this experiment service's state queryable.
        timeout_s: bound of the connection and of the liveliness query [s].
        client: credentials and TLS of the check's session (its endpoints are ``connect``);
            ``None`` = an anonymous session, which a locked-down router refuses.

    Returns:
        What was found, one line.

    Raises:
        ServiceUnavailableError: no router within ``timeout_s``, no such token, or no answer.
    """
    import zenoh

    from shared.transport import zenoh_config

    base = client or ZenohSettings.client(connect)
    cfg = zenoh_config(base.model_copy(update={"connect": connect}))
    cfg.insert_json5("connect/timeout_ms", json.dumps(int(timeout_s * 1000)))
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise ServiceUnavailableError(
            f"no zenoh router at {', '.join(connect)} within {timeout_s:g} s ({exc}). Fix: start "
            "gaitpref router there, or pass its endpoint with --connect"
        ) from None
    with session:
        routers = [str(z) for z in session.info.routers_zid()]
        found = f"router {', '.join(routers) or '?'} at {', '.join(connect)}"
        if alive is not None:
            key = keys.robot_key(robot_id, _ALIVE_LEAVES[alive])
            tokens = [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout_s)
                      if r.ok is not None]
            if not tokens:
                raise ServiceUnavailableError(
                    f"{found}: no liveliness token {key}. Fix: check that gaitpref "
                    f"{'bridge' if alive == 'bridge' else 'sim-robot (or the robot controller)'}"
                    f" runs for robot {robot_id} and connects to this router"
                )
            found += f": {tokens[0]} alive"
        if experiment is not None:
            key = keys.experiment_key(experiment, keys.EXPERIMENT_STATE_LEAF)
            if not any(r.ok is not None for r in session.get(key, timeout=timeout_s)):
                raise ServiceUnavailableError(
                    f"{found}: no answer on {key}. Fix: check that gaitpref experiment run "
                    f"--id {experiment} runs and connects to this router"
                )
            found += f": experiment {experiment} answers"
    return found


def router(
    listen: Annotated[
        list[str] | None,
        typer.Option("--listen", help="endpoint to listen on (repeat), e.g. tcp/0.0.0.0:7447"),
    ] = None,
    config_path: Annotated[
        Path | None, typer.Option("--config", help="zenoh JSON5 config (ACL, auth, TLS)")
    ] = None,
    check_only: Annotated[
        bool, typer.Option("--check", help="health check: open a client session, then exit")
    ] = False,
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="--check: the router's endpoint")
    ] = None,
    alive: Annotated[
        str | None,
        typer.Option("--alive", help="--check: also require the bridge's or robot's token"),
    ] = None,
    robot_id: Annotated[str, typer.Option("--robot-id", help="--check: robot of --alive")] = (
        "amber3m-sim"
    ),
    experiment: Annotated[
        str | None, typer.Option("--experiment", help="--check: also query this experiment")
    ] = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", min=0.1)] = 3.0,
) -> None:
    """Run the zenoh router every gaitpref session joins (until SIGTERM), or check it."""
    if check_only:
        if alive is not None and alive not in _ALIVE_LEAVES:
            raise InputError("--alive", f"is {alive!r}", "pass bridge or robot")
        typer.echo(check(connect=connect or [DEFAULT_ENDPOINT],
                         alive=cast(Literal["bridge", "robot"] | None, alive),
                         robot_id=robot_id, experiment=experiment, timeout_s=timeout_s,
                         client=build_settings(CheckSettings, {}).zenoh))
        return
    run_service(RouterSettings, run, given(zenoh={"listen": listen}, config_path=config_path))


def register(app: typer.Typer) -> None:
    """Add ``gaitpref router`` to the project's CLI."""
    app.command("router")(router)


def main(argv: list[str] | None = None) -> int:
    """``python -m services.local.router [--check ...]``: the command alone, without the CLI's
    other commands to import (health checks run often); the project's one error boundary
    (:class:`shared.cli.ExitStatus`: 0 = success, 2 = usage, 4 = router unavailable, ...)."""
    from shared.cli import run_app

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(router)
    return int(run_app(app, argv))


if __name__ == "__main__":
    sys.exit(main())
