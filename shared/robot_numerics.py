"""Robot numerics shared by both simulators (the optimizer's verifier and the 1 kHz robot).

Pure numpy/LAPACK on arrays the caller computes with Pinocchio; no I/O. Planar AMBER-3M with
``q, v`` ``(7,)`` in :data:`shared.robot_model.JOINT_NAMES` order and ``u`` ``(4,)`` actuated
torques in q order [N m].

* Actuation: ``B`` ``(nv, nu)`` maps the torques onto the actuated joints
  (:func:`actuation_matrix`).
* Stance (Westervelt et al. 2007, Ch. 3; FROST's holonomic constraints): ``M a + h = B u +
  J^T lam`` with the stance toe held, ``J a + Jdot v = drift correction``, one KKT solve
  ``[M, -J^T; J, 0] [a; lam] = rhs`` (:func:`kkt_matrix`, :func:`solve`). Each simulator chooses
  its right-hand sides (the optimizer's exact constraint; the robot's Baumgarte, belt and push).
* Impact (Westervelt et al. 2007, Sec. 3.4.2): rigid plastic impact of the swing toe,
  ``[M, -J^T; J, 0] [v+; Lambda] = [M v-; v_ground]`` (:func:`impact_kkt`).
* Phase: ``tau(q) = (c q - theta_plus) / (theta_minus - theta_plus)`` is
  :func:`shared.bezier.phase` (one formula, numeric and symbolic).
* Controller (paper Sec. II-A): exact input-output linearization of the outputs
  ``y = S q - y_d(tau(q))`` with ``ydot = J_y v`` and ``yddot = J_y a + Jdot_y v``; the torque
  solves ``J_y A_u u = -2 eps ydot - eps^2 y - J_y a0 - Jdot_y v`` (:func:`io_linearization`).
  Joint PD plus the model feed-forward is :func:`pd_feedforward`.
* Hip height above the stance-toe ground ``q_z - l_torso cos(q_pitch)`` (:func:`hip_height_m`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from scipy.linalg.lapack import dgesv as _dgesv

from shared.robot_model import ACTUATED, BASE_PITCH, BASE_Z, NU, NV, AmberParams

FloatArray = npt.NDArray[np.float64]


def actuation_matrix() -> FloatArray:
    """``B`` ``(nv, nu)``: ``B[j, i] = 1`` for the i-th actuated joint ``j`` of q."""
    b = np.zeros((NV, NU))
    for i, j in enumerate(ACTUATED):
        b[j, i] = 1.0
    return b


def hip_height_m(q: FloatArray, params: AmberParams) -> float:
    """Hip height [m] at ``q`` ``(nq,)``: base height minus the torso's vertical extent."""
    return float(q[BASE_Z]) - params.torso_length_m * math.cos(float(q[BASE_PITCH]))


def solve(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a^-1 b`` by LAPACK ``dgesv`` (a quarter of ``numpy.linalg.solve``'s overhead at 9x9).

    Raises:
        numpy.linalg.LinAlgError: if ``a`` is singular.
    """
    _, _, x, info = _dgesv(a, b)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular system (dgesv info {info})")
    return np.asarray(x, dtype=np.float64)


def kkt_matrix(mass: FloatArray, jac: FloatArray, out: FloatArray | None = None) -> FloatArray:
    """Contact KKT matrix ``[M, -J^T; J, 0]`` ``(nv + m, nv + m)``.

    Args:
        mass: ``(nv, nv)`` mass matrix.
        jac: ``(m, nv)`` constrained-point Jacobian.
        out: a preallocated ``(nv + m, nv + m)`` array whose lower-right block is zero (reused).
    """
    n, m = mass.shape[0], jac.shape[0]
    k = np.zeros((n + m, n + m)) if out is None else out
    k[:n, :n] = mass
    k[:n, n:] = -jac.T
    k[n:, :n] = jac
    return k


def impact_kkt(
    mass: FloatArray,
    jac: FloatArray,
    v_minus: FloatArray,
    ground_velocity: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Rigid plastic impact: post-impact velocity ``(nv,)`` and impulse ``(m,)`` [N s].

    Args:
        mass: ``(nv, nv)`` mass matrix at the impact configuration.
        jac: ``(m, nv)`` Jacobian of the touching-down toe (x then z rows).
        v_minus: ``(nv,)`` pre-impact velocity.
        ground_velocity: ``(m,)`` velocity the toe sticks to (a treadmill belt); default zero.
    """
    n, m = mass.shape[0], jac.shape[0]
    target = np.zeros(m) if ground_velocity is None else np.asarray(ground_velocity, dtype=float)
    rhs = np.concatenate([mass @ v_minus, target])
    sol = solve(kkt_matrix(mass, jac), rhs)
    return sol[:n], sol[n:]


class OutputTerms(NamedTuple):
    """Virtual-constraint outputs at one state, with what their acceleration needs.

    Attributes:
        y: ``(ny,)`` outputs [rad]; dy: ``(ny,)`` their rates ``J_y v`` [rad/s].
        jy: ``(ny, nv)`` output Jacobian ``dy/dq``; djy_v: ``(ny,)`` ``Jdot_y v`` [rad/s^2].
    """

    y: FloatArray
    dy: FloatArray
    jy: FloatArray
    djy_v: FloatArray


class AffineAcceleration(NamedTuple):
    """Constrained accelerations as an affine map of the torque: ``a = a0 + a_u u``.

    Attributes:
        a0: ``(nv,)`` accelerations at zero torque; a_u: ``(nv, nu)`` their torque map.
    """

    a0: FloatArray
    a_u: FloatArray


def io_linearization(out: OutputTerms, acc: AffineAcceleration, epsilon: float) -> FloatArray:
    """Exact input-output linearizing torque ``u`` ``(nu,)`` [N m]: ``ydd = -2 eps yd - eps^2 y``.

    ``epsilon`` is the convergence rate [1/s].
    """
    rhs = -2.0 * epsilon * out.dy - epsilon**2 * out.y - out.jy @ acc.a0 - out.djy_v
    return solve(out.jy @ acc.a_u, rhs)


def pd_feedforward(
    out: OutputTerms,
    acc: AffineAcceleration,
    joint_of_output: list[int],
    *,
    kp: float,
    kd: float,
    feedforward: bool,
) -> FloatArray:
    """Joint PD on the outputs plus (optionally) the torque that holds ``ydd = 0`` on the model.

    Args:
        out: the outputs; acc: the constrained accelerations.
        joint_of_output: the actuator index (0..nu-1) each output row drives.
        kp: proportional gain [N m/rad]; kd: derivative gain [N m s/rad].
        feedforward: add the model feed-forward.
    """
    u = solve(out.jy @ acc.a_u, -out.jy @ acc.a0 - out.djy_v) if feedforward else np.zeros(NU)
    for i, j in enumerate(joint_of_output):
        u[j] += -kp * out.y[i] - kd * out.dy[i]
    return u


__all__ = [
    "AffineAcceleration",
    "OutputTerms",
    "actuation_matrix",
    "hip_height_m",
    "impact_kkt",
    "io_linearization",
    "kkt_matrix",
    "pd_feedforward",
    "solve",
]
