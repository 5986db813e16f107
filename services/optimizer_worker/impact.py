"""Rigid plastic impact of the swing toe and the relabeling of the legs (numeric, Pinocchio).

The standard model of Westervelt, Grizzle et al., *Feedback Control of Dynamic Bipedal Robot
Locomotion* (2007), Sec. 3.4.2, on the floating-base coordinates: at touchdown the swing toe
receives an impulse ``dF`` and sticks, the configuration is unchanged and the velocity jumps::

    D(q) (v_plus - v_minus) = J_sw(q)^T dF,      J_sw(q) v_plus = 0

solved as the KKT system ``[[D, -J^T], [J, 0]] [v_plus; dF] = [D v_minus; 0]``
(:func:`shared.robot_numerics.impact_kkt`) with ``D`` from
Pinocchio's ``crba`` (reflected rotor inertia included as ``model.armature``) and ``J_sw`` the
``(2, nv)`` rows x, z of the swing toe's ``LOCAL_WORLD_ALIGNED`` frame Jacobian. The old stance
toe is released (its post-impact velocity is reported so a caller can check that it lifts off).

Relabeling (the discrete map's coordinate change): legs are swapped so that the right leg is the
stance leg again, and the base is shifted horizontally so the new stance toe sits at ``x = 0``.
The vertical base position is left unchanged: at a touchdown event the toe is at ``z = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from shared import robot_numerics as rn
from shared.robot_model import BASE_X, LEFT_TOE, NQ, RIGHT_TOE, swap_legs

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ImpactResult:
    """Outcome of one impact (before relabeling unless stated).

    Attributes:
        v_plus: ``(nv,)`` post-impact velocity in the pre-impact labels [m/s, rad/s].
        impulse_ns: ``(2,)`` ground impulse on the swing toe ``[F_x, F_z]`` (world) [N s].
        released_toe_velocity_mps: ``(2,)`` post-impact velocity of the old stance toe [m/s];
            a valid single-contact impact has a positive vertical component (it lifts off).
        x_plus: ``(nx,)`` relabelled post-impact state (right leg in stance, its toe at x = 0).
    """

    v_plus: FloatArray
    impulse_ns: FloatArray
    released_toe_velocity_mps: FloatArray
    x_plus: FloatArray


def toe_jacobian(model: pin.Model, data: pin.Data, q: FloatArray, frame: str) -> FloatArray:
    """``(2, nv)`` planar (x, z) world-aligned Jacobian of a toe frame at ``q`` ``(nq,)`` [m]."""
    fid = model.getFrameId(frame)
    jac = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return np.asarray(jac[[0, 2], :], dtype=float)


def toe_position(model: pin.Model, data: pin.Data, q: FloatArray, frame: str) -> FloatArray:
    """``(2,)`` planar (x, z) world position of a toe frame at ``q`` ``(nq,)`` [m]."""
    pin.framesForwardKinematics(model, data, q)
    fid = model.getFrameId(frame)
    return np.asarray(data.oMf[fid].translation[[0, 2]], dtype=float)


def relabel(q: FloatArray, v: FloatArray, model: pin.Model, data: pin.Data) -> FloatArray:
    """Swap legs and shift base x so the new (right) stance toe is at x = 0.

    Args:
        q: ``(nq,)`` configuration in the pre-impact labels (the left toe just touched down).
        v: ``(nv,)`` velocity in the same labels.
        model: Pinocchio model of :func:`shared.robot_model.build_pinocchio_model`.
        data: its ``Data``.

    Returns:
        ``(nx,)`` relabelled state ``[q; v]``.
    """
    x = swap_legs(np.concatenate([q, v]))
    toe = toe_position(model, data, x[:NQ], RIGHT_TOE)
    x[BASE_X] -= toe[0]
    return x


def impact_map(
    model: pin.Model,
    data: pin.Data,
    q: FloatArray,
    v_minus: FloatArray,
    *,
    swing_frame: str = LEFT_TOE,
    stance_frame: str = RIGHT_TOE,
) -> ImpactResult:
    """Rigid plastic impact of the swing toe, then relabeling.

    Args:
        model: Pinocchio model of :func:`shared.robot_model.build_pinocchio_model`.
        data: its ``Data``.
        q: ``(nq,)`` configuration at touchdown [m, rad].
        v_minus: ``(nv,)`` pre-impact velocity [m/s, rad/s].
        swing_frame: frame of the toe that touches down.
        stance_frame: frame of the toe that is released.

    Returns:
        The :class:`ImpactResult` (post-impact velocity, impulse, released-toe velocity and the
        relabelled post-impact state).
    """
    q = np.asarray(q, dtype=float)
    v_minus = np.asarray(v_minus, dtype=float)
    mass = pin.crba(model, data, q)
    mass = np.triu(mass) + np.triu(mass, 1).T  # crba fills the upper triangle
    jac = toe_jacobian(model, data, q, swing_frame)
    v_plus, impulse = rn.impact_kkt(mass, jac, v_minus)
    released = toe_jacobian(model, data, q, stance_frame) @ v_plus
    x_plus = relabel(q, v_plus, model, data)
    return ImpactResult(
        v_plus=v_plus, impulse_ns=impulse, released_toe_velocity_mps=released, x_plus=x_plus
    )
