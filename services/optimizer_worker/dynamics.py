"""Symbolic (CasADi SX) dynamics of the planar AMBER-3M point-foot biped.

Built from the same :class:`shared.robot_model.AmberParams` as
:func:`shared.robot_model.build_pinocchio_model`, so both models agree to machine precision
(checked in ``tests/unit/optimizer_worker/test_dynamics.py`` against Pinocchio's ``crba``,
``nonLinearEffects``, frame placements, frame Jacobians, classical frame accelerations and
``impulseDynamics``). The PyPI ``pin`` wheel has no ``pinocchio.casadi``; this module is the
symbolic twin the NLP is built from.

Model (Westervelt et al., *Feedback Control of Dynamic Bipedal Robot Locomotion*, 2007, ch. 3;
Tucker et al., ICRA 2021, Sec. II)::

    D(q) a + h(q, v) = B u + J_st(q)^T lambda        (single support, stance toe pinned)
    h(q, v) = C(q, v) v + G(q)                        (= Pinocchio nonLinearEffects)
    D(q) includes the reflected rotor inertia on the actuated joints (Pinocchio armature)

with ``q = [base_x, base_z, base_pitch, left_hip, left_knee, right_hip, right_knee]`` [m, rad],
the base frame at the top of the torso, and every joint rotating about +y (a positive angle swings
a downward link toward -x). A link hanging at absolute pitch ``phi`` points along
``(-sin phi, -cos phi)`` in the world x-z plane.

Impact (rigid, plastic, Westervelt eq. 3.20): the swing (left) toe strikes the ground::

    D(q) (v+ - v-) = J_sw(q)^T F,    J_sw(q) v+ = 0,

followed by the relabeling :func:`shared.robot_model.swap_legs` so the new stance leg is called
"right" again.

Every piece is a named :class:`casadi.Function` (see :class:`AmberDynamics`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from shared.robot_model import ACTUATED, NQ, NU, NV, AmberParams

#: Permutation of ``q`` (and ``v``) that relabels the legs (self-inverse).
SWAP_PERM = (0, 1, 2, 5, 6, 3, 4)


def swap_matrix() -> np.ndarray:
    """``(nq, nq)`` permutation matrix ``S`` with ``S q = swap_legs(q)``."""
    S = np.zeros((NQ, NQ))
    for i, j in enumerate(SWAP_PERM):
        S[i, j] = 1.0
    return S


def actuation_matrix() -> np.ndarray:
    """``(nv, nu)`` actuation matrix ``B``: torque ``u[i]`` acts on ``q[3 + i]``."""
    B = np.zeros((NV, NU))
    for i, j in enumerate(ACTUATED):
        B[j, i] = 1.0
    return B


def _down(phi: ca.SX, length: float) -> ca.SX:
    """World ``(x, z)`` offset of a point ``length`` along a link hanging at pitch ``phi``."""
    return ca.vertcat(-length * ca.sin(phi), -length * ca.cos(phi))


@dataclass(frozen=True)
class AmberDynamics:
    """Named CasADi functions of the planar biped (all SX, cheap to call on SX or MX).

    Functions (inputs -> outputs; shapes; units):

    * ``mass_matrix(q) -> D``: ``(7,) -> (7, 7)`` [kg, kg m, kg m^2].
    * ``bias(q, v) -> h``: ``h = C(q, v) v + G(q)``, ``(7,)`` [N, N m].
    * ``gravity(q) -> g``: ``G(q)``, ``(7,)`` [N, N m].
    * ``inverse_dynamics(q, v, a) -> tau``: ``D(q) a + h(q, v)`` ``(7,)`` [N, N m] (projected
      Newton-Euler; the compact form the NLP uses).
    * ``toe_pos(q) -> p_left, p_right``: toe positions ``(2,)`` world ``[x, z]`` [m].
    * ``toe_jac(q) -> J_left, J_right``: ``(2, 7)`` Jacobians of the toe positions.
    * ``toe_djv(q, v) -> djv_left, djv_right``: ``(2,)`` ``dJ/dt v`` [m/s^2] (the classical
      toe acceleration at ``a = 0``).
    * ``impact(q, v) -> q_plus, v_plus, impulse``: left-toe plastic impact then relabeling;
      ``impulse`` ``(2,)`` is the left-toe impulse ``[F_x, F_z]`` [N s] in the world frame.
    * ``impact_residual(q, v_minus, v_plus, impulse) -> r``: ``(9,)`` implicit impact equations
      (``v_plus`` before relabeling), zero at the solution; small expressions for the NLP.

    ``B`` is :func:`actuation_matrix` (7 x 4), ``S`` the relabeling :func:`swap_matrix`.
    """

    params: AmberParams
    mass_matrix: ca.Function = field(repr=False)
    bias: ca.Function = field(repr=False)
    gravity: ca.Function = field(repr=False)
    toe_pos: ca.Function = field(repr=False)
    toe_jac: ca.Function = field(repr=False)
    toe_djv: ca.Function = field(repr=False)
    impact: ca.Function = field(repr=False)
    impact_residual: ca.Function = field(repr=False)
    inverse_dynamics: ca.Function = field(repr=False)
    B: np.ndarray = field(repr=False)
    S: np.ndarray = field(repr=False)


def build_dynamics(params: AmberParams) -> AmberDynamics:
    """Build the symbolic model of ``params`` (a few milliseconds)."""
    p = params
    q = ca.SX.sym("q", NQ)
    v = ca.SX.sym("v", NV)
    base = q[0:2]
    pitch = q[2]

    # Positions of the points of interest (world x-z).
    hip = base + _down(pitch, p.torso_length_m)
    torso_com = base + _down(pitch, p.torso_length_m - p.torso_com_above_hip_m)
    bodies: list[tuple[float, float, ca.SX, ca.SX]] = [
        (p.torso_mass_kg, p.torso_inertia_kgm2, torso_com, pitch)
    ]
    toes: dict[str, ca.SX] = {}
    for side, (ih, ik) in (("left", (3, 4)), ("right", (5, 6))):
        phi_thigh = pitch + q[ih]
        phi_shin = phi_thigh + q[ik]
        knee = hip + _down(phi_thigh, p.thigh_length_m)
        bodies.append(
            (p.thigh_mass_kg, p.thigh_inertia_kgm2, hip + _down(phi_thigh, p.thigh_com_below_hip_m),
             phi_thigh)
        )
        bodies.append(
            (p.shin_mass_kg, p.shin_inertia_kgm2, knee + _down(phi_shin, p.shin_com_below_knee_m),
             phi_shin)
        )
        toes[side] = knee + _down(phi_shin, p.shin_length_m)

    # Inverse dynamics by projected Newton-Euler (Kane's method): every body's COM acceleration
    # a_c = J_c a + (dJ_c/dt) v and angular acceleration, projected onto the coordinates:
    #   tau = sum_b J_c^T m_b (a_c + g e_z) + J_w^T I_b (J_w a) + armature * a = D a + h.
    # About 4x fewer SX instructions than D a + C v + G from the Lagrangian (and 4x smaller
    # Hessians in the NLP). D and h are read off it: D = d tau / d a, h = tau(a = 0).
    a = ca.SX.sym("a", NV)
    tau = ca.DM(p.armature) * a
    V = ca.SX(0)
    g_vec = ca.DM([0.0, p.gravity_mps2])
    for mass, inertia, com, phi in bodies:
        Jc = ca.jacobian(com, q)
        Jw = ca.jacobian(phi, q)
        acc = Jc @ a + ca.jacobian(Jc @ v, q) @ v
        tau += mass * (Jc.T @ (acc + g_vec)) + inertia * (Jw.T @ (Jw @ a))
        V += mass * p.gravity_mps2 * com[1]
    D = ca.jacobian(tau, a)
    h = ca.substitute(tau, a, ca.DM.zeros(NV))
    G = ca.gradient(V, q)

    J_left = ca.jacobian(toes["left"], q)
    J_right = ca.jacobian(toes["right"], q)
    djv_left = ca.jacobian(J_left @ v, q) @ v
    djv_right = ca.jacobian(J_right @ v, q) @ v

    inverse_dynamics = ca.Function(
        "inverse_dynamics", [q, v, a], [tau], ["q", "v", "a"], ["tau"]
    )
    mass_matrix = ca.Function("mass_matrix", [q], [D], ["q"], ["D"])
    bias = ca.Function("bias", [q, v], [h], ["q", "v"], ["h"])
    gravity = ca.Function("gravity", [q], [G], ["q"], ["g"])
    toe_pos = ca.Function(
        "toe_pos", [q], [toes["left"], toes["right"]], ["q"], ["p_left", "p_right"]
    )
    toe_jac = ca.Function("toe_jac", [q], [J_left, J_right], ["q"], ["J_left", "J_right"])
    toe_djv = ca.Function(
        "toe_djv", [q, v], [djv_left, djv_right], ["q", "v"], ["djv_left", "djv_right"]
    )

    # Impact of the left (swing) toe, then relabeling.
    S = swap_matrix()
    kkt = ca.blockcat([[D, -J_left.T], [J_left, ca.SX.zeros(2, 2)]])
    rhs = ca.vertcat(D @ v, ca.SX.zeros(2))
    sol = ca.solve(kkt, rhs)
    v_plus_unswapped = sol[:NV]
    impulse = sol[NV:]
    impact = ca.Function(
        "impact",
        [q, v],
        [S @ q, S @ v_plus_unswapped, impulse],
        ["q", "v"],
        ["q_plus", "v_plus", "impulse"],
    )
    v_minus_s = ca.SX.sym("v_minus", NV)
    v_plus_s = ca.SX.sym("v_plus", NV)
    F = ca.SX.sym("impulse", 2)
    residual = ca.vertcat(D @ (v_plus_s - v_minus_s) - J_left.T @ F, J_left @ v_plus_s)
    impact_residual = ca.Function(
        "impact_residual",
        [q, v_minus_s, v_plus_s, F],
        [residual],
        ["q", "v_minus", "v_plus", "impulse"],
        ["r"],
    )
    return AmberDynamics(
        params=params,
        mass_matrix=mass_matrix,
        bias=bias,
        gravity=gravity,
        toe_pos=toe_pos,
        toe_jac=toe_jac,
        toe_djv=toe_djv,
        impact=impact,
        impact_residual=impact_residual,
        inverse_dynamics=inverse_dynamics,
        B=actuation_matrix(),
        S=S,
    )
