"""The ``gaitpref`` command line: one error boundary, exit statuses, diagnostics on stderr.

Each service contributes its commands from its own ``commands`` module; this module only wires
them into one Typer app and maps errors to exit statuses.
"""

from __future__ import annotations

import enum
import sys

import typer
from rich.console import Console

from shared.errors import GaitprefError, InputError, ServiceUnavailableError


class ExitStatus(enum.IntEnum):
    """Process exit statuses of ``gaitpref``."""

    SUCCESS = 0
    ERROR = 1
    BAD_INPUT = 2
    SOLVE_FAILED = 3
    UNAVAILABLE = 4
    INTERRUPTED = 130


app = typer.Typer(
    name="gaitpref",
    help="Preference-based HZD gait tuning for bipedal robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


_registered = False


def _register() -> None:
    """Add every service's commands to :data:`app` (once per process)."""
    global _registered
    if _registered:
        return
    _registered = True
    from services.optimizer_worker import commands as optimizer_commands

    optimizer_commands.register(app)
    from services.optimizer_worker import worker_commands

    worker_commands.register(app)
    from services.robot_bridge import commands as bridge_commands

    bridge_commands.register(app)
    from services.learner import commands as learner_commands

    learner_commands.register(app)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns (and exits with) an :class:`ExitStatus`."""
    stderr = Console(stderr=True)
    _register()
    try:
        # without standalone mode, click returns a command's exit code instead of exiting
        rv = app(args=argv, standalone_mode=False)
    except InputError as exc:
        stderr.print(f"[bold red]error:[/] {exc}")
        return ExitStatus.BAD_INPUT
    except ServiceUnavailableError as exc:
        stderr.print(f"[bold red]unavailable:[/] {exc}")
        return ExitStatus.UNAVAILABLE
    except GaitprefError as exc:
        stderr.print(f"[bold red]error:[/] {exc}")
        return ExitStatus.ERROR
    except typer.Exit as exc:
        return int(exc.exit_code)
    except KeyboardInterrupt:
        return ExitStatus.INTERRUPTED
    except Exception as exc:  # click usage errors and the like
        import click

        if isinstance(exc, click.ClickException):
            exc.show(file=sys.stderr)
            return ExitStatus.BAD_INPUT
        raise
    if isinstance(rv, int) and rv != 0:
        return rv
    return ExitStatus.SUCCESS


def cli() -> None:
    """Console-script entry: exit with the status of :func:`main`."""
    sys.exit(int(main()))


if __name__ == "__main__":
    cli()
