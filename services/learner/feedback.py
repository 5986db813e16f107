"""Operator feedback on one batch: validation and the feedback policy.

Paper: Tucker et al., ICRA 2021, Sec. IV and V: the operator compares the gaits of a batch
pairwise (``m = C(n, 2)`` comparisons for ``n`` gaits); the experiments record gaits whose
optimization failed (or that fell) as losing to the other gait of the iteration.

Policy (:class:`FeedbackPolicy`):

* a "no preference" between two gaits is recorded; with ``tie_weight = 0`` (this policy's
  default, and the paper's) it carries no likelihood term; ``tie_weight = w > 0`` (the learner's
  default configuration: 1) adds ``w/2 log p(a > b) + w/2 log p(b > a)`` (or Davidson's tie
  likelihood, :class:`services.learner.likelihoods.DavidsonTie`), which pulls the two utilities
  together;
* ``failed_lose_to_walking`` (default on): every failed gait of the batch (``failed``: it fell
  or was aborted on the robot) loses to every walking gait of the batch; a preference for a
  failed gait over a walking one is then a contradiction and is rejected;
* a gait that was never walked because its solve failed (``solve_failed``) or timed out
  (``timed_out``) says nothing about the operator's taste: no comparison involves it (a
  preference naming it is rejected) and it is not an executed action; a failed solve goes to the
  learner's feasibility map, a time-out nowhere.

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
        failed: batch indices of failed gaits (they fell: they lose under the policy).
        solve_failed: batch indices of gaits whose solve failed (never walked).
        timed_out: batch indices of gaits whose solve timed out (never walked).
    """

    preferences: tuple[Pair, ...]
    failure_pairs: tuple[Pair, ...]
    ties: tuple[Pair, ...]
    failed: tuple[int, ...]
    solve_failed: tuple[int, ...] = ()
    timed_out: tuple[int, ...] = ()

    @property
    def not_walked(self) -> tuple[int, ...]:
        """Batch indices of the gaits that were never walked (no solve)."""
        return self.solve_failed + self.timed_out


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


def _indices(value: Any, field: str, n: int) -> list[int]:
    if value is None:
        return []
    if isinstance(value, str | bytes) or not isinstance(value, Iterable):
        raise InputError(field, f"is {value!r}", "pass a list of batch indices")
    out: list[int] = []
    for k, v in enumerate(value):
        i = _index(v, f"{field}[{k}]", n)
        if i not in out:
            out.append(i)
    return out


def parse_feedback(
    batch_size: int,
    prefs: Any,
    *,
    failed: Any = None,
    ties: Any = None,
    solve_failed: Any = None,
    timed_out: Any = None,
    policy: FeedbackPolicy,
) -> BatchFeedback:
    """Validate the feedback on a batch of ``batch_size`` gaits.

    Args:
        batch_size: number of gaits in the batch.
        prefs: ``(winner, loser)`` batch-index pairs; ``[]`` with no ``failed``/``ties`` means
            "no preference" among the whole batch.
        failed: batch indices of gaits that fell (or, from callers that do not tell the kinds
            apart, whose solve failed): they lose under ``failed_lose_to_walking``.
        ties: explicit "no preference" pairs.
        solve_failed: batch indices of gaits whose solve genuinely failed (never walked).
        timed_out: batch indices of gaits whose solve timed out (never walked).
        policy: the feedback policy.

    Raises:
        InputError: naming the offending field (``prefs[k][j]``, ``failed[k]``, ``ties[k]``,
            ``solve_failed[k]``, ``timed_out[k]``).
    """
    p = _pairs(prefs, "prefs", batch_size)
    f_list = _indices(failed, "failed", batch_size)
    sf_list = _indices(solve_failed, "solve_failed", batch_size)
    to_list = _indices(timed_out, "timed_out", batch_size)
    t = [] if ties is None else _pairs(ties, "ties", batch_size)
    kinds = {"failed": f_list, "solve_failed": sf_list, "timed_out": to_list}
    seen: dict[int, str] = {}
    for field, idx in kinds.items():
        for k, i in enumerate(idx):
            if i in seen:
                raise InputError(
                    f"{field}[{k}]",
                    f"gait {i} is also in '{seen[i]}'",
                    "give each gait one outcome: fell (failed), solve_failed or timed_out",
                )
            seen[i] = field
    unwalked = set(sf_list) | set(to_list)
    for field, pairs in (("prefs", p), ("ties", t)):
        for k, pair in enumerate(pairs):
            for i in pair:
                if i in unwalked:
                    raise InputError(
                        f"{field}[{k}]",
                        f"names gait {i}, which was never walked ({seen[i]})",
                        "compare only the gaits that were solved and run",
                    )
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
        walking = [i for i in range(batch_size) if i not in failed_set and i not in unwalked]
        extra = [(w, i) for i in f_list for w in walking if (w, i) not in stated]
    if not p and not f_list and ties is None:
        t = list(combinations([i for i in range(batch_size) if i not in unwalked], 2))
    return BatchFeedback(
        preferences=tuple(p),
        failure_pairs=tuple(extra),
        ties=tuple(t),
        failed=tuple(f_list),
        solve_failed=tuple(sf_list),
        timed_out=tuple(to_list),
    )
