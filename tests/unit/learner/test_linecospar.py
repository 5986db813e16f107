"""LineCoSparNLP: interface, feedback policy, input errors without data loss, JSON state."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.learner.config import LearnerConfig
from services.learner.linecospar import LineCoSparNLP
from shared.action_space import ActionParameter, ActionSpace
from shared.errors import InputError

SPACE = ActionSpace.paper_default()
OPT = np.array([0.5, 0.6, 0.13, -0.4, 0.3])


def utility(a: np.ndarray) -> float:
    return float(np.exp(-0.5 * np.sum(((SPACE.normalized(a) - SPACE.normalized(OPT)) / 0.4) ** 2)))


def answer(batch: list[np.ndarray]) -> list[tuple[int, int]]:
    return [(0, 1)] if utility(batch[0]) >= utility(batch[1]) else [(1, 0)]


def run(learner: LineCoSparNLP, iters: int) -> LineCoSparNLP:
    for _ in range(iters):
        learner.tell(answer(learner.ask()))
    return learner


def test_interface_of_the_default() -> None:
    learner = LineCoSparNLP(ActionSpace.paper_default(), n_per_iteration=2, random_seed=0)
    batch = learner.ask()
    assert len(batch) == 2 and all(a.shape == (5,) for a in batch)
    assert not np.array_equal(batch[0], batch[1])
    assert all(SPACE.is_on_grid(a) for a in batch)
    learner.tell([(0, 1)])
    np.testing.assert_array_equal(learner.best(), batch[0])
    post = learner.posterior()
    assert post.actions.shape == (2, 5) and post.mean.shape == (2,) and post.cov.shape == (2, 2)
    assert post.mean[0] > post.mean[1]
    np.testing.assert_allclose(post.cov, post.cov.T)
    assert np.all(np.linalg.eigvalsh(post.cov) > 0)
    for _ in range(5):
        b = learner.ask()
        assert all(SPACE.is_on_grid(a) and SPACE.contains(a) for a in b)  # snapped lines
        learner.tell(answer(b))
    assert learner.iteration == 6


def test_ask_is_idempotent_until_tell() -> None:
    learner = run(LineCoSparNLP(SPACE, random_seed=1), 3)
    a, b = learner.ask(), learner.ask()
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_learns_a_smooth_utility() -> None:
    learner = run(LineCoSparNLP(SPACE, random_seed=2), 30)
    g = SPACE.grid()
    u = np.array([utility(x) for x in g])
    assert (utility(learner.best()) - u.min()) / (u.max() - u.min()) > 0.75


def test_paper_configuration() -> None:
    learner = LineCoSparNLP.paper(SPACE, random_seed=3)
    assert learner.config == LearnerConfig.paper()
    assert learner.kernel.lengthscales == (0.03, 0.05, 0.04, 0.2, 0.05)
    first = learner.ask()
    assert all(SPACE.is_on_grid(a) for a in first)  # the first batch is uniform on the grid
    run(learner, 6)
    assert learner.kernel.lengthscales == (0.03, 0.05, 0.04, 0.2, 0.05)  # fixed
    off = [a for a in learner.posterior().actions if not SPACE.is_on_grid(a)]
    assert off  # line points are not snapped
    assert all(SPACE.contains(a) for a in learner.posterior().actions)


def test_paper_needs_lengthscales_for_other_spaces() -> None:
    sp = ActionSpace.from_parameters(
        [ActionParameter(name="x_m", unit="m", lower=0.0, upper=1.0, discretization=0.1)]
    )
    with pytest.raises(InputError, match="lengthscales"):
        LearnerConfig.paper(sp)
    cfg = LearnerConfig.paper(sp, lengthscales=(0.2,))
    learner = LineCoSparNLP(sp, config=cfg)
    for _ in range(3):
        learner.ask()
        learner.tell([(1, 0)])
    assert learner.best().shape == (1,)


def test_other_action_spaces_and_batch_sizes() -> None:
    sp = ActionSpace.from_parameters(
        [
            ActionParameter(name="a", unit="-", lower=-1.0, upper=1.0, discretization=0.1),
            ActionParameter(name="b", unit="-", lower=0.0, upper=3.0, discretization=0.5),
        ]
    )
    learner = LineCoSparNLP(sp, n_per_iteration=3, random_seed=4)
    for _ in range(4):
        batch = learner.ask()
        assert len(batch) == 3
        assert len({tuple(a) for a in batch}) == 3
        learner.tell([(0, 1), (0, 2), (1, 2)])
    assert learner.n_comparisons == 12
    assert learner.best().shape == (2,)


def test_failed_gaits_lose_to_walking_gaits() -> None:
    learner = LineCoSparNLP(SPACE, n_per_iteration=3, random_seed=5)
    batch = learner.ask()
    learner.tell([(0, 1)], failed=[2])
    assert learner.n_comparisons == 3  # (0, 1) + (0, 2) + (1, 2)
    post = learner.posterior()
    i2 = next(k for k, a in enumerate(post.actions) if np.array_equal(a, batch[2]))
    assert post.mean[i2] == post.mean.min()
    state = learner.state_dict()
    assert sorted(c[3] for c in state["comparisons"]) == ["failed", "failed", "preference"]
    assert sum(state["failures"]) == 1


def test_no_preference_is_recorded_without_likelihood() -> None:
    learner = LineCoSparNLP(SPACE, random_seed=6)
    learner.ask()
    learner.tell([])
    assert learner.n_comparisons == 0
    assert learner.state_dict()["ties"] == [[0, 1]]
    np.testing.assert_array_equal(learner.posterior().mean, 0.0)
    # ... and with a tie weight it pulls utilities together (here: no effect from 0 to 0)
    tied = LineCoSparNLP(SPACE, random_seed=6, config=LearnerConfig(tie_weight=1.0))
    tied.ask()
    tied.tell([(0, 1)])
    tied.ask()
    tied.tell([])
    assert len(tied.state_dict()["ties"]) == 1
    learner.ask()  # proposing after a tie-only history works


@pytest.mark.parametrize(
    ("prefs", "kwargs", "field"),
    [
        ([(0, 2)], {}, r"prefs\[0\]\[1\]"),
        ([(1, 1)], {}, r"prefs\[0\]"),
        ([("0", 1)], {}, r"prefs\[0\]\[0\]"),
        ([(0.5, 1)], {}, r"prefs\[0\]\[0\]"),
        ([(1, 0)], {"failed": [1]}, r"prefs\[0\]"),
        ([], {"failed": [7]}, r"failed\[0\]"),
    ],
)
def test_bad_feedback_raises_and_loses_nothing(
    prefs: object, kwargs: dict[str, object], field: str
) -> None:
    learner = run(LineCoSparNLP(SPACE, random_seed=7), 3)
    learner.ask()
    before = learner.to_json()
    with pytest.raises(InputError, match=field):
        learner.tell(prefs, **kwargs)
    assert learner.to_json() == before
    learner.tell([(0, 1)])  # the pending batch is still there
    assert learner.iteration == 4


def test_tell_without_ask_and_best_without_data() -> None:
    learner = LineCoSparNLP(SPACE)
    with pytest.raises(InputError, match="batch"):
        learner.tell([(0, 1)])
    with pytest.raises(InputError, match="best"):
        learner.best()
    with pytest.raises(InputError, match="n_per_iteration"):
        LineCoSparNLP(SPACE, n_per_iteration=1)


@pytest.mark.parametrize("make", [LineCoSparNLP, LineCoSparNLP.paper])
@pytest.mark.parametrize("pending", [False, True])
def test_json_round_trip_and_same_next_batch(make: object, pending: bool) -> None:
    learner = run(make(SPACE, 2, 8), 6)  # type: ignore[operator]
    if pending:
        learner.ask()
    text = learner.to_json()
    restored = LineCoSparNLP.from_json(json.loads(json.dumps(text)))
    assert restored.to_json() == text
    a, b = learner.ask(), restored.ask()
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    np.testing.assert_array_equal(learner.best(), restored.best())
    # and they keep agreeing after more feedback
    for _ in range(3):
        a, b = learner.ask(), restored.ask()
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        learner.tell(answer(a))
        restored.tell(answer(b))
    assert restored.to_json() == learner.to_json()


def test_malformed_state_is_an_input_error() -> None:
    state = run(LineCoSparNLP(SPACE), 2).state_dict()
    with pytest.raises(InputError, match="schema"):
        LineCoSparNLP.from_state({**state, "schema": "other"})
    bad = dict(state)
    del bad["actions"]
    with pytest.raises(InputError, match="state"):
        LineCoSparNLP.from_state(bad)


def test_original_linecospar_anchor_lag_runs() -> None:
    learner = run(LineCoSparNLP.paper(SPACE, random_seed=9, line_anchor_lag=2), 5)
    assert learner.config.line_anchor_lag == 2
    assert learner.iteration == 5


def test_random_acquisition_baseline() -> None:
    cfg = LearnerConfig(acquisition="random")
    learner = run(LineCoSparNLP(SPACE, random_seed=10, config=cfg), 3)
    assert all(SPACE.is_on_grid(a) for a in learner.posterior().actions)


@pytest.mark.parametrize("rule", ["lcb", "probable"])
def test_uncertainty_aware_best_rules(rule: str) -> None:
    # the rule alone (the default's switching margin would hold an earlier a*)
    cfg = LearnerConfig(best_rule=rule, best_switch_z=0.0)  # type: ignore[arg-type]
    learner = run(LineCoSparNLP(SPACE, random_seed=11, config=cfg), 8)
    post = learner.posterior()
    sd = np.sqrt(np.diag(post.cov))
    if rule == "lcb":
        assert post.best_index == int(np.argmax(post.mean - cfg.best_lcb_beta * sd))
    # a well-supported action: never one that was never preferred
    i = post.best_index
    state = learner.state_dict()
    assert any(c[0] == i for c in state["comparisons"])
    np.testing.assert_array_equal(learner.best(), post.actions[i])
    # reproducible after a JSON round trip
    restored = LineCoSparNLP.from_json(learner.to_json())
    restored.tell(answer(restored.ask()))
    learner.tell(answer(learner.ask()))
    np.testing.assert_array_equal(learner.best(), restored.best())


def test_from_history_validates_its_input() -> None:
    acts = [[0.4, 0.5, 0.09, -0.6, 0.35], [0.5, 0.5, 0.09, -0.6, 0.35]]
    with pytest.raises(InputError, match=r"actions\[1\]\.velocity_mps"):
        LineCoSparNLP.from_history(SPACE, [acts[0], [0.9, 0.5, 0.09, -0.6, 0.35]], [(0, 1)])
    with pytest.raises(InputError, match=r"prefs\[0\]\[1\]"):
        LineCoSparNLP.from_history(SPACE, acts, [(0, 2)])
    learner = LineCoSparNLP.from_history(SPACE, acts, [(1, 0)])
    np.testing.assert_array_equal(learner.best(), acts[1])


def test_recommendation_margin_holds_a_star_until_a_newcomer_is_clearly_ahead() -> None:
    cfg = LearnerConfig(best_switch_z=0.5)
    learner = LineCoSparNLP(SPACE, random_seed=8, config=cfg)
    follow = LineCoSparNLP(SPACE, random_seed=8, config=cfg.model_copy(
        update={"best_switch_z": 0.0}))
    held = 0
    for _ in range(15):
        b = learner.ask()
        assert all(np.array_equal(x, y) for x, y in zip(b, follow.ask(), strict=True))
        learner.tell(answer(b))
        follow.tell(answer(b))
        post = learner.posterior()
        rule = int(np.argmax(post.mean))  # the rule's a*: the lines still go through it
        rec = post.best_index
        np.testing.assert_array_equal(learner.best(), post.actions[rec])
        if rec != rule:
            held += 1
            d = post.mean[rule] - post.mean[rec]
            var = post.cov[rule, rule] + post.cov[rec, rec] - 2 * post.cov[rule, rec]
            assert 0.0 <= d <= 0.5 * np.sqrt(var) + 1e-12  # not clearly ahead
    assert held > 0  # the margin did hold a* at least once on this run
    again = LineCoSparNLP.from_json(learner.to_json())
    np.testing.assert_array_equal(again.best(), learner.best())
