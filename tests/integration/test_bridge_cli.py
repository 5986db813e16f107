"""The bridge's commands as separate processes: ``bridge``, ``sim-robot``, ``robot-trial``,
``bridge-schemas`` (via ``python -m services.robot_bridge.commands``, the functions ``gaitpref``
registers). Every process is stopped by pid with SIGTERM and must exit cleanly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import pytest

from services.local.harness import ManagedProcess, endpoint_port, loopback_endpoint, wait_port
from shared import keys

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

REPO_ROOT = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "services.robot_bridge.commands"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def test_bridge_sim_robot_and_robot_trial_commands(tmp_path: Path) -> None:
    endpoint = loopback_endpoint()
    with ExitStack() as stack:
        bridge = stack.enter_context(ManagedProcess(
            [*CLI, "bridge", "--robot-id", "cli-r", "--listen", endpoint],
            log_path=tmp_path / "bridge.log"))
        wait_port(endpoint_port(endpoint))
        robot = stack.enter_context(ManagedProcess(
            [*CLI, "sim-robot", "--robot-id", "cli-r", "--connect", endpoint,
             "--real-time-factor", "0"], log_path=tmp_path / "robot.log"))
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
        for p in (robot, bridge):
            p.kill(signal.SIGTERM)
            assert p.wait(timeout_s=15) == 0, p.log()[-2000:]


def test_bridge_schemas_command_prints_every_key_and_schema() -> None:
    out = subprocess.run([*CLI, "bridge-schemas"], cwd=REPO_ROOT, env=ENV, capture_output=True,
                         timeout=60, check=True)
    data = json.loads(out.stdout)
    assert "gaitpref/robots/<robot_id>/gait" in data["keys"]
    # every key of the robot protocol, no other (the count grew with estop and robot/heartbeat)
    assert set(data["keys"]) == {keys.robot_key("<robot_id>", leaf) for leaf in keys.ROBOT_LEAVES}
    assert {"gaitpref.gait_command", "gaitpref.trial_summary", "gaitpref.error"} <= set(
        data["schemas"]
    )


def test_a_refused_trial_exits_failed_with_one_line(tmp_path: Path) -> None:
    # a bridge that expects another robot model refuses the gait: robot-trial prints the
    # refusal and exits FAILED (shared.cli.ExitStatus), no traceback
    endpoint = loopback_endpoint()
    with ManagedProcess([*CLI, "bridge", "--robot-id", "cli-f", "--listen", endpoint,
                         "--model-id", "another-model"], log_path=tmp_path / "bridge.log"
                        ) as bridge:
        wait_port(endpoint_port(endpoint))
        trial = subprocess.run(
            [*CLI, "robot-trial", "--released", "amber_p:19", "--steps", "3", "--robot-id",
             "cli-f", "--connect", endpoint, "--timeout-s", "30"],
            cwd=REPO_ROOT, env=ENV, capture_output=True, text=True, timeout=120,
        )
        assert trial.returncode == 3, trial.stderr[-2000:]
        assert json.loads(trial.stdout)["state"] == "refused"
        err = trial.stderr.strip()
        assert err.startswith("failed:") and "refused" in err and len(err.splitlines()) == 1
        bridge.kill(signal.SIGTERM)
        assert bridge.wait(timeout_s=15) == 0, bridge.log()[-2000:]
