"""Physical envelope of the bridge schemas (shared/schemas/bridge.py): absurd payloads that the
schemas used to accept are refused with the field named; real gaits still pass."""

from __future__ import annotations

import json
from typing import Any

import pytest
from pydantic import BaseModel, ValidationError

from services.robot_bridge.gaits import command_from_released
from shared import released_gaits
from shared.schemas.bridge import (
    MAX_REASON_CHARS,
    BridgeHeartbeat,
    ErrorReport,
    GaitCommand,
    RobotStatus,
    TrialControl,
    asks_for_estop,
    clip_reason,
)
from shared.schemas.experiment import Preference


def _command_json(released: dict[str, Any]) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(
        command_from_released(released, trial_id="t1", n_steps=10).model_dump_json()
    )
    return doc


def _set(doc: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    """``doc`` with ``path`` (dotted; list indices as numbers) set to ``value``."""
    out: Any = json.loads(json.dumps(doc))
    node = out
    *parents, last = path.split(".")
    for part in parents:
        node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return dict(out)


# Each case: (dotted path to change, value, the field pydantic must name). Values are written as
# JSON text below, so 1e400 is what a JSON sender's infinity parses to.
ABSURD_GAITS: list[tuple[str, Any, str]] = [
    ("alpha.0.2", 1e300, "alpha"),
    ("alpha.3.0", -1e300, "alpha"),
    ("alpha.1.1", float("nan"), "alpha"),
    ("alpha.1.4", 3.0, "alpha"),  # a knee bent past its 1.5 rad limit
    ("theta_plus", float("nan"), "theta_plus"),
    ("theta_minus", float("inf"), "theta_minus"),
    ("x0.4", float("nan"), "x0"),
    ("x0.4", 3.0, "x0"),  # left knee outside [0.01, 1.5] rad
    ("x0.10", 1e6, "x0"),  # left hip velocity
    ("gains.kp_nm_per_rad", 1e12, "gains.kp_nm_per_rad"),
    ("gains.kd_nms_per_rad", 1e12, "gains.kd_nms_per_rad"),
    ("gains.epsilon", float("inf"), "gains.epsilon"),
    ("n_steps", 100000, "n_steps"),
    ("duration_s", 3600.0, "duration_s"),
    ("perturbations", [{"kind": "push", "start_s": 1.0, "force_n": 1e12}],
     "perturbations.0.force_n"),
    ("perturbations", [{"kind": "push", "start_s": 1.0, "force_n": 50, "duration_s": 1e9}],
     "perturbations.0.duration_s"),
    ("perturbations", [{"kind": "treadmill", "start_s": 0.0, "speed_mps": float("inf")}],
     "perturbations.0.speed_mps"),
    ("perturbations", [{"kind": "treadmill", "start_s": float("inf"), "speed_mps": 0.5}],
     "perturbations.0.start_s"),
]


def _json_text(doc: dict[str, Any]) -> str:
    """JSON as a lenient sender writes it: non-finite floats as 1e400 / NaN."""
    return json.dumps(doc).replace("-Infinity", "-1e400").replace("Infinity", "1e400")


def _loc(exc: ValidationError) -> set[str]:
    return {".".join(str(p) for p in e["loc"]) for e in exc.errors()}


@pytest.mark.parametrize(("path", "value", "field"), ABSURD_GAITS,
                         ids=[f"{p}={v}" for p, v, _ in ABSURD_GAITS])
def test_absurd_gait_commands_are_refused_naming_the_field(
    released_a_star: dict[str, Any], path: str, value: Any, field: str,
) -> None:
    doc = _set(_command_json(released_a_star), path, value)
    if path == "duration_s":
        doc["n_steps"] = None
    with pytest.raises(ValidationError) as info:
        GaitCommand.model_validate_json(_json_text(doc))
    assert field in _loc(info.value), info.value


def test_equal_theta_is_refused_with_the_fix(released_a_star: dict[str, Any]) -> None:
    doc = _command_json(released_a_star)
    doc["theta_minus"] = doc["theta_plus"]
    with pytest.raises(ValidationError, match="theta_minus must differ from theta_plus"):
        GaitCommand.model_validate_json(json.dumps(doc))


def test_an_out_of_range_alpha_error_names_the_joint_and_the_fix(
    released_a_star: dict[str, Any],
) -> None:
    doc = _set(_command_json(released_a_star), "alpha.1.0", 2.0)  # b(0) = alpha_0
    with pytest.raises(ValidationError) as info:
        GaitCommand.model_validate_json(json.dumps(doc))
    msg = str(info.value)
    assert "left_knee" in msg and "joint limits" in msg and "send a gait solved" in msg


def test_the_envelope_edges_are_accepted(released_a_star: dict[str, Any]) -> None:
    doc = _command_json(released_a_star)
    doc.update(n_steps=2000, duration_s=600.0, perturbations=[
        {"kind": "push", "start_s": 599.0, "force_n": -200.0, "duration_s": 1.0},
        {"kind": "treadmill", "start_s": 0.0, "speed_mps": 2.0},
    ])
    doc["gains"].update(kp_nm_per_rad=10000.0, kd_nms_per_rad=1000.0, epsilon=200.0)
    GaitCommand.model_validate_json(json.dumps(doc))


@pytest.mark.parametrize("name", ["amber_p", "amber_s"])
def test_every_converged_released_gait_passes(name: str) -> None:
    for entry in released_gaits.entries(name, converged_only=True):
        command_from_released(entry, trial_id=f"{name}-{entry['index']}", n_steps=10)


@pytest.mark.parametrize("name", ["amber_p", "amber_s"])
def test_only_unconverged_released_solves_are_out_of_the_envelope(name: str) -> None:
    refused = []
    for entry in released_gaits.entries(name):
        try:
            command_from_released(entry, trial_id="x", n_steps=10)
        except ValidationError:
            refused.append(entry)
    assert refused, "the released data hold unconverged solves with alpha near 10 rad"
    assert not any(released_gaits.converged(e) for e in refused)


TEN_MB = "x" * (10 * 1024 * 1024)


@pytest.mark.parametrize(
    ("model", "doc"),
    [
        (TrialControl, {"command": "estop", "reason": TEN_MB}),
        (TrialControl, {"command": "stop", "trial_id": "t1", "reason": "y" * 501}),
        (RobotStatus, {"robot_id": "r", "model_id": "m", "state": "stopped", "reason": TEN_MB}),
        (ErrorReport, {"robot_id": "r", "source": "robot", "key_expr": "k", "reason": TEN_MB,
                       "t_unix_s": 0.0}),
        (Preference, {"experiment_id": "e", "iteration": 0, "no_preference": True,
                      "reason": "z" * 2000}),
    ],
    ids=["estop-10MB", "stop-501", "status-10MB", "error-10MB", "preference-2000"],
)
def test_reasons_longer_than_500_characters_are_refused(
    model: type[BaseModel], doc: dict[str, Any],
) -> None:
    with pytest.raises(ValidationError) as info:
        model.model_validate_json(json.dumps(doc))
    assert "reason" in _loc(info.value)
    assert f"at most {MAX_REASON_CHARS} characters" in str(info.value)


def test_a_500_character_reason_is_accepted() -> None:
    assert len(TrialControl(command="estop", reason="r" * 500).reason) == 500


def test_clip_reason_keeps_short_text_and_marks_a_cut() -> None:
    assert clip_reason("short") == "short"
    clipped = clip_reason("a" * 10_000)
    assert len(clipped) == MAX_REASON_CHARS and clipped.endswith("\u2026")
    TrialControl(command="estop", reason=clipped)


def test_an_invalid_estop_is_still_recognised_as_an_estop() -> None:
    assert asks_for_estop(json.dumps({"command": "estop", "reason": TEN_MB}).encode())
    assert not asks_for_estop(json.dumps({"command": "stop", "reason": TEN_MB}).encode())
    assert not asks_for_estop(b"\xff\xfe")
    assert not asks_for_estop(b'["estop"]')


def test_heartbeat_schema() -> None:
    beat = BridgeHeartbeat(robot_id="r", trial_id="t1", seq=0, period_s=0.1, sent_at_unix_s=1.0)
    assert BridgeHeartbeat.model_validate_json(beat.model_dump_json()) == beat
    with pytest.raises(ValidationError):
        BridgeHeartbeat(robot_id="r", trial_id="t 1", seq=0, period_s=0.1, sent_at_unix_s=1.0)
