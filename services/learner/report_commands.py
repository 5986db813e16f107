"""``gaitpref report --experiment ID --out DIR``: the experiment's report from its stored record.

A thin layer over :func:`services.learner.report.write_report`: reads the
:class:`~shared.schemas.experiment.ExperimentRecord` and the recorded telemetry of its trials
(:func:`services.learner.telemetry_recorder.load_recorded`) from the experiment store (the
settings' Redis, ``GAITPREF_EXPERIMENT_REDIS__*``, or ``--redis``; the read-only ``operator``
Redis user may run it: ``GET``, ``SMEMBERS``, ``LRANGE``) and writes the PNGs and
``index.html`` into ``--out``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from shared.cli import build_settings, exit_commands
from shared.errors import InputError


def report(
    experiment: Annotated[str, typer.Option("--experiment", help="experiment id")],
    out: Annotated[Path, typer.Option("--out", help="directory of the PNGs and index.html")],
    redis_url: Annotated[
        str | None,
        typer.Option("--redis", help="Redis of the records (default: the experiment settings')"),
    ] = None,
) -> None:
    """Write an experiment's report: posterior, phase portraits, a*, trials, failed actions."""
    from services.learner.experiment_settings import ExperimentSettings
    from services.learner.experiment_store import ExperimentStore
    from services.learner.report import write_report
    from services.learner.telemetry_recorder import load_recorded

    if out.exists() and not out.is_dir():
        raise InputError("--out", f"{out} is a file", "pass a directory (it is created)")
    if redis_url is None:  # the settings' Redis, with its password and TLS
        redis = build_settings(ExperimentSettings).redis
        redis_url, store = redis.url, ExperimentStore.from_settings(redis)
    else:
        store = ExperimentStore.from_url(redis_url)
    # the index first: an unknown id is a usage error, not a lost record
    record = store.load(experiment) if experiment in store.ids() else None
    if record is None:
        raise InputError("--experiment", f"no experiment {experiment!r} in {redis_url}",
                         "pass the id given to gaitpref experiment run")
    telemetry = load_recorded(store, experiment)
    files = write_report(record, out, telemetry=telemetry)
    for path in files.paths:
        typer.echo(str(path))
    typer.echo(f"report of {experiment} ({record.iterations_done} iterations, telemetry of "
               f"{len(telemetry)} trials) written to {files.index}")


def register(app: typer.Typer) -> None:
    """Add ``gaitpref report``."""
    app.command("report")(report)


def main(argv: list[str] | None = None) -> None:
    """``python -m services.learner.report_commands``: the same command, standalone."""
    exit_commands(register, argv, help="gaitpref experiment reports.")


if __name__ == "__main__":
    main()
