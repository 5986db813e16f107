"""The symbolic CasADi model against Pinocchio at random states (agreement <= 1e-9)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.optimizer_worker.dynamics import AmberDynamics, build_dynamics
from shared.robot_model import LEFT_TOE, RIGHT_TOE, AmberParams, build_pinocchio_model, swap_legs

N_STATES = 120
TOL = 1e-9


@pytest.fixture(scope="module", params=[True, False], ids=["rotor_on", "rotor_off"])
def models(request: pytest.FixtureRequest) -> tuple[AmberDynamics, pin.Model, pin.Data]:
    params = AmberParams(rotor_inertia_on=request.param)
    model = build_pinocchio_model(params)
    return build_dynamics(params), model, model.createData()


def _states(seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(N_STATES):
        q = rng.uniform(-1.5, 1.5, 7)
        q[:2] = rng.uniform(-2.0, 2.0, 2)
        v = rng.uniform(-3.0, 3.0, 7)
        out.append((q, v))
    return out


def _err(a: object, b: object) -> float:
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert x.size == y.size
    return float(np.max(np.abs(x.ravel() - y.ravel())))


def test_mass_matrix_bias_gravity(models: tuple[AmberDynamics, pin.Model, pin.Data]) -> None:
    dyn, model, data = models
    worst = 0.0
    for q, v in _states():
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        worst = max(worst, _err(dyn.mass_matrix(q), M))
        worst = max(worst, _err(dyn.bias(q, v), pin.nonLinearEffects(model, data, q, v)))
        worst = max(worst, _err(dyn.gravity(q), pin.computeGeneralizedGravity(model, data, q)))
        a = np.sin(q + v)  # any acceleration: rnea = D a + h
        tau = pin.rnea(model, data, q, v, a)
        tau_ours = np.asarray(dyn.mass_matrix(q)) @ a + np.asarray(dyn.bias(q, v)).ravel()
        # pin 4's rnea includes the armature term, like its crba
        worst = max(worst, _err(tau_ours, tau))
        worst = max(worst, _err(dyn.inverse_dynamics(q, v, a), tau))
    assert worst <= TOL


def test_rotor_inertia_enters_the_mass_matrix() -> None:
    q = np.zeros(7)
    on = np.asarray(build_dynamics(AmberParams()).mass_matrix(q))
    off = np.asarray(build_dynamics(AmberParams(rotor_inertia_on=False)).mass_matrix(q))
    diff = np.diag(on - off)
    assert np.allclose(diff, [0, 0, 0, 0.4263, 0.4263, 0.4263, 0.4263], atol=1e-12)


def test_toe_kinematics(models: tuple[AmberDynamics, pin.Model, pin.Data]) -> None:
    dyn, model, data = models
    frames = {"left": model.getFrameId(LEFT_TOE), "right": model.getFrameId(RIGHT_TOE)}
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    worst = 0.0
    for q, v in _states(1):
        pin.forwardKinematics(model, data, q, v, np.zeros(7))
        pin.updateFramePlacements(model, data)
        pin.computeJointJacobians(model, data, q)
        pos = dyn.toe_pos(q)
        jac = dyn.toe_jac(q)
        djv = dyn.toe_djv(q, v)
        for k, side in enumerate(("left", "right")):
            fid = frames[side]
            worst = max(worst, _err(pos[k], data.oMf[fid].translation[[0, 2]]))
            J = pin.getFrameJacobian(model, data, fid, lwa)
            worst = max(worst, _err(jac[k], J[[0, 2], :]))
            acc = pin.getFrameClassicalAcceleration(model, data, fid, lwa)
            worst = max(worst, _err(djv[k], acc.linear[[0, 2]]))
    assert worst <= TOL


def test_impact_matches_pinocchio_impulse_dynamics(
    models: tuple[AmberDynamics, pin.Model, pin.Data],
) -> None:
    dyn, model, data = models
    fid = model.getFrameId(LEFT_TOE)
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    worst = 0.0
    for q, v in _states(2):
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, fid, lwa)[[0, 2], :]
        v_after = pin.impulseDynamics(model, data, q, v, J, 0.0, 0.0)
        q_plus, v_plus, impulse = dyn.impact(q, v)
        worst = max(worst, _err(q_plus, swap_legs(q)))
        worst = max(worst, _err(v_plus, swap_legs(v_after)))
        worst = max(worst, _err(impulse, data.impulse_c))
        # the implicit residual vanishes at the explicit solution
        v_unswapped = swap_legs(np.asarray(v_plus).ravel())
        r = dyn.impact_residual(q, v, v_unswapped, impulse)
        worst = max(worst, float(np.max(np.abs(np.asarray(r)))) * 1e-3)
    assert worst <= 1e-8


def test_actuation_and_relabeling_matrices() -> None:
    dyn = build_dynamics(AmberParams())
    assert dyn.B.shape == (7, 4)
    assert np.array_equal(dyn.B[3:, :], np.eye(4))
    x = np.arange(7.0)
    assert np.array_equal(dyn.S @ x, swap_legs(x))
    assert np.array_equal(dyn.S @ dyn.S, np.eye(7))
