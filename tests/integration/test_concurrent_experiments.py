"""Three experiments at once on one worker pool, each with its own robot and its own operator,
on the locked-down zenoh network.

Real pieces: a redis-server (records, broker, gait cache), one Celery worker with two pool
processes (cheap gaits), one zenoh router that authenticates every session and filters it with
the deployment's access control (:mod:`shared.zenoh_acl`: operator ``alice`` may answer
experiment ``A`` only, ``bob`` ``B``, ``carol`` ``C``), three bridges and three simulated robots
(one robot per experiment: a robot walks one trial at a time), three experiment services and
three operators, each its own zenoh session.

* each experiment progresses to its end, answered by its own operator only;
* an answer sent to another experiment's key is dropped by the router (the operator may not
  publish there): no ack, nothing in that experiment's record or log;
* an answer for another experiment sent on the operator's own key is rejected by its own
  experiment (``experiment_id``), with the reason, and recorded in no other experiment;
* ``gaitpref experiment status`` shows each finished with its own operator and robot, and
  ``gaitpref experiment export`` of one holds its own answers, every trial and every solved
  gait (read from the workers' gait cache), and the posterior.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest

from services.learner.experiment_node import ExperimentClient
from services.learner.experiment_settings import ExperimentSettings
from services.learner.experiment_store import ExperimentStore
from services.local.harness import ExperimentServiceThread, free_port, wait_alive
from services.local.router import RouterSettings, router_config
from services.optimizer_worker.settings import OptimizerClientSettings
from services.robot_bridge.bridge import Bridge
from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
from services.robot_bridge.sim_robot import SimRobot
from shared.errors import ServiceUnavailableError
from shared.redis_client import RedisSettings
from shared.schemas.experiment import ExperimentRecord, Preference, PreferencePair
from shared.schemas.gait import SolverOptions
from shared.transport import open_session
from shared.zenoh_acl import AccessPolicy
from shared.zenoh_settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(300)]

CHEAP = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False, poincare_stability=False)
OPERATORS = ("alice", "bob", "carol")
USERS = ("learner", "bridge", "robot", *(f"operator-{o}" for o in OPERATORS))
#: How long an answer that must get no ack is waited for [s].
QUIET_S = 3.0


class Network:
    """The router's endpoint and a password file per user."""

    def __init__(self, endpoint: str, secrets: Path) -> None:
        self.endpoint = endpoint
        self.secrets = secrets

    def settings(self, user: str) -> ZenohSettings:
        return ZenohSettings(mode="client", connect=[self.endpoint], username=user,
                             password_file=self.secrets / user)


@pytest.fixture(scope="module")
def network(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Network, list[str]]]:
    """A locked-down router with three experiments' operators, three robots and their bridges
    (each a client of the router); yields the network and the experiment ids."""
    import zenoh

    work = tmp_path_factory.mktemp("concurrent")
    suffix = os.getpid()
    eids = [f"multi-{c}-{suffix}" for c in "abc"]
    secrets = work / "secrets"
    secrets.mkdir()
    lines = []
    for k, user in enumerate(USERS):
        password = f"pw-{k}-{time.monotonic_ns()}"
        (secrets / user).write_text(password + "\n")
        (secrets / user).chmod(0o600)
        lines.append(f"{user}:{password}\n")
    users_file = work / "users"
    users_file.write_text("".join(lines))
    users_file.chmod(0o600)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    policy = AccessPolicy(operators={o: [e] for o, e in zip(OPERATORS, eids, strict=True)})
    router = RouterSettings(zenoh=ZenohSettings(mode="router", listen=[endpoint]),
                            users_file=users_file, access=policy)
    net = Network(endpoint, secrets)
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(router_config(router)))
        watcher = stack.enter_context(open_session(net.settings("learner")))
        for eid in eids:
            rid = f"robot-{eid}"
            bsess = stack.enter_context(open_session(net.settings("bridge")))
            stack.enter_context(Bridge(bsess, BridgeSettings(robot_id=rid,
                                                             zenoh=net.settings("bridge"))))
            rsess = stack.enter_context(open_session(net.settings("robot")))
            stack.enter_context(SimRobot(rsess, SimRobotSettings(
                robot_id=rid, zenoh=net.settings("robot"), real_time_factor=0.0)))
        for eid in eids:
            wait_alive(watcher, f"robot-{eid}")
        yield net, eids


@pytest.fixture(scope="module")
def worker(redis_server: str, module_worker_factory: Callable[..., Any]) -> Any:
    return module_worker_factory(redis_server, concurrency=2, solver_options=CHEAP)


def awaiting(rec: ExperimentRecord | None) -> bool:
    cur = None if rec is None else rec.current
    return cur is not None and cur.phase == "awaiting_preference"


def answer_for(rec: ExperimentRecord, operator: str) -> Preference:
    cur = rec.current
    assert cur is not None
    walked = [t.slot for t in cur.trials if t.walked]
    return Preference(experiment_id=rec.experiment_id, iteration=cur.iteration,
                      pairs=[PreferencePair(winner=walked[0], loser=s) for s in walked[1:]],
                      reason=f"by {operator}")


def test_three_experiments_progress_and_keep_their_answers_apart(
    redis_server: str, worker: Any, network: tuple[Network, list[str]], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    net, eids = network
    rs = RedisSettings(url=redis_server)
    store = ExperimentStore.from_url(redis_server)
    ops = dict(zip(eids, OPERATORS, strict=True))
    t0 = time.monotonic()
    with ExitStack() as stack:
        for k, eid in enumerate(eids):
            stack.enter_context(ExperimentServiceThread(ExperimentSettings(
                experiment_id=eid, redis=rs,
                optimizer=OptimizerClientSettings(redis=rs, solver_options=CHEAP),
                zenoh=net.settings("learner"), robot_id=f"robot-{eid}", random_seed=k,
                trial_steps=4, max_iterations=2, presolve_next=False,
                allow_uncertified_gaits=True, uncertified_override_by="concurrent-test")))
        clients = {}
        for eid, op in ops.items():
            session = stack.enter_context(open_session(net.settings(f"operator-{op}")))
            clients[eid] = stack.enter_context(ExperimentClient(session, eid, operator=op))
        a, b, _c = eids
        alice = clients[a]
        # alice tries to answer bob's experiment on its key: the router drops it
        alice_on_b = stack.enter_context(ExperimentClient(alice.session, b, operator="alice"))
        sent_ids: dict[str, set[str]] = {eid: set() for eid in eids}
        stray: list[str] = []
        crossed = rejected = False
        deadline = time.monotonic() + 200.0
        while time.monotonic() < deadline:
            recs = {eid: store.load(eid) for eid in eids}
            if all(r is not None and r.status == "finished" for r in recs.values()):
                break
            for eid, rec in recs.items():
                if not awaiting(rec):
                    continue
                assert rec is not None
                pref = answer_for(rec, ops[eid])
                if eid == b and not crossed:
                    crossed = True
                    stray_pref = pref.model_copy(update={"message_id": f"stray-{time.time()}"})
                    stray.append(stray_pref.message_id)
                    with pytest.raises(ServiceUnavailableError):
                        alice_on_b.prefer(stray_pref, timeout_s=QUIET_S)
                if eid == b and not rejected:
                    # alice sends b's answer on her own key: a's service refuses it
                    rejected = True
                    wrong = pref.model_copy(update={"message_id": f"wrong-{time.time()}"})
                    stray.append(wrong.message_id)
                    ack = alice.prefer(wrong, timeout_s=30.0)
                    assert not ack.accepted and ack.experiment_id == a
                    assert ack.error is not None and ack.error.field == "experiment_id"
                    assert b in ack.error.problem and a in ack.error.fix
                ack = clients[eid].prefer(pref, timeout_s=30.0)
                assert ack.accepted, ack
                sent_ids[eid].add(pref.message_id)
            time.sleep(0.1)
        elapsed = time.monotonic() - t0
    assert crossed and rejected, "experiment B never asked for an answer"
    for eid in eids:
        rec = store.load(eid)
        assert rec is not None
        assert rec.status == "finished" and rec.iterations_done == 2, (eid, elapsed)
        applied = set(rec.applied_message_ids)
        assert sent_ids[eid], f"{eid} was never answered by its operator"
        assert applied == sent_ids[eid]  # its own operator's answers, all of them, only them
        for it in rec.iterations:
            if it.preference is not None:
                assert it.preference.operator == ops[eid]
        others = set().union(*(sent_ids[o] for o in eids if o != eid))
        assert not applied & others
        text = repr(store.log(eid))
        for mid in stray:
            # the rejected one is in a's log only (the experiment it was sent to)
            assert (mid in text) == (eid == a and mid.startswith("wrong-")), (eid, mid)
        for mid in others:
            assert mid not in text
    # the status of each, as the operators' CLI shows it
    import json

    from services.local.cli import main
    from shared.schemas.export import ExperimentExport

    capsys.readouterr()
    assert main(["experiment", "status", *eids, "--redis", redis_server, "--json"]) == 0
    status = {s["experiment_id"]: s for s in json.loads(capsys.readouterr().out)}
    for eid in eids:
        assert status[eid]["status"] == "finished" and status[eid]["iterations_done"] == 2
        assert status[eid]["operators"] == [ops[eid]]
        assert status[eid]["robot_id"] == f"robot-{eid}"
    assert main(["experiment", "list", "--redis", redis_server]) == 0
    listed = capsys.readouterr().out
    assert all(f"{eid}: finished, 2/2 iterations told" in listed for eid in eids)
    # the export of one: its own answers and trials, and the solved gaits from the real cache

    out = tmp_path / "a.json"
    assert main(["experiment", "export", a, "--redis", redis_server, "--cache-redis",
                 redis_server, "--out", str(out)]) == 0
    exp = ExperimentExport.model_validate_json(out.read_text())
    rec_a = store.load(a)
    assert rec_a is not None
    assert {e.message_id for e in exp.of_kind("preference")} == sent_ids[a]
    assert len(exp.of_kind("trial")) == sum(len(it.trials) for it in rec_a.iterations)
    solved = {t.gait_id for it in rec_a.iterations for t in it.trials
              if t.solve_status == "solved" and t.gait_id is not None}
    assert solved and {g.gait_id for g in exp.of_kind("gait")} == solved
    assert exp.posterior is not None and len(exp.posterior.mean) == len(exp.posterior.actions)
