"""Replaying the feedback log rebuilds the learner bit for bit; a log the learner disagrees
with is refused, naming the iteration."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from services.learner.linecospar import LineCoSparNLP
from services.learner.replay import ReplayMismatchError, ReplayStep, replay
from shared.action_space import ActionSpace


def _run(learner: LineCoSparNLP, n: int) -> tuple[list[ReplayStep], list[dict[str, Any]]]:
    """``n`` iterations of varied feedback: the log, and the state awaiting each answer."""
    rng = np.random.default_rng(5)
    steps, states = [], []
    for i in range(n):
        batch = learner.ask()
        states.append(learner.state_dict())
        kind = i % 4
        if kind == 0:
            fb = {"prefs": [(0, 1)], "failed": [], "ties": None}
        elif kind == 1:
            fb = {"prefs": [], "failed": [], "ties": [(0, 1)]}  # no preference
        elif kind == 2:
            fb = {"prefs": [], "failed": [int(rng.integers(2))], "ties": []}  # one fell
        else:
            fb = {"prefs": [(1, 0)], "failed": [], "ties": None}
        learner.tell(fb["prefs"], failed=fb["failed"], ties=fb["ties"])
        steps.append(ReplayStep(iteration=i, actions=[a.tolist() for a in batch], **fb))
    return steps, states


@pytest.mark.parametrize("make", [
    lambda: LineCoSparNLP(ActionSpace.paper_default(), random_seed=3),
    lambda: LineCoSparNLP.paper(ActionSpace.paper_default(), random_seed=3),
], ids=["default", "paper"])
def test_replay_rebuilds_the_state_before_each_answer_exactly(
    make: Callable[[], LineCoSparNLP],
) -> None:
    learner = make()
    initial = LineCoSparNLP.from_state(learner.state_dict())
    steps, states = _run(learner, 8)
    final = learner.state_dict()
    for k in (0, 3, 7):  # undo iteration k's answer: the learner awaits it again
        assert replay(initial, steps[:k], ask_next=True).state_dict() == states[k]
    assert replay(initial, steps).state_dict() == final
    assert initial.state_dict()["iteration"] == 0  # the initial learner is left as it was


def test_a_log_the_learner_disagrees_with_is_refused_naming_the_iteration() -> None:
    learner = LineCoSparNLP(ActionSpace.paper_default(), random_seed=3)
    initial = LineCoSparNLP.from_state(learner.state_dict())
    steps, _ = _run(learner, 4)
    forged = [*steps[:2], ReplayStep(iteration=2, actions=[list(steps[2].actions[1]),
                                                            list(steps[2].actions[0])],
                                     prefs=steps[2].prefs)]
    with pytest.raises(ReplayMismatchError, match=r"iterations\[2\]\.actions.*Fix: replay"):
        replay(initial, forged)
    other_seed = LineCoSparNLP(ActionSpace.paper_default(), random_seed=4)
    with pytest.raises(ReplayMismatchError, match=r"iterations\[0\]"):
        replay(other_seed, steps)
