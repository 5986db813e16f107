"""The experiment service core on a real redis-server: preference validation and telling,
the failed-gait policy, idempotence, atomic storage and resuming.

The experiments here start from stored records (a batch whose trials are done), so the service
resumes them at the operator prompt; solving and running gaits is covered by
``tests/integration/test_experiment.py`` and ``tests/e2e/test_loop.py``. The solve client and
the robot client are the real ones (Celery app, zenoh session), never called by these tests,
except by the certified-only tests at the end: their gaits come from the real gait cache and
run on the bridge and the simulated robot in this process (``EmbeddedRobot``).
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from services.learner.experiment import ExperimentService, make_learner
from services.learner.experiment_adapters import CelerySolveClient
from services.learner.experiment_store import ExperimentStore, StaleRecordError
from services.learner.linecospar import LineCoSparNLP
from services.local.harness import loopback_endpoint
from services.optimizer_worker.settings import OptimizerClientSettings
from shared import keys
from shared.action_space import ActionSpace
from shared.redis_client import RedisSettings, redis_client
from shared.robot_client import RobotClient
from shared.schemas.bridge import TrialSummary
from shared.schemas.experiment import (
    ExperimentConfig,
    ExperimentRecord,
    ExperimentState,
    IterationRecord,
    Preference,
    PreferencePair,
    TrialRecord,
    slot_label,
)
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings

SPACE = ActionSpace.paper_default()


@pytest.fixture(scope="module")
def robot() -> Iterator[RobotClient]:
    """A real robot client on a zenoh peer session (no bridge: never asked to run a trial)."""
    zs = ZenohSettings(mode="peer", listen=[loopback_endpoint()])
    with open_session(zs) as session, RobotClient(session, "amber3m-sim") as client:
        yield client


@pytest.fixture(scope="module")
def solver(redis_server: str) -> CelerySolveClient:
    return CelerySolveClient(OptimizerClientSettings(redis=RedisSettings(url=redis_server)))


@pytest.fixture
def store(redis_server: str) -> ExperimentStore:
    prefix = f"test:{uuid.uuid4().hex[:8]}"
    return ExperimentStore(
        redis_client(RedisSettings(url=redis_server, retry_budget_s=1.0)), prefix=prefix,
        index_key=f"{prefix}:index",
    )


def summary(trial_id: str, *, walked: bool) -> TrialSummary:
    return TrialSummary(
        robot_id="amber3m-sim", model_id="m", trial_id=trial_id,
        outcome="completed" if walked else "fell", walked=walked, fell=not walked,
        steps_taken=10 if walked else 2, duration_s=7.0 if walked else 1.5,
        mean_forward_velocity_mps=0.4 if walked else 0.1, mcot=0.1 if walked else None,
        tracking_error_rms_rad=0.01, peak_impact_velocity_mps=0.5, frames_received=7000,
        frames_lost=0,
    )


def seed_experiment(
    store: ExperimentStore,
    experiment_id: str,
    *,
    outcomes: list[str],
    phase: str = "awaiting_preference",
    config: ExperimentConfig | None = None,
) -> tuple[ExperimentRecord, LineCoSparNLP]:
    """Store an experiment whose first batch was solved and run.

    ``outcomes`` per slot: ``walked``, ``fell``, ``solve_failed`` or ``timed_out`` (its solve
    ran out of time).
    """
    config = config or ExperimentConfig(n_per_iteration=len(outcomes))
    learner = make_learner(config, SPACE)
    batch = learner.ask()
    trials = []
    for i, (a, out) in enumerate(zip(batch, outcomes, strict=True)):
        slot = slot_label(i)
        tid = f"{experiment_id}-i0-{slot}-a0"
        if out == "solve_failed":
            trials.append(TrialRecord(slot=slot, action=a.tolist(), solve_status="failed",
                                      solve_message="Infeasible_Problem_Detected"))
        elif out == "timed_out":
            trials.append(TrialRecord(slot=slot, action=a.tolist(), solve_status="failed",
                                      solve_message="Maximum_CpuTime_Exceeded",
                                      solve_timed_out=True))
        else:
            trials.append(TrialRecord(
                slot=slot, action=a.tolist(), solve_status="solved", gait_id=f"g{i}",
                trial_id=tid, trial_attempts=1, summary=summary(tid, walked=out == "walked"),
            ))
    rec = ExperimentRecord(
        experiment_id=experiment_id, config=config, created_at_unix_s=1.0,
        updated_at_unix_s=1.0, learner_state=learner.state_dict(),
        iterations=[IterationRecord(iteration=0, phase=phase, trials=trials,  # type: ignore[arg-type]
                                    proposed_at_unix_s=1.0)],
    )
    return store.save(rec), learner


@pytest.fixture
def service_for(
    store: ExperimentStore, solver: CelerySolveClient, robot: RobotClient
) -> Callable[..., tuple[ExperimentService, list[ExperimentState]]]:
    def make(experiment_id: str) -> tuple[ExperimentService, list[ExperimentState]]:
        states: list[ExperimentState] = []
        svc = ExperimentService(
            experiment_id=experiment_id, store=store, solver=solver, robot=robot,
            on_state=states.append, clock=lambda: 1000.0,
        )
        svc.open()
        return svc, states

    return make


def payload(**fields: Any) -> bytes:
    base: dict[str, Any] = {"experiment_id": "e1", "iteration": 0,
                            "pairs": [{"winner": "B", "loser": "A"}]}
    base.update(fields)
    return json.dumps({k: v for k, v in base.items() if v is not None}).encode()


# ---- store ------------------------------------------------------------------------------------


def test_store_round_trip_and_stale_writes(store: ExperimentStore) -> None:
    rec, _ = seed_experiment(store, "e1", outcomes=["walked", "walked"])
    assert rec.revision == 1
    loaded = store.load("e1")
    assert loaded == rec
    assert store.ids() == ["e1"]
    newer = store.save(loaded, log=[{"kind": "x"}])
    assert newer.revision == 2 and store.log("e1") == [{"kind": "x"}]
    with pytest.raises(StaleRecordError, match="revision 2 != 1"):
        store.save(loaded)  # a writer that read revision 1 cannot overwrite revision 2
    assert store.load("e1") == newer
    with pytest.raises(StaleRecordError):
        store.save(rec.model_copy(update={"revision": 0}))  # creating an existing experiment


# ---- preferences ------------------------------------------------------------------------------


def test_valid_preference_is_told_stored_and_acknowledged(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    rec, learner = seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc, states = service_for("e1")
    prompt = svc.state()
    assert prompt.phase == "awaiting_preference" and prompt.judge == ["A", "B"]
    assert prompt.preference_key == "gaitpref/experiments/e1/preference"

    ack, err = svc.handle_preference(payload(message_id="m1", reason="smoother"))
    assert err is None and ack.accepted and not ack.duplicate and ack.message_id == "m1"

    # an independent learner told the same feedback is in the same state
    learner.tell([(1, 0)], failed=[], ties=None)
    stored = store.load("e1")
    assert stored is not None and stored.revision == rec.revision + 1
    assert stored.learner_state == json.loads(learner.to_json())
    it = stored.iterations[0]
    assert it.phase == "told" and it.preference is not None
    assert it.preference.reason == "smoother" and it.told is not None
    assert it.told.prefs == [(1, 0)] and not it.told.automatic
    assert it.a_star == learner.best().tolist() == ack.a_star
    assert stored.applied_message_ids == ["m1"]
    assert [e["kind"] for e in store.log("e1")] == ["accepted"]
    assert states[-1].phase == "proposing" and states[-1].a_star == it.a_star

    # the same message again: acknowledged as a duplicate, nothing changes
    ack2, err2 = svc.handle_preference(payload(message_id="m1", reason="smoother"))
    assert ack2.accepted and ack2.duplicate and err2 is None
    assert store.load("e1") == stored


def test_the_operator_is_the_one_its_key_names(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    # On preference/<operator> (the one key a locked-down router lets operator-<operator>
    # publish on) the operator is the authenticated one, not a free-form field.
    seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc, _ = service_for("e1")
    alice = keys.preference_key("e1", "alice")
    ack, err = svc.handle_preference(payload(message_id="m1", operator="mallory"),
                                     key_expr=alice)
    assert not ack.accepted and err is not None and err.field == "operator"
    assert "'alice'" in err.problem
    ack, err = svc.handle_preference(payload(message_id="m2"), key_expr=alice)
    assert ack.accepted and err is None
    stored = store.load("e1")
    assert stored is not None and stored.iterations[0].preference is not None
    assert stored.iterations[0].preference.operator == "alice"


def test_an_operator_client_sends_on_its_own_key_through_the_node(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    from services.learner.experiment_node import ExperimentClient, ExperimentNode

    seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc, _ = service_for("e1")
    endpoint = loopback_endpoint()
    with open_session(ZenohSettings(mode="peer", listen=[endpoint])) as s_service, \
            open_session(ZenohSettings(mode="peer", connect=[endpoint])) as s_alice, \
            ExperimentNode(s_service, svc), \
            ExperimentClient(s_alice, "e1", operator="alice") as alice:
        assert alice.key[keys.EXPERIMENT_PREFERENCE_LEAF] == keys.preference_key("e1", "alice")
        ack = alice.prefer(Preference(experiment_id="e1", iteration=0,
                                      pairs=[PreferencePair(winner="B", loser="A")]))
    assert ack.accepted
    stored = store.load("e1")
    assert stored is not None and stored.iterations[0].preference is not None
    assert stored.iterations[0].preference.operator == "alice"


REJECTIONS = [
    (b"{not json", "payload"),
    (b"[1, 2]", "payload"),
    (payload(iteration=None), "iteration"),
    (payload(iteration="zero"), "iteration"),
    (payload(iteration=1), "iteration"),
    (payload(experiment_id="other"), "experiment_id"),
    (payload(experiment_id="bad/id"), "experiment_id"),
    (payload(pairs=[{"winner": "C", "loser": "A"}]), "pairs[0].winner"),
    (payload(pairs=[{"winner": "A", "loser": "b"}]), "pairs[0].loser"),
    (payload(pairs=[{"winner": "A"}]), "pairs[0].loser"),
    (payload(pairs=[{"winner": "A", "loser": "A"}]), "pairs"),
    (payload(pairs=[]), "pairs"),
    (payload(no_preference=True), "pairs"),
    (payload(schema_version=2), "schema_version"),
    (payload(colour="red"), "colour"),
]


@pytest.mark.parametrize(("raw", "field"), REJECTIONS)
def test_bad_preference_names_the_field_and_changes_nothing(
    store: ExperimentStore, service_for: Callable[..., Any], raw: bytes, field: str
) -> None:
    seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc, _ = service_for("e1")
    before = store.load("e1")
    learner_before = svc.learner.to_json()
    ack, err = svc.handle_preference(raw)
    assert not ack.accepted and err is not None and ack.error == err
    assert err.field == field, err
    assert err.fix and err.problem
    assert store.load("e1") == before
    assert svc.learner.to_json() == learner_before
    entries = store.log("e1")
    assert [e["kind"] for e in entries] == ["rejected"]
    assert entries[0]["payload"] == raw.decode()
    # still waiting: a valid answer is accepted afterwards
    ack, err = svc.handle_preference(payload())
    assert ack.accepted and err is None


def test_a_gait_that_fell_cannot_win_and_loses_by_policy(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    cfg = ExperimentConfig(n_per_iteration=3)
    _, learner = seed_experiment(store, "e1", outcomes=["fell", "walked", "walked"], config=cfg)
    svc, _ = service_for("e1")
    assert svc.state().judge == ["B", "C"]
    ack, err = svc.handle_preference(payload(pairs=[{"winner": "A", "loser": "B"}]))
    assert not ack.accepted and err is not None and err.field == "pairs[0].winner"
    assert "did not walk" in err.problem
    ack, err = svc.handle_preference(payload(pairs=[{"winner": "C", "loser": "B"}]))
    assert ack.accepted, err
    learner.tell([(2, 1)], failed=[0])
    stored = store.load("e1")
    assert stored is not None and stored.iterations[0].told is not None
    assert stored.iterations[0].told.failed == [0]
    assert stored.learner_state == json.loads(learner.to_json())
    kinds = [c[3] for c in stored.learner_state["comparisons"]]
    assert kinds.count("failed") == 2 and kinds.count("preference") == 1


def test_no_preference_is_recorded_as_ties(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc, _ = service_for("e1")
    ack, err = svc.handle_preference(payload(pairs=None, no_preference=True, reason="same"))
    assert ack.accepted, err
    stored = store.load("e1")
    assert stored is not None
    told = stored.iterations[0].told
    assert told is not None and told.prefs == [] and told.ties == [(0, 1)]
    assert stored.learner_state["ties"] == [[0, 1]]
    assert stored.learner_state["comparisons"] == []


def test_each_gait_that_did_not_walk_is_told_by_what_its_outcome_says(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    cfg = ExperimentConfig(n_per_iteration=4, max_iterations=1)
    rec, learner = seed_experiment(store, "e1", config=cfg, phase="running",
                                   outcomes=["walked", "fell", "solve_failed", "timed_out"])
    svc, _ = service_for("e1")
    assert svc.advance() is True  # one gait walked: told at once
    stored = store.load("e1")
    assert stored is not None
    told = stored.iterations[0].told
    assert told is not None and told.automatic
    # a fall loses; a genuine solve failure is infeasible, not a loss; a time-out says nothing
    assert (told.failed, told.solve_failed, told.timed_out) == ([1], [2], [3])
    learner.tell([], ties=[], failed=[1], solve_failed=[2], timed_out=[3])
    assert stored.learner_state == json.loads(learner.to_json())
    actions = [t.action for t in rec.iterations[0].trials]
    assert stored.learner_state["known_infeasible"] == [actions[2]]
    assert actions[3] not in stored.learner_state["actions"]  # no evidence: not executed
    assert [c[:2] for c in stored.learner_state["comparisons"]] == [[0, 1]]  # the fall lost


def test_fewer_than_two_walking_gaits_are_told_without_asking(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    cfg = ExperimentConfig(n_per_iteration=2, max_iterations=1)
    _, learner = seed_experiment(store, "e1", outcomes=["solve_failed", "walked"],
                                 config=cfg, phase="running")
    svc, states = service_for("e1")
    assert svc.advance() is True  # every trial is done: told at once, no solve, no trial
    stored = store.load("e1")
    assert stored is not None
    told = stored.iterations[0].told
    assert told is not None and told.automatic and told.failed == []
    assert told.solve_failed == [0]  # no comparison: the learner's known-infeasible set
    learner.tell([], ties=[], solve_failed=[0])
    assert stored.learner_state == json.loads(learner.to_json())
    assert np.allclose(stored.iterations[0].a_star or [], learner.best())
    assert svc.advance() is False  # max_iterations reached
    assert store.load("e1").status == "finished"  # type: ignore[union-attr]
    assert states[-1].phase == "finished"
    ack, err = svc.handle_preference(payload())
    assert not ack.accepted and err is not None and err.field == "iteration"


def test_preference_for_a_told_iteration_is_refused(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc, _ = service_for("e1")
    assert svc.handle_preference(payload(message_id="first"))[0].accepted
    ack, err = svc.handle_preference(payload(message_id="second"))
    assert not ack.accepted and err is not None and err.field == "iteration"
    assert "already told" in err.problem
    assert ack.message_id == "second"


def test_resumed_service_proposes_the_stored_pending_batch(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc, _ = service_for("e1")
    assert svc.handle_preference(payload())[0].accepted
    expected = LineCoSparNLP.from_state(store.load("e1").learner_state).ask()  # type: ignore[union-attr]
    # a new service on the same store (a restart) has the same learner and the same next batch
    svc2, states2 = service_for("e1")
    assert states2[-1].phase == "proposing" and states2[-1].iterations_done == 1
    got = svc2.learner.ask()
    assert all(np.array_equal(a, b) for a, b in zip(got, expected, strict=True))


def test_preference_schema_example_and_validation() -> None:
    p = Preference(experiment_id="e1", iteration=3,
                   pairs=[PreferencePair(winner="B", loser="A")], reason="smoother")
    again = Preference.model_validate_json(p.model_dump_json())
    assert again == p and len(p.message_id) == 32
    with pytest.raises(ValueError, match="both set"):
        Preference(experiment_id="e1", iteration=0, no_preference=True,
                   pairs=[PreferencePair(winner="B", loser="A")])


def test_store_outage_rejects_the_preference_and_loses_nothing(
    redis_factory: Callable[..., Any], solver: CelerySolveClient, robot: RobotClient
) -> None:
    server = redis_factory(persistent=True)
    store = ExperimentStore.from_settings(RedisSettings(
        url=server.url, socket_timeout_s=1.0, socket_connect_timeout_s=0.5, retry_budget_s=0.5
    ))
    rec, _ = seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc = ExperimentService(experiment_id="e1", store=store, solver=solver, robot=robot)
    svc.open()
    learner_before = svc.learner.to_json()
    server.stop()
    ack, err = svc.handle_preference(payload(message_id="m-outage"))
    assert not ack.accepted and err is not None and err.field == "store"
    assert "same message_id" in err.fix
    assert svc.learner.to_json() == learner_before  # the tell was not adopted
    assert svc.state().phase == "awaiting_preference"
    server.start()
    assert store.load("e1") == rec
    ack, err = svc.handle_preference(payload(message_id="m-outage"))
    assert ack.accepted and not ack.duplicate, err
    stored = store.load("e1")
    assert stored is not None and stored.applied_message_ids == ["m-outage"]


def test_a_huge_rejected_preference_is_stored_capped_at_1_kb(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc, _ = service_for("e1")
    raw = payload(reason="\u00e9" * 1000, message_id="m" * 5000)  # 11 kB: under the 16 kB cap
    ack, err = svc.handle_preference(raw)
    assert not ack.accepted and err is not None
    assert err.field == "reason" and "500" in err.problem and "500" in err.fix
    assert ack.message_id is None  # a 5000-character id is not echoed back
    (entry,) = store.log("e1")
    assert entry["payload_bytes"] == len(raw)
    assert 1000 <= len(entry["payload"].encode()) <= 1024
    assert raw.decode().startswith(entry["payload"])
    assert len(json.dumps(entry)) < 4096


# ---- certified gaits only ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def walking_robot() -> Iterator[RobotClient]:
    """A robot that runs trials: the bridge and the simulated robot in this process."""
    from services.local.harness import EmbeddedRobot

    with EmbeddedRobot.running() as rig:
        zs = ZenohSettings(mode="client", connect=[rig.endpoint])
        with open_session(zs) as session, RobotClient(session, rig.robot_id) as client:
            yield client


def _uncertified_solver(redis_server: str) -> CelerySolveClient:
    """A solve client whose first batch is in the gait cache, solved without a certificate
    (``SolverOptions.certify=False``: a converged gait that carries none)."""
    from services.optimizer_worker import verify
    from shared import released_gaits
    from shared.robot_model import AmberParams
    from shared.schemas.gait import SolverOptions

    options = SolverOptions(certify=False)
    client = CelerySolveClient(
        OptimizerClientSettings(redis=RedisSettings(url=redis_server), solver_options=options)
    )
    gait = verify.result_from_released(released_gaits.entry("amber_p", 19), AmberParams())
    for a in make_learner(ExperimentConfig(), SPACE).ask():
        client._cache.put(gait.model_copy(update={
            "action": a.tolist(), "options_hash": options.options_hash(), "wall_time_s": 1.0,
            "max_violation": 0.0, "mcot": 0.1, "peak_torque_nm": 50.0,
            "min_normal_force_n": 100.0, "max_friction_ratio": 0.3,
        }))
    return client


def test_an_uncertified_gait_is_not_sent_to_the_robot(
    store: ExperimentStore, redis_server: str, walking_robot: RobotClient,
    caplog: pytest.LogCaptureFixture,
) -> None:
    svc = ExperimentService(
        experiment_id="uncert-refused", store=store, solver=_uncertified_solver(redis_server),
        robot=walking_robot, config=ExperimentConfig(trial_steps=4), clock=lambda: 1000.0,
    )
    svc.open()
    svc.advance()
    trials = svc.record.iterations[0].trials
    for t in trials:
        assert t.solve_status == "failed" and t.certified is False
        assert t.solve_message.startswith("uncertified, not sent to the robot: no certificate")
        assert t.trial_attempts == 0 and t.summary is None and t.trial_id is None
        assert t.uncertified_override_by is None
    assert "UNCERTIFIED" not in caplog.text


def test_an_operator_override_sends_it_and_is_logged_and_recorded(
    store: ExperimentStore, redis_server: str, walking_robot: RobotClient,
    caplog: pytest.LogCaptureFixture,
) -> None:
    config = ExperimentConfig(trial_steps=4, allow_uncertified_gaits=True,
                              uncertified_override_by="operator-h")
    svc = ExperimentService(
        experiment_id="uncert-override", store=store, solver=_uncertified_solver(redis_server),
        robot=walking_robot, config=config, clock=lambda: 1000.0,
    )
    svc.open()
    with caplog.at_level("WARNING", logger="gaitpref.experiment"):
        svc.advance()
    stored = store.load("uncert-override")
    assert stored is not None
    for t in stored.iterations[0].trials:
        assert t.solve_status == "solved" and t.certified is False
        assert t.uncertified_override_by == "operator-h"
        assert t.certificate_failures and "no certificate" in t.certificate_failures[0]
        assert t.summary is not None and t.summary.walked, t.not_run_reason
        assert f"trial {t.trial_id} runs gait {t.slot}" in caplog.text
    assert "UNCERTIFIED by the override of operator-h" in caplog.text


def test_the_override_must_name_the_operator() -> None:
    with pytest.raises(ValueError, match="uncertified_override_by"):
        ExperimentConfig(allow_uncertified_gaits=True)


# ---- trials across restarts, the trial timeout ------------------------------------------------


def test_a_trial_left_that_the_bridge_does_not_know_is_recorded_and_sent_again(
    store: ExperimentStore, redis_server: str, walking_robot: RobotClient,
) -> None:
    """A restarted service asks the bridge about the trial its record left in flight (one the
    bridge never received here): recorded as an aborted attempt with the reason, the gait sent
    again under a new trial id; the other gait runs once."""
    config = ExperimentConfig(trial_steps=4, allow_uncertified_gaits=True,
                              uncertified_override_by="operator-h", presolve_next=False)
    svc = ExperimentService(
        experiment_id="ghost", store=store, solver=_uncertified_solver(redis_server),
        robot=walking_robot, config=config,
    )
    svc.open()
    ghost = "ghost-i0-A-a0-0123456789abcdef"
    with svc._lock:
        svc._propose()
        svc._set_trial(0, trial_id=ghost, trial_attempts=1)  # sent by a killed service
    svc.advance()
    stored = store.load("ghost")
    assert stored is not None
    a, b = stored.iterations[0].trials
    assert [(x.trial_id, x.kind) for x in a.aborted_attempts] == [(ghost, "unknown_to_bridge")]
    assert "does not know it" in a.aborted_attempts[0].reason
    assert a.summary is not None and a.walked and a.trial_id != ghost and a.trial_attempts == 2
    assert a.summary.trial_id == a.trial_id
    assert b.aborted_attempts == [] and b.trial_attempts == 1 and b.walked
    assert stored.iterations[0].phase == "awaiting_preference"


def test_the_trial_timeout_default_is_a_few_times_the_longest_trial() -> None:
    # 10 steps of at most 1.4 s and 2 s to start: 16 s, three times 48 s, at least 60 s
    assert ExperimentConfig().trial_timeout_s is None
    assert ExperimentConfig().trial_timeout_limit_s == 60.0
    assert ExperimentConfig(trial_steps=100).trial_timeout_limit_s == pytest.approx(426.0)
    assert ExperimentConfig(trial_timeout_s=30.0).trial_timeout_limit_s == 30.0
    with pytest.raises(ValueError, match="trial_timeout_s"):
        ExperimentConfig(trial_timeout_s=0.0)


@pytest.mark.parametrize("left_as", ["finished", "accepted"])
def test_a_trial_left_finished_is_adopted_and_one_never_started_sent_again(
    store: ExperimentStore, redis_server: str, walking_robot: RobotClient, left_as: str,
) -> None:
    """The trial a killed service left: finished at the bridge (its summary is adopted, the gait
    does not walk again) or accepted but never started (recorded, sent again)."""
    from services.robot_bridge.gaits import command_from_released
    from shared import released_gaits

    eid = f"left-{left_as}"
    config = ExperimentConfig(trial_steps=4, allow_uncertified_gaits=True,
                              uncertified_override_by="operator-h", presolve_next=False)
    svc = ExperimentService(experiment_id=eid, store=store,
                            solver=_uncertified_solver(redis_server), robot=walking_robot,
                            config=config)
    svc.open()
    left = f"{eid}-i0-A-a0-0123456789abcdef"
    cmd = command_from_released(released_gaits.entry("amber_p", 19), trial_id=left, n_steps=4)
    if left_as == "finished":
        walked = walking_robot.run_trial(cmd, timeout_s=60.0)
        assert isinstance(walked, TrialSummary) and walked.walked
    else:
        walking_robot.send_gait(cmd)
        walking_robot.wait_state(left, "accepted")
    with svc._lock:
        svc._propose()
        svc._set_trial(0, trial_id=left, trial_attempts=1)
    svc.advance()
    stored = store.load(eid)
    assert stored is not None
    a = stored.iterations[0].trials[0]
    assert a.summary is not None and a.walked
    if left_as == "finished":
        assert a.summary == walked and a.trial_id == left and a.trial_attempts == 1
        assert a.aborted_attempts == []
    else:
        assert [(x.trial_id, x.kind) for x in a.aborted_attempts] == [(left, "never_started")]
        assert a.trial_id != left and a.summary.trial_id == a.trial_id


# ---- undo -------------------------------------------------------------------------------------


def undo_payload(**fields: Any) -> bytes:
    base: dict[str, Any] = {"schema_name": "gaitpref.undo", "experiment_id": "e1"}
    base.update(fields)
    return json.dumps({k: v for k, v in base.items() if v is not None}).encode()


def test_an_undo_rebuilds_the_learner_exactly_and_keeps_the_audit_trail(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    _, learner = seed_experiment(store, "e1", outcomes=["walked", "walked"])
    awaiting = learner.state_dict()  # the learner awaiting iteration 0's answer
    svc, states = service_for("e1")
    alice = keys.preference_key("e1", "alice")
    ack, err = svc.handle_preference(payload(message_id="m1"), key_expr=alice)
    assert ack.accepted and err is None
    told = svc.learner.state_dict()
    with svc._lock:
        svc._propose()  # iteration 1 proposed (solving): the undo archives it
    assert svc.record.current is not None and svc.record.current.iteration == 1

    ack, err = svc.handle_preference(undo_payload(message_id="u1", reason="misclick"),
                                     key_expr=alice)
    assert err is None and ack.accepted and ack.iteration == 0 and ack.message_id == "u1"
    assert svc.learner.state_dict() == awaiting  # bit for bit, pending batch included
    stored = store.load("e1")
    assert stored is not None and stored.learner_state == awaiting
    assert [it.iteration for it in stored.iterations] == [0]
    it0 = stored.iterations[0]
    assert it0.phase == "awaiting_preference" and it0.preference is None and it0.told is None
    assert it0.trials[0].summary is not None  # its gaits and trials stay
    (u,) = stored.undos
    assert (u.message_id, u.operator, u.reason, u.undone_iteration) == ("u1", "alice",
                                                                        "misclick", 0)
    assert u.undone_preference is not None and u.undone_preference.message_id == "m1"
    assert u.undone_preference.operator == "alice" and u.received_at_unix_s == 1000.0
    assert u.undone_told is not None and u.undone_told.prefs == [(1, 0)]
    assert u.archived_iterations == [1]
    assert [a.record.iteration for a in stored.archived_iterations] == [1]
    assert stored.archived_iterations[0].undo_message_id == "u1"
    assert stored.applied_message_ids == ["m1", "u1"]
    assert [e["kind"] for e in store.log("e1")] == ["accepted", "undo"]
    assert states[-1].phase == "awaiting_preference" and states[-1].iteration == 0
    assert states[-1].judge == ["A", "B"] and "undone by alice" in states[-1].message

    # the same undo again: a duplicate, nothing changes
    ack, err = svc.handle_preference(undo_payload(message_id="u1"), key_expr=alice)
    assert ack.accepted and ack.duplicate and store.load("e1") == stored
    # the undone message again: refused (a new answer needs a new id)
    ack, err = svc.handle_preference(payload(message_id="m1"), key_expr=alice)
    assert not ack.accepted and err is not None and err.field == "message_id"
    assert "undone" in err.problem and "new message_id" in err.fix
    # the same answer as a new message: the learner is where the first answer took it
    ack, err = svc.handle_preference(payload(message_id="m2"), key_expr=alice)
    assert ack.accepted and svc.learner.state_dict() == told


def test_undo_refusals_name_the_field_and_the_fix(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    seed_experiment(store, "e1", outcomes=["walked", "walked"])
    svc, _ = service_for("e1")
    ack, err = svc.handle_preference(undo_payload(message_id="u0"))
    assert not ack.accepted and err is not None and err.field == "schema_name"
    assert "no operator answer" in err.problem
    ack, err = svc.handle_preference(undo_payload(message_id="u0", extra=1))
    assert err is not None and err.field == "extra" and "undo" in err.fix
    ack, err = svc.handle_preference(undo_payload(message_id="u0", schema_name="gaitpref.x"))
    assert err is not None and err.field == "schema_name" and "gaitpref.undo" in err.fix
    assert svc.handle_preference(payload(message_id="m1"))[0].accepted
    ack, err = svc.handle_preference(undo_payload(message_id="u1", iteration=3))
    assert err is not None and err.field == "iteration" and "iteration=0" in err.fix
    ack, err = svc.handle_preference(undo_payload(message_id="m1"))  # a preference's id
    assert err is not None and err.field == "message_id"
    ack, err = svc.handle_preference(undo_payload(message_id="u2", operator="bob"),
                                     key_expr=keys.preference_key("e1", "alice"))
    assert err is not None and err.field == "operator"
    # a gait of the next iteration on the robot: refused until its trial has ended
    with svc._lock:
        it1 = svc._propose()
        svc._set_trial(0, trial_id="e1-i1-A-a0-x", trial_attempts=1)
    ack, err = svc.handle_preference(undo_payload(message_id="u3"))
    assert err is not None and err.field == "iteration" and "on the robot" in err.problem
    assert "once that trial has ended" in err.fix
    assert svc.record.current is not None and svc.record.current.iteration == it1.iteration
    assert not svc.record.undos


# ---- labels and suggestions -------------------------------------------------------------------


def label_payload(**fields: Any) -> bytes:
    base: dict[str, Any] = {"schema_name": "gaitpref.label", "experiment_id": "e1",
                            "iteration": 0, "slot": "A", "level": 4}
    base.update(fields)
    return json.dumps({k: v for k, v in base.items() if v is not None}).encode()


def suggestion_payload(**fields: Any) -> bytes:
    base: dict[str, Any] = {"schema_name": "gaitpref.suggestion", "experiment_id": "e1",
                            "iteration": 0, "slot": "B", "dimension": "step_length_m",
                            "direction": 1}
    base.update(fields)
    return json.dumps({k: v for k, v in base.items() if v is not None}).encode()


def _free_direction(action: list[float], d: int) -> int:
    return 1 if action[d] + SPACE.discretization[d] <= SPACE.upper[d] + 1e-9 else -1


def test_labels_and_suggestions_are_told_stored_and_undone_exactly(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    _, learner = seed_experiment(store, "e1", outcomes=["walked", "walked"])
    awaiting = learner.state_dict()
    svc, states = service_for("e1")
    alice = keys.preference_key("e1", "alice")
    b = svc.record.iterations[0].trials[1].action
    step = _free_direction(b, 4)

    ack, err = svc.handle_preference(label_payload(message_id="l1"), key_expr=alice)
    assert ack.accepted and err is None and ack.a_star is not None
    labelled = svc.learner.state_dict()
    ack, err = svc.handle_preference(suggestion_payload(message_id="s1", direction=step),
                                     key_expr=alice)
    assert ack.accepted and err is None, err
    # an independent learner told the same gives the same state
    learner.label(svc.record.iterations[0].trials[0].action, 4)
    assert labelled == learner.state_dict()
    nb = learner.suggest(b, 4, step)
    assert svc.learner.state_dict() == learner.state_dict()
    rec = store.load("e1")
    assert rec is not None and rec.learner_state == learner.state_dict()
    assert [(f.kind, f.operator, f.slot) for f in rec.feedback] == [
        ("label", "alice", "A"), ("suggestion", "alice", "B")]
    assert rec.feedback[1].neighbour == nb.tolist()
    assert [o.op for o in rec.ops()] == ["ask", "label", "suggest"]
    assert [e["kind"] for e in store.log("e1")] == ["label", "suggestion"]
    assert "suggestion step_length_m" in states[-1].message
    assert rec.iterations[0].phase == "awaiting_preference"  # still awaiting its answer

    # the same label again: a duplicate
    ack, _ = svc.handle_preference(label_payload(message_id="l1"), key_expr=alice)
    assert ack.accepted and ack.duplicate
    # undo the suggestion (the last entry): exactly the labelled state, the prompt unchanged
    ack, err = svc.handle_preference(undo_payload(message_id="u1"), key_expr=alice)
    assert ack.accepted and err is None
    assert svc.learner.state_dict() == labelled
    rec = store.load("e1")
    assert rec is not None and rec.undos[0].undone_kind == "suggestion"
    assert rec.feedback[1].undone_by == "u1" and rec.feedback[0].undone_by is None
    assert [o.op for o in rec.ops()] == ["ask", "label"]
    assert svc.state().phase == "awaiting_preference"
    # then the label: the learner awaiting the answer, as seeded
    ack, _ = svc.handle_preference(undo_payload(message_id="u2"), key_expr=alice)
    assert ack.accepted and svc.learner.state_dict() == awaiting
    # the preference after that: told as usual
    ack, _ = svc.handle_preference(payload(message_id="m1"), key_expr=alice)
    assert ack.accepted


def test_label_and_suggestion_refusals_name_the_field_and_the_fix(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    seed_experiment(store, "e1", outcomes=["walked", "fell"])
    svc, _ = service_for("e1")
    cases = [
        (label_payload(level=6), "level", "1 (bad) to 5"),
        (label_payload(level=True), "level", "1 (bad) to 5"),
        (label_payload(iteration=3), "iteration", "iteration=0"),
        (label_payload(slot="C"), "slot", "['A']"),
        (label_payload(slot="B"), "slot", "once it has walked"),  # B fell
        (suggestion_payload(slot="A", dimension="speed"), "dimension", "velocity_mps"),
        (suggestion_payload(slot="A", direction=0), "direction", "1 (more) or -1"),
        (suggestion_payload(slot="A", direction=2), "direction", "1 (more) or -1"),
    ]
    for body, field, fix in cases:
        ack, err = svc.handle_preference(body)
        assert not ack.accepted and err is not None, body
        assert err.field == field and fix in err.fix, (body, err)
    # a neighbour outside the space
    a = svc.record.iterations[0].trials[0].action
    d = next(i for i in range(SPACE.dim)
             if a[i] + SPACE.discretization[i] > SPACE.upper[i] + 1e-9
             or a[i] - SPACE.discretization[i] < SPACE.lower[i] - 1e-9)
    out = 1 if a[d] + SPACE.discretization[d] > SPACE.upper[d] + 1e-9 else -1
    ack, err = svc.handle_preference(suggestion_payload(slot="A", dimension=SPACE.names[d],
                                                        direction=out))
    assert err is not None and err.field == "direction" and "bound" in err.problem
    assert "other direction" in err.fix
    stored = store.load("e1")
    assert stored is not None and not stored.feedback and stored.learner_ops is None


def test_undoing_a_label_that_changed_the_next_batch_archives_it(
    store: ExperimentStore, service_for: Callable[..., Any]
) -> None:
    # iteration 0: A walked and was rated, B fell (told automatically), iteration 1 proposed;
    # undoing the label replays ask 0, tell 0 and ask 1 without it
    _, learner = seed_experiment(store, "e1", outcomes=["walked", "fell"])
    svc, _ = service_for("e1")
    ack, err = svc.handle_preference(label_payload(message_id="l1", level=2))
    assert ack.accepted, err
    with svc._lock:
        rec0 = svc.record.current
        assert rec0 is not None
        svc._tell(rec0, prefs=[], preference=None, automatic=True)
        svc._propose()
    assert [o.op for o in svc.record.ops()] == ["ask", "label", "tell", "ask"]
    ack, err = svc.handle_preference(undo_payload(message_id="u1"))
    assert ack.accepted and err is None and ack.iteration == 0
    rec = store.load("e1")
    assert rec is not None and rec.undos[0].undone_kind == "label"
    learner.tell([], failed=[1], ties=[])  # iteration 0 as told, without the label
    if rec.archived_iterations:  # the label had changed batch 1: archived, proposed again
        assert [a.record.iteration for a in rec.archived_iterations] == [1]
        assert [it.iteration for it in rec.iterations] == [0]
        assert [o.op for o in rec.ops()] == ["ask", "tell"]
        assert svc.state().phase == "proposing"
    else:  # the same batch 1 without the label
        learner.ask()
        assert [o.op for o in rec.ops()] == ["ask", "tell", "ask"]
    assert svc.learner.state_dict() == learner.state_dict() == rec.learner_state


# ---- the feasibility map of a precompute -----------------------------------------------------
def test_a_new_experiment_starts_from_the_feasibility_maps_infeasible_actions(
    redis_server: str, store: ExperimentStore, solver: CelerySolveClient, robot: RobotClient
) -> None:
    """The map ``gaitpref precompute`` stored for the client's model and solver options (real
    Redis): its failed actions, not its solved or timed-out ones, go into a new experiment's
    initial learner state (what an undo replays from); a resumed experiment keeps its own."""
    from services.optimizer_worker.precompute import feasibility_map
    from shared.schemas.feasibility import PrecomputeOutcome

    grid = SPACE.grid()
    failed = grid[grid[:, 0] >= 0.45]  # every grid action at 0.45 m/s and faster
    solved, late = grid[0], grid[1]
    outcomes = [PrecomputeOutcome(action=a.tolist(), kind="failed", status="Infeasible",
                                  recorded_at_s=1.0) for a in failed]
    outcomes += [PrecomputeOutcome(action=solved.tolist(), kind="solved",
                                   status="Solve_Succeeded", recorded_at_s=1.0),
                 PrecomputeOutcome(action=late.tolist(), kind="timed_out",
                                   status="Maximum_CpuTime_Exceeded", recorded_at_s=1.0)]
    model_id, ohash = solver.params.model_id, solver.settings.solver_options.options_hash()
    key = keys.feasibility_key(model_id, ohash)
    client = redis_client(RedisSettings(url=redis_server))
    assert not client.exists(key) and solver.known_infeasible() == []  # no map: none
    fmap = feasibility_map(SPACE, outcomes, model_id=model_id, options_hash=ohash, now_s=1.0)
    client.set(key, fmap.model_dump_json())
    try:
        known = solver.known_infeasible()
        assert sorted(map(tuple, known)) == sorted(map(tuple, failed.tolist()))
        eid = f"kf-{uuid.uuid4().hex[:6]}"
        svc = ExperimentService(experiment_id=eid, store=store, solver=solver, robot=robot,
                                known_infeasible=known, clock=lambda: 1000.0)
        rec = svc.open()
        expected = make_learner(rec.config, SPACE)
        expected.set_known_infeasible(known)
        assert rec.initial_learner_state == expected.state_dict() == rec.learner_state
        assert len(svc.learner.known_infeasible) == len(failed)
        # the same learner without the map would propose differently after one answer
        for lrn in (svc.learner, expected, plain := make_learner(rec.config, SPACE)):
            first = lrn.ask()  # the first, uniformly random batch: not affected
            lrn.tell([(0, 1)])
        batches = [lrn.ask() for lrn in (svc.learner, expected, plain)]
        assert np.array_equal(batches[0], batches[1])
        assert not np.array_equal(batches[0], batches[2])
        new = [a for a in batches[0] if not np.all(first == a, axis=1).any()]
        assert new and not any(np.all(failed == a, axis=1).any() for a in new)
        # resumed with another map: the stored experiment keeps its own set
        again = ExperimentService(experiment_id=eid, store=store, solver=solver, robot=robot,
                                  known_infeasible=[], clock=lambda: 1000.0)
        assert again.open().initial_learner_state == rec.initial_learner_state
        assert len(again.learner.known_infeasible) == len(failed)
    finally:
        client.delete(key)
    assert solver.known_infeasible() == []
