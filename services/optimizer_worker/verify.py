"""Independent verification of a solved gait (pure core, Pinocchio numerics only).

Three checks of a :class:`shared.schemas.gait.GaitResult`, none of which uses the optimizer's
CasADi expressions:

(a) :func:`check_constraints` re-evaluates every constraint of the HZD gait NLP (the list in
    :mod:`services.optimizer_worker.collocation`; Tucker et al., ICRA 2021, Sec. II; FROST) from
    ``result.trajectory`` with Pinocchio's ``crba``/``nonLinearEffects``/frame Jacobians and the
    numeric impact map of :mod:`impact`: dynamics residual ``D a + h - B u - J^T lam``, holonomic
    stance constraints, collocation defects, the output law ``ydd + 2 eps yd + eps^2 y = 0`` and
    ``y = yd = 0`` at the first point, periodicity after the impact map, swing-toe height,
    friction cones, torque/joint/step-time limits and the essential constraints
    ``a - delta <= p(X) <= a + delta``. Each named group reports its largest violation in its own
    SI unit (N m, m, rad, m/s, ...), equalities as ``|residual|``, inequalities as the amount
    outside the bound.
(b) :func:`simulate_gait` integrates the closed-loop hybrid system (:mod:`simulate`) from ``x0``
    for ``n_steps`` steps and compares the post-impact states with ``x0`` and the achieved step
    time, velocity and step length with the optimizer's.
(c) :func:`stability_of`, the one Poincare estimate of the project (the solver reports it for
    every solved gait): the eigenvalues of the one-step return map linearized by forward
    differences at the fixed point of the *simulated* closed loop, reached by iterating the map
    from the given post-impact state until ``|P(z) - z|_inf <= FIXED_POINT_TOLERANCE`` (at most
    ``MAX_SETTLE_STEPS`` steps), give a :class:`shared.schemas.gait.Stability`.

    Why this one: eigenvalues of a Poincare map are defined at its fixed point. An optimizer gait
    already starts there (its x0 returns to within 5e-4 on the paper's a*: no extra step), but a
    released gait from a coarse 13-node mesh returns 0.01-0.3 away from its x0, where the
    linearization would describe another orbit; iterating the (contracting) map puts both at the
    fixed point. Forward differences (11 simulated steps) rather than central (21): on the a* the
    leading eigenvalue differs by 2e-5 between forward at x0, forward and central at the settled
    point (0.83318 / 0.83320 / 0.83320), far below any stability margin we judge, at half the cost.

Return error tolerance: a solution that satisfies its constraints to 1e-6 differs from the true
periodic orbit of the continuous system only by the collocation error, which is far below the
post-impact state's scale (|v| ~ 2 rad/s). ``return_tolerance`` (default 0.05, max-abs over the
13 states other than base x, in rad and rad/s: 2.5 % of that scale) is the same budget as the
2 % agreement demanded of the aggregate step quantities; the released paper gaits, from a coarse
13-node mesh, return within 0.01-0.3 (median 0.05, 2-norm) on their first step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict

from services.optimizer_worker import simulate as sim
from services.optimizer_worker.impact import impact_map
from shared import bezier, released_gaits
from shared.errors import InputError, ModelMismatchError
from shared.robot_model import ACTUATED, BASE_X, NQ, NU, NV, NX, AmberParams, swap_legs
from shared.schemas.gait import (
    EssentialValues,
    GaitResult,
    GaitTrajectory,
    SolverOptions,
    Stability,
)

FloatArray = npt.NDArray[np.float64]
#: State indices compared after a step (all but base x, which relabeling removes).
_RETURN_INDICES = [i for i in range(NX) if i != BASE_X]


class ConstraintReport(BaseModel):
    """Largest violation of each constraint group (own SI unit) and the overall maximum."""

    model_config = ConfigDict(extra="forbid")

    violations: dict[str, float]
    max_violation: float
    worst: str


class SimulationReport(BaseModel):
    """Closed-loop forward simulation of the gait from its ``x0``.

    Relative errors are ``sim / optimizer - 1``; ``*_max`` is the worst over all steps.
    """

    model_config = ConfigDict(extra="forbid")

    n_steps: int
    n_completed: int
    fell: bool
    fall_reason: str | None
    step_time_s: list[float]
    velocity_mps: list[float]
    step_length_m: list[float]
    #: ``|x_k^+ - x0|_inf`` over the 13 states other than base x, per step [rad, rad/s, m].
    return_error: list[float]
    max_return_error: float
    step_time_rel_error_max: float
    velocity_rel_error_max: float
    step_length_rel_error_max: float
    max_abs_torque_nm: float
    min_normal_force_n: float
    max_friction_ratio: float


class GaitVerification(BaseModel):
    """The verification report of one gait."""

    model_config = ConfigDict(extra="forbid")

    model_id: str
    constraints: ConstraintReport | None
    simulation: SimulationReport
    stability: Stability | None
    #: Constraint violation within ``violation_tolerance`` (True when no trajectory was given).
    constraints_ok: bool
    #: Walked every step, returned within ``return_tolerance``, matched within ``sim_tolerance``.
    simulation_ok: bool
    ok: bool


def _sym(m: FloatArray) -> FloatArray:
    return np.asarray(np.triu(m) + np.triu(m, 1).T, dtype=float)


def _below(value: float | FloatArray, bound: float) -> float:
    """Amount by which ``value`` falls below ``bound`` (0 if it does not)."""
    return float(np.max(np.maximum(0.0, bound - np.asarray(value, dtype=float))))


def _above(value: float | FloatArray, bound: float) -> float:
    return float(np.max(np.maximum(0.0, np.asarray(value, dtype=float) - bound)))


def _abs(value: float | FloatArray) -> float:
    return float(np.max(np.abs(np.asarray(value, dtype=float))))


def clearance_at_phase(
    alpha: FloatArray,
    theta_plus: float,
    theta_minus: float,
    tau: float,
    biped: sim.PinnedBiped,
) -> float:
    """Swing-toe height [m] at phase ``tau`` on the zero-dynamics manifold (``y = 0``).

    The actuated joints are ``b(tau)``, the pitch solves ``c q = theta_plus + tau (theta_minus -
    theta_plus)`` and the base puts the stance toe at the origin.
    """
    c = biped.params.phase_coefficients()
    q = np.zeros(NQ)
    q[list(ACTUATED)] = bezier.evaluate(np.asarray(alpha, dtype=float), tau)
    theta = theta_plus + tau * (theta_minus - theta_plus)
    q[2] = (theta - float(c @ q)) / c[2]
    x = biped.complete_state(np.concatenate([q[2:], np.zeros(5)]))
    return float(biped.terms(x[:NQ], x[NQ:]).swing_pos[1])


def check_constraints(
    result: GaitResult,
    params: AmberParams,
    *,
    options: SolverOptions | None = None,
    biped: sim.PinnedBiped | None = None,
) -> ConstraintReport:
    """Re-evaluate every NLP constraint of a solved gait from its trajectory.

    Args:
        result: a gait result with ``trajectory`` set.
        params: the robot parameters (must match ``result.model_id``).
        options: the solver options the gait was solved with (delta, epsilon, bounds, scheme).
        biped: a :class:`simulate.PinnedBiped` to reuse (built from ``params`` if None).

    Returns:
        The :class:`ConstraintReport`.

    Raises:
        InputError: if the result carries no trajectory.
    """
    if result.trajectory is None:
        raise InputError(
            "result.trajectory", "is missing", "solve with the trajectory kept in the result"
        )
    opt = options or SolverOptions()
    bp = biped or sim.PinnedBiped(params)
    model, data = bp.model, bp.data
    traj: GaitTrajectory = result.trajectory
    t = np.asarray(traj.t_s, dtype=float)
    qs = np.asarray(traj.q, dtype=float)
    vs = np.asarray(traj.v, dtype=float)
    acc = np.asarray(traj.a, dtype=float)
    us = np.asarray(traj.u_nm, dtype=float)
    lams = np.asarray(traj.contact_force_n, dtype=float)
    n_pts = t.size
    if qs.shape != (n_pts, NQ) or vs.shape != (n_pts, NV) or acc.shape != (n_pts, NV):
        raise InputError("result.trajectory", "has inconsistent shapes", "pass (K, 7) q, v, a")
    if us.shape != (n_pts, NU) or lams.shape != (n_pts, 2):
        raise InputError(
            "result.trajectory", "has inconsistent shapes", "pass (K, 4) u and (K, 2) forces"
        )
    alpha = np.asarray(result.alpha, dtype=float)
    th_p, th_m = result.theta_plus, result.theta_minus
    dth = th_m - th_p
    c = params.phase_coefficients()
    eps = opt.epsilon
    mu = params.friction_coefficient
    act = list(ACTUATED)
    viol: dict[str, float] = {}

    def put(name: str, value: float) -> None:
        viol[name] = max(viol.get(name, 0.0), float(value))

    swing_z, swing_vz, stance_pos = np.zeros(n_pts), np.zeros(n_pts), np.zeros((n_pts, 2))
    for k in range(n_pts):
        q, v, a, u, lam = qs[k], vs[k], acc[k], us[k], lams[k]
        terms = bp.terms(q, v)
        put(
            "dynamics [N, N m]",
            _abs(terms.mass @ a + terms.bias - bp.selection @ u - terms.jac.T @ lam),
        )
        put("stance toe acceleration [m/s^2]", _abs(terms.jac @ a + terms.jdot_v))
        tau = bezier.phase(q, c, th_p, th_m)
        dtau = float(c @ v) / dth
        ddtau = float(c @ a) / dth
        y = q[act] - bezier.evaluate(alpha, tau)
        dy = v[act] - bezier.evaluate_d1(alpha, tau) * dtau
        ddy = (
            a[act]
            - bezier.evaluate_d2(alpha, tau) * dtau**2
            - bezier.evaluate_d1(alpha, tau) * ddtau
        )
        put("output law ydd + 2 eps yd + eps^2 y [rad/s^2]", _abs(ddy + 2 * eps * dy + eps**2 * y))
        put("normal force [N]", _below(lam[1], opt.min_normal_force_n))
        put("friction cone [N]", _above(abs(lam[0]) - mu * lam[1], 0.0))
        put("phase rate c v [m/s]", _below(float(c @ v), 0.0))
        put("torque limit [N m]", _above(np.abs(u), params.torque_limit_nm))
        put("joint lower limit [rad]", _below(q[act] - params.joint_lower, 0.0))
        put("joint upper limit [rad]", _above(q[act] - params.joint_upper, 0.0))
        put(
            "joint velocity limit [rad/s]",
            _above(np.abs(v[act]), params.joint_velocity_limit_radps),
        )
        swing_z[k] = terms.swing_pos[1]
        swing_vz[k] = terms.swing_vel[1]
        stance_pos[k] = terms.stance_pos

    # collocation defects, x = [q; v], f = [v; a]
    xs = np.concatenate([qs, vs], axis=1)
    fs = np.concatenate([vs, acc], axis=1)
    if opt.scheme == "hermite_simpson":
        if n_pts % 2 != 1:
            raise InputError(
                "result.trajectory", "has an even number of points", "pass 2N - 1 points"
            )
        for j in range(0, n_pts - 2, 2):
            m, e = j + 1, j + 2
            h = t[e] - t[j]
            put("collocation midpoint time [s]", _abs(t[m] - 0.5 * (t[j] + t[e])))
            put(
                "collocation defect (Hermite-Simpson midpoint)",
                _abs(xs[m] - 0.5 * (xs[j] + xs[e]) - h / 8 * (fs[j] - fs[e])),
            )
            put(
                "collocation defect (Simpson)",
                _abs(xs[e] - xs[j] - h / 6 * (fs[j] + 4 * fs[m] + fs[e])),
            )
    else:
        for j in range(n_pts - 1):
            h = t[j + 1] - t[j]
            put(
                "collocation defect (trapezoidal)",
                _abs(xs[j + 1] - xs[j] - h / 2 * (fs[j] + fs[j + 1])),
            )
    step_time = float(t[-1] - t[0])
    put("step time vs trajectory [s]", abs(step_time - result.step_time_s))
    lo, hi = opt.step_time_bounds_s
    put("step time bounds [s]", max(_below(step_time, lo), _above(step_time, hi)))

    # swing toe and boundary points
    if n_pts > 2:
        put("swing toe height interior [m]", _below(swing_z[1:-1], 0.0))
    put("stance toe at origin, first point [m]", _abs(stance_pos[0]))
    put("stance toe at rest, first point [m/s]", _abs(bp.terms(qs[0], vs[0]).jac @ vs[0]))
    tau0 = bezier.phase(qs[0], c, th_p, th_m)
    y0 = qs[0, act] - bezier.evaluate(alpha, tau0)
    dy0 = vs[0, act] - bezier.evaluate_d1(alpha, tau0) * (float(c @ vs[0]) / dth)
    put("outputs y at first point [rad]", _abs(y0))
    put("output rates yd at first point [rad/s]", _abs(dy0))
    put("theta_plus = c q_0 [m]", abs(float(c @ qs[0]) - th_p))
    put("theta_minus = c q_end [m]", abs(float(c @ qs[-1]) - th_m))
    put("new swing toe lifts off, first point [m/s]", _below(swing_vz[0], 0.0))
    put("swing toe on ground at impact [m]", abs(swing_z[-1]))
    put("swing toe moving down at impact [m/s]", _above(swing_vz[-1], 0.0))
    x_minus = np.concatenate([qs[-1], vs[-1]])
    put("x_minus = last point", _abs(np.asarray(traj.x_minus) - x_minus))
    x0 = np.asarray(result.x0, dtype=float)
    put("x0 = first point", _abs(x0 - np.concatenate([qs[0], vs[0]])))

    # impact and periodicity (Delta(x^-) = x(0), base x excluded)
    imp = impact_map(model, data, qs[-1], vs[-1])
    put(
        "impact impulse vs reported [N s]",
        _abs(imp.impulse_ns - np.asarray(traj.impact_impulse_ns)),
    )
    put("impact impulse normal [N s]", _below(imp.impulse_ns[1], 0.0))
    put("impact friction cone [N s]", _above(abs(imp.impulse_ns[0]) - mu * imp.impulse_ns[1], 0.0))
    x_first = np.concatenate([qs[0], vs[0]])
    periodic_q = swap_legs(qs[-1]) - qs[0]
    put("periodicity q (base x excluded) [m, rad]", _abs(periodic_q[1:]))
    put("periodicity after impact v [m/s, rad/s]", _abs(imp.x_plus[NQ:] - x_first[NQ:]))

    # essential constraints: a - delta <= p(X) <= a + delta (project order)
    a_vec = np.asarray(result.action, dtype=float)
    delta = np.asarray(opt.delta, dtype=float)
    pf = bp.terms(qs[-1], vs[-1])
    velocity = float(qs[-1, BASE_X] - qs[0, BASE_X]) / step_time
    step_length = float(pf.swing_pos[0] - pf.stance_pos[0])
    impact_velocity = float(pf.swing_vel[1])
    clearance = clearance_at_phase(alpha, th_p, th_m, float(a_vec[1]), bp)
    achieved = {
        "velocity [m/s]": (velocity, 0),
        "impact velocity [m/s]": (impact_velocity, 3),
        "step length [m]": (step_length, 4),
    }
    for name, (value, i) in achieved.items():
        put(
            f"essential {name}",
            max(_below(value, a_vec[i] - delta[i]), _above(value, a_vec[i] + delta[i])),
        )
    put("essential clearance at tau_c [m]", _below(clearance, a_vec[2] - delta[2]))
    ess = result.essential
    put(
        "reported essential values [m/s, m]",
        max(
            abs(ess.velocity_mps - velocity),
            abs(ess.impact_velocity_mps - impact_velocity),
            abs(ess.step_length_m - step_length),
        ),
    )
    worst = max(viol, key=lambda k: viol[k])
    return ConstraintReport(violations=viol, max_violation=viol[worst], worst=worst)


def simulate_gait(
    result: GaitResult,
    params: AmberParams,
    *,
    n_steps: int = 10,
    epsilon: float = 15.0,
    controller: sim.BezierController | None = None,
    integrator: sim.IntegratorOptions | None = None,
) -> tuple[SimulationReport, sim.WalkResult]:
    """Walk the gait closed-loop from ``result.x0`` and compare with the optimizer's figures.

    Args:
        result: the gait (alpha, phase range, x0, step time and essential values are used).
        params: the robot parameters.
        n_steps: steps to simulate.
        epsilon: output-controller rate [1/s] (the NLP's ``SolverOptions.epsilon``).
        controller: a controller to reuse (built from ``result`` if None).
        integrator: tolerances.

    Returns:
        The :class:`SimulationReport` and the raw :class:`simulate.WalkResult`.
    """
    ctrl = controller or sim.BezierController(
        sim.PinnedBiped(params),
        result.alpha,
        result.theta_plus,
        result.theta_minus,
        epsilon=epsilon,
    )
    x0 = np.asarray(result.x0, dtype=float)
    walk = sim.simulate_walk(
        ctrl, x0, n_steps=n_steps, nominal_step_time_s=result.step_time_s, integrator=integrator
    )
    done = [s for s in walk.steps if s.x_plus is not None and not s.fell]
    x_ref = ctrl.biped.project_state(x0)

    def rel(values: list[float], ref: float) -> float:
        if not values:
            return float("inf")
        return float(max(abs(v / ref - 1.0) for v in values)) if ref != 0 else float("inf")

    times = [s.step_time_s for s in done]
    vels = [s.velocity_mps for s in done]
    lengths = [s.step_length_m for s in done]
    ret = [
        float(np.max(np.abs((s.x_plus - x_ref)[_RETURN_INDICES])))
        for s in done
        if s.x_plus is not None
    ]
    steps = walk.steps
    report = SimulationReport(
        n_steps=n_steps,
        n_completed=len(done),
        fell=walk.fell,
        fall_reason=walk.fall_reason,
        step_time_s=times,
        velocity_mps=vels,
        step_length_m=lengths,
        return_error=ret,
        max_return_error=max(ret) if ret else float("inf"),
        step_time_rel_error_max=rel(times, result.step_time_s),
        velocity_rel_error_max=rel(vels, result.essential.velocity_mps),
        step_length_rel_error_max=rel(lengths, result.essential.step_length_m),
        max_abs_torque_nm=max(s.max_abs_torque_nm for s in steps),
        min_normal_force_n=min(s.min_normal_force_n for s in steps),
        max_friction_ratio=max(s.max_friction_ratio for s in steps),
    )
    return report, walk


#: Iterate the return map until ``|P(z) - z|_inf`` is below this [rad, rad/s] (module docstring).
FIXED_POINT_TOLERANCE = 1e-3
MAX_SETTLE_STEPS = 10
#: Tolerances of the return map (:data:`.simulate.POINCARE_INTEGRATOR`).
POINCARE_INTEGRATOR = sim.POINCARE_INTEGRATOR


def stability_of(
    controller: sim.BezierController,
    x_start: npt.ArrayLike,
    *,
    nominal_step_time_s: float | None = None,
    walked: Sequence[npt.ArrayLike] = (),
) -> Stability:
    """The Poincare stability of a gait (the one estimate; see (c) in the module docstring).

    Args:
        controller: the closed-loop controller of the gait.
        x_start: ``(nx,)`` a post-impact state of the gait (its ``x0``, or a later one).
        nominal_step_time_s: the gait's step time [s] (for the slow-step fall criterion).
        walked: post-impact states ``(nx,)`` of the steps already simulated from ``x_start``
            with :data:`POINCARE_INTEGRATOR` (``P(x_start), P(P(x_start)), ...``, e.g. the
            certificate's drift walk): the fixed point is sought along them first, so no step
            is simulated twice.

    Raises:
        InputError: if a step of the return map falls.
    """
    step = sim.pinned_coordinates(np.asarray(x_start, dtype=float))
    known = [sim.pinned_coordinates(np.asarray(x, dtype=float)) for x in walked]

    def pmap(z: FloatArray) -> FloatArray:
        return sim.return_map(
            controller, z, nominal_step_time_s=nominal_step_time_s, integrator=POINCARE_INTEGRATOR
        )

    def next_of(k: int, z: FloatArray) -> FloatArray:
        return known[k] if k < len(known) else pmap(z)

    z, p_z = step, next_of(0, step)
    for k in range(1, MAX_SETTLE_STEPS + 1):
        if float(np.max(np.abs(p_z - z))) <= FIXED_POINT_TOLERANCE:
            break
        z, p_z = p_z, next_of(k, p_z)
    pc = sim.poincare_eigenvalues(
        controller,
        controller.biped.complete_state(z),
        central=False,
        nominal_step_time_s=nominal_step_time_s,
        integrator=POINCARE_INTEGRATOR,
        p_star=p_z,
    )
    return Stability(
        eigenvalues_abs=[float(abs(e)) for e in pc.eigenvalues],
        max_abs_eigenvalue=pc.max_abs_eigenvalue,
        stable=pc.stable,
    )


def verify_gait(
    result: GaitResult,
    params: AmberParams,
    *,
    n_steps: int = 10,
    options: SolverOptions | None = None,
    violation_tolerance: float = 1e-6,
    sim_tolerance: float = 0.02,
    return_tolerance: float = 0.05,
    poincare: bool = True,
) -> GaitVerification:
    """Verify a gait: constraints (if a trajectory is given), forward simulation, stability.

    Args:
        result: the gait to verify.
        params: the robot parameters; must match ``result.model_id``.
        n_steps: simulated steps (at least 10 for the project's acceptance check).
        options: the solver options of the solve (epsilon, delta, bounds, scheme).
        violation_tolerance: largest acceptable constraint violation (own units).
        sim_tolerance: largest acceptable relative error of step time, velocity, step length.
        return_tolerance: largest acceptable post-impact return error (see module docstring).
        poincare: compute the Poincare stability (:func:`stability_of`, from the last
            simulated post-impact state: 11 extra simulated steps).

    Returns:
        The :class:`GaitVerification` report.

    Raises:
        ModelMismatchError: if ``result.model_id`` is not ``params.model_id``.
    """
    if result.model_id != params.model_id:
        raise ModelMismatchError(
            f"result.model_id {result.model_id!r} is not the model's {params.model_id!r}: "
            "verify with the AmberParams the gait was solved for"
        )
    opt = options or SolverOptions()
    biped = sim.PinnedBiped(params)
    constraints = (
        check_constraints(result, params, options=opt, biped=biped)
        if result.trajectory is not None
        else None
    )
    ctrl = sim.BezierController(
        biped, result.alpha, result.theta_plus, result.theta_minus, epsilon=opt.epsilon
    )
    report, walk = simulate_gait(result, params, n_steps=n_steps, controller=ctrl)
    stability = None
    last = walk.steps[-1].x_plus if walk.steps else None
    if poincare and not walk.fell and last is not None:
        stability = stability_of(ctrl, last, nominal_step_time_s=result.step_time_s)
    constraints_ok = constraints is None or constraints.max_violation <= violation_tolerance
    simulation_ok = (
        not report.fell
        and report.n_completed == n_steps
        and report.max_return_error <= return_tolerance
        and max(
            report.step_time_rel_error_max,
            report.velocity_rel_error_max,
            report.step_length_rel_error_max,
        )
        <= sim_tolerance
    )
    stable_ok = stability is None or stability.stable
    return GaitVerification(
        model_id=params.model_id,
        constraints=constraints,
        simulation=report,
        stability=stability,
        constraints_ok=constraints_ok,
        simulation_ok=simulation_ok,
        ok=constraints_ok and simulation_ok and stable_ok,
    )


def result_from_released(gait: Mapping[str, Any], params: AmberParams) -> GaitResult:
    """Wrap one released ICRA 2021 gait (an entry of ``visited_actions``) as a GaitResult.

    The gait is read by :func:`shared.released_gaits.bezier_gait`. The paper recorded targets,
    not achieved essential values: ``essential`` holds the action
    (velocity and step length compare against the targets), ``step_time_s`` is ``T_v1``;
    MCOT and force figures are unknown (NaN). No trajectory: only (b) and (c) apply.
    """
    action = released_gaits.action(gait)
    nan = float("nan")
    return GaitResult(
        model_id=params.model_id,
        options_hash="icra2021-released",
        action=action,
        success=gait["ipopt"]["success"] == 1,
        status=str(gait["ipopt"]["status"]),
        message=str(gait["ipopt"].get("status_meaning", "")),
        iterations=int(gait["ipopt"]["iterations"]),
        wall_time_s=nan,
        max_violation=nan,
        **released_gaits.bezier_gait(gait).wire_fields(),
        essential=EssentialValues(
            velocity_mps=action[0],
            clearance_tau=action[1],
            min_clearance_m=action[2],
            impact_velocity_mps=action[3],
            step_length_m=action[4],
        ),
        mcot=nan,
        peak_torque_nm=nan,
        min_normal_force_n=nan,
        max_friction_ratio=nan,
    )
