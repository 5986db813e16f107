"""Durability is a precondition of the experiment service (issue 12, item 5).

Real redis-servers (:class:`services.local.harness.RedisServer`), the deployed ACL users
(``deploy/redis/users.acl`` rendered as in ``deploy/redis/entrypoint.sh``), and the real
``gaitpref experiment run`` command behind a real zenoh router for the exit statuses:

* a store without an append-only file is refused, naming ``appendonly`` and the fix (exit 2);
  the learner ACL user, which may not run ``CONFIG``, is checked by ``INFO persistence``;
* the harness's (hence the embedded demo's and the test sessions') redis-server runs with
  ``appendonly yes`` and ``appendfsync everysec``, like ``deploy/redis/redis.conf``;
* an acked preference survives a SIGKILL of Redis and its restart from the AOF;
* a record deleted while its experiment's index entry and log remain is reported lost (exit 4),
  and not re-created.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import redis

from services.learner.experiment import ExperimentService, make_learner
from services.learner.experiment_adapters import CelerySolveClient
from services.learner.experiment_settings import ExperimentSettings
from services.learner.experiment_store import (
    REQUIRE_DURABLE_ENV,
    ExperimentStore,
    LostRecordError,
    StoreNotDurableError,
)
from services.local.harness import (
    CLI_MODULE,
    REPO_ROOT,
    RedisServer,
    endpoint_port,
    loopback_endpoint,
    router_process,
    wait_port,
)
from services.optimizer_worker.settings import OptimizerClientSettings
from shared.action_space import ActionSpace
from shared.cli import ExitStatus
from shared.robot_client import RobotClient
from shared.schemas.bridge import TrialSummary
from shared.schemas.experiment import (
    ExperimentConfig,
    ExperimentRecord,
    IterationRecord,
    TrialRecord,
    slot_label,
)
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """A bare zenoh router the ``experiment run`` processes join (they stop before solving)."""
    endpoint = loopback_endpoint()
    with router_process(endpoint):
        wait_port(endpoint_port(endpoint))
        yield endpoint


def run_service(redis_url: str, experiment_id: str, endpoint: str,
                env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``gaitpref experiment run`` on ``redis_url`` (records and broker) to its exit."""
    return subprocess.run(
        [sys.executable, "-m", CLI_MODULE, "experiment", "run", "--id", experiment_id,
         "--redis", redis_url, "--broker", redis_url, "--connect", endpoint,
         "--iterations", "1"],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=120,
        env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})},
    )


def summary(trial_id: str) -> TrialSummary:
    return TrialSummary(
        robot_id="amber3m-sim", model_id="m", trial_id=trial_id, outcome="completed",
        walked=True, fell=False, steps_taken=10, duration_s=7.0, mean_forward_velocity_mps=0.4,
        mcot=0.1, tracking_error_rms_rad=0.01, peak_impact_velocity_mps=0.5,
        frames_received=7000, frames_lost=0,
    )


def seed_awaiting(store: ExperimentStore, experiment_id: str) -> ExperimentRecord:
    """Store an experiment whose first batch (two gaits) walked: it awaits a preference."""
    config = ExperimentConfig(n_per_iteration=2, presolve_next=False)  # no solves queued
    learner = make_learner(config, ActionSpace.paper_default())
    trials = []
    for i, a in enumerate(learner.ask()):
        slot = slot_label(i)
        tid = f"{experiment_id}-i0-{slot}-a0"
        trials.append(TrialRecord(slot=slot, action=a.tolist(), solve_status="solved",
                                  gait_id=f"g{i}", trial_id=tid, trial_attempts=1,
                                  summary=summary(tid)))
    return store.save(ExperimentRecord(
        experiment_id=experiment_id, config=config, created_at_unix_s=1.0,
        updated_at_unix_s=1.0, learner_state=learner.state_dict(),
        iterations=[IterationRecord(iteration=0, phase="awaiting_preference", trials=trials,
                                    proposed_at_unix_s=1.0)],
    ))


def test_the_harness_redis_runs_with_aof_everysec_like_the_deployed_one(tmp_path: Path) -> None:
    # The embedded demo, the benchmarks and the test sessions all start RedisServer(workdir).
    with RedisServer(tmp_path / "redis") as server:
        store = ExperimentStore(server.client())
        assert store.persistence() == {"source": "CONFIG GET", "appendonly": "yes",
                                       "appendfsync": "everysec"}
        store.check_durable()
        assert (tmp_path / "redis" / "appendonlydir").is_dir()
    deployed = (REPO_ROOT / "deploy/redis/redis.conf").read_text().splitlines()
    assert "appendonly yes" in deployed and "appendfsync everysec" in deployed


def test_a_store_without_aof_is_refused_naming_the_setting_and_the_fix(
    tmp_path: Path, router: str, caplog: pytest.LogCaptureFixture
) -> None:
    with RedisServer(tmp_path / "redis", aof=False) as server:
        store = ExperimentStore(server.client())
        with pytest.raises(StoreNotDurableError) as info:
            store.check_durable()
        err = info.value
        assert err.field == "redis.appendonly"
        assert "appendonly is no" in err.problem and f"{server.port}" in err.problem
        assert "--appendonly yes --appendfsync everysec" in err.fix
        assert f"{REQUIRE_DURABLE_ENV}=false" in err.fix
        # appendfsync no is not enough either
        server.client().config_set("appendonly", "yes")
        server.client().config_set("appendfsync", "no")
        with pytest.raises(StoreNotDurableError, match="appendfsync is no"):
            store.check_durable()
        server.client().config_set("appendonly", "no")
        # the override: a throwaway experiment runs, with a warning
        with caplog.at_level(logging.WARNING, logger="gaitpref.experiment"):
            ExperimentStore(server.client(), require_durable=False).check_durable()
        assert "appendonly is no" in caplog.text
        # the real command: refused before the experiment is created, exit status USAGE
        out = run_service(server.url, "nodurable", router)
        assert out.returncode == ExitStatus.USAGE, out.stdout + out.stderr
        assert "redis.appendonly" in out.stderr and "--appendonly yes" in out.stderr
        assert server.client().keys("gaitpref:experiment*") == []
    monkey_env = {REQUIRE_DURABLE_ENV: "false"}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in monkey_env.items():
            mp.setenv(k, v)
        assert ExperimentSettings().require_durable_store is False
    assert ExperimentSettings().require_durable_store is True


def test_the_learner_acl_user_is_checked_by_info_persistence(
    tmp_path: Path, deployed_acl: Callable[..., Path]
) -> None:
    acl = deployed_acl()
    for aof in (True, False):
        with RedisServer(tmp_path / f"redis-{aof}", aof=aof, acl_path=acl,
                         acl_user=("healthcheck", "pw-healthcheck-x")) as server:
            learner = redis.Redis(port=server.port, db=2, username="learner",
                                  password="pw-learner-x", socket_timeout=5)
            with pytest.raises(redis.exceptions.NoPermissionError):
                learner.config_get("appendonly")
            store = ExperimentStore(learner)
            assert store.persistence() == {"source": "INFO persistence",
                                           "aof_enabled": "1" if aof else "0"}
            assert store.wait_written(timeout_s=5.0)  # INFO persistence as the learner
            if aof:
                store.check_durable()
            else:
                with pytest.raises(StoreNotDurableError, match="aof_enabled:0"):
                    store.check_durable()


def test_an_acked_preference_survives_a_sigkill_of_redis(tmp_path: Path) -> None:
    with RedisServer(tmp_path / "redis", persistent=True) as server:
        store = ExperimentStore(server.client(socket_timeout_s=5.0))
        seed_awaiting(store, "e1")
        zs = ZenohSettings(mode="peer", listen=[loopback_endpoint()])
        with open_session(zs) as session, RobotClient(session, "amber3m-sim") as robot:
            svc = ExperimentService(
                experiment_id="e1", store=store, robot=robot,
                solver=CelerySolveClient(OptimizerClientSettings(redis=server.settings())),
            )
            svc.open()
            ack, err = svc.handle_preference(json.dumps({
                "experiment_id": "e1", "iteration": 0, "message_id": "m-kept",
                "pairs": [{"winner": "B", "loser": "A"}]}).encode())
            assert ack.accepted and err is None
            # the ack waited for Redis to write it to its append-only file
            assert int(server.client().info("persistence")["aof_buffer_length"]) == 0
        server.kill()  # SIGKILL right after the ack: no shutdown, no final fsync
        server.start()
        stored = ExperimentStore(server.client()).load("e1")
        assert stored is not None and stored.applied_message_ids == ["m-kept"]
        assert stored.iterations[0].preference is not None


def test_a_record_lost_while_its_log_remains_is_reported_not_recreated(
    tmp_path: Path, router: str
) -> None:
    with RedisServer(tmp_path / "redis") as server:
        client = server.client()
        store = ExperimentStore(client)
        rec = seed_awaiting(store, "e-lost")
        store.append_log("e-lost", {"received": "a preference"})
        client.delete(store.record_key("e-lost"))  # the record alone goes
        with pytest.raises(LostRecordError, match="record was lost") as info:
            store.load("e-lost")
        assert "restore the Redis data" in str(info.value)
        # a writer that had read the record is told it was lost, not "another service wrote it"
        with pytest.raises(LostRecordError):
            store.save(rec)
        # nor is a new record (revision 0) written over the remains
        with pytest.raises(LostRecordError):
            store.save(rec.model_copy(update={"revision": 0}))
        # the index entry alone is enough to know the experiment existed
        client.delete(store.log_key("e-lost"))
        with pytest.raises(LostRecordError):
            store.load("e-lost")
        # the real command: exit status UNAVAILABLE, nothing re-created
        out = run_service(server.url, "e-lost", router)
        assert out.returncode == ExitStatus.UNAVAILABLE, out.stdout + out.stderr
        assert "e-lost" in out.stderr and "record was lost" in out.stderr
        assert client.get(store.record_key("e-lost")) is None
        # only delete() forgets an experiment: then the id may be used afresh
        store.delete("e-lost")
        assert store.load("e-lost") is None
