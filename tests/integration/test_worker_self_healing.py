"""A worker that loses its solver process serves again within seconds (issue 12, item 1).

One real Celery worker (one pool process) on a real redis-server. Its solver process is
SIGKILLed mid-solve three times in a row, found by the pid the task reports when it starts
(``task_track_started`` stores ``{"pid": ...}`` with the STARTED state). Each time the killed
task is re-run (``acks_late`` + ``reject_on_worker_lost``) by a replacement process and its
gait is solved; the time from the kill to the re-run's start and to its result is measured.
With the NLP built in every new pool process (and Celery's 4 s ``worker_proc_alive_timeout``)
no replacement ever came up on a loaded machine; with the NLP inherited from the worker's main
process (:func:`services.optimizer_worker.tasks.prebuild`) a replacement starts the task at once.

A task past Celery's hard ``time_limit`` (its process is killed) fails clearly and the worker
solves the next gait. Cheap gaits (10 nodes, no certificate) keep this short; set
``GAITPREF_TEST_HEALING_N_NODES=16`` to measure with the default mesh.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from typing import Any

import pytest

from services.optimizer_worker.client import make_client_app, submit_batch
from services.optimizer_worker.settings import WorkerSettings
from shared.redis_client import RedisSettings
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

OPTIONS = SolverOptions(
    n_nodes=int(os.environ.get("GAITPREF_TEST_HEALING_N_NODES", "10")),
    fine_n_nodes=None, certify=False,
)
#: Kill -> the killed task running again in a replacement process [s]. The bound of issue 12 is
#: 10 s on a loaded machine; a replacement that builds the default NLP took 13 s at load 8, and
#: one under Celery's old 4 s alive timeout never came up at all.
RESTART_BOUND_S = 10.0
#: Kill -> the re-run's result [s]: the restart plus one cheap solve on a loaded core.
RESULT_BOUND_S = 25.0
#: Distinct gaits (project order), none in a fresh cache.
ACTIONS = [
    [0.44, 0.54, 0.076, -0.6, 0.32],
    [0.39, 0.54, 0.096, -0.6, 0.37],
    [0.49, 0.54, 0.056, -0.6, 0.27],
    [0.44, 0.54, 0.116, -0.6, 0.37],
]


def _started_pid(app: Any, task_id: str) -> int | None:
    """The pid the task reported when it started, while it runs (STARTED); else None."""
    res = app.AsyncResult(task_id)
    if res.state != "STARTED" or not isinstance(res.info, dict):
        return None
    pid = res.info.get("pid")
    return int(pid) if pid is not None else None


def _wait(predicate: Callable[[], Any], *, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"{what} not seen in {timeout_s:g} s")


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def test_three_sigkilled_solver_processes_in_a_row_each_rerun_and_solved(
    redis_factory: Callable[..., Any], worker_factory: Callable[..., Any]
) -> None:
    url = redis_factory().url
    worker = worker_factory(url, solver_options=OPTIONS)
    app = make_client_app(WorkerSettings(
        redis=RedisSettings(url=url, retry_budget_s=5.0), solver_options=OPTIONS))
    restarts: list[float] = []
    results: list[float] = []
    for action in ACTIONS[:3]:
        handle = submit_batch([action], app=app)
        tid = handle.task_ids[0]
        assert tid is not None
        victim = _wait(lambda tid=tid: _started_pid(app, tid), timeout_s=60,
                       what="the task's start")
        t_kill = time.monotonic()
        os.kill(victim, signal.SIGKILL)
        # The same task again, started by another process (a replacement of the victim).
        _wait(lambda tid=tid, victim=victim: (
            (pid := _started_pid(app, tid)) is not None and pid != victim
        ) or app.AsyncResult(tid).ready(), timeout_s=60, what="the killed task's re-run")
        restarts.append(time.monotonic() - t_kill)
        out = handle.results(timeout_s=60)[0]
        results.append(time.monotonic() - t_kill)
        assert out.error is None and out.result is not None, out.error
        assert out.result.action == action
        assert worker.running
    print(f"\nself-healing: kill -> re-run started {[round(t, 2) for t in restarts]} s, "
          f"-> result {[round(t, 2) for t in results]} s (load {_load()})")
    assert worker.received().count(tid) == 2  # the last killed task: delivered, then re-run
    # No replacement built an NLP: each inherited the main process's (4 processes in all).
    log = worker.log()
    assert log.count("up (default NLP inherited)") == 4, log[-3000:]
    assert "ForkPoolWorker" not in "".join(
        line for line in log.splitlines() if "built NLP" in line)
    assert max(restarts) <= RESTART_BOUND_S, restarts
    assert max(results) <= RESULT_BOUND_S, results
    # And the worker still serves: one more gait, nothing killed.
    out = submit_batch([ACTIONS[3]], app=app).results(timeout_s=60)[0]
    assert out.error is None and out.result is not None, out.error


def test_a_task_past_the_hard_time_limit_fails_clearly_and_the_worker_serves_on(
    redis_factory: Callable[..., Any], worker_factory: Callable[..., Any]
) -> None:
    url = redis_factory().url
    # A 2.5 s hard limit; IPOPT stops at 1.5 s. A gait of a 60-node mesh must first build its
    # NLP inside the task (the worker inherited only the 10-node one): far past 2.5 s.
    env = {"GAITPREF_TASK_TIME_LIMIT_S": "2.5", "GAITPREF_SOLVE_TIME_LIMIT_S": "1.5",
           "GAITPREF_MAX_SLOWDOWN": "1"}  # (a wall-clock cap: the 2.5 s must exceed it)
    worker = worker_factory(url, solver_options=OPTIONS, env=env)
    settings = WorkerSettings(redis=RedisSettings(url=url, retry_budget_s=5.0),
                              solver_options=OPTIONS)
    app = make_client_app(settings)
    slow = OPTIONS.model_copy(update={"n_nodes": 60})
    t0 = time.monotonic()
    out = submit_batch([ACTIONS[0]], options=slow, app=app).results(timeout_s=60)[0]
    t_limit = time.monotonic()
    assert out.result is None and out.error is not None
    assert "TimeLimitExceeded" in out.error, out.error
    assert out.timed_out  # told apart from a genuine failure
    assert t_limit - t0 < 30
    nxt = submit_batch([ACTIONS[1]], app=app).results(timeout_s=60)[0]
    recovered = time.monotonic() - t_limit
    print(f"\nhard time limit: killed after {t_limit - t0:.2f} s, next result "
          f"{recovered:.2f} s later (load {_load()})")
    assert nxt.error is None and nxt.result is not None, nxt.error
    assert recovered <= RESULT_BOUND_S
    assert worker.running
    assert "Hard time limit" in worker.log()
