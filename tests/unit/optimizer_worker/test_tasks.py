"""Validation of solve_gait payloads and the NLP a worker builds (pure: no worker, no Redis)."""

from __future__ import annotations

import pytest

from services.optimizer_worker.celery_app import make_app
from services.optimizer_worker.settings import WorkerSettings
from services.optimizer_worker.tasks import RejectedRequestError, build_solver, validate_request
from shared.action_space import ActionSpace
from shared.errors import InputError
from shared.robot_model import AmberParams
from shared.schemas.gait import GaitRequest, SolverOptions

SPACE = ActionSpace.paper_default()
GOOD = [0.45, 0.5, 0.07, -0.5, 0.3]


def test_a_valid_payload_parses() -> None:
    request = validate_request({"action": GOOD, "options": {"n_nodes": 10}}, space=SPACE)
    assert request.action == GOOD
    assert request.options.n_nodes == 10


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        ({"action": [0.4, 0.5]}, "request.action"),
        ({"action": GOOD, "options": {"n_nodes": 2}}, "request.options.n_nodes"),
        ({"action": GOOD, "bogus": 1}, "request.bogus"),
        ({}, "request.action"),
        ("not a dict", "request"),
        ({"action": [0.9, 0.5, 0.07, -0.5, 0.3]}, "request.action.velocity_mps"),
        ({"action": [0.45, 0.5, 0.07, -0.5, float("nan")]}, "request.action.step_length_m"),
    ],
)
def test_invalid_payload_names_the_field(payload: object, field: str) -> None:
    with pytest.raises(RejectedRequestError) as info:
        validate_request(payload, space=SPACE)
    assert info.value.field == field
    assert isinstance(info.value, InputError)
    assert str(info.value).startswith(f"{field}:")


def test_rejection_survives_the_json_result_backend() -> None:
    app = make_app(WorkerSettings())
    exc = RejectedRequestError("request.action", "too short", "send 5 numbers")
    stored = app.backend.prepare_exception(exc, "json")
    rebuilt = app.backend.exception_to_python(stored)
    assert isinstance(rebuilt, RejectedRequestError)
    assert rebuilt.field == "request.action"
    assert "request.action: too short" in str(rebuilt)


def test_request_schema_round_trips() -> None:
    r = GaitRequest(action=GOOD, warm_start_id="gaitpref:gait:m:o:g:1,2")
    assert validate_request(r.model_dump(mode="json"), space=SPACE) == r


def test_a_workers_nlp_counts_its_budget_in_cpu_seconds_bounded_by_the_slowdown() -> None:
    settings = WorkerSettings(
        solver_options=SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False),
        solve_time_limit_s=7.0, max_slowdown=2.5, seed_library=False,
    )
    solver = build_solver(settings, AmberParams(), settings.solver_options)
    assert solver.options.max_wall_time_s == 7.0  # the budget (CPU seconds)
    assert solver.max_slowdown == 2.5  # its wall time bounded by 17.5 s
    assert settings.solve_wall_bound_s == pytest.approx(17.5)
    assert settings.effective_task_time_limit_s > settings.solve_wall_bound_s
