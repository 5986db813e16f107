"""The whole product loop on one machine, every service its own process, as deployed.

* ``redis-server`` (broker, result backend, gait cache, experiment records) on a free port;
* one Celery optimizer worker subprocess (``OMP_NUM_THREADS=1``, the default solver options);
* ``gaitpref bridge`` (a zenoh router on a free loopback port, multicast scouting off) and
  ``gaitpref sim-robot`` (the simulated AMBER-3M, as fast as the CPU allows) subprocesses;
* ``gaitpref experiment run`` (the experiment service) subprocess;
* a simulated operator with a hidden utility answering over zenoh from this process, and one
  iteration answered by the operator CLI ``gaitpref prefer``.

Three iterations end to end; the stored record is then replayed into an independent learner,
which must propose the same batches and reach the same state: the record holds the whole
experiment.
"""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest

from services.learner.experiment import make_learner
from services.learner.experiment_node import ExperimentClient
from services.learner.experiment_store import ExperimentStore
from services.local.demo import HiddenUtility, SimulatedOperator
from services.local.harness import (
    CLI_MODULE,
    REPO_ROOT,
    WorkerProcess,
    client_session,
    gaitpref_process,
    robot_processes,
    wait_alive,
)
from shared import keys
from shared.action_space import ActionSpace
from shared.schemas.experiment import ExperimentState, Preference

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(300)]

ITERATIONS = 3
#: The iteration answered with ``gaitpref prefer`` (the first prompt from this one on).
CLI_FROM_ITERATION = 1


def test_preference_loop_end_to_end(redis_server: str, tmp_path: Path) -> None:
    robot_id = f"e2e-{os.getpid()}"
    eid = f"e2e-{os.getpid()}"
    store = ExperimentStore.from_url(redis_server)
    space = ActionSpace.paper_default()
    utility = HiddenUtility(space, random_seed=7)
    cli_prompts: queue.Queue[ExperimentState] = queue.Queue()

    def answer(state: ExperimentState) -> Preference | None:
        if state.iteration >= CLI_FROM_ITERATION and cli_prompts.empty() and not cli_done:
            cli_prompts.put(state)
            return None
        return operator.judge(state)

    cli_done: list[int] = []
    with ExitStack() as stack:
        worker = stack.enter_context(WorkerProcess(redis_server, log_path=tmp_path / "worker.log"))
        # bridge.log, robot.log; the robot starts once the bridge's router listens
        endpoint = stack.enter_context(robot_processes(robot_id, logdir=tmp_path))
        session = stack.enter_context(client_session(endpoint))
        wait_alive(session, robot_id)
        worker.wait_ready()
        client = stack.enter_context(ExperimentClient(session, eid))
        operator = stack.enter_context(
            SimulatedOperator(client, utility, random_seed=3, answer=answer))
        t0 = time.monotonic()
        service = stack.enter_context(gaitpref_process([
            "experiment", "run", "--id", eid, "--redis", redis_server,
            "--broker", redis_server, "--connect", endpoint, "--robot-id", robot_id,
            "--iterations", str(ITERATIONS), "--trial-steps", "8", "--seed", "5",
        ], log_path=tmp_path / "service.log"))

        # the operator CLI answers the first prompt from CLI_FROM_ITERATION on
        prompt: ExperimentState | None = None
        while prompt is None and service.running:
            try:
                prompt = cli_prompts.get(timeout=1.0)
            except queue.Empty:
                continue
        if prompt is not None:
            prefer = [sys.executable, "-m", CLI_MODULE, "prefer", "--experiment", eid,
                      "--iteration", str(prompt.iteration), "--connect", endpoint]
            best = max(prompt.judge, key=lambda s: float(utility(
                next(x.action for x in prompt.slots if x.slot == s))[0]))
            # a wrong answer first: a non-zero exit naming the field, nothing told
            bad = subprocess.run([*prefer, "--winner", best, "--loser", "Q"], cwd=REPO_ROOT,
                                 capture_output=True, text=True, timeout=60)
            assert bad.returncode == 2 and "pairs[0].loser" in bad.stderr, bad.stderr
            out = subprocess.run(
                [*prefer, "--winner", best, "--reason", "from the CLI", "--operator", "cli"],
                cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
            )
            assert out.returncode == 0, out.stdout + out.stderr
            assert '"accepted": true' in out.stdout
            cli_done.append(prompt.iteration)

        assert service.wait(timeout_s=200) == 0, service.log()[-3000:]
        elapsed = time.monotonic() - t0
        assert not operator.failures

    rec = store.load(eid)
    assert rec is not None, service.log()[-3000:]
    assert rec.status == "finished" and rec.iterations_done == ITERATIONS
    assert f"{ITERATIONS} iterations told" in service.log()
    walked = 0
    for it in rec.iterations:
        assert it.phase == "told" and it.a_star is not None and it.told is not None
        for t in it.trials:
            assert t.solve_status in ("solved", "failed")
            if t.solve_status == "solved":
                assert t.gait_id and t.gait_id.startswith(keys.CACHE_PREFIX)
                assert t.summary is not None and t.summary.trial_id == t.trial_id
                assert t.summary.robot_id == robot_id
                walked += t.summary.walked
        if not it.told.automatic:
            assert it.preference is not None
            assert it.preference.operator in ("simulated", "cli")
    assert walked >= 2, "no gait walked: the loop never reached the operator"
    answered = [it for it in rec.iterations if it.preference is not None]
    assert cli_done, "no prompt from iteration 1 on: the operator CLI was not exercised"
    assert any(it.preference.operator == "cli" for it in answered)  # type: ignore[union-attr]
    assert len(rec.applied_message_ids) == len(answered)

    # replay: an independent learner told the stored feedback proposes the stored batches
    learner = make_learner(rec.config, space)
    for it in rec.iterations:
        batch = [a.tolist() for a in learner.ask()]
        assert batch == it.actions
        assert it.told is not None
        learner.tell(it.told.prefs, failed=it.told.failed, ties=it.told.ties)
        assert it.a_star is not None and np.array_equal(learner.best(), it.a_star)
    assert learner.state_dict() == rec.learner_state
    kinds = [e["kind"] for e in store.log(eid)]
    assert kinds.count("accepted") == len(answered)
    assert kinds.count("rejected") == len(cli_done)
    print(f"e2e: {ITERATIONS} iterations in {elapsed:.1f} s, a* utility "
          f"{[round(utility.normalized(a), 3) for a in rec.a_star_history]}")
