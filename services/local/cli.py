"""The ``gaitpref`` command line: every service's commands in one Typer app, one error boundary.

Each service contributes its commands from its own ``commands`` module, and the composition
roots of :mod:`services.local` (``demo``, ``router``) theirs; this module only wires them into
one app and runs it inside the error boundary of :mod:`shared.cli` (:class:`ExitStatus`, one
line on stderr per error, click's usage message and exit 2 for usage errors).
"""

from __future__ import annotations

import sys

import typer

from shared.cli import ExitStatus, run_app

__all__ = ["ExitStatus", "app", "cli", "main"]

app = typer.Typer(
    name="gaitpref",
    help="Preference-based HZD gait tuning for bipedal robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


_registered = False


def _register() -> None:
    """Add every command to :data:`app` (once per process)."""
    global _registered
    if _registered:
        return
    _registered = True
    from services.learner import commands as learner_commands
    from services.learner import report_commands
    from services.local import demo, router
    from services.optimizer_worker import commands as optimizer_commands
    from services.optimizer_worker import worker_commands
    from services.robot_bridge import commands as bridge_commands

    optimizer_commands.register(app)
    worker_commands.register(app)
    bridge_commands.register(app)
    learner_commands.register(app)
    report_commands.register(app)
    demo.register(app)
    router.register(app)


def main(argv: list[str] | None = None) -> ExitStatus:
    """Run ``gaitpref`` on ``argv`` (default ``sys.argv[1:]``); its :class:`ExitStatus`."""
    _register()
    return run_app(app, argv)


def cli() -> None:
    """Console-script entry: exit with the status of :func:`main`."""
    sys.exit(int(main()))


if __name__ == "__main__":
    cli()
