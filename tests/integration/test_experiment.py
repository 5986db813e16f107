"""The experiment service on real pieces: a real redis-server (records, broker, gait cache), a
real Celery optimizer worker subprocess, the robot bridge (a zenoh router on a free loopback
port, multicast scouting off) with the simulated robot, and independent zenoh client sessions
sending preferences.

* a preference from an independent client session is accepted and told;
* a malformed preference is answered with an error naming the field, and the stored experiment
  is unchanged;
* the answer that finishes the experiment is acknowledged, though it ends the service's run while
  its handler still waits for Redis to write it;
* the service killed with SIGKILL and started again resumes from Redis: the prompt it was
  showing, then exactly the next batch an uninterrupted learner proposes.

These run without pre-solving (``presolve_next=False``: nothing here depends on it, and the one
worker stays free for the batches the tests wait for); pre-solving and pipelining are
``test_experiment_presolve.py``.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest

from services.learner.experiment_node import ExperimentClient
from services.learner.experiment_node import run as run_service
from services.learner.experiment_settings import ExperimentSettings
from services.learner.experiment_store import ExperimentStore
from services.learner.linecospar import LineCoSparNLP
from services.local.harness import (
    EmbeddedRobot,
    ExperimentServiceThread,
    ManagedProcess,
    gaitpref_process,
    wait_record,
)
from services.optimizer_worker.settings import OptimizerClientSettings
from shared.redis_client import RedisSettings
from shared.schemas.experiment import ExperimentRecord, Preference, PreferencePair
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(400)]

@pytest.fixture(scope="module")
def worker(redis_server: str, module_worker_factory: Callable[..., Any]) -> Any:
    """One optimizer worker (default solver options) on the session redis."""
    return module_worker_factory(redis_server)


@pytest.fixture(scope="module")
def robot() -> Iterator[EmbeddedRobot]:
    with EmbeddedRobot.running() as rig:
        yield rig


@pytest.fixture
def client(robot: EmbeddedRobot) -> Iterator[Any]:
    """An independent operator session (zenoh client of the bridge's router)."""

    def make(experiment_id: str) -> ExperimentClient:
        zs = ZenohSettings(mode="client", connect=[robot.endpoint])
        session = stack.enter_context(open_session(zs))
        return stack.enter_context(ExperimentClient(session, experiment_id))

    with ExitStack() as stack:
        yield make


def awaiting(rec: ExperimentRecord) -> bool:
    cur = rec.current
    return cur is not None and cur.phase == "awaiting_preference"


def preference_for(rec: ExperimentRecord) -> Preference:
    """Prefer the last walking gait of the current iteration to the other walking ones."""
    cur = rec.current
    assert cur is not None
    walking = [t.slot for t in cur.trials if t.walked]
    return Preference(
        experiment_id=rec.experiment_id, iteration=cur.iteration,
        pairs=[PreferencePair(winner=walking[-1], loser=s) for s in walking[:-1]],
        reason="test",
    )


def expected_next_batch(rec: ExperimentRecord, pref: Preference) -> list[list[float]]:
    """The batch an uninterrupted learner proposes after ``pref`` (computed independently)."""
    cur = rec.current
    assert cur is not None
    learner = LineCoSparNLP.from_state(rec.learner_state)
    slots = [t.slot for t in cur.trials]
    failed = [i for i, t in enumerate(cur.trials)
              if t.solve_status == "failed" or (t.summary is not None and not t.summary.walked)]
    learner.tell([(slots.index(p.winner), slots.index(p.loser)) for p in pref.pairs],
                 failed=failed)
    return [a.tolist() for a in learner.ask()]


def service_settings(
    eid: str, redis_url: str, robot: EmbeddedRobot, **overrides: Any
) -> ExperimentSettings:
    """The service of experiment ``eid``: records and workers on ``redis_url``, 6 iterations of
    5-step trials on ``robot``, no pre-solving."""
    rs = RedisSettings(url=redis_url)
    return ExperimentSettings(**{
        "experiment_id": eid, "redis": rs, "optimizer": OptimizerClientSettings(redis=rs),
        "zenoh": ZenohSettings.client([robot.endpoint]), "trial_steps": 5,
        "max_iterations": 6, "presolve_next": False, **overrides,
    })


def test_preferences_from_an_independent_client(
    redis_server: str, worker: Any, robot: EmbeddedRobot, client: Callable[[str], Any]
) -> None:
    eid = f"it-accept-{os.getpid()}"
    store = ExperimentStore.from_url(redis_server)
    operator = client(eid)
    settings = service_settings(eid, redis_server, robot, random_seed=0)
    stop = threading.Event()
    result: dict[str, Any] = {}

    def serve() -> None:
        try:
            result["record"] = run_service(settings=settings, stop=stop)
        except Exception as exc:  # reported by the assertions below
            result["error"] = exc

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        state = operator.wait_state(lambda s: s.phase == "awaiting_preference", timeout_s=240)
        assert len(state.judge) >= 2 and state.preference_key.endswith(f"{eid}/preference")
        rec = store.load(eid)
        assert rec is not None and awaiting(rec)
        assert rec.current is not None and rec.current.iteration == state.iteration
        assert all(t.gait_id and t.summary for t in rec.current.trials if t.walked)

        # malformed: an unknown slot, then not JSON -- errors naming the field, nothing changes
        bad = {"experiment_id": eid, "iteration": state.iteration, "message_id": "bad-1",
               "pairs": [{"winner": "Z", "loser": "A"}]}
        operator.send_raw(json.dumps(bad).encode())
        ack = operator.wait_for(
            lambda: next((a for a in operator.acks if a.message_id == "bad-1"), None), 10.0)
        assert not ack.accepted and ack.error is not None
        assert ack.error.field == "pairs[0].winner" and "Z" in ack.error.problem
        operator.send_raw(b"\xff not json")
        err = operator.wait_for(
            lambda: next((e for e in operator.errors if e.field == "payload"), None), 10.0)
        assert "JSON" in err.problem and err.fix
        assert operator.wait_for(
            lambda: next((e for e in operator.errors if e.message_id == "bad-1"), None), 10.0)
        assert store.load(eid) == rec  # not a byte of the record changed
        assert [e["kind"] for e in store.log(eid)].count("rejected") == 2

        # a valid preference from this independent session is accepted and told
        pref = preference_for(rec)
        expected = expected_next_batch(rec, pref)
        ack = operator.prefer(pref, timeout_s=15.0)
        assert ack.accepted and not ack.duplicate and ack.a_star is not None
        told = wait_record(store, eid, lambda r: len(r.iterations) > state.iteration + 1,
                           timeout_s=180.0)
        it = told.iterations[state.iteration]
        assert it.phase == "told" and it.preference is not None
        assert it.preference.message_id == pref.message_id and it.a_star == ack.a_star
        assert told.iterations[state.iteration + 1].actions == expected
        # the same message again is a duplicate: acknowledged, nothing told twice
        again = operator.prefer(pref, timeout_s=15.0)
        assert again.accepted and again.duplicate
        assert store.load(eid).applied_message_ids.count(pref.message_id) == 1  # type: ignore[union-attr]
    finally:
        stop.set()
        thread.join(timeout=120)
    assert not thread.is_alive()
    assert "error" not in result, result.get("error")


def test_the_last_answer_is_acknowledged_though_it_ends_the_run(
    redis_server: str, worker: Any, robot: EmbeddedRobot, client: Callable[[str], Any],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The last answer finishes the experiment, and the run returns while that answer's handler
    is still waiting for Redis to write it: closing the node waits for the handler, and the
    acknowledgement gets out. No lingering here (``finished_linger_s=0``): the wait alone does
    it."""
    from services.learner.experiment import ExperimentService

    written = ExperimentService._written

    def slow_write(self: ExperimentService, ack: Any) -> Any:
        time.sleep(1.0)  # a slow append-only-file write (wait_written waits up to 3 s)
        return written(self, ack)

    monkeypatch.setattr(ExperimentService, "_written", slow_write)
    eid = f"it-last-{os.getpid()}"
    store = ExperimentStore.from_url(redis_server)
    operator = client(eid)
    settings = service_settings(eid, redis_server, robot, random_seed=0, max_iterations=1,
                                finished_linger_s=0.0)
    with ExperimentServiceThread(settings) as service:  # an error it raised fails the exit
        rec = wait_record(store, eid, awaiting, timeout_s=240)
        ack = operator.prefer(preference_for(rec), timeout_s=15.0)
        assert ack.accepted and not ack.duplicate
        service.thread.join(timeout=30.0)
        assert not service.thread.is_alive(), "the service did not end after the last iteration"
    record = service.result["record"]
    assert record.status == "finished" and record.iterations_done == 1


def test_killed_service_resumes_from_redis(
    redis_server: str, worker: Any, robot: EmbeddedRobot, client: Callable[[str], Any],
    tmp_path: Path,
) -> None:
    eid = f"it-resume-{os.getpid()}"
    store = ExperimentStore.from_url(redis_server)
    args = ["--id", eid, "--redis", redis_server, "--broker", redis_server,
            "--connect", robot.endpoint, "--trial-steps", "5", "--iterations", "6",
            "--seed", "1", "--no-presolve-next"]
    procs: list[ManagedProcess] = []

    def start() -> ManagedProcess:
        """``gaitpref experiment run`` as a subprocess."""
        p = gaitpref_process(["experiment", "run", *args],
                             log_path=tmp_path / f"service{len(procs)}.log",
                             stop_timeout_s=60.0).start()
        procs.append(p)
        return p

    operator = client(eid)
    try:
        # 1. killed while it shows a prompt: the restarted service shows the same prompt
        first = start()
        rec = wait_record(store, eid, awaiting, timeout_s=240)
        first.kill()
        assert store.load(eid) == rec
        n_seen = len(operator.states)
        start()
        it0 = rec.current.iteration  # type: ignore[union-attr]
        state = operator.wait_for(lambda: next(
            (s for s in operator.states[n_seen:]
             if s.phase == "awaiting_preference" and s.iteration == it0), None), 60.0)
        assert [s.slot for s in state.slots] == [t.slot for t in rec.current.trials]  # type: ignore[union-attr]
        assert store.load(eid) == rec  # resuming re-ran nothing
        log_text = (tmp_path / "service1.log").read_text()
        assert "resumed at revision" in log_text

        # 2. answered, then killed while the next batch is being solved: same next batch
        pref = preference_for(rec)
        expected = expected_next_batch(rec, pref)
        assert operator.prefer(pref, timeout_s=15.0).accepted
        nxt = wait_record(store, eid, lambda r: len(r.iterations) > len(rec.iterations),
                          timeout_s=30)
        procs[-1].kill()
        assert nxt.iterations[-1].actions == expected
        start()
        resumed = wait_record(
            store, eid, lambda r: r.iterations_done > nxt.iterations_done or awaiting(r),
            timeout_s=240,
        )
        assert resumed.iterations[: len(rec.iterations)] == nxt.iterations[: len(rec.iterations)]
        assert resumed.iterations[len(rec.iterations)].actions == expected
        assert resumed.applied_message_ids == [pref.message_id]
    finally:
        for p in procs:
            p.stop()
