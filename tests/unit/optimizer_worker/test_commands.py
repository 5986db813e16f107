"""``gaitpref solve`` through the real CLI entry point."""

from __future__ import annotations

import json

import pytest
import typer
from typer.testing import CliRunner

from services.cli import main
from services.optimizer_worker.commands import EXIT_SOLVE_FAILED, register

ARGS = [
    "solve", "--velocity", "0.44", "--clearance-tau", "0.54", "--clearance", "0.076",
    "--impact-velocity", "-0.6", "--step-length", "0.32",
]


def test_solve_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*ARGS, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["schema_name"] == "gaitpref.gait_result"
    assert out["success"] is True
    assert abs(out["essential"]["step_length_m"] - 0.32) <= 0.005 + 1e-6


def test_solve_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(ARGS) == 0
    out = capsys.readouterr().out
    assert "success" in out and "MCOT" in out and "step length" in out


def test_bad_nodes_is_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["solve", "--nodes", "2"]) == 2
    assert "--nodes" in capsys.readouterr().err


def test_solve_out_of_bounds_is_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*ARGS[:-1], "0.9"]) == 2
    assert "step_length_m" in capsys.readouterr().err


def test_solve_failure_exits_3() -> None:
    # An iteration limit far too small to converge. Run through the command's own Typer app:
    # services.cli.main (the lead's) currently drops the exit code click returns in
    # standalone_mode=False.
    app = typer.Typer()
    register(app)
    app.command("noop")(lambda: None)  # a second command keeps "solve" a subcommand
    result = CliRunner().invoke(app, ["solve", "--max-iter", "3"])
    assert result.exit_code == EXIT_SOLVE_FAILED == 3
    assert "solve failed" in result.stderr
