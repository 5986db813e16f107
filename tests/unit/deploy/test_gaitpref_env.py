"""deploy/gaitpref-env.sh, the containers' entry point: secrets from files into the environment."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[3] / "deploy" / "gaitpref-env.sh"


def _run(env: dict[str, str], *cmd: str) -> subprocess.CompletedProcess[str]:
    base = {"PATH": os.environ.get("PATH", "/usr/bin:/bin")}
    return subprocess.run(["sh", str(SCRIPT), *cmd], env={**base, **env},
                          capture_output=True, text=True, timeout=30, check=False)


def test_file_variables_become_variables_and_the_command_runs(tmp_path: Path) -> None:
    secret = tmp_path / "redis_password"
    secret.write_text('pa"ss word\\x\n')
    out = _run({"GAITPREF_EXPERIMENT_REDIS__PASSWORD_FILE": str(secret), "OTHER_FILE": "/nope"},
               "env")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert 'GAITPREF_EXPERIMENT_REDIS__PASSWORD=pa"ss word\\x' in lines  # trailing newline gone
    assert not any(line.startswith("GAITPREF_EXPERIMENT_REDIS__PASSWORD_FILE=") for line in lines)
    assert "OTHER_FILE=/nope" in lines  # only GAITPREF_* variables are secret files


def test_an_unreadable_secret_file_stops_the_container(tmp_path: Path) -> None:
    out = _run({"GAITPREF_REDIS_PASSWORD_FILE": str(tmp_path / "missing")}, "true")
    assert out.returncode == 78
    assert "GAITPREF_REDIS_PASSWORD_FILE" in out.stderr
    assert "not a readable file" in out.stderr
