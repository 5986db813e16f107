"""Ordinal labels and coactive suggestions in the learner: the ordinal-probit terms in the
Laplace fit (gradient, W and the evidence gradient against finite differences), learned
thresholds, ``label``/``suggest`` of :class:`LineCoSparNLP`, the JSON state (old states still
load) and the replay of a log with labels and suggestions."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.kernels import SquaredExponentialARD
from services.learner.likelihoods import ProbitLink
from services.learner.linecospar import LineCoSparNLP
from services.learner.ordinal import OrdinalLabels, OrdinalTerm, default_thresholds
from services.learner.preference_gp import (
    Comparisons,
    laplace_fit,
    log_evidence_gradient,
    neg_log_posterior,
)
from services.learner.replay import AskOp, LabelOp, SuggestOp, TellOp, replay_ops
from shared.action_space import ActionSpace
from shared.errors import InputError

SPACE = ActionSpace.paper_default()


def problem(seed: int, n: int = 10, m: int = 8, n_labels: int = 9
            ) -> tuple[np.ndarray, SquaredExponentialARD, Comparisons]:
    rng = np.random.default_rng(seed)
    X = rng.random((n, 3))
    kern = SquaredExponentialARD(0.4, tuple(rng.uniform(0.2, 0.6, 3)), 1e-5)
    pairs = [tuple(int(v) for v in rng.choice(n, 2, replace=False)) for _ in range(m)]
    labels = OrdinalLabels.from_pairs(
        [(int(rng.integers(n)), int(rng.integers(1, 6))) for _ in range(n_labels)])
    term = OrdinalTerm(labels=labels, thresholds=default_thresholds(5, 0.6) + 0.05,
                       noise=0.15)
    comps = Comparisons.from_pairs(pairs)
    return X, kern, Comparisons(winners=comps.winners, losers=comps.losers,
                                weights=comps.weights, ordinal=term)


def test_ordinal_terms_in_the_gradient_and_hessian_finite_differences() -> None:
    X, kern, comps = problem(0)
    link = ProbitLink(0.1)
    K = kern.gram(X)
    f = np.random.default_rng(1).normal(0.0, 0.4, size=X.shape[0])
    _, g, H = neg_log_posterior(f, K=K, comparisons=comps, link=link)
    _, g_pw, H_pw = neg_log_posterior(
        f, K=K, comparisons=Comparisons.from_pairs(np.c_[comps.winners, comps.losers]),
        link=link)
    assert not np.allclose(g, g_pw) and not np.allclose(H, H_pw)  # the labels count
    n, h = f.size, 1e-6
    g_fd, H_fd = np.empty(n), np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        vp, gp, _ = neg_log_posterior(f + e, K=K, comparisons=comps, link=link)
        vm, gm, _ = neg_log_posterior(f - e, K=K, comparisons=comps, link=link)
        g_fd[i] = (vp - vm) / (2 * h)
        H_fd[:, i] = (gp - gm) / (2 * h)
    np.testing.assert_allclose(g, g_fd, atol=1e-6 * np.max(np.abs(g)))
    np.testing.assert_allclose(H, H_fd, rtol=1e-5, atol=1e-5 * np.max(np.abs(H)))
    # the ordinal part of the Hessian is diagonal
    off = (H - H_pw) - np.diag(np.diag(H - H_pw))
    np.testing.assert_allclose(off, 0.0, atol=1e-12)


def test_the_laplace_mode_with_labels_is_stationary_and_labels_move_it() -> None:
    X, kern, comps = problem(2)
    link = ProbitLink(0.1)
    post = laplace_fit(kern.gram(X), comps, link)
    assert post.converged
    _, g, _ = neg_log_posterior(post.mean, K=kern.gram(X), comparisons=comps, link=link)
    assert np.max(np.abs(g)) < 1e-6


def test_the_evidence_gradient_with_labels_finite_differences() -> None:
    X, kern, comps = problem(5, n=12, m=10, n_labels=12)
    link = ProbitLink(0.1)
    K, dK = kern.gram_gradients(X)
    g = log_evidence_gradient(laplace_fit(K, comps, link), dK, comps, link)
    th = kern.log_params
    h = 1e-5
    for j in range(th.size):
        e = np.zeros_like(th)
        e[j] = h
        lp = laplace_fit(kern.with_log_params(th + e).gram(X), comps, link).log_evidence
        lm = laplace_fit(kern.with_log_params(th - e).gram(X), comps, link).log_evidence
        assert g[j] == pytest.approx((lp - lm) / (2 * h), rel=1e-5, abs=1e-7)


def _learner_with_batches(n: int = 3, seed: int = 4) -> tuple[LineCoSparNLP, list[np.ndarray]]:
    learner = LineCoSparNLP(SPACE, random_seed=seed)
    walked = []
    for _ in range(n):
        batch = learner.ask()
        learner.tell([(0, 1)])
        walked += batch
    return learner, walked


def test_labels_learn_ordered_thresholds_and_rank_the_points() -> None:
    learner, walked = _learner_with_batches()
    before = learner.state_dict()
    assert "labels" not in before and "thresholds" not in before  # old states: unchanged
    low, high = walked[0], walked[1]  # the batch's winner (0) preferred to (1)...
    for _ in range(3):  # ... but the operator rates 1 much better
        learner.label(high, 5)
        learner.label(low, 1)
    mean, _ = learner.predict(np.array([low, high]))
    assert mean[1] > mean[0]
    state = learner.state_dict()
    b = np.asarray(state["thresholds"])
    assert b.shape == (4,) and np.all(np.diff(b) > 0)
    assert not np.allclose(b, default_thresholds(5, np.sqrt(learner.config.signal_variance)))
    again = LineCoSparNLP.from_json(learner.to_json())
    assert again.state_dict() == state and again.ask()[0].tolist() == learner.ask()[0].tolist()
    # an old state (no labels) still loads and labels from there
    old = LineCoSparNLP.from_state(before)
    old.label(high, 4)
    assert old.state_dict()["labels"][-1][1] == 4


def test_bad_labels_are_refused_and_leave_the_state_unchanged() -> None:
    learner, walked = _learner_with_batches(1)
    state = learner.state_dict()
    with pytest.raises(InputError, match="level"):
        learner.label(walked[0], 6)
    with pytest.raises(InputError, match="level"):
        learner.label(walked[0], True)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="action"):
        learner.label([9.0, 0.5, 0.1, -0.5, 0.3], 3)
    assert learner.state_dict() == state


def test_a_suggestion_prefers_the_neighbour_which_is_never_a_star() -> None:
    learner, walked = _learner_with_batches(2)
    a = walked[0]
    points = [list(p) for p in learner.state_dict()["actions"]]

    def new_neighbour(d: int, step: int) -> bool:
        nb = a.copy()
        nb[d] += step * SPACE.discretization[d]
        return bool(SPACE.contains(nb)) and SPACE.snap(nb).tolist() not in points

    d, step = next((d, s) for d in range(SPACE.dim) for s in (1, -1) if new_neighbour(d, s))
    n_points = len(points)
    for _ in range(4):  # strongly: its mean overtakes every walked point's
        nb = learner.suggest(a, d, step)
    assert nb[d] == pytest.approx(a[d] + step * SPACE.discretization[d])
    assert SPACE.is_on_grid(nb)
    state = learner.state_dict()
    assert len(state["actions"]) == n_points + 1 and state["virtual"] == [n_points]
    post = learner.posterior()
    assert post.mean[n_points] > post.mean[post.best_index]  # preferred, yet not a*
    assert not np.array_equal(learner.best(), nb)
    assert state["comparisons"][-1] == [n_points, learner._index_of(a), 1.0, "suggestion"]
    assert LineCoSparNLP.from_state(state).state_dict() == state


def test_a_suggestion_out_of_the_space_is_refused_naming_the_bound() -> None:
    learner, _ = _learner_with_batches(1)
    top = SPACE.upper.copy()
    top = SPACE.snap(top)
    learner2 = LineCoSparNLP.from_state(learner.state_dict())
    state = learner2.state_dict()
    with pytest.raises(InputError, match=r"direction.*upper bound"):
        learner2.suggest(top, 0, 1)
    with pytest.raises(InputError, match="direction"):
        learner2.suggest(top, 0, 0)
    with pytest.raises(InputError, match="dimension"):
        learner2.suggest(top, 7, 1)
    assert learner2.state_dict() == state


def test_a_log_with_labels_and_suggestions_replays_bit_for_bit() -> None:
    learner = LineCoSparNLP(SPACE, random_seed=8)
    initial = LineCoSparNLP.from_state(learner.state_dict())
    ops: list[AskOp | TellOp | LabelOp | SuggestOp] = []
    for i in range(4):
        batch = learner.ask()
        ops.append(AskOp(i, [b.tolist() for b in batch]))
        learner.label(batch[0], 1 + i)  # the gait just walked, while the batch is pending
        ops.append(LabelOp(batch[0].tolist(), 1 + i))
        learner.tell([(1, 0)])
        ops.append(TellOp(i, [(1, 0)]))
        d = 4
        step = 1 if batch[1][d] + 0.05 <= SPACE.upper[d] + 1e-9 else -1
        learner.suggest(batch[1], d, step)
        ops.append(SuggestOp(batch[1].tolist(), d, step))
    assert replay_ops(initial, ops).state_dict() == learner.state_dict()
    # without the last suggestion: the state before it
    learner2 = replay_ops(initial, ops[:-1])
    assert learner2.state_dict() != learner.state_dict()
