"""Failures told apart: a fall loses (``failed``), a failed solve or a time-out is no
comparison (``solve_failed`` joins the feasibility map, ``timed_out`` leaves nothing); old JSON
states (written before these, and before the newer configuration fields) load and resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.learner.config import LearnerConfig
from services.learner.feedback import FeedbackPolicy, parse_feedback
from services.learner.linecospar import LEGACY_CONFIG, LineCoSparNLP
from shared.action_space import ActionSpace
from shared.errors import InputError

SPACE = ActionSpace.paper_default()
OPT = np.array([0.5, 0.6, 0.13, -0.4, 0.3])


def utility(a: np.ndarray) -> float:
    return float(np.exp(-0.5 * np.sum(((SPACE.normalized(a) - SPACE.normalized(OPT)) / 0.4) ** 2)))


def answer(batch: list[np.ndarray]) -> list[tuple[int, int]]:
    return [(0, 1)] if utility(batch[0]) >= utility(batch[1]) else [(1, 0)]


def test_parse_failure_kinds() -> None:
    pol = FeedbackPolicy()
    fb = parse_feedback(3, [(0, 1)], failed=[2], solve_failed=None, policy=pol)
    assert fb.failure_pairs == ((0, 2), (1, 2)) and fb.not_walked == ()
    fb = parse_feedback(3, [(0, 1)], solve_failed=[2], policy=pol)
    assert fb.failure_pairs == () and fb.solve_failed == (2,) and fb.not_walked == (2,)
    fb = parse_feedback(3, [], timed_out=[1], policy=pol)
    assert fb.ties == ((0, 2),)  # "no preference" among the gaits that were walked
    fb = parse_feedback(3, [], failed=[2], timed_out=[0], policy=pol)
    assert fb.failure_pairs == ((1, 2),)  # a fall loses to the walking gaits only


@pytest.mark.parametrize(
    ("prefs", "kwargs", "field"),
    [
        ([(0, 1)], {"solve_failed": [1]}, r"prefs\[0\]"),
        ([], {"timed_out": [0], "ties": [(0, 1)]}, r"ties\[0\]"),
        ([], {"failed": [0], "solve_failed": [0]}, r"solve_failed\[0\]"),
        ([], {"solve_failed": [1], "timed_out": [1]}, r"timed_out\[0\]"),
        ([], {"timed_out": [5]}, r"timed_out\[0\]"),
        ([], {"solve_failed": "0"}, "solve_failed"),
    ],
)
def test_bad_failure_feedback_names_the_field_and_loses_nothing(
    prefs: object, kwargs: dict[str, object], field: str
) -> None:
    learner = LineCoSparNLP(SPACE, random_seed=1)
    learner.tell(answer(learner.ask()))
    learner.ask()
    before = learner.to_json()
    with pytest.raises(InputError, match=field):
        learner.tell(prefs, **kwargs)  # type: ignore[arg-type]
    assert learner.to_json() == before


def test_solve_failure_is_no_comparison_and_joins_the_feasibility_map() -> None:
    learner = LineCoSparNLP(SPACE, random_seed=2)
    learner.tell(answer(learner.ask()))
    n_actions = learner.posterior().actions.shape[0]
    batch = learner.ask()
    learner.tell([], solve_failed=[1])
    assert learner.n_comparisons == 1 and learner.iteration == 2
    acts = learner.posterior().actions
    assert not any(np.array_equal(a, batch[1]) for a in acts)  # never an executed action
    assert acts.shape[0] in (n_actions, n_actions + 1)
    assert any(np.array_equal(a, batch[1]) for a in learner.known_infeasible)
    state = learner.state_dict()
    assert state["not_walked"][0]["kind"] == "solve_failed" and "known_infeasible" in state
    again = LineCoSparNLP.from_json(learner.to_json())
    assert again.to_json() == learner.to_json()
    for _ in range(8):  # the failed action is never proposed again
        b = learner.ask()
        assert not any(np.array_equal(a, batch[1]) for a in b)
        learner.tell(answer(b))


def test_time_out_leaves_nothing_against_the_action() -> None:
    learner = LineCoSparNLP(SPACE, random_seed=3)
    learner.tell(answer(learner.ask()))
    learner.ask()
    learner.tell([], timed_out=[0, 1])
    assert learner.n_comparisons == 1 and learner.iteration == 2
    assert learner.known_infeasible.shape == (0, 5)
    assert learner.posterior().actions.shape[0] == 2
    assert [r["kind"] for r in learner.state_dict()["not_walked"]] == ["timed_out"] * 2


def test_a_fall_still_loses_and_the_old_call_works() -> None:
    learner = LineCoSparNLP(SPACE, random_seed=4)
    learner.tell(answer(learner.ask()))
    batch = learner.ask()
    learner.tell([], failed=[0])  # the existing signature: the fallen gait loses
    post = learner.posterior()
    i0 = next(k for k, a in enumerate(post.actions) if np.array_equal(a, batch[0]))
    i1 = next(k for k, a in enumerate(post.actions) if np.array_equal(a, batch[1]))
    assert post.mean[i1] > post.mean[i0] and learner.n_comparisons == 2


def test_a_first_batch_that_never_walked() -> None:
    learner = LineCoSparNLP(SPACE, random_seed=5)
    first = learner.ask()
    learner.tell([], solve_failed=[0], timed_out=[1])
    assert learner.iteration == 1 and learner.n_comparisons == 0
    with pytest.raises(InputError, match="best"):
        learner.best()
    second = learner.ask()  # uniformly random again, without the failed action
    assert len(second) == 2
    learner.tell(answer(second))
    assert not any(np.array_equal(first[0], a) for a in learner.posterior().actions)


def _legacy_state(learner: LineCoSparNLP) -> dict[str, object]:
    """The state as the learner before this change wrote it (no newer keys)."""
    state = json.loads(learner.to_json())
    for key in LEGACY_CONFIG:
        state["config"].pop(key)
    state.pop("recommended")
    assert "not_walked" not in state
    return state


@pytest.mark.parametrize("pending", [False, True])
def test_old_states_load_and_resume_as_they_ran(pending: bool) -> None:
    old_cfg = LearnerConfig(**LEGACY_CONFIG)  # what the older states ran
    ran = LineCoSparNLP(SPACE, random_seed=6, config=old_cfg)
    for _ in range(5):
        ran.tell(answer(ran.ask()))
    if pending:
        ran.ask()
    resumed = LineCoSparNLP.from_state(_legacy_state(ran))
    assert resumed.config == old_cfg  # the newer fields take the legacy values
    np.testing.assert_array_equal(resumed.best(), ran.best())
    for _ in range(4):
        a, b = ran.ask(), resumed.ask()
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        ran.tell(answer(a))
        resumed.tell(answer(b))
    np.testing.assert_array_equal(resumed.best(), ran.best())
    resumed.ask()
    resumed.tell([], solve_failed=[0])  # and the new feedback kinds work on a resumed one
    assert resumed.known_infeasible.shape == (1, 5)


def test_a_state_written_by_the_previous_version_resumes_exactly() -> None:
    """``data/learner_state_038ba96.json``: a state the learner wrote before this change (a
    fall told with ``failed``, a batch pending), with the next three batches it proposed."""
    rec = json.loads((Path(__file__).parent / "data" / "learner_state_038ba96.json").read_text())
    assert "best_switch_z" not in rec["state"]["config"]
    learner = LineCoSparNLP.from_state(rec["state"])
    for want in rec["next_batches"]:
        got = learner.ask()
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        learner.tell(answer(got))
    np.testing.assert_array_equal(learner.best(), rec["best_after"])
