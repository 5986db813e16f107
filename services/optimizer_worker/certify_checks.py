"""Checks of a solved gait between and beyond the collocation points (pure core, no I/O).

The NLP (:mod:`services.optimizer_worker.collocation`) enforces its path constraints at the
collocation points only. These checks re-evaluate the *final Bezier gait* (the virtual
constraints ``q_act = b(tau)`` the robot's controller tracks) densely in phase, with the shared
Pinocchio kinematics (:func:`shared.robot_model.build_pinocchio_model`), independently of the
NLP's CasADi expressions:

* :func:`dense_swing_clearance`: swing-toe height ``h(tau)`` at ``n_samples`` phases against the
  clearance profile ``c_s 4 tau (1 - tau)`` of constraint 7 (``c_s = min(swing_clearance_m,
  a_2 - delta_2)``);
* :func:`friction_use`: ``|f_x| / f_z`` of the stance force at every returned point and of the
  impact impulse, against ``mu_design`` (constraints 5 and 10).

Configurations are reconstructed on the zero-dynamics manifold: actuated joints from the Bezier
outputs, pitch from the phase variable ``c q = theta_plus + tau (theta_minus - theta_plus)``,
base placed so the stance toe is at the origin (:func:`collocation.manifold_configuration`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from services.optimizer_worker import collocation as col
from shared.errors import InputError
from shared.robot_model import LEFT_TOE, RIGHT_TOE, AmberParams, build_pinocchio_model
from shared.schemas.gait import GaitResult, SolverOptions

FloatArray = npt.NDArray[np.float64]

#: Fewest phase samples of a dense check (the acceptance figure is >= 200).
MIN_SAMPLES = 200


@dataclass(frozen=True)
class SwingClearanceCheck:
    """Dense swing-toe clearance of a Bezier gait.

    Attributes:
        tau: ``(n,)`` sampled phases [-], ``0 .. 1``.
        height_m: ``(n,)`` swing-toe height above the stance toe [m].
        profile_m: ``(n,)`` the clearance profile ``c_s 4 tau (1 - tau)`` [m].
        peak_m: the profile's peak ``c_s`` (capped by the clearance target) [m].
        min_height_m: minimum height over ``end_margin <= tau <= 1 - end_margin`` [m].
        min_height_tau: the phase of that minimum [-].
        min_margin_m: minimum of ``height - profile`` over every interior sample [m]
            (``>= 0``: the profile holds).
        min_margin_tau: the phase of that minimum [-].
    """

    tau: FloatArray
    height_m: FloatArray
    profile_m: FloatArray
    peak_m: float
    min_height_m: float
    min_height_tau: float
    min_margin_m: float
    min_margin_tau: float


def clearance_peak_m(result: GaitResult, options: SolverOptions) -> float:
    """The clearance profile's peak ``c_s = min(swing_clearance_m, a_2 - delta_2)`` [m]."""
    target = float(result.action[2]) - float(options.delta[2])
    return float(col.clearance_peak(options.swing_clearance_m, target))


def dense_swing_clearance(
    result: GaitResult,
    params: AmberParams,
    *,
    options: SolverOptions,
    n_samples: int = 400,
    end_margin: float = 0.1,
    model: pin.Model | None = None,
) -> SwingClearanceCheck:
    """Swing-toe height of the final Bezier gait at ``n_samples`` phases in ``[0, 1]``.

    Args:
        result: the solved gait (``alpha``, ``theta_plus``, ``theta_minus``, ``action``).
        params: the robot model the gait was solved for.
        options: the solve's options (``swing_clearance_m``, ``delta``).
        n_samples: phases sampled uniformly, ends included (at least :data:`MIN_SAMPLES`).
        end_margin: the minimum height is taken over ``end_margin <= tau <= 1 - end_margin``
            (the toe is on the ground at lift-off and touchdown) [-].
        model: a Pinocchio model of ``params`` to reuse (built if None).

    Returns:
        The :class:`SwingClearanceCheck`.

    Raises:
        InputError: fewer than :data:`MIN_SAMPLES` samples or ``end_margin`` not in (0, 0.5).
    """
    if n_samples < MIN_SAMPLES:
        raise InputError(
            "n_samples", f"{n_samples} is below {MIN_SAMPLES}", f"sample at least {MIN_SAMPLES}"
        )
    if not 0.0 < end_margin < 0.5:
        raise InputError("end_margin", f"{end_margin:g} is not in (0, 0.5)", "use e.g. 0.1")
    model = model if model is not None else build_pinocchio_model(params)
    data = model.createData()
    left, right = model.getFrameId(LEFT_TOE), model.getFrameId(RIGHT_TOE)
    alpha = np.asarray(result.alpha, dtype=float)
    taus = np.linspace(0.0, 1.0, n_samples)
    height = np.empty(n_samples)
    for i, tau in enumerate(taus):
        q = np.asarray(
            col.manifold_configuration(
                params, alpha, result.theta_plus, result.theta_minus, float(tau)
            ),
            dtype=float,
        )
        pin.framesForwardKinematics(model, data, q)
        height[i] = data.oMf[left].translation[2] - data.oMf[right].translation[2]
    peak = clearance_peak_m(result, options)
    profile = np.asarray(col.clearance_profile(taus, peak), dtype=float)
    inner = (taus >= end_margin) & (taus <= 1.0 - end_margin)
    interior = np.arange(1, n_samples - 1)
    i_h = int(np.flatnonzero(inner)[np.argmin(height[inner])])
    margin = height - profile
    i_m = int(interior[np.argmin(margin[interior])])
    return SwingClearanceCheck(
        tau=taus,
        height_m=height,
        profile_m=profile,
        peak_m=peak,
        min_height_m=float(height[i_h]),
        min_height_tau=float(taus[i_h]),
        min_margin_m=float(margin[i_m]),
        min_margin_tau=float(taus[i_m]),
    )


@dataclass(frozen=True)
class FrictionUse:
    """Friction used by a solved gait, from its returned trajectory.

    Attributes:
        stance_ratio: ``(K,)`` ``|f_x| / f_z`` of the stance-toe force at every point [-].
        max_stance_ratio: the largest of them [-].
        impact_ratio: ``|F_x| / F_z`` of the impact impulse [-].
        min_normal_force_n: the smallest stance normal force ``f_z`` [N].
    """

    stance_ratio: FloatArray
    max_stance_ratio: float
    impact_ratio: float
    min_normal_force_n: float


def friction_use(result: GaitResult) -> FrictionUse:
    """``|f_x| / f_z`` along the stance and at impact, from ``result.trajectory``.

    Raises:
        InputError: the result carries no trajectory.
    """
    if result.trajectory is None:
        raise InputError(
            "result.trajectory", "is missing", "check a result returned by the solver"
        )
    lam = np.asarray(result.trajectory.contact_force_n, dtype=float)
    ratio = col.friction_ratio(lam)
    return FrictionUse(
        stance_ratio=ratio,
        max_stance_ratio=float(np.max(ratio)),
        impact_ratio=float(col.friction_ratio(result.trajectory.impact_impulse_ns)),
        min_normal_force_n=float(np.min(lam[:, 1])),
    )

