"""Deadlines under load (issue 12), on real workers slowed by real CPU hogs: a solve that takes
longer than its budget in wall time, but not in CPU time, succeeds; with the fixed wall-time
cap (``GAITPREF_MAX_SLOWDOWN=1``) the same solve is a time-out, marked ``timed_out``.

The budget is set from the CPU time of the same cold solve in this process (before the hogs
start), so the test holds on a fast or a slow machine: 1.2 x the CPU seconds it needs, while
:data:`HOGS` hogs on top of the worker leave it under half a core (its wall time 2-3 x its CPU
time).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from services.optimizer_worker.client import make_client_app, submit_batch
from services.optimizer_worker.settings import WorkerSettings
from services.optimizer_worker.solver import GaitSolver
from shared.redis_client import RedisSettings
from shared.robot_model import AmberParams
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

OPTIONS = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False)
#: A gait of a couple of hundred IPOPT iterations from the cold start (1-3 s of CPU).
HARD = [0.6, 0.7, 0.05, -0.7, 0.25]
#: Cold solves from the paper's seed, as in this process: no neighbour, no seed library.
COLD = {"GAITPREF_SEED_LIBRARY": "false", "GAITPREF_MAX_WARM_START_DISTANCE": "0"}
#: CPU hogs: twice the cores (at least 4), so the worker gets well under half a core.
HOGS = max(4, 2 * (os.cpu_count() or 1))


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


@pytest.fixture
def hogs() -> Iterator[Callable[[], None]]:
    """``start()`` runs :data:`HOGS` CPU-bound processes; all killed (by pid) afterwards."""
    procs: list[subprocess.Popen[bytes]] = []

    def start() -> None:
        procs.extend(subprocess.Popen([sys.executable, "-c", "while True: pass"])
                     for _ in range(HOGS))

    try:
        yield start
    finally:
        for p in procs:
            p.kill()
            p.wait()


@pytest.mark.slow  # two workers and CPU hogs
def test_a_slowed_worker_solves_past_its_wall_cap_and_a_wall_cap_times_out(
    redis_factory: Callable[..., Any], worker_factory: Callable[..., Any],
    hogs: Callable[[], None],
) -> None:
    solver = GaitSolver(AmberParams(), OPTIONS)
    t0 = time.process_time()
    quiet = solver.solve(HARD)
    cpu_s = time.process_time() - t0
    assert quiet.success, quiet.message
    budget_s = 1.2 * cpu_s  # (cpu_s also counts building the result: IPOPT's share is less)
    url = redis_factory().url
    base = {**COLD, "GAITPREF_SOLVE_TIME_LIMIT_S": f"{budget_s:.3f}"}
    scaled = worker_factory(url, solver_options=OPTIONS,
                            env={**base, "GAITPREF_MAX_SLOWDOWN": "10",
                                 "GAITPREF_TASK_TIME_LIMIT_S": "100"})
    app = make_client_app(WorkerSettings(redis=RedisSettings(url=url, retry_budget_s=5.0),
                                         solver_options=OPTIONS))
    hogs()
    time.sleep(2.0)
    out = submit_batch([HARD], app=app).results(timeout_s=300)[0]
    assert out.error is None and out.result is not None, out.error
    r = out.result
    print(f"\nbudget {budget_s:.2f} s (CPU); slowed solve: {r.status}, IPOPT wall "
          f"{r.wall_time_s:.2f} s (load {_load()})")
    assert r.success, f"{r.status}: {r.message}"
    assert not r.timed_out and not out.timed_out
    assert r.iterations == quiet.iterations  # the same work
    assert r.wall_time_s > budget_s, "the hogs did not slow the worker: no test"

    # The fixed wall-time cap on the same loaded machine (its own Redis: an empty gait cache):
    # the same gait is a time-out.
    scaled.stop()
    url2 = redis_factory().url
    worker_factory(url2, solver_options=OPTIONS, env={**base, "GAITPREF_MAX_SLOWDOWN": "1"})
    app2 = make_client_app(WorkerSettings(redis=RedisSettings(url=url2, retry_budget_s=5.0),
                                          solver_options=OPTIONS))
    capped = submit_batch([HARD], app=app2).results(timeout_s=300)[0]
    assert capped.error is None and capped.result is not None, capped.error
    print(f"wall-capped solve: {capped.result.status} after {capped.result.wall_time_s:.2f} s "
          f"(load {_load()})")
    assert not capped.result.success
    assert capped.result.status == "Maximum_WallTime_Exceeded"
    assert capped.result.timed_out and capped.timed_out
