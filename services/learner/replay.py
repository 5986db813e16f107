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
    learner = LineCoSparNLP.from_state(initial.state_dict())
    for step in steps:
        batch = learner.ask()
        want = np.asarray(step.actions, dtype=float)
        got = np.asarray(batch, dtype=float)
        if got.shape != want.shape or not np.array_equal(got, want):
            raise ReplayMismatchError(
                f"iterations[{step.iteration}].actions",
                f"were {want.tolist()} in the log but the learner proposes {got.tolist()} on "
                "replay",
                "replay with the learner version, configuration and seed that wrote the log",
            )
        learner.tell(list(step.prefs), failed=list(step.failed),
                     ties=None if step.ties is None else list(step.ties))
    if ask_next:
        learner.ask()
    return learner
