"""Wire schemas of a gait solve: the request a worker takes and the result it returns.

Conventions (shared with the robot bridge and the simulated controller):

* State ``x = [q; v]`` (14) with ``q`` in :data:`shared.robot_model.JOINT_NAMES` order. At
  ``x0`` (post-impact) the **right** leg is the stance leg, its toe at the origin.
* ``alpha`` is ``(4, 6)``: row ``i`` is the 5th-order Bezier polynomial of actuated joint
  ``q[3 + i]`` (left hip, left knee, right hip, right knee), columns ``alpha_0 .. alpha_5``.
* Phase ``tau = (theta(q) - theta_plus) / (theta_minus - theta_plus)`` with
  ``theta = c q`` (:meth:`shared.robot_model.AmberParams.phase_coefficients`).
"""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from shared.bezier import BezierGait
from shared.physical_rules import RULES

SCHEMA_VERSION = 1
#: ``GaitResult.status`` of a converged solve that failed its certificate (``success=False``).
UNCERTIFIED_STATUS = "Uncertified"
#: ``GaitResult.status`` of a solve stopped by its time budget (IPOPT's own names; the solver
#: reports a stop of its iteration callback past the budget as the first). Such a result has
#: ``timed_out=True``: it says nothing about the action, only about the worker's time.
TIMEOUT_STATUSES = frozenset({"Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded"})
#: Start of the error of a solve that gave no result for lack of time (Celery's hard time
#: limit, a batch timeout): see :func:`solve_timed_out`.
TIMED_OUT_ERROR_PREFIX = "timed out: "

Vector5 = Annotated[list[float], Field(min_length=5, max_length=5)]
Vector14 = Annotated[list[float], Field(min_length=14, max_length=14)]


class SolverOptions(BaseModel):
    """Knobs of the HZD gait NLP and of IPOPT. Hashed into cache keys."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_nodes: Annotated[int, Field(ge=5, le=200)] = 16
    scheme: Literal["hermite_simpson", "trapezoidal"] = "hermite_simpson"
    tol: Annotated[float, Field(gt=0)] = 1e-6
    constr_viol_tol: Annotated[float, Field(gt=0)] = 1e-6
    max_iter: Annotated[int, Field(ge=1)] = 500
    max_wall_time_s: Annotated[float, Field(gt=0)] = 120.0
    #: Half-widths delta of the essential constraints a - delta <= p(X) <= a + delta, project
    #: order. The paper's code: +-0.005 on velocity, impact velocity and step length; tau_c is
    #: where the clearance is enforced (exact), the clearance is a lower bound (delta unused).
    delta: Vector5 = Field(default_factory=lambda: [0.005, 0.0, 0.0, 0.005, 0.005])
    epsilon: Annotated[float, Field(gt=0)] = 15.0
    step_time_bounds_s: tuple[float, float] = (0.3, 1.4)
    #: Smallest stance normal force [N] (:data:`shared.physical_rules.RULES`).
    min_normal_force_n: Annotated[float, Field(ge=0)] = RULES.min_normal_force_n
    #: Design friction coefficient of the stance force and the impact impulse,
    #: ``|f_x| <= mu_design f_z`` at every collocation point and at impact. None: 0.8 times the
    #: model's ``mu`` (``AmberParams.friction_coefficient``); a value above ``mu`` is refused.
    mu_design: Annotated[float, Field(gt=0)] | None = None
    #: Peak ``c`` [m] of the swing-toe clearance profile ``h(tau) >= c 4 tau (1 - tau)``
    #: enforced at every interior collocation point (capped by the clearance target); 0: only
    #: ``h >= 0``.
    swing_clearance_m: Annotated[float, Field(ge=0, le=0.05)] = RULES.swing_clearance_m
    #: Node count of the finer mesh for slow steps (None: always ``n_nodes``), used when the
    #: mesh interval ``T / (n_nodes - 1)`` would exceed ``max_mesh_interval_s``.
    fine_n_nodes: Annotated[int, Field(ge=5, le=200)] | None = 24
    #: 65 ms: T <= 0.975 s on 16 nodes (measured drift over 30 steps <= 0.6 % at 69 ms).
    max_mesh_interval_s: Annotated[float, Field(gt=0)] = 0.065
    print_level: Annotated[int, Field(ge=0, le=12)] = 0
    #: Linearize the closed-loop Poincare map of every solved gait (forward simulation, ~1 s)
    #: and report it in ``GaitResult.stability``; a gait with max |lambda| >= 1 is unstable.
    #: With ``certify`` on, the certificate computes it (on its own drift walk) either way.
    poincare_stability: bool = True
    #: Certify every converged gait before calling it a success (:class:`GaitCertificate`,
    #: ``services.optimizer_worker.certify``: 30-step drift, Poincare eigenvalues, dense toe
    #: height, friction and touchdown-timing margins, 1 kHz robot-simulator replays; a few
    #: seconds per gait). False only on purpose (benchmarks of the bare NLP): an uncertified
    #: success is refused by the experiment service unless an operator overrides it.
    certify: bool = True

    def options_hash(self) -> str:
        """Stable hash of every option that changes the solution (print level excluded)."""
        data = self.model_dump(mode="json", exclude={"print_level", "max_wall_time_s"})
        blob = json.dumps(data, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


class WarmStart(BaseModel):
    """A previous solution of the same NLP (same model id, same options hash)."""

    model_config = ConfigDict(extra="forbid")

    x: list[float]
    lam_g: list[float] | None = None
    lam_x: list[float] | None = None


class GaitRequest(BaseModel):
    """Task argument of ``solve_gait``."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.gait_request"] = "gaitpref.gait_request"
    schema_version: Literal[1] = 1
    action: Vector5
    options: SolverOptions = Field(default_factory=SolverOptions)
    #: Cache key of a solution to warm-start from (the worker fetches it); None = cold or auto.
    warm_start_id: str | None = None
    request_id: str | None = None


class EssentialValues(BaseModel):
    """The achieved essential-constraint values p(X), project order."""

    model_config = ConfigDict(extra="forbid")

    velocity_mps: float
    clearance_tau: float
    min_clearance_m: float
    impact_velocity_mps: float
    step_length_m: float

    def as_list(self) -> list[float]:
        return [
            self.velocity_mps,
            self.clearance_tau,
            self.min_clearance_m,
            self.impact_velocity_mps,
            self.step_length_m,
        ]


class Stability(BaseModel):
    """Eigenvalues of the numerically linearized Poincare map of the closed-loop gait."""

    model_config = ConfigDict(extra="forbid")

    eigenvalues_abs: list[float]
    #: None when the return map could not be linearized (a perturbed step fell).
    max_abs_eigenvalue: float | None
    stable: bool
    wall_time_s: float = 0.0
    message: str = ""


Relation = Literal["<", "<=", ">", ">="]


class CertificateCheck(BaseModel):
    """One figure of a :class:`GaitCertificate` with its threshold and whether it passed.

    ``passed`` is ``value <relation> threshold``; a figure that could not be computed (the
    simulation fell before it) is ``value=None`` and fails.
    """

    model_config = ConfigDict(extra="forbid")

    value: float | None
    relation: Relation
    threshold: float
    unit: str
    passed: bool
    detail: str = ""

    @classmethod
    def of(
        cls, value: float | None, relation: Relation, threshold: float, unit: str,
        detail: str = "",
    ) -> CertificateCheck:
        """The check of ``value`` against ``threshold`` (None or NaN fails)."""
        ok = False
        if value is not None and np.isfinite(value):
            ok = {
                "<": value < threshold, "<=": value <= threshold,
                ">": value > threshold, ">=": value >= threshold,
            }[relation]
        v = None if value is None or not np.isfinite(value) else float(value)
        return cls(value=v, relation=relation, threshold=float(threshold), unit=unit,
                   passed=bool(ok), detail=detail)


class GaitCertificate(BaseModel):
    """The checks a gait passes before it is called a success (or sent to a robot).

    Built by ``services.optimizer_worker.certify.certify_gait`` from the gait alone (its
    Bezier virtual constraints, ``x0`` and, for an optimizer gait, its returned trajectory),
    never from the NLP's own constraint values. Friction "use" is ``|f_x| / f_z``.
    """

    model_config = ConfigDict(extra="forbid")

    #: Every check passed.
    certified: bool
    #: One reason per failed check (``"<name>: <value> <unit> not <relation> <threshold>"``).
    failures: list[str]
    #: Friction coefficient of the ground ``mu`` and the design coefficient ``mu_design`` [-].
    mu: float
    mu_design: float
    #: Forward-simulated steps of the drift check.
    drift_steps: int
    #: Relative drift of step time, velocity and step length over ``drift_steps`` (worst step).
    drift_step_time: CertificateCheck
    drift_velocity: CertificateCheck
    drift_step_length: CertificateCheck
    #: Leading ``|lambda|`` of the Poincare map (the solver's :class:`Stability`).
    poincare_max_abs_eigenvalue: CertificateCheck
    eigenvalues_abs: list[float]
    #: Dense minimum swing-toe height of the final Bezier gait away from lift-off/touchdown [m].
    min_swing_toe_height_m: CertificateCheck
    #: Dense minimum of ``height - clearance profile`` over the swing [m].
    clearance_profile_margin_m: CertificateCheck
    #: Largest ``|f_x| / f_z`` of the stance force and of the impact impulse (``<= mu_design``).
    max_stance_friction_use: CertificateCheck
    impact_friction_use: CertificateCheck
    #: Smallest stance normal force [N].
    min_normal_force_n: CertificateCheck
    #: Impact impulse ``|F_x| / F_z`` of a touchdown 1 ms early / late (``<= mu``: in the cone).
    impact_friction_use_early: CertificateCheck
    impact_friction_use_late: CertificateCheck
    #: Smallest hip height along the step against the robot simulator's fall rule [m].
    min_hip_height_m: CertificateCheck
    #: Steps walked in the 1 kHz robot simulator: nominal, after a push, with touchdown jitter.
    robot_sim_nominal_steps: CertificateCheck
    robot_sim_push_steps: CertificateCheck
    robot_sim_jitter_steps: CertificateCheck
    #: Where the friction and force figures come from: the returned trajectory and the
    #: simulated walk, or the simulated walk only (a released gait carries no trajectory).
    force_source: Literal["trajectory+simulation", "simulation"]
    wall_time_s: float = 0.0

    def checks(self) -> dict[str, CertificateCheck]:
        """Every check by name, in field order."""
        return {
            name: value for name, value in self if isinstance(value, CertificateCheck)
        }


class GaitTrajectory(BaseModel):
    """The solved step at every collocation point (K points, mesh and midpoints in time order).

    Enough to re-evaluate every NLP constraint independently and to warm-start a neighbour.
    """

    model_config = ConfigDict(extra="forbid")

    t_s: list[float]
    #: ``(K, 7)`` positions, velocities, accelerations.
    q: list[list[float]]
    v: list[list[float]]
    a: list[list[float]]
    #: ``(K, 4)`` joint torques of the actuated joints in q order [N m].
    u_nm: list[list[float]]
    #: ``(K, 2)`` stance-toe contact force ``[f_x, f_z]`` in the world frame [N].
    contact_force_n: list[list[float]]
    #: Pre-impact state ``x(T)`` (14) and the swing-toe impact impulse ``[F_x, F_z]`` [N s].
    x_minus: Vector14
    impact_impulse_ns: Annotated[list[float], Field(min_length=2, max_length=2)]


class BezierGaitFields(BaseModel):
    """The wire fields of a :class:`shared.bezier.BezierGait`, shared by every schema that
    carries a gait (:class:`GaitResult`, :class:`shared.schemas.bridge.GaitCommand`)."""

    model_config = ConfigDict(extra="forbid")

    alpha: Annotated[list[list[float]], Field(min_length=4, max_length=4)]
    step_time_s: float
    theta_plus: float
    theta_minus: float
    x0: Vector14

    @field_validator("alpha")
    @classmethod
    def _alpha_shape(cls, v: list[list[float]]) -> list[list[float]]:
        if any(len(row) != 6 for row in v):
            raise ValueError("alpha must be 4 rows of 6 Bezier coefficients (alpha_0..alpha_5)")
        return v

    @classmethod
    def gait_field_names(cls) -> set[str]:
        """Names of the gait fields (to copy a gait between schemas without listing them)."""
        return set(BezierGaitFields.model_fields)

    def gait_fields(self) -> dict[str, Any]:
        """The gait fields of this message as a dict (JSON-ready)."""
        return self.model_dump(include=self.gait_field_names())

    def bezier_gait(self) -> BezierGait:
        """The gait as a :class:`shared.bezier.BezierGait` (arrays, validated).

        Raises:
            InputError: if the fields do not form a runnable gait (non-finite, empty phase range).
        """
        return BezierGait(
            alpha=np.asarray(self.alpha, dtype=float),
            theta_plus=self.theta_plus,
            theta_minus=self.theta_minus,
            x0=np.asarray(self.x0, dtype=float),
            step_time_s=self.step_time_s,
        )


class GaitResult(BezierGaitFields):
    """Result of one gait solve. ``success=False`` is a result, never an exception.

    The gait itself (alpha, phase range, x0, step time) is :class:`BezierGaitFields`.
    """

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.gait_result"] = "gaitpref.gait_result"
    schema_version: Literal[1] = 1
    model_id: str
    options_hash: str
    action: Vector5
    success: bool
    status: str
    message: str
    iterations: int
    #: Wall and CPU seconds of the IPOPT runs (all attempts); ``wall / cpu`` is the slowdown
    #: the worker ran at (one thread: its share of a core is ``cpu / wall``). None: not measured.
    wall_time_s: float
    cpu_time_s: float | None = None
    max_violation: float
    essential: EssentialValues
    mcot: float
    peak_torque_nm: float
    min_normal_force_n: float
    max_friction_ratio: float
    trajectory: GaitTrajectory | None = None
    stability: Stability | None = None
    #: The checks of the solved gait (None: not certified, ``SolverOptions.certify=False`` or
    #: the solve did not converge). With certification on, ``success`` implies ``certified``.
    certificate: GaitCertificate | None = None
    warm_started: bool = False
    warm_start: WarmStart | None = None
    #: Served from the gait cache (no solve), set by the optimizer workers.
    cache_hit: bool = False
    #: Cache id of the gait this solve was warm-started from (None = cold).
    warm_start_id: str | None = None
    request_id: str | None = None
    #: The solve failed only because its time budget ran out (IPOPT stopped at
    #: :data:`TIMEOUT_STATUSES`, or the certificate's checks were not run for lack of time):
    #: not a data point against the action; a learner leaves it out and may ask again.
    timed_out: bool = False


def solve_timed_out(result: GaitResult | None, error: str | None = None) -> bool:
    """Whether a solve failed only for lack of time: its ``result.timed_out``, or no result and
    an ``error`` starting with :data:`TIMED_OUT_ERROR_PREFIX`. Such a gait is no data point
    against its action (a learner leaves it out of ``failed``)."""
    if result is not None:
        return result.timed_out and not result.success
    return error is not None and error.startswith(TIMED_OUT_ERROR_PREFIX)
