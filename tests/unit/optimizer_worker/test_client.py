"""The optimizer's client API stays light: importing it builds no worker and loads no solver;
its outcomes tell a time-out from a genuine failure (issue 12)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

from services.learner.experiment_adapters import CeleryBatch
from services.optimizer_worker.client import GaitOutcome
from shared.schemas.gait import (
    TIMED_OUT_ERROR_PREFIX,
    EssentialValues,
    GaitResult,
    solve_timed_out,
)

#: Modules a client of the workers must never load (the NLP, the task module, worker signals).
WORKER_ONLY = (
    "services.optimizer_worker.tasks",
    "services.optimizer_worker.celery_app",
    "services.optimizer_worker.solver",
    "services.optimizer_worker.collocation",
    "services.optimizer_worker.dynamics",
    "casadi",
)


def _loaded_after(module: str) -> list[str]:
    code = (
        f"import sys, {module}; "
        f"print(' '.join(m for m in {WORKER_ONLY!r} if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    return out.stdout.split()


def test_the_client_api_loads_no_worker_module() -> None:
    assert _loaded_after("services.optimizer_worker.client") == []


def test_the_learner_adapter_loads_no_worker_module() -> None:
    assert _loaded_after("services.learner.experiment_adapters") == []


def test_the_check_itself_sees_a_worker_module() -> None:
    loaded = _loaded_after("services.optimizer_worker.celery_app")
    assert "services.optimizer_worker.tasks" in loaded


def _result(*, success: bool, status: str, timed_out: bool) -> GaitResult:
    return GaitResult(
        alpha=[[0.0] * 6 for _ in range(4)], step_time_s=0.5, theta_plus=0.1, theta_minus=-0.1,
        x0=[0.0] * 14, model_id="m", options_hash="h", action=[0.44, 0.54, 0.076, -0.6, 0.32],
        success=success, status=status, message="", iterations=3, wall_time_s=1.0,
        max_violation=0.0,
        essential=EssentialValues(velocity_mps=0.44, clearance_tau=0.54, min_clearance_m=0.076,
                                  impact_velocity_mps=-0.6, step_length_m=0.32),
        mcot=0.1, peak_torque_nm=1.0, min_normal_force_n=1.0, max_friction_ratio=0.1,
        timed_out=timed_out,
    )


ACTION = (0.44, 0.54, 0.076, -0.6, 0.32)
HARD_LIMIT = "FAILURE: TimeLimitExceeded: TimeLimitExceeded(78.0,)"


def test_an_outcome_tells_a_time_out_from_a_failure() -> None:
    late = _result(success=False, status="Maximum_CpuTime_Exceeded", timed_out=True)
    infeasible = _result(success=False, status="Infeasible_Problem_Detected", timed_out=False)
    assert GaitOutcome(0, ACTION, "t", late).timed_out
    assert not GaitOutcome(0, ACTION, "t", infeasible).timed_out
    assert GaitOutcome(0, ACTION, "t", None, error=HARD_LIMIT).timed_out
    assert not GaitOutcome(0, ACTION, "t", None, error="FAILURE: RejectedRequestError: x").timed_out


class _Handle:
    """Stands in for a BatchHandle's iteration (no broker: the adapter's mapping only)."""

    def __init__(self, outcomes: list[GaitOutcome]) -> None:
        self.outcomes = outcomes

    def as_completed(self, *, timeout_s: float) -> Iterator[GaitOutcome]:
        yield from self.outcomes


def test_the_learner_adapter_marks_a_hard_limit_as_a_time_out() -> None:
    late = _result(success=False, status="Maximum_WallTime_Exceeded", timed_out=True)
    outcomes = [
        GaitOutcome(0, ACTION, "a", None, error=HARD_LIMIT),
        GaitOutcome(1, ACTION, "b", None, error="FAILURE: RejectedRequestError: x"),
        GaitOutcome(2, ACTION, "c", late),
    ]
    batch = CeleryBatch(_Handle(outcomes), ["g0", "g1", "g2"])  # type: ignore[arg-type]
    got = list(batch.as_completed(timeout_s=1.0))
    assert [solve_timed_out(g.result, g.error) for g in got] == [True, False, True]
    assert got[0].error == TIMED_OUT_ERROR_PREFIX + HARD_LIMIT
    assert got[1].error == "FAILURE: RejectedRequestError: x"
    assert [g.gait_id for g in got] == [None, None, None]  # no success, no gait id
