"""Trials across faults (issue 12, items 2 and 3), every piece a real process on loopback: a
redis-server (records, broker, gait cache), a Celery optimizer worker, a zenoh router, the robot
bridge (a client of it), the simulated robot paced in real time (a client), and the
experiment service (``gaitpref experiment run``, a client) killed with SIGKILL and restarted.
An operator (a zenoh client session in this test) answers every prompt; a probe counts the
trials that started walking at the robot (``robot/status`` ``running``) per iteration and slot.

* idempotent trials: the service SIGKILLed mid-trial 5 times resumes every time with the trial
  it left (adopting its summary or waiting for it), so every iteration is judged by the
  operator, no gait walks twice and no refusal is stored;
* liveness, not timeouts: the bridge SIGKILLed mid-trial marks the trial aborted with the reason
  within seconds (the bridge's liveliness token is gone), and the restarted bridge gets the gait
  again under a new trial id; then the same with the router.
"""

from __future__ import annotations

import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from services.learner.experiment_node import ExperimentClient
from services.learner.experiment_store import ExperimentStore
from services.local.harness import (
    ManagedProcess,
    client_session,
    endpoint_port,
    gaitpref_process,
    loopback_endpoint,
    router_process,
    sim_robot_process,
    wait_alive,
    wait_port,
)
from shared import keys
from shared.schemas.bridge import RobotStatus
from shared.schemas.experiment import (
    ExperimentRecord,
    Preference,
    PreferencePair,
    TrialRecord,
)

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(420)]

ROBOT = "amber3m-sim"
#: Trial ids: ``<experiment>-i<iteration>-<slot>-a<attempt>-<hex>``.
_TRIAL_ID = re.compile(r"-i(\d+)-([A-Z])-a\d+-[0-9a-f]+$")


@dataclass
class Rig:
    """The router, the bridge and the robot (restartable), a client session of the router."""

    endpoint: str
    logdir: Path
    session: Any
    router: ManagedProcess
    bridge: ManagedProcess
    robot: ManagedProcess
    #: ``(trial_id, wall time)`` of every ``robot/status`` ``running`` seen.
    started: list[tuple[str, float]] = field(default_factory=list)
    _n: Counter[str] = field(default_factory=Counter)

    def _log(self, name: str) -> Path:
        self._n[name] += 1
        return self.logdir / f"{name}{self._n[name]}.log"

    def start_router(self) -> None:
        self.router = router_process(self.endpoint, log_path=self._log("router")).start()
        wait_port(endpoint_port(self.endpoint))

    def start_bridge(self) -> None:
        """The bridge: a client of the router (a client reconnects to a restarted router)."""
        self.bridge = gaitpref_process(
            ["bridge", "--robot-id", ROBOT, "--connect", self.endpoint],
            env={"GAITPREF_BRIDGE_ZENOH__MODE": "client", "GAITPREF_BRIDGE_ZENOH__LISTEN": "[]"},
            log_path=self._log("bridge")).start()

    def walks(self, experiment_id: str) -> Counter[tuple[int, str]]:
        """Trials of ``experiment_id`` that started walking, per (iteration, slot)."""
        out: Counter[tuple[int, str]] = Counter()
        for tid, _ in list(self.started):
            m = _TRIAL_ID.search(tid)
            if m and tid.startswith(f"{experiment_id}-i"):
                out[(int(m.group(1)), m.group(2))] += 1
        return out


@pytest.fixture(scope="module")
def worker(redis_server: str, module_worker_factory: Callable[..., Any]) -> Any:
    return module_worker_factory(redis_server)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    logdir = tmp_path_factory.mktemp("trial-resilience")
    endpoint = loopback_endpoint()
    none = ManagedProcess(["true"])
    r = Rig(endpoint, logdir, None, none, none, none)
    try:
        r.start_router()
        r.start_bridge()
        r.robot = sim_robot_process(endpoint, ROBOT, real_time_factor=1.0,
                                    log_path=logdir / "robot.log").start()
        r.session = client_session(endpoint)
        wait_alive(r.session, ROBOT)

        def on_status(sample: Any) -> None:
            try:
                status = RobotStatus.model_validate_json(sample.payload.to_bytes())
            except ValueError:
                return
            if status.state == "running" and status.trial_id:
                r.started.append((status.trial_id, time.time()))

        sub = r.session.declare_subscriber(keys.robot_key(ROBOT, keys.ROBOT_STATUS_LEAF),
                                           on_status)
        yield r
        sub.undeclare()
    finally:
        if r.session is not None:
            r.session.close()
        for p in (r.robot, r.bridge, r.router):  # clients before their routers
            p.stop()


class Operator:
    """Answers every prompt of one experiment (prefers slot B), resending the same message until
    the record shows it told (a preference sent while the service is down is not lost)."""

    def __init__(self, session: Any, store: ExperimentStore, experiment_id: str) -> None:
        self.store = store
        self.eid = experiment_id
        self.client = ExperimentClient(session, experiment_id).start()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        sent: dict[int, Preference] = {}
        while not self.stop.wait(0.2):
            rec = self.store.load(self.eid)
            cur = None if rec is None else rec.current
            if cur is None or cur.phase != "awaiting_preference":
                continue
            walking = [t.slot for t in cur.trials if t.walked]
            pref = sent.setdefault(cur.iteration, Preference(
                experiment_id=self.eid, iteration=cur.iteration, reason="test operator",
                pairs=[PreferencePair(winner=walking[-1], loser=s) for s in walking[:-1]]))
            try:
                self.client.prefer(pref, timeout_s=2.0)
            except Exception:  # the service is down or starting: send it again
                continue

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5.0)
        self.client.close()


def service(rig: Rig, redis_url: str, eid: str, *, iterations: int, name: str) -> ManagedProcess:
    """``gaitpref experiment run`` of ``eid`` (5-step trials, no pre-solving), started."""
    return gaitpref_process(
        ["experiment", "run", "--id", eid, "--redis", redis_url, "--broker", redis_url,
         "--connect", rig.endpoint, "--trial-steps", "5", "--iterations", str(iterations),
         "--seed", "3", "--no-presolve-next"],
        log_path=rig.logdir / f"{name}.log", stop_timeout_s=30.0).start()


def wait_record(store: ExperimentStore, eid: str, predicate: Callable[[ExperimentRecord], Any],
                timeout_s: float, *, period_s: float = 0.05) -> Any:
    """The first truthy ``predicate(record)``, polled every ``period_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rec = store.load(eid)
        got = None if rec is None else predicate(rec)
        if got:
            return got
        time.sleep(period_s)
    raise TimeoutError(f"{eid}: not met in {timeout_s} s: {store.load(eid)}")


def walking_trial(rig: Rig, exclude: set[str]) -> Callable[[ExperimentRecord], str | None]:
    """A predicate: the trial id in flight in the record that the robot reports walking."""

    def pred(rec: ExperimentRecord) -> str | None:
        cur = rec.current
        if cur is None:
            return None
        walking = {tid for tid, _ in list(rig.started)}
        for t in cur.trials:
            if (t.trial_id and t.summary is None and t.trial_id not in exclude
                    and t.trial_id in walking):
                return t.trial_id
        return None

    return pred


def check_judged(rec: ExperimentRecord, iterations: int) -> int:
    """Every iteration with two walking gaits judged by the operator (the others are told
    automatically only for a gait that failed to solve or fell on its own, never for a lost
    link); no refusal stored; each summary its trial's. Returns the iterations judged."""
    assert rec.status == "finished" and rec.iterations_done == iterations
    judged = 0
    for it in rec.iterations:
        assert it.told is not None
        for t in it.trials:
            assert t.not_run_reason == "", t
            if t.solve_status == "solved":
                assert t.summary is not None, t
                assert t.summary.trial_id == t.trial_id
                assert t.summary.outcome != "watchdog", t
        if sum(t.walked for t in it.trials) >= 2:
            assert not it.told.automatic and it.preference is not None, it
            judged += 1
        else:
            print(f"iteration {it.iteration} told automatically: "
                  f"{[(t.slot, t.status, t.solve_message[:80]) for t in it.trials]}")
    return judged


def test_a_service_killed_mid_trial_5_times_walks_no_gait_twice(
    rig: Rig, redis_server: str, worker: Any,
) -> None:
    eid = "trials-kill"
    store = ExperimentStore.from_url(redis_server)
    operator = Operator(rig.session, store, eid)
    n_it = 4
    procs = [service(rig, redis_server, eid, iterations=n_it, name="kill-service0")]
    killed: set[str] = set()
    mid_trial = 0
    delays_s = (0.2, 1.5, 0.8, 2.0, 0.0, 0.5, 1.0)  # resumed while it runs, or after it ended
    try:
        while mid_trial < 5:
            tid = wait_record(store, eid, walking_trial(rig, killed), timeout_s=240)
            time.sleep(delays_s[len(killed) % len(delays_s)])
            procs[-1].kill()
            killed.add(tid)
            rec = store.load(eid)
            assert rec is not None
            if _slot_of(rec, tid).summary is None:  # killed before it stored the outcome
                mid_trial += 1
            procs.append(service(rig, redis_server, eid, iterations=n_it,
                                 name=f"kill-service{len(procs)}"))
        assert procs[-1].wait(timeout_s=300) == 0, procs[-1].log()
    finally:
        operator.close()
        for p in procs:
            p.stop()
    rec = store.load(eid)
    assert rec is not None
    judged = check_judged(rec, n_it)
    assert judged >= n_it - 1
    walks = dict(rig.walks(eid))
    ran = [(it.iteration, t.slot) for it in rec.iterations for t in it.trials
           if t.solve_status == "solved"]
    assert sorted(walks) == sorted(ran)
    assert all(v == 1 for v in walks.values()), f"a gait walked twice: {walks}"
    # each trial killed mid-way was resolved by asking the bridge, none sent again
    resumed = "".join((rig.logdir / f"kill-service{n}.log").read_text()
                      for n in range(1, len(procs)))
    adopted = resumed.count("its summary is adopted") + resumed.count("still runs: adopted")
    assert adopted == mid_trial, resumed[-3000:]
    kinds = [a.kind for it in rec.iterations for t in it.trials for a in t.aborted_attempts]
    print(f"\nkilled 5 times: {resumed.count('its summary is adopted')} trials had finished, "
          f"{resumed.count('still runs: adopted')} were still running; aborted attempts "
          f"{kinds}; walks per gait {walks}; {len(killed)} kills; {judged} of {n_it} "
          "iterations judged by the operator")


def _aborted(tid: str) -> Callable[[ExperimentRecord], Any]:
    def pred(rec: ExperimentRecord) -> Any:
        cur = rec.current
        for it in rec.iterations if cur is None else [cur]:
            for t in it.trials:
                for a in t.aborted_attempts:
                    if a.trial_id == tid:
                        return a
        return None

    return pred


def _slot_of(rec: ExperimentRecord, tid: str) -> TrialRecord:
    return next(t for it in rec.iterations for t in it.trials
                if tid in {t.trial_id, *(a.trial_id for a in t.aborted_attempts)})


def test_a_lost_bridge_or_router_aborts_the_trial_in_seconds_and_it_is_retried(
    rig: Rig, redis_server: str, worker: Any,
) -> None:
    eid = "trials-link"
    store = ExperimentStore.from_url(redis_server)
    operator = Operator(rig.session, store, eid)
    proc = service(rig, redis_server, eid, iterations=2, name="link-service")
    figures: dict[str, float] = {}
    lost: dict[str, str] = {}
    try:
        for what in ("bridge", "router"):
            tid = wait_record(store, eid, walking_trial(rig, set(lost.values())), timeout_s=240)
            time.sleep(0.5)
            t_kill = time.time()
            if what == "bridge":
                rig.bridge.kill()
            else:
                rig.router.kill()
            aborted = wait_record(store, eid, _aborted(tid), timeout_s=30, period_s=0.02)
            figures[what] = time.time() - t_kill
            figures[f"{what}_stored"] = aborted.aborted_at_unix_s - t_kill
            lost[what] = tid
            assert aborted.kind == "link_lost"
            assert "alive/bridge" in aborted.reason, aborted.reason
            if what == "bridge":  # the learner's session still has its router: it tells why
                operator.client.wait_for(lambda tid=tid: next(
                    (sl for st in operator.client.states for sl in st.slots
                     if sl.trial_id == tid and sl.reason.startswith("run again (link_lost)")),
                    None), 10.0)
            # a restarted bridge (or router): the gait is run again, a new trial id
            t_back = time.time()
            if what == "bridge":
                rig.start_bridge()
            else:
                rig.start_router()
            wait_record(store, eid, lambda r, tid=tid: _slot_of(r, tid).trial_id != tid,
                        timeout_s=120)
            figures[f"{what}_retry"] = time.time() - t_back
            wait_record(store, eid, lambda r, tid=tid: _slot_of(r, tid).summary is not None,
                        timeout_s=120)
        assert proc.wait(timeout_s=240) == 0, proc.log()
    finally:
        operator.close()
        proc.stop()
    rec = store.load(eid)
    assert rec is not None
    check_judged(rec, 2)
    for what, tid in lost.items():
        t = _slot_of(rec, tid)
        assert [a.trial_id for a in t.aborted_attempts] == [tid], (what, t)
        assert t.trial_id != tid and t.walked
    print(f"\nabort seen in the store after the SIGKILL of the bridge {figures['bridge']:.2f} s "
          f"(stored {figures['bridge_stored']:.2f} s), of the router {figures['router']:.2f} s "
          f"(stored {figures['router_stored']:.2f} s); the gait sent again "
          f"{figures['bridge_retry']:.1f} s / {figures['router_retry']:.1f} s after the restart")
    for what in ("bridge", "router"):
        assert figures[what] <= 4.0, figures  # 2 s is the goal; margin for a loaded machine
