"""The HZD gait NLP: direct collocation of one single-support step of AMBER-3M (pure core).

Paper: Tucker et al., ICRA 2021, Sec. II (HZD gait generation with the five essential
constraints); formulation as in FROST (Hereid & Ames, IROS 2017) and Westervelt et al. 2007.

Decision variables (all SI; ``K`` collocation points in time order)
-------------------------------------------------------------------
* global: step time ``T`` [s]; Bezier coefficients ``alpha`` (4 x 6, row ``i`` = ``q[3+i]``)
  [rad]; phase range ``theta_plus``, ``theta_minus`` [m]; swing-toe impact impulse
  ``F = [F_x, F_z]`` [N s].
* per point ``k``: ``q_k`` (7) [m, rad], ``v_k`` (7), ``a_k`` (7), torques ``u_k`` (4) [N m]
  and the stance-toe contact force ``lambda_k = [f_x, f_z]`` (2) [N] (implicit dynamics: the
  accelerations are variables, every expression stays small).

Mesh: ``N = n_nodes`` mesh points, ``h = T / (N - 1)``. Hermite-Simpson (default): ``K = 2N - 1``
points (mesh points at even ``k``, interval midpoints at odd ``k``), ``t_k = k h / 2``.
Trapezoidal: ``K = N``, ``t_k = k h``. ``x = [q; v]``, ``f = [v; a]``.

Scheme and mesh, chosen by forward simulation (``verify.verify_gait``, 10 steps, worst relative
error of step time / velocity / step length against the optimizer's): Hermite-Simpson at the
paper's a* (T = 0.745 s): N = 7: 10 %, 9: 0.75 %, 10: 0.5 %, 11: 0.35 %, 13: 0.19 %;
trapezoidal N = 15: 7.5 %, 25: 7.9 %. Slow steps are the hard case: the slowest grid corner
(v = 0.30 m/s, L = 0.40 m, T = 1.37 s) gives 19 % at N = 10, 5.6 % at 13, 3.8 % at 14, 2.7 % at
15 and 1.9 % at 16; T = 1.17 s gives 7.7 % at 10 and 1.8 % at 13; the fastest (T = 0.35 s)
0.05 % at 10. Hence Hermite-Simpson with N = 16 (``SolverOptions.n_nodes``, K = 31 points)
for ordinary steps, and a second, finer mesh (``SolverOptions.fine_n_nodes`` = 24, K = 47) for
slow ones: :class:`services.optimizer_worker.solver.GaitSolver` builds each once (the fine one
on first need) and solves on the fine one when the mesh interval ``h = T / (N - 1)`` of the
coarse one would exceed ``SolverOptions.max_mesh_interval_s`` (see the solver's module
docstring for the measured drift).

Constraints (what an independent verifier recomputes from :class:`GaitTrajectory`)
---------------------------------------------------------------------------------
Below ``c`` is :meth:`AmberParams.phase_coefficients`, ``dth = theta_minus - theta_plus``,
``tau_k = (c q_k - theta_plus) / dth``, ``b`` the Bezier polynomial
(:mod:`shared.bezier`), ``J_R, J_L`` the right/left toe Jacobians (x, z
rows), ``p_R, p_L`` the toe positions, ``S`` the leg relabeling, ``mu`` the friction
coefficient, ``eps`` = ``SolverOptions.epsilon``. Equalities hold to the solver's tolerance.

1. Dynamics, every point: ``D(q) a + h(q, v) - B u - J_R(q)^T lambda = 0`` (7).
2. Stance toe acceleration, every point: ``J_R a + dJ_R v = 0`` (2).
3. Collocation defects, every interval ``[j, e]`` (``e = j + 2`` with midpoint ``m = j + 1``):
   Hermite-Simpson ``x_m = (x_j + x_e)/2 + h/8 (f_j - f_e)`` and
   ``x_e = x_j + h/6 (f_j + 4 f_m + f_e)``; trapezoidal ``x_e = x_j + h/2 (f_j + f_e)`` (14 each).
4. Virtual constraints, every point: ``ydd + 2 eps yd + eps^2 y = 0`` (4) with
   ``y = q_act - b(tau)``, ``yd = v_act - b'(tau) tau_dot``,
   ``ydd = a_act - b''(tau) tau_dot^2 - b'(tau) tau_ddot``, ``tau_dot = c v / dth``,
   ``tau_ddot = c a / dth``, ``q_act = q[3:7]``.
5. Stance contact, every point (mesh points and midpoints): ``f_z >= min_normal_force_n`` (a
   normal-force margin: the toe stays loaded); ``|f_x| <= mu_design f_z`` (a friction margin,
   :func:`friction_cone_function`). ``mu_design`` (``SolverOptions.mu_design``, default
   ``0.8 mu``, never above ``mu``) is the *design* friction coefficient: the gait keeps a
   tangential-force reserve of ``(mu - mu_design) f_z`` so that a slightly early touchdown or
   a joint error does not slip. Without it the optimum sits on the physical cone (the impact
   impulse of [0.6, 0.6, 0.13, -0.2, 0.3] used ``|F_x| / F_z = 0.59997`` of ``mu = 0.6``; a
   touchdown 1 ms early then slips).
6. Phase rate, every point: ``c v >= 0.01`` [m/s] (tau increases along the step).
7. Swing (left) toe height, interior points ``0 < k < K-1`` (mesh points and midpoints):
   ``p_L,z(q_k) >= c_s 4 tau_k (1 - tau_k)`` with ``c_s = min(swing_clearance_m, a_2 -
   delta_2)`` (:func:`swing_clearance_function`): a clearance profile that is zero at lift-off
   and touchdown and ``c_s`` at mid-swing. ``swing_clearance_m`` (``SolverOptions``, 1-2 cm)
   is capped by the clearance target so the profile never exceeds the essential clearance
   constraint 12 (the profile peaks at ``tau = 0.5``, so it is ``<= a_2 - delta_2`` at every
   ``tau``, in particular at ``tau_c``). ``swing_clearance_m = 0`` gives the bare
   ``p_L,z >= 0``, which let a slow gait rest its toe on the ground at two interior points and
   dip 0.36 mm below between them. The profile is checked densely on the final Bezier gait by
   :func:`services.optimizer_worker.certify_checks.dense_swing_clearance`.
8. First point: ``p_R(q_0) = 0`` (stance toe at the origin), ``y_0 = 0``, ``yd_0 = 0``,
   ``theta_plus = c q_0``; the new swing toe lifts off: ``J_L,z(q_0) v_0 >= 0``.
9. Last point (pre-impact ``x^- = x_{K-1}``): ``theta_minus = c q_{K-1}``; ``dth >= 0.05`` m;
   ``J_L,z v_{K-1} <= 0`` (moving down); the stance toe is back at the origin,
   ``p_R(q_{K-1}) = 0`` (only its acceleration is constrained inside the step, as in FROST; this
   terminal condition stops a coarse mesh from trading stance-toe drift for step length).
   Implied, hence not imposed twice (a duplicate would make the Jacobian rank-deficient):
   ``p_L,z(q_{K-1}) = 0`` follows from 8 and 11, ``J_R v_0 = 0`` from 10 and 11.
10. Impact (plastic, left toe): ``D(q^-)(v^+ - v^-) - J_L(q^-)^T F = 0``, ``J_L(q^-) v^+ = 0``
    with ``v^+ = S v_0`` (so ``v_0 = S v^+``: the relabeled post-impact velocity); impulse
    ``F_z >= 0``, ``|F_x| <= mu_design F_z`` (the friction margin of 5 on the impulse, the
    same :func:`friction_cone_function`).
11. Periodicity (HZD): ``q_0[i] = (S q_{K-1})[i]`` for every ``i`` except base x (6).
12. Essential constraints (parameters ``a``, ``delta``; project order):
    velocity ``(q_{K-1,x} - q_{0,x}) / T`` in ``a_0 +- delta_0`` (the base, i.e. the top of the
    torso); ``clearance_tau = a_1`` exactly, by construction: the swing-toe height above the
    stance toe at phase ``tau = a_1`` **on the zero-dynamics manifold** (``q_act = b(a_1)``,
    pitch from ``c q = theta_plus + a_1 dth``) is ``>= a_2 - delta_2`` (a lower bound);
    impact velocity ``J_L,z(q_{K-1}) v_{K-1}`` in ``a_3 +- delta_3``; step length
    ``p_L,x(q_{K-1}) - p_R,x(q_{K-1})`` in ``a_4 +- delta_4``.
13. Box bounds: ``T`` in ``step_time_bounds_s``; ``|u| <= torque_limit_nm``; actuated joints
    within the hardware limits; ``|v_act| <= joint_velocity_limit_radps``. Generous boxes that
    only keep IPOPT's iterates sane (inactive at every solution seen): base x in [-2, 2] m,
    base z in [0.5, 2] m, pitch in [-1, 1] rad, base velocities within +-3 m/s, accelerations
    within +-500, ``f_x`` in [-2000, 2000] N, ``f_z`` in [0, 2000] N, ``alpha`` in [-pi, pi],
    ``F_x`` in [-50, 50] N s, ``F_z`` in [0, 100] N s.

Cost: mechanical cost of transport (paper Eq. MCOT), ``MCOT = int sum_i |u_i v_act,i| dt /
(m g d)``, ``d = q_{K-1,x} - q_{0,x}``, with the quadrature of the scheme (Simpson weights
``h/6 [1, 4, 1]`` per interval, or trapezoidal) and the smooth absolute value
``|x| ~ sqrt(x^2 + s^2) - s`` with ``s = SMOOTH_ABS_W = 0.3`` W (exact at 0, never above
``|x|``, below it by at most ``s``). Measured on the paper's a* (13 nodes, 8 cold seeds): with
``s = 0.01`` W IPOPT needs 130-540 iterations (the near-kink curvature ``1/s`` of the power of a
passive joint makes the Hessian strongly indefinite and the iterates crawl); with ``s = 0.3`` W
36-78 iterations, and the *exact* MCOT of the solution is within 1 % of the best found with
``s = 0.01`` W (0.0590 vs 0.0585); ``s = 1`` W costs 4.6 %. Slack variables for ``|x|`` (an
L1 split ``x = s+ - s-``) were slower still (230-850 iterations). Results report the MCOT with
the exact absolute value (``GaitNlp.evaluate``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import numpy.typing as npt

from services.optimizer_worker.dynamics import AmberDynamics, build_dynamics
from shared import bezier
from shared.errors import InputError
from shared.robot_model import NQ, NU, NV, AmberParams

FloatArray = npt.NDArray[np.float64]

N_ALPHA = 4 * (bezier.DEGREE + 1)
#: Smoothing of |P| in the MCOT integrand [W].
SMOOTH_ABS_W = 0.3
#: Minimum forward hip speed c v [m/s] and minimum phase range theta_minus - theta_plus [m].
MIN_PHASE_RATE_MPS = 0.01
MIN_PHASE_RANGE_M = 0.05
#: Number of entries of the NLP parameter vector: action (5) then delta (5).
N_PARAM = 10


@dataclass(frozen=True)
class NlpStructure:
    """Options that change the NLP's structure (a rebuild is needed when they change)."""

    n_nodes: int
    scheme: str
    epsilon: float
    min_normal_force_n: float
    #: Smoothing ``s`` of the MCOT's absolute value [W] (see the module docstring).
    smooth_abs_w: float = SMOOTH_ABS_W
    #: Design friction coefficient of constraints 5 and 10 [-]; None: the model's ``mu``
    #: (no friction margin; :class:`SolverOptions` defaults to ``0.8 mu``).
    mu_design: float | None = None
    #: Peak ``c`` of the swing-toe clearance profile of constraint 7 [m]; 0: ``p_L,z >= 0``.
    swing_clearance_m: float = 0.0

    @property
    def n_points(self) -> int:
        """Number of collocation points ``K``."""
        return 2 * self.n_nodes - 1 if self.scheme == "hermite_simpson" else self.n_nodes


@dataclass(frozen=True)
class Layout:
    """Index map of the decision vector (global block, then one block per point)."""

    n_points: int
    T: int = 0
    theta_plus: int = 1 + N_ALPHA
    theta_minus: int = 2 + N_ALPHA
    n_global: int = 5 + N_ALPHA
    n_point: int = NQ + NV + NV + NU + 2

    @property
    def alpha(self) -> slice:
        return slice(1, 1 + N_ALPHA)

    @property
    def impulse(self) -> slice:
        return slice(3 + N_ALPHA, 5 + N_ALPHA)

    @property
    def n_x(self) -> int:
        return self.n_global + self.n_points * self.n_point

    def point(self, k: int) -> dict[str, slice]:
        """Slices of ``q, v, a, u, lam`` of point ``k`` in the decision vector."""
        s = self.n_global + k * self.n_point
        return {
            "q": slice(s, s + NQ),
            "v": slice(s + NQ, s + NQ + NV),
            "a": slice(s + NQ + NV, s + NQ + 2 * NV),
            "u": slice(s + NQ + 2 * NV, s + NQ + 2 * NV + NU),
            "lam": slice(s + NQ + 2 * NV + NU, s + self.n_point),
        }

    def unpack(self, x: FloatArray) -> dict[str, FloatArray]:
        """Split a decision vector into named arrays (``q`` is ``(K, 7)`` etc.)."""
        x = np.asarray(x, dtype=float).ravel()
        pts = x[self.n_global :].reshape(self.n_points, self.n_point)
        return {
            "T": np.array(x[self.T]),
            "alpha": x[self.alpha].reshape(4, bezier.DEGREE + 1),
            "theta_plus": np.array(x[self.theta_plus]),
            "theta_minus": np.array(x[self.theta_minus]),
            "impulse": x[self.impulse],
            "q": pts[:, 0:NQ],
            "v": pts[:, NQ : NQ + NV],
            "a": pts[:, NQ + NV : NQ + 2 * NV],
            "u": pts[:, NQ + 2 * NV : NQ + 2 * NV + NU],
            "lam": pts[:, NQ + 2 * NV + NU :],
        }

    def pack(self, parts: dict[str, Any]) -> FloatArray:
        """Inverse of :meth:`unpack`."""
        x = np.zeros(self.n_x)
        x[self.T] = float(parts["T"])
        x[self.alpha] = np.asarray(parts["alpha"], dtype=float).ravel()
        x[self.theta_plus] = float(parts["theta_plus"])
        x[self.theta_minus] = float(parts["theta_minus"])
        x[self.impulse] = np.asarray(parts["impulse"], dtype=float)
        pts = np.concatenate(
            [np.asarray(parts[n], dtype=float) for n in ("q", "v", "a", "u", "lam")], axis=1
        )
        x[self.n_global :] = pts.ravel()
        return x


@dataclass
class _Constraints:
    """Constraint rows with bounds, collected block by block (named for diagnostics)."""

    exprs: list[ca.SX]
    lower: list[float]
    upper: list[float]
    blocks: list[tuple[str, int, int]]

    def add(self, name: str, expr: ca.SX, lower: float, upper: float) -> None:
        expr = ca.vec(expr)
        start = sum(int(e.numel()) for e in self.exprs)
        n = int(expr.numel())
        self.exprs.append(expr)
        self.lower.extend([lower] * n)
        self.upper.extend([upper] * n)
        self.blocks.append((name, start, start + n))


@dataclass(frozen=True)
class GaitNlp:
    """The symbolic NLP (built once per structure) and its numeric bounds.

    ``x`` is the decision vector (:class:`Layout`), ``p = [action (5), delta (5)]``.
    """

    params: AmberParams
    structure: NlpStructure
    layout: Layout
    dynamics: AmberDynamics
    x: ca.SX
    p: ca.SX
    f: ca.SX
    g: ca.SX
    lbg: FloatArray
    ubg: FloatArray
    lbx: FloatArray
    ubx: FloatArray
    blocks: tuple[tuple[str, int, int], ...]
    #: ``evaluate(x, p) -> essential (5), mcot_exact, clearance_height``
    evaluate: ca.Function


def virtual_constraint_function(params: AmberParams, *, epsilon: float) -> ca.Function:
    """``vc(q, v, a, alpha, theta_plus, theta_minus) -> y, yd, ydd, closed_loop, tau``.

    Shapes: ``q, v, a`` ``(7,)``; ``alpha`` ``(4, 6)`` [rad]; outputs ``(4,)`` [rad, rad/s,
    rad/s^2]; ``closed_loop = ydd + 2 eps yd + eps^2 y``; ``tau`` scalar [-].
    """
    c = params.phase_coefficients()
    q = ca.SX.sym("q", NQ)
    v = ca.SX.sym("v", NV)
    a = ca.SX.sym("a", NV)
    alpha = ca.SX.sym("alpha", 4, bezier.DEGREE + 1)
    th_p = ca.SX.sym("theta_plus")
    th_m = ca.SX.sym("theta_minus")
    dth = th_m - th_p
    tau = bezier.phase(q, c, th_p, th_m)
    tau_d = ca.dot(ca.DM(c), v) / dth
    tau_dd = ca.dot(ca.DM(c), a) / dth
    b0 = bezier.evaluate(alpha, tau)
    b1 = bezier.evaluate_d1(alpha, tau)
    b2 = bezier.evaluate_d2(alpha, tau)
    y = q[3:7] - b0
    yd = v[3:7] - b1 * tau_d
    ydd = a[3:7] - b2 * tau_d**2 - b1 * tau_dd
    closed = ydd + 2 * epsilon * yd + epsilon**2 * y
    return ca.Function(
        "virtual_constraints",
        [q, v, a, alpha, th_p, th_m],
        [y, yd, ydd, closed, tau],
        ["q", "v", "a", "alpha", "theta_plus", "theta_minus"],
        ["y", "yd", "ydd", "closed_loop", "tau"],
    )


def friction_cone_function(mu_design: float) -> ca.Function:
    """``friction_cone(force) -> cone``: the two faces of the design friction cone.

    ``force`` ``(2,)`` = ``[f_x, f_z]`` [N] (a contact force) or [N s] (an impulse);
    ``cone`` ``(2,)`` = ``[f_x - mu_design f_z, -f_x - mu_design f_z]``, both ``<= 0`` inside
    the cone ``|f_x| <= mu_design f_z`` (same unit as ``force``).
    """
    force = ca.SX.sym("force", 2)
    cone = ca.vertcat(force[0] - mu_design * force[1], -force[0] - mu_design * force[1])
    return ca.Function("friction_cone", [force], [cone], ["force"], ["cone"])


def friction_ratio(force: npt.ArrayLike) -> Any:
    """Friction use ``|f_x| / f_z`` [-] of contact forces or impulses (the figure of the cones
    of constraints 5 and 10; ``f_z`` floored at 1e-12).

    ``force`` ``(..., 2)`` = ``[f_x, f_z]`` [N] or [N s]; returns ``(...)``.
    """
    f = np.asarray(force, dtype=float)
    return np.abs(f[..., 0]) / np.maximum(f[..., 1], 1e-12)


def clearance_profile(tau: Any, peak_m: Any) -> Any:
    """Lower bound of the swing-toe height at phase ``tau``: ``peak_m 4 tau (1 - tau)`` [m].

    Zero at lift-off (``tau = 0``) and touchdown (``tau = 1``), ``peak_m`` at ``tau = 0.5``.
    Works on numpy and CasADi inputs.
    """
    return peak_m * 4.0 * tau * (1.0 - tau)


def clearance_peak(swing_clearance_m: Any, target_m: Any) -> Any:
    """Peak ``c_s = min(swing_clearance_m, a_2 - delta_2)`` of the clearance profile, at least 0
    [m]: ``swing_clearance_m`` capped by the clearance target ``target_m = a_2 - delta_2``
    (constraint 7). Works on floats and CasADi inputs.
    """
    return ca.fmax(0.0, ca.fmin(swing_clearance_m, target_m))


def swing_clearance_function(dyn: AmberDynamics) -> ca.Function:
    """``swing_clearance(q, tau, peak) -> height, margin`` of constraint 7.

    ``q`` ``(7,)`` [m, rad]; ``tau`` phase [-]; ``peak`` the profile's peak ``c_s`` [m];
    ``height`` = ``p_L,z(q)`` the swing-toe height above the ground [m]; ``margin`` =
    ``height - clearance_profile(tau, peak)`` [m], ``>= 0`` when the profile holds.
    """
    q = ca.SX.sym("q", NQ)
    tau = ca.SX.sym("tau")
    peak = ca.SX.sym("peak")
    p_L, _ = dyn.toe_pos(q)
    height = p_L[1]
    margin = height - clearance_profile(tau, peak)
    return ca.Function(
        "swing_clearance", [q, tau, peak], [height, margin], ["q", "tau", "peak"],
        ["height", "margin"],
    )


def manifold_configuration(
    params: AmberParams, alpha: Any, theta_plus: Any, theta_minus: Any, tau: Any
) -> Any:
    """Configuration ``q`` ``(7,)`` on the zero-dynamics manifold at phase ``tau``.

    Actuated joints from the Bezier outputs, pitch from ``c q = theta``, base placed so the
    right (stance) toe is at the origin. Works on numpy and CasADi inputs.
    """
    L = params.leg_length_m
    l1 = params.thigh_length_m
    b = bezier.evaluate(alpha, tau)
    theta = theta_plus + tau * (theta_minus - theta_plus)
    rh, rk = b[2], b[3]
    pitch = (theta - L * rh - (L - l1) * rk) / L
    # right toe relative to the base, from the link chain (see dynamics._down)
    lt = params.torso_length_m
    phi_t = pitch + rh
    phi_s = phi_t + rk
    sin: Any = np.sin if isinstance(b, np.ndarray) else ca.sin
    cos: Any = np.cos if isinstance(b, np.ndarray) else ca.cos
    toe_x = -lt * sin(pitch) - l1 * sin(phi_t) - params.shin_length_m * sin(phi_s)
    toe_z = -lt * cos(pitch) - l1 * cos(phi_t) - params.shin_length_m * cos(phi_s)
    if isinstance(b, np.ndarray):
        return np.array([-toe_x, -toe_z, pitch, b[0], b[1], b[2], b[3]])
    return ca.vertcat(-toe_x, -toe_z, pitch, b[0], b[1], b[2], b[3])


def build_nlp(params: AmberParams, structure: NlpStructure) -> GaitNlp:
    """Assemble the NLP in the house order: variables, objective, dynamics, path, boundary."""
    dyn = build_dynamics(params)
    K = structure.n_points
    N = structure.n_nodes
    hs = structure.scheme == "hermite_simpson"
    lay = Layout(n_points=K)
    c = ca.DM(params.phase_coefficients())
    mu = params.friction_coefficient
    mu_design = mu if structure.mu_design is None else structure.mu_design
    if not 0.0 <= mu_design <= mu:
        raise InputError(
            "structure.mu_design", f"{mu_design:g} is outside [0, mu = {mu:g}]",
            "use a design friction coefficient at most the model's mu",
        )
    cone = friction_cone_function(mu_design)
    swing = swing_clearance_function(dyn)
    S = ca.DM(dyn.S)
    B = ca.DM(dyn.B)
    vc = virtual_constraint_function(params, epsilon=structure.epsilon)

    # ---- variables ------------------------------------------------------------------------
    x = ca.SX.sym("x", lay.n_x)
    p = ca.SX.sym("p", N_PARAM)
    action, delta = p[0:5], p[5:10]
    T = x[lay.T]
    alpha = ca.reshape(x[lay.alpha], bezier.DEGREE + 1, 4).T  # row-major unpack
    th_p = x[lay.theta_plus]
    th_m = x[lay.theta_minus]
    F = x[lay.impulse]
    pts = [{n: x[s] for n, s in lay.point(k).items()} for k in range(K)]
    h = T / (N - 1)
    # peak of the swing clearance profile, capped by the clearance target (constraint 7)
    peak = clearance_peak(structure.swing_clearance_m, action[2] - delta[2])

    # ---- objective: MCOT ------------------------------------------------------------------
    if hs:
        w = np.zeros(K)
        for j in range(0, K - 1, 2):
            w[j] += 1 / 6
            w[j + 1] += 4 / 6
            w[j + 2] += 1 / 6
    else:
        w = np.zeros(K)
        for j in range(K - 1):
            w[j] += 0.5
            w[j + 1] += 0.5
    weights = w  # quadrature weights in units of h
    power_smooth = []
    power_exact = []
    for k in range(K):
        pw = pts[k]["u"] * pts[k]["v"][3:7]
        s = structure.smooth_abs_w
        power_smooth.append(ca.sum1(ca.sqrt(pw**2 + s**2) - s))
        power_exact.append(ca.sum1(ca.fabs(pw)))
    distance = pts[-1]["q"][0] - pts[0]["q"][0]
    mg = params.total_mass_kg * params.gravity_mps2
    energy_smooth = h * sum(float(weights[k]) * power_smooth[k] for k in range(K))
    energy_exact = h * sum(float(weights[k]) * power_exact[k] for k in range(K))
    f = energy_smooth / (mg * distance)

    cons = _Constraints([], [], [], [])
    # ---- dynamics -------------------------------------------------------------------------
    for k in range(K):
        q, v, a, u, lam = (pts[k][n] for n in ("q", "v", "a", "u", "lam"))
        _, J_R = dyn.toe_jac(q)
        res = dyn.inverse_dynamics(q, v, a) - B @ u - J_R.T @ lam
        cons.add(f"dynamics[{k}]", res, 0.0, 0.0)
        _, djv_R = dyn.toe_djv(q, v)
        cons.add(f"stance_accel[{k}]", J_R @ a + djv_R, 0.0, 0.0)

    def state(k: int) -> ca.SX:
        return ca.vertcat(pts[k]["q"], pts[k]["v"])

    def deriv(k: int) -> ca.SX:
        return ca.vertcat(pts[k]["v"], pts[k]["a"])

    if hs:
        for j in range(0, K - 1, 2):
            m, e = j + 1, j + 2
            cons.add(
                f"hs_interp[{j}]",
                state(m) - (state(j) + state(e)) / 2 - h / 8 * (deriv(j) - deriv(e)),
                0.0,
                0.0,
            )
            cons.add(
                f"hs_simpson[{j}]",
                state(e) - state(j) - h / 6 * (deriv(j) + 4 * deriv(m) + deriv(e)),
                0.0,
                0.0,
            )
    else:
        for j in range(K - 1):
            cons.add(
                f"trapezoid[{j}]", state(j + 1) - state(j) - h / 2 * (deriv(j) + deriv(j + 1)),
                0.0, 0.0,
            )

    # ---- path constraints -----------------------------------------------------------------
    for k in range(K):
        q, v, a, lam = (pts[k][n] for n in ("q", "v", "a", "lam"))
        vc_k = vc(q, v, a, alpha, th_p, th_m)
        cons.add(f"virtual_closed_loop[{k}]", vc_k[3], 0.0, 0.0)
        cons.add(f"normal_force[{k}]", lam[1], structure.min_normal_force_n, ca.inf)
        cons.add(f"friction[{k}]", cone(lam), -ca.inf, 0.0)
        cons.add(f"phase_rate[{k}]", ca.dot(c, v), MIN_PHASE_RATE_MPS, ca.inf)
        if 0 < k < K - 1:
            margin = swing(q, vc_k[4], peak)[1]
            cons.add(f"swing_height[{k}]", margin, 0.0, ca.inf)

    # ---- boundary and impact --------------------------------------------------------------
    q0, v0 = pts[0]["q"], pts[0]["v"]
    qT, vT = pts[-1]["q"], pts[-1]["v"]
    y0, yd0, *_ = vc(q0, v0, pts[0]["a"], alpha, th_p, th_m)
    _, p_R0 = dyn.toe_pos(q0)
    J_L0, _ = dyn.toe_jac(q0)
    cons.add("stance_position_0", p_R0, 0.0, 0.0)
    cons.add("virtual_y_0", y0, 0.0, 0.0)
    cons.add("virtual_yd_0", yd0, 0.0, 0.0)
    cons.add("theta_plus", th_p - ca.dot(c, q0), 0.0, 0.0)
    cons.add("swing_liftoff_0", (J_L0 @ v0)[1], 0.0, ca.inf)
    cons.add("theta_minus", th_m - ca.dot(c, qT), 0.0, 0.0)
    cons.add("phase_range", th_m - th_p, MIN_PHASE_RANGE_M, ca.inf)
    p_LT, p_RT = dyn.toe_pos(qT)
    J_LT, _ = dyn.toe_jac(qT)
    swing_vz = (J_LT @ vT)[1]
    cons.add("swing_down_T", swing_vz, -ca.inf, 0.0)
    cons.add("stance_position_T", p_RT, 0.0, 0.0)
    cons.add("impact", dyn.impact_residual(qT, vT, S @ v0, F), 0.0, 0.0)
    cons.add("impulse_normal", F[1], 0.0, ca.inf)
    cons.add("impulse_friction", cone(F), -ca.inf, 0.0)
    cons.add("periodicity", (q0 - S @ qT)[1:], 0.0, 0.0)

    # essential constraints: value - (a - delta) >= 0 and value - (a + delta) <= 0
    velocity_num = distance  # velocity * T
    cons.add("velocity_lo", velocity_num - (action[0] - delta[0]) * T, 0.0, ca.inf)
    cons.add("velocity_hi", velocity_num - (action[0] + delta[0]) * T, -ca.inf, 0.0)
    q_c = manifold_configuration(params, alpha, th_p, th_m, action[1])
    p_Lc, p_Rc = dyn.toe_pos(q_c)
    clearance = p_Lc[1] - p_Rc[1]
    cons.add("clearance", clearance - (action[2] - delta[2]), 0.0, ca.inf)
    cons.add("impact_velocity_lo", swing_vz - (action[3] - delta[3]), 0.0, ca.inf)
    cons.add("impact_velocity_hi", swing_vz - (action[3] + delta[3]), -ca.inf, 0.0)
    step = p_LT[0] - p_RT[0]
    cons.add("step_length_lo", step - (action[4] - delta[4]), 0.0, ca.inf)
    cons.add("step_length_hi", step - (action[4] + delta[4]), -ca.inf, 0.0)

    # ---- box bounds -----------------------------------------------------------------------
    lbx = np.full(lay.n_x, -np.inf)
    ubx = np.full(lay.n_x, np.inf)
    lbx[lay.alpha] = -np.pi
    ubx[lay.alpha] = np.pi
    lbx[lay.impulse] = [-50.0, 0.0]
    ubx[lay.impulse] = [50.0, 100.0]
    tq = params.torque_limit_nm
    vlim = params.joint_velocity_limit_radps
    for k in range(K):
        sl = lay.point(k)
        lbx[sl["q"]] = [-2.0, 0.5, -1.0, *params.joint_lower]
        ubx[sl["q"]] = [2.0, 2.0, 1.0, *params.joint_upper]
        lbx[sl["v"]] = [-3.0, -3.0, -vlim, -vlim, -vlim, -vlim, -vlim]
        ubx[sl["v"]] = [3.0, 3.0, vlim, vlim, vlim, vlim, vlim]
        lbx[sl["a"]] = -500.0
        ubx[sl["a"]] = 500.0
        lbx[sl["u"]] = -tq
        ubx[sl["u"]] = tq
        lbx[sl["lam"]] = [-2000.0, 0.0]
        ubx[sl["lam"]] = [2000.0, 2000.0]

    g = ca.vertcat(*cons.exprs)
    essential = ca.vertcat(distance / T, action[1], clearance, swing_vz, step)
    evaluate = ca.Function(
        "evaluate",
        [x, p],
        [essential, energy_exact / (mg * distance), f],
        ["x", "p"],
        ["essential", "mcot", "mcot_smooth"],
    )
    return GaitNlp(
        params=params,
        structure=structure,
        layout=lay,
        dynamics=dyn,
        x=x,
        p=p,
        f=f,
        g=g,
        lbg=np.array(cons.lower),
        ubg=np.array(cons.upper),
        lbx=lbx,
        ubx=ubx,
        blocks=tuple(cons.blocks),
        evaluate=evaluate,
    )


def resample(source: GaitNlp, x: FloatArray, target: GaitNlp) -> FloatArray:
    """A solution of ``source`` interpolated onto ``target``'s mesh (linear in ``t / T``).

    Global variables are copied; every per-point array is interpolated over normalized time.
    The result is clipped to ``target``'s bounds (an initial guess for a finer mesh).
    """
    parts = source.layout.unpack(x)
    s_from = np.linspace(0.0, 1.0, source.structure.n_points)
    s_to = np.linspace(0.0, 1.0, target.structure.n_points)
    out: dict[str, Any] = dict(parts)
    for name in ("q", "v", "a", "u", "lam"):
        arr = parts[name]
        out[name] = np.stack(
            [np.interp(s_to, s_from, arr[:, j]) for j in range(arr.shape[1])], axis=1
        )
    return np.clip(target.layout.pack(out), target.lbx, target.ubx)


def point_times(structure: NlpStructure, step_time_s: float) -> FloatArray:
    """``(K,)`` times of the collocation points [s]."""
    return np.linspace(0.0, step_time_s, structure.n_points)


# ---- initial guess ------------------------------------------------------------------------
@dataclass(frozen=True)
class SeedGait:
    """A walking gait to build a cold initial guess from (Bezier outputs and phase range).

    Attributes:
        alpha: ``(4, 6)`` project-order Bezier coefficients [rad].
        theta_plus: phase start [m]; theta_minus: phase end [m].
        step_time_s: step duration [s].
        action: the essential-constraint targets it was solved for (project order).
    """

    alpha: FloatArray
    theta_plus: float
    theta_minus: float
    step_time_s: float
    action: FloatArray


#: The paper's released AMBER-P a* gait (ICRA 2021 data, ``visited_actions[19]``: Bezier
#: coefficients converted with :func:`bezier.paper_to_project_alpha`, phase range ``pposition``,
#: step time ``T_v1``): the default cold-start seed (an initial guess, never a result).
PAPER_ASTAR_SEED = SeedGait(
    alpha=bezier.paper_to_project_alpha(
        [
            [0.379344558121498, 0.3134149383758208, 0.11822515891655651,
             0.07363849643644102, 0.25585086966217463, 0.4317398752245695],
            [-0.5390909293389993, -0.4265287534149148, -0.2887399052833422,
             -0.03592988150173854, -0.1747183326866669, -0.18685423620200495],
            [-0.18538282631347025, -0.2136253429675038, -0.3292850144779579,
             -0.6557708986546358, -0.7011255687654945, -0.5396119666957144],
            [0.431226343232619, 0.63524204181871, 1.0706097560959251,
             0.9228329797663686, 0.5569096311559386, 0.3783624903270727],
        ]
    ),
    theta_plus=-0.17893825141427408,
    theta_minus=0.15458531922781998,
    step_time_s=0.74594419,
    action=np.array([0.4398542862689513, 0.542470997444577, 0.07589026659652885,
                     -0.6040205112515971, 0.31901713490754346]),
)


def guess_from_seed(
    nlp: GaitNlp, seed: SeedGait, *, step_time_s: float | None = None
) -> FloatArray:
    """A decision vector from a seed gait on its zero-dynamics manifold.

    ``step_time_s`` overrides the seed's step time (the path is retimed uniformly).

    The phase is taken linear in time, ``tau = t / T``; positions from
    :func:`manifold_configuration`, velocities and accelerations by differentiating it
    (central differences in tau), torques and contact forces from a least-squares inverse of the
    dynamics, and the impulse from the impact map.
    """
    lay = nlp.layout
    K = nlp.structure.n_points
    T = seed.step_time_s if step_time_s is None else float(step_time_s)
    taus = np.linspace(0.0, 1.0, K)
    eps = 1e-4

    def qf(tau: float) -> FloatArray:
        return np.asarray(
            manifold_configuration(nlp.params, seed.alpha, seed.theta_plus, seed.theta_minus, tau),
            dtype=float,
        )

    q = np.stack([qf(t) for t in taus])
    v = np.stack([(qf(t + eps) - qf(t - eps)) / (2 * eps) / T for t in taus])
    a = np.stack([(qf(t + eps) - 2 * qf(t) + qf(t - eps)) / eps**2 / T**2 for t in taus])
    dyn = nlp.dynamics
    u = np.zeros((K, NU))
    lam = np.zeros((K, 2))
    for k in range(K):
        D = np.asarray(dyn.mass_matrix(q[k]))
        hv = np.asarray(dyn.bias(q[k], v[k])).ravel()
        J_R = np.asarray(dyn.toe_jac(q[k])[1])
        A = np.hstack([dyn.B, J_R.T])
        sol, *_ = np.linalg.lstsq(A, D @ a[k] + hv, rcond=None)
        u[k] = np.clip(sol[:NU], -nlp.params.torque_limit_nm, nlp.params.torque_limit_nm)
        lam[k] = sol[NU:]
        lam[k, 1] = max(lam[k, 1], nlp.structure.min_normal_force_n)
    impulse = np.asarray(dyn.impact(q[-1], v[-1])[2]).ravel()
    parts = {
        "T": T,
        "alpha": seed.alpha,
        "theta_plus": seed.theta_plus,
        "theta_minus": seed.theta_minus,
        "impulse": impulse,
        "q": q,
        "v": v,
        "a": a,
        "u": u,
        "lam": lam,
    }
    return np.clip(lay.pack(parts), nlp.lbx, nlp.ubx)
