"""``gaitpref experiment run|show|schemas``, ``gaitpref prefer`` and ``gaitpref demo``.

* ``gaitpref experiment run --id EXP``: the experiment service (learner, solves on the workers,
  trials through the robot bridge, preferences over zenoh, everything stored in Redis; run it
  again with the same id to resume);
* ``gaitpref prefer --experiment EXP --iteration I --winner A|B|none``: the operator's client,
  publishes one preference and waits for the service's acknowledgement;
* ``gaitpref experiment show --id EXP``: the stored record (iterations, preferences, a*);
* ``gaitpref experiment schemas``: the key expressions and JSON schemas of the protocol;
* ``gaitpref demo``: the whole loop embedded (its own redis-server, one worker, bridge,
  simulated robot and operator), printing each iteration and a*.

Options also come from the environment (``GAITPREF_EXPERIMENT_*``, see
:class:`services.learner.experiment_settings.ExperimentSettings`); the flags override it.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from typing import Annotated, Any

import typer

from shared.errors import InputError

experiment_app = typer.Typer(
    name="experiment", help="Run and inspect preference experiments.", no_args_is_help=True,
    add_completion=False, pretty_exceptions_enable=False,
)


def _logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


@experiment_app.command("run")
def experiment_run(
    experiment_id: Annotated[str | None, typer.Option("--id", help="experiment id")] = None,
    redis_url: Annotated[str | None, typer.Option("--redis", help="Redis of the records")] = None,
    broker: Annotated[
        str | None, typer.Option("--broker", help="broker of the optimizer workers")
    ] = None,
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="zenoh endpoint (repeat)")
    ] = None,
    robot_id: Annotated[str | None, typer.Option("--robot-id")] = None,
    iterations: Annotated[
        int | None, typer.Option("--iterations", min=1, help="stop after this many")
    ] = None,
    n_per_iteration: Annotated[int | None, typer.Option("--n-per-iteration", min=2)] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="learner random seed")] = None,
    learner: Annotated[
        str | None, typer.Option("--learner", help="default or paper")
    ] = None,
    trial_steps: Annotated[int | None, typer.Option("--trial-steps", min=1)] = None,
    presolve_next: Annotated[
        bool | None,
        typer.Option("--presolve-next/--no-presolve-next",
                     help="pre-solve the next batch of every answer while the operator judges"),
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Run the experiment service (resumes the experiment if it is stored)."""
    from services.learner.experiment_node import run
    from services.learner.experiment_settings import ExperimentSettings

    overrides: dict[str, Any] = {}
    for name, value in (
        ("experiment_id", experiment_id), ("redis_url", redis_url), ("broker_url", broker),
        ("robot_id", robot_id), ("max_iterations", iterations),
        ("n_per_iteration", n_per_iteration), ("random_seed", seed), ("learner", learner),
        ("trial_steps", trial_steps), ("presolve_next", presolve_next),
    ):
        if value is not None:
            overrides[name] = value
    if connect:
        overrides["connect"] = connect
    settings = _settings(ExperimentSettings, overrides)
    _logging(verbose)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        record = run(settings=settings, stop=stop)
    except KeyboardInterrupt:
        return
    typer.echo(
        f"experiment {record.experiment_id}: {record.status}, {record.iterations_done} "
        f"iterations told, a* = {record.a_star_history[-1] if record.a_star_history else None}"
    )


def _settings(cls: Any, overrides: dict[str, Any]) -> Any:
    from pydantic import ValidationError

    try:
        return cls(**overrides)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err.get("loc", ())) or "settings"
        raise InputError(field, str(err.get("msg")), "see gaitpref experiment run --help") from None


@experiment_app.command("show")
def experiment_show(
    experiment_id: Annotated[str, typer.Option("--id", help="experiment id")],
    redis_url: Annotated[str, typer.Option("--redis")] = "redis://127.0.0.1:6379/0",
    as_json: Annotated[bool, typer.Option("--json", help="the whole record as JSON")] = False,
) -> None:
    """Print a stored experiment: each iteration's gaits, trials, preference and a*."""
    from services.learner.experiment_store import ExperimentStore

    record = ExperimentStore.from_url(redis_url).load(experiment_id)
    if record is None:
        raise InputError("--id", f"no experiment {experiment_id!r} in {redis_url}",
                         "pass the id given to gaitpref experiment run")
    if as_json:
        typer.echo(record.model_dump_json(indent=2))
        return
    typer.echo(f"experiment {record.experiment_id} ({record.status}, revision "
               f"{record.revision}): {record.iterations_done} iterations told")
    for it in record.iterations:
        slots = "; ".join(
            f"{t.slot} {t.status}" + (f" {t.summary.steps_taken} steps" if t.summary else "")
            for t in it.trials
        )
        pref = ""
        if it.preference is not None:
            pref = ("no preference" if it.preference.no_preference else ", ".join(
                f"{p.winner}>{p.loser}" for p in it.preference.pairs))
        elif it.told is not None and it.told.automatic:
            pref = "automatic"
        typer.echo(f"  {it.iteration}: {it.phase}; {slots}; {pref}; a* = {it.a_star}")


@experiment_app.command("schemas")
def experiment_schemas() -> None:
    """Print the experiment key expressions and the JSON schema of every payload."""
    from shared import keys
    from shared.schemas.experiment import JSON_SCHEMAS

    out = {
        "key_expressions": {
            leaf: f"{keys.EXPERIMENTS_PREFIX}/<experiment_id>/{leaf}"
            for leaf in keys.EXPERIMENT_LEAVES
        },
        "schemas": {m.__name__: m.model_json_schema() for m in JSON_SCHEMAS},
    }
    typer.echo(json.dumps(out, indent=2))


def prefer(
    experiment: Annotated[str, typer.Option("--experiment", help="experiment id")],
    iteration: Annotated[int, typer.Option("--iteration", min=0, help="iteration answered")],
    winner: Annotated[str, typer.Option("--winner", help="slot letter (A, B, ...) or none")],
    loser: Annotated[
        list[str] | None,
        typer.Option("--loser", help="slot that lost (repeat); default: every other slot"),
    ] = None,
    reason: Annotated[str, typer.Option("--reason", help="why (kept with the record)")] = "",
    operator: Annotated[str, typer.Option("--operator", help="who answers")] = "",
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="zenoh endpoint (repeat)")
    ] = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", min=0.1)] = 10.0,
) -> None:
    """Send one preference to a running experiment and wait for its acknowledgement."""
    from services.learner.experiment_node import ExperimentClient
    from services.robot_bridge.settings import ZenohSettings
    from services.robot_bridge.transport import open_session
    from shared.schemas.experiment import Preference

    w = winner.strip().upper()
    losers = [s.strip().upper() for s in loser] if loser else None
    if w == "NONE" and losers:
        raise InputError("--loser", "given with --winner none", "drop --loser, or name the winner")
    if w != "NONE" and not (len(w) == 1 and w.isalpha()):
        raise InputError("--winner", f"is {winner!r}", "pass a slot letter (A, B, ...) or none")
    for lo in losers or []:
        if not (len(lo) == 1 and lo.isalpha()) or lo == w:
            raise InputError("--loser", f"is {lo!r}",
                             "pass a slot letter other than the winner's (A, B, ...)")
    zs = ZenohSettings(mode="client", connect=connect or ["tcp/127.0.0.1:7447"])
    with open_session(zs) as session, ExperimentClient(session, experiment) as client:
        fields: dict[str, Any]
        if w == "NONE":
            fields = {"no_preference": True}
        else:
            if losers is None:
                state = client.query_state(timeout_s=timeout_s)
                if state is None:
                    raise InputError(
                        "--loser", "the service did not answer the state query",
                        "name the loser with --loser, or check --connect",
                    )
                losers = [s for s in (state.judge or [x.slot for x in state.slots]) if s != w]
                if state.iteration != iteration:
                    typer.echo(f"note: the experiment is at iteration {state.iteration}",
                               err=True)
            fields = {"pairs": [{"winner": w, "loser": lo} for lo in losers]}
        try:
            pref = Preference(experiment_id=experiment, iteration=iteration, reason=reason,
                              operator=operator, **fields)
        except ValueError as exc:
            raise InputError("--winner/--loser", str(exc).splitlines()[-1],
                             "use slot letters of the prompt (e.g. --winner B) or none"
                             ) from None
        ack = client.prefer(pref, timeout_s=timeout_s)
    typer.echo(ack.model_dump_json(indent=2))
    if not ack.accepted:
        err = ack.error
        assert err is not None
        raise InputError(err.field, err.problem, err.fix)


def demo(
    iterations: Annotated[int, typer.Option("--iterations", min=1)] = 3,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    trial_steps: Annotated[int, typer.Option("--trial-steps", min=1)] = 10,
    real_time_factor: Annotated[
        float, typer.Option("--real-time-factor", min=0.0, help="0 = as fast as possible")
    ] = 0.0,
    operator_delay_s: Annotated[
        float, typer.Option("--operator-delay-s", min=0.0, help="time the operator judges [s]")
    ] = 0.0,
    presolve_next: Annotated[
        bool, typer.Option("--presolve-next/--no-presolve-next",
                           help="pre-solve the next batch of every answer while judging")
    ] = False,
) -> None:
    """Run the whole loop embedded: redis-server, a worker, bridge, robot, operator."""
    from services.learner.experiment_demo import run_demo

    logging.basicConfig(level=logging.WARNING)
    run_demo(iterations=iterations, random_seed=seed, trial_steps=trial_steps,
             real_time_factor=real_time_factor, operator_delay_s=operator_delay_s,
             presolve_next=presolve_next, echo=typer.echo)


def register(app: typer.Typer) -> None:
    """Add ``gaitpref experiment ...``, ``gaitpref prefer`` and ``gaitpref demo``."""
    app.add_typer(experiment_app, name="experiment")
    app.command("prefer")(prefer)
    app.command("demo")(demo)


def main() -> None:
    """``python -m services.learner.commands``: the same commands, standalone, with the
    project's error boundary."""
    import sys

    from rich.console import Console

    from shared.errors import GaitprefError, ServiceUnavailableError

    cli = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    register(cli)
    stderr = Console(stderr=True)
    try:
        cli(standalone_mode=False)
    except InputError as exc:
        stderr.print(f"[bold red]error:[/] {exc}")
        sys.exit(2)
    except ServiceUnavailableError as exc:
        stderr.print(f"[bold red]unavailable:[/] {exc}")
        sys.exit(4)
    except GaitprefError as exc:
        stderr.print(f"[bold red]error:[/] {exc}")
        sys.exit(1)
    except typer.Exit as exc:
        sys.exit(int(exc.exit_code))
    except Exception as exc:
        import click

        if isinstance(exc, click.ClickException):
            exc.show(file=sys.stderr)
            sys.exit(2)
        raise


if __name__ == "__main__":
    main()
