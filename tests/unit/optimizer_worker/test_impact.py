"""The numeric impact map against Pinocchio's impulseDynamics and against conservation laws."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.optimizer_worker.impact import (
    impact_map,
    relabel,
    toe_jacobian,
    toe_position,
)
from shared.robot_model import LEFT_TOE, NQ, NV, RIGHT_TOE, AmberParams, build_pinocchio_model

N_STATES = 100


@pytest.fixture(scope="module")
def model() -> pin.Model:
    return build_pinocchio_model(AmberParams())


def _random_states(seed: int, n: int = N_STATES) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = np.concatenate(
            [rng.uniform(-0.5, 0.5, 1), rng.uniform(1.0, 1.4, 1), rng.uniform(-0.5, 0.5, 5)]
        )
        q[[4, 6]] = rng.uniform(0.01, 1.4, 2)  # knees bent forward, as on the robot
        out.append((q, rng.normal(scale=1.5, size=NV)))
    return out


def test_matches_pinocchio_impulse_dynamics(model: pin.Model) -> None:
    data, ref = model.createData(), model.createData()
    for q, v in _random_states(0):
        res = impact_map(model, data, q, v)
        jac = toe_jacobian(model, data, q, LEFT_TOE)
        v_ref = pin.impulseDynamics(model, ref, q, v, jac, 0.0, 0.0)
        np.testing.assert_allclose(res.v_plus, v_ref, atol=1e-10)
        np.testing.assert_allclose(res.impulse_ns, ref.impulse_c, atol=1e-9)


def test_swing_toe_sticks_and_energy_is_lost(model: pin.Model) -> None:
    data = model.createData()
    for q, v in _random_states(1):
        res = impact_map(model, data, q, v)
        jac = toe_jacobian(model, data, q, LEFT_TOE)
        np.testing.assert_allclose(jac @ res.v_plus, 0.0, atol=1e-12)
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        assert res.v_plus @ mass @ res.v_plus <= v @ mass @ v + 1e-9
        np.testing.assert_allclose(
            res.released_toe_velocity_mps,
            toe_jacobian(model, data, q, RIGHT_TOE) @ res.v_plus,
            atol=1e-12,
        )


def test_momentum_change_equals_the_impulse(model: pin.Model) -> None:
    """Linear momentum jumps by dF; angular momentum about the impact point is conserved."""
    data = model.createData()
    for q, v in _random_states(2, 30):
        res = impact_map(model, data, q, v)
        toe = toe_position(model, data, q, LEFT_TOE)

        def momentum(vel: np.ndarray, q: np.ndarray = q, toe: np.ndarray = toe) -> np.ndarray:
            # spatial momentum of the whole robot about the world origin, then about the toe
            pin.computeCentroidalMomentum(model, data, q, vel)
            h = data.hg  # about the COM, world-aligned
            com = data.com[0]
            lin = np.asarray(h.linear)
            ang_y = h.angular[1] + (com[2] - toe[1]) * lin[0] - (com[0] - toe[0]) * lin[2]
            return np.array([lin[0], lin[2], ang_y])

        jump = momentum(res.v_plus) - momentum(v)
        np.testing.assert_allclose(jump[:2], res.impulse_ns, atol=1e-9)
        assert abs(jump[2]) < 1e-9


def test_relabel_puts_the_new_stance_toe_at_x_zero(model: pin.Model) -> None:
    data = model.createData()
    for q, v in _random_states(3, 20):
        res = impact_map(model, data, q, v)
        x = res.x_plus
        old_swing = toe_position(model, data, q, LEFT_TOE)
        new_stance = toe_position(model, data, x[:NQ], RIGHT_TOE)
        assert new_stance[0] == pytest.approx(0.0, abs=1e-12)
        assert new_stance[1] == pytest.approx(old_swing[1], abs=1e-12)
        # the new stance toe is at rest; velocities are only permuted
        jac = toe_jacobian(model, data, x[:NQ], RIGHT_TOE)
        np.testing.assert_allclose(jac @ x[NQ:], 0.0, atol=1e-12)
        np.testing.assert_allclose(x[NQ:][[3, 4, 5, 6]], res.v_plus[[5, 6, 3, 4]], atol=0)
        # relabelling twice returns the legs and shifts by the step length
        back = relabel(x[:NQ], x[NQ:], model, data)
        np.testing.assert_allclose(back[2:NQ], q[2:], atol=1e-15)


def test_impact_at_a_walking_touchdown_lifts_the_old_stance_toe(model: pin.Model) -> None:
    """A typical AMBER touchdown (from a simulated released gait): valid single-contact impact."""
    data = model.createData()
    x_minus = np.array(
        [0.21641, 1.33516, 0.13315, -0.54034, 0.37917, -0.1868, 0.43095,
         0.66949, -0.30926, -0.05716, 1.82359, -2.03292, -0.14282, 1.99537],
    )  # fmt: skip
    res = impact_map(model, data, x_minus[:NQ], x_minus[NQ:])
    assert res.impulse_ns[1] > 0
    assert abs(res.impulse_ns[0]) < 0.6 * res.impulse_ns[1]
    assert res.released_toe_velocity_mps[1] > 0
