"""IPOPT solves of the gait NLP: the paper's a*, determinism, bad input, non-convergence."""

from __future__ import annotations

import numpy as np
import pytest

from services.optimizer_worker.solver import GaitSolver, get_solver, solve_gait
from shared.errors import InputError
from shared.robot_model import AmberParams
from shared.schemas.gait import GaitRequest, SolverOptions, WarmStart

A_STAR = [0.4399, 0.5425, 0.0759, -0.6040, 0.3190]
#: The gait that fell in the demo: without a friction margin its impact used |Fx|/Fz = 0.59997.
DEMO_FALL = [0.6, 0.6, 0.13, -0.2, 0.3]
#: The slow corner of the action space (v = 0.3 m/s, L = 0.4 m: predicted T = 1.33 s).
SLOW_CORNER = [0.3, 0.6, 0.05, -0.2, 0.4]


@pytest.fixture(scope="module")
def solver() -> GaitSolver:
    return get_solver(AmberParams(), SolverOptions())


@pytest.fixture(scope="module")
def astar_result(solver: GaitSolver):  # type: ignore[no-untyped-def]
    return solver.solve(A_STAR)


def test_paper_astar_solves_within_delta(solver: GaitSolver, astar_result) -> None:  # type: ignore[no-untyped-def]
    r = astar_result
    assert r.success, r.message
    assert r.status == "Solve_Succeeded"
    assert r.max_violation <= 1e-6
    delta = solver.options.delta
    ess = r.essential.as_list()
    for i in (0, 3, 4):
        assert abs(ess[i] - A_STAR[i]) <= delta[i] + 1e-6, i
    assert ess[1] == pytest.approx(A_STAR[1])
    assert ess[2] >= A_STAR[2] - 1e-6
    lo, hi = solver.options.step_time_bounds_s
    assert lo - 1e-9 <= r.step_time_s <= hi + 1e-9
    assert r.essential.velocity_mps == pytest.approx(r.essential.step_length_m / r.step_time_s,
                                                     rel=0.02)
    assert 0.0 < r.mcot < 1.0
    assert r.min_normal_force_n >= solver.options.min_normal_force_n - 1e-6
    assert r.max_friction_ratio <= AmberParams().friction_coefficient + 1e-6
    assert r.peak_torque_nm <= AmberParams().torque_limit_nm + 1e-6
    assert r.model_id == AmberParams().model_id
    assert r.trajectory is not None
    K = len(r.trajectory.t_s)
    assert len(r.trajectory.q) == 2 * solver.options.n_nodes - 1
    assert len(r.trajectory.q) == K and len(r.trajectory.u_nm[0]) == 4
    assert r.trajectory.t_s[-1] == pytest.approx(r.step_time_s)
    assert r.x0 == pytest.approx(r.trajectory.q[0] + r.trajectory.v[0])
    assert r.warm_start is not None and len(r.warm_start.x) == solver.n_x


def test_warm_started_resolve_is_deterministic(solver: GaitSolver, astar_result) -> None:  # type: ignore[no-untyped-def]
    neighbour = [0.44, 0.5425, 0.0759, -0.60, 0.32]
    first = solver.solve(neighbour, warm_start=astar_result.warm_start)
    second = solver.solve(neighbour, warm_start=astar_result.warm_start)
    assert first.success and first.warm_started
    assert first.iterations == second.iterations
    assert first.warm_start is not None and second.warm_start is not None
    assert np.array_equal(first.warm_start.x, second.warm_start.x)
    assert first.mcot == second.mcot


def test_action_outside_bounds_names_the_field(solver: GaitSolver) -> None:
    with pytest.raises(InputError) as info:
        solver.solve([0.44, 0.54, 0.076, -0.6, 0.9])
    assert info.value.field == "action.step_length_m"
    with pytest.raises(InputError) as info:
        solve_gait(GaitRequest(action=[2.0, 0.54, 0.076, -0.6, 0.32]), solver=solver)
    assert "velocity_mps" in str(info.value)


def test_warm_start_of_wrong_size_is_refused(solver: GaitSolver) -> None:
    with pytest.raises(InputError) as info:
        solver.solve(A_STAR, warm_start=WarmStart(x=[0.0, 1.0]))
    assert info.value.field == "warm_start.x"


def test_iteration_limit_is_a_failed_result_not_an_exception(astar_result) -> None:  # type: ignore[no-untyped-def]
    limited = GaitSolver(AmberParams(), SolverOptions(max_iter=3))
    seen: list[int] = []
    r = limited.solve(A_STAR, progress=lambda it, obj: seen.append(it))
    assert not r.success
    assert r.status == "Maximum_Iterations_Exceeded"
    # the coarse-mesh start fails too, then the fine mesh is seeded directly: 3 + 3 iterations
    assert r.iterations == 6
    assert "seeded directly" in r.message
    assert seen == list(range(8))
    # a warm start that does not converge is retried cold once; totals are reported
    r = limited.solve([0.5, 0.6, 0.15, -0.4, 0.3], warm_start=astar_result.warm_start)
    assert not r.success and r.warm_started
    assert r.iterations == 9
    assert "cold retry" in r.message


def test_solve_gait_uses_the_cached_solver_and_keeps_the_request_id(solver: GaitSolver) -> None:
    req = GaitRequest(action=A_STAR, request_id="r-1")
    assert get_solver(AmberParams(), req.options) is solver
    with pytest.raises(InputError):
        solve_gait(req, solver=GaitSolver(AmberParams(), SolverOptions(n_nodes=6)))


def test_trajectory_satisfies_the_dynamics_and_the_impact_in_pinocchio(astar_result) -> None:  # type: ignore[no-untyped-def]
    """Re-evaluate the returned trajectory with Pinocchio (independent of the CasADi model)."""
    import pinocchio as pin

    from shared.robot_model import LEFT_TOE, RIGHT_TOE, build_pinocchio_model, swap_legs

    params = AmberParams()
    model = build_pinocchio_model(params)
    data = model.createData()
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    right, left = model.getFrameId(RIGHT_TOE), model.getFrameId(LEFT_TOE)
    tr = astar_result.trajectory
    worst = 0.0
    for q, v, a, u, lam in zip(tr.q, tr.v, tr.a, tr.u_nm, tr.contact_force_n, strict=True):
        q, v, a = np.asarray(q), np.asarray(v), np.asarray(a)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, right, lwa)[[0, 2], :]
        tau = pin.rnea(model, data, q, v, a)
        gen = np.zeros(7)
        gen[3:] = u
        worst = max(worst, float(np.max(np.abs(tau - gen - J.T @ np.asarray(lam)))))
    assert worst <= 1e-6
    # impact + relabel of x(T) gives x(0) (base x excluded)
    q_m = np.asarray(tr.x_minus[:7])
    v_m = np.asarray(tr.x_minus[7:])
    pin.computeJointJacobians(model, data, q_m)
    pin.updateFramePlacements(model, data)
    J_l = pin.getFrameJacobian(model, data, left, lwa)[[0, 2], :]
    v_p = pin.impulseDynamics(model, data, q_m, v_m, J_l, 0.0, 0.0)
    x_plus = swap_legs(np.concatenate([q_m, v_p]))
    assert np.max(np.abs(x_plus[1:] - np.asarray(astar_result.x0)[1:])) <= 1e-6
    assert np.allclose(data.impulse_c, tr.impact_impulse_ns, atol=1e-6)
    # step length and impact velocity from the toes
    p_left = data.oMf[left].translation
    p_right = data.oMf[right].translation
    assert p_left[0] - p_right[0] == pytest.approx(astar_result.essential.step_length_m, abs=1e-9)
    assert abs(p_left[2]) <= 1e-6 and np.allclose(p_right[[0, 2]], 0.0, atol=1e-6)
    assert (J_l @ v_m)[1] == pytest.approx(astar_result.essential.impact_velocity_mps, abs=1e-9)


def test_wall_time_budget_covers_every_attempt(astar_result) -> None:  # type: ignore[no-untyped-def]
    budget = 0.2
    short = GaitSolver(AmberParams(), SolverOptions(max_wall_time_s=budget))
    hard = [0.6, 0.7, 0.05, -0.7, 0.25]  # needs hundreds of iterations
    for warm in (None, astar_result.warm_start):
        r = short.solve(hard, warm_start=warm)
        assert not r.success
        assert r.status == "Maximum_WallTime_Exceeded"
        assert r.wall_time_s < budget + 0.5
        assert r.trajectory is not None and len(r.trajectory.q) == 31


def test_solved_gait_reports_its_poincare_stability(astar_result) -> None:  # type: ignore[no-untyped-def]
    # The optimizer's a* gait is stable in closed loop: the same range as the paper's released
    # gaits (leading eigenvalue 0.61-0.84 in an independent simulator).
    st = astar_result.stability
    assert st is not None and st.stable
    assert st.max_abs_eigenvalue is not None and 0.6 < st.max_abs_eigenvalue < 0.9
    assert st.max_abs_eigenvalue == max(st.eigenvalues_abs)
    assert len(st.eigenvalues_abs) == 10



@pytest.fixture(scope="module")
def demo_fall_result(solver: GaitSolver):  # type: ignore[no-untyped-def]
    return solver.solve(DEMO_FALL)


@pytest.fixture(scope="module")
def slow_result(solver: GaitSolver):  # type: ignore[no-untyped-def]
    return solver.solve(SLOW_CORNER)


def _pinocchio_contact_forces(result):  # type: ignore[no-untyped-def]
    """Stance forces from the trajectory's q, v, a, u by Pinocchio's rnea (least squares on
    ``rnea - B u = J_R^T lambda``) and the impact impulse by ``impulseDynamics`` at x^-."""
    import pinocchio as pin

    from shared.robot_model import LEFT_TOE, RIGHT_TOE, build_pinocchio_model

    model = build_pinocchio_model(AmberParams())
    data = model.createData()
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    right, left = model.getFrameId(RIGHT_TOE), model.getFrameId(LEFT_TOE)
    tr = result.trajectory
    forces = []
    for q, v, a, u in zip(tr.q, tr.v, tr.a, tr.u_nm, strict=True):
        q, v, a = np.asarray(q), np.asarray(v), np.asarray(a)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, right, lwa)[[0, 2], :]
        gen = np.zeros(7)
        gen[3:] = u
        lam, *_ = np.linalg.lstsq(J.T, pin.rnea(model, data, q, v, a) - gen, rcond=None)
        forces.append(lam)
    q_m, v_m = np.asarray(tr.x_minus[:7]), np.asarray(tr.x_minus[7:])
    pin.computeJointJacobians(model, data, q_m)
    pin.updateFramePlacements(model, data)
    J_l = pin.getFrameJacobian(model, data, left, lwa)[[0, 2], :]
    pin.impulseDynamics(model, data, q_m, v_m, J_l, 0.0, 0.0)
    return np.asarray(forces), np.asarray(data.impulse_c).copy()


def test_friction_margin_holds_at_every_point_and_at_impact(  # type: ignore[no-untyped-def]
    solver: GaitSolver, demo_fall_result, slow_result
) -> None:
    mu = AmberParams().friction_coefficient
    assert solver.mu_design == pytest.approx(0.8 * mu)
    for r in (demo_fall_result, slow_result):
        assert r.success, r.message
        forces, impulse = _pinocchio_contact_forces(r)
        assert np.all(forces[:, 1] >= solver.options.min_normal_force_n - 1e-5)
        assert np.all(np.abs(forces[:, 0]) <= solver.mu_design * forces[:, 1] + 1e-5)
        assert impulse[1] > 0
        assert abs(impulse[0]) <= solver.mu_design * impulse[1] + 1e-6
    # the demo gait's impact sat on the physical cone (0.59997 of mu = 0.6); now on the design one
    forces, impulse = _pinocchio_contact_forces(demo_fall_result)
    assert abs(impulse[0]) / impulse[1] == pytest.approx(solver.mu_design, abs=1e-3)
    assert abs(impulse[0]) / impulse[1] < mu - 0.1


def test_dense_swing_clearance_profile_holds(  # type: ignore[no-untyped-def]
    solver: GaitSolver, astar_result, demo_fall_result, slow_result
) -> None:
    from services.optimizer_worker.certify_checks import dense_swing_clearance

    for r in (astar_result, demo_fall_result, slow_result):
        check = dense_swing_clearance(r, AmberParams(), options=solver.options, n_samples=400)
        assert check.tau.size == 400
        assert check.peak_m == pytest.approx(solver.options.swing_clearance_m)
        # the profile holds between the collocation points too (0.01 mm tolerance)
        assert check.min_margin_m >= -1e-5, (r.action, check.min_margin_tau)
        # away from lift-off and touchdown the toe is clearly off the ground
        assert check.min_height_m >= 0.3 * check.peak_m


def test_dense_check_refuses_too_few_samples(astar_result) -> None:  # type: ignore[no-untyped-def]
    from services.optimizer_worker.certify_checks import dense_swing_clearance

    with pytest.raises(InputError) as info:
        dense_swing_clearance(astar_result, AmberParams(), options=SolverOptions(), n_samples=50)
    assert info.value.field == "n_samples"


def test_slow_corner_is_solved_on_the_fine_mesh_and_does_not_drift(  # type: ignore[no-untyped-def]
    solver: GaitSolver, slow_result
) -> None:
    from services.optimizer_worker.verify import simulate_gait

    r = slow_result
    assert r.success, r.message
    fine_nodes = solver.options.fine_n_nodes
    assert solver.fine is not None and fine_nodes is not None and r.trajectory is not None
    assert len(r.trajectory.q) == 2 * fine_nodes - 1
    assert r.step_time_s / (fine_nodes - 1) <= solver.options.max_mesh_interval_s
    assert r.options_hash == solver.options.options_hash()
    report, _ = simulate_gait(r, AmberParams(), n_steps=30, epsilon=solver.options.epsilon)
    assert not report.fell and report.n_completed == 30
    drift = max(report.step_time_rel_error_max, report.velocity_rel_error_max,
                report.step_length_rel_error_max)
    assert drift <= 0.01


def test_warm_start_from_the_other_mesh_is_resampled(  # type: ignore[no-untyped-def]
    solver: GaitSolver, slow_result
) -> None:
    # a neighbour of the slow corner that is fast enough for the 16-node mesh (T = 0.875 s)
    neighbour = [0.4, 0.6, 0.05, -0.2, 0.35]
    assert solver.mesh_for(solver.predicted_step_time_s(np.asarray(neighbour))) is solver
    assert solver.fine is not None
    assert len(slow_result.warm_start.x) == solver.fine.n_x != solver.n_x
    r = solver.solve(neighbour, warm_start=slow_result.warm_start)
    assert r.success and r.warm_started and "cold retry" not in r.message, r.message
    assert r.trajectory is not None
    assert len(r.trajectory.q) == 2 * solver.options.n_nodes - 1


def test_design_friction_above_mu_is_refused() -> None:
    with pytest.raises(InputError) as info:
        GaitSolver(AmberParams(), SolverOptions(mu_design=0.61))
    assert info.value.field == "options.mu_design"
    assert "0.61" in info.value.problem and "mu = 0.6" in info.value.problem
