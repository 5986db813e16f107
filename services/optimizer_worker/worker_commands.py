"""``gaitpref worker``: start a Celery optimizer worker on the solve queue.

Every option also comes from the environment (``GAITPREF_*``, see
:class:`services.optimizer_worker.settings.WorkerSettings`); the flags override it. Workers on
other machines join the same pool by pointing at the same broker URL.
"""

from __future__ import annotations

import os
import socket
import sys
from typing import Annotated

import typer

from services.optimizer_worker.settings import WorkerSettings
from shared.cli import build_settings, exit_commands, given
from shared.keys import SOLVE_QUEUE

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def worker_argv(settings: WorkerSettings, *, hostname: str | None = None) -> list[str]:
    """Arguments of ``celery worker`` for ``settings``."""
    name = hostname or f"gaitpref-{os.getpid()}@{socket.gethostname()}"
    return [
        "worker",
        "--loglevel", settings.worker_log_level,
        "--concurrency", str(settings.concurrency),
        "--queues", SOLVE_QUEUE,
        "--pool", "prefork",
        "--hostname", name,
        "--without-gossip",
        "--without-mingle",
    ]


def run(*, settings: WorkerSettings, hostname: str | None = None) -> None:
    """Start a worker in this process (blocks until it stops).

    Raises:
        InputError: an unsafe deployed profile (see :meth:`WorkerSettings.check_safe`).
    """
    for var in _THREAD_VARS:  # one BLAS/OpenMP thread per solver process, inherited by the pool
        os.environ[var] = "1"
    settings.check_safe()
    from services.optimizer_worker.celery_app import make_app

    app = make_app(settings)
    app.worker_main(argv=worker_argv(settings, hostname=hostname))


def worker(
    concurrency: Annotated[
        int | None,
        typer.Option("--concurrency", "-c", min=1, help="worker processes (default: cores)"),
    ] = None,
    broker: Annotated[
        str | None,
        typer.Option("--broker", help="broker URL, redis://[:password@]host:port/db or rediss://"),
    ] = None,
    result_backend: Annotated[
        str | None, typer.Option("--result-backend", help="result backend URL (default: broker)")
    ] = None,
    hostname: Annotated[
        str | None, typer.Option("--hostname", "-n", help="Celery node name")
    ] = None,
) -> None:
    """Start an optimizer worker: solves gaits from the queue until stopped (Ctrl-C)."""
    if any(os.environ.get(var) != "1" for var in _THREAD_VARS):
        # BLAS libraries read their thread count when first loaded, and the CLI may have loaded
        # them already: set one thread each (inherited by every pool process) and, when this
        # process was started for this command, start it afresh with its own command line, so
        # it runs again through the same entry point and error boundary.
        os.environ.update({var: "1" for var in _THREAD_VARS})
        if sys.argv[1:2] == ["worker"]:
            os.execv(sys.executable, [sys.executable, *sys.orig_argv[1:]])
    overrides = given(
        concurrency=concurrency, broker_url=broker, result_backend_url=result_backend
    )
    settings = build_settings(WorkerSettings, overrides)
    run(settings=settings, hostname=hostname)


def register(app: typer.Typer) -> None:
    """Add ``gaitpref worker`` to the project's CLI."""
    app.command("worker")(worker)


def main(argv: list[str] | None = None) -> None:
    """``python -m services.optimizer_worker.worker_commands``: the same command, standalone,
    inside the project's one error boundary."""
    exit_commands(register, argv, help="gaitpref optimizer worker.")


if __name__ == "__main__":
    main()
