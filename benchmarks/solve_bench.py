"""Gait-solve benchmark: cold and warm-started solves of sampled grid actions vs the paper.

Run on one core (the script pins the BLAS/OpenMP threads itself)::

    .venv/bin/python benchmarks/solve_bench.py            # 60 grid actions, 10 reference solves
    .venv/bin/python benchmarks/solve_bench.py --quick    # 12 grid actions, 3 reference solves

What it measures (issue 2, "Performance"):

* NLP build time (symbolic NLP + IPOPT instances) of one :class:`GaitSolver`.
* A seeded sample of grid actions (``ActionSpace.paper_default().grid()``), each solved cold
  (from the default seed gait) and warm-started from the nearest previously solved action
  (distance in the action space scaled by the discretization), in the sample's order.
  Median / p95 / max wall time, IPOPT iterations, success rate; the failing actions and why.
* MCOT gap on a subset: our exact MCOT relative to a long, tight reference solve of the same
  action (IPOPT tol 1e-8, 3000 iterations, MCOT smoothing 0.01 W instead of 0.3 W, best of a
  start from our solution and a cold start).
* The paper's released figures (``shared/data/icra2021``): per-execution solve time and
  iterations, success counts; and our step time beside ``T_v1`` for the paper's successfully
  solved AMBER-P actions.

Timings on a shared machine are noisy; medians are the figures to quote.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.optimizer_worker.solver import GaitSolver  # noqa: E402
from shared import released_gaits  # noqa: E402
from shared.action_space import ActionSpace  # noqa: E402
from shared.robot_model import AmberParams  # noqa: E402
from shared.schemas.gait import GaitResult, SolverOptions  # noqa: E402

TARGETS = {
    "warm median [s]": 1.0,
    "cold median [s]": 3.0,
    "warm p95 [s]": 3.0,
    "MCOT gap": 0.05,
    "success": 0.98,
    "build [s]": 10.0,
}


def _stats(values: list[float]) -> str:
    if not values:
        return "n/a"
    v = np.asarray(values, dtype=float)
    return (
        f"median {np.median(v):7.3f}  p95 {np.percentile(v, 95):7.3f}  max {np.max(v):7.3f}"
    )


def _nearest(action: np.ndarray, solved: list[GaitResult], space: ActionSpace) -> GaitResult:
    d = [np.linalg.norm(space.scaled(action) - space.scaled(r.action)) for r in solved]
    return solved[int(np.argmin(d))]


def _paper_figures() -> None:
    print("\n== paper's released figures (IPOPT + MA57, 13 nodes, 500-iteration cap) ==")
    for name in ("amber_p", "amber_s"):
        times, iters, ok, total = [], [], 0, 0
        for entry in released_gaits.entries(name):
            for ex in entry["executions"]:
                times.append(float(ex["solve_time_s"]))
                iters.append(float(ex["ipopt_iterations"]))
                total += 1
                ok += int(ex["ipopt_status_from_log"] == 0)
        per_iter = np.median(np.asarray(times) / np.asarray(iters))
        print(
            f"{name}: wall [s] {_stats(times)}  min {min(times):.1f}\n"
            f"{'':9}iterations {_stats(iters)}  ~{per_iter:.3f} s/iteration;"
            f" success {ok}/{total} executions"
        )


def _run_sample(
    solver: GaitSolver, actions: np.ndarray, space: ActionSpace
) -> tuple[list[GaitResult], list[GaitResult]]:
    cold: list[GaitResult] = []
    warm: list[GaitResult] = []
    solved: list[GaitResult] = []
    for i, a in enumerate(actions):
        rc = solver.solve(a)
        cold.append(rc)
        rw = None
        if solved:
            rw = solver.solve(a, warm_start=_nearest(a, solved, space).warm_start)
            warm.append(rw)
        best = [r for r in (rc, rw) if r is not None and r.success]
        if best:
            solved.append(min(best, key=lambda r: r.mcot))
        wtxt = "warm (first action)"
        if rw is not None:
            status = "ok" if rw.success else "FAIL"
            wtxt = f"warm {rw.wall_time_s:5.2f}s/{rw.iterations:3d}it {status}"
        print(
            f"[{i + 1:3d}/{len(actions)}] {np.round(a, 3)}  cold {rc.wall_time_s:5.2f}s/"
            f"{rc.iterations:3d}it {'ok' if rc.success else 'FAIL'}  {wtxt}  mcot {rc.mcot:.4f}",
            flush=True,
        )
    return cold, warm


def _report(label: str, results: list[GaitResult]) -> None:
    ok = [r for r in results if r.success]
    print(
        f"{label}: n={len(results)} success {len(ok)}/{len(results)} "
        f"({100 * len(ok) / max(len(results), 1):.1f} %)\n"
        f"   wall [s]   {_stats([r.wall_time_s for r in results])}\n"
        f"   iterations {_stats([float(r.iterations) for r in results])}\n"
        f"   max violation of successes {max((r.max_violation for r in ok), default=0.0):.1e}"
    )
    for r in results:
        if not r.success:
            print(f"   FAILED {np.round(r.action, 3)}: {r.status} ({r.message})")


def _mcot_gap(
    solver: GaitSolver, results: list[GaitResult], n: int, options: SolverOptions
) -> list[float]:
    ref_opts = options.model_copy(update={"tol": 1e-8, "max_iter": 3000, "max_wall_time_s": 600})
    ref = GaitSolver(solver.params, ref_opts, smooth_abs_w=0.01)
    gaps = []
    for r in [r for r in results if r.success][:n]:
        t0 = time.perf_counter()
        cands = [ref.solve(r.action, warm_start=None)]
        if r.warm_start is not None:
            cands.append(ref.solve(r.action, warm_start=r.warm_start.model_copy(
                update={"lam_g": None, "lam_x": None})))
        good = [c for c in cands if c.success]
        if not good:
            print(f"   reference for {np.round(r.action, 3)} did not converge; skipped")
            continue
        best = min(c.mcot for c in good)
        gap = r.mcot / best - 1.0
        gaps.append(gap)
        print(
            f"   {np.round(r.action, 3)}: ours {r.mcot:.4f}  reference {best:.4f}  "
            f"gap {100 * gap:+.2f} %  ({time.perf_counter() - t0:.1f} s)",
            flush=True,
        )
    return gaps


def _paper_actions(solver: GaitSolver, space: ActionSpace) -> None:
    print("\n== the paper's successfully solved AMBER-P actions: our step time vs T_v1 ==")
    rel = []
    solved: list[GaitResult] = []
    for entry in released_gaits.entries("amber_p"):
        if entry["ipopt"]["status"] != 0:
            continue
        a = np.asarray(entry["action"])
        warm = _nearest(a, solved, space).warm_start if solved else None
        r = solver.solve(a, warm_start=warm)
        if not r.success:
            r = solver.solve(a)
        T_paper = released_gaits.bezier_gait(entry).step_time_s
        line = (
            f"#{entry['index']:2d} {np.round(a, 3)}  ours T {r.step_time_s:.4f} s "
            f"({'ok' if r.success else 'FAIL ' + r.status})  paper T_v1 {T_paper:.4f} s"
        )
        if r.success:
            solved.append(r)
            rel.append(r.step_time_s / T_paper - 1)
            line += f"  diff {100 * rel[-1]:+.1f} %  ours {r.wall_time_s:.2f} s/{r.iterations} it"
        print(line, flush=True)
    if rel:
        print(
            f"step time ours/paper - 1: median {100 * np.median(rel):+.1f} %, "
            f"max |.| {100 * np.max(np.abs(rel)):.1f} % over {len(rel)} gaits"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="12 actions, 3 reference solves")
    parser.add_argument("--n", type=int, default=60, help="sampled grid actions")
    parser.add_argument("--n-reference", type=int, default=10, help="MCOT reference solves")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--nodes", type=int, default=None, help="override SolverOptions.n_nodes")
    parser.add_argument("--skip-paper", action="store_true", help="skip the paper-action solves")
    args = parser.parse_args(argv)
    n, n_ref = (12, 3) if args.quick else (args.n, args.n_reference)

    options = SolverOptions() if args.nodes is None else SolverOptions(n_nodes=args.nodes)
    params = AmberParams()
    space = ActionSpace.paper_default()
    print(f"options: {options.model_dump()}")
    t0 = time.perf_counter()
    solver = GaitSolver(params, options)
    build = time.perf_counter() - t0
    print(f"NLP build: {build:.2f} s (n_x={solver.n_x}, n_g={solver.nlp.lbg.size})")

    rng = np.random.default_rng(args.seed)
    grid = space.grid()
    actions = grid[rng.choice(len(grid), size=n, replace=False)]
    print(f"\n== {n} seeded grid actions (seed {args.seed}) ==")
    cold, warm = _run_sample(solver, actions, space)
    print()
    _report("cold", cold)
    _report("warm", warm)

    print(f"\n== MCOT gap vs long tight reference solves ({n_ref} actions) ==")
    gaps = _mcot_gap(solver, cold, n_ref, options)

    _paper_figures()
    if not args.skip_paper:
        _paper_actions(solver, space)

    cw = [r.wall_time_s for r in warm]
    cc = [r.wall_time_s for r in cold]
    success = sum(r.success for r in cold) / len(cold)
    measured = {
        "warm median [s]": float(np.median(cw)) if cw else float("nan"),
        "cold median [s]": float(np.median(cc)),
        "warm p95 [s]": float(np.percentile(cw, 95)) if cw else float("nan"),
        "MCOT gap": float(np.median(gaps)) if gaps else float("nan"),  # median, see below
        "success": success,
        "build [s]": build,
    }
    print("\n== targets (one core; shared machine, timings noisy) ==")
    for k, target in TARGETS.items():
        v = measured[k]
        ok = v >= target if k == "success" else v <= target
        print(f"{k:16s} {v:8.3f}  target {'>=' if k == 'success' else '<='} {target}  "
              f"{'met' if ok else 'NOT met'}")
    if gaps:
        print(
            f"MCOT gap over {len(gaps)} reference solves: median {100 * np.median(gaps):+.2f} %, "
            f"mean {100 * np.mean(gaps):+.2f} %, max {100 * max(gaps):+.2f} % "
            "(negative: the reference found a worse local minimum)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
