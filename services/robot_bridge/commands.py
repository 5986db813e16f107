"""``gaitpref bridge``, ``gaitpref sim-robot`` and ``gaitpref bridge-schemas``.

Every option also comes from the environment (``GAITPREF_BRIDGE_*`` and
``GAITPREF_BRIDGE_SIM_*``, see :mod:`services.robot_bridge.settings`); the flags override it.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Any

import typer

from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
from services.robot_bridge.sim_core import SimOptions


def _logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


def bridge(
    robot_id: Annotated[str | None, typer.Option("--robot-id", help="robot to serve")] = None,
    listen: Annotated[
        list[str] | None, typer.Option("--listen", help="zenoh endpoint to listen on (repeat)")
    ] = None,
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="zenoh endpoint to connect to (repeat)")
    ] = None,
    watchdog_s: Annotated[
        float | None, typer.Option("--watchdog-s", help="abort after this telemetry silence [s]")
    ] = None,
    model_id: Annotated[
        str | None, typer.Option("--model-id", help="robot model id (default: ask the robot)")
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Run the robot bridge: relays gaits and trial control, summarizes trials, enforces safety."""
    from services.robot_bridge.bridge import run

    overrides: dict[str, Any] = {}
    if robot_id is not None:
        overrides["robot_id"] = robot_id
    if listen:
        overrides["listen"] = listen
    if connect:
        overrides["connect"] = connect
    if watchdog_s is not None:
        overrides["watchdog_timeout_s"] = watchdog_s
    if model_id is not None:
        overrides["robot_model_id"] = model_id
    _logging(verbose)
    run(settings=BridgeSettings(**overrides))


def sim_robot(
    robot_id: Annotated[str | None, typer.Option("--robot-id", help="robot id to announce")] = None,
    listen: Annotated[
        list[str] | None, typer.Option("--listen", help="zenoh endpoint to listen on (repeat)")
    ] = None,
    connect: Annotated[
        list[str] | None, typer.Option("--connect", help="zenoh endpoint to connect to (repeat)")
    ] = None,
    real_time_factor: Annotated[
        float | None,
        typer.Option("--real-time-factor", min=0.0, help="1 = real time, 0 = as fast as possible"),
    ] = None,
    spring_feet: Annotated[
        bool | None, typer.Option("--spring-feet/--rigid-feet", help="AMBER3M-SF compliance")
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Run the simulated AMBER-3M controller (1 kHz hybrid dynamics, same protocol as hardware)."""
    from services.robot_bridge.sim_robot import run

    base = SimRobotSettings()
    overrides: dict[str, Any] = {}
    if robot_id is not None:
        overrides["robot_id"] = robot_id
    if listen:
        overrides["listen"] = listen
    if connect:
        overrides["connect"] = connect
    if real_time_factor is not None:
        overrides["real_time_factor"] = real_time_factor
    if spring_feet is not None:
        sim = base.sim.model_dump()
        sim["spring_feet"] = spring_feet
        overrides["sim"] = SimOptions(**sim)
    _logging(verbose)
    run(settings=base.model_copy(update=overrides) if overrides else base)


def bridge_schemas(
    out: Annotated[Path | None, typer.Argument(help="write here instead of stdout")] = None,
) -> None:
    """Print the key expressions and the JSON schema of every bridge payload."""
    from services.robot_bridge.schema_dump import main

    main([str(out)] if out is not None else [])


def register(app: typer.Typer) -> None:
    """Add ``gaitpref bridge``, ``gaitpref sim-robot`` and ``gaitpref bridge-schemas``."""
    app.command("bridge")(bridge)
    app.command("sim-robot")(sim_robot)
    app.command("bridge-schemas")(bridge_schemas)


def main() -> None:
    """``python -m services.robot_bridge.commands``: the same commands, standalone."""
    cli = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    register(cli)
    cli()


if __name__ == "__main__":
    main()
