"""``gaitpref precompute`` on a real redis-server and a real Celery worker.

Every gait is a real IPOPT solve on the coarse 10-node mesh without the certificate (the
behaviour under test is the bookkeeping: what is solved, skipped, adopted, recorded). Solve
counts come from the gait cache's counters (``GaitCache.solve_count``), never from a clock.
"""

from __future__ import annotations

import io
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from rich.console import Console

from services.local.harness import WorkerProcess, gaitpref_process
from services.optimizer_worker.cache import GaitCache
from services.optimizer_worker.client import load_feasibility_map, make_client_app
from services.optimizer_worker.precompute import (
    precompute_command,
    region_from_ranges,
    run_precompute,
)
from services.optimizer_worker.settings import WorkerSettings
from shared.action_space import ActionSpace
from shared.errors import ServiceUnavailableError
from shared.keys import (
    CACHE_PREFIX,
    FEASIBILITY_PREFIX,
    precompute_inflight_key,
    precompute_outcomes_key,
)
from shared.redis_client import RedisSettings
from shared.robot_model import AmberParams
from shared.schemas.feasibility import PrecomputeOutcome
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

OPTIONS = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False, poincare_stability=False)
MODEL_ID = AmberParams().model_id
HASH = OPTIONS.options_hash()
SPACE = ActionSpace.paper_default()
#: 2 x 2 = 4 grid actions around the paper's AMBER-P a*.
SMALL = {"velocity_mps": (0.40, 0.45), "clearance_tau": (0.5, 0.5),
         "min_clearance_m": (0.07, 0.07), "impact_velocity_mps": (-0.6, -0.6),
         "step_length_m": (0.30, 0.35)}
#: 4 x 2 = 8 grid actions, for the kill test.
EIGHT = {**SMALL, "velocity_mps": (0.35, 0.50)}
EIGHT_ARGS = ["--range", "velocity_mps=0.35:0.5", "--range", "clearance_tau=0.5",
              "--range", "min_clearance_m=0.07", "--range", "impact_velocity_mps=-0.6",
              "--range", "step_length_m=0.3:0.35"]


def settings_for(url: str) -> WorkerSettings:
    return WorkerSettings(redis=RedisSettings(url=url, retry_budget_s=5.0),
                          solver_options=OPTIONS)


def clear(url: str) -> None:
    """Delete the gait cache and the precompute records (not the broker's own keys)."""
    client = redis.Redis.from_url(url)
    for pattern in (f"{CACHE_PREFIX}:*", f"{FEASIBILITY_PREFIX}:*"):
        keys = list(client.scan_iter(match=pattern, count=1000))
        if keys:
            client.delete(*keys)
    client.close()


def solve_counts(url: str, actions: Any) -> list[int]:
    cache = GaitCache(redis.Redis.from_url(url), space=SPACE)
    return [cache.solve_count(cache.key(MODEL_ID, HASH, a)) for a in actions]


@pytest.fixture(scope="module")
def worker(redis_server: str, module_worker_factory: Callable[..., WorkerProcess]
           ) -> WorkerProcess:
    """One single-process worker on the session redis, shared by this module's tests."""
    return module_worker_factory(redis_server, solver_options=OPTIONS)


@pytest.fixture
def url(redis_server: str) -> Iterator[str]:
    clear(redis_server)
    yield redis_server
    clear(redis_server)


def test_precompute_fills_the_cache_then_skips_it_and_counts_per_dimension(
    url: str, worker: WorkerProcess
) -> None:
    settings = settings_for(url)
    app = make_client_app(settings)
    actions = region_from_ranges(SPACE, SMALL).actions()
    assert actions.shape == (4, 5)
    seen: list[int] = []
    report = run_precompute(actions, settings=settings, app=app, space=SPACE, window=2,
                            on_progress=lambda p, _: seen.append(p.done))
    assert report.submitted == 4 and report.skipped_cached == 0 and report.adopted == 0
    assert seen == [0, 1, 2, 3, 4]
    kinds = [o.kind for o in report.outcomes]
    assert kinds.count("timed_out") + kinds.count("error") == 0, report.outcomes
    cache = GaitCache(redis.Redis.from_url(url), space=SPACE)
    cached = [cache.get(cache.key(MODEL_ID, HASH, a)) is not None for a in actions]
    assert cached == [k == "solved" for k in kinds]
    assert solve_counts(url, actions) == [1, 1, 1, 1]

    # the summary: every dimension's counts add up to the region, per grid value
    totals = report.region_map.totals
    assert totals.total == 4 and totals.solved == kinds.count("solved")
    for dim in report.region_map.dimensions:
        assert sum(v.counts.total for v in dim.values) == 4
    velocity = {v.value: v.counts for v in report.region_map.dimensions[0].values}
    assert velocity[0.4].total == 2 and velocity[0.45].total == 2 and velocity[0.5].total == 0
    solved_at_04 = sum(k == "solved" for a, k in zip(actions, kinds, strict=True) if a[0] == 0.4)
    assert velocity[0.4].solved == solved_at_04
    stored = load_feasibility_map(redis.Redis.from_url(url), model_id=MODEL_ID,
                                  options_hash=HASH)
    assert stored is not None and stored.totals == totals
    assert len(stored.infeasible_actions) == kinds.count("failed") + kinds.count("uncertified")

    # a second run solves nothing: the gaits come from the cache, the failures are known
    again = run_precompute(actions, settings=settings, app=app, space=SPACE, window=2)
    assert again.skipped_cached == kinds.count("solved")
    assert again.skipped_recorded == 4 - kinds.count("solved")
    assert again.submitted == 0
    assert solve_counts(url, actions) == [1, 1, 1, 1]
    assert [o.kind for o in again.outcomes] == kinds


def test_precompute_resumes_after_sigkill_without_solving_anything_twice(
    url: str, worker: WorkerProcess, tmp_path: Path
) -> None:
    """The first run (a ``gaitpref precompute`` process) is SIGKILLed with tasks queued and
    running; the worker is then frozen (SIGSTOP) so those tasks are still queued when the
    second run starts: it must adopt them, not submit them again, and finish the rest."""
    actions = region_from_ranges(SPACE, EIGHT).actions()
    assert len(actions) == 8
    env = {"GAITPREF_BROKER_URL": url, "GAITPREF_SOLVER_OPTIONS": OPTIONS.model_dump_json()}
    client = redis.Redis.from_url(url)
    out_key = precompute_outcomes_key(MODEL_ID, HASH)
    inflight_key = precompute_inflight_key(MODEL_ID, HASH)
    first = gaitpref_process(["precompute", *EIGHT_ARGS, "--window", "4"],
                             log_path=tmp_path / "first.log", env=env)
    frozen = False
    try:
        with first:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and first.running and not (
                    client.hlen(out_key) >= 2 and client.hlen(inflight_key) >= 2):
                time.sleep(0.02)
            first.kill(signal.SIGKILL)  # mid-run: tasks queued and running, results pending
            os.killpg(worker.pid, signal.SIGSTOP)
            frozen = True
        done_at_kill = client.hlen(out_key)
        assert 2 <= done_at_kill < 8, first.log()
        assert client.hlen(inflight_key) >= 2, first.log()

        def thaw(_: Any, outcome: PrecomputeOutcome | None) -> None:
            nonlocal frozen
            if outcome is None and frozen:  # every lookup done, nothing submitted yet
                os.killpg(worker.pid, signal.SIGCONT)
                frozen = False

        settings = settings_for(url)
        report = run_precompute(actions, settings=settings, app=make_client_app(settings),
                                space=SPACE, window=4, on_progress=thaw)
    finally:
        if frozen:
            os.killpg(worker.pid, signal.SIGCONT)
    assert report.adopted >= 1  # the killed run's queued tasks: waited for, not resubmitted
    assert report.adopted + report.submitted + report.skipped_cached \
        + report.skipped_recorded == 8
    assert client.hlen(out_key) == 8 and client.hlen(inflight_key) == 0
    # the worker solved each action exactly once over both runs (failures included)
    assert solve_counts(url, actions) == [1] * 8
    records = [PrecomputeOutcome.model_validate_json(v)
               for v in client.hgetall(out_key).values()]
    assert sorted(tuple(r.action) for r in records) == sorted(tuple(a) for a in actions.tolist())
    assert all(r.kind not in ("timed_out", "error") for r in records), records


def test_precompute_command_ends_with_the_summary(
    url: str, worker: WorkerProcess, tmp_path: Path
) -> None:
    env = {"GAITPREF_BROKER_URL": url, "GAITPREF_SOLVER_OPTIONS": OPTIONS.model_dump_json()}
    args = ["precompute", "--around", "0.45,0.5,0.07,-0.6,0.3", "--radius", "1,0,0,0,0"]
    with gaitpref_process(args, log_path=tmp_path / "cmd.log", env=env) as cmd:
        status = cmd.wait(timeout_s=120)
    log = cmd.log()
    assert status == 0, log
    assert "feasibility per dimension (3 actions)" in log
    assert "0 adopted from an earlier run, 3 submitted" in log
    for value in ("0.4", "0.45", "0.5"):
        assert f" {value} " in log
    stored = load_feasibility_map(redis.Redis.from_url(url), model_id=MODEL_ID,
                                  options_hash=HASH)
    assert stored is not None and stored.totals.total == 3


def test_precompute_progress_bar_on_a_terminal(url: str, worker: WorkerProcess) -> None:
    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=150)
    precompute_command(around="0.45,0.5,0.07,-0.6,0.3", radius="0", ranges=[], window=2,
                       task_timeout_s=120.0, retry_failed=False, broker=url, console=console,
                       settings=settings_for(url))
    text = out.getvalue()
    assert "precompute" in text and "1/1" in text and "ETA" in text
    assert "1 solved" in text or "1 failed" in text
    assert "feasibility per dimension (1 actions)" in text


def test_precompute_refuses_to_start_without_a_worker(redis_factory: Callable[..., Any]) -> None:
    server = redis_factory()
    settings = settings_for(server.url)
    with pytest.raises(ServiceUnavailableError, match="no optimizer worker is up"):
        run_precompute(region_from_ranges(SPACE, SMALL).actions(), settings=settings,
                       space=SPACE)


def test_a_time_out_is_recorded_as_such_and_tried_again(redis_factory: Callable[..., Any]
                                                       ) -> None:
    """No worker takes the tasks: each ends ``timed_out`` (not evidence of infeasibility, not
    in the map's infeasible actions) and the next run submits it again."""
    server = redis_factory()
    settings = settings_for(server.url)
    actions = region_from_ranges(SPACE, SMALL).actions()
    report = run_precompute(actions, settings=settings, space=SPACE, require_workers=False,
                            task_timeout_s=1.0)
    assert [o.kind for o in report.outcomes] == ["timed_out"] * 4
    assert {o.status for o in report.outcomes} == {"NoResult"}
    assert report.incomplete == 4
    assert report.stored_map.infeasible_actions == []
    assert len(report.stored_map.timed_out_actions) == 4
    client = redis.Redis.from_url(server.url)
    assert client.hlen(precompute_inflight_key(MODEL_ID, HASH)) == 0
    again = run_precompute(actions, settings=settings, space=SPACE, require_workers=False,
                           task_timeout_s=1.0)
    assert again.submitted == 4 and again.skipped_recorded == 0
