"""The robot-side watchdog with real processes and sessions on loopback: the controller stops a
trial by itself when its bridge dies, hangs, or never supervised the trial; and a simulated
controller starved of CPU (its process paused) is stopped neither by itself nor by the bridge.

The bridge runs as its own process (``gaitpref bridge``, the router); the simulated robot and
the learner's client run in this process on their own client sessions, so the test reads the
robot's state directly. For the starvation test the robot is the process (``gaitpref
sim-robot``, paused with SIGSTOP/SIGCONT) and the bridge runs here. Every process is stopped by
pid, every session closed.

Timing: the robot's ``supervision_timeout_s`` is 0.5 s (the default, as on a real robot) of
*simulated* time (the lesser of the simulated and the wall-clock time since the last heartbeat)
and its control loop checks the watchdog before every 1 ms frame; so a silent bridge stops it
between 0.5 and 0.511 s of simulated time after the last heartbeat it received (one frame, plus
the one 10-frame batch real-time pacing lets the simulator run ahead of the wall clock), which
the tests assert on the simulator's clock. Wall-clock bounds are looser (real-time pacing plus
thread scheduling on a loaded 2-core machine). A killed bridge is usually seen at once through
its liveliness token.
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from services.local.harness import (
    ManagedProcess,
    TelemetryProbe,
    bridge_process,
    client_session,
    endpoint_port,
    loopback_endpoint,
    sim_robot_process,
    wait_port,
)
from services.robot_bridge.bridge import Bridge
from services.robot_bridge.gaits import command_from_released
from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
from services.robot_bridge.sim_robot import SimRobot
from services.robot_bridge.supervision import SUPERVISION_TIMEOUT_S
from shared import keys, released_gaits
from shared.robot_client import RobotClient
from shared.schemas.bridge import TrialControl
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

#: The requirement: a lost bridge stops the robot within 0.5 s (of its own clock).
STOP_WITHIN_S = 0.5
#: One control period of the simulator [s]: the watchdog is checked before every frame.
FRAME_S = 1e-3
#: Real-time pacing lets the simulator run up to one 10-frame batch ahead of the wall clock, so
#: its silence can pass the timeout up to one batch before the wall-clock silence does [s].
BATCH_S = 10 * FRAME_S
#: The simulated time a silent bridge leaves the robot walking, at most [s].
SIM_BOUND_S = STOP_WITHIN_S + BATCH_S + FRAME_S + 1e-9
#: Wall-clock slack over the simulated bound for pacing and scheduling under load [s].
WALL_SLACK_S = 0.3


@pytest.fixture(scope="module")
def a_star() -> dict[str, Any]:
    return released_gaits.entry("amber_p", 19)


@dataclass
class Rig:
    bridge: ManagedProcess
    robot: SimRobot
    client: RobotClient


@contextmanager
def bridge_in_a_process(robot_id: str, logfile: Path) -> Iterator[Rig]:
    """Bridge process (router); in-process simulated robot (real time) and learner client."""
    endpoint = loopback_endpoint()
    with ExitStack() as stack:
        bridge = stack.enter_context(bridge_process(endpoint, robot_id, log_path=logfile))
        wait_port(endpoint_port(endpoint))
        settings = SimRobotSettings(robot_id=robot_id, zenoh=ZenohSettings.client([endpoint]),
                                    real_time_factor=1.0)
        robot_session = stack.enter_context(client_session(endpoint))
        robot = stack.enter_context(SimRobot(robot_session, settings))
        learner_session = stack.enter_context(client_session(endpoint))
        client = stack.enter_context(RobotClient(learner_session, robot_id))
        # the bridge is up again once its process is gone: kill it before the sessions close
        stack.callback(bridge.kill)
        _wait(lambda: robot.watchdog.bridge_alive, 60.0, "the bridge's liveliness token")
        time.sleep(0.3)  # let the learner's subscriptions reach the bridge
        yield Rig(bridge, robot, client)


def _wait(pred: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.002)


def _run_long_trial(r: Rig, a_star: dict[str, Any], trial_id: str) -> None:
    r.client.send_gait(command_from_released(a_star, trial_id=trial_id, n_steps=200))
    r.client.wait_state(trial_id, "accepted", timeout_s=30)
    r.client.control("start", trial_id)
    r.client.wait_state(trial_id, "running", timeout_s=10)
    time.sleep(1.0)
    assert r.robot.running and r.robot.watchdog.heartbeats >= 5


def _stopped_within(r: Rig, t0: float) -> float:
    _wait(lambda: not r.robot.running, 5.0, "the robot to stop")
    return time.monotonic() - t0


def test_killing_the_bridge_mid_trial_stops_the_robot(
    a_star: dict[str, Any], tmp_path: Path
) -> None:
    with bridge_in_a_process("wd-kill", tmp_path / "bridge.log") as r:
        _run_long_trial(r, a_star, "kill-1")
        t0 = time.monotonic()
        r.bridge.kill(signal.SIGKILL)
        waited = _stopped_within(r, t0)
        status = r.robot.last_status
        assert status is not None and status.trial_id == "kill-1"
        assert status.state == "estopped" and status.reason.startswith("watchdog:"), status
        assert waited < STOP_WITHIN_S, f"stopped {waited:.3f} s after the kill ({status.reason})"
        assert status.t_s < 1.0 + waited + 0.6  # it walked on for at most that long


def test_a_hung_bridge_stops_the_robot_when_its_heartbeats_stop(
    a_star: dict[str, Any], tmp_path: Path
) -> None:
    """A real lost heartbeat (the bridge frozen with SIGSTOP: its session and token stay) stops
    the simulated robot after the timeout measured on the simulator's clock."""
    with bridge_in_a_process("wd-hang", tmp_path / "bridge.log") as r:
        _run_long_trial(r, a_star, "hang-1")
        r.bridge.kill(signal.SIGSTOP)  # frozen: its session and token stay, heartbeats stop
        t0 = time.monotonic()
        waited = _stopped_within(r, t0)
        r.bridge.kill(signal.SIGCONT)  # so that it can be stopped cleanly
        status = r.robot.last_status
        assert status is not None and status.state == "estopped"
        assert "no bridge heartbeat" in status.reason and "simulated time" in status.reason, status
        assert SUPERVISION_TIMEOUT_S == STOP_WITHIN_S  # the default, as on a real robot
        # on the simulator's clock: stopped before the first frame past the timeout
        unsupervised_s = status.t_s - r.robot.watchdog.last_beat_sim_s
        assert STOP_WITHIN_S < unsupervised_s <= SIM_BOUND_S, (unsupervised_s, status)
        # and in wall time: the last heartbeat came up to 0.1 s before the freeze
        assert 0.3 < waited < STOP_WITHIN_S + WALL_SLACK_S, f"stopped {waited:.3f} s after it"
        assert r.robot.watchdog.bridge_alive  # the token did not go: the heartbeats did it


@contextmanager
def in_process_rig(robot_id: str) -> Iterator[tuple[Bridge, SimRobot, RobotClient]]:
    endpoint = loopback_endpoint()
    bridge_settings = BridgeSettings(
        robot_id=robot_id, zenoh=ZenohSettings(mode="router", listen=[endpoint])
    )
    with ExitStack() as stack:
        bridge = stack.enter_context(
            Bridge(stack.enter_context(open_session(bridge_settings.zenoh)), bridge_settings)
        )
        robot_settings = SimRobotSettings(
            robot_id=robot_id, zenoh=ZenohSettings.client([endpoint]), real_time_factor=1.0
        )
        robot = stack.enter_context(
            SimRobot(stack.enter_context(open_session(robot_settings.zenoh)), robot_settings)
        )
        client = stack.enter_context(
            RobotClient(stack.enter_context(client_session(endpoint)), robot_id)
        )
        _wait(lambda: bridge.robot_model_id is not None and robot.watchdog.bridge_alive, 10.0,
              "bridge and robot")
        time.sleep(0.2)
        yield bridge, robot, client


def test_a_trial_started_past_the_bridge_is_stopped_by_the_robot(
    a_star: dict[str, Any],
) -> None:
    """Gait and start sent straight to the robot's keys: the bridge never supervised the
    trial, so no heartbeat comes and the robot stops it after its timeout."""
    with in_process_rig("wd-past") as (_bridge, robot, client):
        cmd = command_from_released(a_star, trial_id="past-1", n_steps=200)
        client.put_raw(keys.ROBOT_GAIT_LEAF, cmd.model_dump_json().encode())
        _wait(lambda: robot.last_status is not None and robot.last_status.state == "loaded",
              5.0, "loaded")
        start = TrialControl(trial_id="past-1", command="start")
        client.put_raw(keys.ROBOT_CONTROL_LEAF, start.model_dump_json().encode())
        _wait(lambda: robot.running, 5.0, "running")
        t0 = time.monotonic()
        _wait(lambda: not robot.running, 5.0, "the robot to stop")
        status = robot.last_status
        assert status is not None and status.state == "estopped"
        assert "no bridge heartbeat" in status.reason
        assert time.monotonic() - t0 < STOP_WITHIN_S + WALL_SLACK_S
        # simulated time walked unsupervised: the timeout from the start, to the frame
        assert STOP_WITHIN_S < status.t_s <= SIM_BOUND_S, status


def test_a_malformed_estop_still_stops_the_trial(a_star: dict[str, Any]) -> None:
    """An estop with a 100 kB reason is refused unparsed (over the 64 KiB cap of a robot-protocol
    message), and the trial is stopped anyway.

    (100 kB, not 10 MB: moving 10 MB through the router occupies zenoh's
    receive threads, shared by every session of this process, for longer than the bridge's
    0.5 s telemetry watchdog, which would then stop the trial first.)"""
    with in_process_rig("wd-estop") as (_bridge, robot, client):
        cmd = command_from_released(a_star, trial_id="big-1", n_steps=200)
        client.send_gait(cmd)
        client.wait_state("big-1", "accepted")
        client.control("start", "big-1")
        client.wait_state("big-1", "running")
        time.sleep(0.3)
        huge = json.dumps({"command": "estop", "reason": "x" * 100_000}).encode()
        client.put_raw(keys.CONTROL_LEAF, huge)
        summary = client.wait_summary("big-1", timeout_s=10)
        assert summary.outcome == "estopped" and not summary.walked
        err = client.wait_for(
            lambda: next((e for e in client.errors if e.key_expr.endswith("/control")), None), 5
        )
        assert "MAX_MESSAGE_BYTES" in err.reason and len(err.reason) <= 500
        assert len(err.payload_excerpt) < 1024
        _wait(lambda: not robot.running, 0.5, "the control thread to exit")


@contextmanager
def robot_in_a_process(robot_id: str, logfile: Path) -> Iterator[tuple[Bridge, ManagedProcess,
                                                                       RobotClient, Any]]:
    """Bridge (router) and learner client in this process; the simulated robot (real time) as
    its own process (``gaitpref sim-robot``), so that it can be paused. Yields the bridge, the
    robot process, the client and the learner's session."""
    endpoint = loopback_endpoint()
    bs = BridgeSettings(robot_id=robot_id, zenoh=ZenohSettings(mode="router", listen=[endpoint]))
    with ExitStack() as stack:
        bridge = stack.enter_context(Bridge(stack.enter_context(open_session(bs.zenoh)), bs))
        robot = stack.enter_context(
            sim_robot_process(endpoint, robot_id, real_time_factor=1.0, log_path=logfile))
        stack.callback(robot.kill)  # SIGKILL ends it even if a failed test left it stopped
        session = stack.enter_context(client_session(endpoint))
        client = stack.enter_context(RobotClient(session, robot_id))
        _wait(lambda: bridge.robot_alive and bridge.robot_clock == "sim", 60.0,
              "the robot process and its robot/info (clock sim)")
        time.sleep(0.3)
        yield bridge, robot, client, session


def test_a_starved_sim_robot_is_stopped_by_no_watchdog(
    a_star: dict[str, Any], tmp_path: Path
) -> None:
    """The simulated robot's process is paused (SIGSTOP) for 0.8 s mid-trial, longer than
    both watchdogs' 0.5 s: its simulated time stood still, so it walked nothing unsupervised
    and nothing was missed. Neither the robot (heartbeats judged in simulated time) nor the
    bridge (a simulator's silence judged by its time stamps) stops the trial: it completes."""
    pause_s = 0.8
    with robot_in_a_process("wd-starve", tmp_path / "robot.log") as (bridge, robot, client,
                                                                       session), \
            TelemetryProbe(session, "wd-starve", trial_id="starve-1") as probe:
        cmd = command_from_released(a_star, trial_id="starve-1", n_steps=None, duration_s=2.5)
        client.send_gait(cmd)
        client.wait_state("starve-1", "accepted", timeout_s=30)
        client.control("start", "starve-1")
        client.wait_state("starve-1", "running", timeout_s=10)
        time.sleep(0.8)
        robot.kill(signal.SIGSTOP)
        time.sleep(pause_s)
        robot.kill(signal.SIGCONT)
        summary = client.wait_summary("starve-1", timeout_s=30)
        gaps = [b - a for a, b in zip(probe.arrivals, probe.arrivals[1:], strict=False)]
    assert summary.outcome == "completed" and summary.walked, summary.reason
    assert summary.frames_lost == 0
    assert summary.frames_received == pytest.approx(2500, abs=1)
    assert not any("watchdog" in s.reason for s in client.states), client.states
    assert bridge.finished[-1].outcome == "completed"
    # the pause really was a telemetry silence longer than the 0.5 s wall-clock limits
    assert max(gaps) > pause_s - 0.05, f"largest telemetry gap {max(gaps):.3f} s"
