"""Certificate benchmark: every returned success is certified (issue 9, acceptance).

The seeded grid actions of ``benchmarks/solve_bench.py`` (same seed, same draw), each solved
cold twice over: with ``SolverOptions(certify=False)`` (before: the bare NLP, success = IPOPT
converged within tolerance) and then certified as the solver does it
(:func:`services.optimizer_worker.certify.certify_gait`; a drift failure on the 16-node mesh
is re-solved on the fine mesh by a ``certify=True`` solver, exactly the solve path). Prints
per action the solve and certificate time and the figures; then success rate and solve time
before/after, and the acceptance figures over the certified gaits: impact friction use
(<= 0.8 mu), mid-swing toe height (> 0), 30-step drift (<= 1 %), the push and the jitter.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/certify_bench.py [--n 60] [--json-out F]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.solve_bench import draw_grid_actions  # noqa: E402
from services.optimizer_worker.certify import certify_gait, drift_failed  # noqa: E402
from services.optimizer_worker.solver import GaitSolver  # noqa: E402
from shared.action_space import ActionSpace  # noqa: E402
from shared.robot_model import AmberParams  # noqa: E402
from shared.schemas.gait import GaitCertificate, SolverOptions  # noqa: E402


def _q(values: list[float]) -> str:
    if not values:
        return "n=0"
    v = np.asarray(values, dtype=float)
    return (f"n={v.size} median {np.median(v):.3f} p95 {np.percentile(v, 95):.3f} "
            f"min {v.min():.4f} max {v.max():.4f}")


def summarize(rows: list[dict[str, Any]], mu: float) -> None:
    """Success rate, times and the acceptance figures of per-action records (``--json-out``)."""
    n = len(rows)
    conv = [x for x in rows if x["converged"]]
    ok = [x for x in conv if x.get("certified")]
    certs = [GaitCertificate.model_validate(x["certificate"]) for x in ok]
    solve_before = [float(x["solve_s"]) for x in rows]
    solve_after = [float(x["solve_s"]) + float(x.get("certificate_s", 0.0)) for x in rows]
    cert_s = [float(x["certificate_s"]) for x in conv]
    print(f"\nsuccess before (converged): {len(conv)}/{n}; after (certified): {len(ok)}/{n}; "
          f"re-solved on the fine mesh: {sum(bool(x.get('resolved_fine')) for x in conv)}")
    print(f"solve wall time before [s]: {_q(solve_before)}")
    print(f"solve + certificate after [s]: {_q(solve_after)}")
    print(f"certificate alone [s]: {_q(cert_s)}")

    def fig(name: str, scale: float = 1.0) -> list[float]:
        return [scale * float(getattr(c, name).value) for c in certs]

    if certs:
        print("over the certified gaits:")
        print(f"  impact friction use / mu: {_q(fig('impact_friction_use', 1 / mu))}")
        print(f"  1 ms early impact use / mu: {_q(fig('impact_friction_use_early', 1 / mu))}")
        print(f"  1 ms late impact use / mu: {_q(fig('impact_friction_use_late', 1 / mu))}")
        print(f"  stance friction use / mu: {_q(fig('max_stance_friction_use', 1 / mu))}")
        print(f"  min mid-swing toe height [mm]: {_q(fig('min_swing_toe_height_m', 1e3))}")
        drift = [max(a, b, c) for a, b, c in zip(fig("drift_step_time", 100),
                 fig("drift_velocity", 100), fig("drift_step_length", 100), strict=True)]
        print(f"  30-step drift [%]: {_q(drift)}")
        print(f"  max |lambda|: {_q(fig('poincare_max_abs_eigenvalue'))}")
        pushed = sum(c.robot_sim_push_steps.passed for c in certs)
        jittered = sum(c.robot_sim_jitter_steps.passed for c in certs)
        print(f"  push survived {pushed}/{len(certs)}, jitter survived {jittered}/{len(certs)}")
    for x in conv:
        if not x.get("certified"):
            print(f"UNCERTIFIED {np.round(x['action'], 3)}: {x['failures']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json-out", type=Path, default=None)
    ap.add_argument("--first", type=int, default=1, help="first action of the draw (1-based)")
    ap.add_argument("--last", type=int, default=None, help="last action of the draw")
    ap.add_argument("--summarize", type=Path, nargs="+", default=None,
                    help="only summarize these --json-out files (parts of one draw)")
    args = ap.parse_args(argv)
    if args.summarize:
        rows_in: list[dict[str, Any]] = []
        for f in args.summarize:
            rows_in += json.loads(f.read_text())
        summarize(rows_in, AmberParams().friction_coefficient)
        return 0
    params, space = AmberParams(), ActionSpace.paper_default()
    bare_opts = SolverOptions(certify=False, poincare_stability=False)
    bare = GaitSolver(params, bare_opts)
    full: GaitSolver | None = None  # the certify=True solver, built only if a drift fails
    actions = draw_grid_actions(space, args.n, args.seed)
    actions = actions[args.first - 1 : args.last]  # the same draw, a part of it
    rows: list[dict[str, Any]] = []
    for i, a in enumerate(actions):
        r = bare.solve(a)
        row: dict[str, Any] = {"action": a.tolist(), "converged": r.success,
                                  "solve_s": r.wall_time_s, "T_s": r.step_time_s}
        line = f"[{args.first + i:3d}/{args.n}] {np.round(a, 3)} solve {r.wall_time_s:5.2f}s "
        if r.success:
            cert, _ = certify_gait(r, params, options=SolverOptions(),
                                   mu_design=bare.mu_design)
            resolved = False
            if not cert.certified and drift_failed(cert) and bare.fine is not None:
                if full is None:
                    full = GaitSolver(params, SolverOptions())
                rr = full.solve(a)
                resolved = True
                if rr.certificate is not None:
                    cert = rr.certificate
            row |= {"certified": cert.certified, "certificate_s": cert.wall_time_s,
                    "resolved_fine": resolved, "failures": cert.failures,
                    "certificate": cert.model_dump(mode="json")}
            line += (f"cert {cert.wall_time_s:5.2f}s {'CERTIFIED' if cert.certified else 'UNCERT'}"
                     f" impact {cert.impact_friction_use.value or float('nan'):.3f}"
                     f" early {cert.impact_friction_use_early.value or float('nan'):.3f}"
                     f" toe {1e3 * (cert.min_swing_toe_height_m.value or float('nan')):.1f}mm"
                     f" drift {100 * max(c.value or 0 for c in (cert.drift_step_time, cert.drift_velocity, cert.drift_step_length)):.2f}%"  # noqa: E501
                     f" T {r.step_time_s:.2f}s")
            if not cert.certified:
                line += f"  <- {'; '.join(cert.failures)[:300]}"
        else:
            line += f"not converged ({r.status})"
        print(line, flush=True)
        rows.append(row)
        if args.json_out is not None:
            args.json_out.write_text(json.dumps(rows, indent=1))
    summarize(rows, params.friction_coefficient)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
