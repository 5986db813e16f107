"""The Pinocchio model of AMBER-3M against hand-written planar kinematics and the released gaits."""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin
import pytest

from shared import released_gaits
from shared.robot_model import (
    ACTUATED,
    JOINT_NAMES,
    LEFT_TOE,
    NQ,
    NV,
    NX,
    RIGHT_TOE,
    AmberParams,
    build_pinocchio_model,
    swap_legs,
)


def _released(name: str) -> list[dict[str, Any]]:
    return released_gaits.entries(name, converged_only=True)


def _toe(model: pin.Model, data: pin.Data, q: np.ndarray, frame: str) -> np.ndarray:
    pin.framesForwardKinematics(model, data, q)
    return np.asarray(data.oMf[model.getFrameId(frame)].translation)


def _hand_toe(p: AmberParams, q: np.ndarray, side: str) -> np.ndarray:
    """Planar kinematics by hand: a +y rotation swings a hanging link toward -x."""
    hip, knee = (q[3], q[4]) if side == "left" else (q[5], q[6])
    pitch = q[2]
    x = q[0] - p.torso_length_m * np.sin(pitch)
    z = q[1] - p.torso_length_m * np.cos(pitch)
    x -= p.thigh_length_m * np.sin(pitch + hip)
    z -= p.thigh_length_m * np.cos(pitch + hip)
    x -= p.shin_length_m * np.sin(pitch + hip + knee)
    z -= p.shin_length_m * np.cos(pitch + hip + knee)
    return np.array([x, 0.0, z])


@pytest.fixture(scope="module")
def params() -> AmberParams:
    return AmberParams()


@pytest.fixture(scope="module")
def model(params: AmberParams) -> pin.Model:
    return build_pinocchio_model(params)


def test_dimensions_and_joint_order(model: pin.Model) -> None:
    assert (model.nq, model.nv) == (NQ, NV) == (7, 7)
    assert tuple(model.names[1:]) == JOINT_NAMES
    assert model.existFrame(LEFT_TOE) and model.existFrame(RIGHT_TOE)


def test_total_mass(model: pin.Model, params: AmberParams) -> None:
    assert pin.computeTotalMass(model) == pytest.approx(21.55652, abs=1e-9)
    assert params.total_mass_kg == pytest.approx(21.55652, abs=1e-9)


def test_toe_kinematics_match_hand_written_planar_chain(
    model: pin.Model, params: AmberParams
) -> None:
    data = model.createData()
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-1.0, 1.0, NQ)
        np.testing.assert_allclose(
            _toe(model, data, q, LEFT_TOE), _hand_toe(params, q, "left"), atol=1e-12
        )
        np.testing.assert_allclose(
            _toe(model, data, q, RIGHT_TOE), _hand_toe(params, q, "right"), atol=1e-12
        )


def test_center_of_mass_matches_hand_computation(model: pin.Model, params: AmberParams) -> None:
    p = params
    data = model.createData()
    q = np.array([0.1, 1.2, 0.2, -0.3, 0.5, 0.25, 0.1])
    pitch = q[2]

    def point(dist_torso: float, legs: list[tuple[float, float]]) -> np.ndarray:
        x, z, ang = q[0] - dist_torso * np.sin(pitch), q[1] - dist_torso * np.cos(pitch), pitch
        for length, rel in legs:
            ang += rel
            x -= length * np.sin(ang)
            z -= length * np.cos(ang)
        return np.array([x, z])

    torso = point(p.torso_length_m - p.torso_com_above_hip_m, [])
    parts = [(p.torso_mass_kg, torso)]
    for hip, knee in ((q[3], q[4]), (q[5], q[6])):
        thigh = point(p.torso_length_m, [(p.thigh_com_below_hip_m, hip)])
        shin = point(p.torso_length_m, [(p.thigh_length_m, hip), (p.shin_com_below_knee_m, knee)])
        parts += [(p.thigh_mass_kg, thigh), (p.shin_mass_kg, shin)]
    com = sum(m * c for m, c in parts) / sum(m for m, _ in parts)
    np.testing.assert_allclose(pin.centerOfMass(model, data, q)[[0, 2]], com, atol=1e-12)


def test_armature_is_in_the_mass_matrix(params: AmberParams) -> None:
    on = build_pinocchio_model(params)
    off = build_pinocchio_model(params.model_copy(update={"rotor_inertia_on": False}))
    q = np.array([0.0, 1.3, 0.1, -0.2, 0.4, -0.5, 0.35])
    diff = pin.crba(on, on.createData(), q) - pin.crba(off, off.createData(), q)
    expected = np.zeros((NV, NV))
    for j in ACTUATED:
        expected[j, j] = 0.4263
    np.testing.assert_allclose(diff, expected, atol=1e-12)
    np.testing.assert_allclose(on.armature, np.diag(expected), atol=0)
    assert not np.any(off.armature)


def test_mass_matrix_is_symmetric_positive_definite(model: pin.Model) -> None:
    data = model.createData()
    rng = np.random.default_rng(1)
    for _ in range(20):
        m = pin.crba(model, data, rng.uniform(-1, 1, NQ))
        m = np.triu(m) + np.triu(m, 1).T
        assert np.linalg.eigvalsh(m).min() > 0
        # the base translation block is the total mass
        np.testing.assert_allclose(m[:2, :2], 21.55652 * np.eye(2), atol=1e-12)


def test_a_star_x0_has_stance_toe_at_origin_and_swing_toe_on_ground(model: pin.Model) -> None:
    gait = next(g for g in _released("amber_p") if g["index"] == 19)
    q = np.asarray(gait["x0"][:NQ])
    data = model.createData()
    stance = _toe(model, data, q, RIGHT_TOE)
    swing = _toe(model, data, q, LEFT_TOE)
    # released data hold the contact to ~1e-4 (stance toe at (-1.0e-4, 1.1e-4))
    np.testing.assert_allclose(stance[[0, 2]], [0.0, 0.0], atol=1.5e-4)
    assert abs(swing[2]) < 1.5e-4
    assert swing[0] < -0.3  # the swing (trailing) toe is one step behind


@pytest.mark.parametrize("name", ["amber_p", "amber_s"])
def test_every_converged_x0_is_a_double_support_pose(model: pin.Model, name: str) -> None:
    data = model.createData()
    for gait in _released(name):
        q = np.asarray(gait["x0"][:NQ])
        stance = _toe(model, data, q, RIGHT_TOE)
        swing = _toe(model, data, q, LEFT_TOE)
        assert np.abs(stance[[0, 2]]).max() < 1e-3, gait["index"]
        assert abs(swing[2]) < 1e-3, gait["index"]


@pytest.mark.parametrize("name", ["amber_p", "amber_s"])
def test_phase_row_reproduces_released_theta_plus(params: AmberParams, name: str) -> None:
    c = params.phase_coefficients()
    for gait in _released(name):
        theta = float(c @ np.asarray(gait["x0"][:NQ]))
        assert theta == pytest.approx(gait["trajectory_params"]["PHIP0"], abs=2e-4), gait["index"]


def test_model_id_is_stable_and_sensitive(params: AmberParams) -> None:
    assert AmberParams().model_id == params.model_id
    assert AmberParams.model_validate(params.model_dump()).model_id == params.model_id
    assert params.model_id.startswith(params.name)
    changed = [
        {"torso_com_above_hip_m": 0.285},
        {"rotor_inertia_on": False},
        {"reflected_rotor_inertia_kgm2": 0.4},
        {"friction_coefficient": 0.7},
        {"torque_limit_nm": 80.0},
    ]
    ids = {params.model_copy(update=u).model_id for u in changed}
    assert params.model_id not in ids
    assert len(ids) == len(changed)


def test_swap_legs_is_an_involution_and_swaps() -> None:
    rng = np.random.default_rng(2)
    q = rng.normal(size=NQ)
    x = rng.normal(size=NX)
    np.testing.assert_array_equal(swap_legs(swap_legs(q)), q)
    np.testing.assert_array_equal(swap_legs(swap_legs(x)), x)
    s = swap_legs(x)
    np.testing.assert_array_equal(s[[3, 4, 5, 6]], x[[5, 6, 3, 4]])
    np.testing.assert_array_equal(s[[10, 11, 12, 13]], x[[12, 13, 10, 11]])
    np.testing.assert_array_equal(s[[0, 1, 2, 7, 8, 9]], x[[0, 1, 2, 7, 8, 9]])
    batch = rng.normal(size=(3, NX))
    np.testing.assert_array_equal(swap_legs(swap_legs(batch)), batch)
    with pytest.raises(ValueError, match="length"):
        swap_legs(np.zeros(5))


def test_limits_and_gravity(model: pin.Model, params: AmberParams) -> None:
    np.testing.assert_allclose(model.gravity.linear, [0, 0, -9.81])
    np.testing.assert_allclose(model.lowerPositionLimit[3:], [-1.0, 0.01, -1.0, 0.01])
    np.testing.assert_allclose(model.upperPositionLimit[3:], [0.5, 1.5, 0.5, 1.5])
    np.testing.assert_allclose(model.effortLimit[list(ACTUATED)], params.torque_limit_nm)
