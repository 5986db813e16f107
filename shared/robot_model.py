"""The planar AMBER-3M point-foot biped: parameters (one source of truth) and its Pinocchio model.

Parameters from ``amber3m.md`` (NeuralGaits ``physicalparams.m`` and the AMBERgazebo URDF). The
default variant reproduces the paper's released gaits: torso COM 0.215 m above the hip and
reflected rotor inertia 0.4263 kg m^2 on the four actuated joints.

Coordinates (nq = nv = 7, the released gaits' order)::

    q = [base_x, base_z, base_pitch, left_hip, left_knee, right_hip, right_knee]

The base frame sits at the *top* of the torso; the hips are ``torso_length_m`` below it along the
torso. Every revolute joint rotates about +y: a positive angle swings a downward-hanging link
backwards (toward -x). A point foot (toe) sits at the distal end of each shin.
"""

from __future__ import annotations

import hashlib
import json
from typing import TYPE_CHECKING, Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    import pinocchio as pin

NQ = 7
NV = 7
NX = NQ + NV
NU = 4

#: Index of each coordinate in ``q``.
BASE_X, BASE_Z, BASE_PITCH, LEFT_HIP, LEFT_KNEE, RIGHT_HIP, RIGHT_KNEE = range(7)
ACTUATED = (LEFT_HIP, LEFT_KNEE, RIGHT_HIP, RIGHT_KNEE)
JOINT_NAMES = (
    "base_x", "base_z", "base_pitch", "left_hip", "left_knee", "right_hip", "right_knee",
)
#: Output order of the released Bezier coefficients: [right knee, right hip, left hip, left knee].
PAPER_OUTPUT_ORDER = (RIGHT_KNEE, RIGHT_HIP, LEFT_HIP, LEFT_KNEE)

LEFT_TOE = "left_toe"
RIGHT_TOE = "right_toe"


class AmberParams(BaseModel):
    """Physical parameters of the planar AMBER-3M point-foot model (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = "amber3m_pf"
    # torso
    torso_mass_kg: Annotated[float, Field(gt=0)] = 13.0
    torso_length_m: Annotated[float, Field(gt=0)] = 0.4999
    torso_com_above_hip_m: float = 0.215
    torso_inertia_kgm2: Annotated[float, Field(ge=0)] = 0.1940
    # thigh (x2)
    thigh_mass_kg: Annotated[float, Field(gt=0)] = 3.4261
    thigh_length_m: Annotated[float, Field(gt=0)] = 0.4064
    thigh_com_below_hip_m: float = 0.1494
    thigh_inertia_kgm2: Annotated[float, Field(ge=0)] = 0.0389
    # shin (x2)
    shin_mass_kg: Annotated[float, Field(gt=0)] = 0.85216
    shin_length_m: Annotated[float, Field(gt=0)] = 0.4667
    shin_com_below_knee_m: float = 0.171885
    shin_inertia_kgm2: Annotated[float, Field(ge=0)] = 0.019286025
    # drive train: reflected rotor inertia Ia * N^2 on each actuated joint
    rotor_inertia_on: bool = True
    reflected_rotor_inertia_kgm2: Annotated[float, Field(ge=0)] = 0.4263
    # environment and limits
    gravity_mps2: Annotated[float, Field(gt=0)] = 9.81
    friction_coefficient: Annotated[float, Field(gt=0)] = 0.6
    #: No torque limit was published for AMBER-3M; 100 N m follows FROST's RABBIT example and
    #: bounds the paper's released gaits (their peak is well below it).
    torque_limit_nm: Annotated[float, Field(gt=0)] = 100.0
    #: Hardware joint limits (amber3m.md, hardware code): hip [-1.0, 0.5], knee [0.01, 1.5] rad.
    hip_limits_rad: tuple[float, float] = (-1.0, 0.5)
    knee_limits_rad: tuple[float, float] = (0.01, 1.5)
    joint_velocity_limit_radps: Annotated[float, Field(gt=0)] = 10.0

    @property
    def leg_length_m(self) -> float:
        return self.thigh_length_m + self.shin_length_m

    @property
    def total_mass_kg(self) -> float:
        return self.torso_mass_kg + 2 * (self.thigh_mass_kg + self.shin_mass_kg)

    @property
    def armature(self) -> np.ndarray:
        """``(nv,)`` reflected rotor inertia added to the mass-matrix diagonal [kg m^2]."""
        arm = np.zeros(NV)
        if self.rotor_inertia_on:
            arm[list(ACTUATED)] = self.reflected_rotor_inertia_kgm2
        return arm

    @property
    def joint_lower(self) -> np.ndarray:
        """``(4,)`` lower limits of the actuated joints in q order [rad]."""
        h, k = self.hip_limits_rad, self.knee_limits_rad
        return np.array([h[0], k[0], h[0], k[0]])

    @property
    def joint_upper(self) -> np.ndarray:
        """``(4,)`` upper limits of the actuated joints in q order [rad]."""
        h, k = self.hip_limits_rad, self.knee_limits_rad
        return np.array([h[1], k[1], h[1], k[1]])

    @property
    def model_id(self) -> str:
        """Stable hash of every parameter: gaits and caches are keyed by it.

        A plain property, not a cached one: ``model_copy(update=...)`` copies the instance
        ``__dict__``, so a cached hash would leak into a copy with different parameters.
        """
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
        return f"{self.name}-{hashlib.sha256(blob).hexdigest()[:16]}"

    def phase_coefficients(self) -> np.ndarray:
        """``(nq,)`` row ``c`` of the linearized forward hip position ``theta = c q`` [m/rad].

        With the right leg in stance (amber3m.md)::

            theta = (l_thigh + l_shin)(pitch + right_hip + right_knee) - l_thigh right_knee
        """
        c = np.zeros(NQ)
        c[BASE_PITCH] = self.leg_length_m
        c[RIGHT_HIP] = self.leg_length_m
        c[RIGHT_KNEE] = self.leg_length_m - self.thigh_length_m
        return c


def build_pinocchio_model(params: AmberParams) -> pin.Model:
    """Pinocchio model of the planar biped: PX -> PZ -> RY floating base, then two legs.

    Returns a model with nq = nv = 7 in the order of :data:`JOINT_NAMES`, operational frames
    :data:`LEFT_TOE` and :data:`RIGHT_TOE` at the point feet, ``armature`` set from the reflected
    rotor inertia and gravity along -z.
    """
    import pinocchio as pin

    def link_inertia(mass: float, com_z: float, iyy: float) -> pin.Inertia:
        # Planar model: only Iyy enters; the other principal moments are set equal to it so the
        # spatial inertia stays positive definite.
        return pin.Inertia(mass, np.array([0.0, 0.0, com_z]), np.diag([iyy, iyy, iyy]))

    def offset(z: float) -> pin.SE3:
        return pin.SE3(np.eye(3), np.array([0.0, 0.0, z]))

    p = params
    model = pin.Model()
    model.name = p.name
    jx = model.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "base_x")
    jz = model.addJoint(jx, pin.JointModelPZ(), pin.SE3.Identity(), "base_z")
    jp = model.addJoint(jz, pin.JointModelRY(), pin.SE3.Identity(), "base_pitch")
    torso_com = -(p.torso_length_m - p.torso_com_above_hip_m)
    model.appendBodyToJoint(
        jp, link_inertia(p.torso_mass_kg, torso_com, p.torso_inertia_kgm2), pin.SE3.Identity()
    )
    model.addFrame(pin.Frame("torso", jp, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    for side in ("left", "right"):
        jh = model.addJoint(jp, pin.JointModelRY(), offset(-p.torso_length_m), f"{side}_hip")
        model.appendBodyToJoint(
            jh,
            link_inertia(p.thigh_mass_kg, -p.thigh_com_below_hip_m, p.thigh_inertia_kgm2),
            pin.SE3.Identity(),
        )
        jk = model.addJoint(jh, pin.JointModelRY(), offset(-p.thigh_length_m), f"{side}_knee")
        model.appendBodyToJoint(
            jk,
            link_inertia(p.shin_mass_kg, -p.shin_com_below_knee_m, p.shin_inertia_kgm2),
            pin.SE3.Identity(),
        )
        model.addFrame(
            pin.Frame(f"{side}_toe", jk, offset(-p.shin_length_m), pin.FrameType.OP_FRAME)
        )
    model.armature = params.armature
    model.gravity = pin.Motion(np.array([0.0, 0.0, -p.gravity_mps2, 0.0, 0.0, 0.0]))
    hip_lo, hip_hi = p.hip_limits_rad
    knee_lo, knee_hi = p.knee_limits_rad
    lower = np.array([-1e3, -1e3, -np.pi, hip_lo, knee_lo, hip_lo, knee_lo])
    upper = np.array([1e3, 1e3, np.pi, hip_hi, knee_hi, hip_hi, knee_hi])
    model.lowerPositionLimit = lower
    model.upperPositionLimit = upper
    eff = np.zeros(NV)
    eff[list(ACTUATED)] = p.torque_limit_nm
    model.effortLimit = eff
    return model


def swap_legs(x: np.ndarray) -> np.ndarray:
    """Relabel left and right legs in a state ``(nx,)`` or configuration ``(nq,)``."""
    x = np.asarray(x, dtype=float)
    perm = np.array([0, 1, 2, RIGHT_HIP, RIGHT_KNEE, LEFT_HIP, LEFT_KNEE])
    if x.shape[-1] == NQ:
        return x[..., perm]
    if x.shape[-1] == NX:
        return np.concatenate([x[..., :NQ][..., perm], x[..., NQ:][..., perm]], axis=-1)
    raise ValueError(f"expected a vector of length {NQ} or {NX}, got {x.shape}")
