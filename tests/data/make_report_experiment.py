"""Regenerate ``report_experiment.json.gz``: a real embedded-demo run recorded for the report's
unit tests (``tests/unit/learner/test_report.py``).

``OMP_NUM_THREADS=1 .venv/bin/python tests/data/make_report_experiment.py`` runs
:func:`services.local.demo.run_demo` (5 iterations, seed 2, 6-step trials, cheap uncertified
solves under a test override, ~20 s) and stores the stored record and every trial's recorded
telemetry, as the experiment store holds them: ``{"record": <ExperimentRecord JSON>,
"telemetry": {<trial id>: [<base64 chunk>, ...]}}`` (chunks of
:func:`services.learner.telemetry_recorder.encode_recorded`).
"""

from __future__ import annotations

import base64
import gzip
import json
import tempfile
from pathlib import Path

from services.learner.telemetry_recorder import encode_recorded
from services.local.demo import run_demo
from shared.schemas.gait import SolverOptions

OUT = Path(__file__).with_name("report_experiment.json.gz")
CHEAP = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False, poincare_stability=False)


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="gp-fixture") as tmp:
        res = run_demo(iterations=5, random_seed=2, trial_steps=6, operator_delay_s=0.2,
                       workers=2, solver_options=CHEAP, allow_uncertified_by="fixture",
                       workdir=Path(tmp), write_report=False)
    doc = {"record": json.loads(res.record.model_dump_json()),
           "telemetry": {tid: [base64.b64encode(encode_recorded(rec)).decode()]
                         for tid, rec in sorted(res.telemetry.items())}}
    OUT.write_bytes(gzip.compress(json.dumps(doc).encode(), 9))
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes, {len(res.telemetry)} trials)")


if __name__ == "__main__":
    main()
