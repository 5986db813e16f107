"""LineCoSparNLP: preference-based learning of HZD gait-design actions.

Paper: Tucker, Cheng, Novoseller, Cheng, Yue, Burdick, Ames, "Preference-Based Learning for
User-Guided HZD Gait Generation on Bipedal Walking Robots", ICRA 2021, Algorithm 1:

1. the first batch is uniformly random on the grid;
2. after feedback, fit the preference GP (Laplace) over the executed actions ``E``;
   ``a*_i`` = argmax of the posterior mean over ``E``;
3. draw random lines ``L`` through ``a*``; posterior over ``S = L u E``;
4. Thompson self-sparring: ``n`` distinct argmaxes of posterior draws over ``S``.

``LineCoSparNLP(space)`` runs the default configuration, ``LineCoSparNLP.paper(space)`` the
paper's released algorithm (see :mod:`services.learner.config`). The whole state, including the
random generator, round-trips through JSON (:meth:`LineCoSparNLP.to_json`,
:meth:`LineCoSparNLP.from_json`); a restored learner proposes the same next batch.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.linalg import solve_triangular

from services.learner.config import LearnerConfig
from services.learner.feedback import FeedbackPolicy, parse_feedback
from services.learner.hyperparameters import HyperPrior, fit_hyperparameters
from services.learner.kernels import SquaredExponentialARD
from services.learner.likelihoods import davidson_tie, make_link
from services.learner.line_search_space import (
    exclude_points,
    grid_line,
    isotropic_line,
    paper_line,
)
from services.learner.ordinal import (
    N_LEVELS,
    OrdinalLabels,
    OrdinalTerm,
    default_thresholds,
    fit_thresholds,
)
from services.learner.preference_gp import Comparisons, LaplacePosterior, laplace_fit
from services.learner.thompson import eubo_pair, self_sparring_batch
from shared.action_space import ActionSpace
from shared.errors import InputError

FloatArray = npt.NDArray[np.float64]

STATE_SCHEMA = "gaitpref.learner_state/1"

#: Configuration fields added after the first stored states, with the values that reproduce
#: what those states ran: a stored experiment resumes exactly as it was, whatever the defaults.
LEGACY_CONFIG: dict[str, Any] = {
    "best_switch_z": 0.0,
    "lengthscale_prior": "uniform",
    "tie_model": "split",
    "tie_nu": 1.0,
}


@dataclass(frozen=True)
class PosteriorSummary:
    """The Laplace posterior over the executed actions.

    Attributes:
        actions: ``(n, dim)`` executed actions [raw units, project order].
        mean: ``(n,)`` posterior mean utility.
        cov: ``(n, n)`` posterior covariance.
        best_index: index of ``a*`` in ``actions``.
        lengthscales: ``(dim,)`` kernel lengthscales [raw units].
        signal_variance: kernel ``sigma_f^2``.
    """

    actions: FloatArray
    mean: FloatArray
    cov: FloatArray
    best_index: int
    lengthscales: FloatArray
    signal_variance: float


class LineCoSparNLP:
    """Ask/tell preference learner over an :class:`~shared.action_space.ActionSpace`.

    Args:
        space: the action space.
        n_per_iteration: gaits per batch (``>= 2``; ``C(n, 2)`` comparisons per batch).
        random_seed: seed of the learner's random generator.
        config: the configuration (default: :class:`LearnerConfig()`, ours).
    """

    def __init__(
        self,
        space: ActionSpace,
        n_per_iteration: int = 2,
        random_seed: int = 0,
        *,
        config: LearnerConfig | None = None,
    ) -> None:
        if isinstance(n_per_iteration, bool) or not isinstance(n_per_iteration, int):
            raise InputError("n_per_iteration", f"is {n_per_iteration!r}", "pass an int >= 2")
        if n_per_iteration < 2:
            raise InputError("n_per_iteration", f"is {n_per_iteration}", "pass an int >= 2")
        self.space = space
        self.n_per_iteration = n_per_iteration
        self.random_seed = int(random_seed)
        self.config = config or LearnerConfig()
        cfg = self.config
        if cfg.lengthscales is not None and len(cfg.lengthscales) != space.dim:
            raise InputError(
                "config.lengthscales",
                f"has {len(cfg.lengthscales)} values for {space.dim} parameters",
                "give one lengthscale per action parameter",
            )
        self._link = make_link(cfg.link, cfg.preference_noise)
        self._tie_term = davidson_tie(cfg.link, cfg.tie_nu)
        self._policy = FeedbackPolicy(
            failed_lose_to_walking=cfg.failed_lose_to_walking, tie_weight=cfg.tie_weight
        )
        medians = cfg.prior_lengthscale_medians(space)
        ls = cfg.lengthscales or medians
        self._kernel = SquaredExponentialARD(
            signal_variance=cfg.signal_variance, lengthscales=tuple(ls), jitter=cfg.jitter
        )
        self._prior = HyperPrior(
            lengthscale_median=medians if cfg.coordinates == "normalized" else tuple(ls),
            lengthscale_log_sd=cfg.lengthscale_prior_log_sd,
            signal_variance_median=cfg.signal_variance,
            signal_variance_log_sd=cfg.signal_variance_prior_log_sd,
        )
        self._rng = np.random.default_rng(self.random_seed)
        self._actions: list[FloatArray] = []
        self._failures: list[int] = []  # failed executions per action
        self._comparisons: list[tuple[int, int, float, str]] = []  # winner, loser, weight, kind
        self._ties: list[tuple[int, int]] = []
        self._best_history: list[int] = []  # the rule's a* (lines are drawn through it)
        #: the recommended a* (:meth:`best`): the rule's, held while a newcomer is not ahead by
        #: ``best_switch_z`` (equal to ``_best_history`` when ``best_switch_z`` is 0)
        self._recommended: list[int] = []
        self._pending: list[FloatArray] | None = None
        self._iteration = 0
        self._post: LaplacePosterior | None = None
        #: Grid actions known to give no gait (``(k, dim)``), left out of the line candidates;
        #: empty by default (:meth:`set_known_infeasible`).
        self._known_infeasible: FloatArray = np.empty((0, space.dim))
        #: Proposed gaits that were never walked: ``(action, "solve_failed" | "timed_out",
        #: iteration)``; bookkeeping only (the likelihood never sees them).
        self._not_walked: list[tuple[FloatArray, str, int]] = []
        #: Ordinal labels ``(point, level)`` (:meth:`label`) and their learned thresholds.
        self._labels: list[tuple[int, int]] = []
        self._thresholds: FloatArray = self._prior_thresholds()
        #: Points that joined the GP as a suggestion's neighbour and were never walked: never
        #: ``a*`` (:meth:`suggest`).
        self._virtual: set[int] = set()

    # ---- constructors ----------------------------------------------------------------------
    @classmethod
    def paper(
        cls, space: ActionSpace, n_per_iteration: int = 2, random_seed: int = 0, **overrides: Any
    ) -> LineCoSparNLP:
        """The paper's released algorithm (:meth:`LearnerConfig.paper`)."""
        return cls(
            space, n_per_iteration, random_seed, config=LearnerConfig.paper(space, **overrides)
        )

    @classmethod
    def from_history(
        cls,
        space: ActionSpace,
        actions: Any,
        comparisons: Any,
        *,
        n_per_iteration: int = 2,
        random_seed: int = 0,
        config: LearnerConfig | None = None,
    ) -> LineCoSparNLP:
        """A learner that has already executed ``actions`` and seen ``comparisons``.

        E.g. the paper's experiments (``visited_actions`` and ``history``), to replay their
        posterior or to continue from them. Hyperparameters are fitted once if configured.

        Args:
            space: the action space.
            actions: ``(n, dim)`` executed actions [raw units, project order].
            comparisons: ``(winner, loser)`` index pairs into ``actions``.
            n_per_iteration: gaits per future batch.
            random_seed: seed of the learner's random generator.
            config: the configuration (default: ours).

        Raises:
            InputError: an action outside the space, or a bad pair (the field is named).
        """
        learner = cls(space, n_per_iteration, random_seed, config=config)
        A = [space.check(a, field=f"actions[{i}]") for i, a in enumerate(actions)]
        if not A:
            raise InputError("actions", "is empty", "pass at least two executed actions")
        pairs = parse_feedback(
            len(A), comparisons, ties=[], policy=FeedbackPolicy(failed_lose_to_walking=False)
        ).preferences
        learner._actions = [np.asarray(a, dtype=float) for a in A]
        learner._failures = [0] * len(A)
        learner._comparisons = [(w, l, 1.0, "preference") for w, l in pairs]
        learner._iteration = len(pairs)
        learner._refit()
        return learner

    # ---- properties ------------------------------------------------------------------------
    @property
    def iteration(self) -> int:
        """Number of batches told so far."""
        return self._iteration

    @property
    def kernel(self) -> SquaredExponentialARD:
        """Current kernel (in the configured coordinates)."""
        return self._kernel

    @property
    def n_comparisons(self) -> int:
        return len(self._comparisons)

    @property
    def known_infeasible(self) -> FloatArray:
        """``(k, dim)`` grid actions left out of the line candidates (empty: none)."""
        return self._known_infeasible.copy()

    def set_known_infeasible(self, actions: Any) -> None:
        """Leave these grid actions out of the candidates of every later line (off by default).

        E.g. the ``infeasible_actions`` of a precompute's feasibility map
        (:class:`shared.schemas.feasibility.FeasibilityMap`: actions whose solve failed or
        whose gait failed its certificate; never the ones that only timed out). Executed
        actions and the first, uniformly random batch are unaffected; a line whose candidates
        would leave fewer than ``n_per_iteration`` points in ``S`` keeps them all. A pending
        batch is not changed. The set is part of the JSON state (only when not empty).

        Args:
            actions: ``(k, dim)`` actions [raw units, project order]; ``[]`` or None clears.

        Raises:
            InputError: an action outside the space (the field names its index).
        """
        rows = [] if actions is None or np.size(actions) == 0 else list(
            np.atleast_2d(np.asarray(actions, dtype=float)))
        checked = [self.space.check(a, field=f"known_infeasible[{i}]")
                   for i, a in enumerate(rows)]
        self._known_infeasible = np.asarray(checked, dtype=float).reshape(-1, self.space.dim)

    # ---- internals -------------------------------------------------------------------------
    def _to_kernel(self, X: FloatArray) -> FloatArray:
        if self.config.coordinates == "normalized":
            return np.asarray(self.space.normalized(X), dtype=float)
        return X

    def _executed(self) -> FloatArray:
        return np.asarray(self._actions, dtype=float).reshape(-1, self.space.dim)

    def _comps(self) -> Comparisons:
        comps = self._pairwise_comps()
        if not self._labels:
            return comps
        term = OrdinalTerm(
            labels=OrdinalLabels.from_pairs(self._labels, levels=N_LEVELS),
            thresholds=self._thresholds, noise=self._label_noise())
        return dataclasses.replace(comps, ordinal=term)

    def _label_noise(self) -> float:
        """The ordinal labels' noise [utility]: the preference link's."""
        return float(self.config.preference_noise)

    def _prior_thresholds(self) -> FloatArray:
        """The thresholds' prior centre: evenly over +-1.5 prior sd of the utility."""
        return default_thresholds(N_LEVELS, float(np.sqrt(self.config.signal_variance)))

    def _pairwise_comps(self) -> Comparisons:
        pairs = [(w, l) for w, l, _, _ in self._comparisons]
        weights = [c for _, _, c, _ in self._comparisons]
        tw = self._policy.tie_weight
        if tw > 0.0 and self._ties and self.config.tie_model == "davidson":
            return Comparisons.from_pairs(
                np.asarray(pairs, dtype=np.int64).reshape(-1, 2), weights,
                ties=self._ties, tie_weights=[tw] * len(self._ties), tie_term=self._tie_term,
            )
        if tw > 0.0:
            for a, b in self._ties:
                pairs += [(a, b), (b, a)]
                weights += [0.5 * tw, 0.5 * tw]
        return Comparisons.from_pairs(np.asarray(pairs, dtype=np.int64).reshape(-1, 2), weights)

    def _posterior(self) -> LaplacePosterior:
        if self._post is None:
            K = self._kernel.gram(self._to_kernel(self._executed()))
            self._post = laplace_fit(K, self._comps(), self._link)
        return self._post

    def _recommend(self, post: LaplacePosterior, new: int) -> int:
        """The recommended ``a*``: the incumbent unless ``new`` is clearly ahead."""
        z_min = self.config.best_switch_z
        if z_min <= 0.0 or not self._recommended:
            return new
        old = self._recommended[-1]
        if new == old:
            return new
        # stay with the incumbent unless the newcomer is ahead by z_min sd of the difference
        X = solve_triangular(post.chol_b, post.chol_k[[new, old]].T, lower=True)
        var = float(np.sum((X[:, 0] - X[:, 1]) ** 2))
        gap = float(post.mean[new] - post.mean[old])
        return new if gap > z_min * np.sqrt(max(var, 0.0)) else old

    def _best_index(self, post: LaplacePosterior) -> int:
        """``a*`` by ``best_rule`` (the anchor of the next lines), among the walked points
        (a suggestion's neighbour that was never walked is never ``a*``)."""
        if self._virtual:
            walked = np.array([i not in self._virtual for i in range(post.mean.size)])
            if walked.any():
                return self._best_among(post, walked)
        return self._best_among(post, None)

    def _best_among(self, post: LaplacePosterior, walked: npt.NDArray[np.bool_] | None
                    ) -> int:
        def masked(score: FloatArray) -> FloatArray:
            return score if walked is None else np.where(walked, score, -np.inf)

        if self.config.best_rule == "lcb":
            sd = np.sqrt(np.clip(np.diag(post.covariance()), 0.0, None))
            return int(np.argmax(masked(post.mean - self.config.best_lcb_beta * sd)))
        if self.config.best_rule == "probable":
            # Sigma = L B^{-1} L^T = F F^T with F = L L_B^{-T}
            F = solve_triangular(post.chol_b, post.chol_k.T, lower=True).T
            rng = np.random.default_rng([self.random_seed, self._iteration])
            xi = rng.standard_normal((F.shape[1], self.config.best_draws))
            draws = post.mean[:, None] + F @ xi
            if walked is not None:
                draws[~walked] = -np.inf
            wins = np.bincount(np.argmax(draws, axis=0), minlength=post.mean.size)
            top = np.flatnonzero(wins == wins.max())
            return int(top[np.argmax(post.mean[top])])
        return int(np.argmax(masked(post.mean)))

    def _index_of(self, action: FloatArray) -> int | None:
        for i, a in enumerate(self._actions):
            if np.array_equal(a, action):
                return i
        return None

    def _mean_gradient_grid_units(self, x: FloatArray) -> FloatArray:
        """``(d,)`` gradient of the posterior mean at ``x``, per grid step of each parameter."""
        post = self._posterior()
        Ek = self._to_kernel(self._executed())
        xk = self._to_kernel(x[None, :])[0]
        ls = np.asarray(self._kernel.lengthscales, dtype=float)
        kx = self._kernel(xk[None, :], Ek)[0]
        # d mu / d xk = sum_i alpha_i k(x, x_i) (x_i - x) / l^2
        g_k = ((Ek - xk) / ls**2).T @ (post.alpha * kx)
        dk_draw = 1.0 / self.space.span if self.config.coordinates == "normalized" else 1.0
        return np.asarray(g_k * dk_draw * self.space.discretization, dtype=float)

    def _lines(self, anchor: FloatArray) -> FloatArray:
        cfg = self.config
        parts = []
        for k in range(cfg.n_lines):
            if k == 0 and cfg.gradient_line and cfg.line_kind == "isotropic":
                g = self._mean_gradient_grid_units(anchor)
                if np.linalg.norm(g) > 0.0 and np.all(np.isfinite(g)):
                    parts.append(
                        grid_line(
                            self.space,
                            anchor,
                            g,
                            step_grid_units=cfg.line_step_grid_units,
                            snap=cfg.snap_to_grid,
                        )
                    )
                    continue
            if cfg.line_kind == "paper":
                parts.append(paper_line(self.space, anchor, self._rng))
            else:
                parts.append(
                    isotropic_line(
                        self.space,
                        anchor,
                        self._rng,
                        step_grid_units=cfg.line_step_grid_units,
                        snap=cfg.snap_to_grid,
                    )
                )
        if cfg.n_random_candidates:
            parts.append(self.space.random_grid_actions(self._rng, cfg.n_random_candidates))
        return np.concatenate(parts, axis=0)

    # ---- ask / tell ------------------------------------------------------------------------
    def ask(self) -> list[FloatArray]:
        """The next batch: ``n_per_iteration`` distinct actions, each ``(dim,)`` [raw units].

        Asking again before :meth:`tell` returns the same batch.
        """
        if self._pending is None:
            self._pending = self._propose()
        return [a.copy() for a in self._pending]

    def _propose(self) -> list[FloatArray]:
        n = self.n_per_iteration
        if not self._actions or self.config.acquisition == "random":
            pts = self.space.random_grid_actions(self._rng, n)
            return [np.asarray(p, dtype=float) for p in pts]
        post = self._posterior()
        lag = self.config.line_anchor_lag
        hist = self._best_history
        anchor_idx = hist[-lag] if len(hist) >= lag else hist[-1]
        anchor = self._actions[anchor_idx]
        E = self._executed()
        L = self._lines(anchor)
        # S = E u L without duplicates (line points equal to an executed action are dropped)
        keep = [i for i in range(len(L)) if not np.any(np.all(L[i] == E, axis=1))]
        L = L[keep]
        if L.size:
            _, first = np.unique(L, axis=0, return_index=True)
            L = L[np.sort(first)]
        if self._known_infeasible.size and L.size:
            feasible = exclude_points(self.space, L, self._known_infeasible)
            if E.shape[0] + len(feasible) >= n:
                L = feasible
        S = np.concatenate([E, L], axis=0)
        Sk = self._to_kernel(S)
        Ek = self._to_kernel(E)
        K_es = self._kernel(Ek, Sk)
        # S starts with E itself: the jitter is part of those points' prior covariance, so the
        # posterior over S equals the paper's joint refit over V = E u L
        K_es[:, : E.shape[0]] += self._kernel.jitter * np.eye(E.shape[0])
        K_ss = self._kernel.gram(Sk)
        mean, cov = post.predict(K_es, K_ss)
        assert cov is not None
        cov = self.config.thompson_temperature * cov
        n_eff = min(n, S.shape[0])
        if self.config.batch_rule == "eubo" and n_eff >= 2:
            # the untempered posterior: EUBO values the real uncertainty
            idx = eubo_pair(mean, cov / self.config.thompson_temperature)
            if n_eff > 2:
                rest = np.array([i for i in range(S.shape[0]) if i not in idx])
                sub = self_sparring_batch(
                    mean[rest], cov[np.ix_(rest, rest)], n_eff - 2, self._rng,
                    max_draws=self.config.max_thompson_draws,
                )
                idx += [int(rest[i]) for i in sub]
        elif self.config.batch_rule == "incumbent":
            best = hist[-1]
            others = np.array([i for i in range(S.shape[0]) if i != best])
            sub = self_sparring_batch(
                mean[others],
                cov[np.ix_(others, others)],
                n_eff - 1,
                self._rng,
                max_draws=self.config.max_thompson_draws,
            )
            idx = [best, *(int(others[i]) for i in sub)]
        else:
            idx = self_sparring_batch(
                mean, cov, n_eff, self._rng, max_draws=self.config.max_thompson_draws
            )
        return [np.asarray(S[i], dtype=float).copy() for i in idx]

    def tell(
        self,
        prefs: Any,
        *,
        failed: Any = None,
        ties: Any = None,
        solve_failed: Any = None,
        timed_out: Any = None,
    ) -> None:
        """Record the feedback on the pending batch (from :meth:`ask`).

        Args:
            prefs: ``(winner, loser)`` pairs of batch indices; ``[]`` (with no ``failed`` and
                no ``ties``) = no preference among the gaits of the batch that were walked.
            failed: batch indices of gaits that fell (or were aborted) on the robot; under the
                default policy each loses to every walking gait of the batch. (Callers that do
                not tell a failed solve from a fall may pass both here, as before.)
            ties: explicit "no preference" pairs (batch indices).
            solve_failed: batch indices of gaits whose solve genuinely failed: no comparison,
                not an executed action, and the action joins :attr:`known_infeasible` (it is
                never a line candidate again).
            timed_out: batch indices of gaits whose solve timed out: no comparison and nothing
                recorded against the action (it may be proposed again).

        Raises:
            InputError: no pending batch, or bad feedback (the message names the field); the
                learner's state is then unchanged.
        """
        if self._pending is None:
            raise InputError("batch", "no pending batch", "call ask() before tell()")
        batch = self._pending
        fb = parse_feedback(
            len(batch), prefs, failed=failed, ties=ties, solve_failed=solve_failed,
            timed_out=timed_out, policy=self._policy,
        )
        # ---- commit (nothing below raises on user input) ----
        local_to_global: list[int] = []
        for k, a in enumerate(batch):
            if k in fb.not_walked:
                local_to_global.append(-1)  # never walked: not an executed action
                continue
            j = self._index_of(a)
            if j is None:
                self._actions.append(a.copy())
                self._failures.append(0)
                j = len(self._actions) - 1
            self._virtual.discard(j)  # a suggested neighbour, walked now
            local_to_global.append(j)
        for i in fb.failed:
            self._failures[local_to_global[i]] += 1
        for w, l in fb.preferences:
            self._comparisons.append((local_to_global[w], local_to_global[l], 1.0, "preference"))
        for w, l in fb.failure_pairs:
            self._comparisons.append((local_to_global[w], local_to_global[l], 1.0, "failed"))
        for t0, t1 in fb.ties:
            self._ties.append((local_to_global[t0], local_to_global[t1]))
        for kind, idx in (("solve_failed", fb.solve_failed), ("timed_out", fb.timed_out)):
            for i in idx:
                self._not_walked.append((batch[i].copy(), kind, self._iteration))
        infeasible = [batch[i] for i in fb.solve_failed
                      if not np.any(np.all(self._known_infeasible == batch[i], axis=1))]
        if infeasible:
            self._known_infeasible = np.vstack([self._known_infeasible, *infeasible])
        self._pending = None
        self._iteration += 1
        self._refit()

    def _point(self, action: Any, *, field: str) -> tuple[FloatArray, int]:
        """``action`` checked and its point index (added as a point if new)."""
        a = np.asarray(self.space.check(action, field=field), dtype=float)
        if not self.space.is_on_grid(a):
            raise InputError(field, f"{a.tolist()} is not on the action grid",
                             "pass an action the learner proposed (a grid point)")
        a = np.asarray(self.space.snap(a), dtype=float)
        j = self._index_of(a)
        if j is None:
            self._actions.append(a.copy())
            self._failures.append(0)
            j = len(self._actions) - 1
        return a, j

    def label(self, action: Any, level: int) -> None:
        """An ordinal label of an executed action: ``level`` in ``1..5`` (1 bad .. 5 good).

        Ordinal-probit likelihood (Chu & Ghahramani 2005, :mod:`services.learner.ordinal`)
        added to the preferences, thresholds learned (MAP at the posterior mode after each
        label). May come while a batch is pending (the gait just walked): the pending batch is
        kept.

        Raises:
            InputError: ``level`` outside ``1..5`` or ``action`` off the grid (state unchanged).
        """
        if isinstance(level, bool) or not isinstance(level, int | np.integer):
            raise InputError("level", f"is {level!r}", f"pass an integer 1..{N_LEVELS}")
        if not 1 <= int(level) <= N_LEVELS:
            raise InputError("level", f"is {level}", f"rate the gait 1..{N_LEVELS}")
        n_before = len(self._actions)
        try:
            _, j = self._point(action, field="action")
        except InputError:
            del self._actions[n_before:], self._failures[n_before:]
            raise
        self._virtual.discard(j)  # labelled: it was walked
        self._labels.append((j, int(level)))
        self._refit()

    def suggest(self, action: Any, dimension: int, direction: int) -> FloatArray:
        """A coactive suggestion on an executed action: one grid step along ``dimension``
        (``direction`` +1 more, -1 less) would be better.

        Told as a preference for that neighbour over the action (LineCoSpar's coactive
        feedback). The neighbour joins the GP's points but is never ``a*`` until it is walked.

        Returns:
            The neighbour ``(dim,)`` [raw units].

        Raises:
            InputError: a bad dimension or direction, an action off the grid, or a neighbour
                outside the space (state unchanged).
        """
        if isinstance(dimension, bool) or not 0 <= int(dimension) < self.space.dim:
            raise InputError("dimension", f"is {dimension!r}",
                             f"pass an index 0..{self.space.dim - 1} ({list(self.space.names)})")
        if direction not in (1, -1) or isinstance(direction, bool):
            raise InputError("direction", f"is {direction!r}", "pass +1 (more) or -1 (less)")
        d = int(dimension)
        a = np.asarray(self.space.check(action, field="action"), dtype=float)
        nb = a.copy()
        nb[d] += direction * float(self.space.discretization[d])
        name = self.space.names[d]
        if not self.space.contains(nb):
            bound = "upper" if direction > 0 else "lower"
            raise InputError("direction", f"{name} is at its {bound} bound ({a[d]:g}): the "
                             "neighbour would leave the action space",
                             "suggest the other direction or another dimension")
        n_before = len(self._actions)
        try:
            _, j = self._point(a, field="action")
            nb_arr, k = self._point(nb, field="neighbour")
        except InputError:
            del self._actions[n_before:], self._failures[n_before:]
            raise
        if k >= n_before:
            self._virtual.add(k)
        self._virtual.discard(j)
        self._comparisons.append((k, j, 1.0, "suggestion"))
        self._refit()
        return nb_arr.copy()

    def _refit(self) -> None:
        """Hyperparameters (if configured), posterior, and the new ``a*``."""
        self._post = None
        if not self._actions:  # nothing walked yet (every gait of the batches failed to solve)
            return
        if self.config.fit_hyperparameters and len(self._comps()) > 0:
            fit = fit_hyperparameters(
                self._to_kernel(self._executed()),
                self._comps(),
                self._link,
                self._prior,
                start=self._kernel,
                max_iter=self.config.hyper_max_iter,
            )
            self._kernel = fit.kernel
        post = self._posterior()
        if self._labels:  # the thresholds at the mode, then the posterior with them
            labels = OrdinalLabels.from_pairs(self._labels, levels=N_LEVELS)
            fit_b = fit_thresholds(post.mean, labels, self._label_noise(),
                                   prior_thresholds=self._prior_thresholds(),
                                   start=self._thresholds)
            self._thresholds = fit_b.thresholds
            self._post = None
            post = self._posterior()
        new = self._best_index(post)
        self._recommended.append(self._recommend(post, new))
        self._best_history.append(new)

    # ---- results ---------------------------------------------------------------------------
    def best(self) -> FloatArray:
        """``a*``: ``(dim,)`` the best executed action so far [raw units]."""
        if not self._best_history:
            raise InputError("best", "no feedback yet", "call ask() and tell() first")
        return self._actions[self._recommended[-1]].copy()

    def posterior(self) -> PosteriorSummary:
        """Executed actions with the posterior mean and covariance over them."""
        if not self._best_history:
            raise InputError("posterior", "no feedback yet", "call ask() and tell() first")
        post = self._posterior()
        ls_raw = np.asarray(self._kernel.lengthscales, dtype=float)
        if self.config.coordinates == "normalized":
            ls_raw = ls_raw * self.space.span
        return PosteriorSummary(
            actions=self._executed(),
            mean=post.mean.copy(),
            cov=post.covariance(),
            best_index=self._recommended[-1],
            lengthscales=ls_raw,
            signal_variance=self._kernel.signal_variance,
        )

    def predict(self, actions: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The posterior utility at any actions (the prior before the first feedback).

        The Laplace predictive (GPML Eqs. 3.21 and 3.24): ``mean = K_xE K^{-1} f_hat``,
        ``cov = K_xx - K_xE (K + W^{-1})^{-1} K_Ex``.

        Args:
            actions: ``(s, dim)`` actions [raw units, project order].

        Returns:
            ``mean (s,)`` [utility] and ``cov (s, s)`` [utility^2].
        """
        X = np.asarray(actions, dtype=float).reshape(-1, self.space.dim)
        Xk = self._to_kernel(X)
        K_ss = self._kernel.gram(Xk)
        if not self._actions:
            return np.zeros(X.shape[0]), K_ss
        K_es = self._kernel(self._to_kernel(self._executed()), Xk)
        mean, cov = self._posterior().predict(K_es, K_ss)
        assert cov is not None
        return np.asarray(mean, dtype=float), cov

    # ---- persistence -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """The whole state as JSON-compatible data (floats round-trip exactly)."""
        state: dict[str, Any] = {
            "schema": STATE_SCHEMA,
            "space": self.space.model_dump(mode="json"),
            "n_per_iteration": self.n_per_iteration,
            "random_seed": self.random_seed,
            "config": self.config.model_dump(mode="json"),
            "kernel": {
                "signal_variance": self._kernel.signal_variance,
                "lengthscales": list(self._kernel.lengthscales),
                "jitter": self._kernel.jitter,
            },
            "actions": [a.tolist() for a in self._actions],
            "failures": list(self._failures),
            "comparisons": [[w, l, c, k] for w, l, c, k in self._comparisons],
            "ties": [list(t) for t in self._ties],
            "best_history": list(self._best_history),
            "recommended": list(self._recommended),
            "pending": None if self._pending is None else [a.tolist() for a in self._pending],
            "iteration": self._iteration,
            "rng": self._rng.bit_generator.state,
        }
        if self._known_infeasible.size:  # absent by default: the same state as before
            state["known_infeasible"] = self._known_infeasible.tolist()
        if self._labels:  # absent until the first label (older states load)
            state["labels"] = [[j, y] for j, y in self._labels]
            state["thresholds"] = self._thresholds.tolist()
        if self._virtual:  # absent until the first suggestion of an unwalked neighbour
            state["virtual"] = sorted(self._virtual)
        if self._not_walked:  # absent until a solve fails or times out (older states load)
            state["not_walked"] = [
                {"action": a.tolist(), "kind": kind, "iteration": it}
                for a, kind, it in self._not_walked
            ]
        return state

    def to_json(self) -> str:
        return json.dumps(self.state_dict())

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> LineCoSparNLP:
        """Rebuild a learner from :meth:`state_dict` output."""
        if state.get("schema") != STATE_SCHEMA:
            raise InputError(
                "schema", f"is {state.get('schema')!r}", f"pass a {STATE_SCHEMA} state"
            )
        try:
            space = ActionSpace.model_validate(state["space"])
            cfg = LearnerConfig.model_validate({**LEGACY_CONFIG, **state["config"]})
            obj = cls(space, int(state["n_per_iteration"]), int(state["random_seed"]), config=cfg)
            k = state["kernel"]
            obj._kernel = SquaredExponentialARD(
                signal_variance=float(k["signal_variance"]),
                lengthscales=tuple(float(v) for v in k["lengthscales"]),
                jitter=float(k["jitter"]),
            )
            obj._actions = [np.asarray(a, dtype=float) for a in state["actions"]]
            obj._failures = [int(v) for v in state["failures"]]
            obj._comparisons = [
                (int(w), int(l), float(c), str(kind)) for w, l, c, kind in state["comparisons"]
            ]
            obj._ties = [(int(a), int(b)) for a, b in state["ties"]]
            obj._best_history = [int(i) for i in state["best_history"]]
            obj._recommended = [int(i) for i in state.get("recommended", obj._best_history)]
            pend = state["pending"]
            obj._pending = None if pend is None else [np.asarray(a, dtype=float) for a in pend]
            obj._iteration = int(state["iteration"])
            obj._rng.bit_generator.state = state["rng"]
            if state.get("known_infeasible"):
                obj.set_known_infeasible(state["known_infeasible"])
            obj._not_walked = [
                (np.asarray(r["action"], dtype=float), str(r["kind"]), int(r["iteration"]))
                for r in state.get("not_walked", [])
            ]
            obj._labels = [(int(j), int(y)) for j, y in state.get("labels", [])]
            if "thresholds" in state:
                obj._thresholds = np.asarray(state["thresholds"], dtype=float)
            obj._virtual = {int(j) for j in state.get("virtual", [])}
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError("state", f"is malformed ({exc!r})", "pass to_json() output") from exc
        return obj

    @classmethod
    def from_json(cls, text: str) -> LineCoSparNLP:
        return cls.from_state(json.loads(text))
