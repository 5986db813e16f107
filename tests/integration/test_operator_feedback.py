"""An operator's preference, label, suggestion and undo through the locked-down zenoh network.

Real pieces: a redis-server (record, broker, gait cache), one Celery worker (cheap gaits), one
zenoh router that authenticates every session and filters it with the deployment's access
control (:mod:`shared.zenoh_acl`: operator ``alice`` may publish only on her own
``preference/alice`` key of her experiment), a bridge and a simulated robot, the experiment
service in a thread, and alice's session. Everything alice sends goes on her own key; the
service dispatches on ``schema_name``.

* a label (level 4) and a coactive suggestion on the gaits of iteration 0, then the
  preference: each acknowledged;
* an undo of that preference: acknowledged; iteration 0 awaits its answer again, a next batch
  already proposed is archived, and the record keeps the undone preference and the undo with
  who and when;
* the learner state in the record equals a replay, from the initial learner, of the op log
  (ask 0, label, suggest) -- bit for bit; the label and suggestion are in the export.
"""

from __future__ import annotations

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
from services.learner.operator_client import send_message
from services.learner.replay import AskOp, LabelOp, SuggestOp, replay_ops
from services.local.harness import free_port, wait_alive
from services.local.router import RouterSettings, router_config
from services.optimizer_worker.settings import OptimizerClientSettings
from services.robot_bridge.bridge import Bridge
from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
from services.robot_bridge.sim_robot import SimRobot
from shared.action_space import ActionSpace
from shared.redis_client import RedisSettings
from shared.schemas.experiment import (
    ExperimentRecord,
    Label,
    Preference,
    PreferencePair,
    Suggestion,
    Undo,
)
from shared.schemas.gait import SolverOptions
from shared.transport import open_session
from shared.zenoh_acl import AccessPolicy
from shared.zenoh_settings import ZenohSettings

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(240)]

CHEAP = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False, poincare_stability=False)
USERS = ("learner", "bridge", "robot", "operator-alice")


def _settings(endpoint: str, secrets: Path, user: str) -> ZenohSettings:
    return ZenohSettings(mode="client", connect=[endpoint], username=user,
                         password_file=secrets / user)


@pytest.fixture(scope="module")
def network(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, str]]:
    """A locked-down router (alice answers one experiment), a bridge and a sim robot; yields
    a ``user -> ZenohSettings`` function and the experiment id."""
    import zenoh

    work = tmp_path_factory.mktemp("feedback")
    eid = f"feedback-{os.getpid()}"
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
    router = RouterSettings(zenoh=ZenohSettings(mode="router", listen=[endpoint]),
                            users_file=users_file,
                            access=AccessPolicy(operators={"alice": [eid]}))

    def net(user: str) -> ZenohSettings:
        return _settings(endpoint, secrets, user)

    rid = f"robot-{eid}"
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(router_config(router)))
        watcher = stack.enter_context(open_session(net("learner")))
        bsess = stack.enter_context(open_session(net("bridge")))
        stack.enter_context(Bridge(bsess, BridgeSettings(robot_id=rid, zenoh=net("bridge"))))
        rsess = stack.enter_context(open_session(net("robot")))
        stack.enter_context(SimRobot(rsess, SimRobotSettings(
            robot_id=rid, zenoh=net("robot"), real_time_factor=0.0)))
        wait_alive(watcher, rid)
        yield net, eid


@pytest.fixture(scope="module")
def worker(redis_server: str, module_worker_factory: Callable[..., Any]) -> Any:
    return module_worker_factory(redis_server, concurrency=1, solver_options=CHEAP)


def _wait(store: ExperimentStore, eid: str, pred: Callable[[ExperimentRecord], bool],
          timeout_s: float = 150.0) -> ExperimentRecord:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rec = store.load(eid)
        if rec is not None and pred(rec):
            return rec
        time.sleep(0.1)
    raise AssertionError(f"timed out; last record: {store.load(eid)!r:.2000}")


def test_an_operator_labels_suggests_prefers_and_undoes_on_its_own_key(
    redis_server: str, worker: Any, network: tuple[Any, str],
) -> None:
    net, eid = network
    rs = RedisSettings(url=redis_server)
    store = ExperimentStore.from_url(redis_server)
    stop = threading.Event()
    result: dict[str, Any] = {}
    settings = ExperimentSettings(
        experiment_id=eid, redis=rs,
        optimizer=OptimizerClientSettings(redis=rs, solver_options=CHEAP),
        zenoh=net("learner"), robot_id=f"robot-{eid}", random_seed=3, trial_steps=4,
        max_iterations=3, presolve_next=False, allow_uncertified_gaits=True,
        uncertified_override_by="feedback-test")

    def serve() -> None:
        try:
            result["record"] = run_service(settings=settings, stop=stop)
        except Exception as exc:  # reported below
            result["error"] = exc

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        with open_session(net("operator-alice")) as session, \
                ExperimentClient(session, eid, operator="alice") as alice:
            rec = _wait(store, eid, lambda r: r.current is not None and r.current.iteration == 0
                        and r.current.phase == "awaiting_preference")
            it0 = rec.current
            assert it0 is not None
            walked = [t for t in it0.trials if t.walked]
            assert len(walked) == 2, "both cheap gaits should walk"
            a, b = walked
            space = ActionSpace.paper_default()
            up = b.action[0] + space.discretization[0] <= space.upper[0] + 1e-9
            direction = 1 if up else -1

            ack = send_message(alice, Label(experiment_id=eid, iteration=0, slot=a.slot,
                                            level=4, reason="steady"), timeout_s=30.0)
            assert ack.accepted, ack
            ack = send_message(alice, Suggestion(
                experiment_id=eid, iteration=0, slot=b.slot, dimension="velocity_mps",
                direction=direction, reason="a bit faster"), timeout_s=30.0)
            assert ack.accepted, ack
            pref = Preference(experiment_id=eid, iteration=0, reason="smoother",
                              pairs=[PreferencePair(winner=b.slot, loser=a.slot)])
            ack = alice.prefer(pref, timeout_s=30.0)
            assert ack.accepted, ack
            # the next batch proposed (maybe solving, maybe walking: an undo waits for a
            # running trial to end, refused with the reason meanwhile)
            _wait(store, eid, lambda r: len(r.iterations) >= 2)
            undo = Undo(experiment_id=eid, iteration=0, reason="pressed the wrong key")
            refusals: list[str] = []
            deadline = time.monotonic() + 60.0
            while True:
                ack = send_message(alice, undo.model_copy(
                    update={"message_id": f"undo-{time.monotonic_ns()}"}), timeout_s=30.0)
                if ack.accepted or time.monotonic() > deadline:
                    break
                assert ack.error is not None and "on the robot" in ack.error.problem, ack
                refusals.append(ack.error.problem)
                time.sleep(0.3)
            assert ack.accepted, (ack, refusals)
            undo_id = ack.message_id
            state = alice.wait_state(lambda s: s.iteration == 0
                                     and s.phase == "awaiting_preference"
                                     and "undone by alice" in s.message, timeout_s=30.0)
            assert state.judge == [a.slot, b.slot]
        rec = store.load(eid)
        assert rec is not None
        (u,) = rec.undos
        assert u.message_id == undo_id and u.operator == "alice"
        assert u.reason == "pressed the wrong key" and u.received_at_unix_s > 0
        assert u.undone_preference is not None
        assert u.undone_preference.message_id == pref.message_id
        assert u.undone_preference.operator == "alice"
        assert [x.record.iteration for x in rec.archived_iterations] == [1]
        assert u.archived_iterations == [1]
        assert [it.iteration for it in rec.iterations] == [0]
        assert rec.iterations[0].phase == "awaiting_preference"
        assert rec.iterations[0].preference is None
        assert [(f.kind, f.operator, f.undone_by) for f in rec.feedback] == [
            ("label", "alice", None), ("suggestion", "alice", None)]
        assert [o.op for o in rec.ops()] == ["ask", "label", "suggest"]
        log_kinds = [e["kind"] for e in store.log(eid)]
        assert log_kinds[:4] == ["label", "suggestion", "accepted", "undo"]
        # the stored learner is the replay of the log, bit for bit
        assert rec.initial_learner_state is not None
        initial = LineCoSparNLP.from_state(rec.initial_learner_state)
        replayed = replay_ops(initial, [
            AskOp(0, rec.iterations[0].actions), LabelOp(a.action, 4),
            SuggestOp(b.action, 0, direction)])
        assert replayed.state_dict() == rec.learner_state
    finally:
        stop.set()
        thread.join(timeout=60)
    assert not thread.is_alive(), "the experiment service did not stop"
    assert "error" not in result, result.get("error")
