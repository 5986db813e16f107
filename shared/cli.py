"""The one command-line error boundary of gaitpref: :class:`ExitStatus` and :func:`run_app`.

Every command (``gaitpref ...`` from :mod:`services.local.cli`, and the ``python -m`` module
entries of the services) runs inside :func:`run_app` or :func:`run_guarded`, which turn errors
into one line on stderr and an :class:`ExitStatus`:

* no error: ``OK`` (0);
* a click usage error (unknown option, a value of the wrong type): click's usage message,
  ``USAGE`` (2);
* :class:`~shared.errors.InputError`, or invalid settings (a pydantic ``ValidationError``, an
  environment value that does not parse): ``error: <field>: <problem>. Fix: <fix>`` naming the
  field and its environment variable, ``USAGE`` (2);
* :class:`~shared.errors.WorkFailedError` (a solve that did not converge, a trial that did not
  complete; the result is already printed): ``failed: ...``, ``FAILED`` (3);
* :class:`~shared.errors.ServiceUnavailableError` (Redis, a zenoh router, the workers):
  ``unavailable: ...``, ``UNAVAILABLE`` (4);
* any other :class:`~shared.errors.GaitprefError`: ``error: ...``, ``ERROR`` (1);
* Ctrl-C: ``INTERRUPTED`` (130). Any other exception is a bug and keeps its traceback.

It also holds what every command module shares around the boundary: :func:`given` (the options
a user gave, as settings overrides), :func:`configure_logging`, and the ``python -m`` entries
:func:`exit_commands` (a service's commands, standalone) and :func:`exit_service` (a service from
its environment settings, :func:`run_service`).

It lives in ``shared/`` because the services' own command modules raise these errors and their
``python -m`` entries use this boundary, and a service may not import the composition root.
"""

from __future__ import annotations

import enum
import logging
import sys
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, TypeVar

from shared.errors import GaitprefError, InputError, ServiceUnavailableError, WorkFailedError

if TYPE_CHECKING:
    import typer
    from pydantic import BaseModel, ValidationError
    from pydantic_settings import BaseSettings

S = TypeVar("S", bound="BaseSettings")


@enum.unique
class ExitStatus(enum.IntEnum):
    """Process exit statuses of every gaitpref command."""

    #: Done.
    OK = 0
    #: An error gaitpref did not classify (a bug or a broken environment).
    ERROR = 1
    #: Bad command line or configuration: usage errors, invalid values, invalid settings.
    USAGE = 2
    #: The work ran but did not succeed: a solve that did not converge, a failed trial.
    FAILED = 3
    #: A required service (Redis, a zenoh router, the workers) could not be reached in time.
    UNAVAILABLE = 4
    #: Stopped by Ctrl-C (128 + SIGINT, the shell's convention).
    INTERRUPTED = 130


def settings_error(exc: ValidationError, settings_cls: type[BaseSettings]) -> InputError:
    """The first error of ``exc`` (building ``settings_cls``) as one :class:`InputError` that
    names the field, its environment variable and the fix."""
    err = exc.errors()[0]
    loc = [str(p) for p in err.get("loc", ()) if not isinstance(p, int)]
    config = settings_cls.model_config
    prefix = str(config.get("env_prefix") or "")
    delimiter = str(config.get("env_nested_delimiter") or "__")
    field = ".".join(loc) or "settings"
    env = (prefix + delimiter.join(loc)).upper() if loc else f"{prefix}*"
    if loc and _is_model_field(settings_cls, loc):  # a nested model as a whole (e.g. zenoh)
        env += f"{delimiter}*"
    msg = str(err.get("msg", "invalid")).replace("\n", " ").removeprefix("Value error, ")
    problem, _, fix = msg.partition(" Fix: ")
    problem = problem.rstrip(".")
    if not fix:
        fix = f"set {env} (or the matching command-line option, see --help) to a valid value"
    else:
        fix = f"{fix} (environment {env} or the matching command-line option)"
    return InputError(f"{settings_cls.__name__}.{field}", problem, fix)


def _is_model_field(model: type[BaseModel], loc: list[str]) -> bool:
    """Whether the field at ``loc`` of ``model`` is itself a pydantic model."""
    from pydantic import BaseModel

    current: Any = model
    for name in loc:
        info = getattr(current, "model_fields", {}).get(name)
        if info is None:
            return False
        current = info.annotation
    return isinstance(current, type) and issubclass(current, BaseModel)


def build_settings(settings_cls: type[S], overrides: Mapping[str, Any] | None = None) -> S:
    """``settings_cls(**overrides)`` (the environment fills the rest).

    Raises:
        InputError: invalid settings, naming the field, its environment variable and the fix.
    """
    import re

    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    try:
        return settings_cls(**dict(overrides or {}))
    except ValidationError as exc:
        raise settings_error(exc, settings_cls) from None
    except SettingsError as exc:  # an environment value that does not parse (e.g. bad JSON)
        found = re.search(r'field "([^"]+)"', str(exc))
        name = found.group(1) if found else "settings"
        env = f"{settings_cls.model_config.get('env_prefix') or ''}{name}".upper()
        example = f"""e.g. {env}__CONNECT='["tcp/127.0.0.1:7447"]'""" if name == "zenoh" else (
            """e.g. '["a", "b"]' for a list""")
        raise InputError(
            f"{settings_cls.__name__}.{name}", f"its environment value does not parse ({exc})",
            f"set {env}* to valid JSON for lists and nested fields ({example})",
        ) from None


def _print(prefix: str, exc: BaseException) -> None:
    from rich.console import Console
    from rich.markup import escape

    Console(stderr=True, highlight=False, soft_wrap=True).print(
        f"[bold red]{prefix}:[/] {escape(str(exc))}"
    )


def run_guarded(body: Callable[[], object]) -> ExitStatus:
    """Run ``body()`` inside the error boundary; its :class:`ExitStatus` (``OK`` if it returns).

    A ``ValidationError`` that escapes a command (settings built without :func:`build_settings`)
    is printed as one line too; an error gaitpref did not raise on purpose keeps its traceback.
    """
    import typer
    from pydantic import ValidationError

    try:
        body()
    except InputError as exc:
        _print("error", exc)
        return ExitStatus.USAGE
    except WorkFailedError as exc:
        if str(exc):
            _print("failed", exc)
        return ExitStatus.FAILED
    except ServiceUnavailableError as exc:
        _print("unavailable", exc)
        return ExitStatus.UNAVAILABLE
    except GaitprefError as exc:
        _print("error", exc)
        return ExitStatus.ERROR
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err.get("loc", ())) or "<model>"
        _print("error", InputError(f"{exc.title}.{where}", str(err.get("msg")),
                                   "pass a valid value (see --help)"))
        return ExitStatus.USAGE
    except typer.Exit as exc:
        return _status(exc.exit_code)
    except (KeyboardInterrupt, typer.Abort):
        return ExitStatus.INTERRUPTED
    except typer.TyperException as exc:  # click's usage errors (typer vendors click)
        show = getattr(exc, "show", None)
        if show is not None:
            show(file=sys.stderr)
        else:
            _print("error", exc)
        return _status(exc.exit_code)
    return ExitStatus.OK


def _status(code: int | None) -> ExitStatus:
    try:
        return ExitStatus(code or 0)
    except ValueError:
        return ExitStatus.ERROR


def run_app(app: typer.Typer, argv: list[str] | None = None) -> ExitStatus:
    """Run a Typer ``app`` on ``argv`` (default ``sys.argv[1:]``) inside the error boundary."""
    outcome: dict[str, object] = {}

    def body() -> None:
        # without standalone mode click returns a command's value and raises its errors here
        outcome["rv"] = app(args=argv, standalone_mode=False)

    status = run_guarded(body)
    rv = outcome.get("rv")
    if status is ExitStatus.OK and isinstance(rv, int) and not isinstance(rv, bool) and rv:
        return _status(rv)
    return status


def exit_app(app: typer.Typer, argv: list[str] | None = None) -> None:
    """Run ``app`` with :func:`run_app` and exit the process with its status."""
    sys.exit(int(run_app(app, argv)))


def given(**options: Any) -> dict[str, Any]:
    """The command-line options the user gave (not None, not an empty list), as settings
    overrides; a nested options group (e.g. ``zenoh={"connect": [...]}``) is kept only if it
    holds a given option."""
    out: dict[str, Any] = {}
    for name, value in options.items():
        if isinstance(value, dict):
            value = given(**value) or None
        if value is not None and value != []:
            out[name] = value
    return out


def configure_logging(*, verbose: bool = False) -> None:
    """The log format of every gaitpref command and service: INFO, or DEBUG with ``verbose``."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


def exit_commands(
    register: Callable[[typer.Typer], None], argv: list[str] | None = None, *, help: str
) -> None:
    """A service's ``python -m <package>.commands`` entry: the commands ``register`` adds to
    ``gaitpref``, standalone as subcommands of one app described by ``help``, inside the error
    boundary (:func:`exit_app`)."""
    import typer

    cli = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    register(cli)

    def root() -> None:
        pass

    root.__doc__ = help
    cli.callback()(root)  # subcommands even when ``register`` adds only one
    exit_app(cli, argv)


def run_service(
    settings_cls: type[S], run: Callable[..., object], overrides: Mapping[str, Any] | None = None,
    *, verbose: bool = False,
) -> None:
    """Run a service: ``run(settings=...)`` with ``settings_cls`` built from ``overrides`` and
    the environment (:func:`build_settings`), after :func:`configure_logging`."""
    settings = build_settings(settings_cls, overrides)
    configure_logging(verbose=verbose)
    run(settings=settings)


def exit_service(settings_cls: type[S], run: Callable[..., object]) -> None:
    """A service's ``python -m`` module entry: :func:`run_service` from the environment alone,
    inside the error boundary; exits the process with the :class:`ExitStatus`."""
    sys.exit(int(run_guarded(lambda: run_service(settings_cls, run))))
