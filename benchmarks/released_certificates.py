"""The gait certificate of the paper's released gaits (ICRA 2021, AMBER-P and AMBER-S).

Information about the paper's gaits, not a pass/fail of ours: each converged released gait
(:func:`shared.released_gaits.entries`) is wrapped as a GaitResult
(:func:`services.optimizer_worker.verify.result_from_released`) and certified with the default
:class:`shared.schemas.gait.SolverOptions` (design friction 0.8 mu, normal force 10 N, the
clearance profile of the gait's own clearance target) exactly as an optimizer gait is. Their
friction figures come from the simulated walk (the data carry no trajectory).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/released_certificates.py [--quick] [--json F]

Prints a Markdown table (the README's) and a summary.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from services.optimizer_worker import verify
from services.optimizer_worker.certify import certify_gait
from shared import released_gaits
from shared.robot_model import AmberParams
from shared.schemas.gait import GaitCertificate, SolverOptions


def _f(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def row(name: str, index: int, cert: GaitCertificate) -> str:
    drift = max((c.value for c in (cert.drift_step_time, cert.drift_velocity,
                                   cert.drift_step_length) if c.value is not None), default=None)
    failed = ", ".join(n for n, c in cert.checks().items() if not c.passed) or "-"
    toe = cert.min_swing_toe_height_m.value
    steps = "/".join(
        str(int(c.value or 0))
        for c in (cert.robot_sim_nominal_steps, cert.robot_sim_push_steps,
                  cert.robot_sim_jitter_steps)
    )
    return (
        f"| {name}:{index} | {_f(100 * drift if drift is not None else None, 2)} | "
        f"{_f(cert.poincare_max_abs_eigenvalue.value)} | "
        f"{_f(1e3 * toe if toe is not None else None, 1)} | "
        f"{_f(cert.max_stance_friction_use.value)} | {_f(cert.impact_friction_use.value)} | "
        f"{_f(cert.impact_friction_use_early.value)} | "
        f"{_f(cert.min_normal_force_n.value, 0)} | "
        f"{steps} | "
        f"{'yes' if cert.certified else 'no'} | {failed} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a* of each experiment only")
    ap.add_argument("--json", help="write every certificate to this file")
    args = ap.parse_args()
    params, options = AmberParams(), SolverOptions()
    print("| gait | drift 30 steps [%] | max abs(lambda) | min toe height [mm] | stance mu use | "
          "impact mu use | impact 1 ms early | min f_z [N] | 1 kHz steps nominal/push/jitter | "
          "certified | failed checks |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    out, times = {}, []
    for name in released_gaits.EXPERIMENTS:
        for e in released_gaits.entries(name, converged_only=True):
            if args.quick and (name, e["index"]) not in {("amber_p", 19), ("amber_s", 26)}:
                continue
            t0 = time.perf_counter()
            cert, _ = certify_gait(verify.result_from_released(e, params), params,
                                   options=options)
            times.append(time.perf_counter() - t0)
            out[f"{name}:{e['index']}"] = cert.model_dump(mode="json")
            print(row(name, e["index"], cert), flush=True)
    n_ok = sum(c["certified"] for c in out.values())
    times.sort()
    print(f"\n{n_ok} of {len(out)} released gaits certified; certificate median "
          f"{times[len(times) // 2]:.1f} s, max {times[-1]:.1f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
