"""Trial summaries computed from telemetry alone (pure numerics, no I/O).

The bridge collects every :class:`~shared.schemas.bridge.TelemetryBatch` of a trial in a
:class:`TelemetryLog` and, when the trial ends, calls :func:`summarize`:

* walked / fell: a ``FALL`` event (or the controller's ``fell`` status) is a fall; a trial that
  reached its end (``completed``) without one walked.
* steps: ``STEP`` events. Mean forward velocity: ``(x_T - x_0 + int belt dt) / T`` of the base.
* MCOT (mechanical cost of transport, paper Sec. IV): ``int sum_j |u_j dq_j| dt / (m g d)`` with
  ``d`` the distance walked relative to the surface.
* output tracking error: RMS of ``y = q_act - y_d(tau(q))`` over frames and outputs, with the
  gait's ``alpha`` and phase range (the same outputs the controller regulates).
* peak impact velocity: the largest downward swing-toe speed in the frame before each ``STEP``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from services.optimizer_worker import bezier
from shared.robot_model import (
    ACTUATED,
    BASE_X,
    LEFT_HIP,
    LEFT_KNEE,
    LEFT_TOE,
    RIGHT_HIP,
    RIGHT_KNEE,
    RIGHT_TOE,
    AmberParams,
)
from shared.schemas.bridge import (
    EVENT_FALL,
    EVENT_STEP,
    GaitCommand,
    TelemetryBatch,
    TrialOutcome,
    TrialSummary,
)

if TYPE_CHECKING:
    import pinocchio as pin

FloatArray = npt.NDArray[np.float64]


@dataclass
class TelemetryLog:
    """Every telemetry frame of one trial, in arrival order, with sequence-gap accounting."""

    trial_id: str
    batches: list[TelemetryBatch] = field(default_factory=list)
    next_seq: int = 0
    frames_received: int = 0
    frames_lost: int = 0
    duplicates: int = 0

    def add(self, batch: TelemetryBatch) -> None:
        """Append a batch; a jump in ``seq0`` counts lost frames, a step back duplicates."""
        if batch.seq0 < self.next_seq:
            self.duplicates += batch.n
            return
        self.frames_lost += batch.seq0 - self.next_seq
        self.next_seq = batch.seq0 + batch.n
        self.frames_received += batch.n
        self.batches.append(batch)

    def concat(self, name: str) -> npt.NDArray[np.generic]:
        """All frames of one field stacked along axis 0."""
        return np.concatenate([getattr(b, name) for b in self.batches], axis=0)


def output_errors(
    q: FloatArray, stance: npt.NDArray[np.uint8], command: GaitCommand, params: AmberParams
) -> FloatArray:
    """Virtual-constraint errors ``y = q_act - y_d(tau)`` of every frame.

    Args:
        q: ``(n, 7)`` positions [m, rad].
        stance: ``(n,)`` 0 = right, 1 = left stance.
        command: the gait (``alpha``, phase range).
        params: robot parameters (phase row ``c``).

    Returns:
        ``(n, 4)`` errors [rad] in the gait frame's output order (swing hip, swing knee, stance
        hip, stance knee); ``tau`` is clamped to [0, 1].
    """
    c = params.phase_coefficients()
    left = stance.astype(bool)
    q_sw = q.copy()
    q_sw[left, LEFT_HIP], q_sw[left, RIGHT_HIP] = q[left, RIGHT_HIP], q[left, LEFT_HIP]
    q_sw[left, LEFT_KNEE], q_sw[left, RIGHT_KNEE] = q[left, RIGHT_KNEE], q[left, LEFT_KNEE]
    tau = (q_sw @ c - command.theta_plus) / (command.theta_minus - command.theta_plus)
    tau = np.clip(tau, 0.0, 1.0)
    basis = np.array(bezier.bernstein(tau))  # (6, n)
    yd = command.alpha_array @ basis  # (4, n)
    return np.asarray(q_sw[:, list(ACTUATED)] - yd.T, dtype=float)


def impact_velocities(
    q: FloatArray,
    v: FloatArray,
    stance: npt.NDArray[np.uint8],
    events: npt.NDArray[np.uint8],
    model: pin.Model,
) -> FloatArray:
    """Vertical swing-toe velocity in the frame before each ``STEP`` event [m/s] (``(k,)``)."""
    import pinocchio as pin

    data = model.createData()
    ids = {0: model.getFrameId(RIGHT_TOE), 1: model.getFrameId(LEFT_TOE)}
    out = []
    for k in np.flatnonzero(events & EVENT_STEP):
        if k == 0:
            continue
        j = k - 1
        swing = ids[1 - int(stance[j])]
        pin.forwardKinematics(model, data, q[j], v[j])
        vel = pin.getFrameVelocity(model, data, swing, pin.LOCAL_WORLD_ALIGNED).linear
        out.append(float(vel[2]))
    return np.asarray(out, dtype=float)


def summarize(
    log: TelemetryLog,
    command: GaitCommand,
    *,
    robot_id: str,
    outcome: TrialOutcome,
    reason: str = "",
    params: AmberParams,
    model: pin.Model,
) -> TrialSummary:
    """Summary of one trial from its telemetry.

    Args:
        log: the trial's frames.
        command: the gait that ran.
        robot_id: the robot it ran on.
        outcome: how the trial ended (from the controller's status or the bridge's abort).
        reason: human-readable detail of the outcome.
        params: robot parameters (mass, phase row).
        model: Pinocchio model of the robot (toe kinematics).

    Returns:
        The :class:`~shared.schemas.bridge.TrialSummary`; with no frames every metric is 0.
    """
    perturbed = bool(command.perturbations)
    if log.frames_received == 0:
        fell = outcome == "fell"
        return TrialSummary(
            robot_id=robot_id, model_id=command.model_id, trial_id=command.trial_id,
            outcome=outcome, reason=reason or "no telemetry received", walked=False, fell=fell,
            steps_taken=0, duration_s=0.0, mean_forward_velocity_mps=0.0, mcot=None,
            tracking_error_rms_rad=0.0, peak_impact_velocity_mps=0.0,
            perturbations_survived=(not fell and outcome == "completed") if perturbed else None,
            frames_received=0, frames_lost=log.frames_lost,
        )
    t = np.asarray(log.concat("t_s"), dtype=float)
    q = np.asarray(log.concat("q"), dtype=float)
    v = np.asarray(log.concat("v"), dtype=float)
    u = np.asarray(log.concat("u_nm"), dtype=float)
    belt = np.asarray(log.concat("belt_mps"), dtype=float)
    stance = np.asarray(log.concat("stance"), dtype=np.uint8)
    events = np.asarray(log.concat("events"), dtype=np.uint8)
    dt = np.diff(np.concatenate([[0.0], t]))
    duration = float(t[-1])
    fell = outcome == "fell" or bool(np.any(events & EVENT_FALL))
    if fell:
        outcome = "fell"
    steps = int(np.count_nonzero(events & EVENT_STEP))
    # distance relative to the surface: base displacement plus what the belt carried away
    x_start = float(q[0, BASE_X] - v[0, BASE_X] * dt[0])
    distance = float(q[-1, BASE_X] - x_start + np.sum(belt * dt))
    velocity = distance / duration if duration > 0 else 0.0
    power = np.sum(np.abs(u * v[:, list(ACTUATED)]), axis=1)
    work = float(np.sum(power * dt))
    weight = params.total_mass_kg * params.gravity_mps2
    mcot = work / (weight * distance) if distance > 1e-3 else None
    err = output_errors(q, stance, command, params)
    rms = float(np.sqrt(np.mean(err**2)))
    vz = impact_velocities(q, v, stance, events, model)
    peak = float(max(0.0, -float(vz.min()))) if vz.size else 0.0
    walked = outcome == "completed" and not fell
    return TrialSummary(
        robot_id=robot_id,
        model_id=command.model_id,
        trial_id=command.trial_id,
        outcome=outcome,
        reason=reason,
        walked=walked,
        fell=fell,
        steps_taken=steps,
        duration_s=duration,
        mean_forward_velocity_mps=velocity,
        mcot=mcot,
        tracking_error_rms_rad=rms,
        peak_impact_velocity_mps=peak,
        perturbations_survived=(walked if perturbed else None),
        frames_received=log.frames_received,
        frames_lost=log.frames_lost,
    )
