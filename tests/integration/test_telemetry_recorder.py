"""The telemetry recorder against the real thing: the bridge (a zenoh router on a free loopback
port, without access control) and the simulated AMBER-3M streaming 1 kHz telemetry, the
recorder on its own client session, and a real ``redis-server`` as the experiment store; and
through a deployment's router (authentication and the access control of shared/zenoh_acl.py),
the ``learner`` recording what the ``robot`` publishes.

Every recorded frame is checked against an independent probe of the same 1 kHz stream: at most
100 Hz, the same values (float32), every impact and the end marked, nothing of another
experiment's trials, and the frame cap holds.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.learner.experiment_store import ExperimentStore
from services.learner.telemetry_recorder import TelemetryRecorder, load_recorded
from services.local.harness import (
    EmbeddedRobot,
    TelemetryProbe,
    client_session,
    free_port,
    wait_alive,
)
from services.robot_bridge.gaits import command_from_released
from shared import keys, released_gaits
from shared.robot_client import RobotClient
from shared.schemas.bridge import (
    EVENT_END,
    EVENT_STEP,
    TelemetryBatch,
    TrialSummary,
    encode_telemetry,
)
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

ROBOT = "rec-sim"


@pytest.fixture(scope="module")
def a_star() -> dict[str, Any]:
    return released_gaits.entry("amber_p", 19)


@pytest.fixture
def robot() -> Iterator[tuple[EmbeddedRobot, Any]]:
    """The bridge and the simulated robot, and a client session (the learner's) that sees them."""
    with ExitStack() as stack:
        emb = stack.enter_context(EmbeddedRobot.running(robot_id=ROBOT))
        session = stack.enter_context(client_session(emb.endpoint))
        wait_alive(session, ROBOT)
        yield emb, session


def _store(redis_server: str) -> ExperimentStore:
    return ExperimentStore.from_url(redis_server)


def test_the_recorder_keeps_its_experiments_trials_downsampled_and_whole(
    redis_server: str, robot: tuple[EmbeddedRobot, Any], a_star: dict[str, Any]
) -> None:
    emb, session = robot
    eid = f"rec-{uuid.uuid4().hex[:8]}"
    store = _store(redis_server)
    mine = f"{eid}-i0-A-a0-{uuid.uuid4().hex[:16]}"
    other = f"{eid}-2-i0-A-a0-{uuid.uuid4().hex[:16]}"  # another experiment, same prefix
    with ExitStack() as stack:
        rsess = stack.enter_context(client_session(emb.endpoint))
        recorder = stack.enter_context(
            TelemetryRecorder(rsess, store, experiment_id=eid, robot_id=ROBOT))
        client = stack.enter_context(RobotClient(session, ROBOT))
        summaries = []
        for tid in (mine, other):
            with TelemetryProbe(session, ROBOT, trial_id=tid) as probe:
                summary = client.run_trial(command_from_released(a_star, trial_id=tid,
                                                                 n_steps=8), timeout_s=120)
                assert isinstance(summary, TrialSummary) and summary.walked, summary
                summaries.append(summary)
                if tid == mine:
                    full = probe.log
        assert recorder.flush(timeout_s=30.0)
        assert recorder.write_errors == 0 and recorder.malformed == 0
    recorded = load_recorded(store, eid)
    assert list(recorded) == [mine]  # the other experiment's trial is not recorded
    rec = recorded[mine]
    # the probe's independent copy of the whole 1 kHz stream (no frame lost on loopback)
    t_full, q_full, v_full = (np.asarray(full.concat(n), dtype=float) for n in ("t_s", "q", "v"))
    assert full.frames_lost == 0
    duration = float(t_full[-1] - t_full[0])
    assert summaries[0].frames_received == t_full.size
    # <= 100 Hz (plus the last frame), and not much fewer
    assert rec.n <= duration * 100 + 2
    assert rec.n >= duration * 100 * 0.95
    assert np.all(np.diff(rec.t_s) > 0)
    assert np.min(np.diff(rec.t_s)[:-1]) >= 0.01 - 1e-4
    # each recorded frame is the stream's frame of that time, in float32
    k = np.searchsorted(t_full, rec.t_s - 1e-5)
    np.testing.assert_allclose(rec.t_s, t_full[k], atol=1e-4)
    np.testing.assert_allclose(rec.q, q_full[k], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(rec.v, v_full[k], rtol=1e-6, atol=1e-5)
    # every impact is still marked after downsampling, and the end
    assert int(np.sum((rec.events & EVENT_STEP) > 0)) == summaries[0].steps_taken
    assert rec.events[-1] & EVENT_END and rec.t_s[-1] == pytest.approx(t_full[-1], abs=1e-4)


def test_the_recorders_frame_cap_holds(
    redis_server: str, robot: tuple[EmbeddedRobot, Any], a_star: dict[str, Any]
) -> None:
    _emb, session = robot
    eid = f"cap-{uuid.uuid4().hex[:8]}"
    store = _store(redis_server)
    tid = f"{eid}-i3-B-a1-{uuid.uuid4().hex[:16]}"
    with ExitStack() as stack:
        recorder = stack.enter_context(TelemetryRecorder(
            session, store, experiment_id=eid, robot_id=ROBOT, rate_hz=50.0, max_frames=40))
        client = stack.enter_context(RobotClient(session, ROBOT))
        summary = client.run_trial(command_from_released(a_star, trial_id=tid, n_steps=6),
                                   timeout_s=120)
        assert isinstance(summary, TrialSummary) and summary.duration_s > 1.0  # > 40 / 50 Hz
        assert recorder.flush(timeout_s=30.0)
        assert recorder.truncated(tid)
    rec = load_recorded(store, eid)[tid]
    assert rec.n == 40
    assert np.min(np.diff(rec.t_s)) >= 0.02 - 1e-4
    store.delete(eid)  # an experiment deleted takes its recorded telemetry along
    assert load_recorded(store, eid) == {}


def _batches(trial_id: str, *, n_frames: int = 1000, per_batch: int = 10
             ) -> list[TelemetryBatch]:
    """``n_frames`` 1 kHz frames of a synthetic trial: a step every 400 frames, then the end."""
    out = []
    for seq0 in range(0, n_frames, per_batch):
        k = np.arange(seq0, seq0 + per_batch)
        ev = np.where(k % 400 == 399, EVENT_STEP, 0).astype(np.uint8)
        ev[k == n_frames - 1] |= EVENT_END
        out.append(TelemetryBatch(
            trial_id=trial_id, seq0=seq0, t_s=k * 0.001,
            q=np.outer(np.sin(k * 0.001), np.arange(1, 8)), v=np.outer(np.cos(k * 0.001),
                                                                     np.arange(1, 8)),
            u_nm=np.zeros((per_batch, 4), np.float32), tau=(k % 400 / 400).astype(np.float32),
            belt_mps=np.zeros(per_batch, np.float32), push_n=np.zeros(per_batch, np.float32),
            stance=(k // 400 % 2).astype(np.uint8), events=ev))
    return out


def test_the_deployed_acl_lets_the_learner_record_the_robots_telemetry(
    redis_server: str, tmp_path: Path
) -> None:
    """The router of a deployment (users and shared/zenoh_acl.py's access control): only the
    ``robot`` role publishes telemetry, every authenticated role may receive it, so the
    recorder on the ``learner``'s session needs no rule of its own."""
    import zenoh

    from services.local.router import RouterSettings, router_config
    from shared.zenoh_acl import AccessPolicy

    users = ("learner", "robot")
    secrets = tmp_path / "secrets"
    secrets.mkdir()
    for user in users:
        (secrets / user).write_text(f"pw-{user}-{uuid.uuid4().hex}\n")
        (secrets / user).chmod(0o600)
    users_file = tmp_path / "users"
    users_file.write_text("".join(f"{u}:{(secrets / u).read_text().strip()}\n" for u in users))
    users_file.chmod(0o600)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = RouterSettings(zenoh=ZenohSettings(mode="router", listen=[endpoint]),
                              users_file=users_file, access=AccessPolicy(robot_ids=[ROBOT]))

    def client(user: str) -> ZenohSettings:
        return ZenohSettings(mode="client", connect=[endpoint], username=user,
                             password_file=secrets / user)

    eid = f"acl-{uuid.uuid4().hex[:8]}"
    tid = f"{eid}-i0-A-a0-{uuid.uuid4().hex[:16]}"
    store = _store(redis_server)
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(router_config(settings)))
        learner = stack.enter_context(open_session(client("learner")))
        robot_session = stack.enter_context(open_session(client("robot")))
        recorder = stack.enter_context(
            TelemetryRecorder(learner, store, experiment_id=eid, robot_id=ROBOT))
        pub = robot_session.declare_publisher(keys.robot_key(ROBOT, keys.ROBOT_TELEMETRY_LEAF))
        stack.callback(pub.undeclare)
        time.sleep(0.5)  # the subscription reaches the router and the publisher
        for batch in _batches(tid):
            pub.put(encode_telemetry(batch))
            time.sleep(0.001)
        deadline = time.monotonic() + 20.0
        while recorder.frames_recorded < 101 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert recorder.flush(timeout_s=20.0)
    rec = load_recorded(store, eid)[tid]
    assert rec.n == 101  # 0, 10, ..., 990 ms and the end at 999 ms
    np.testing.assert_allclose(rec.q[:, 2], 3 * np.sin(rec.t_s), atol=1e-6)
    assert np.flatnonzero(rec.events & EVENT_STEP).size == 2
    assert rec.events[-1] & EVENT_END
