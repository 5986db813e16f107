"""Operator feedback on one batch: validation and the feedback policy.

Paper: Tucker et al., ICRA 2021, Sec. IV and V: the operator compares the gaits of a batch
pairwise (``m = C(n, 2)`` comparisons for ``n`` gaits); the experiments record gaits whose
optimization failed (or that fell) as losing to the other gait of the iteration.

Policy (:class:`FeedbackPolicy`):

* a "no preference" between two gaits is recorded; by default it carries no likelihood term
  (``tie_weight = 0``); ``tie_weight = w > 0`` adds ``w/2 log p(a > b) + w/2 log p(b > a)``,
  which pulls the two utilities together;
* ``failed_lose_to_walking`` (default on): every failed gait of the batch loses to every walking
  gait of the batch; a preference for a failed gait over a walking one is then a contradiction
  and is rejected.

Every check runs before anything is recorded, so invalid feedback loses no data.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from itertools import combinations
from numbers import Integral
from typing import Any

from shared.errors import InputError

Pair = tuple[int, int]


@dataclass(frozen=True)
class FeedbackPolicy:
    """How a batch's feedback becomes likelihood terms.

    Attributes:
        failed_lose_to_walking: failed gaits lose to every walking gait of their batch.
        tie_weight: likelihood weight of a "no preference" (0 = recorded only).
    """

    failed_lose_to_walking: bool = True
    tie_weight: float = 0.0


@dataclass(frozen=True)
class BatchFeedback:
    """Validated feedback on one batch, in batch-local indices.

    Attributes:
        preferences: operator's ``(winner, loser)`` pairs.
        failure_pairs: ``(walking, failed)`` pairs added by the policy (not already stated).
        ties: pairs recorded as "no preference".
        failed: batch indices of failed gaits.
    """

    preferences: tuple[Pair, ...]
    failure_pairs: tuple[Pair, ...]
    ties: tuple[Pair, ...]
    failed: tuple[int, ...]


def _index(value: Any, field: str, n: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise InputError(field, f"is {value!r} ({type(value).__name__})", "pass an int index")
    i = int(value)
    if not 0 <= i < n:
        raise InputError(field, f"index {i} is outside the batch [0, {n})", f"use 0..{n - 1}")
    return i


def _pairs(value: Any, field: str, n: int) -> list[Pair]:
    if isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise InputError(field, f"is {value!r}", "pass a list of (winner, loser) index pairs")
    out: list[Pair] = []
    for k, pair in enumerate(value):
        f = f"{field}[{k}]"
        items = None if isinstance(pair, str | bytes) or not isinstance(pair, Iterable) else (
            list(pair)
        )
        if items is None or len(items) != 2:
            raise InputError(f, f"is {pair!r}", "pass a pair (winner index, loser index)")
        a = _index(items[0], f"{f}[0]", n)
        b = _index(items[1], f"{f}[1]", n)
        if a == b:
            raise InputError(f, f"compares gait {a} with itself", "pair two different gaits")
        out.append((a, b))
    return out


def parse_feedback(
    batch_size: int,
    prefs: Any,
    *,
    failed: Any = None,
    ties: Any = None,
    policy: FeedbackPolicy,
) -> BatchFeedback:
    """Validate the feedback on a batch of ``batch_size`` gaits.

    Args:
        batch_size: number of gaits in the batch.
        prefs: ``(winner, loser)`` batch-index pairs; ``[]`` with no ``failed``/``ties`` means
            "no preference" among the whole batch.
        failed: batch indices of gaits whose solve failed or that fell.
        ties: explicit "no preference" pairs.
        policy: the feedback policy.

    Raises:
        InputError: naming the offending field (``prefs[k][j]``, ``failed[k]``, ``ties[k]``).
    """
    p = _pairs(prefs, "prefs", batch_size)
    f_list: list[int] = []
    if failed is not None:
        if isinstance(failed, str | bytes) or not isinstance(failed, Iterable):
            raise InputError("failed", f"is {failed!r}", "pass a list of batch indices")
        for k, v in enumerate(failed):
            i = _index(v, f"failed[{k}]", batch_size)
            if i not in f_list:
                f_list.append(i)
    t = [] if ties is None else _pairs(ties, "ties", batch_size)
    failed_set = set(f_list)
    extra: list[Pair] = []
    if policy.failed_lose_to_walking and failed_set:
        for k, (a, b) in enumerate(p):
            if a in failed_set and b not in failed_set:
                raise InputError(
                    f"prefs[{k}]",
                    f"prefers failed gait {a} to walking gait {b}",
                    "drop the pair or remove the gait from 'failed' (failed gaits lose to "
                    "walking ones under this policy)",
                )
        stated = set(p)
        walking = [i for i in range(batch_size) if i not in failed_set]
        extra = [(w, i) for i in f_list for w in walking if (w, i) not in stated]
    if not p and not f_list and ties is None:
        t = list(combinations(range(batch_size), 2))
    return BatchFeedback(
        preferences=tuple(p), failure_pairs=tuple(extra), ties=tuple(t), failed=tuple(f_list)
    )
