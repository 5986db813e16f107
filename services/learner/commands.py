"""``gaitpref experiment run|show|list|status|export|schemas``, ``gaitpref prefer`` and
``gaitpref operate``.

* ``gaitpref experiment run --id EXP``: the experiment service (learner, solves on the workers,
  trials through the robot bridge, preferences over zenoh, everything stored in Redis; run it
  again with the same id to resume);
* ``gaitpref prefer --experiment EXP --iteration I --winner A|B|none``: the operator's client,
  publishes one preference and waits for the service's acknowledgement;
* ``gaitpref undo --experiment EXP [--iteration I]``: undo the last answer (preference, label
  or suggestion); ``gaitpref label --experiment EXP --iteration I --slot A --level 1..5``: an
  ordinal rating of a walked gait; ``gaitpref suggest --experiment EXP --iteration I --slot A
  --dimension velocity_mps --direction +1|-1``: a coactive suggestion (same key, same acks);
* ``gaitpref experiment show --id EXP``: the stored record (iterations, preferences, a*);
* ``gaitpref experiment list`` / ``status [ID ...]``: every stored experiment in one line
  (status, iterations told, current iteration and phase, a*), and per experiment its robot,
  operators and last answer;
* ``gaitpref experiment export ID --format json|npz``: every action, gait, trial summary,
  answer and a*, and the posterior (:mod:`services.learner.export`);
* ``gaitpref experiment schemas``: the key expressions and JSON schemas of the protocol;
* ``gaitpref operate --experiment EXP``: the operator's full-screen console
  (:mod:`services.learner.console`).

``gaitpref demo`` (the whole loop embedded) is a composition root: :mod:`services.local.demo`.

Options also come from the environment (``GAITPREF_EXPERIMENT_*``, zenoh endpoints as
``GAITPREF_EXPERIMENT_ZENOH__CONNECT``, see
:class:`services.learner.experiment_settings.ExperimentSettings`); the flags override it, and
the client commands (``show``, ``prefer``) take their defaults from the same settings.
"""

from __future__ import annotations

import json
import signal
import threading
from typing import Annotated, Any

import typer

from shared.cli import build_settings, configure_logging, exit_commands, given
from shared.errors import InputError

experiment_app = typer.Typer(
    name="experiment", help="Run and inspect preference experiments.", no_args_is_help=True,
    add_completion=False, pretty_exceptions_enable=False,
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
                     help="pre-solve the next batch of every possible answer (default: on)"),
    ] = None,
    feasibility_map: Annotated[
        bool | None,
        typer.Option("--feasibility-map/--no-feasibility-map",
                     help="a new experiment leaves out the actions gaitpref precompute found "
                     "infeasible (default: on)"),
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Run the experiment service (resumes the experiment if it is stored)."""
    from services.learner.experiment_node import run
    from services.learner.experiment_settings import ExperimentSettings

    overrides = given(
        experiment_id=experiment_id, redis_url=redis_url, broker_url=broker, robot_id=robot_id,
        max_iterations=iterations, n_per_iteration=n_per_iteration, random_seed=seed,
        learner=learner, trial_steps=trial_steps, presolve_next=presolve_next,
        use_feasibility_map=feasibility_map, zenoh={"connect": connect},
    )
    settings = build_settings(ExperimentSettings, overrides)
    configure_logging(verbose=verbose)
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


@experiment_app.command("show")
def experiment_show(
    experiment_id: Annotated[str, typer.Option("--id", help="experiment id")],
    redis_url: Annotated[
        str | None,
        typer.Option("--redis", help="Redis of the records (default: the experiment settings')"),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="the whole record as JSON")] = False,
) -> None:
    """Print a stored experiment: each iteration's gaits, trials, preference and a*."""
    record = _load_record(experiment_id, redis_url, field="--id")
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


RedisOption = Annotated[
    str | None,
    typer.Option("--redis", help="Redis of the records (default: the experiment settings')"),
]


def _open_store(redis_url: str | None) -> tuple[Any, str]:
    """The experiment store of ``redis_url`` (None: the settings' Redis, with its password
    and TLS) and where it is, for messages."""
    from services.learner.experiment_settings import ExperimentSettings
    from services.learner.experiment_store import ExperimentStore

    if redis_url is None:
        redis = build_settings(ExperimentSettings).redis
        return ExperimentStore.from_settings(redis), redis.url
    return ExperimentStore.from_url(redis_url), redis_url


def _load_record(experiment_id: str, redis_url: str | None, *, field: str) -> Any:
    """The stored record of ``experiment_id``, or :class:`InputError` naming ``field``."""
    store, where = _open_store(redis_url)
    record = store.load(experiment_id)
    if record is None:
        known = store.ids()
        hint = f" (stored: {', '.join(known[:10])}{' ...' if len(known) > 10 else ''})" \
            if known else ""
        raise InputError(field, f"no experiment {experiment_id!r} in {where}{hint}",
                         "pass the id given to gaitpref experiment run "
                         "(gaitpref experiment list shows them)")
    return record


def status_line(record: Any) -> str:
    """One experiment in one line: status, iterations told, current iteration and phase, what
    it waits for, ``a*`` (``gaitpref experiment list`` and ``status``)."""
    cur = record.current
    its = f"{record.iterations_done}"
    if record.config.max_iterations is not None:
        its += f"/{record.config.max_iterations}"
    where = "no iteration yet"
    if cur is not None:
        where = f"iteration {cur.iteration} {cur.phase}"
        if cur.phase == "awaiting_preference":
            walked = [t.slot for t in cur.trials if t.walked]
            where += f" (judge {', '.join(walked)})"
    a_star = record.a_star_history[-1] if record.a_star_history else None
    a_txt = "-" if a_star is None else "[" + ", ".join(f"{x:.3g}" for x in a_star) + "]"
    return (f"{record.experiment_id}: {record.status}, {its} iterations told, {where}, "
            f"a* {a_txt}")


@experiment_app.command("list")
def experiment_list(
    redis_url: RedisOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="one JSON object per experiment")
                       ] = False,
) -> None:
    """List the stored experiments, one line each (status, iterations, phase, a*)."""
    store, where = _open_store(redis_url)
    ids = store.ids()
    if not ids and not as_json:
        typer.echo(f"no experiments in {where}")
        return
    out = []
    for eid in ids:
        record = store.load(eid)
        if record is None:  # deleted between the two reads
            continue
        if as_json:
            out.append(_status_json(record))
        else:
            typer.echo(status_line(record))
    if as_json:
        typer.echo(json.dumps(out, indent=2))


def _status_json(record: Any) -> dict[str, Any]:
    cur = record.current
    operators = sorted({it.preference.operator for it in record.iterations
                        if it.preference is not None and it.preference.operator})
    return {
        "experiment_id": record.experiment_id, "status": record.status,
        "iterations_done": record.iterations_done,
        "max_iterations": record.config.max_iterations,
        "iteration": None if cur is None else cur.iteration,
        "phase": None if cur is None else cur.phase,
        "robot_id": record.config.robot_id, "operators": operators,
        "a_star": record.a_star_history[-1] if record.a_star_history else None,
        "updated_at_unix_s": record.updated_at_unix_s,
    }


@experiment_app.command("status")
def experiment_status(
    experiment_ids: Annotated[
        list[str] | None, typer.Argument(help="experiment ids (default: every stored one)")
    ] = None,
    redis_url: RedisOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="JSON")] = False,
) -> None:
    """The status of each experiment: its line, robot, operators and last answer."""
    store, _ = _open_store(redis_url)
    ids = experiment_ids or store.ids()
    records = [_load_record(eid, redis_url, field="EXPERIMENT_IDS") for eid in ids]
    if as_json:
        typer.echo(json.dumps([_status_json(r) for r in records], indent=2))
        return
    for record in records:
        info = _status_json(record)
        typer.echo(status_line(record))
        typer.echo(f"  robot {info['robot_id']}; operators "
                   f"{', '.join(info['operators']) or '-'}")
        answered = [it for it in record.iterations if it.preference is not None]
        if answered:
            last = answered[-1]
            pref = last.preference
            what = "no preference" if pref.no_preference else ", ".join(
                f"{p.winner}>{p.loser}" for p in pref.pairs)
            typer.echo(f"  last answer: iteration {last.iteration}: {what}"
                       + (f" by {pref.operator}" if pref.operator else ""))


@experiment_app.command("export")
def experiment_export(
    experiment_id: Annotated[str, typer.Argument(help="experiment id")],
    fmt: Annotated[str, typer.Option("--format", help="json or npz")] = "json",
    out: Annotated[
        str | None, typer.Option("--out", help="file to write (default: <id>.<format>; - = "
                                 "stdout, json only)")
    ] = None,
    redis_url: RedisOption = None,
    with_gaits: Annotated[
        bool, typer.Option("--gaits/--no-gaits", help="read each solved gait and its "
                           "certificate from the workers' gait cache (default: on)")
    ] = True,
    cache_redis: Annotated[
        str | None, typer.Option("--cache-redis", help="Redis of the gait cache (default: the "
                                 "experiment settings' optimizer cache)")
    ] = None,
) -> None:
    """Export every action, gait, trial summary, answer, a* and the posterior of one
    experiment (schema: shared/schemas/export.py)."""
    import time
    from pathlib import Path

    from services.learner.export import (
        EXPORT_FORMATS,
        build_export,
        gait_ids,
        write_export,
    )

    if fmt not in EXPORT_FORMATS:
        raise InputError("--format", f"is {fmt!r}", f"pass one of {', '.join(EXPORT_FORMATS)}")
    if out == "-" and fmt != "json":
        raise InputError("--out", "is - (stdout) with --format npz",
                         "name a file for npz, or use --format json")
    record = _load_record(experiment_id, redis_url, field="EXPERIMENT_ID")
    gaits: dict[str, Any] = {}
    ids = gait_ids(record)
    if with_gaits and ids:
        gaits = _read_gait_cache(ids, cache_redis)
        if len(gaits) < len(ids):
            typer.echo(f"note: {len(ids) - len(gaits)} of {len(ids)} gaits are not in the gait "
                       "cache (expired or another cache); their trials are exported without "
                       "them", err=True)
    export = build_export(record, now_unix_s=time.time(), gaits=gaits)
    if out == "-":
        typer.echo(export.model_dump_json(indent=2))
        return
    path = Path(out or f"{experiment_id}.{fmt}")
    write_export(export, path, fmt=fmt)
    typer.echo(f"experiment {experiment_id}: {len(export.entries)} entries "
               f"({', '.join(f'{len(export.of_kind(k))} {k}' for k in _kinds(export))}) "
               f"written to {path}")


def _read_gait_cache(ids: list[str], cache_redis: str | None) -> dict[str, Any]:
    """The cached gaits of ``ids`` (``export --gaits``).

    Raises:
        ServiceUnavailableError: the cache's Redis is unreachable (with the fix).
    """
    from services.learner.experiment_settings import ExperimentSettings
    from services.learner.export import read_gaits
    from services.optimizer_worker.client import gait_cache
    from services.optimizer_worker.settings import OptimizerClientSettings
    from shared.errors import ServiceUnavailableError
    from shared.redis_client import TRANSIENT_REDIS_ERRORS, RedisSettings

    if cache_redis is None:
        optimizer = build_settings(ExperimentSettings).optimizer
    else:
        optimizer = OptimizerClientSettings(redis=RedisSettings(url=cache_redis))
    try:
        return read_gaits(gait_cache(optimizer), ids)
    except TRANSIENT_REDIS_ERRORS as exc:
        raise ServiceUnavailableError(
            f"gait cache ({optimizer.resolved_cache_url}): unreachable ({exc}). Fix: pass "
            "--cache-redis, or --no-gaits to export without the gaits") from exc


def _kinds(export: Any) -> list[str]:
    seen: list[str] = []
    for e in export.entries:
        if e.kind not in seen:
            seen.append(e.kind)
    return seen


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
        list[str] | None,
        typer.Option("--connect", help="zenoh endpoint (repeat; default: the experiment "
                     "settings')"),
    ] = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", min=0.1)] = 10.0,
    wait_s: Annotated[
        float, typer.Option("--wait-s", min=0.0,
                            help="first wait this long for the prompt of --iteration")
    ] = 0.0,
) -> None:
    """Send one preference to a running experiment and wait for its acknowledgement."""
    from services.learner.experiment_node import ExperimentClient
    from services.learner.experiment_settings import ExperimentSettings
    from shared.schemas.experiment import Preference
    from shared.transport import open_session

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
    zs = build_settings(ExperimentSettings, given(zenoh={"connect": connect})).zenoh
    # authenticated as operator-<name> (GAITPREF_EXPERIMENT_ZENOH__USERNAME): send on that
    # operator's own key, the one a locked-down router lets it publish on
    from shared.zenoh_acl import OPERATOR_USER_PREFIX

    as_operator = None
    if zs.username is not None and zs.username.startswith(OPERATOR_USER_PREFIX):
        as_operator = zs.username.removeprefix(OPERATOR_USER_PREFIX)
        if operator not in ("", as_operator):
            raise InputError("--operator", f"is {operator!r} but this session authenticates "
                             f"as {zs.username!r}", f"drop --operator or pass {as_operator!r}")
    with open_session(zs) as session, \
            ExperimentClient(session, experiment, operator=as_operator) as client:
        if wait_s > 0:
            _wait_for_prompt(client, iteration, wait_s=wait_s)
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


ConnectOption = Annotated[
    list[str] | None,
    typer.Option("--connect", help="zenoh endpoint (repeat; default: the experiment settings')"),
]


def _send_operator_message(make: Any, *, connect: list[str] | None, operator: str,
                           timeout_s: float, wait_s: float = 0.0,
                           iteration: int | None = None) -> None:
    """Open a session as the operator, send ``make(operator)``'s message, print the ack (a
    rejection raises with the service's field and fix)."""
    from services.learner.experiment_node import ExperimentClient
    from services.learner.experiment_settings import ExperimentSettings
    from services.learner.operator_client import send_message
    from shared.transport import open_session

    zs = build_settings(ExperimentSettings, given(zenoh={"connect": connect})).zenoh
    as_operator = _operator_identity(zs, operator)  # its own preference/<operator> key
    msg = make(as_operator or "")
    with open_session(zs) as session, \
            ExperimentClient(session, msg.experiment_id, operator=as_operator) as client:
        if wait_s > 0 and iteration is not None:
            _wait_for_prompt(client, iteration, wait_s=wait_s)
        ack = send_message(client, msg, timeout_s=timeout_s)
    typer.echo(ack.model_dump_json(indent=2))
    if not ack.accepted:
        err = ack.error
        assert err is not None
        raise InputError(err.field, err.problem, err.fix)


def undo(
    experiment: Annotated[str, typer.Option("--experiment", help="experiment id")],
    iteration: Annotated[
        int | None,
        typer.Option("--iteration", min=0, help="the iteration whose answer you mean to undo "
                     "(a guard: refused if the last answer is another one's)"),
    ] = None,
    reason: Annotated[str, typer.Option("--reason", help="why (kept with the record)")] = "",
    operator: Annotated[str, typer.Option("--operator", help="who undoes")] = "",
    connect: ConnectOption = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", min=0.1)] = 10.0,
) -> None:
    """Undo the last answer (preference, label or suggestion) of a running experiment.

    The learner is rebuilt exactly as a replay of its log without that answer; the record keeps
    the undone answer and the undo (who, when, why). An iteration's preference undone after
    the next batch was proposed: that batch is archived, the iteration awaits its answer again.
    """
    from shared.schemas.experiment import Undo

    _send_operator_message(
        lambda who: Undo(experiment_id=experiment, iteration=iteration, reason=reason,
                         operator=who),
        connect=connect, operator=operator, timeout_s=timeout_s)


def label(
    experiment: Annotated[str, typer.Option("--experiment", help="experiment id")],
    iteration: Annotated[int, typer.Option("--iteration", min=0,
                                           help="the gait's iteration (current or last)")],
    slot: Annotated[str, typer.Option("--slot", help="the gait's slot letter (A, B, ...)")],
    level: Annotated[int, typer.Option("--level", min=1, max=5,
                                       help="1 (bad) .. 5 (good)")],
    reason: Annotated[str, typer.Option("--reason", help="why (kept with the record)")] = "",
    operator: Annotated[str, typer.Option("--operator", help="who rates")] = "",
    connect: ConnectOption = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", min=0.1)] = 10.0,
) -> None:
    """Rate a gait that walked on the ordinal scale 1 (bad) .. 5 (good)."""
    from shared.schemas.experiment import Label

    slot_ = _slot_option(slot)
    _send_operator_message(
        lambda who: Label(experiment_id=experiment, iteration=iteration, slot=slot_,
                          level=level, reason=reason, operator=who),
        connect=connect, operator=operator, timeout_s=timeout_s)


def suggest(
    experiment: Annotated[str, typer.Option("--experiment", help="experiment id")],
    iteration: Annotated[int, typer.Option("--iteration", min=0,
                                           help="the gait's iteration (current or last)")],
    slot: Annotated[str, typer.Option("--slot", help="the gait's slot letter (A, B, ...)")],
    dimension: Annotated[str, typer.Option("--dimension",
                                           help="action parameter, e.g. velocity_mps")],
    direction: Annotated[str, typer.Option("--direction", help="+1 (more) or -1 (less)")],
    reason: Annotated[str, typer.Option("--reason", help="why (kept with the record)")] = "",
    operator: Annotated[str, typer.Option("--operator", help="who suggests")] = "",
    connect: ConnectOption = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", min=0.1)] = 10.0,
) -> None:
    """A coactive suggestion: this gait, one grid step more (+1) or less (-1) of a parameter
    ("a bit faster"); the learner takes the neighbour as preferred to the walked gait."""
    from shared.schemas.experiment import Suggestion

    d = {"+1": 1, "1": 1, "+": 1, "-1": -1, "-": -1}.get(direction.strip())
    if d is None:
        raise InputError("--direction", f"is {direction!r}", "pass +1 (more) or -1 (less)")
    slot_ = _slot_option(slot)
    _send_operator_message(
        lambda who: Suggestion(experiment_id=experiment, iteration=iteration, slot=slot_,
                               dimension=dimension, direction=d, reason=reason, operator=who),
        connect=connect, operator=operator, timeout_s=timeout_s)


def _slot_option(slot: str) -> str:
    s = slot.strip().upper()
    if not (len(s) == 1 and s.isalpha()):
        raise InputError("--slot", f"is {slot!r}", "pass a slot letter (A, B, ...)")
    return s


def _wait_for_prompt(client: Any, iteration: int, *, wait_s: float) -> None:
    """Block until the experiment asks for the preference of ``iteration`` (``prefer --wait-s``).

    Raises:
        InputError: the experiment went past ``iteration`` without asking (told automatically,
            fewer than two gaits walked) or ended.
        ServiceUnavailableError: no such state within ``wait_s``.
    """
    def settles(s: Any) -> bool:
        return s.iteration > iteration or s.phase in ("finished", "stopped") or (
            s.iteration == iteration and s.phase == "awaiting_preference")

    state = client.query_state(timeout_s=min(wait_s, 5.0))
    if state is None or not settles(state):
        state = client.wait_state(settles, timeout_s=wait_s)
    if state.iteration != iteration or state.phase != "awaiting_preference":
        raise InputError("--iteration", f"iteration {iteration} needs no answer: the experiment "
                         f"is at iteration {state.iteration} ({state.phase})",
                         "answer the iteration the experiment asks for")


def _operator_identity(zs: Any, operator: str) -> str | None:
    """The operator a session sends as: the one it authenticates as (``operator-<name>``, the
    key a locked-down router lets it publish on), else ``operator`` (None: the bare key).

    Raises:
        InputError: ``--operator`` differs from the authenticated one.
    """
    from shared.zenoh_acl import OPERATOR_USER_PREFIX

    if zs.username is not None and zs.username.startswith(OPERATOR_USER_PREFIX):
        as_operator = str(zs.username.removeprefix(OPERATOR_USER_PREFIX))
        if operator not in ("", as_operator):
            raise InputError("--operator", f"is {operator!r} but this session authenticates "
                             f"as {zs.username!r}", f"drop --operator or pass {as_operator!r}")
        return as_operator
    return operator or None


def operate(
    experiment: Annotated[str, typer.Option("--experiment", help="experiment id")],
    robot_id: Annotated[
        str | None, typer.Option("--robot-id", help="its robot (default: the experiment "
                                 "settings')")
    ] = None,
    operator: Annotated[
        str, typer.Option("--operator", help="who answers (sends on preference/<operator>)")
    ] = "",
    connect: Annotated[
        list[str] | None,
        typer.Option("--connect", help="zenoh endpoint (repeat; default: the experiment "
                     "settings')"),
    ] = None,
    screenshot: Annotated[
        str | None, typer.Option("--screenshot", help="on quitting, save an SVG of the screen "
                                 "there")
    ] = None,
) -> None:
    """The operator's full-screen console: the experiment's gaits, trials and telemetry; keys
    a/b/... prefer a gait, = no preference, space emergency stop, ? help, q quit."""
    from services.learner import console
    from services.learner.experiment_settings import ExperimentSettings
    from shared.keys import experiment_key, preference_key

    settings = build_settings(ExperimentSettings, given(zenoh={"connect": connect},
                                                        robot_id=robot_id))
    try:  # a bad id is a usage error, before any session
        experiment_key(experiment, "state")
    except InputError as exc:
        raise InputError("--experiment", exc.problem, exc.fix) from None
    as_operator = _operator_identity(settings.zenoh, operator)
    if as_operator is not None:
        preference_key(experiment, as_operator)
    console.run(settings=settings.zenoh, experiment_id=experiment,
                robot_id=settings.robot_id, operator=as_operator, screenshot=screenshot)


def register(app: typer.Typer) -> None:
    """Add ``gaitpref experiment ...``, ``gaitpref prefer`` and ``gaitpref operate``."""
    app.add_typer(experiment_app, name="experiment")
    app.command("prefer")(prefer)
    app.command("undo")(undo)
    app.command("label")(label)
    app.command("suggest")(suggest)
    app.command("operate")(operate)


def main(argv: list[str] | None = None) -> None:
    """``python -m services.learner.commands``: the same commands, standalone, inside the
    project's one error boundary."""
    exit_commands(register, argv, help="gaitpref preference experiments.")


if __name__ == "__main__":
    main()
