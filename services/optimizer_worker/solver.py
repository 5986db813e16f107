"""Solve the HZD gait NLP with IPOPT: one :class:`GaitSolver` per process and option set.

:class:`GaitSolver` builds the NLP of :mod:`services.optimizer_worker.collocation` once (for an
:class:`AmberParams` and a :class:`SolverOptions`) and re-solves it for each action, the action
and the essential-constraint half-widths entering as NLP parameters. :func:`solve_gait` is the
task-facing edge: it validates a :class:`GaitRequest` and reuses a per-process solver.

Starts:

* cold: the nearest seed gait (by default the paper's released AMBER-P a* gait,
  :data:`collocation.PAPER_ASTAR_SEED`) laid on its zero-dynamics manifold and retimed to
  ``step_length / velocity`` of the action, solved first on a coarse mesh
  (:data:`COARSE_NODES`), whose solution, resampled, starts the solve on the requested mesh
  (the seed directly if the coarse solve fails);
* warm: a previous solution of the same NLP (primal, and duals when given), IPOPT's
  ``warm_start_init_point``. A warm attempt is capped at :data:`WARM_MAX_ITER` iterations; if it
  does not converge (a far or poor neighbour) the solve is retried once cold.

Which start: :meth:`GaitSolver.choose_start` (the workers' policy) takes the nearer, in grid
steps, of a cached neighbour and the nearest entry of the seed library
(:mod:`services.optimizer_worker.seeds`: 108 solved gaits covering the grid within 2.24 grid
steps), and cold when neither is within 3 grid steps (a neighbour 3-4 steps away often took
more iterations than cold; ``benchmarks/solver_tail_bench.py`` compares the policies).

``max_wall_time_s`` bounds the whole solve, all attempts together: each IPOPT run has it as
``max_wall_time`` and the iteration callback stops a later attempt once the solve's deadline has
passed. The result's ``iterations`` and ``wall_time_s`` are the totals over all attempts and its
message says which attempts ran.

Budget under load (``GaitSolver(max_slowdown=k)``, issue 12): the budget ``max_wall_time_s``
is then counted in CPU seconds of the solving process (``time.process_time``: one thread,
``OMP_NUM_THREADS=1``), i.e. in wall seconds of an unloaded core, and the wall clock is only a
bound, ``k`` times the budget. A worker that shares its core with others gets a share ``1/s``
of it; its wall time stretches by ``s`` while the work it does, and its CPU time, do not, so
the same gait converges within the same budget at any load up to ``k`` (its measured
slowdown is ``wall / CPU`` time, continuously, with no calibration). A solve stopped by either
bound is ``timed_out`` (status ``Maximum_CpuTime_Exceeded`` or ``Maximum_WallTime_Exceeded``):
not a verdict on the action. ``k = 1`` (the default) is the fixed wall-time cap. Where vCPUs
share a physical core (SMT, a VM's steal time) CPU time itself stretches under contention
(1.2-1.5 x on the 2-vCPU test machine, against 2-5 x in wall time), so the budget absorbs most
of a slowdown, not all of it.

IPOPT settings measured on this problem (see ``benchmarks/solve_bench.py``): the objective is
scaled by 10 (the MCOT is ~0.06 while the constraints are O(1..100); unscaled, the monotone
barrier update drives mu to 1e-6 within ~20 iterations and the iterates crawl); MUMPS with
the AMD ordering (``mumps_pivot_order=0``: 9 ms of CPU per iteration at 10 nodes against 13-14 ms
with the default AMF). Warm starts use the previous duals with ``mu_init=1e-2`` and bound pushes
of 1e-3: over 13 neighbour pairs 3-6 grid steps apart, median 63 iterations and no failure,
against 73 with ``mu_init=1e-4`` (one failure) and 81 for a primal-only start.

Meshes: a step of time ``T`` on ``N`` nodes has the mesh interval ``h = T / (N - 1)``; slow steps
on the 16-node mesh are under-resolved (a held-out gait with T = 1.37 s, h = 92 ms, walks 2.5 %
faster than optimized after 30 forward-simulated steps; 24 nodes: 0.18 %). The solver
therefore has two meshes (``SolverOptions.n_nodes`` = 16 and ``fine_n_nodes`` = 24,
sharing the 10-node coarse start; the 24-node one built on first need, :attr:`GaitSolver.fine`)
and picks one per action from the predicted step time
``step_length / velocity`` (both are actions): the fine mesh when ``T / (n_nodes - 1)`` would
exceed ``max_mesh_interval_s``. A solution on the 16-node mesh whose actual ``T`` exceeds the
threshold after all is re-solved on the fine mesh from its resampled iterate. A warm start
from either mesh is accepted (resampled, primal only, when it is from the other one).
Measured (30 forward-simulated steps, worst relative error of step time / velocity / step
length, ``benchmarks/solve_bench.py``): on 16 nodes, T = 1.03 s (h = 69 ms): 0.08-0.60 % over
five grid gaits (hence the threshold of 65 ms, T <= 0.975 s on 16 nodes, for a margin below
the 1 % target); T = 0.80-0.82 s (h = 53-55 ms): 0.10-0.11 %; on 24 nodes T = 1.17 s:
0.15 %, T = 1.34-1.37 s (the slow corner, h = 58-60 ms): 0.06-0.51 %.

Friction and clearance margins (``SolverOptions.mu_design``, default ``0.8 mu``, and
``swing_clearance_m``) are structural constants of the NLP; ``mu_design > mu`` is refused.

Certification (``SolverOptions.certify``, default on): a converged gait is certified by
:func:`services.optimizer_worker.certify.certify_gait` (30-step drift, the Poincare estimate on
the same walk, dense toe height, friction and touchdown-timing margins, 1 kHz robot-simulator
replays) and carries ``GaitResult.certificate``; a gait that fails a check is
``success=False``, status ``Uncertified``, its message naming the failed checks. A drift failure
on the 16-node mesh is first re-solved once on the fine mesh. The certificate's Poincare
stability is the result's ``stability`` (no second simulation).

The same action with the same warm start gives the same result (IPOPT and MUMPS are
deterministic on one thread).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from services.optimizer_worker import collocation as col
from services.optimizer_worker.seeds import (
    DEFAULT_MAX_START_DISTANCE,
    SeedLibrary,
    Start,
    choose_start,
)
from shared.action_space import ActionSpace
from shared.errors import InputError
from shared.physical_rules import RULES
from shared.robot_model import AmberParams
from shared.schemas.gait import (
    TIMEOUT_STATUSES,
    UNCERTIFIED_STATUS,
    EssentialValues,
    GaitRequest,
    GaitResult,
    GaitTrajectory,
    SolverOptions,
    Stability,
    WarmStart,
)

#: ``progress(iteration, objective)`` called once per IPOPT iteration.
ProgressCallback = Callable[[int, float], None]
#: ``should_stop()`` asked once per IPOPT iteration and before the certificate: True ends the
#: solve as :data:`CANCELLED_STATUS` (cooperative cancellation; it must be cheap: throttle it).
StopCheck = Callable[[], bool]
#: Status of a solve stopped by its ``should_stop`` hook (``success=False``; nobody wants it).
CANCELLED_STATUS = "Cancelled"

OBJECTIVE_SCALING = 10.0
#: Iteration cap of a warm-started attempt; past it the solve restarts cold (see ``solve``).
WARM_MAX_ITER = 150
#: Mesh of the coarse solve a cold solve starts from (see ``GaitSolver._cold_solve``).
COARSE_NODES = 10
#: The certificate starts no simulation later than this past the solve's deadline
#: (``max_wall_time_s``), in seconds of an unloaded core: scaled by the slowdown the solve
#: measured (at most ``max_slowdown``), like the budget; the workers' Celery hard limit is
#: ``max_slowdown`` x (the solve limit + 14 s) [s].
CERTIFY_GRACE_S = 6.0
#: ``SolverOptions.mu_design = None`` means this fraction of the model's ``mu``.
DEFAULT_MU_DESIGN_FRACTION = RULES.mu_design_fraction


def design_friction_coefficient(params: AmberParams, options: SolverOptions) -> float:
    """The NLP's design friction coefficient ``mu_design`` [-] (default ``0.8 mu``).

    Raises:
        InputError: ``options.mu_design`` exceeds the model's friction coefficient.
    """
    mu = params.friction_coefficient
    if options.mu_design is None:
        return RULES.mu_design(params)
    if options.mu_design > mu:
        raise InputError(
            "options.mu_design",
            f"{options.mu_design:g} is above the model's friction coefficient mu = {mu:g} "
            "(a gait designed on it would slip)",
            f"use a design coefficient at most mu, e.g. the default None "
            f"({DEFAULT_MU_DESIGN_FRACTION:g} mu = {DEFAULT_MU_DESIGN_FRACTION * mu:g})",
        )
    return float(options.mu_design)


class _IterationForwarder(ca.Callback):
    """IPOPT iteration callback that forwards to a replaceable Python target."""

    def __init__(self, nx: int, ng: int, n_p: int) -> None:
        ca.Callback.__init__(self)
        self._sizes = {"x": nx, "f": 1, "g": ng, "lam_x": nx, "lam_g": ng, "lam_p": n_p}
        self.target: ProgressCallback | None = None
        self.iteration = 0
        #: ``clock()`` after which IPOPT is asked to stop (the whole solve's wall bound).
        self.deadline: float | None = None
        #: ``cpu_clock()`` after which IPOPT is asked to stop (the solve's CPU budget; None:
        #: the wall bound alone).
        self.cpu_deadline: float | None = None
        self.clock: Callable[[], float] = time.perf_counter
        self.cpu_clock: Callable[[], float] = time.process_time
        #: The solve's cooperative cancellation hook (None: none); True asks IPOPT to stop.
        self.should_stop: StopCheck | None = None
        #: The last stop was asked by ``should_stop`` (not by the deadline).
        self.stop_requested = False
        self.construct("iteration_forwarder", {})

    def get_n_in(self) -> int:
        return int(ca.nlpsol_n_out())

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return str(ca.nlpsol_out(i))

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n = self._sizes[str(ca.nlpsol_out(i))]
        return ca.Sparsity.dense(n, 1) if n != 1 else ca.Sparsity.scalar()

    def eval(self, arg: Sequence[Any]) -> list[int]:
        if self.target is not None:
            self.target(self.iteration, float(arg[1]))
        self.iteration += 1
        # A non-zero return asks IPOPT to stop (status User_Requested_Stop).
        stop = self.expired() is not None
        if not stop and self.should_stop is not None and self.should_stop():
            self.stop_requested = stop = True
        return [int(stop)]

    def expired(self) -> str | None:
        """The IPOPT status of a spent budget (the CPU budget first), or None: time left."""
        if self.cpu_deadline is not None and self.cpu_clock() > self.cpu_deadline:
            return "Maximum_CpuTime_Exceeded"
        if self.deadline is not None and self.clock() > self.deadline:
            return "Maximum_WallTime_Exceeded"
        return None


@dataclass(frozen=True)
class _Solution:
    x: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    status: str
    message: str
    iterations: int
    wall_time_s: float
    #: CPU seconds of the same IPOPT runs (``cpu_clock``).
    cpu_time_s: float = 0.0


class GaitSolver:
    """The gait NLP built once; :meth:`solve` re-solves it for each action.

    Args:
        params: the robot model.
        options: NLP structure and IPOPT settings.
        seeds: cold-start seed gaits; the nearest one (action space scaled by the
            discretization) is used. Default: the seed library's gaits when a library is given
            (:meth:`SeedLibrary.seed_gaits`), else the paper's a* gait.
        action_space: bounds the actions are validated against (paper Table I by default).
        smooth_abs_w: smoothing of the MCOT's absolute value [W] (a smaller value is closer to
            the exact MCOT but much slower to solve; benchmarks use it for reference solves).
        coarse_nodes: mesh of the coarse solve that starts a cold solve (None: start the
            fine mesh from the seed directly); unused when ``options.n_nodes`` is not larger.
        seed_library: solved gaits across the grid that :meth:`choose_start` may start from
            (:mod:`services.optimizer_worker.seeds`); it must solve this NLP.
        max_slowdown: ``k >= 1``: ``options.max_wall_time_s`` is a CPU-time budget and the
            wall time is bounded by ``k`` times it (see the module docstring); 1: a wall-time
            cap.
        clock, cpu_clock: the wall and CPU clocks of the budget [s] (injectable for tests).

    Raises:
        InputError: ``options.mu_design`` is above the model's friction coefficient, or the
            seed library was built for another NLP.
    """

    def __init__(
        self,
        params: AmberParams | None = None,
        options: SolverOptions | None = None,
        *,
        seeds: Sequence[col.SeedGait] | None = None,
        action_space: ActionSpace | None = None,
        smooth_abs_w: float = col.SMOOTH_ABS_W,
        coarse_nodes: int | None = COARSE_NODES,
        seed_library: SeedLibrary | None = None,
        max_slowdown: float = 1.0,
        clock: Callable[[], float] = time.perf_counter,
        cpu_clock: Callable[[], float] = time.process_time,
    ) -> None:
        t0 = time.perf_counter()
        if not max_slowdown >= 1.0:
            raise InputError(
                "max_slowdown", f"is {max_slowdown!r}, below 1",
                "pass 1 for a wall-time cap, or the largest slowdown a solve may run at",
            )
        self.max_slowdown = float(max_slowdown)
        self._clock = clock
        self._cpu_clock = cpu_clock
        self.params = params if params is not None else AmberParams()
        self.options = options if options is not None else SolverOptions()
        if seed_library is not None and not seed_library.matches(
            self.params.model_id, self.options
        ):
            raise InputError(
                "seed_library",
                "was built for another model or NLP (its fingerprint differs from these options')",
                "pass no library for these options, or rebuild one for them with seeds_build",
            )
        #: Solved gaits :meth:`choose_start` may start from (None: neighbours or cold only).
        self.seed_library = seed_library
        self.action_space = action_space if action_space is not None else (
            ActionSpace.paper_default()
        )
        if seeds:
            self.seeds = list(seeds)
        elif seed_library is not None and len(seed_library):
            self.seeds = seed_library.seed_gaits()  # nearest by grid steps, as below
        else:
            self.seeds = [col.PAPER_ASTAR_SEED]
        o = self.options
        self.mu_design = design_friction_coefficient(self.params, o)
        self.structure = col.NlpStructure(
            n_nodes=o.n_nodes,
            scheme=o.scheme,
            epsilon=o.epsilon,
            min_normal_force_n=o.min_normal_force_n,
            smooth_abs_w=smooth_abs_w,
            mu_design=self.mu_design,
            swing_clearance_m=o.swing_clearance_m,
        )
        self.nlp = col.build_nlp(self.params, self.structure)
        nlp = self.nlp
        self._lbx = nlp.lbx.copy()
        self._ubx = nlp.ubx.copy()
        self._lbx[nlp.layout.T], self._ubx[nlp.layout.T] = o.step_time_bounds_s
        self._g = ca.Function("g", [nlp.x, nlp.p], [nlp.g])
        self._forwarder = _IterationForwarder(nlp.layout.n_x, int(nlp.g.numel()), col.N_PARAM)
        self._forwarder.clock = clock
        self._forwarder.cpu_clock = cpu_clock
        problem = {"x": nlp.x, "p": nlp.p, "f": nlp.f, "g": nlp.g}
        base: dict[str, Any] = {
            "print_time": False,
            "iteration_callback": self._forwarder,
            "ipopt.print_level": o.print_level,
            "ipopt.sb": "yes",
            "ipopt.tol": o.tol,
            "ipopt.constr_viol_tol": o.constr_viol_tol,
            "ipopt.max_iter": o.max_iter,
            # IPOPT's own limits per run (the iteration callback bounds all runs together)
            "ipopt.max_wall_time": o.max_wall_time_s * self.max_slowdown,
            **({"ipopt.max_cpu_time": o.max_wall_time_s} if self.max_slowdown > 1.0 else {}),
            "ipopt.obj_scaling_factor": OBJECTIVE_SCALING,
            "ipopt.linear_solver": "mumps",
            "ipopt.mumps_pivot_order": 0,
        }
        warm: dict[str, Any] = {
            **base,
            "ipopt.max_iter": min(o.max_iter, WARM_MAX_ITER),
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-3,
            "ipopt.warm_start_slack_bound_push": 1e-3,
            "ipopt.warm_start_mult_bound_push": 1e-3,
            "ipopt.mu_init": 1e-2,
        }
        self._cold = ca.nlpsol("gait_cold", "ipopt", problem, base)
        self._coarse: GaitSolver | None = None
        if coarse_nodes is not None and coarse_nodes < o.n_nodes:
            self._coarse = GaitSolver(
                self.params,
                o.model_copy(update={"n_nodes": coarse_nodes, "fine_n_nodes": None}),
                seeds=self.seeds,
                action_space=self.action_space,
                smooth_abs_w=smooth_abs_w,
                coarse_nodes=None,
                max_slowdown=max_slowdown,
                clock=clock,
                cpu_clock=cpu_clock,
            )
        self._warm = ca.nlpsol("gait_warm", "ipopt", problem, warm)
        self._smooth_abs_w = smooth_abs_w
        #: Options of the finer mesh for slow steps (None: no finer mesh); see :attr:`fine`.
        self._fine_options: SolverOptions | None = None
        if o.fine_n_nodes is not None and o.fine_n_nodes > o.n_nodes:
            self._fine_options = o.model_copy(
                update={"n_nodes": o.fine_n_nodes, "fine_n_nodes": None}
            )
        self._fine: GaitSolver | None = None
        #: This mesh and its coarse start; the fine mesh is built on first need (:attr:`fine`).
        self.build_time_s = time.perf_counter() - t0

    # ---- public API -----------------------------------------------------------------------
    @property
    def fine(self) -> GaitSolver | None:
        """The finer mesh for slow steps (shares this solver's coarse start), or None.

        Built on first need (about twice the build of the 16-node mesh): a solve whose
        predicted step time needs it builds it before its wall-time budget starts; a solve that
        needs it only after a first solution (a slower step than predicted, a drift failure)
        builds it within its budget. Built or not, the same solve gives the same result.
        """
        if self._fine is None and self._fine_options is not None:
            fine = GaitSolver(
                self.params,
                self._fine_options,
                seeds=self.seeds,
                action_space=self.action_space,
                smooth_abs_w=self._smooth_abs_w,
                coarse_nodes=None,
                max_slowdown=self.max_slowdown,
                clock=self._clock,
                cpu_clock=self._cpu_clock,
            )
            # its cold start: this solver's coarse start, or this mesh itself when it is the
            # coarse one (n_nodes <= coarse_nodes)
            fine._coarse = self._coarse if self._coarse is not None else self
            # built during a solve: that solve's deadline and stop hook (solve() sets them again
            # for the next)
            fine._forwarder.deadline = self._forwarder.deadline
            fine._forwarder.cpu_deadline = self._forwarder.cpu_deadline
            fine._forwarder.should_stop = self._forwarder.should_stop
            self._fine = fine
        return self._fine

    @property
    def n_x(self) -> int:
        """Length of the decision vector (of :attr:`WarmStart.x`)."""
        return self.nlp.layout.n_x

    def mesh_for(self, step_time_s: float) -> GaitSolver:
        """The mesh for a step of ``step_time_s`` [s]: this one, or :attr:`fine` when the
        interval ``step_time_s / (n_nodes - 1)`` would exceed ``max_mesh_interval_s``."""
        h = step_time_s / (self.options.n_nodes - 1)
        fine = self.fine if h > self.options.max_mesh_interval_s else None
        return fine if fine is not None else self

    def predicted_step_time_s(self, action: np.ndarray) -> float:
        """``step_length / velocity`` of the action, within the step-time bounds [s]."""
        lo, hi = self.options.step_time_bounds_s
        return float(np.clip(action[4] / action[0], lo, hi))

    def parameters(self, action: np.ndarray) -> np.ndarray:
        """``(10,)`` NLP parameter vector ``[action, delta]``."""
        return np.concatenate([np.asarray(action, dtype=float), np.asarray(self.options.delta)])

    def choose_start(
        self,
        action: Sequence[float] | np.ndarray,
        *,
        neighbour: tuple[WarmStart, float] | None = None,
        max_distance: float = DEFAULT_MAX_START_DISTANCE,
    ) -> Start:
        """The start of a solve of ``action``: the nearer of the seed library's nearest entry
        and ``neighbour`` (a solution of this NLP and its distance [grid steps]) within
        ``max_distance``, else cold (:func:`services.optimizer_worker.seeds.choose_start`).
        Pass its ``warm_start`` to :meth:`solve`."""
        a = self.action_space.check(action)
        return choose_start(
            a, self.action_space, library=self.seed_library, neighbour=neighbour,
            max_distance=max_distance,
        )

    def seed_distance(self, action: Sequence[float] | np.ndarray) -> float | None:
        """Distance [grid steps] of the seed library's entry nearest ``action`` (None without a
        library)."""
        if self.seed_library is None or not len(self.seed_library):
            return None
        return self.seed_library.nearest(self.action_space.check(action), self.action_space)[1]

    def initial_guess(self, action: np.ndarray) -> np.ndarray:
        """Cold initial guess for ``action`` from the nearest seed gait."""
        space = self.action_space
        seed = min(
            self.seeds,
            key=lambda s: float(np.linalg.norm(space.scaled(s.action) - space.scaled(action))),
        )
        T = self.predicted_step_time_s(action)
        return col.guess_from_seed(self.nlp, seed, step_time_s=T)

    def solve(
        self,
        action: Sequence[float] | np.ndarray,
        *,
        warm_start: WarmStart | None = None,
        progress: ProgressCallback | None = None,
        should_stop: StopCheck | None = None,
    ) -> GaitResult:
        """Solve the gait NLP for ``action`` (project order, see :mod:`shared.action_space`).

        Args:
            action: ``(5,)`` essential-constraint targets [m/s, -, m, m/s, m].
            warm_start: a previous solution of this same NLP (same model and options), on either
                mesh. Its duals are used when both ``lam_g`` and ``lam_x`` fit the mesh chosen
                for ``action``, else a primal start (resampled from the other mesh).
            progress: called as ``progress(iteration, objective)`` every IPOPT iteration.
            should_stop: asked every IPOPT iteration and before the certificate (and the
                Poincare estimate); once it returns True the solve ends at once with status
                :data:`CANCELLED_STATUS` (no further attempt).

        Returns:
            The result; ``success=False`` when IPOPT does not converge or the solution violates
            a constraint by more than ``options.constr_viol_tol``, or it was cancelled.

        Raises:
            InputError: the action is outside the action space or the warm start does not fit.
        """
        a = self.action_space.check(action)
        p = self.parameters(a)
        mesh = self.mesh_for(self.predicted_step_time_s(a))  # (may build the fine mesh)
        budget_s = self.options.max_wall_time_s
        started = (self._clock(), self._cpu_clock())
        deadline = started[0] + budget_s * self.max_slowdown
        cpu_deadline = started[1] + budget_s if self.max_slowdown > 1.0 else None
        for s in (self, self._coarse, self._fine):
            if s is not None:
                s._forwarder.iteration = 0
                s._forwarder.deadline = deadline
                s._forwarder.cpu_deadline = cpu_deadline
                s._forwarder.should_stop = should_stop
                s._forwarder.stop_requested = False
        if warm_start is not None:
            fitted = self._fit_warm_start(warm_start, mesh)
            sol = mesh._run(np.asarray(fitted.x, dtype=float), p, fitted, progress)
            if (
                sol.status not in ("Solve_Succeeded", CANCELLED_STATUS)
                and self._forwarder.expired() is None
            ):
                # A far or poor warm start: retry once cold.
                retry = mesh._cold_solve(a, p, progress)
                note = (
                    f"cold retry after the warm start ended with {sol.status} at "
                    f"{sol.iterations} iterations"
                )
                sol = _chain(sol, retry, note)
        else:
            sol = mesh._cold_solve(a, p, progress)
        if (
            sol.status == "Solve_Succeeded"
            and mesh is self
            and self._fine_options is not None
            and self._forwarder.expired() is None
            and self.mesh_for(float(sol.x[self.nlp.layout.T])) is not self
        ):
            # the step came out slower than predicted: too coarse a mesh for it
            T = float(sol.x[self.nlp.layout.T])
            sol, mesh = self._refine(sol, p, progress, (
                f"T = {T:.3f} s gives h = {1e3 * T / (self.options.n_nodes - 1):.0f} ms on "
                f"{self.options.n_nodes} nodes, above max_mesh_interval_s"
            ))
        result = mesh._result(a, p, sol, warm_started=warm_start is not None)
        result = result.model_copy(update={"options_hash": self.options.options_hash()})
        if result.success and should_stop is not None and should_stop():
            return result.model_copy(update={  # before the certificate's seconds of simulation
                "success": False,
                "status": CANCELLED_STATUS,
                "message": f"{_MESSAGES[CANCELLED_STATUS]}, before the certificate",
            })
        if result.success and self.options.certify:
            return self._certified(result, a, p, sol, mesh, started, progress)
        if result.success and self.options.poincare_stability:
            stability = gait_stability(result, self.params, epsilon=self.options.epsilon)
            result = result.model_copy(update={"stability": stability})
        return result

    def _refine(
        self, sol: _Solution, p: np.ndarray, progress: ProgressCallback | None, why: str
    ) -> tuple[_Solution, GaitSolver]:
        """Re-solve ``sol`` of this (coarser) mesh on :attr:`fine`, started from ``sol``
        resampled: the chained totals, with a note saying why, and the fine mesh."""
        fine = self.fine
        assert fine is not None
        fine._forwarder.iteration = self._forwarder.iteration
        refined = fine._run(col.resample(self.nlp, sol.x, fine.nlp), p, None, progress)
        note = f"re-solved on the {fine.options.n_nodes}-node mesh: {why}"
        return _chain(sol, refined, note), fine

    def _certified(
        self,
        result: GaitResult,
        a: np.ndarray,
        p: np.ndarray,
        sol: _Solution,
        mesh: GaitSolver,
        started: tuple[float, float],
        progress: ProgressCallback | None,
    ) -> GaitResult:
        """``result`` with its certificate (and the stability it computed); a gait that fails
        a check is ``success=False``, status ``Uncertified``, after one re-solve on the fine
        mesh when the failure is the forward-simulation drift (a mesh too coarse for it).
        ``started``: the solve's ``(clock(), cpu_clock())`` at its start."""
        from services.optimizer_worker.certify import (
            certify_gait,
            drift_failed,
            failed_for_time_only,
        )

        def certified(r: GaitResult) -> GaitResult:
            cert, stability = certify_gait(
                r, self.params, options=self.options, mu_design=self.mu_design,
                deadline=time.perf_counter() + self._certify_time_left(started),
            )
            return r.model_copy(update={"certificate": cert, "stability": stability})

        result = certified(result)
        cert = result.certificate
        assert cert is not None
        if (
            not cert.certified
            and drift_failed(cert)
            and mesh is self
            and self._fine_options is not None
            and self._forwarder.expired() is None
        ):
            refined, fine = self._refine(
                sol, p, progress, f"drifted in forward simulation on {self.options.n_nodes} nodes"
            )
            again = fine._result(a, p, refined, warm_started=result.warm_started)
            again = again.model_copy(update={"options_hash": self.options.options_hash()})
            if again.success:
                result = certified(again)
                cert = result.certificate
                assert cert is not None
        if cert.certified:
            return result
        return result.model_copy(update={
            "success": False,
            "status": UNCERTIFIED_STATUS,
            "message": f"uncertified: {'; '.join(cert.failures)} ({result.message})",
            "timed_out": failed_for_time_only(cert),
        })

    def _certify_time_left(self, started: tuple[float, float]) -> float:
        """Seconds of the wall clock the certificate may still start simulations in: the
        budget plus :data:`CERTIFY_GRACE_S`, stretched by the slowdown measured since
        ``started`` (``wall / CPU``, within ``[1, max_slowdown]``)."""
        wall = self._clock() - started[0]
        cpu = self._cpu_clock() - started[1]
        slowdown = min(self.max_slowdown, max(1.0, wall / cpu if cpu > 0 else 1.0))
        return (self.options.max_wall_time_s + CERTIFY_GRACE_S) * slowdown - wall

    def _fit_warm_start(self, warm_start: WarmStart, mesh: GaitSolver) -> WarmStart:
        """``warm_start`` for ``mesh``: as given when it fits, else resampled from the other
        mesh (primal only)."""
        x0 = np.asarray(warm_start.x, dtype=float)
        if x0.shape == (mesh.n_x,):
            return warm_start
        for other in (self, self.fine):
            if other is not None and other is not mesh and x0.shape == (other.n_x,):
                return WarmStart(x=col.resample(other.nlp, x0, mesh.nlp).tolist())
        sizes = " or ".join(str(s.n_x) for s in (self, self.fine) if s is not None)
        raise InputError(
            "warm_start.x",
            f"has {x0.size} values, this NLP has {sizes}",
            "warm-start only from a solution of the same options (n_nodes, scheme)",
        )

    def _cold_solve(
        self, a: np.ndarray, p: np.ndarray, progress: ProgressCallback | None
    ) -> _Solution:
        """Seed guess -> coarse-mesh solve -> resampled onto this mesh -> solve."""
        if self._coarse is None:
            return self._run(self.initial_guess(a), p, None, progress)
        n_coarse = self._coarse.options.n_nodes
        coarse = self._coarse._run(self._coarse.initial_guess(a), p, None, progress)
        self._forwarder.iteration = self._coarse._forwarder.iteration  # continuous numbering
        if coarse.status == "Solve_Succeeded":
            x0 = col.resample(self._coarse.nlp, coarse.x, self.nlp)
            fine = self._run(x0, p, None, progress)
            return _chain(coarse, fine, f"started from a {n_coarse}-node solve")
        if coarse.status == CANCELLED_STATUS or self._forwarder.expired() is not None:
            # out of time or cancelled: report the coarse iterate on this mesh (not a
            # converged solution)
            return _Solution(
                x=col.resample(self._coarse.nlp, coarse.x, self.nlp),
                lam_g=np.zeros(self.nlp.lbg.size),
                lam_x=np.zeros(self.n_x),
                status=coarse.status,
                message=f"{coarse.message} (in the {n_coarse}-node start)",
                iterations=coarse.iterations,
                wall_time_s=coarse.wall_time_s,
                cpu_time_s=coarse.cpu_time_s,
            )
        fine = self._run(self.initial_guess(a), p, None, progress)
        note = f"seeded directly after the {n_coarse}-node solve ended with {coarse.status}"
        return _chain(coarse, fine, note)

    # ---- internals ------------------------------------------------------------------------
    def _run(
        self,
        x0: np.ndarray,
        p: np.ndarray,
        warm_start: WarmStart | None,
        progress: ProgressCallback | None,
    ) -> _Solution:
        nlp = self.nlp
        args: dict[str, Any] = {
            "x0": x0, "p": p, "lbx": self._lbx, "ubx": self._ubx, "lbg": nlp.lbg, "ubg": nlp.ubg,
        }
        solver = self._cold
        if warm_start is not None and warm_start.lam_g is not None:
            lam_g = np.asarray(warm_start.lam_g, dtype=float)
            lam_x = np.asarray(warm_start.lam_x if warm_start.lam_x is not None else [])
            if lam_g.shape == (nlp.lbg.size,) and lam_x.shape == (self.n_x,):
                args["lam_g0"] = lam_g
                args["lam_x0"] = lam_x
                solver = self._warm
        self._forwarder.target = progress
        t0, c0 = time.perf_counter(), self._cpu_clock()
        try:
            out = solver(**args)
        finally:
            self._forwarder.target = None
        wall = time.perf_counter() - t0
        cpu = self._cpu_clock() - c0
        stats = solver.stats()
        status = str(stats.get("return_status", "unknown"))
        if status == "User_Requested_Stop":
            # the callback stops a solve past its budget or on its should_stop
            status = (
                CANCELLED_STATUS if self._forwarder.stop_requested
                else self._forwarder.expired() or "Maximum_WallTime_Exceeded"
            )
        return _Solution(
            x=np.asarray(out["x"]).ravel(),
            lam_g=np.asarray(out["lam_g"]).ravel(),
            lam_x=np.asarray(out["lam_x"]).ravel(),
            status=status,
            message=_MESSAGES.get(status, status.replace("_", " ")),
            iterations=int(stats.get("iter_count", 0)),
            wall_time_s=wall,
            cpu_time_s=cpu,
        )

    def max_violation(self, x: np.ndarray, p: np.ndarray) -> float:
        """Largest violation of any constraint or variable bound at ``x`` (unscaled)."""
        g = np.asarray(self._g(x, p)).ravel()
        nlp = self.nlp
        viol = [
            np.max(np.maximum(nlp.lbg - g, 0.0), initial=0.0),
            np.max(np.maximum(g - nlp.ubg, 0.0), initial=0.0),
            np.max(np.maximum(self._lbx - x, 0.0), initial=0.0),
            np.max(np.maximum(x - self._ubx, 0.0), initial=0.0),
        ]
        return float(max(viol)) if np.all(np.isfinite(g)) else float("inf")

    def _result(
        self, action: np.ndarray, p: np.ndarray, sol: _Solution, *, warm_started: bool
    ) -> GaitResult:
        nlp = self.nlp
        parts = nlp.layout.unpack(sol.x)
        violation = self.max_violation(sol.x, p)
        converged = sol.status == "Solve_Succeeded"
        success = converged and violation <= self.options.constr_viol_tol
        message = sol.message
        if converged and not success:
            message = (
                f"{message}; but the max constraint violation {violation:.2e} exceeds "
                f"constr_viol_tol {self.options.constr_viol_tol:.0e}"
            )
        essential, mcot, _ = nlp.evaluate(sol.x, p)
        ess = np.asarray(essential).ravel()
        T = float(parts["T"])
        lam = parts["lam"]
        fz = lam[:, 1]
        ratio = col.friction_ratio(lam)
        times = col.point_times(self.structure, T)
        q, v = parts["q"], parts["v"]
        finite = bool(np.all(np.isfinite(sol.x)))
        trajectory = GaitTrajectory(
            t_s=times.tolist(),
            q=q.tolist(),
            v=v.tolist(),
            a=parts["a"].tolist(),
            u_nm=parts["u"].tolist(),
            contact_force_n=lam.tolist(),
            x_minus=np.concatenate([q[-1], v[-1]]).tolist(),
            impact_impulse_ns=parts["impulse"].tolist(),
        )
        return GaitResult(
            model_id=self.params.model_id,
            options_hash=self.options.options_hash(),
            action=action.tolist(),
            success=bool(success and finite),
            status=sol.status,
            timed_out=sol.status in TIMEOUT_STATUSES,
            message=message,
            iterations=sol.iterations,
            wall_time_s=sol.wall_time_s,
            cpu_time_s=sol.cpu_time_s,
            max_violation=violation,
            alpha=parts["alpha"].tolist(),
            step_time_s=T,
            theta_plus=float(parts["theta_plus"]),
            theta_minus=float(parts["theta_minus"]),
            x0=np.concatenate([q[0], v[0]]).tolist(),
            essential=EssentialValues(
                velocity_mps=float(ess[0]),
                clearance_tau=float(ess[1]),
                min_clearance_m=float(ess[2]),
                impact_velocity_mps=float(ess[3]),
                step_length_m=float(ess[4]),
            ),
            mcot=float(mcot),
            peak_torque_nm=float(np.max(np.abs(parts["u"]))),
            min_normal_force_n=float(np.min(fz)),
            max_friction_ratio=float(np.max(ratio)),
            trajectory=trajectory,
            warm_started=warm_started,
            warm_start=WarmStart(
                x=sol.x.tolist(), lam_g=sol.lam_g.tolist(), lam_x=sol.lam_x.tolist()
            ),
        )


def _chain(first: _Solution, second: _Solution, note: str) -> _Solution:
    """``second`` with the iterations and wall time of both and ``note`` in its message."""
    return _Solution(
        x=second.x,
        lam_g=second.lam_g,
        lam_x=second.lam_x,
        status=second.status,
        message=f"{second.message} ({note})",
        iterations=first.iterations + second.iterations,
        wall_time_s=first.wall_time_s + second.wall_time_s,
        cpu_time_s=first.cpu_time_s + second.cpu_time_s,
    )


_MESSAGES = {
    "Solve_Succeeded": "optimal solution found",
    "Solved_To_Acceptable_Level": "stopped at IPOPT's acceptable level (not optimal)",
    "Maximum_Iterations_Exceeded": "iteration limit reached before convergence",
    "Maximum_WallTime_Exceeded": "the solve's wall-time budget (max_wall_time_s) ran out",
    "Maximum_CpuTime_Exceeded": (
        "the solve's CPU-time budget (max_wall_time_s of an unloaded core) ran out"
    ),
    "Infeasible_Problem_Detected": "the constraints appear locally infeasible for this action",
    "Restoration_Failed": "IPOPT's feasibility restoration failed",
    CANCELLED_STATUS: "stopped on request (should_stop): nobody waits for this gait any more",
}

_SOLVERS: dict[tuple[str, str, float, int], GaitSolver] = {}


def get_solver(params: AmberParams, options: SolverOptions) -> GaitSolver:
    """The per-process :class:`GaitSolver` of ``(params, options)`` (built on first use)."""
    key = (params.model_id, options.options_hash(), options.max_wall_time_s, options.print_level)
    solver = _SOLVERS.get(key)
    if solver is None:
        solver = GaitSolver(params, options)
        _SOLVERS[key] = solver
    return solver


def solve_gait(
    request: GaitRequest,
    *,
    solver: GaitSolver | None = None,
    warm_start: WarmStart | None = None,
    progress: ProgressCallback | None = None,
) -> GaitResult:
    """Solve one :class:`GaitRequest` (the task-facing edge).

    Args:
        request: the action and solver options.
        solver: a solver built for ``request.options``; default: the per-process cached one
            for the default :class:`AmberParams`.
        warm_start: a previous solution of the same NLP.
        progress: per-iteration callback, see :meth:`GaitSolver.solve`.

    Raises:
        InputError: bad action, a solver built for other options, or a warm start that does
            not fit.
    """
    if solver is None:
        solver = get_solver(AmberParams(), request.options)
    elif solver.options.options_hash() != request.options.options_hash():
        raise InputError(
            "solver",
            "was built for other solver options than request.options",
            "pass a solver built with request.options, or none",
        )
    result = solver.solve(request.action, warm_start=warm_start, progress=progress)
    return result.model_copy(update={"request_id": request.request_id})


def gait_stability(result: GaitResult, params: AmberParams, *, epsilon: float) -> Stability:
    """Poincare-map stability of a solved gait, by forward simulation (independent of the NLP).

    The one-step return map of the closed-loop hybrid system (exact input-output linearization
    with gain ``epsilon`` [1/s], touchdown event, impact map; :mod:`.simulate`) is linearized
    by forward differences at the simulated closed loop's fixed point, reached from the
    optimizer's post-impact state ``x0`` (:func:`.verify.stability_of`, the one Poincare estimate;
    ``x0`` of a solved gait is already there, so no extra step); ``stable`` is
    ``max |lambda| < 1``. Costs about one second (eleven simulated steps).
    """
    from services.optimizer_worker import simulate as sim
    from services.optimizer_worker.verify import stability_of

    t0 = time.perf_counter()
    ctrl = sim.BezierController(
        sim.PinnedBiped(params), result.alpha, result.theta_plus, result.theta_minus,
        epsilon=epsilon,
    )
    try:
        st = stability_of(ctrl, result.x0, nominal_step_time_s=result.step_time_s)
    except (InputError, np.linalg.LinAlgError) as exc:  # a perturbed step fell
        return Stability(
            eigenvalues_abs=[], max_abs_eigenvalue=None, stable=False,
            wall_time_s=time.perf_counter() - t0, message=f"return map failed: {exc}",
        )
    return st.model_copy(update={"wall_time_s": time.perf_counter() - t0})
