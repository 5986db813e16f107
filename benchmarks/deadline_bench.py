"""Deadlines under load (issue 12): time-outs of real solves on 2 loaded workers, with the fixed
wall-time cap (``max_slowdown`` 1, the behaviour before) and with the CPU-time budget.

For each ``--max-slowdown`` value: its own ``redis-server`` (an empty gait cache), 2 real
``gaitpref worker`` processes (1 pool process each, the default certified NLP), ``--hogs``
CPU-bound processes on top, then ``--experiments`` client threads each submitting
``--rounds`` batches of 4 distinct seeded grid gaits, one batch after the other (an
experiment's iterations). Counts successes, time-outs (``GaitResult.timed_out`` or Celery's
hard limit) and genuine failures, with the load average before and after.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/deadline_bench.py [--max-slowdown 1,3]
        [--hogs 2] [--experiments 3] [--rounds 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.local.harness import RedisServer, WorkerProcess  # noqa: E402
from services.optimizer_worker.client import GaitOutcome, make_client_app, submit_batch  # noqa: E402
from services.optimizer_worker.settings import WorkerSettings  # noqa: E402
from shared.action_space import ActionSpace  # noqa: E402
from shared.schemas.gait import SolverOptions  # noqa: E402

HOG = "while True:\n    pass\n"


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def run(max_slowdown: float, *, actions: list[list[float]], hogs: int, experiments: int,
        rounds: int, tmp: Path) -> dict[str, Any]:
    """One configuration: the outcome counts and figures."""
    options = SolverOptions()
    with RedisServer(tmp / f"redis-{max_slowdown:g}") as server:
        env = {"GAITPREF_MAX_SLOWDOWN": f"{max_slowdown:g}"}
        workers = [
            WorkerProcess(server.url, log_path=tmp / f"w{i}-{max_slowdown:g}.log",
                          name=f"deadline{i}-{os.getpid()}", solver_options=options, env=env)
            for i in range(2)
        ]
        hog_procs: list[subprocess.Popen[bytes]] = []
        try:
            for w in workers:
                w.start()
            for w in workers:
                w.wait_ready(timeout_s=300)
            hog_procs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(hogs)]
            time.sleep(5.0)  # let the load average see the hogs
            load_before = load()
            app = make_client_app(WorkerSettings(redis=server.settings(), solver_options=options))
            outcomes: list[GaitOutcome] = []
            lock = threading.Lock()

            def experiment(e: int) -> None:
                for r in range(rounds):
                    k = (e * rounds + r) * 4
                    batch = submit_batch(actions[k:k + 4], app=app)
                    got = batch.results(timeout_s=900)
                    with lock:
                        outcomes.extend(got)

            t0 = time.monotonic()
            threads = [threading.Thread(target=experiment, args=(e,)) for e in range(experiments)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            elapsed = time.monotonic() - t0
            load_after = load()
        finally:
            for p in hog_procs:
                p.kill()
                p.wait()
            for w in workers:
                w.stop()
    ok = [o for o in outcomes if o.success]
    timed_out = [o for o in outcomes if not o.success and o.timed_out]
    failed = [o for o in outcomes if not o.success and not o.timed_out]
    walls = [o.result.wall_time_s for o in outcomes if o.result is not None]
    settings = WorkerSettings(max_slowdown=max_slowdown)
    return {
        "max_slowdown": max_slowdown,
        "solve_budget_s": settings.solve_time_limit_s,
        "solve_wall_bound_s": settings.solve_wall_bound_s,
        "task_time_limit_s": settings.effective_task_time_limit_s,
        "solves": len(outcomes),
        "succeeded": len(ok),
        "timed_out": len(timed_out),
        "failed_otherwise": len(failed),
        "failure_statuses": sorted(
            (o.result.status if o.result is not None else str(o.error))[:60] for o in failed
        ),
        "succeeded_past_the_budget_wall": sum(
            1 for o in ok if o.result is not None and o.result.wall_time_s > 12.0
        ),
        "ipopt_wall_s_median": statistics.median(walls) if walls else float("nan"),
        "ipopt_wall_s_max": max(walls) if walls else float("nan"),
        "elapsed_s": elapsed,
        "load_before": load_before,
        "load_after": load_after,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-slowdown", default="1,3", help="comma-separated values to compare")
    ap.add_argument("--hogs", type=int, default=2)
    ap.add_argument("--experiments", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import numpy as np

    grid = ActionSpace.paper_default().grid()
    rng = np.random.default_rng(args.seed)
    n = args.experiments * args.rounds * 4
    actions = grid[rng.choice(len(grid), size=n, replace=False)].tolist()
    figures = []
    with tempfile.TemporaryDirectory(prefix="deadline_bench_") as tmpdir:
        for value in (float(v) for v in args.max_slowdown.split(",")):
            fig = run(value, actions=actions, hogs=args.hogs, experiments=args.experiments,
                      rounds=args.rounds, tmp=Path(tmpdir))
            figures.append(fig)
            print(f"max_slowdown {value:g}: {fig['solves']} solves, {fig['succeeded']} ok, "
                  f"{fig['timed_out']} timed out, {fig['failed_otherwise']} failed otherwise "
                  f"{fig['failure_statuses']}; {fig['succeeded_past_the_budget_wall']} ok past "
                  f"12 s of IPOPT wall time; IPOPT wall median {fig['ipopt_wall_s_median']:.1f} s,"
                  f" max {fig['ipopt_wall_s_max']:.1f} s; {fig['elapsed_s']:.0f} s; load "
                  f"{fig['load_before']} -> {fig['load_after']}", flush=True)
    if args.json:
        print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
