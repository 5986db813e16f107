"""Rebuild a learner exactly by replaying its feedback log.

An undo must leave the learner as if the undone feedback had never been given: not an
approximate "forget", but the same state bit for bit. The learner is deterministic given its
configuration and seed (its random generator is part of its state), so asking and telling the
recorded feedback again, in order, from a fresh learner gives exactly the state the learner had
at each point of the log. Each replayed ``ask`` must propose the batch that was recorded: a
different batch means the log and the learner disagree (another version, another seed), and the
replay stops with :class:`ReplayMismatchError` instead of rebuilding something else.

Pure numerics: no I/O.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from services.learner.linecospar import LineCoSparNLP
from shared.errors import InputError


class ReplayMismatchError(InputError):
    """A replayed ``ask`` proposed another batch than the log recorded."""


@dataclass(frozen=True)
class ReplayStep:
    """One told iteration of the log: the batch proposed and the feedback told on it.

    Attributes:
        iteration: the iteration number (for the error message).
        actions: the batch :meth:`LineCoSparNLP.ask` proposed [raw units].
        prefs: ``(winner, loser)`` batch indices told.
        failed: batch indices told as failed.
        ties: "no preference" pairs told (None: the learner's default for an empty answer).
    """

    iteration: int
    actions: Sequence[Sequence[float]]
    prefs: Sequence[tuple[int, int]] = ()
    failed: Sequence[int] = ()
    ties: Sequence[tuple[int, int]] | None = field(default=None)


@dataclass(frozen=True)
class AskOp:
    """``ask()`` proposed ``actions`` for ``iteration`` (checked on replay)."""

    iteration: int
    actions: Sequence[Sequence[float]]


@dataclass(frozen=True)
class TellOp:
    """``tell()`` on the pending batch of ``iteration``."""

    iteration: int
    prefs: Sequence[tuple[int, int]] = ()
    failed: Sequence[int] = ()
    ties: Sequence[tuple[int, int]] | None = None
    solve_failed: Sequence[int] = ()
    timed_out: Sequence[int] = ()


@dataclass(frozen=True)
class LabelOp:
    """``label(action, level)``: an ordinal rating (1..5) of an executed action."""

    action: Sequence[float]
    level: int


@dataclass(frozen=True)
class SuggestOp:
    """``suggest(action, dimension, direction)``: a coactive suggestion on an executed action."""

    action: Sequence[float]
    dimension: int
    direction: int


#: One learner operation of the ordered log (the order matters: a hyperparameter fit starts
#: from the kernel the previous operation left).
LearnerOp = AskOp | TellOp | LabelOp | SuggestOp


def replay_ops(initial: LineCoSparNLP, ops: Iterable[LearnerOp]) -> LineCoSparNLP:
    """The learner after applying ``ops`` in order, starting from ``initial`` (not changed).

    Raises:
        ReplayMismatchError: a replayed ``ask`` proposed another batch than the log's (the
            iteration is named).
        InputError: a logged operation is invalid for the learner.
    """
    learner = LineCoSparNLP.from_state(initial.state_dict())
    for op in ops:
        if isinstance(op, AskOp):
            got = np.asarray(learner.ask(), dtype=float)
            want = np.asarray(op.actions, dtype=float)
            if got.shape != want.shape or not np.array_equal(got, want):
                raise ReplayMismatchError(
                    f"iterations[{op.iteration}].actions",
                    f"were {want.tolist()} in the log but the learner proposes {got.tolist()} "
                    "on replay",
                    "replay with the learner version, configuration and seed that wrote the log",
                )
        elif isinstance(op, TellOp):
            extra: dict[str, list[int]] = {}
            if op.solve_failed:
                extra["solve_failed"] = list(op.solve_failed)
            if op.timed_out:
                extra["timed_out"] = list(op.timed_out)
            learner.tell(list(op.prefs), failed=list(op.failed),
                         ties=None if op.ties is None else list(op.ties), **extra)
        elif isinstance(op, LabelOp):
            learner.label(list(op.action), int(op.level))
        else:
            learner.suggest(list(op.action), int(op.dimension), int(op.direction))
    return learner


def replay_until_mismatch(initial: LineCoSparNLP, ops: Sequence[LearnerOp]
                          ) -> tuple[LineCoSparNLP, int | None]:
    """Replay ``ops`` until an ``ask`` proposes another batch than the log's.

    Returns:
        The learner after every op before that ``ask`` (all of them when none differs), and
        the index of the differing ``ask`` in ``ops`` (None: the whole log replayed).
    """
    learner = LineCoSparNLP.from_state(initial.state_dict())
    for k, op in enumerate(ops):
        before = learner.state_dict() if isinstance(op, AskOp) else None
        try:
            learner = replay_ops(learner, [op])
        except ReplayMismatchError:
            assert before is not None
            return LineCoSparNLP.from_state(before), k
    return learner, None


def ops_of_steps(steps: Iterable[ReplayStep], *, ask_next: bool = False,
                 next_actions: Sequence[Sequence[float]] | None = None,
                 next_iteration: int = -1) -> list[LearnerOp]:
    """The op log of told iterations (``ask`` then ``tell`` each)."""
    ops: list[LearnerOp] = []
    for step in steps:
        ops.append(AskOp(step.iteration, step.actions))
        ops.append(TellOp(step.iteration, step.prefs, step.failed, step.ties))
    if ask_next and next_actions is not None:
        ops.append(AskOp(next_iteration, next_actions))
    return ops


def replay(initial: LineCoSparNLP, steps: Iterable[ReplayStep], *,
           ask_next: bool = False) -> LineCoSparNLP:
    """The learner after telling ``steps`` in order, starting from ``initial`` (not changed).

    Args:
        initial: the learner the log starts from (a fresh one: no batch pending).
        steps: the told iterations, oldest first.
        ask_next: also ask for the next batch (the state of a learner awaiting feedback on it).

    Raises:
        ReplayMismatchError: a replayed batch differs from the recorded one (the iteration is
            named).
        InputError: the recorded feedback is invalid for the learner.
    """
    learner = replay_ops(initial, ops_of_steps(steps))
    if ask_next:
        learner.ask()
    return learner
