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

The NLP is benchmarked bare (``SolverOptions(certify=False)``, ``--certify`` to include it);
the certificate every worker solve carries, its cost and its figures over the same seeded draw
are ``benchmarks/certify_bench.py``.

Timings on a shared machine are noisy; medians are the figures to quote.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.optimizer_worker import collocation as col  # noqa: E402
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


def draw_grid_actions(space: ActionSpace, n: int, seed: int) -> np.ndarray:
    """``(n, 5)`` distinct grid actions of ``space`` drawn with ``seed`` (the sample of this
    benchmark and of ``certify_bench.py``)."""
    rng = np.random.default_rng(seed)
    grid = space.grid()
    return grid[rng.choice(len(grid), size=n, replace=False)]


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


def _drift(result: GaitResult, params: AmberParams, n_steps: int, epsilon: float) -> float:
    """Worst relative error of step time / velocity / step length over ``n_steps`` simulated
    steps (``verify.simulate_gait``); inf if the walk fell."""
    from services.optimizer_worker.verify import simulate_gait

    report, _ = simulate_gait(result, params, n_steps=n_steps, epsilon=epsilon)
    if report.fell or report.n_completed < n_steps:
        return float("inf")
    return max(
        report.step_time_rel_error_max,
        report.velocity_rel_error_max,
        report.step_length_rel_error_max,
    )


def _impact_ratio(r: GaitResult) -> float:
    impulse = r.trajectory.impact_impulse_ns if r.trajectory is not None else (0.0, 1.0)
    return float(col.friction_ratio(impulse))


def _record(r: GaitResult) -> dict[str, object]:
    return {
        "action": r.action,
        "success": r.success,
        "status": r.status,
        "mcot": r.mcot,
        "wall_time_s": r.wall_time_s,
        "iterations": r.iterations,
        "step_time_s": r.step_time_s,
        "n_points": len(r.trajectory.t_s) if r.trajectory is not None else 0,
        "max_friction_ratio": r.max_friction_ratio,
        "impact_friction_ratio": _impact_ratio(r),
    }


def _run_sample(
    solvers: dict[str, GaitSolver],
    actions: np.ndarray,
    space: ActionSpace,
    *,
    drift_steps: int = 0,
    partial: Path | None = None,
) -> tuple[dict[str, tuple[list[GaitResult], list[GaitResult]]], dict[str, list[float | None]]]:
    """Cold and warm solves of every action by every solver, interleaved action by action
    (so that a change of the machine's load affects every solver alike).

    With ``drift_steps`` every cold success is forward-simulated and its drift printed on its
    line; with ``partial`` the records so far are rewritten to that JSON file after each action
    (a long run on a loaded machine can be read before it ends)."""
    lines: dict[str, list[dict[str, object]]] = {k: [] for k in solvers}
    drifts: dict[str, list[float | None]] = {k: [] for k in solvers}
    out: dict[str, tuple[list[GaitResult], list[GaitResult]]] = {k: ([], []) for k in solvers}
    solved: dict[str, list[GaitResult]] = {k: [] for k in solvers}
    for i, a in enumerate(actions):
        for label, solver in solvers.items():
            cold, warm = out[label]
            rc = solver.solve(a)
            cold.append(rc)
            rw = None
            if solved[label]:
                rw = solver.solve(a, warm_start=_nearest(a, solved[label], space).warm_start)
                warm.append(rw)
            best = [r for r in (rc, rw) if r is not None and r.success]
            if best:
                solved[label].append(min(best, key=lambda r: r.mcot))
            wtxt = "warm (first action)"
            if rw is not None:
                status = "ok" if rw.success else "FAIL"
                wtxt = f"warm {rw.wall_time_s:5.2f}s/{rw.iterations:3d}it {status}"
            drift = (
                _drift(rc, solver.params, drift_steps, solver.options.epsilon)
                if drift_steps > 0 and rc.success else None
            )
            tag = f" {label:8s}" if len(solvers) > 1 else ""
            dtxt = f"  drift {100 * drift:.2f} %" if drift is not None else ""
            print(
                f"[{i + 1:3d}/{len(actions)}]{tag} {np.round(a, 3)}  cold {rc.wall_time_s:5.2f}s/"
                f"{rc.iterations:3d}it {'ok' if rc.success else 'FAIL'}  {wtxt}  "
                f"mcot {rc.mcot:.4f}  T {rc.step_time_s:.3f} s  "
                f"K {len(rc.trajectory.t_s) if rc.trajectory is not None else 0}{dtxt}",
                flush=True,
            )
            drifts[label].append(drift)
            lines[label].append({
                "cold": _record(rc) | {"drift": drift},
                "warm": _record(rw) if rw is not None else None,
            })
        if partial is not None:
            partial.write_text(json.dumps(lines, indent=1))
    return out, drifts


def _drifts(
    cold: list[GaitResult], drifts: list[float | None], n_steps: int, label: str
) -> None:
    if n_steps <= 0:
        return
    ok = [d for d in drifts if d is not None]
    print(
        f"{label}: forward-simulation drift over {n_steps} steps (cold successes): "
        f"{_stats(ok)}; > 1 %: {sum(d > 0.01 for d in ok)}/{len(ok)}"
    )
    for i, d in enumerate(drifts):
        if d is not None and d > 0.01:
            tr = cold[i].trajectory
            print(f"   drift {100 * d:.2f} % at {np.round(cold[i].action, 3)} "
                  f"(T {cold[i].step_time_s:.3f} s, K {len(tr.t_s) if tr is not None else 0})")


def _compare(
    before: tuple[list[GaitResult], list[GaitResult]],
    after: tuple[list[GaitResult], list[GaitResult]],
) -> None:
    """Side-by-side figures of the baseline (before) and current (after) options."""
    print("\n== before (baseline options) vs after ==")
    for kind, b, a in (("cold", before[0], after[0]), ("warm", before[1], after[1])):
        for name, rs in (("before", b), ("after", a)):
            wall = [r.wall_time_s for r in rs]
            its = [float(r.iterations) for r in rs]
            print(
                f"{kind} {name:6s}: success {sum(r.success for r in rs)}/{len(rs)}  "
                f"wall median {np.median(wall):.3f} p95 {np.percentile(wall, 95):.3f} s  "
                f"iterations median {np.median(its):.0f} p95 {np.percentile(its, 95):.0f}"
            )
        ratio = np.median([r.wall_time_s for r in a]) / np.median([r.wall_time_s for r in b])
        print(f"{kind} wall-time median ratio after/before: {ratio:.2f}")
    rel = [
        ra.mcot / rb.mcot - 1.0
        for rb, ra in zip(before[0], after[0], strict=True)
        if rb.success and ra.success
    ]
    if rel:
        print(
            f"MCOT after/before - 1 (cold, both successful, n={len(rel)}): median "
            f"{100 * np.median(rel):+.2f} %, max {100 * max(rel):+.2f} %, "
            f"min {100 * min(rel):+.2f} %"
        )
    for name, rs in (("before", before[0]), ("after", after[0])):
        ok = [r for r in rs if r.success]
        imp = [_impact_ratio(r) for r in ok]
        st = [r.max_friction_ratio for r in ok]
        if ok:
            print(
                f"friction use {name:6s} (cold successes): impact |Fx|/Fz max {max(imp):.4f} "
                f"median {np.median(imp):.4f}; stance max |fx|/fz max {max(st):.4f}"
            )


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
    parser.add_argument("--drift-steps", type=int, default=30,
                        help="forward-simulate every cold success this many steps (0: skip)")
    parser.add_argument("--json-out", type=Path, default=None,
                        help="write the per-action records (cold, warm, drift) to this file")
    parser.add_argument(
        "--baseline", action="store_true",
        help="also solve every action with the options before issue 9 (mu_design = mu, no "
        "clearance profile, one mesh), interleaved, and print before/after side by side",
    )
    parser.add_argument(
        "--certify", action="store_true",
        help="certify every solve as the workers do (SolverOptions.certify; several seconds per "
        "gait); default: the bare NLP, whose certificate benchmarks/certify_bench.py measures",
    )
    args = parser.parse_args(argv)
    n, n_ref = (12, 3) if args.quick else (args.n, args.n_reference)

    # the bare NLP by default (its timing figures); the certificate: benchmarks/certify_bench.py
    options = SolverOptions(certify=args.certify)
    if args.nodes is not None:
        options = options.model_copy(update={"n_nodes": args.nodes})
    params = AmberParams()
    space = ActionSpace.paper_default()
    print(f"options: {options.model_dump()}")
    t0 = time.perf_counter()
    solver = GaitSolver(params, options)
    fine = solver.fine  # built on first need: here, to time all meshes together
    build = time.perf_counter() - t0
    print(f"NLP build: {build:.2f} s (n_x={solver.n_x}, n_g={solver.nlp.lbg.size}"
          + (f"; fine mesh n_x={fine.n_x}" if fine is not None else "") + ")")
    solvers = {"after": solver}
    if args.baseline:
        old = options.model_copy(update={
            "mu_design": params.friction_coefficient, "swing_clearance_m": 0.0,
            "fine_n_nodes": None,
        })
        t0 = time.perf_counter()
        solvers = {"before": GaitSolver(params, old), "after": solver}
        print(f"baseline NLP build: {time.perf_counter() - t0:.2f} s; options {old.model_dump()}")

    actions = draw_grid_actions(space, n, args.seed)
    print(f"\n== {n} seeded grid actions (seed {args.seed}) ==")
    partial = args.json_out.with_suffix(".partial.json") if args.json_out is not None else None
    runs, drift_runs = _run_sample(
        solvers, actions, space, drift_steps=args.drift_steps, partial=partial
    )
    cold, warm = runs["after"]
    print()
    records: dict[str, object] = {}
    for label, (c, w) in runs.items():
        _report(f"{label} cold", c)
        _report(f"{label} warm", w)
        drifts = drift_runs[label]
        _drifts(c, drifts, args.drift_steps, label)
        records[label] = {
            "options": solvers[label].options.model_dump(mode="json"),
            "cold": [_record(r) | {"drift": d} for r, d in zip(c, drifts, strict=True)],
            "warm": [_record(r) for r in w],
        }
    if "before" in runs:
        _compare(runs["before"], runs["after"])
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(records, indent=1))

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
