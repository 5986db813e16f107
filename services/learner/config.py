"""Configuration of the LineCoSparNLP learner: ours (the default) and the paper's.

``LearnerConfig()`` is the default; ``LearnerConfig.paper()`` is exactly the paper's released
algorithm (Tucker et al., ICRA 2021, code ``maegant/ICRA2021-LearningHZD``): fixed
hyperparameters, kernel on raw action units, one random line through ``a*`` per iteration toward
a random grid action with off-grid points spaced by the discretization, ``a*`` = argmax of the
posterior mean over the executed actions.

The line step of the released code is ``delta * u`` (``delta`` the discretization, elementwise;
``u`` the unit raw-unit direction to a random grid action): the executed actions of both
experiments are ``a*_{i-1} + n delta * u`` with odd as well as even ``n`` (see
``tests/unit/learner/test_paper_replay.py``), so the step is one discretization, not two.

Deliberate differences from the released code, none of which changes the distribution of a
batch in a measurable way: the first batch is distinct (the code draws with replacement); the
copy of ``a*`` on the line is dropped from ``S`` (it duplicates the executed ``a*``); when 50
Thompson draws give no distinct argmax, the batch is completed by posterior mean (the code then
repeats an action).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from shared.action_space import ActionSpace
from shared.errors import InputError

#: the paper code's lengthscales [raw units] (``addParameterSettings``), by action name.
PAPER_LENGTHSCALES: dict[str, float] = {
    "velocity_mps": 0.03,
    "clearance_tau": 0.05,
    "min_clearance_m": 0.04,
    "impact_velocity_mps": 0.2,
    "step_length_m": 0.05,
}


class LearnerConfig(BaseModel):
    """Every knob of :class:`services.learner.linecospar.LineCoSparNLP`.

    Attributes:
        name: label ("default", "paper", or your own).
        coordinates: kernel inputs: ``"normalized"`` (each range mapped to [0, 1]) or ``"raw"``.
        link: ``"probit"`` (paper code) or ``"logistic"`` (paper text).
        preference_noise: ``c_p`` [utility].
        signal_variance: ``sigma_f^2`` [utility^2] (start value when fitting).
        lengthscales: per-parameter lengthscales in ``coordinates`` units (start value when
            fitting); ``None`` = the prior medians.
        jitter: ``sigma_n^2`` added to the prior covariance diagonal [utility^2].
        fit_hyperparameters: evidence maximization after every ``tell``.
        lengthscale_prior_median: prior median of every lengthscale [coordinates units].
        lengthscale_prior_log_sd: prior sd of ``log l``.
        signal_variance_prior_log_sd: prior sd of ``log sigma_f^2`` (median: ``signal_variance``).
        hyper_max_iter: L-BFGS-B iterations per fit.
        line_kind: ``"paper"`` (direction to a random grid action, raw units, step = the
            discretization) or ``"isotropic"`` (uniform direction in grid-step units).
        line_step_grid_units: spacing of isotropic line points [grid steps].
        snap_to_grid: snap isotropic line points to the grid.
        n_lines: lines through ``a*`` per iteration.
        gradient_line: make the first line follow the posterior-mean gradient at ``a*``
            (steepest ascent in grid-step units) instead of a random direction.
        n_random_candidates: uniformly random grid actions added to ``S`` per iteration
            (global exploration beyond the lines; 0 = the paper).
        line_anchor_lag: lines through ``a*_{i-lag}`` (1 = the paper; 2 = the original
            LineCoSpar with a buffer).
        best_rule: ``"mean"`` (argmax of the posterior mean over executed actions), ``"lcb"``
            (argmax of mean - ``best_lcb_beta`` * sd) or ``"probable"`` (the executed action
            most often best in ``best_draws`` posterior draws).
        best_lcb_beta: uncertainty penalty of the ``"lcb"`` rule.
        best_draws: posterior draws of the ``"probable"`` rule (own generator seeded by
            ``(random_seed, iteration)``, so ``best()`` is reproducible).
        acquisition: ``"lines"`` (Thompson self-sparring over lines and executed actions) or
            ``"random"`` (uniformly random distinct grid actions: a baseline).
        batch_rule: ``"self_sparring"`` (every action of the batch is a Thompson argmax, the
            paper), ``"incumbent"`` (the batch holds ``a*`` and ``n - 1`` Thompson argmaxes
            over ``S`` without ``a*``) or ``"eubo"`` (the pair of ``S`` with the largest
            expected utility of its best option, :func:`services.learner.thompson.eubo_pair`,
            over the untempered posterior; a larger batch is completed by Thompson draws).
        best_switch_z: ``a*`` moves to the rule's new choice only if the posterior mean of the
            difference exceeds ``best_switch_z`` posterior standard deviations of it (0 = always
            follow the rule, the paper).
        lengthscale_prior: ``"uniform"`` (every prior median ``lengthscale_prior_median``) or
            ``"paper"`` (the paper's lengthscales in normalized units, times
            ``lengthscale_prior_median / 0.35``; parameters the paper lacks get
            ``lengthscale_prior_median``); normalized coordinates only.
        tie_model: likelihood of a "no preference" of weight ``tie_weight``: ``"split"`` (half
            a win each way) or ``"davidson"`` (Davidson's tie probability,
            :class:`services.learner.likelihoods.DavidsonTie`).
        tie_nu: Davidson's ``nu`` (``P(tie)`` at equal utility is ``nu / (2 + nu)``).
        thompson_temperature: posterior draws use ``temperature * cov`` (1 = plain Thompson
            sampling; < 1 exploits more).
        max_thompson_draws: cap on posterior draws per batch.
        failed_lose_to_walking: feedback policy, see :mod:`services.learner.feedback`.
        tie_weight: likelihood weight of a "no preference" (0 = recorded only).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = "default"
    coordinates: Literal["normalized", "raw"] = "normalized"
    link: Literal["probit", "logistic"] = "probit"
    preference_noise: Annotated[float, Field(gt=0.0)] = 0.02
    signal_variance: Annotated[float, Field(gt=0.0)] = 0.005
    lengthscales: tuple[float, ...] | None = None
    jitter: Annotated[float, Field(ge=0.0)] = 1e-5
    fit_hyperparameters: bool = True
    lengthscale_prior_median: Annotated[float, Field(gt=0.0)] = 0.35
    lengthscale_prior_log_sd: Annotated[float, Field(gt=0.0)] = 0.5
    signal_variance_prior_log_sd: Annotated[float, Field(gt=0.0)] = 1.0
    hyper_max_iter: Annotated[int, Field(ge=1)] = 15
    line_kind: Literal["paper", "isotropic"] = "isotropic"
    line_step_grid_units: Annotated[float, Field(gt=0.0)] = 0.5
    snap_to_grid: bool = True
    n_lines: Annotated[int, Field(ge=1)] = 10
    gradient_line: bool = False
    n_random_candidates: Annotated[int, Field(ge=0)] = 0
    line_anchor_lag: Annotated[int, Field(ge=1, le=2)] = 1
    best_rule: Literal["mean", "lcb", "probable"] = "mean"
    best_lcb_beta: Annotated[float, Field(ge=0.0)] = 1.0
    best_draws: Annotated[int, Field(ge=1)] = 256
    acquisition: Literal["lines", "random"] = "lines"
    batch_rule: Literal["self_sparring", "incumbent", "eubo"] = "eubo"
    best_switch_z: Annotated[float, Field(ge=0.0)] = 0.5
    lengthscale_prior: Literal["uniform", "paper"] = "uniform"
    tie_model: Literal["split", "davidson"] = "split"
    tie_nu: Annotated[float, Field(gt=0.0)] = 1.0
    thompson_temperature: Annotated[float, Field(gt=0.0)] = 0.2
    max_thompson_draws: Annotated[int, Field(ge=1)] = 50
    failed_lose_to_walking: bool = True
    tie_weight: Annotated[float, Field(ge=0.0)] = 1.0

    @classmethod
    def paper(cls, space: ActionSpace | None = None, **overrides: object) -> LearnerConfig:
        """The paper's released algorithm (lengthscales by parameter name, raw units).

        Args:
            space: the action space (default: the paper's); every parameter needs a paper
                lengthscale unless ``lengthscales`` is overridden.
            **overrides: any other field (e.g. ``line_anchor_lag=2``).
        """
        sp = space or ActionSpace.paper_default()
        if "lengthscales" not in overrides:
            missing = [n for n in sp.names if n not in PAPER_LENGTHSCALES]
            if missing:
                raise InputError(
                    "lengthscales",
                    f"the paper has no lengthscale for {missing}",
                    "pass lengthscales=(...) in raw units, one per parameter",
                )
            overrides["lengthscales"] = tuple(PAPER_LENGTHSCALES[n] for n in sp.names)
        base: dict[str, object] = {
            "name": "paper",
            "coordinates": "raw",
            "link": "probit",
            "preference_noise": 0.02,
            "signal_variance": 0.005,
            "jitter": 1e-5,
            "fit_hyperparameters": False,
            "line_kind": "paper",
            "snap_to_grid": False,
            "n_lines": 1,
            "n_random_candidates": 0,
            "gradient_line": False,
            "line_anchor_lag": 1,
            "acquisition": "lines",
            "batch_rule": "self_sparring",
            "thompson_temperature": 1.0,
            "best_rule": "mean",
            "best_switch_z": 0.0,
            "max_thompson_draws": 50,
            "lengthscale_prior": "uniform",
            "tie_weight": 0.0,
            "failed_lose_to_walking": True,
        }
        base.update(overrides)
        return cls.model_validate(base)

    def prior_lengthscale_medians(self, space: ActionSpace) -> tuple[float, ...]:
        """Prior medians of the lengthscales, one per parameter [``coordinates`` units]."""
        if self.lengthscale_prior == "paper" and self.coordinates == "normalized":
            f = self.lengthscale_prior_median / 0.35
            return tuple(
                f * PAPER_LENGTHSCALES[n] / float(sp) if n in PAPER_LENGTHSCALES
                else self.lengthscale_prior_median
                for n, sp in zip(space.names, space.span, strict=True)
            )
        return (self.lengthscale_prior_median,) * space.dim
