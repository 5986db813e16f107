"""Do ordinal labels and coactive suggestions help, at equal operator effort?

The learning benchmark's simulated operator (:mod:`benchmarks.learning_bench`: hidden utility
``U`` normalized to [0, 1] over the grid, families ``bump``, ``two_peak``, ``gp_paper``, probit
noise ``sigma_op`` on every judgement) now also rates and suggests:

* **label** (POLAR's ordinal feedback): the gait just walked (the batch's second) is rated
  ``1..5`` from its noisy utility ``U + N(0, sigma_op^2)`` binned into five equal bins of [0, 1];
* **suggestion** (LineCoSpar's coactive feedback): on the preferred gait, the sign of the noisy
  utility gradient (central difference over one grid step, plus ``N(0, sigma_op^2)`` per
  dimension) along the dimension with the largest magnitude whose neighbour stays in the space.

Arms: ``prefs`` (one preference per iteration: 1 answer), ``prefs+labels`` (preference and one
label: 2 answers), ``prefs+labels+suggestions`` (3 answers). Each operator answer -- a
preference, a label or a suggestion -- counts as one unit of effort; the tables compare the
normalized utility of ``a*`` at equal total answers (so the richer arms run fewer iterations,
i.e. fewer walks) and, for reference, at equal iterations (labels and suggestions for free).

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/feedback_bench.py [--seeds N] [--iters N]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.learning_bench import REPORT_SEEDS, Utility, make_utility
from services.learner.linecospar import LineCoSparNLP
from shared.action_space import ActionSpace

FloatArray = npt.NDArray[np.float64]
FAMILIES = ("bump", "two_peak", "gp_paper")
ARMS = ("prefs", "prefs+labels", "prefs+labels+suggestions")
ANSWERS_PER_ITERATION = {"prefs": 1, "prefs+labels": 2, "prefs+labels+suggestions": 3}


def operator_label(u: float, rng: np.random.Generator, sigma_op: float) -> int:
    """Noisy utility binned into 5 levels."""
    noisy = u + sigma_op * float(rng.standard_normal())
    return int(np.clip(np.floor(noisy * 5.0), 0, 4)) + 1


def operator_suggestion(util: Utility, space: ActionSpace, action: FloatArray,
                        rng: np.random.Generator, sigma_op: float) -> tuple[int, int] | None:
    """``(dimension, direction)``: the sign of the noisy gradient along its largest component
    whose neighbour is inside the space (None: no such dimension)."""
    step = space.discretization
    grad = np.empty(space.dim)
    for d in range(space.dim):
        e = np.zeros(space.dim)
        e[d] = step[d]
        grad[d] = float(util((action + e)[None, :])[0] - util((action - e)[None, :])[0]) / 2.0
    grad += sigma_op * rng.standard_normal(space.dim)
    for d in np.argsort(-np.abs(grad)):
        direction = 1 if grad[d] > 0 else -1
        nb = action.copy()
        nb[d] += direction * step[d]
        if space.contains(nb):
            return int(d), direction
    return None


def run_arm(arm: str, space: ActionSpace, util: Utility, seed: int, iters: int,
            sigma_op: float) -> tuple[FloatArray, FloatArray, float]:
    """``(utility of a* per iteration, answers used by then, CPU s)``."""
    learner = LineCoSparNLP(space, n_per_iteration=2, random_seed=seed)
    op_rng = np.random.default_rng(10_000 + seed)  # the preferences' noise: as learning_bench
    fb_rng = np.random.default_rng(30_000 + seed)  # the labels' and suggestions' noise
    best_u = np.empty(iters)
    answers = np.empty(iters)
    used = 0
    c0 = time.process_time()
    for i in range(iters):
        batch = learner.ask()
        u = util(np.asarray(batch))
        d = float(u[0] - u[1]) + np.sqrt(2.0) * sigma_op * float(op_rng.standard_normal())
        winner = 0 if d > 0 else 1
        if arm != "prefs":  # the gait just walked, rated before the answer
            learner.label(batch[1], operator_label(float(u[1]), fb_rng, sigma_op))
            used += 1
        learner.tell([(winner, 1 - winner)])
        used += 1
        if arm == "prefs+labels+suggestions":
            s = operator_suggestion(util, space, batch[winner], fb_rng, sigma_op)
            if s is not None:
                learner.suggest(batch[winner], *s)
            used += 1
        best_u[i] = float(util(learner.best()[None, :])[0])
        answers[i] = used
    return best_u, answers, time.process_time() - c0


def at_answers(best_u: FloatArray, answers: FloatArray, budget: int) -> float:
    """Utility of ``a*`` once ``budget`` answers were given (NaN: not reached)."""
    k = np.flatnonzero(answers <= budget)
    return float(best_u[k[-1]]) if k.size else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=len(REPORT_SEEDS))
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--sigma-op", type=float, default=0.05)
    ap.add_argument("--families", default=",".join(FAMILIES))
    args = ap.parse_args()
    space = ActionSpace.paper_default()
    seeds = list(REPORT_SEEDS[: args.seeds])
    budgets = [b for b in (6, 12, 18, 30) if b <= args.iters]
    its = [c for c in (6, 12, 18, 30) if c <= args.iters]
    print(f"seeds {seeds[0]}-{seeds[-1]} (held-out report set), {args.iters} iterations, "
          f"sigma_op {args.sigma_op}; one preference, label or suggestion = one answer")
    for family in args.families.split(","):
        res: dict[str, list[tuple[FloatArray, FloatArray, float]]] = {a: [] for a in ARMS}
        for seed in seeds:
            util = make_utility(family, space, np.random.default_rng(seed))
            for arm in ARMS:
                res[arm].append(run_arm(arm, space, util, seed, args.iters, args.sigma_op))
        print(f"\n{family}: utility of a* (mean over {len(seeds)} seeds) at equal answers | "
              "at equal iterations | CPU s per run")
        head = " ".join(f"{b:>3d} ans" for b in budgets) + " | " + " ".join(
            f"{c:>3d} it " for c in its)
        print(f"  {'arm':<26} {head} | cpu")
        for arm in ARMS:
            runs = res[arm]
            eq_ans = [np.nanmean([at_answers(b, a, n) for b, a, _ in runs]) for n in budgets]
            eq_it = [np.mean([b[c - 1] for b, _, _ in runs]) for c in its]
            cpu = np.mean([t for _, _, t in runs])
            print(f"  {arm:<26} " + " ".join(f"{v:7.3f}" for v in eq_ans) + " | "
                  + " ".join(f"{v:6.3f}" for v in eq_it) + f" | {cpu:5.1f}")


if __name__ == "__main__":
    main()
