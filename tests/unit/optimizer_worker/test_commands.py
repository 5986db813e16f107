"""``gaitpref solve`` through the real CLI entry point."""

from __future__ import annotations

import json

import pytest

from services.local.cli import main
from shared.cli import ExitStatus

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
    assert main(["solve", "--nodes", "2"]) == ExitStatus.USAGE == 2
    assert "--nodes" in capsys.readouterr().err


def test_solve_out_of_bounds_is_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*ARGS[:-1], "0.9"]) == 2
    assert "step_length_m" in capsys.readouterr().err


def test_solve_failure_exits_3(capsys: pytest.CaptureFixture[str]) -> None:
    # An iteration limit far too small to converge: the console script's exit status says so.
    assert main(["solve", "--max-iter", "3"]) == ExitStatus.FAILED == 3
    err = capsys.readouterr().err
    assert "did not converge" in err and "Traceback" not in err


def test_solve_bad_number_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    # click's usage message and exit 2, not a traceback
    assert main(["solve", "--velocity", "abc"]) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert "Usage:" in err and "--velocity" in err and "Traceback" not in err
