"""Wire schemas of the bridge (shared/schemas/bridge.py): validation and the telemetry codec."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from services.robot_bridge.gaits import command_from_released
from shared.errors import InputError
from shared.schemas.bridge import (
    FRAME_SIZE,
    JSON_SCHEMAS,
    GaitCommand,
    TelemetryBatch,
    TrialControl,
    decode_telemetry,
    encode_telemetry,
)
from shared.schemas.gait import UNCERTIFIED_STATUS, EssentialValues, GaitResult


def _batch(n: int, seed: int = 0, trial_id: str = "trial-1", seq0: int = 7) -> TelemetryBatch:
    rng = np.random.default_rng(seed)
    return TelemetryBatch(
        trial_id=trial_id,
        seq0=seq0,
        t_s=np.arange(n) * 1e-3,
        q=rng.normal(size=(n, 7)),
        v=rng.normal(size=(n, 7)),
        u_nm=rng.normal(size=(n, 4)).astype(np.float32),
        tau=rng.random(n).astype(np.float32),
        belt_mps=np.zeros(n, dtype=np.float32),
        push_n=rng.normal(size=n).astype(np.float32),
        stance=rng.integers(0, 2, n).astype(np.uint8),
        events=rng.integers(0, 8, n).astype(np.uint8),
    )


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 300), seed=st.integers(0, 10_000), tid=st.text(min_size=1, max_size=40))
def test_telemetry_round_trip_is_exact(n: int, seed: int, tid: str) -> None:
    batch = _batch(n, seed, tid)
    blob = encode_telemetry(batch)
    assert len(blob) == 22 + len(tid.encode()) + n * FRAME_SIZE
    back = decode_telemetry(blob)
    assert back.trial_id == tid and back.seq0 == batch.seq0 and back.n == n
    for name in ("t_s", "q", "v", "u_nm", "tau", "belt_mps", "push_n", "stance", "events"):
        np.testing.assert_array_equal(getattr(back, name), getattr(batch, name))


def test_telemetry_layout_is_little_endian_as_documented() -> None:
    batch = _batch(2)
    blob = encode_telemetry(batch)
    assert blob[:4] == b"GPTM"
    off = 22 + len(b"trial-1")
    t = np.frombuffer(blob, dtype="<f8", count=2, offset=off)
    np.testing.assert_array_equal(t, batch.t_s)
    q0 = np.frombuffer(blob, dtype="<f8", count=7, offset=off + 16)
    np.testing.assert_array_equal(q0, batch.q[0])


@pytest.mark.parametrize(
    "mutate",
    [
        lambda b: b[:10],  # shorter than the header
        lambda b: b"XXXX" + b[4:],  # wrong magic
        lambda b: b[:4] + (9).to_bytes(2, "little") + b[6:],  # unknown version
        lambda b: b[:-1],  # truncated frame
        lambda b: b + b"\x00",  # trailing byte
        lambda b: b"{\"schema_name\": \"x\"}",  # JSON on the binary key
    ],
)
def test_malformed_telemetry_is_rejected_with_a_reason(mutate: Any) -> None:
    blob = encode_telemetry(_batch(5))
    with pytest.raises(InputError) as err:
        decode_telemetry(mutate(blob))
    assert "telemetry" in str(err.value) and "Fix:" in str(err.value)


def test_gait_command_validation(released_a_star: dict[str, Any]) -> None:
    cmd = command_from_released(released_a_star, trial_id="t1")
    assert cmd.schema_name == "gaitpref.gait_command" and cmd.schema_version == 1
    data = json.loads(cmd.model_dump_json())
    GaitCommand.model_validate(data)  # round-trips
    bad_alpha = {**data, "alpha": [row[:5] for row in data["alpha"]]}
    with pytest.raises(ValidationError, match="6 Bezier"):
        GaitCommand.model_validate(bad_alpha)
    with pytest.raises(ValidationError, match="must end"):
        GaitCommand.model_validate({**data, "n_steps": None, "duration_s": None})
    with pytest.raises(ValidationError, match="phase range"):
        GaitCommand.model_validate({**data, "theta_minus": data["theta_plus"]})
    with pytest.raises(ValidationError):
        GaitCommand.model_validate({**data, "x0": data["x0"][:13]})
    with pytest.raises(ValidationError):
        GaitCommand.model_validate({**data, "trial_id": "has space"})
    with pytest.raises(ValidationError):
        GaitCommand.model_validate({**data, "schema_name": "gaitpref.trial_control"})
    with pytest.raises(ValidationError):
        GaitCommand.model_validate({**data, "surprise": 1})


def _result(success: bool, released: dict[str, Any]) -> GaitResult:
    cmd = command_from_released(released, trial_id="x")
    return GaitResult(
        model_id=cmd.model_id, options_hash="h", action=released["action"], success=success,
        status="Solve_Succeeded" if success else "Maximum_Iterations_Exceeded", message="",
        iterations=10, wall_time_s=1.0, max_violation=1e-8, alpha=cmd.alpha,
        step_time_s=cmd.step_time_s, theta_plus=cmd.theta_plus, theta_minus=cmd.theta_minus,
        x0=cmd.x0,
        essential=EssentialValues(
            velocity_mps=0.44, clearance_tau=0.54, min_clearance_m=0.076,
            impact_velocity_mps=-0.6, step_length_m=0.32,
        ),
        mcot=0.1, peak_torque_nm=50.0, min_normal_force_n=100.0, max_friction_ratio=0.3,
    )


def test_gait_command_from_gait_result(released_a_star: dict[str, Any]) -> None:
    res = _result(True, released_a_star)
    cmd = GaitCommand.from_gait_result(res, trial_id="from-result", n_steps=5, gait_id="g1")
    assert cmd.alpha == res.alpha and cmd.x0 == res.x0 and cmd.model_id == res.model_id
    assert cmd.theta_plus == res.theta_plus and cmd.step_time_s == res.step_time_s
    assert cmd.action == res.action and cmd.n_steps == 5 and cmd.gait_id == "g1"
    with pytest.raises(InputError, match=r"result\.success"):
        GaitCommand.from_gait_result(_result(False, released_a_star), trial_id="f", n_steps=5)


def test_every_json_schema_is_named_and_versioned() -> None:
    names = set()
    for model in JSON_SCHEMAS:
        schema = model.model_json_schema()
        props = schema["properties"]
        assert props["schema_version"]["const"] == 1
        names.add(props["schema_name"]["const"])
    assert len(names) == len(JSON_SCHEMAS)
    with pytest.raises(ValidationError):
        TrialControl.model_validate({"command": "jump"})


def test_payload_excerpt_is_the_repr_of_the_first_bytes_and_fits_every_error_schema() -> None:
    from shared.schemas.bridge import ErrorReport, payload_excerpt
    from shared.schemas.experiment import ExperimentError

    huge = b"\xff" * 100_000
    excerpt = payload_excerpt(huge)
    assert excerpt == repr(b"\xff" * 200)
    ErrorReport(robot_id="r", source="bridge", key_expr="k", reason="x",
                payload_excerpt=excerpt, t_unix_s=0.0)
    ExperimentError(experiment_id="e", key_expr="k", field="f", problem="p", fix="x",
                    payload_excerpt=excerpt, t_unix_s=0.0)
    with pytest.raises(ValidationError, match="payload_excerpt"):
        ErrorReport(robot_id="r", source="bridge", key_expr="k", reason="x",
                    payload_excerpt="x" * 1025, t_unix_s=0.0)


def test_an_uncertified_gait_runs_only_on_an_explicit_override(
    released_a_star: dict[str, Any],
) -> None:
    uncertified = _result(False, released_a_star).model_copy(
        update={"status": UNCERTIFIED_STATUS, "message": "failed checks: drift_velocity"}
    )
    with pytest.raises(InputError, match=r"result\.success"):
        GaitCommand.from_gait_result(uncertified, trial_id="u", n_steps=5)
    cmd = GaitCommand.from_gait_result(uncertified, trial_id="u", n_steps=5,
                                       allow_uncertified=True)
    assert cmd.alpha == uncertified.alpha
    # the override is for a converged gait that failed its certificate, not for a failed solve
    with pytest.raises(InputError, match=r"result\.success"):
        GaitCommand.from_gait_result(_result(False, released_a_star), trial_id="f", n_steps=5,
                                     allow_uncertified=True)
