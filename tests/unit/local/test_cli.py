"""The ``gaitpref`` console script (services/local/cli.py): every command, one boundary."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.local.cli import main
from shared.cli import ExitStatus

REPO_ROOT = Path(__file__).resolve().parents[3]


def _gaitpref(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.local.cli", *args], cwd=REPO_ROOT, text=True,
        capture_output=True, timeout=120, env={**os.environ, **(env or {})}, check=False,
    )


def test_every_command_is_registered(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) is ExitStatus.OK
    out = capsys.readouterr().out
    for name in ("solve", "worker", "bridge", "sim-robot", "robot-trial", "bridge-schemas",
                 "experiment", "prefer", "demo"):
        assert name in out


@pytest.mark.parametrize(
    "argv",
    [["demo", "--bogus"], ["solve", "--velocity", "abc"], ["experiment", "run", "--iterations",
                                                           "0"], ["no-such-command"]],
)
def test_usage_errors_print_usage_and_exit_2(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) is ExitStatus.USAGE
    err = capsys.readouterr().err
    assert "Usage:" in err and "Traceback" not in err


def test_usage_error_of_the_console_script_exits_2() -> None:
    done = _gaitpref("demo", "--bogus")
    assert done.returncode == 2, done.stderr
    assert "No such option: --bogus" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.parametrize(
    ("argv", "env", "names"),
    [
        (["bridge"], {"GAITPREF_BRIDGE_WATCHDOG_TIMEOUT_S": "-1"},
         ("BridgeSettings.watchdog_timeout_s", "GAITPREF_BRIDGE_WATCHDOG_TIMEOUT_S")),
        (["sim-robot"], {"GAITPREF_BRIDGE_SIM_ZENOH__CONNECT": "[]"},
         ("SimRobotSettings.zenoh", "never meet", "GAITPREF_BRIDGE_SIM_ZENOH__*")),
        (["experiment", "run"], {"GAITPREF_EXPERIMENT_ZENOH__MODE": "server"},
         ("ExperimentSettings.zenoh.mode", "GAITPREF_EXPERIMENT_ZENOH__MODE")),
        (["prefer", "--experiment", "e", "--iteration", "0", "--winner", "A"],
         {"GAITPREF_EXPERIMENT_ZENOH__CONNECT": "oops"},
         ("ExperimentSettings.zenoh", "valid JSON")),
    ],
)
def test_a_settings_error_is_one_line_naming_the_field_and_the_env_var(
    argv: list[str], env: dict[str, str], names: tuple[str, ...],
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert main(argv) is ExitStatus.USAGE
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert "Fix:" in err and all(n in err for n in names), err


def test_standalone_module_entries_share_the_boundary() -> None:
    env = {"GAITPREF_BRIDGE_ZENOH__LISTEN": "[]"}
    for module in ("services.robot_bridge.bridge", "services.robot_bridge.commands"):
        args = [] if module.endswith("bridge") else ["bridge"]
        done = subprocess.run(
            [sys.executable, "-m", module, *args], cwd=REPO_ROOT, text=True,
            capture_output=True, timeout=120, env={**os.environ, **env}, check=False,
        )
        assert done.returncode == ExitStatus.USAGE, done.stderr
        assert "never meet" in done.stderr and "Traceback" not in done.stderr
    for module in ("services.learner.commands", "services.local.router"):
        args = ["prefer", "--bogus"] if module.endswith("commands") else ["--bogus"]
        done = subprocess.run(
            [sys.executable, "-m", module, *args],
            cwd=REPO_ROOT, text=True, capture_output=True, timeout=120, check=False,
        )
        assert done.returncode == ExitStatus.USAGE, done.stderr
        assert "Usage:" in done.stderr and "Traceback" not in done.stderr


def test_worker_settings_error_is_reported_after_the_thread_reexec() -> None:
    # without one-thread BLAS variables the worker re-execs its own command line, and the
    # re-executed process reports through the same boundary (exit 2, one line)
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    done = subprocess.run(
        [sys.executable, "-m", "services.local.cli", "worker", "--concurrency", "1"],
        cwd=REPO_ROOT, text=True, capture_output=True, timeout=120, check=False,
        env={**env, "GAITPREF_VISIBILITY_TIMEOUT_S": "-5"},
    )
    assert done.returncode == ExitStatus.USAGE, done.stderr
    assert "WorkerSettings." in done.stderr and "Traceback" not in done.stderr


def test_client_commands_take_their_endpoint_from_the_settings(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.local.harness import free_port

    nobody = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__CONNECT", json.dumps([nobody]))
    monkeypatch.setenv("GAITPREF_BRIDGE_SIM_ZENOH__CONNECT", json.dumps([nobody]))
    for argv in (["prefer", "--experiment", "e", "--iteration", "0", "--winner", "A"],
                 ["robot-trial", "--released", "amber_p:19", "--timeout-s", "1"]):
        assert main(argv) is ExitStatus.UNAVAILABLE
        err = capsys.readouterr().err
        assert nobody in err and "Fix:" in err and len(err.strip().splitlines()) == 1, err
    # the flag overrides the settings
    other = f"tcp/127.0.0.1:{free_port()}"
    assert main(["robot-trial", "--released", "amber_p:19", "--connect", other]) == 4
    assert other in capsys.readouterr().err


def test_bridge_schemas_to_an_unwritable_path_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "missing-folder" / "schemas.json"
    assert main(["bridge-schemas", str(target)]) is ExitStatus.USAGE
    err = capsys.readouterr().err
    assert "out: cannot write" in err and "Fix:" in err and "Traceback" not in err
    assert main(["bridge-schemas", str(tmp_path / "schemas.json")]) is ExitStatus.OK
    assert "gaitpref.gait_command" in (tmp_path / "schemas.json").read_text()
