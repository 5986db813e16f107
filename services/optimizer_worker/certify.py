"""The certificate of a gait: every check it passes before it is a success (pure core, no I/O).

:func:`certify_gait` builds a :class:`shared.schemas.gait.GaitCertificate` from the gait alone
(its Bezier virtual constraints, phase range, ``x0`` and, for an optimizer gait, its returned
trajectory), never from the NLP's constraint values, with the project's two simulators:

1. **Drift** (:mod:`.simulate`, the verifier's closed loop: exact I/O linearization, touchdown
   event, impact map): ``drift_steps`` (30) steps from ``x0`` with the Poincare integrator;
   step time, velocity and step length of every step against the optimizer's, worst relative
   error ``<= drift_tolerance`` (1 %).
2. **Poincare** (:func:`.verify.stability_of`, the one estimate): its fixed point is sought
   along the drift walk's post-impact states (no step simulated twice), then 10 finite-
   difference steps; ``max |lambda| < 1``.
3. **Toe height** (:func:`.certify_checks.dense_swing_clearance`): the final Bezier gait at 400
   phases; the minimum height over ``0.1 <= tau <= 0.9`` ``> 0`` and the margin to the NLP's
   clearance profile ``>= -clearance_tolerance_m`` (the NLP enforces the profile at its
   collocation points; between them the curve may sag by a fraction of a millimetre).
4. **Friction and normal force**: ``|f_x| / f_z`` of the stance force (returned trajectory and
   every simulated step) and of the impact impulse (the numeric impact map of :mod:`.impact` at
   the trajectory's pre-impact state, and of every simulated step) ``<= mu_design`` (plus
   :data:`FRICTION_TOLERANCE`, the NLP's constraint tolerance); the smallest normal force
   ``>= min_normal_force_n`` (less :data:`FORCE_TOLERANCE_N`). The figure is the
   trajectory's when there is one, else the simulation's (a released gait); both are in the
   check's ``detail``.
5. **Touchdown timing**: the closed loop moved ``timing_offset_s`` (1 ms) before and after the
   simulated touchdown (:func:`.simulate.closed_loop_flow`) and the impact map applied there:
   ``|F_x| / F_z <= mu`` and ``F_z > 0`` (still inside the cone).
6. **Hip height**: smallest hip height of the nominal 1 kHz replay against the design hip
   height of :data:`shared.physical_rules.RULES` (5 cm over the simulator's fall rule).
7. **1 kHz robot simulator** (:class:`shared.robot_sim.AmberSim`, the simulated robot's core):
   ``robot_sim_steps`` (20) nominal steps; ``perturbed_steps`` (10) with a ``push_force_n``
   (20 N) push of ``push_duration_s`` (0.1 s) on the torso from the start of step 3; 10 with
   touchdown jitter (each impact up to 1 ms early or late, seeded). Ten steps suffice for the
   perturbed runs: a push's effect decays by ``max |lambda|`` per step (below 0.9 on the gaits
   measured) and a jittered touchdown either slips at once or not at all.

Budget: the solver passes ``deadline`` (its wall-time deadline plus
``solver.CERTIFY_GRACE_S``); no simulation starts past it, and a check that did not run fails
("not run: ..."), so a certificate on an overloaded worker ends as an uncertified result
rather than at the Celery task's hard time limit.

Cost (measured, ``benchmarks/certify_bench.py --per-check``, which times each stage against a
copy of older code in the same run): ``GaitCertificate.wall_time_s``, 2-5 s of CPU per gait,
about 60 % of it the 40 steps at 1 kHz (the simulated robot's own code, kept as it is), the rest
the 30 + 10 simulated steps of (1) and (2). What keeps it there: one integration serves (1),
(2)'s fixed point and (4)'s simulated figures; (2)'s finite-difference steps keep no dense
output and sample no extrema; the closed loop's right-hand side is one linear solve and is
remembered within a step (:class:`.simulate.BezierController`); the replays advance the robot
without building the frames it would stream (:meth:`shared.robot_sim.AmberSim.advance`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from services.optimizer_worker import certify_checks as cc
from services.optimizer_worker import simulate as sim
from services.optimizer_worker import verify
from services.optimizer_worker.impact import impact_map
from shared import robot_numerics as rn
from shared.errors import InputError
from shared.physical_rules import RULES, PhysicalRules
from shared.robot_model import NQ, AmberParams
from shared.robot_sim import AmberSim, SimOptions
from shared.schemas.bridge import EVENT_END, ControllerGains, GaitCommand, Perturbation
from shared.schemas.gait import (
    CertificateCheck,
    GaitCertificate,
    GaitResult,
    SolverOptions,
    Stability,
)

FloatArray = npt.NDArray[np.float64]

#: Slack on ``|f_x| / f_z <= mu_design`` for the NLP's constraint tolerance (1e-6 N on forces of
#: tens of newtons) [-].
FRICTION_TOLERANCE = 1e-4
#: Slack on the smallest normal force [N].
FORCE_TOLERANCE_N = 1e-3
_OUT_OF_TIME = "not run: the solve's wall-time budget ran out"


@dataclass(frozen=True)
class CertifyOptions:
    """What the certificate asks (defaults: issue 9's acceptance).

    Attributes:
        drift_steps: forward-simulated steps of the drift check.
        drift_tolerance: largest relative drift of step time, velocity, step length [-].
        clearance_samples: phases of the dense toe-height check (at least 200).
        clearance_end_margin: the toe-height minimum is taken over ``[m, 1 - m]`` [-].
        clearance_tolerance_m: allowed sag below the clearance profile between collocation
            points [m].
        timing_offset_s: touchdown-timing offset of the early/late impact [s].
        robot_sim_steps: steps of the nominal 1 kHz replay.
        perturbed_steps: steps of the pushed and the jittered replays.
        push_force_n: the push [N] (forward), push_duration_s its duration [s].
        push_start_step: the push starts this many nominal step times into the trial.
        jitter_s: the replay's touchdown jitter [s]; jitter_seed its seed.
    """

    drift_steps: int = 30
    drift_tolerance: float = 0.01
    clearance_samples: int = 400
    clearance_end_margin: float = 0.1
    clearance_tolerance_m: float = 5e-4
    timing_offset_s: float = 1e-3
    robot_sim_steps: int = 20
    perturbed_steps: int = 10
    push_force_n: float = 20.0
    push_duration_s: float = 0.1
    push_start_step: float = 2.0
    jitter_s: float = 1e-3
    jitter_seed: int = 0


@dataclass(frozen=True)
class ReplayOutcome:
    """One 1 kHz replay: steps walked, fall reason, smallest hip height [m]."""

    steps: int
    fell: bool
    reason: str
    min_hip_height_m: float


def replay(
    result: GaitResult,
    params: AmberParams,
    *,
    n_steps: int,
    epsilon: float,
    perturbations: list[Perturbation] | None = None,
    sim_options: SimOptions | None = None,
) -> ReplayOutcome:
    """Walk the gait ``n_steps`` in the 1 kHz robot simulator (the simulated robot's core).

    A gait the robot protocol refuses (outside the physical envelope of a gait command) walks
    0 steps, with the validation error as its reason.
    """
    try:
        command = GaitCommand(
            trial_id="certificate", model_id=result.model_id, **result.gait_fields(),
            gains=ControllerGains(epsilon=epsilon), n_steps=n_steps,
            perturbations=perturbations or [],
        )
    except (ValidationError, InputError) as exc:
        return ReplayOutcome(0, True, f"not a valid gait command: {exc}"[:300], float("nan"))
    robot = AmberSim(params, options=sim_options)
    state = robot.load(command)
    max_frames = int(n_steps * 3.0 * result.step_time_s * robot.options.control_rate_hz) + 1000
    min_hip = rn.hip_height_m(state.q, params)
    s = robot.state
    assert s is not None
    for _ in range(max_frames):
        events = robot.advance()  # the frames the robot would stream, without building them
        min_hip = min(min_hip, rn.hip_height_m(s.q, params))
        if events & EVENT_END:
            break
    reason = s.fall_reason if s.fallen else ("" if s.steps >= n_steps else "trial did not end")
    return ReplayOutcome(s.steps, s.fallen, reason, min_hip)


def _impact_use(biped: sim.PinnedBiped, x_minus: FloatArray) -> float:
    """``|F_x| / F_z`` of the impact at pre-impact state ``x_minus`` (inf if ``F_z <= 0``)."""
    imp = impact_map(biped.model, biped.data, x_minus[:NQ], x_minus[NQ:])
    fx, fz = float(imp.impulse_ns[0]), float(imp.impulse_ns[1])
    return abs(fx) / fz if fz > 0 else float("inf")


def certify_gait(
    result: GaitResult,
    params: AmberParams,
    *,
    options: SolverOptions,
    mu_design: float | None = None,
    config: CertifyOptions | None = None,
    rules: PhysicalRules = RULES,
    deadline: float | None = None,
) -> tuple[GaitCertificate, Stability]:
    """Certify one gait (see the module docstring for each check).

    Args:
        result: the gait (an optimizer result, or a released gait from
            :func:`.verify.result_from_released`).
        params: the robot model the gait was solved for.
        options: the solve's options (epsilon, clearance profile, normal force).
        mu_design: the design friction coefficient (None: ``options.mu_design`` or the rules'
            fraction of ``mu``).
        config: what is asked (:class:`CertifyOptions`).
        rules: the physical rules (design hip height).
        deadline: ``time.perf_counter()`` past which no further simulation is started (the
            solve's wall-time budget; the Celery task's hard limit lies beyond it): a check not
            run fails with "not run: out of time". None: no limit.

    Returns:
        The certificate and the Poincare stability it computed (the solver reports it in
        ``GaitResult.stability``).
    """
    cfg = config or CertifyOptions()
    t0 = time.perf_counter()
    mu = params.friction_coefficient
    mu_d = float(
        mu_design if mu_design is not None
        else options.mu_design if options.mu_design is not None
        else rules.mu_design(params)
    )
    biped = sim.PinnedBiped(params)
    ctrl = sim.BezierController(
        biped, result.alpha, result.theta_plus, result.theta_minus, epsilon=options.epsilon
    )
    T = result.step_time_s

    # (1) drift over drift_steps, with the Poincare integrator so that (2) can reuse the steps
    report, walk = verify.simulate_gait(
        result, params, n_steps=cfg.drift_steps, controller=ctrl,
        integrator=verify.POINCARE_INTEGRATOR,
    )
    done = [s for s in walk.steps if not s.fell and s.x_plus is not None]
    walked = f"{report.n_completed}/{cfg.drift_steps} steps"
    fell = f"; fell: {report.fall_reason}" if report.fell else ""

    def drift(value: float) -> CertificateCheck:
        v = value if not report.fell else float("nan")
        return CertificateCheck.of(v, "<=", cfg.drift_tolerance, "-", f"{walked}{fell}")

    def out_of_time() -> bool:
        return deadline is not None and time.perf_counter() > deadline

    # (2) Poincare, along the walk's post-impact states
    stability: Stability
    if out_of_time():
        stability = Stability(eigenvalues_abs=[], max_abs_eigenvalue=None, stable=False,
                              message=_OUT_OF_TIME)
    else:
        try:
            stability = verify.stability_of(
                ctrl, result.x0, nominal_step_time_s=T,
                walked=[s.x_plus for s in done if s.x_plus is not None],
            )
        except (InputError, np.linalg.LinAlgError) as exc:
            stability = Stability(eigenvalues_abs=[], max_abs_eigenvalue=None, stable=False,
                                  message=f"return map failed: {exc}")
    poincare = CertificateCheck.of(stability.max_abs_eigenvalue, "<", 1.0, "-",
                                   stability.message)

    # (3) dense toe height of the final Bezier gait
    clear = cc.dense_swing_clearance(
        result, params, options=options, n_samples=cfg.clearance_samples,
        end_margin=cfg.clearance_end_margin, model=biped.model,
    )
    toe = CertificateCheck.of(
        clear.min_height_m, ">", 0.0, "m",
        f"{cfg.clearance_samples} samples, tau in [{cfg.clearance_end_margin:g}, "
        f"{1 - cfg.clearance_end_margin:g}], minimum at tau = {clear.min_height_tau:.3f}",
    )
    profile = CertificateCheck.of(
        clear.min_margin_m, ">=", -cfg.clearance_tolerance_m, "m",
        f"profile peak {clear.peak_m:.4f} m, minimum at tau = {clear.min_margin_tau:.3f}",
    )

    # (4) friction and normal force: trajectory (if any) and the simulated walk
    sim_stance = max((s.max_friction_ratio for s in walk.steps), default=float("nan"))
    sim_impact = max((s.impulse_friction_ratio for s in done), default=float("nan"))
    sim_fz = min((s.min_normal_force_n for s in walk.steps), default=float("nan"))
    if result.trajectory is not None:
        source = "trajectory+simulation"
        use = cc.friction_use(result)
        stance_v, fz_v = use.max_stance_ratio, use.min_normal_force_n
        impact_v = _impact_use(biped, np.asarray(result.trajectory.x_minus, dtype=float))
        origin = "returned trajectory"
    else:
        source = "simulation"
        stance_v, impact_v, fz_v = sim_stance, sim_impact, sim_fz
        origin = "simulated walk"
    design = f"mu_design = {mu_d:.3g}, mu = {mu:.3g}"
    stance = CertificateCheck.of(
        stance_v, "<=", mu_d + FRICTION_TOLERANCE, "-",
        f"{origin}; simulated walk {sim_stance:.4f}; margin to mu {mu - stance_v:.4f}; {design}",
    )
    impact = CertificateCheck.of(
        impact_v, "<=", mu_d + FRICTION_TOLERANCE, "-",
        f"{origin}; simulated walk {sim_impact:.4f}; margin to mu {mu - impact_v:.4f}; {design}",
    )
    normal = CertificateCheck.of(
        fz_v, ">=", options.min_normal_force_n - FORCE_TOLERANCE_N, "N",
        f"{origin}; simulated walk {sim_fz:.2f} N",
    )

    # (5) touchdown timing: the simulated touchdown moved -/+ timing_offset_s
    ms = f"{1e3 * cfg.timing_offset_s:g} ms"
    early_v = late_v = float("nan")
    timing_note = "the walk fell before its first touchdown"
    if done and done[0].x_minus is not None:
        x_minus = np.asarray(done[0].x_minus, dtype=float)
        try:
            early_v = _impact_use(biped, sim.closed_loop_flow(ctrl, x_minus, -cfg.timing_offset_s))
            late_v = _impact_use(biped, sim.closed_loop_flow(ctrl, x_minus, cfg.timing_offset_s))
            timing_note = f"at touchdown {done[0].impulse_friction_ratio:.4f}"
        except InputError as exc:
            timing_note = str(exc)
    early = CertificateCheck.of(early_v, "<=", mu, "-", f"touchdown {ms} early; {timing_note}")
    late = CertificateCheck.of(late_v, "<=", mu, "-", f"touchdown {ms} late; {timing_note}")

    # (6, 7) the 1 kHz robot simulator
    not_run = ReplayOutcome(0, True, _OUT_OF_TIME, float("nan"))
    nominal = not_run if out_of_time() else replay(
        result, params, n_steps=cfg.robot_sim_steps, epsilon=options.epsilon
    )
    push = Perturbation(kind="push", start_s=cfg.push_start_step * T,
                        duration_s=cfg.push_duration_s, force_n=cfg.push_force_n)
    pushed = not_run if out_of_time() else replay(
        result, params, n_steps=cfg.perturbed_steps, epsilon=options.epsilon,
        perturbations=[push],
    )
    jittered = not_run if out_of_time() else replay(
        result, params, n_steps=cfg.perturbed_steps, epsilon=options.epsilon,
        sim_options=SimOptions(touchdown_jitter_s=cfg.jitter_s, jitter_seed=cfg.jitter_seed),
    )

    def walked_check(out: ReplayOutcome, n: int, what: str) -> CertificateCheck:
        return CertificateCheck.of(float(out.steps), ">=", float(n), "steps",
                                   f"{what}; {out.reason}" if out.reason else what)

    hip = CertificateCheck.of(
        nominal.min_hip_height_m, ">=", rules.min_design_hip_height_m, "m",
        f"nominal 1 kHz replay; the simulator's fall rule is {rules.min_hip_height_m:g} m",
    )
    fields = {
        "drift_step_time": drift(report.step_time_rel_error_max),
        "drift_velocity": drift(report.velocity_rel_error_max),
        "drift_step_length": drift(report.step_length_rel_error_max),
        "poincare_max_abs_eigenvalue": poincare,
        "min_swing_toe_height_m": toe,
        "clearance_profile_margin_m": profile,
        "max_stance_friction_use": stance,
        "impact_friction_use": impact,
        "min_normal_force_n": normal,
        "impact_friction_use_early": early,
        "impact_friction_use_late": late,
        "min_hip_height_m": hip,
        "robot_sim_nominal_steps": walked_check(nominal, cfg.robot_sim_steps, "nominal"),
        "robot_sim_push_steps": walked_check(
            pushed, cfg.perturbed_steps,
            f"{cfg.push_force_n:g} N for {cfg.push_duration_s:g} s from step "
            f"{cfg.push_start_step:g}",
        ),
        "robot_sim_jitter_steps": walked_check(
            jittered, cfg.perturbed_steps,
            f"touchdown jitter +-{1e3 * cfg.jitter_s:g} ms, seed {cfg.jitter_seed}",
        ),
    }
    failures = [_reason(name, check) for name, check in fields.items() if not check.passed]
    certificate = GaitCertificate(
        certified=not failures,
        failures=failures,
        mu=mu,
        mu_design=mu_d,
        drift_steps=cfg.drift_steps,
        eigenvalues_abs=stability.eigenvalues_abs,
        force_source=source,  # type: ignore[arg-type]
        wall_time_s=time.perf_counter() - t0,
        **fields,
    )
    return certificate, stability


def _reason(name: str, check: CertificateCheck) -> str:
    value = "not computed" if check.value is None else f"{check.value:.4g}"
    why = f" ({check.detail})" if check.detail else ""
    return f"{name}: {value} {check.unit} not {check.relation} {check.threshold:.4g}{why}"[:300]


def failed_for_time_only(certificate: GaitCertificate) -> bool:
    """Whether the certificate failed only on checks that were not run for lack of time (the
    solve's budget ran out): a time-out, not evidence against the gait."""
    failed = [c for c in certificate.checks().values() if not c.passed]
    return bool(failed) and all(_OUT_OF_TIME in (c.detail or "") for c in failed)


def drift_failed(certificate: GaitCertificate) -> bool:
    """Whether the certificate failed (also) on the forward-simulation drift."""
    return not all(
        c.passed
        for c in (
            certificate.drift_step_time, certificate.drift_velocity, certificate.drift_step_length
        )
    )
