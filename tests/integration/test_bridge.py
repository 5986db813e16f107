"""The robot bridge end to end on loopback: learner client, bridge and simulated robot, each on
its own zenoh session (explicit tcp endpoints on a free 127.0.0.1 port, multicast scouting off).

The watchdog test runs the simulated robot as a separate process and freezes it (SIGSTOP), as a
hung controller or a cut cable would; every process is stopped by pid and every session closed.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.local.harness import (
    ManagedProcess,
    TelemetryProbe,
    loopback_endpoint,
    sim_robot_process,
)
from services.robot_bridge.bridge import Bridge
from services.robot_bridge.gaits import command_from_released
from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
from services.robot_bridge.sim_robot import SimRobot
from shared import keys, released_gaits
from shared.robot_client import RobotClient
from shared.robot_sim import AmberSim, SimOptions
from shared.schemas.bridge import (
    EVENT_END,
    GaitCommand,
    TrialState,
    TrialSummary,
    decode_telemetry,
    encode_telemetry,
)
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def a_star() -> dict[str, Any]:
    return released_gaits.entry("amber_p", 19)


@dataclass
class Rig:
    endpoint: str
    bridge: Bridge
    client: RobotClient
    robot: SimRobot | None
    session: Any  # the learner's session (for raw puts and extra subscribers)


@contextmanager
def rig(
    robot_id: str,
    *,
    real_time_factor: float = 0.0,
    watchdog_s: float = 0.5,
    start_timeout_s: float = 2.0,
    in_process_robot: bool = True,
    sim: SimOptions | None = None,
) -> Iterator[Rig]:
    """Bridge (router, listening), robot and learner (clients), each with its own session."""
    endpoint = loopback_endpoint()
    bridge_settings = BridgeSettings(
        robot_id=robot_id, zenoh={"listen": [endpoint]}, watchdog_timeout_s=watchdog_s,
        start_timeout_s=start_timeout_s,
    )
    with ExitStack() as stack:
        bridge_session = stack.enter_context(open_session(bridge_settings.zenoh))
        bridge = stack.enter_context(Bridge(bridge_session, bridge_settings))
        robot = None
        if in_process_robot:
            robot_settings = SimRobotSettings(
                robot_id=robot_id, zenoh={"connect": [endpoint]}, real_time_factor=real_time_factor,
                sim=sim or SimOptions(),
            )
            robot_session = stack.enter_context(open_session(robot_settings.zenoh))
            robot = stack.enter_context(SimRobot(robot_session, robot_settings))
        learner = ZenohSettings(mode="client", connect=[endpoint])
        learner_session = stack.enter_context(open_session(learner))
        client = stack.enter_context(RobotClient(learner_session, robot_id))
        if in_process_robot:
            _wait(lambda: bridge.robot_model_id is not None, 10.0, "robot model id")
        time.sleep(0.2)  # let the learner's subscriptions propagate to the bridge
        yield Rig(endpoint, bridge, client, robot, learner_session)


def _wait(pred: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def test_released_a_star_walks_20_steps_through_the_bridge(a_star: dict[str, Any]) -> None:
    with rig("it-walk") as r:
        cmd = command_from_released(a_star, trial_id="walk-1", n_steps=20)
        summary = r.client.run_trial(cmd, timeout_s=120)
        assert isinstance(summary, TrialSummary)
        assert summary.walked and not summary.fell and summary.outcome == "completed"
        assert summary.steps_taken >= 20
        assert summary.frames_lost == 0
        assert summary.frames_received == pytest.approx(summary.duration_s * 1000, abs=1)
        assert summary.mean_forward_velocity_mps == pytest.approx(a_star["action"][0], rel=0.05)
        assert summary.peak_impact_velocity_mps == pytest.approx(-a_star["action"][3], rel=0.1)
        assert summary.mcot is not None and summary.mcot > 0
        r.client.wait_state("walk-1", "finished")
        states = [s.state for s in r.client.states if s.trial_id == "walk-1"]
        assert states == ["accepted", "running", "finished"]
        assert r.client.errors == []


def test_gait_from_the_optimizer_walks_20_steps(a_star: dict[str, Any]) -> None:
    solver_mod = pytest.importorskip(
        "services.optimizer_worker.solver", reason="H1's GaitSolver has not landed yet"
    )
    result = solver_mod.GaitSolver().solve([0.4399, 0.5425, 0.0759, -0.6040, 0.3190])
    assert result.success, result.message
    cmd = GaitCommand.from_gait_result(result, trial_id="opt-1", n_steps=20)
    with rig("it-opt") as r:
        summary = r.client.run_trial(cmd, timeout_s=120)
        assert isinstance(summary, TrialSummary)
        assert summary.walked and summary.steps_taken >= 20, summary.reason


def test_spring_feet_robot_walks_the_rigid_gait_differently(a_star: dict[str, Any]) -> None:
    """AMBER3M-SF emulation: the same gait on compliant feet, which neither the optimizer nor
    the controller model, still walks but measurably slower."""
    with rig("it-sf", sim=SimOptions(spring_feet=True)) as r:
        info = r.bridge.query_robot_info()
        assert info is not None and info.spring_feet and info.simulated
        cmd = command_from_released(a_star, trial_id="sf-1", n_steps=20)
        summary = r.client.run_trial(cmd)
        assert isinstance(summary, TrialSummary) and summary.walked, summary.reason
        assert summary.steps_taken == 20
    rigid = AmberSim()
    rigid.load(cmd)
    while not rigid.step().events & EVENT_END:
        pass
    assert rigid.state is not None
    assert summary.duration_s > rigid.state.t_s + 0.2  # longer steps on the springs
    assert summary.mean_forward_velocity_mps < 0.99 * a_star["action"][0]


def test_wrong_alpha_falls_and_is_reported_as_a_fall(a_star: dict[str, Any]) -> None:
    with rig("it-fall") as r:
        good = command_from_released(a_star, trial_id="bad-1", n_steps=20)
        # the curve run backwards in phase: within the joint limits, but no gait
        bad = good.model_copy(update={"alpha": [row[::-1] for row in good.alpha]})
        summary = r.client.run_trial(bad, timeout_s=60)
        assert isinstance(summary, TrialSummary)
        assert summary.fell and not summary.walked and summary.outcome == "fell"
        assert summary.steps_taken < 20 and summary.reason


def test_telemetry_burst_at_1khz_real_time_arrives_without_loss(a_star: dict[str, Any]) -> None:
    duration_s = 3.0
    with rig("it-tel", real_time_factor=1.0) as r:
        with TelemetryProbe(r.session, "it-tel", trial_id="tel-1") as probe:
            cmd = command_from_released(a_star, trial_id="tel-1", n_steps=None,
                                        duration_s=duration_s)
            summary = r.client.run_trial(cmd, timeout_s=30)
        assert isinstance(summary, TrialSummary) and summary.walked
        n = round(duration_s * 1000)
        assert summary.frames_received == n and summary.frames_lost == 0
        listener = probe.log
        assert listener.frames_received == n and listener.frames_lost == 0
        t = np.asarray(listener.concat("t_s"))
        np.testing.assert_allclose(np.diff(t), 1e-3, atol=1e-9)
        # paced in real time: the frames took (about) as long to arrive as they cover
        assert duration_s - 0.1 < probe.wall_span_s < duration_s + 1.0


def test_a_slow_telemetry_listener_never_stalls_the_robot(
    a_star: dict[str, Any], tmp_path: Path
) -> None:
    """Telemetry is congestion-control DROP: with a listener 20x too slow for it, the robot
    keeps its real-time pace and the bridge still gets every frame.

    The robot runs as its own process, as deployed: zenoh's receive threads are shared by the
    sessions of one process, so an in-process listener that blocks them would also delay the
    robot's own heartbeat subscription (and its watchdog would rightly stop the trial)."""
    duration_s = 2.0
    with rig("it-slow", real_time_factor=1.0, in_process_robot=False) as r, \
            robot_process(r.endpoint, "it-slow", tmp_path / "robot.log"), \
            open_session(ZenohSettings(mode="client", connect=[r.endpoint])) as slow_session:
        _wait(lambda: r.bridge.robot_model_id is not None and r.bridge.robot_alive, 60.0,
              "robot process")
        seen: list[int] = []

        def slow(sample: Any) -> None:
            seen.append(decode_telemetry(sample.payload.to_bytes()).seq0)
            time.sleep(0.2)  # 20 x the 10 ms between batches

        sub = slow_session.declare_subscriber(
            keys.robot_key("it-slow", keys.ROBOT_TELEMETRY_LEAF), slow
        )
        time.sleep(0.2)
        try:
            cmd = command_from_released(a_star, trial_id="slow-1", n_steps=None,
                                        duration_s=duration_s)
            t0 = time.monotonic()
            summary = r.client.run_trial(cmd, timeout_s=30)
            wall = time.monotonic() - t0
        finally:
            sub.undeclare()
        assert isinstance(summary, TrialSummary) and summary.walked
        assert summary.frames_received == 2000 and summary.frames_lost == 0
        assert wall < duration_s + 1.0  # not slowed down to the listener's pace (~20 s)
        assert 0 < len(seen) < 200 / 4  # the slow listener got some batches, far from all


def _start(client: RobotClient, cmd: GaitCommand, *, timeout_s: float = 10.0) -> None:
    """Send ``cmd`` and start it; return once the bridge reports the trial running."""
    client.send_gait(cmd)
    client.wait_state(cmd.trial_id, "accepted", timeout_s=timeout_s)
    client.control("start", cmd.trial_id)
    client.wait_state(cmd.trial_id, "running", timeout_s=timeout_s)


def test_emergency_stop_stops_the_robot_at_once(a_star: dict[str, Any]) -> None:
    with rig("it-estop", real_time_factor=1.0) as r:
        _start(r.client, command_from_released(a_star, trial_id="estop-1", n_steps=200))
        time.sleep(0.5)
        t0 = time.monotonic()
        r.client.control("estop", reason="operator pressed the button")
        summary = r.client.wait_summary("estop-1", timeout_s=5)
        latency = time.monotonic() - t0
        assert summary.outcome == "estopped" and not summary.walked
        assert latency < 0.3
        # the robot stopped within a few control periods of the request: its control thread
        # publishes the final status and then exits, so allow it a moment to finish
        assert r.robot is not None
        deadline = time.monotonic() + 0.2
        while r.robot.running and time.monotonic() < deadline:
            time.sleep(0.002)
        assert not r.robot.running
        assert summary.duration_s < 0.5 + latency + 0.3


@contextmanager
def robot_process(endpoint: str, robot_id: str, logfile: Path) -> Iterator[ManagedProcess]:
    """The simulated robot as its own process (``gaitpref sim-robot``, paced in real time)."""
    proc = sim_robot_process(endpoint, robot_id, real_time_factor=1.0, log_path=logfile).start()
    try:
        yield proc
    finally:
        proc.kill()  # SIGKILL also ends a stopped process


def _start_long_trial(r: Rig, a_star: dict[str, Any], trial_id: str) -> None:
    _wait(lambda: r.bridge.robot_model_id is not None and r.bridge.robot_alive, 60.0,
          "robot process")
    _start(r.client, command_from_released(a_star, trial_id=trial_id, n_steps=200))
    time.sleep(0.5)


def test_stop_ends_the_trial_gracefully_with_a_summary(a_star: dict[str, Any]) -> None:
    with rig("it-stop", real_time_factor=1.0) as r:
        _start(r.client, command_from_released(a_star, trial_id="stop-1", n_steps=200))
        time.sleep(1.0)
        r.client.control("stop", "stop-1", reason="operator is done")
        summary = r.client.wait_summary("stop-1", timeout_s=5)
        assert summary.outcome == "stopped" and not summary.walked and not summary.fell
        assert summary.frames_lost == 0 and 900 < summary.frames_received < 2000
        assert summary.steps_taken >= 1


def test_watchdog_aborts_when_telemetry_stops(a_star: dict[str, Any], tmp_path: Path) -> None:
    with rig("it-dog", watchdog_s=0.3, in_process_robot=False) as r, \
            robot_process(r.endpoint, "it-dog", tmp_path / "robot.log") as proc:
        _start_long_trial(r, a_star, "dog-1")
        os.kill(proc.pid, signal.SIGSTOP)  # the controller hangs: telemetry stops
        t_stop = time.monotonic()
        summary = r.client.wait_summary("dog-1", timeout_s=5)
        waited = time.monotonic() - t_stop
        assert summary.outcome == "watchdog" and not summary.walked
        assert "telemetry stopped" in summary.reason
        # a simulator (RobotInfo.clock "sim") whose telemetry stops may only be starved of CPU:
        # the bridge calls it hung after stalled_sim_timeout_s (a real robot: watchdog_s, 0.3 s)
        assert r.bridge.robot_clock == "sim" and "hung" in summary.reason
        stall_s = r.bridge.settings.stalled_sim_timeout_s
        assert stall_s - 0.05 <= waited < stall_s + 1.5
        aborted = r.client.wait_state("dog-1", "aborted")
        assert "telemetry" in aborted.reason


def test_watchdog_aborts_a_start_that_never_streams(
    a_star: dict[str, Any], tmp_path: Path
) -> None:
    with rig("it-mute", start_timeout_s=0.5, in_process_robot=False) as r, \
            robot_process(r.endpoint, "it-mute", tmp_path / "robot.log") as proc:
        _wait(lambda: r.bridge.robot_model_id is not None and r.bridge.robot_alive, 60.0,
              "robot process")
        r.client.send_gait(command_from_released(a_star, trial_id="mute-1", n_steps=20))
        r.client.wait_state("mute-1", "accepted", timeout_s=10)
        os.kill(proc.pid, signal.SIGSTOP)  # loaded, then hangs before the start arrives
        r.client.control("start", "mute-1")
        summary = r.client.wait_summary("mute-1", timeout_s=5)
        assert summary.outcome == "watchdog" and summary.frames_received == 0
        assert "no telemetry within 0.5 s" in summary.reason


def test_losing_the_robot_aborts_the_trial_at_once(a_star: dict[str, Any], tmp_path: Path) -> None:
    with rig("it-gone", watchdog_s=10.0, in_process_robot=False) as r, \
            robot_process(r.endpoint, "it-gone", tmp_path / "robot.log") as proc:
        _start_long_trial(r, a_star, "gone-1")
        proc.kill()  # the controller dies: its liveliness token goes with its session
        t_kill = time.monotonic()
        summary = r.client.wait_summary("gone-1", timeout_s=5)
        assert time.monotonic() - t_kill < 2.0  # long before the 10 s watchdog
        assert summary.outcome == "watchdog" and "liveliness" in summary.reason
        assert not r.bridge.robot_alive


def test_gait_for_another_model_is_refused_with_a_reason(a_star: dict[str, Any]) -> None:
    with rig("it-model") as r:
        cmd = command_from_released(a_star, trial_id="model-1", model_id="amber3m_sf-0000")
        verdict = r.client.run_trial(cmd)
        assert isinstance(verdict, TrialState) and verdict.state == "refused"
        assert "model id" in verdict.reason and "amber3m_sf-0000" in verdict.reason
        err = r.client.wait_for(
            lambda: next((e for e in r.client.errors if e.trial_id == "model-1"), None), 5
        )
        assert err.source == "bridge" and err.key_expr.endswith("/gait")
        # defence in depth: the controller itself refuses it too, if sent straight to it
        r.client.put_raw(keys.ROBOT_GAIT_LEAF, cmd.model_dump_json().encode())
        err_robot = r.client.wait_for(
            lambda: next((e for e in r.client.errors if e.source == "robot"), None), 5
        )
        assert err_robot.trial_id == "model-1" and "model" in err_robot.reason
        assert r.robot is not None and r.robot.trials_run == 0


def test_trial_query_answers_running_finished_and_unknown(a_star: dict[str, Any]) -> None:
    """``trial/query``: what a restarted learner asks about the trial it left (issue 12)."""
    from services.robot_bridge.bridge import MAX_SUMMARIES_KEPT

    with rig("it-query", real_time_factor=1.0) as r:
        assert (got := r.client.query_trial("never-sent")) is not None
        assert got.status == "unknown" and got.summary is None and got.state is None
        # accepted, not started
        r.client.send_gait(command_from_released(a_star, trial_id="q-1", n_steps=200))
        r.client.wait_state("q-1", "accepted")
        got = r.client.query_trial("q-1")
        assert got is not None and got.status == "running" and not got.started
        assert got.state == "accepted"
        # running: a gait sent meanwhile is refused naming the running trial
        r.client.control("start", "q-1")
        r.client.wait_state("q-1", "running")
        got = r.client.query_trial("q-1")
        assert got is not None and got.status == "running" and got.started
        verdict = r.client.run_trial(command_from_released(a_star, trial_id="q-2", n_steps=3))
        assert isinstance(verdict, TrialState) and verdict.state == "refused"
        assert verdict.running_trial_id == "q-1" and "q-1" in verdict.reason
        # finished: the summary comes with the reply, also to a client that never ran it
        r.client.control("stop", "q-1")
        summary = r.client.wait_summary("q-1", timeout_s=5)
        other = RobotClient(r.session, "it-query").start()
        try:
            got = other.query_trial("q-1")
        finally:
            other.close()
        assert got is not None and got.status == "finished" and got.summary == summary
        # a malformed query gets an error reply (no answer), and an error report
        replies = list(r.session.get(keys.robot_key("it-query", keys.TRIAL_QUERY_LEAF),
                                     payload=b'{"trial_id": 3}', timeout=3.0))
        assert replies and all(rep.ok is None for rep in replies)
        assert "malformed trial query" in replies[0].err.payload.to_string()
        # bounded: only the last MAX_SUMMARIES_KEPT summaries are kept, the oldest dropped
        for i in range(MAX_SUMMARIES_KEPT):
            r.bridge._keep_summary(summary.model_copy(update={"trial_id": f"later-{i}"}))
        assert len(r.bridge.summaries) == MAX_SUMMARIES_KEPT
        assert r.bridge.trial_status("q-1").status == "unknown"
        assert r.bridge.trial_status("later-0").status == "finished"


def test_malformed_messages_on_every_key_are_rejected_and_the_bridge_survives(
    a_star: dict[str, Any], caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING)
    with rig("it-junk") as r:
        junk: dict[str, list[bytes]] = {
            keys.GAIT_LEAF: [b"not json", b'{"schema_name": "gaitpref.gait_command"}'],
            keys.CONTROL_LEAF: [b"\xff\xfe", b'{"command": "dance"}'],
            keys.ESTOP_LEAF: [b"{", b'{"command": "start"}'],  # only estop on estop
            keys.ROBOT_TELEMETRY_LEAF: [b"GPTM\x01", encode_telemetry_garbage()],
            keys.ROBOT_STATUS_LEAF: [b"[]", b'{"schema_name": "gaitpref.robot_status"}'],
            keys.ROBOT_GAIT_LEAF: [b"{", b'{"trial_id": 5}'],
            keys.ROBOT_CONTROL_LEAF: [b"", b'{"command": "start", "extra": 1}'],
        }
        for leaf, payloads in junk.items():
            for p in payloads:
                r.client.put_raw(leaf, p)
        expected = sum(len(p) for p in junk.values())
        r.client.wait_for(lambda: True if len(r.client.errors) >= expected else None, 10)
        by_key: dict[str, int] = {}
        for e in r.client.errors:
            assert e.reason, e
            leaf = e.key_expr.split("it-junk/", 1)[1]
            by_key[leaf] = by_key.get(leaf, 0) + 1
        assert by_key == {leaf: len(p) for leaf, p in junk.items()}
        logged = [m for m in (rec.getMessage() for rec in caplog.records) if "rejected" in m]
        assert len(logged) == expected
        assert all(leaf in " ".join(logged) for leaf in junk)
        sources = {e.key_expr.split("it-junk/", 1)[1]: e.source for e in r.client.errors}
        assert sources[keys.ROBOT_GAIT_LEAF] == "robot" and sources[keys.GAIT_LEAF] == "bridge"
        # still serving: a real trial runs to completion afterwards
        summary = r.client.run_trial(command_from_released(a_star, trial_id="after", n_steps=2))
        assert isinstance(summary, TrialSummary) and summary.walked


def encode_telemetry_garbage() -> bytes:
    """A well-formed header announcing more frames than the payload holds."""
    from shared.schemas.bridge import TelemetryBatch

    n = 3
    batch = TelemetryBatch(
        trial_id="x", seq0=0, t_s=np.zeros(n), q=np.zeros((n, 7)), v=np.zeros((n, 7)),
        u_nm=np.zeros((n, 4), np.float32), tau=np.zeros(n, np.float32),
        belt_mps=np.zeros(n, np.float32), push_n=np.zeros(n, np.float32),
        stance=np.zeros(n, np.uint8), events=np.zeros(n, np.uint8),
    )
    return encode_telemetry(batch)[:-10]


def test_liveliness_tokens_announce_robot_and_bridge() -> None:
    with rig("it-alive") as r:
        replies = r.session.liveliness().get(
            keys.robot_key("it-alive", "alive/robot").rsplit("/", 1)[0] + "/**", timeout=2.0
        )
        found = sorted(str(rep.ok.key_expr) for rep in replies if rep.ok is not None)
        assert found == [
            keys.robot_key("it-alive", keys.ALIVE_BRIDGE_LEAF),
            keys.robot_key("it-alive", keys.ALIVE_ROBOT_LEAF),
        ]
