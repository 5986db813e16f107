"""Wire schemas of the robot bridge: every zenoh payload between learner, bridge and controller.

Key expressions are in :mod:`shared.keys` (``gaitpref/robots/<robot_id>/<leaf>``). Every JSON
payload carries ``schema_name`` and ``schema_version``; the JSON schemas are printed by
``python -m services.robot_bridge.schema_dump``.

Conventions are those of :mod:`shared.schemas.gait`: ``x = [q; v]`` (14) in
:data:`shared.robot_model.JOINT_NAMES` order, the right leg in stance at ``x0``, ``alpha``
``(4, 6)`` with rows = actuated joints in q order (left hip, left knee, right hip, right knee)
and phase ``tau = (c q - theta_plus) / (theta_minus - theta_plus)``.

Telemetry is binary (JSON of 1000 frames/s with 14-state floats is ~0.5 MB/s of text and costs
more CPU to encode than the robot's control loop). One ``robot/telemetry`` message is a batch of
``n`` consecutive 1 kHz frames, all little-endian, in this order::

    header  struct "<4sHHQIH" (22 bytes)
            magic      4s   b"GPTM"
            version    u16  1
            frame_size u16  150 (bytes per frame, a consistency check)
            seq0       u64  index of the first frame in the trial (0, 1, ... without gaps)
            n          u32  frames in this batch (>= 1)
            id_len     u16  length of the UTF-8 trial id that follows
    trial_id  id_len bytes, UTF-8
    t_s       f64[n]      controller time since trial start [s]
    q         f64[n, 7]   joint positions, row-major [m, rad]
    v         f64[n, 7]   joint velocities [m/s, rad/s]
    u_nm      f32[n, 4]   actuated joint torques, q order [N m]
    tau       f32[n]      phase variable of the gait [-]
    belt_mps  f32[n]      treadmill belt speed (ground moves by -belt along x) [m/s]
    push_n    f32[n]      external horizontal push on the torso [N]
    stance    u8[n]       0 = right leg in stance, 1 = left leg
    events    u8[n]       bit flags: 1 = STEP (impact at the end of this frame: the frame holds
                          the post-impact state), 2 = FALL, 4 = END (last frame of the trial)
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from shared import bezier
from shared.errors import InputError
from shared.robot_model import ACTUATED, JOINT_NAMES, AmberParams
from shared.schemas.gait import UNCERTIFIED_STATUS, BezierGaitFields

if TYPE_CHECKING:
    from shared.schemas.gait import GaitResult

BRIDGE_SCHEMA_VERSION = 1

# ---- physical envelope of a trial ---------------------------------------------------------------
# Every bound below is checked when a message is parsed, so an absurd command is refused by the
# bridge *and* by the controller (defence in depth) before anything moves. Each bound is
# documented with its reason in README.md, "Bridge protocol" / "Physical envelope".

#: Longest free-text reason (stop/estop, refusal, fall, error) [characters]; a longer one is
#: refused on input and clipped by the services that write their own (:func:`clip_reason`).
MAX_REASON_CHARS = 500
#: Longest trial, whichever ends first: 2000 steps (an experiment trial is 10) or 600 s.
MAX_TRIAL_STEPS = 2000
MAX_TRIAL_DURATION_S = 600.0
#: A joint angle of the desired outputs may pass a hardware joint limit by at most this much
#: [rad] (~3 deg): the optimizer enforces the limits at its collocation points only, so the
#: Bezier curve may overshoot slightly between them; the converged released gaits stay >= 0.05 rad
#: inside.
JOINT_LIMIT_TOLERANCE_RAD = 0.05
#: Bezier coefficients lie in the optimizer's box ``[-pi, pi]`` [rad] (interior coefficients of
#: a curve that stays within the joint limits may themselves lie outside them).
ALPHA_BOUND_RAD = float(np.pi)
#: Phase samples at which the desired output curve is checked against the joint limits.
_ALPHA_CHECK_TAU = np.linspace(0.0, 1.0, 101)
#: ``x0`` envelope, the optimizer's generous boxes (services/optimizer_worker/collocation.py):
#: base x within +-2 m, base z in [0.5, 2] m, pitch within +-1 rad, base velocities within
#: +-3 m/s (rad/s for the pitch), actuated joint velocities within
#: ``AmberParams.joint_velocity_limit_radps`` (10 rad/s), each with 1 % slack.
X0_BASE_X_BOUND_M = 2.0
X0_BASE_Z_RANGE_M = (0.5, 2.0)
X0_PITCH_BOUND_RAD = 1.0
X0_BASE_VELOCITY_BOUND = 3.0
_X0_SLACK = 1.01
#: ``theta = c q`` is the forward hip position [m]: within +-5 m, and the phase range
#: ``|theta_minus - theta_plus|`` at least 1 mm (a step of the action space is >= 0.1 m).
THETA_BOUND_M = 5.0
MIN_PHASE_RANGE_M = 1e-3
#: Push: |force| <= 200 N (about the robot's weight, 212 N: a stronger push is a blow, not a
#: perturbation a gait is judged on) for at most 1 s (about two steps).
MAX_PUSH_FORCE_N = 200.0
MAX_PUSH_DURATION_S = 1.0
#: Treadmill belt speed: |speed| <= 2 m/s (over three times the fastest gait of the action
#: space, 0.6 m/s; a lab treadmill for a 1 m biped).
MAX_TREADMILL_SPEED_MPS = 2.0
MAX_PERTURBATIONS = 32
#: Gains: kp <= 10000 N m/rad and kd <= 1000 N m s/rad (a 0.01 rad or 0.1 rad/s error then
#: asks for at most the 100 N m torque limit); epsilon in (0, 200] [1/s].
MAX_KP_NM_PER_RAD = 10000.0
MAX_KD_NMS_PER_RAD = 1000.0

Reason = Annotated[str, Field(max_length=MAX_REASON_CHARS)]
#: The first bytes of a rejected payload (their ``repr``), for the log: at most 1 kB.
PayloadExcerpt = Annotated[str, Field(max_length=1024)]
#: A finite float (pydantic accepts inf and NaN in a plain float field).
Finite = Annotated[float, Field(allow_inf_nan=False)]

Vector14 = Annotated[list[Finite], Field(min_length=14, max_length=14)]
TrialId = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:\-]+$")]


def payload_excerpt(payload: bytes, n_bytes: int = 200) -> str:
    """The :data:`PayloadExcerpt` of ``payload``: the ``repr`` of its first ``n_bytes``."""
    return repr(payload[:n_bytes])


def clip_reason(text: str, limit: int = MAX_REASON_CHARS) -> str:
    """``text`` cut to at most ``limit`` characters (an ellipsis marks a cut), for reasons a
    service writes itself from foreign text (exception messages, payload excerpts) and for logs."""
    if len(text) <= limit:
        return text
    return text[: limit - 1] + "\u2026"


#: ``(len(_ALPHA_CHECK_TAU), 6)`` Bernstein basis values (for the alpha range check).
_ALPHA_BASIS = np.stack(bezier.bernstein(_ALPHA_CHECK_TAU), axis=1)


def check_alpha(alpha: list[list[float]]) -> list[list[float]]:
    """Finiteness and range of ``alpha`` ``(4, 6)`` [rad] (rows = actuated joints in q order;
    its shape is checked first by :class:`shared.schemas.gait.BezierGaitFields`): every
    coefficient within :data:`ALPHA_BOUND_RAD`, and the desired output curve ``b(tau)``, tau in
    [0, 1], within the joint limits of :class:`AmberParams` plus
    :data:`JOINT_LIMIT_TOLERANCE_RAD`.

    Raises:
        ValueError: naming the row, the joint and the fix (pydantic reports it under ``alpha``).
    """
    a = np.asarray(alpha, dtype=float)
    if not np.all(np.isfinite(a)):
        raise ValueError("alpha must be finite: send the solved gait's coefficients")
    if np.max(np.abs(a)) > ALPHA_BOUND_RAD:
        raise ValueError(
            f"alpha has a coefficient of {np.max(np.abs(a)):.3g} rad, outside +-pi: send a "
            "solved gait's coefficients (the optimizer keeps them within +-pi)"
        )
    params = AmberParams()
    lower, upper = params.joint_lower, params.joint_upper
    curve = _ALPHA_BASIS @ a.T  # (n_tau, 4)
    tol = JOINT_LIMIT_TOLERANCE_RAD
    for i, joint in enumerate(ACTUATED):
        lo, hi = float(curve[:, i].min()), float(curve[:, i].max())
        if lo < lower[i] - tol or hi > upper[i] + tol:
            raise ValueError(
                f"alpha row {i} ({JOINT_NAMES[joint]}) asks for {lo:.3f}..{hi:.3f} rad, outside "
                f"the joint limits [{lower[i]}, {upper[i]}] rad (+-{tol} rad): send a gait "
                "solved for this robot (a solve that did not converge is not a gait to run)"
            )
    return alpha


def check_x0(x0: list[float]) -> list[float]:
    """``x0 = [q; v]`` (14) within the envelope above (joint positions within the joint limits
    plus :data:`JOINT_LIMIT_TOLERANCE_RAD`).

    Raises:
        ValueError: naming the coordinate and its bound.
    """
    params = AmberParams()
    s = _X0_SLACK
    bounds: list[tuple[float, float]] = [
        (-X0_BASE_X_BOUND_M * s, X0_BASE_X_BOUND_M * s),
        (X0_BASE_Z_RANGE_M[0] / s, X0_BASE_Z_RANGE_M[1] * s),
        (-X0_PITCH_BOUND_RAD * s, X0_PITCH_BOUND_RAD * s),
    ]
    tol = JOINT_LIMIT_TOLERANCE_RAD
    bounds += [
        (float(lo) - tol, float(hi) + tol)
        for lo, hi in zip(params.joint_lower, params.joint_upper, strict=True)
    ]
    bounds += [(-X0_BASE_VELOCITY_BOUND * s, X0_BASE_VELOCITY_BOUND * s)] * 3
    vlim = params.joint_velocity_limit_radps
    bounds += [(-vlim * s, vlim * s)] * 4
    for i, (x, (lo, hi)) in enumerate(zip(x0, bounds, strict=True)):
        if not lo <= x <= hi:
            name = ("q." if i < 7 else "v.") + JOINT_NAMES[i % 7]
            raise ValueError(
                f"x0[{i}] ({name}) = {x:.6g} is outside [{lo:.4g}, {hi:.4g}]: send the solved "
                "gait's post-impact state"
            )
    return x0


class ControllerGains(BaseModel):
    """Gains of the robot-side Bezier output controller.

    ``io_linearization``: exact input-output linearization with ``y'' = -2 eps y' - eps^2 y``
    (paper Sec. II-A, the optimizer's ``epsilon``). ``pd``: joint-space PD on the outputs plus,
    if ``feedforward``, the model torque of the desired output acceleration (as on hardware).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Literal["io_linearization", "pd"] = "io_linearization"
    epsilon: Annotated[float, Field(gt=0, le=200, allow_inf_nan=False)] = 15.0
    kp_nm_per_rad: Annotated[
        float, Field(ge=0, le=MAX_KP_NM_PER_RAD, allow_inf_nan=False)
    ] = 400.0
    kd_nms_per_rad: Annotated[
        float, Field(ge=0, le=MAX_KD_NMS_PER_RAD, allow_inf_nan=False)
    ] = 4.0
    feedforward: bool = True


class Perturbation(BaseModel):
    """One scheduled perturbation of a trial.

    ``push``: a horizontal force ``force_n`` on the torso from ``start_s`` for ``duration_s``.
    ``treadmill``: the belt speed becomes ``speed_mps`` at ``start_s`` (and stays).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["push", "treadmill"]
    start_s: Annotated[float, Field(ge=0, le=MAX_TRIAL_DURATION_S, allow_inf_nan=False)]
    duration_s: Annotated[
        float, Field(ge=0, le=MAX_PUSH_DURATION_S, allow_inf_nan=False)
    ] = 0.1
    force_n: Annotated[
        float, Field(ge=-MAX_PUSH_FORCE_N, le=MAX_PUSH_FORCE_N, allow_inf_nan=False)
    ] = 0.0
    speed_mps: Annotated[
        float,
        Field(ge=-MAX_TREADMILL_SPEED_MPS, le=MAX_TREADMILL_SPEED_MPS, allow_inf_nan=False),
    ] = 0.0


class GaitCommand(BezierGaitFields):
    """learner -> bridge -> controller: one gait to run as one trial.

    The gait (alpha, phase range, x0, step time) is :class:`shared.schemas.gait.BezierGaitFields`;
    a command narrows the step time and phase range to what a robot may be asked to run.
    """

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.gait_command"] = "gaitpref.gait_command"
    schema_version: Literal[1] = 1
    trial_id: TrialId
    model_id: str = Field(min_length=1, max_length=128)
    step_time_s: Annotated[float, Field(gt=0, le=5)]
    theta_plus: Annotated[float, Field(ge=-THETA_BOUND_M, le=THETA_BOUND_M, allow_inf_nan=False)]
    theta_minus: Annotated[
        float, Field(ge=-THETA_BOUND_M, le=THETA_BOUND_M, allow_inf_nan=False)
    ]
    gains: ControllerGains = Field(default_factory=ControllerGains)
    #: End the trial after this many steps or this long, whichever comes first (at least one).
    n_steps: Annotated[int, Field(ge=1, le=MAX_TRIAL_STEPS)] | None = None
    duration_s: Annotated[
        float, Field(gt=0, le=MAX_TRIAL_DURATION_S, allow_inf_nan=False)
    ] | None = None
    perturbations: list[Perturbation] = Field(
        default_factory=list, max_length=MAX_PERTURBATIONS
    )
    #: The action that produced the gait (project order) and the cache id, for the record.
    action: Annotated[list[Finite], Field(min_length=5, max_length=5)] | None = None
    gait_id: Annotated[str, Field(max_length=128)] | None = None
    #: Sender's wall clock (``time.time()``) when the command was published [s]; for latency.
    sent_at_unix_s: Finite | None = None

    # Field validators (not model validators), so they hold wherever the gait fields are
    # declared (a shared gait base class included).
    @field_validator("alpha")
    @classmethod
    def _alpha_in_range(cls, v: list[list[float]]) -> list[list[float]]:
        return check_alpha(v)

    @field_validator("x0")
    @classmethod
    def _x0_in_range(cls, v: list[float]) -> list[float]:
        return check_x0(v)

    @model_validator(mode="after")
    def _check(self) -> GaitCommand:
        if self.n_steps is None and self.duration_s is None:
            raise ValueError("set n_steps or duration_s (or both): a trial must end")
        if abs(self.theta_minus - self.theta_plus) < MIN_PHASE_RANGE_M:
            raise ValueError(
                f"theta_minus must differ from theta_plus by at least {MIN_PHASE_RANGE_M} m "
                "(the phase range is empty): send the solved gait's theta_plus and theta_minus"
            )
        return self

    @property
    def alpha_array(self) -> npt.NDArray[np.float64]:
        """``(4, 6)`` Bezier coefficients [rad]."""
        return np.asarray(self.alpha, dtype=float)

    @classmethod
    def from_gait_result(
        cls,
        result: GaitResult,
        *,
        trial_id: str,
        n_steps: int | None = None,
        duration_s: float | None = None,
        gains: ControllerGains | None = None,
        perturbations: list[Perturbation] | None = None,
        gait_id: str | None = None,
        allow_uncertified: bool = False,
    ) -> GaitCommand:
        """Build the command that runs a solved gait.

        ``allow_uncertified``: also run a gait that converged but failed its certificate
        (status ``Uncertified``), on an operator's explicit override.

        Raises:
            InputError: if the solve did not succeed (a failed solve is not a gait to run).
        """
        overridden = allow_uncertified and result.status == UNCERTIFIED_STATUS
        if not result.success and not overridden:
            raise InputError(
                "result.success",
                f"the solve failed ({result.status}: {result.message})",
                "run only gaits with success=True, or re-solve the action",
            )
        return cls(
            trial_id=trial_id,
            model_id=result.model_id,
            **result.gait_fields(),
            gains=gains or ControllerGains(epsilon=15.0),
            n_steps=n_steps,
            duration_s=duration_s,
            perturbations=perturbations or [],
            action=result.action,
            gait_id=gait_id,
        )


class TrialControl(BaseModel):
    """learner -> bridge -> controller: start, stop (finish gracefully) or emergency-stop."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.trial_control"] = "gaitpref.trial_control"
    schema_version: Literal[1] = 1
    trial_id: TrialId | None = None
    command: Literal["start", "stop", "estop"]
    reason: Reason = ""
    sent_at_unix_s: Finite | None = None


def asks_for_estop(payload: bytes) -> bool:
    """Whether a :class:`TrialControl` payload that failed validation still asks for
    ``command: estop`` (a JSON object). The bridge and the controller honour such a request as
    an emergency stop while rejecting the message: fail safe, whatever else is wrong with it."""
    try:
        doc = json.loads(payload)
    except ValueError:
        return False
    return isinstance(doc, dict) and doc.get("command") == "estop"


class BridgeHeartbeat(BaseModel):
    """bridge -> controller: "I supervise trial ``trial_id``", every ``heartbeat_period_s``
    (0.1 s) from the relayed ``start`` until the trial ends. The controller stops a trial whose
    heartbeats are silent for its supervision timeout (0.5 s) on its own clock: wall-clock time
    on a real robot, simulated time on the simulator (see
    :mod:`services.robot_bridge.supervision` and :attr:`RobotInfo.clock`)."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.bridge_heartbeat"] = "gaitpref.bridge_heartbeat"
    schema_version: Literal[1] = 1
    robot_id: str = Field(max_length=64)
    trial_id: TrialId
    #: 0, 1, ... per trial.
    seq: Annotated[int, Field(ge=0)]
    #: The bridge's heartbeat period [s].
    period_s: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)]
    sent_at_unix_s: Finite


TrialStateName = Literal["accepted", "refused", "running", "finished", "aborted"]


class TrialState(BaseModel):
    """bridge -> learner: a transition of a trial (``refused`` and ``aborted`` carry a reason)."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.trial_state"] = "gaitpref.trial_state"
    schema_version: Literal[1] = 1
    robot_id: str
    trial_id: str
    state: TrialStateName
    reason: Reason = ""
    #: ``refused`` because this other trial is running (the learner tells its own earlier trial,
    #: which it adopts or waits for, from a real refusal); None otherwise.
    running_trial_id: str | None = None


RobotStateName = Literal["idle", "loaded", "running", "completed", "fell", "stopped", "estopped"]


class RobotStatus(BaseModel):
    """controller -> bridge: the controller's state on every transition of a trial."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.robot_status"] = "gaitpref.robot_status"
    schema_version: Literal[1] = 1
    robot_id: str
    model_id: str
    trial_id: str | None = None
    state: RobotStateName
    reason: Reason = ""
    t_s: float = 0.0
    steps: int = 0
    frames_sent: int = 0


#: The clock of a controller's time stamps and watchdog (:attr:`RobotInfo.clock`).
RobotClock = Literal["wall", "sim"]


class RobotInfo(BaseModel):
    """controller queryable ``robot/info``: who the robot is and what it runs."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.robot_info"] = "gaitpref.robot_info"
    schema_version: Literal[1] = 1
    robot_id: str
    model_id: str
    simulated: bool
    control_rate_hz: float
    telemetry_encoding: Literal["gaitpref.telemetry/1"] = "gaitpref.telemetry/1"
    frames_per_batch: int
    spring_feet: bool = False
    #: The clock of the controller's time stamps (telemetry and status ``t_s``) and of its
    #: supervision watchdog. ``"wall"`` (a real robot; the value when the field is absent):
    #: real time, so a silence is judged in wall-clock time. ``"sim"``: a simulator's own time,
    #: which stands still while its process is starved of CPU; the bridge then judges a
    #: telemetry silence by the time stamps the robot reports once it resumes (a hung
    #: simulator is still aborted after ``BridgeSettings.stalled_sim_timeout_s``). Optional,
    #: additive (schema version 1 unchanged).
    clock: RobotClock = "wall"
    #: The controller's heartbeat timeout on that clock [s]
    #: (:mod:`services.robot_bridge.supervision`); None = not reported.
    supervision_timeout_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] | None = None


TrialOutcome = Literal["completed", "fell", "stopped", "estopped", "watchdog"]


class TrialSummary(BaseModel):
    """bridge -> learner: one finished trial, computed by the bridge from the telemetry."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.trial_summary"] = "gaitpref.trial_summary"
    schema_version: Literal[1] = 1
    robot_id: str
    model_id: str
    trial_id: str
    outcome: TrialOutcome
    reason: Reason = ""
    #: Walked = ran to its end (steps or duration) without falling and without an abort.
    walked: bool
    fell: bool
    steps_taken: int
    duration_s: float
    #: Torso forward velocity relative to the walking surface (the belt), impacts included [m/s].
    mean_forward_velocity_mps: float
    #: Mechanical cost of transport ``sum |u . dq| dt / (m g d)`` over the trial [-]; None if
    #: the robot did not move forward.
    mcot: float | None
    #: RMS over frames and outputs of ``y = q_act - y_d(tau)`` [rad].
    tracking_error_rms_rad: float
    #: Largest downward swing-toe speed just before an impact [m/s] (positive number).
    peak_impact_velocity_mps: float
    #: None if the trial had no perturbation; else whether it ended without falling.
    perturbations_survived: bool | None = None
    frames_received: int
    frames_lost: int


class TrialQuery(BaseModel):
    """learner -> bridge (``trial/query`` query payload): what became of trial ``trial_id``?"""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.trial_query"] = "gaitpref.trial_query"
    schema_version: Literal[1] = 1
    trial_id: TrialId


#: What a bridge knows of a trial: ``running`` (its gait was accepted: loaded or not, started
#: or not, see ``started``), ``finished`` (ended or aborted: the summary is in the reply) or
#: ``unknown`` (never received, refused, or older than the summaries the bridge keeps).
TrialQueryStatus = Literal["running", "finished", "unknown"]


class TrialQueryReply(BaseModel):
    """bridge -> learner (``trial/query`` reply): the trial's status, and its summary once
    finished. The bridge keeps the last ``MAX_SUMMARIES_KEPT`` summaries (bounded memory)."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.trial_query_reply"] = "gaitpref.trial_query_reply"
    schema_version: Literal[1] = 1
    robot_id: str
    trial_id: str
    status: TrialQueryStatus
    #: The bridge's state of a known trial (``accepted``, ``running``, ``finished``,
    #: ``aborted``); None when unknown.
    state: TrialStateName | None = None
    #: A running trial was started (``start`` relayed to the robot): it walks, or is about to.
    started: bool = False
    summary: TrialSummary | None = None


class ErrorReport(BaseModel):
    """bridge or controller -> anyone: a message it rejected or an action it refused."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.error"] = "gaitpref.error"
    schema_version: Literal[1] = 1
    robot_id: str
    source: Literal["bridge", "robot"]
    key_expr: str
    reason: Reason
    trial_id: str | None = None
    #: The first bytes of the offending payload (repr), for the log.
    payload_excerpt: PayloadExcerpt = ""
    t_unix_s: float


JSON_SCHEMAS: tuple[type[BaseModel], ...] = (
    GaitCommand,
    TrialControl,
    BridgeHeartbeat,
    TrialState,
    RobotStatus,
    RobotInfo,
    TrialSummary,
    TrialQuery,
    TrialQueryReply,
    ErrorReport,
)

# ---- telemetry (binary) -----------------------------------------------------------------------

TELEMETRY_MAGIC = b"GPTM"
TELEMETRY_VERSION = 1
_HEADER = struct.Struct("<4sHHQIH")
#: Bytes per frame: t 8 + q 56 + v 56 + u 16 + tau 4 + belt 4 + push 4 + stance 1 + events 1.
FRAME_SIZE = 8 + 56 + 56 + 16 + 4 + 4 + 4 + 1 + 1

EVENT_STEP = 1
EVENT_FALL = 2
EVENT_END = 4


@dataclass(frozen=True)
class TelemetryBatch:
    """``n`` consecutive telemetry frames of one trial (see the module docstring for layout).

    Attributes:
        trial_id: the trial the frames belong to.
        seq0: index of the first frame in the trial.
        t_s: ``(n,)`` controller time [s].
        q: ``(n, 7)`` joint positions [m, rad].
        v: ``(n, 7)`` joint velocities [m/s, rad/s].
        u_nm: ``(n, 4)`` actuated joint torques [N m].
        tau: ``(n,)`` phase [-].
        belt_mps: ``(n,)`` treadmill belt speed [m/s].
        push_n: ``(n,)`` external push force [N].
        stance: ``(n,)`` 0 = right, 1 = left.
        events: ``(n,)`` bit flags :data:`EVENT_STEP`, :data:`EVENT_FALL`, :data:`EVENT_END`.
    """

    trial_id: str
    seq0: int
    t_s: npt.NDArray[np.float64]
    q: npt.NDArray[np.float64]
    v: npt.NDArray[np.float64]
    u_nm: npt.NDArray[np.float32]
    tau: npt.NDArray[np.float32]
    belt_mps: npt.NDArray[np.float32]
    push_n: npt.NDArray[np.float32]
    stance: npt.NDArray[np.uint8]
    events: npt.NDArray[np.uint8]

    @property
    def n(self) -> int:
        return int(self.t_s.shape[0])


_FIELDS: tuple[tuple[str, str, tuple[int, ...]], ...] = (
    ("t_s", "<f8", ()),
    ("q", "<f8", (7,)),
    ("v", "<f8", (7,)),
    ("u_nm", "<f4", (4,)),
    ("tau", "<f4", ()),
    ("belt_mps", "<f4", ()),
    ("push_n", "<f4", ()),
    ("stance", "u1", ()),
    ("events", "u1", ()),
)


def encode_telemetry(batch: TelemetryBatch) -> bytes:
    """Serialize a batch into the binary layout of the module docstring."""
    n = batch.n
    if n < 1:
        raise InputError("batch.t_s", "a telemetry batch is empty", "send at least one frame")
    tid = batch.trial_id.encode()
    parts = [_HEADER.pack(TELEMETRY_MAGIC, TELEMETRY_VERSION, FRAME_SIZE, batch.seq0, n, len(tid))]
    parts.append(tid)
    for name, dtype, shape in _FIELDS:
        arr = np.ascontiguousarray(getattr(batch, name), dtype=dtype)
        if arr.shape != (n, *shape):
            raise InputError(
                f"batch.{name}", f"shape {arr.shape} != {(n, *shape)}", "give one row per frame"
            )
        parts.append(arr.tobytes())
    return b"".join(parts)


def decode_telemetry(payload: bytes) -> TelemetryBatch:
    """Parse one binary telemetry message.

    Raises:
        InputError: if the payload is not a well-formed version-1 telemetry batch.
    """
    if len(payload) < _HEADER.size:
        raise InputError(
            "telemetry", f"{len(payload)} bytes is shorter than the header", "send a full batch"
        )
    magic, version, frame_size, seq0, n, id_len = _HEADER.unpack_from(payload, 0)
    if magic != TELEMETRY_MAGIC:
        raise InputError("telemetry.magic", f"{magic!r} is not {TELEMETRY_MAGIC!r}", "encode "
                         "with shared.schemas.bridge.encode_telemetry")
    if version != TELEMETRY_VERSION or frame_size != FRAME_SIZE:
        raise InputError(
            "telemetry.version",
            f"version {version} / frame size {frame_size} is not {TELEMETRY_VERSION} / "
            f"{FRAME_SIZE}",
            "upgrade the sender or the bridge so both speak the same telemetry version",
        )
    expected = _HEADER.size + id_len + n * FRAME_SIZE
    if n < 1 or len(payload) != expected:
        raise InputError(
            "telemetry.n", f"{len(payload)} bytes for {n} frames (expected {expected})",
            "send whole frames",
        )
    offset = _HEADER.size
    try:
        trial_id = payload[offset : offset + id_len].decode()
    except UnicodeDecodeError as exc:
        raise InputError("telemetry.trial_id", "is not UTF-8", "encode it as UTF-8") from exc
    offset += id_len
    arrays: dict[str, np.ndarray] = {}
    for name, dtype, shape in _FIELDS:
        count = n * int(np.prod(shape, dtype=int))
        arr = np.frombuffer(payload, dtype=dtype, count=count, offset=offset)
        offset += arr.nbytes
        arrays[name] = arr.reshape((n, *shape)).astype(np.dtype(dtype).newbyteorder("="))
    return TelemetryBatch(trial_id=trial_id, seq0=int(seq0), **arrays)
