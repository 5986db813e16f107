"""``gaitpref bridge``, ``sim-robot``, ``robot-trial`` and ``bridge-schemas``.

Every option also comes from the environment (``GAITPREF_BRIDGE_*`` and
``GAITPREF_BRIDGE_SIM_*``, zenoh endpoints as ``GAITPREF_BRIDGE_ZENOH__LISTEN`` ..., see
:mod:`services.robot_bridge.settings`); the flags override it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
from shared.cli import build_settings, exit_commands, given, run_service

#: The zenoh endpoint options of ``bridge`` and ``sim-robot``.
Listen = Annotated[
    list[str] | None, typer.Option("--listen", help="zenoh endpoint to listen on (repeat)")
]
Connect = Annotated[
    list[str] | None, typer.Option("--connect", help="zenoh endpoint to connect to (repeat)")
]
Verbose = Annotated[bool, typer.Option("--verbose", "-v")]


def bridge(
    robot_id: Annotated[str | None, typer.Option("--robot-id", help="robot to serve")] = None,
    listen: Listen = None,
    connect: Connect = None,
    watchdog_s: Annotated[
        float | None, typer.Option("--watchdog-s", help="abort after this telemetry silence [s]")
    ] = None,
    model_id: Annotated[
        str | None, typer.Option("--model-id", help="robot model id (default: ask the robot)")
    ] = None,
    verbose: Verbose = False,
) -> None:
    """Run the robot bridge: relays gaits and trial control, summarizes trials, enforces safety."""
    from services.robot_bridge.bridge import run

    overrides = given(
        robot_id=robot_id, watchdog_timeout_s=watchdog_s, robot_model_id=model_id,
        zenoh={"listen": listen, "connect": connect},
    )
    run_service(BridgeSettings, run, overrides, verbose=verbose)


def sim_robot(
    robot_id: Annotated[str | None, typer.Option("--robot-id", help="robot id to announce")] = None,
    listen: Listen = None,
    connect: Connect = None,
    real_time_factor: Annotated[
        float | None,
        typer.Option("--real-time-factor", min=0.0, help="1 = real time, 0 = as fast as possible"),
    ] = None,
    spring_feet: Annotated[
        bool | None, typer.Option("--spring-feet/--rigid-feet", help="AMBER3M-SF compliance")
    ] = None,
    verbose: Verbose = False,
) -> None:
    """Run the simulated AMBER-3M controller (1 kHz hybrid dynamics, same protocol as hardware)."""
    from services.robot_bridge.sim_robot import run

    overrides = given(
        robot_id=robot_id, real_time_factor=real_time_factor,
        zenoh={"listen": listen, "connect": connect}, sim={"spring_feet": spring_feet},
    )
    run_service(SimRobotSettings, run, overrides, verbose=verbose)


def robot_trial(
    released: Annotated[
        str | None,
        typer.Option("--released", help="a released gait, FILE:INDEX, e.g. amber_p:19"),
    ] = None,
    gait_result: Annotated[
        Path | None, typer.Option("--gait-result", help="a GaitResult JSON file to run")
    ] = None,
    robot_id: Annotated[
        str | None, typer.Option("--robot-id", help="default: the bridge settings' robot")
    ] = None,
    connect: Annotated[
        list[str] | None,
        typer.Option("--connect", help="bridge endpoint (repeat; default: the robot settings')"),
    ] = None,
    steps: Annotated[int | None, typer.Option("--steps", min=1)] = 20,
    duration_s: Annotated[float | None, typer.Option("--duration-s", min=0.001)] = None,
    trial_id: Annotated[str | None, typer.Option("--trial-id")] = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", min=1)] = 300.0,
) -> None:
    """Run one trial through the bridge (as the learner would) and print its summary as JSON."""
    import time

    from services.robot_bridge.gaits import command_from_released
    from shared import released_gaits
    from shared.errors import InputError, WorkFailedError
    from shared.robot_client import RobotClient
    from shared.schemas.bridge import GaitCommand, TrialState
    from shared.schemas.gait import GaitResult
    from shared.transport import open_session

    tid = trial_id or f"cli-{int(time.time() * 1000)}"
    if (released is None) == (gait_result is None):
        raise InputError(
            "--released/--gait-result", "give exactly one", "e.g. --released amber_p:19"
        )
    if released is not None:
        stem, _, index = released.partition(":")
        if not index.isdigit():
            raise InputError("--released", f"{released!r} is not FILE:INDEX", "e.g. amber_p:19")
        entry = released_gaits.entry(stem, int(index))
        cmd = command_from_released(entry, trial_id=tid, n_steps=steps, duration_s=duration_s)
    else:
        assert gait_result is not None
        result = GaitResult.model_validate_json(gait_result.read_bytes())
        cmd = GaitCommand.from_gait_result(
            result, trial_id=tid, n_steps=steps, duration_s=duration_s
        )
    # a client of the bridge's router, like the robot-side controller
    robot = build_settings(
        SimRobotSettings, given(robot_id=robot_id, zenoh={"connect": connect})
    )
    if robot_id is None:
        robot_id = build_settings(BridgeSettings).robot_id
    with open_session(robot.zenoh) as session, RobotClient(session, robot_id) as client:
        time.sleep(0.2)
        outcome = client.run_trial(cmd, timeout_s=timeout_s)
    typer.echo(outcome.model_dump_json(indent=2))
    if isinstance(outcome, TrialState):  # exit status FAILED (shared.cli.ExitStatus)
        raise WorkFailedError(f"trial {tid} ended {outcome.state}: {outcome.reason}")


def bridge_schemas(
    out: Annotated[Path | None, typer.Argument(help="write here instead of stdout")] = None,
) -> None:
    """Print the key expressions and the JSON schema of every bridge payload."""
    from services.robot_bridge.schema_dump import main

    main([str(out)] if out is not None else [])


def register(app: typer.Typer) -> None:
    """Add ``gaitpref bridge``, ``sim-robot``, ``robot-trial`` and ``bridge-schemas``."""
    app.command("bridge")(bridge)
    app.command("sim-robot")(sim_robot)
    app.command("robot-trial")(robot_trial)
    app.command("bridge-schemas")(bridge_schemas)


def main(argv: list[str] | None = None) -> None:
    """``python -m services.robot_bridge.commands``: the same commands, standalone, inside the
    project's one error boundary."""
    exit_commands(register, argv, help="gaitpref robot bridge and simulated robot.")


if __name__ == "__main__":
    main()
