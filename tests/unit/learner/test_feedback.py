"""Feedback validation and the failed-gait / no-preference policy."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.feedback import FeedbackPolicy, parse_feedback
from shared.errors import InputError

POLICY = FeedbackPolicy()


def test_plain_preference() -> None:
    fb = parse_feedback(2, [(1, 0)], policy=POLICY)
    assert fb.preferences == ((1, 0),)
    assert fb.ties == () and fb.failure_pairs == ()


def test_empty_means_no_preference_among_the_batch() -> None:
    assert parse_feedback(2, [], policy=POLICY).ties == ((0, 1),)
    assert parse_feedback(3, [], policy=POLICY).ties == ((0, 1), (0, 2), (1, 2))


def test_failed_gait_loses_to_every_walking_gait() -> None:
    fb = parse_feedback(3, [], failed=[2], policy=POLICY)
    assert set(fb.failure_pairs) == {(0, 2), (1, 2)}
    assert fb.ties == ()
    # a stated pair is not counted twice
    fb = parse_feedback(3, [(0, 2)], failed=[2], policy=POLICY)
    assert fb.failure_pairs == ((1, 2),)
    # policy off: recorded as failed, no extra comparisons
    off = parse_feedback(3, [], failed=[2], policy=FeedbackPolicy(failed_lose_to_walking=False))
    assert off.failure_pairs == () and off.failed == (2,)


def test_preferring_a_failed_gait_contradicts_the_policy() -> None:
    with pytest.raises(InputError, match=r"prefs\[0\]"):
        parse_feedback(2, [(1, 0)], failed=[1], policy=POLICY)


@pytest.mark.parametrize(
    ("prefs", "kwargs", "field"),
    [
        ([(0, 2)], {}, r"prefs\[0\]\[1\]"),
        ([(0, 0)], {}, r"prefs\[0\]"),
        ([(0.0, 1)], {}, r"prefs\[0\]\[0\]"),
        ([(True, 1)], {}, r"prefs\[0\]\[0\]"),
        ([(0, 1, 1)], {}, r"prefs\[0\]"),
        ("01", {}, "prefs"),
        (5, {}, "prefs"),
        ([], {"failed": [3]}, r"failed\[0\]"),
        ([], {"failed": 1}, "failed"),
        ([], {"ties": [(1, 1)]}, r"ties\[0\]"),
        ([(-1, 0)], {}, r"prefs\[0\]\[0\]"),
    ],
)
def test_bad_input_names_the_field(prefs: object, kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(InputError, match=field):
        parse_feedback(2, prefs, policy=POLICY, **kwargs)


def test_numpy_integers_and_arrays_are_accepted() -> None:
    fb = parse_feedback(2, [(np.int64(0), np.int32(1))], policy=POLICY)
    assert fb.preferences == ((0, 1),)
    fb = parse_feedback(3, np.array([[2, 0], [2, 1]]), failed=np.array([1]), policy=POLICY)
    assert fb.preferences == ((2, 0), (2, 1))
    assert fb.failure_pairs == ((0, 1),)
    with pytest.raises(InputError, match=r"prefs\[0\]\[0\]"):
        parse_feedback(2, np.array([[0.5, 1.0]]), policy=POLICY)
