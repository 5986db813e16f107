"""The gait verifier: constraint re-evaluation, simulation comparison and stability.

The constraint checker is tested on a trajectory *sampled from the closed-loop simulator* (an
exact solution of the dynamics, the output law and the contact constraints, independent of the
optimizer) and on deliberately broken copies of it; the simulation and stability parts on the
released a* gait. The acceptance check on a gait solved by our optimizer is at the end.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from services.optimizer_worker import simulate as sim
from services.optimizer_worker import verify
from shared import released_gaits
from shared.errors import InputError, ModelMismatchError
from shared.robot_model import NQ, AmberParams
from shared.schemas.gait import EssentialValues, GaitResult, GaitTrajectory, SolverOptions

A_STAR_P = [0.4399, 0.5425, 0.0759, -0.6040, 0.3190]


def _gait(name: str, index: int) -> dict[str, Any]:
    return released_gaits.entry(name, index)


@pytest.fixture(scope="module")
def params() -> AmberParams:
    return AmberParams()


@pytest.fixture(scope="module")
def released(params: AmberParams) -> GaitResult:
    return verify.result_from_released(_gait("amber_p", 19), params)


@pytest.fixture(scope="module")
def fixed_point(released: GaitResult, params: AmberParams) -> np.ndarray:
    """The simulator's own fixed point of the a* gait (40 steps from the released x0)."""
    ctrl = sim.default_controller(params, released.alpha, released.theta_plus, released.theta_minus)
    walk = sim.simulate_walk(ctrl, released.x0, n_steps=40)
    x_star = walk.steps[-1].x_plus
    assert x_star is not None
    return x_star


def _sampled_result(
    released: GaitResult, params: AmberParams, x_star: np.ndarray, n_nodes: int
) -> GaitResult:
    """One closed-loop step from the simulator's fixed point, sampled on a Hermite-Simpson grid."""
    ctrl = sim.default_controller(params, released.alpha, released.theta_plus, released.theta_minus)
    step = sim.simulate_step(ctrl, x_star, integrator=sim.IntegratorOptions(rtol=1e-12, atol=1e-12))
    t_end = step.step_time_s
    times = np.linspace(0.0, t_end, 2 * n_nodes - 1)

    def rhs(_t: float, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[NQ:], ctrl.closed_loop(x[:NQ], x[NQ:])[1]])

    sol = solve_ivp(
        rhs, (0.0, t_end), x_star, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=times
    )
    xs = sol.y.T
    out = [ctrl.closed_loop(x[:NQ], x[NQ:]) for x in xs]
    assert step.x_minus is not None and step.impulse_ns is not None
    biped = ctrl.biped
    end = biped.terms(xs[-1, :NQ], xs[-1, NQ:])
    achieved = EssentialValues(
        velocity_mps=float(xs[-1, 0] - xs[0, 0]) / t_end,
        clearance_tau=0.5,
        min_clearance_m=verify.clearance_at_phase(
            np.asarray(released.alpha), released.theta_plus, released.theta_minus, 0.5, biped
        ),
        impact_velocity_mps=float(end.swing_vel[1]),
        step_length_m=float(end.swing_pos[0] - end.stance_pos[0]),
    )
    traj = GaitTrajectory(
        t_s=times.tolist(),
        q=xs[:, :NQ].tolist(),
        v=xs[:, NQ:].tolist(),
        a=[o[1].tolist() for o in out],
        u_nm=[o[0].tolist() for o in out],
        contact_force_n=[o[2].tolist() for o in out],
        x_minus=xs[-1].tolist(),
        impact_impulse_ns=step.impulse_ns.tolist(),
    )
    return released.model_copy(
        update={
            "action": achieved.as_list(),
            "essential": achieved,
            "step_time_s": t_end,
            "x0": x_star.tolist(),
            "trajectory": traj,
        }
    )


@pytest.fixture(scope="module")
def sampled(released: GaitResult, params: AmberParams, fixed_point: np.ndarray) -> GaitResult:
    return _sampled_result(released, params, fixed_point, n_nodes=20)


OPTIONS = SolverOptions(min_normal_force_n=10.0)
#: Groups an exact closed-loop step satisfies to integration accuracy.
EXACT = (
    "dynamics [N, N m]",
    "stance toe acceleration [m/s^2]",
    "output law ydd + 2 eps yd + eps^2 y [rad/s^2]",
    "normal force [N]",
    "friction cone [N]",
    "phase rate c v [m/s]",
    "torque limit [N m]",
    "swing toe height interior [m]",
    "stance toe at origin, first point [m]",
    "stance toe at rest, first point [m/s]",
    "swing toe on ground at impact [m]",
    "swing toe moving down at impact [m/s]",
    "x_minus = last point",
    "x0 = first point",
    "impact impulse vs reported [N s]",
    "periodicity after impact v [m/s, rad/s]",
    "periodicity q (base x excluded) [m, rad]",
    "essential velocity [m/s]",
    "essential impact velocity [m/s]",
    "essential step length [m]",
    "essential clearance at tau_c [m]",
    "reported essential values [m/s, m]",
)


def test_an_exact_closed_loop_step_satisfies_the_exact_groups(
    sampled: GaitResult, params: AmberParams
) -> None:
    report = verify.check_constraints(sampled, params, options=OPTIONS)
    for name in EXACT:
        assert report.violations[name] < 1e-6, (name, report.violations[name])
    assert report.max_violation == max(report.violations.values())
    assert report.violations[report.worst] == report.max_violation


def test_hzd_invariance_groups_measure_how_far_the_released_data_are_from_closing(
    sampled: GaitResult, params: AmberParams
) -> None:
    """The simulator's fixed point has y != 0 at the start (released data close to ~1e-3)."""
    report = verify.check_constraints(sampled, params, options=OPTIONS)
    x_star = np.asarray(sampled.x0)
    c = params.phase_coefficients()
    assert report.violations["theta_plus = c q_0 [m]"] == pytest.approx(
        abs(float(c @ x_star[:NQ]) - sampled.theta_plus), abs=1e-12
    )
    assert 1e-5 < report.violations["outputs y at first point [rad]"] < 5e-3


def test_collocation_defects_shrink_at_fourth_order(
    released: GaitResult, sampled: GaitResult, params: AmberParams, fixed_point: np.ndarray
) -> None:
    fine = _sampled_result(released, params, fixed_point, n_nodes=40)
    coarse_v = verify.check_constraints(sampled, params, options=OPTIONS).violations
    fine_v = verify.check_constraints(fine, params, options=OPTIONS).violations
    name = "collocation defect (Simpson)"
    assert coarse_v[name] < 2e-3  # 20 nodes: the true solution misses Simpson's rule by ~1e-3
    # Simpson's local error is O(h^5): halving h divides it by ~32 (at least 12 here)
    assert fine_v[name] < coarse_v[name] / 12
    mid = "collocation defect (Hermite-Simpson midpoint)"
    assert fine_v[mid] < coarse_v[mid] / 6


def _broken(result: GaitResult, **changes: Any) -> GaitResult:
    assert result.trajectory is not None
    traj = result.trajectory.model_copy(deep=True)
    for key, (k, i, delta) in changes.items():
        rows = getattr(traj, key)
        rows[k][i] += delta
    return result.model_copy(update={"trajectory": traj})


@pytest.mark.parametrize(
    ("field", "point", "index", "delta", "group", "expected"),
    [
        ("u_nm", 7, 2, 1.0, "dynamics [N, N m]", 1.0),
        ("contact_force_n", 5, 1, -500.0, "normal force [N]", None),
        ("a", 9, 4, 0.5, "output law ydd + 2 eps yd + eps^2 y [rad/s^2]", 0.5),
        ("q", 0, 3, 1e-2, "outputs y at first point [rad]", None),
        ("v", 12, 6, 1e-2, "collocation defect (Simpson)", None),
    ],
)
def test_a_broken_trajectory_is_caught(
    sampled: GaitResult,
    params: AmberParams,
    field: str,
    point: int,
    index: int,
    delta: float,
    group: str,
    expected: float | None,
) -> None:
    clean = verify.check_constraints(sampled, params, options=OPTIONS).violations[group]
    bad = verify.check_constraints(
        _broken(sampled, **{field: (point, index, delta)}), params, options=OPTIONS
    ).violations[group]
    assert bad > clean + 1e-4
    if expected is not None:
        assert bad == pytest.approx(expected, rel=0.05)


def test_essential_bounds_use_delta(sampled: GaitResult, params: AmberParams) -> None:
    action = list(sampled.action)
    action[0] += 0.01  # 0.005 beyond the +-0.005 band
    action[2] += 0.02  # the clearance lower bound is 0.02 above what the gait achieves
    report = verify.check_constraints(
        sampled.model_copy(update={"action": action}), params, options=OPTIONS
    )
    assert report.violations["essential velocity [m/s]"] == pytest.approx(0.005, abs=1e-9)
    assert report.violations["essential clearance at tau_c [m]"] == pytest.approx(0.02, abs=1e-9)


def test_released_a_star_verifies_in_simulation(released: GaitResult, params: AmberParams) -> None:
    rep = verify.verify_gait(released, params, n_steps=10)
    assert rep.constraints is None and rep.constraints_ok
    s = rep.simulation
    assert not s.fell and s.n_completed == 10
    assert s.step_time_s[0] == pytest.approx(released.step_time_s, rel=0.01)
    # the released gait's own x0 is ~0.05 off the exact closed loop's fixed point
    assert 0.01 < s.max_return_error < 0.1
    assert rep.stability is not None and rep.stability.stable
    assert 0.6 < rep.stability.max_abs_eigenvalue < 0.85
    # released targets vs closed loop: 1-2 % off (step length 1.6 % long), within 2 %
    assert s.step_length_rel_error_max < 0.02 and s.velocity_rel_error_max < 0.02
    worst = max(s.step_time_rel_error_max, s.velocity_rel_error_max, s.step_length_rel_error_max)
    assert rep.simulation_ok == (worst <= 0.02 and s.max_return_error <= 0.05)
    assert rep.ok == (rep.simulation_ok and rep.stability.stable)


def test_verify_refuses_a_gait_of_another_model(released: GaitResult) -> None:
    other = AmberParams(torso_com_above_hip_m=0.285)
    with pytest.raises(ModelMismatchError, match="model_id"):
        verify.verify_gait(released, other, poincare=False)
    with pytest.raises(InputError, match="trajectory"):
        verify.check_constraints(released, AmberParams())


@pytest.fixture(scope="module")
def solved_a_star(params: AmberParams) -> GaitResult:
    solver_mod = pytest.importorskip(
        "services.optimizer_worker.solver", reason="the optimizer (H1's solver.py) is not there"
    )
    solver = solver_mod.GaitSolver(params, options=SolverOptions())
    result: GaitResult = solver.solve(A_STAR_P)
    return result


def test_our_optimizer_solves_paper_a_star_and_it_verifies(
    solved_a_star: GaitResult, params: AmberParams
) -> None:
    """The paper's AMBER-P a* solved by our NLP: every constraint holds, the gait walks."""
    res = solved_a_star
    assert res.success, res.message
    assert res.trajectory is not None
    rep = verify.verify_gait(res, params, n_steps=10, options=SolverOptions())
    assert rep.constraints is not None
    assert rep.constraints.max_violation <= 1e-6, (rep.constraints.worst, rep.constraints)
    s = rep.simulation
    assert not s.fell and s.n_completed == 10
    assert s.step_time_rel_error_max <= 0.02
    assert s.velocity_rel_error_max <= 0.02
    assert s.step_length_rel_error_max <= 0.02
    assert rep.stability is not None and rep.stability.stable
    assert rep.ok
