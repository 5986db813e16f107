"""Send any operator message of the preference key and wait for its acknowledgement.

:class:`~services.learner.experiment_node.ExperimentClient.prefer` sends a
:class:`~shared.schemas.experiment.Preference`; the same key (the operator's own
``preference/<operator>``) carries :class:`~shared.schemas.experiment.Undo`,
:class:`~shared.schemas.experiment.Label` and :class:`~shared.schemas.experiment.Suggestion`
too (the service dispatches on ``schema_name``). :func:`send_message` sends any of them the
same way: stamped with the time and the client's operator, acknowledged by ``message_id``.
"""

from __future__ import annotations

import time
from typing import Any

from shared.schemas.experiment import Label, Preference, PreferenceAck, Suggestion, Undo

OperatorMessage = Preference | Undo | Label | Suggestion


def send_message(client: Any, message: OperatorMessage, *, timeout_s: float = 10.0
                 ) -> PreferenceAck:
    """Publish ``message`` on ``client``'s preference key and wait for its acknowledgement.

    Args:
        client: a started :class:`~services.learner.experiment_node.ExperimentClient`.

    Raises:
        ServiceUnavailableError: no acknowledgement within ``timeout_s``.
    """
    update: dict[str, object] = {"sent_at_unix_s": time.time()}
    if client.operator is not None:
        update["operator"] = client.operator
    msg = message.model_copy(update=update)
    n_before = len(client.acks)
    client.send_raw(msg.model_dump_json().encode())
    mid = msg.message_id
    ack: PreferenceAck = client.wait_for(
        lambda: next((a for a in client.acks[n_before:] if a.message_id == mid), None),
        timeout_s,
    )
    return ack


def describe_message(message: OperatorMessage) -> str:
    """One line naming what ``message`` asks (for the console and the CLI)."""
    if isinstance(message, Undo):
        which = "the last answer" if message.iteration is None else (
            f"iteration {message.iteration}'s answer")
        return f"undo {which}"
    if isinstance(message, Label):
        return f"label {message.level} for gait {message.slot} of iteration {message.iteration}"
    if isinstance(message, Suggestion):
        sign = "more" if message.direction > 0 else "less"
        return (f"suggestion: gait {message.slot} of iteration {message.iteration} with {sign} "
                f"{message.dimension}")
    if message.no_preference:
        return f"iteration {message.iteration}: no preference"
    pairs = ", ".join(f"{p.winner}>{p.loser}" for p in message.pairs)
    return f"iteration {message.iteration}: {pairs}"
