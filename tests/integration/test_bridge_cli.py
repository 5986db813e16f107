"""The bridge's commands as separate processes: ``bridge``, ``sim-robot``, ``robot-trial``,
``bridge-schemas`` (via ``python -m services.robot_bridge.commands``, the functions ``gaitpref``
registers). Every process is stopped by pid with SIGTERM and must exit cleanly."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest


pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

REPO_ROOT = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "services.robot_bridge.commands"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port}")


def test_bridge_sim_robot_and_robot_trial_commands(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []
    logs = []
    try:
        for name, args in (
            ("bridge", ["bridge", "--robot-id", "cli-r", "--listen", endpoint]),
            ("robot", ["sim-robot", "--robot-id", "cli-r", "--connect", endpoint,
                       "--real-time-factor", "0"]),
        ):
            log = (tmp_path / f"{name}.log").open("wb")
            logs.append(log)
            procs.append(subprocess.Popen(CLI + args, cwd=REPO_ROOT, env=ENV, stdout=log,
                                          stderr=subprocess.STDOUT))
            if name == "bridge":
                wait_port(port)
        time.sleep(3.0)  # the robot imports Pinocchio, joins, answers robot/info
        trial = subprocess.run(
            [*CLI, "robot-trial", "--released", "amber_p:19", "--steps", "3", "--robot-id",
             "cli-r", "--connect", endpoint, "--timeout-s", "60"],
            cwd=REPO_ROOT, env=ENV, capture_output=True, timeout=120,
        )
        assert trial.returncode == 0, trial.stderr.decode()[-2000:]
        summary = json.loads(trial.stdout)
        assert summary["schema_name"] == "gaitpref.trial_summary"
        assert summary["walked"] and summary["steps_taken"] == 3 and summary["frames_lost"] == 0
        # clients leave before their router: the robot first, then the bridge
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
            assert p.wait(timeout=15) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
        for log in logs:
            log.close()


def test_bridge_schemas_command_prints_every_key_and_schema() -> None:
    out = subprocess.run([*CLI, "bridge-schemas"], cwd=REPO_ROOT, env=ENV, capture_output=True,
                         timeout=60, check=True)
    data = json.loads(out.stdout)
    assert "gaitpref/robots/<robot_id>/gait" in data["keys"]
    assert len(data["keys"]) == 12
    assert {"gaitpref.gait_command", "gaitpref.trial_summary", "gaitpref.error"} <= set(
        data["schemas"]
    )
