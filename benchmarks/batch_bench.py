"""Batch-solving benchmark: worker scaling, per-task queue overhead, cache-hit latency.

Starts its own ``redis-server`` on a free loopback port and real ``gaitpref worker``
subprocesses, then in one run:

1. solves the same 8 seeded grid gaits with 1 worker process, then (cache flushed) with 2,
   interleaved ``--repeats`` times: speedup of the median batch wall time (warm starts off in
   both, so each solve is the same work). The load average before each run is printed: on a
   shared machine other processes take cores from the 2-process run;
2. sends 40 requests for cached gaits through a worker one at a time (client-side lookup off):
   the submit-to-result latency of a task that does no solve is the per-task queue overhead
   (publish, broker round trip, the worker's cache GET, JSON (de)serialization, result store and
   notification); then the same 40 as one batch (overhead per task when pipelined);
3. serves 40 cached gaits from the client-side lookup (``submit_batch`` of a cached action).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/batch_bench.py [--n-nodes 20] [--gaits 8]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.local.harness import RedisServer, WorkerProcess  # noqa: E402
from services.optimizer_worker.client import make_client_app, submit_batch  # noqa: E402
from services.optimizer_worker.settings import WorkerSettings  # noqa: E402
from shared.action_space import ActionSpace  # noqa: E402
from shared.schemas.gait import SolverOptions  # noqa: E402


def worker_process(url: str, *, concurrency: int, options: SolverOptions, log: Path, warm: bool
                   ) -> WorkerProcess:
    """A worker with ``concurrency`` pool processes, warm starts on or off (not started)."""
    return WorkerProcess(
        url, log_path=log, name=f"bench{concurrency}-{os.getpid()}", concurrency=concurrency,
        solver_options=options,
        env={"GAITPREF_MAX_WARM_START_DISTANCE": "4.0" if warm else "0"},
    )


def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-nodes", type=int, default=SolverOptions().n_nodes)
    ap.add_argument("--gaits", type=int, default=8)
    ap.add_argument("--latency-samples", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=2, help="interleaved 1-/2-process runs")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON too")
    args = ap.parse_args()

    import numpy as np

    options = SolverOptions(n_nodes=args.n_nodes)
    space = ActionSpace.paper_default()
    grid = space.grid()
    rng = np.random.default_rng(args.seed)
    actions = grid[rng.choice(len(grid), size=args.gaits, replace=False)].tolist()

    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="batch_bench_") as tmpdir, \
            RedisServer(Path(tmpdir) / "redis") as redis_server:
        tmp = Path(tmpdir)
        url = redis_server.url
        client = redis_server.client()
        app = make_client_app(WorkerSettings(redis=redis_server.settings(), solver_options=options))
        walls: dict[int, list[float]] = {1: [], 2: []}
        cores: dict[int, list[float]] = {1: [], 2: []}
        cpu_s: dict[int, list[float]] = {1: [], 2: []}
        solve_times: list[float] = []
        successes: dict[int, int] = {}
        outcomes = []
        for rep in range(args.repeats):
            for n_proc in (1, 2):  # interleaved, so a change in the machine's load hits both
                client.delete(*client.keys("gaitpref:gait:*") or ["-"])
                with worker_process(url, concurrency=n_proc, options=options,
                                    log=tmp / f"w{n_proc}-{rep}.log", warm=False) as worker:
                    worker.wait_ready(timeout_s=300)
                    load = os.getloadavg()[0]
                    cpu0 = worker.cpu_s()
                    t0 = time.perf_counter()
                    outcomes = submit_batch(actions, app=app).results(timeout_s=1800)
                    wall = time.perf_counter() - t0
                    cpu = worker.cpu_s() - cpu0
                cores[n_proc].append(cpu / wall)
                cpu_s[n_proc].append(cpu)
                walls[n_proc].append(wall)
                successes[n_proc] = sum(o.success for o in outcomes)
                solve_times += [o.result.wall_time_s for o in outcomes if o.result is not None]
                print(f"run {rep + 1}: {n_proc} worker process(es): {args.gaits} gaits in "
                      f"{wall:.2f} s ({successes[n_proc]}/{args.gaits} converged, "
                      f"{cpu / wall:.2f} cores obtained, load average before {load:.2f})")
        wall1, wall2 = median(walls[1]), median(walls[2])
        speedup = wall1 / wall2
        figures.update(wall_1proc_s=wall1, wall_2proc_s=wall2, speedup=speedup,
                       cores_obtained_2proc=median(cores[2]),
                       cpu_s_per_gait=median(cpu_s[1] + cpu_s[2]) / args.gaits)

        # Queue overhead and cache hits (the 2-process run left the gaits cached).
        with worker_process(url, concurrency=1, options=options, log=tmp / "w_lat.log",
                            warm=True) as worker:
            worker.wait_ready(timeout_s=300)
            cached = [a for a, o in zip(actions, outcomes, strict=True) if o.success] or actions
            # Upper bound of the queue overhead: the whole round trip of a task that does no
            # solve (publish, broker, worker's cache GET + JSON of a full gait, result store,
            # notification).
            overhead: list[float] = []
            for i in range(args.latency_samples):
                a = cached[i % len(cached)]
                t0 = time.perf_counter()
                out = submit_batch([a], app=app, use_cache=False).results(timeout_s=30)[0]
                overhead.append(time.perf_counter() - t0)
                assert out.task_id is not None
            # The same path pipelined: one batch of no-solve tasks, wall time per task.
            t0 = time.perf_counter()
            n_amort = args.latency_samples
            submit_batch(
                [cached[i % len(cached)] for i in range(n_amort)], app=app, use_cache=False
            ).results(timeout_s=60)
            amortized = (time.perf_counter() - t0) / n_amort
            hits: list[float] = []
            for i in range(args.latency_samples):
                a = cached[i % len(cached)]
                t0 = time.perf_counter()
                out = submit_batch([a], app=app).results(timeout_s=30)[0]
                hits.append(time.perf_counter() - t0)
                assert out.cache_hit or not out.success
        figures.update(
            queue_overhead_median_ms=1e3 * median(overhead),
            queue_overhead_batched_ms=1e3 * amortized,
            cache_hit_median_ms=1e3 * median(hits),
            solve_median_s=median(solve_times),
        )
        per_core = 3600 / figures["cpu_s_per_gait"]
        figures["gaits_per_core_hour"] = per_core

        print()
        print(f"{'figure':<44}{'measured':>12}{'target':>12}")
        print(f"{'speedup 2 vs 1 worker process':<44}{speedup:>11.2f}x{'>= 1.8x':>12}")
        print(f"{'batch wall time, 1 / 2 processes (median) [s]':<44}"
              f"{wall1:>6.2f}/{wall2:<5.2f}{'':>12}")
        print(f"{'median solve time [s]':<44}{median(solve_times):>12.3f}{'':>12}")
        print(f"{'per-task queue overhead, median [ms]':<44}"
              f"{1e3 * median(overhead):>12.1f}{'<= 10':>12}")
        print(f"{'  same, pipelined in one batch, per task [ms]':<44}"
              f"{1e3 * amortized:>12.1f}{'':>12}")
        print(f"{'cache-hit latency (client lookup), median [ms]':<44}"
              f"{1e3 * median(hits):>12.1f}{'<= 50':>12}")
        print(f"{'  cores the 2-process run obtained (median)':<44}"
              f"{median(cores[2]):>12.2f}{'2.00':>12}")
        print(f"{'throughput per core [gaits/h] (n_nodes=' + str(args.n_nodes) + ')':<44}"
              f"{per_core:>12.0f}{'':>12}")
        if args.json:
            print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
