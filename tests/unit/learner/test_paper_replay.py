"""Replay of the paper's two experiments (ICRA 2021, AMBER-P and AMBER-S).

Fitting the posterior to each experiment's executed actions and comparisons with the paper's
hyperparameters reproduces the stored final posterior mean and a*; the paper configuration's
line geometry reproduces where the experiments' new actions were placed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from services.learner.config import LearnerConfig
from services.learner.kernels import SquaredExponentialARD
from services.learner.likelihoods import make_link
from services.learner.linecospar import LineCoSparNLP
from services.learner.preference_gp import Comparisons, laplace_fit
from shared.action_space import ActionSpace

Loader = Callable[[str], dict[str, Any]]

EXPECTED_BEST = {"amber_p": 19, "amber_s": 26}


def _fit(exp: dict[str, Any], upto: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    cfg = LearnerConfig.paper()
    X = np.array([v["action"] for v in exp["visited_actions"]])
    hist = exp["history"][:upto]
    seen = sorted({i for h in hist for i in h["executed"]})
    pairs = [(h["preferred"], h["loser"]) for h in hist if not h["tie"]]
    remap = {j: k for k, j in enumerate(seen)}
    kern = SquaredExponentialARD(cfg.signal_variance, cfg.lengthscales or (), cfg.jitter)
    comps = Comparisons.from_pairs([(remap[w], remap[l]) for w, l in pairs])
    post = laplace_fit(kern.gram(X[seen]), comps, make_link(cfg.link, cfg.preference_noise))
    assert post.converged
    return np.array(seen), post.mean


@pytest.mark.parametrize("name", ["amber_p", "amber_s"])
def test_replay_reproduces_posterior_and_best(name: str, load_experiment: Loader) -> None:
    exp = load_experiment(name)
    # the paper configuration is the stored hyperparameters
    hp = exp["hyperparameters"]
    cfg = LearnerConfig.paper()
    assert cfg.signal_variance == hp["signal_variance"]
    assert cfg.preference_noise == hp["preference_noise"]
    assert cfg.jitter == hp["gp_noise"]
    assert cfg.lengthscales == tuple(p["lengthscale"] for p in hp["parameters"])
    seen, mean = _fit(exp)
    assert seen.tolist() == list(range(len(exp["visited_actions"])))
    ref = np.array(exp["posterior_F"]["mean"])
    assert np.max(np.abs(mean - ref)) <= 1e-6
    assert int(np.argmax(mean)) == EXPECTED_BEST[name] == exp["best_action"]["index"]


@pytest.mark.parametrize("name", ["amber_p", "amber_s"])
def test_replay_through_the_learner(name: str, load_experiment: Loader) -> None:
    """The same replay through ``LineCoSparNLP.from_history`` with the paper configuration."""
    exp = load_experiment(name)
    space = ActionSpace.paper_default()
    actions = [v["action"] for v in exp["visited_actions"]]
    pairs = [(h["preferred"], h["loser"]) for h in exp["history"] if not h["tie"]]
    learner = LineCoSparNLP.from_history(space, actions, pairs, config=LearnerConfig.paper())
    post = learner.posterior()
    assert np.max(np.abs(post.mean - np.array(exp["posterior_F"]["mean"]))) <= 1e-6
    assert post.best_index == EXPECTED_BEST[name]
    np.testing.assert_array_equal(learner.best(), np.array(exp["best_action"]["action"]))
    # the stored covariance: eigen-decomposition of (K^-1 + W)^-1 at the mode
    evals = np.sort(np.array(exp["posterior_F"]["cov_evals"]))
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(post.cov)), evals, rtol=1e-6)
    # ... and the learner continues from there: an off-grid batch on a line through a*
    batch = learner.ask()
    assert len(batch) == 2 and all(space.contains(a) for a in batch)
    # our default continues from the same data, with fitted hyperparameters
    ours = LineCoSparNLP.from_history(space, actions, pairs)
    assert ours.kernel.lengthscales != learner.kernel.lengthscales
    assert all(space.is_on_grid(a) or any(np.array_equal(a, b) for b in ours.posterior().actions)
               for a in ours.ask())


@pytest.mark.parametrize("name", ["amber_p", "amber_s"])
def test_new_actions_lie_on_the_paper_line_through_previous_best(
    name: str, load_experiment: Loader
) -> None:
    """Each off-grid new action is a*_{i-1} + n * (delta * u), u toward a grid action."""
    exp = load_experiment(name)
    space = ActionSpace.paper_default()
    A = np.array([v["action"] for v in exp["visited_actions"]])
    grid = space.grid()
    checked = 0
    for i, h in enumerate(exp["history"]):
        if i == 0 or not h["new_actions_this_iteration"]:
            continue
        seen, mean = _fit(exp, upto=i)
        best = A[seen[int(np.argmax(mean))]]
        D = (A[h["new_actions_this_iteration"]] - best) / space.discretization
        n = np.linalg.norm(D, axis=1)
        np.testing.assert_allclose(n, np.round(n), atol=1e-6)  # integer multiples of the step
        u = D[0] / n[0]  # the unit raw-unit direction: new = best + n * delta * u
        for row in D[1:]:  # all new actions of an iteration share the line
            assert abs(abs(u @ row) / np.linalg.norm(row) - 1.0) < 1e-6
        # the direction points at some grid action (the paper draws a random one)
        diff = grid - best
        cos = np.abs(diff @ u) / np.maximum(np.linalg.norm(diff, axis=1), 1e-12)
        assert cos.max() > 1.0 - 1e-6
        checked += 1
    assert checked >= 15
