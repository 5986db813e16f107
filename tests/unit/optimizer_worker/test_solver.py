"""IPOPT solves of the gait NLP: the paper's a*, determinism, bad input, non-convergence."""

from __future__ import annotations

import numpy as np
import pytest

from services.optimizer_worker.solver import GaitSolver, get_solver, solve_gait
from shared.errors import InputError
from shared.robot_model import AmberParams
from shared.schemas.gait import GaitRequest, SolverOptions, WarmStart

A_STAR = [0.4399, 0.5425, 0.0759, -0.6040, 0.3190]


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

