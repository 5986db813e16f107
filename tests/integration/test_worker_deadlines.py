"""Deadlines under load (issue 12), on real workers slowed by real CPU hogs: a solve that takes
longer than its budget in wall time, but not in CPU time, succeeds; with the fixed wall-time
cap (``GAITPREF_MAX_SLOWDOWN=1``) the same solve is a time-out, marked ``timed_out``.

The budget is calibrated on the loaded machine itself: a first worker, under the same hogs and
with room to spare, solves the gait and reports its IPOPT wall and CPU seconds
(``GaitResult.wall_time_s``, ``cpu_time_s``); the budget is their geometric mean, so the
slowed solve's CPU time is below it and its wall time above it by the same factor.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from services.optimizer_worker.client import make_client_app, submit_batch
from services.optimizer_worker.settings import WorkerSettings
from shared.redis_client import RedisSettings
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

OPTIONS = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False)
#: A gait of a couple of hundred IPOPT iterations from the cold start (1-3 s of CPU).
HARD = [0.6, 0.7, 0.05, -0.7, 0.25]
#: Cold solves from the paper's seed, as in this process: no neighbour, no seed library.
COLD = {"GAITPREF_SEED_LIBRARY": "false", "GAITPREF_MAX_WARM_START_DISTANCE": "0"}
#: CPU hogs: three per core, each in its own session: the kernel's autogroup scheduling shares
#: the CPU between sessions, and a worker runs in its own (the harness's process group).
HOGS = 3 * (os.cpu_count() or 1)


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


@pytest.fixture
def hogs() -> Iterator[Callable[[], None]]:
    """``start()`` runs :data:`HOGS` CPU-bound processes; all killed (by pid) afterwards."""
    procs: list[subprocess.Popen[bytes]] = []

    def start() -> None:
        procs.extend(subprocess.Popen([sys.executable, "-c", "while True: pass"],
                                      start_new_session=True)
                     for _ in range(HOGS))

    try:
        yield start
    finally:
        for p in procs:
            p.kill()
            p.wait()


def _app(url: str) -> Any:
    return make_client_app(WorkerSettings(redis=RedisSettings(url=url, retry_budget_s=5.0),
                                          solver_options=OPTIONS))


@pytest.mark.slow  # three workers and CPU hogs
def test_a_slowed_worker_solves_past_its_wall_cap_and_a_wall_cap_times_out(
    redis_factory: Callable[..., Any], worker_factory: Callable[..., Any],
    hogs: Callable[[], None],
) -> None:
    hogs()
    # 1. Calibration: a 60 s wall-clock cap, far more than the gait needs.
    url = redis_factory().url
    probe = worker_factory(url, solver_options=OPTIONS,
                           env={**COLD, "GAITPREF_SOLVE_TIME_LIMIT_S": "60",
                                "GAITPREF_MAX_SLOWDOWN": "1"})
    ref = submit_batch([HARD], app=_app(url)).results(timeout_s=300)[0].result
    probe.stop()
    assert ref is not None and ref.success and ref.cpu_time_s is not None, ref
    slowdown = ref.wall_time_s / ref.cpu_time_s
    print(f"\ncalibration under {HOGS} hogs: IPOPT {ref.wall_time_s:.2f} s wall, "
          f"{ref.cpu_time_s:.2f} s CPU: slowdown {slowdown:.2f} (load {_load()})")
    # (its CPU time stretches too where vCPUs share a core: less than its wall time)
    assert slowdown > 2.0, "the hogs did not slow the worker: no test"
    budget_s = (ref.wall_time_s * ref.cpu_time_s) ** 0.5
    task_limit_s = 10 * budget_s + 30

    # 2. The CPU-time budget (bounded at 10 x in wall time): the gait is solved.
    url = redis_factory().url
    scaled = worker_factory(url, solver_options=OPTIONS, env={
        **COLD, "GAITPREF_SOLVE_TIME_LIMIT_S": f"{budget_s:.3f}", "GAITPREF_MAX_SLOWDOWN": "10",
        "GAITPREF_TASK_TIME_LIMIT_S": f"{task_limit_s:.1f}",
        "GAITPREF_VISIBILITY_TIMEOUT_S": f"{task_limit_s + 30:.1f}",
    })
    out = submit_batch([HARD], app=_app(url)).results(timeout_s=300)[0]
    scaled.stop()
    assert out.error is None and out.result is not None, out.error
    r = out.result
    print(f"budget {budget_s:.2f} s (CPU): {r.status}, IPOPT {r.wall_time_s:.2f} s wall, "
          f"{r.cpu_time_s or 0:.2f} s CPU (load {_load()})")
    assert r.success, f"{r.status}: {r.message}"
    assert not r.timed_out and not out.timed_out
    assert r.iterations == ref.iterations  # the same work
    assert r.wall_time_s > budget_s  # past what a wall-clock cap of the budget allows

    # 3. The fixed wall-time cap of the same budget: the same gait is a time-out.
    url = redis_factory().url
    worker_factory(url, solver_options=OPTIONS, env={
        **COLD, "GAITPREF_SOLVE_TIME_LIMIT_S": f"{budget_s:.3f}", "GAITPREF_MAX_SLOWDOWN": "1",
    })
    capped = submit_batch([HARD], app=_app(url)).results(timeout_s=300)[0]
    assert capped.error is None and capped.result is not None, capped.error
    print(f"wall-capped: {capped.result.status} after {capped.result.wall_time_s:.2f} s "
          f"(load {_load()})")
    assert not capped.result.success
    assert capped.result.status == "Maximum_WallTime_Exceeded"
    assert capped.result.timed_out and capped.timed_out
