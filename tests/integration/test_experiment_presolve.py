"""Pre-solving and pipelining of the experiment service on real pieces: a redis-server of this
module (broker, result backend, gait cache, records), one real Celery optimizer worker with two
pool processes, the robot bridge with the simulated robot (zenoh on loopback, multicast
scouting off) and independent zenoh clients (operator, a listener of the robot's gait key).

The gaits are solved cheaply (10 nodes, no certificate: none of this needs a certified gait)
and run under a test operator's override (``allow_uncertified_gaits``).

* a pre-solve hit is served without solving again (the cache's solve counter is unchanged);
* a stale pre-solve is cancelled and never sent to the robot;
* pipelining: a gait goes to the robot as soon as it is ready while the other still solves.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
import redis

from services.learner.experiment import make_learner
from services.learner.experiment_adapters import CelerySolveClient
from services.learner.experiment_node import ExperimentClient
from services.learner.experiment_settings import ExperimentSettings
from services.learner.experiment_store import ExperimentStore
from services.learner.linecospar import LineCoSparNLP
from services.local.harness import (
    EmbeddedRobot,
    ExperimentServiceThread,
    RedisServer,
    wait_record,
)
from services.optimizer_worker.cache import GaitCache
from services.optimizer_worker.settings import OptimizerClientSettings
from shared import keys
from shared.action_space import ActionSpace
from shared.redis_client import RedisSettings
from shared.schemas.bridge import GaitCommand
from shared.schemas.experiment import ExperimentRecord, Preference, PreferencePair
from shared.schemas.gait import SolverOptions
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(300)]

#: Cheap gaits: 10 nodes, no certificate, no Poincare map.
CHEAP = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False, poincare_stability=False)
SPACE = ActionSpace.paper_default()
#: Gaits that solve quickly with :data:`CHEAP`, used to keep the workers busy.
FILLERS = [[0.5, 0.5, 0.17, -0.4, 0.35], [0.3, 0.5, 0.13, -0.5, 0.3],
           [0.45, 0.5, 0.19, -0.5, 0.25], [0.35, 0.6, 0.11, -0.3, 0.3]]


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A redis-server of this module only (its gait cache holds only this module's gaits)."""
    with RedisServer(tmp_path_factory.mktemp("redis-presolve")) as server:
        yield server.url


@pytest.fixture(scope="module")
def worker(redis_url: str, module_worker_factory: Callable[..., Any]) -> Any:
    """One Celery worker with two pool processes, cheap solver options."""
    return module_worker_factory(redis_url, concurrency=2, solver_options=CHEAP)


@pytest.fixture(scope="module")
def robot() -> Iterator[EmbeddedRobot]:
    with EmbeddedRobot.running() as rig:
        yield rig


@pytest.fixture
def r(redis_url: str, worker: Any) -> redis.Redis:
    """The module's Redis, its gait cache emptied (the broker's queues stay)."""
    client = redis.Redis.from_url(redis_url)
    for key in client.scan_iter(f"{keys.CACHE_PREFIX}:*"):
        client.delete(key)
    return client


@pytest.fixture
def sessions(robot: EmbeddedRobot) -> Iterator[Callable[[], Any]]:
    """Open independent zenoh client sessions of the bridge's router."""
    with ExitStack() as stack:
        yield lambda: stack.enter_context(
            open_session(ZenohSettings.client([robot.endpoint])))


def settings_for(eid: str, redis_url: str, robot: EmbeddedRobot, **overrides: Any
                 ) -> ExperimentSettings:
    rs = RedisSettings(url=redis_url)
    base: dict[str, Any] = {
        "experiment_id": eid, "redis": rs,
        "optimizer": OptimizerClientSettings(redis=rs, solver_options=CHEAP),
        "zenoh": ZenohSettings.client([robot.endpoint]), "trial_steps": 4,
        "max_iterations": 2, "allow_uncertified_gaits": True,
        "uncertified_override_by": "integration-test",
    }
    return ExperimentSettings(**{**base, **overrides})


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise TimeoutError(f"not {what} after {timeout_s} s")


def awaiting(iteration: int) -> Callable[[ExperimentRecord], bool]:
    def check(rec: ExperimentRecord) -> bool:
        cur = rec.current
        return cur is not None and cur.iteration == iteration and \
            cur.phase == "awaiting_preference"
    return check


def next_batch(rec: ExperimentRecord, prefs: list[tuple[int, int]],
               ties: list[tuple[int, int]] | None = None) -> list[list[float]]:
    """The learner's next batch after this answer to the current iteration (computed here)."""
    learner = LineCoSparNLP.from_state(rec.learner_state)
    learner.tell(prefs, failed=[], ties=ties)
    return [a.tolist() for a in learner.ask()]


def settle_cancel_flags(r: redis.Redis, *, quiet_s: float = 1.0, timeout_s: float = 30.0
                        ) -> None:
    """Wait until solve cancel flags exist and their number has not changed for ``quiet_s``."""
    deadline = time.monotonic() + timeout_s
    seen, since = -1, time.monotonic()
    while time.monotonic() < deadline:
        n = sum(1 for _ in r.scan_iter(f"{keys.SOLVE_CANCEL_PREFIX}:*"))
        if n != seen:
            seen, since = n, time.monotonic()
        elif n > 0 and time.monotonic() - since >= quiet_s:
            return
        time.sleep(0.05)
    raise AssertionError(f"the cancel flags did not settle in {timeout_s} s ({seen} set)")


def idle(r: redis.Redis) -> bool:
    """No solve queued, none delivered and unacknowledged (running), no single-flight lock."""
    queued = sum(int(r.llen(k)) for k in r.scan_iter(f"{keys.SOLVE_QUEUE}*")
                 if r.type(k) == b"list")
    running = int(r.hlen("unacked")) if r.exists("unacked") else 0
    locks = next(iter(r.scan_iter(f"{keys.CACHE_PREFIX}:*:lock:*")), None)
    return queued == 0 and running == 0 and locks is None


def solves_of(r: redis.Redis, gait_id: str) -> tuple[int, int]:
    """The cache's solve counters: all solves of the namespace, solves of this gait."""
    key = GaitCache.parse_id(gait_id)
    stats = r.hgetall(key.stats)
    return (int(stats.get(b"solves", 0)),
            int(stats.get(f"solves|{key.action_key}".encode(), 0)))


def test_a_presolve_hit_is_served_without_solving_again(
    r: redis.Redis, redis_url: str, robot: EmbeddedRobot, sessions: Callable[[], Any]
) -> None:
    eid = f"it-hit-{os.getpid()}"
    store = ExperimentStore.from_url(redis_url)
    settings = settings_for(eid, redis_url, robot, random_seed=3)
    gait_id = CelerySolveClient(settings.optimizer).gait_id
    with ExperimentClient(sessions(), eid) as operator, ExperimentServiceThread(settings):
        rec = wait_record(store, eid, awaiting(0))
        walking = [t.slot for t in rec.iterations[0].trials if t.walked]
        assert walking == ["A", "B"], rec.iterations[0].trials  # else nothing to compare
        expected = next_batch(rec, [(1, 0)])
        ids = [gait_id(a) for a in expected]
        # every pre-solve finished (the answer's next batch cached), nothing queued or running
        wait_until(lambda: all(r.exists(i) for i in ids) and idle(r), 120,
                   "pre-solved and idle")
        solves_before = [solves_of(r, i) for i in ids]
        pref = Preference(experiment_id=eid, iteration=0,
                          pairs=[PreferencePair(winner="B", loser="A")])
        assert operator.prefer(pref, timeout_s=15.0).accepted
        nxt = wait_record(store, eid, lambda x: len(x.iterations) == 2 and all(
            t.trial_done for t in x.iterations[1].trials))
    it = nxt.iterations[1]
    assert it.actions == expected
    for t in it.trials:
        assert t.presolved and t.solve_status == "solved" and t.gait_id == gait_id(t.action), t
        assert t.solved_at_unix_s is not None
        assert t.solved_at_unix_s <= nxt.iterations[0].preference_received_at_unix_s  # type: ignore[operator]
    # not one solve since the answer: the gaits came from the pre-solves
    assert [solves_of(r, i) for i in ids] == solves_before
    assert all(per_gait == 1 for _, per_gait in solves_before)
    turns = nxt.turnarounds()
    assert [t.iteration for t in turns] == [0] and turns[0].fully_presolved
    assert it.first_command_at_unix_s is not None and it.batch_ready_at_unix_s is not None
    assert it.batch_ready_at_unix_s == max(t.solved_at_unix_s for t in it.trials)  # type: ignore[type-var]
    assert turns[0].to_batch_ready_s is not None and turns[0].to_batch_ready_s <= 0.0
    assert turns[0].to_first_command_s == pytest.approx(
        it.first_command_at_unix_s - nxt.iterations[0].preference_received_at_unix_s)  # type: ignore[operator]


def test_a_stale_presolve_is_cancelled_and_never_sent_to_the_robot(
    r: redis.Redis, redis_url: str, robot: EmbeddedRobot, sessions: Callable[[], Any],
    worker: Any,
) -> None:
    eid = f"it-stale-{os.getpid()}"
    store = ExperimentStore.from_url(redis_url)
    settings = settings_for(eid, redis_url, robot, random_seed=5)
    gait_id = CelerySolveClient(settings.optimizer).gait_id
    commands: list[GaitCommand] = []
    listener = sessions()
    sub = listener.declare_subscriber(
        keys.robot_key(robot.robot_id, keys.GAIT_LEAF),
        lambda s: commands.append(GaitCommand.model_validate_json(s.payload.to_bytes())))
    try:
        with ExperimentClient(sessions(), eid) as operator, ExperimentServiceThread(settings):
            # once the batch is solved (the pre-solves are being submitted), real solves of
            # other gaits take the workers first: some pre-solves are surely unfinished when
            # the answer comes
            wait_record(store, eid, lambda x: x.current is not None and all(
                t.solve_status != "pending" for t in x.current.trials))
            fillers = CelerySolveClient(settings.optimizer).submit(FILLERS)
            rec = wait_record(store, eid, awaiting(0))
            assert [t.slot for t in rec.iterations[0].trials if t.walked] == ["A", "B"]
            winner = next_batch(rec, [(0, 1)])
            others = next_batch(rec, [(1, 0)]) + next_batch(rec, [], ties=[(0, 1)])
            # (a next batch may hold a gait of this batch again: that one ran legitimately)
            stale = [a for a in others if a not in winner and a not in rec.iterations[0].actions]
            assert stale
            # answered at once: the pre-solves of the other answers are queued or running
            pref = Preference(experiment_id=eid, iteration=0,
                              pairs=[PreferencePair(winner="A", loser="B")])
            assert operator.prefer(pref, timeout_s=15.0).accepted
            # the cancels reach Redis from the pre-solves' own threads, a moment after the ack:
            # a pre-solve may finish in between (legitimately); once the cancel flags are all
            # set, what is not cached yet must never be
            settle_cancel_flags(r)
            unfinished = [a for a in stale if not r.exists(gait_id(a)) and a not in FILLERS]
            assert unfinished, "every pre-solve finished before the answer: nothing to cancel"
            nxt = wait_record(store, eid, lambda x: len(x.iterations) == 2 and all(
                t.trial_done for t in x.iterations[1].trials))
            wait_until(lambda: idle(r), 120, "idle")
            fillers.cancel()
    finally:
        sub.undeclare()
    assert nxt.iterations[1].actions == winner
    # the cancelled pre-solves: revoked (Celery's REVOKED state) and never solved to the end
    revoked = [k for k in r.scan_iter("celery-task-meta-*") if b'"REVOKED"' in (r.get(k) or b"")]
    assert revoked, "no solve task ended REVOKED"
    assert not [a for a in unfinished if r.exists(gait_id(a))]
    # never sent to the robot: every gait command is one of the record's gaits, none stale
    sent = {tuple(c.action or ()) for c in commands}
    ran = {tuple(t.action) for it in nxt.iterations for t in it.trials if t.trial_id}
    assert sent and sent <= ran
    assert not sent & {tuple(a) for a in stale}
    assert {t.trial_id for it in nxt.iterations for t in it.trials if t.trial_id} >= {
        c.trial_id for c in commands}


def test_a_gait_runs_as_soon_as_it_is_ready_while_the_other_solves(
    r: redis.Redis, redis_url: str, robot: EmbeddedRobot, sessions: Callable[[], Any],
    tmp_path: Path,
) -> None:
    eid = f"it-pipe-{os.getpid()}"
    store = ExperimentStore.from_url(redis_url)
    settings = settings_for(eid, redis_url, robot, random_seed=7, presolve_next=False,
                            max_iterations=1)
    first = [a.tolist() for a in make_learner(settings.experiment_config(), SPACE).ask()]
    solver = CelerySolveClient(settings.optimizer)
    # gait B is in the cache already, gait A is not: B is ready first and must not wait for A
    got = list(solver.submit([first[1]]).as_completed(timeout_s=120))
    assert got[0].success, got
    assert not r.exists(solver.gait_id(first[0]))
    with ExperimentClient(sessions(), eid) as operator, ExperimentServiceThread(settings):
        rec = wait_record(store, eid, lambda x: x.current is not None and all(
            t.trial_done for t in x.current.trials))
        states = list(operator.states)
    a, b = rec.iterations[0].trials
    assert b.solve_cache_hit and not a.solve_cache_hit
    assert b.command_at_unix_s is not None and a.solved_at_unix_s is not None
    assert b.command_at_unix_s < a.solved_at_unix_s  # B on the robot while A was solving
    assert rec.iterations[0].first_command_at_unix_s == b.command_at_unix_s
    if a.solve_status == "solved":
        assert a.command_at_unix_s is not None and a.command_at_unix_s > b.command_at_unix_s
    running = [s.message for s in states if "running gait B" in s.message]
    assert running and "A still solving" in running[0], [s.message for s in states]
