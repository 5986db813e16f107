"""The embedded demo end to end (:func:`services.local.demo.run_demo`: redis-server, a Celery
worker with two pool processes, bridge, simulated robot, experiment service, simulated operator)
and its machine-readable summary (``gaitpref demo --summary-json``).

Two iterations on cheap gaits (10 nodes, no certificate, run under a test operator's override):
the figure that matters (answer -> next gait command) and the counts are in the summary, and
they are the stored record's; the demo ends with the report written (``--report``), with the
telemetry of every trial recorded by the experiment service.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.learner.report import FIGURE_FILES
from services.local.demo import default_workers, run_demo
from services.local.harness import CLI_MODULE, REPO_ROOT
from shared.schemas.gait import SolverOptions

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(300)]

CHEAP = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False, poincare_stability=False)
KEYS = {"turnaround_s", "a_star_utility", "auto_told", "aborted_trials", "presolve_hits"}


def test_the_demo_writes_its_summary(tmp_path: Path) -> None:
    path = tmp_path / "summary.json"
    report = tmp_path / "report"
    lines: list[str] = []
    result = run_demo(iterations=2, random_seed=1, trial_steps=4, operator_delay_s=0.5,
                      workers=2, solver_options=CHEAP, allow_uncertified_by="e2e-test",
                      summary_json=path, echo=lines.append, workdir=tmp_path / "run",
                      report=report)
    summary = json.loads(path.read_text())
    assert summary == json.loads(json.dumps(result.summary))
    assert summary.keys() >= KEYS
    rec = result.record
    assert rec.status == "finished" and rec.iterations_done == 2
    assert summary["workers"] == 2 and summary["presolve_next"] is True
    turns = rec.turnarounds()
    assert summary["turnaround_s"] == [t.to_first_command_s for t in turns]
    assert all(w >= 0.0 for w in summary["turnaround_s"])
    assert len(summary["a_star_utility"]) == 2
    assert all(0.0 <= u <= 1.0 for u in summary["a_star_utility"])
    its = rec.iterations
    assert summary["auto_told"] == sum(1 for it in its if it.told and it.told.automatic)
    assert summary["presolve_hits"] == sum(t.presolved for it in its for t in it.trials)
    assert isinstance(summary["aborted_trials"], int) and summary["aborted_trials"] >= 0
    if turns:  # iteration 0 was answered: its answer's wait is printed
        assert any(line.startswith("answer -> next gait command: median") for line in lines)
        assert its[0].preference_received_at_unix_s is not None
        assert its[1].first_command_at_unix_s is not None
    else:
        assert its[0].told is not None and its[0].told.automatic
    # the report, from the stored record and the telemetry the service recorded
    ran = [t for it in its for t in it.trials if t.summary is not None]
    assert ran and set(result.telemetry) == {t.trial_id for t in ran}
    for t in ran:
        assert t.summary is not None
        rec = result.telemetry[t.trial_id or ""]
        assert rec.n <= t.summary.duration_s * 100 + 2 and rec.n >= 10
    assert result.report_index == report / "index.html"
    assert sorted(p.name for p in report.iterdir()) == sorted([*FIGURE_FILES, "index.html"])
    assert all(0 < (report / f).stat().st_size <= 150_000 for f in FIGURE_FILES)
    assert any(line.startswith(f"report written to {report / 'index.html'}") for line in lines)


def test_the_demo_command_takes_workers_and_summary_json() -> None:
    env = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1"}  # rich: no clipped option names
    out = subprocess.run([sys.executable, "-m", CLI_MODULE, "demo", "--help"], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    for flag in ("--workers", "--summary-json", "--no-presolve-next", "--report"):
        assert flag in out.stdout
    assert default_workers(2) == 2 and default_workers(1) == 1 and default_workers(16) == 2
