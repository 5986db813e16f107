"""The zenoh edge of the experiment service: preference intake, acknowledgements, state.

Thin handlers over :class:`services.learner.experiment.ExperimentService` (STYLE.md item 3): a
preference sample is parsed and handled by the service, the acknowledgement is published on
``.../ack`` and a rejection also on ``.../errors``; every state change is published on
``.../state``, which is also a queryable answering the current state. No handler lets an
exception escape: a malformed message is answered, logged and stored, never a crash.

:func:`run` builds everything from :class:`ExperimentSettings` (Redis store, Celery solve client,
zenoh session, robot client) and runs the service until stopped, with a
:class:`services.learner.telemetry_recorder.TelemetryRecorder` keeping the telemetry of the
experiment's trials in its store. Every message taken in is answered: closing the node waits for
the handlers still running (the last answer of an experiment ends its run while its handler is
publishing the acknowledgement), and a finished experiment's service keeps answering for
``ExperimentSettings.finished_linger_s`` before it exits.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from services.learner.experiment import EventCallback, ExperimentService
from services.learner.experiment_settings import ExperimentSettings
from shared import keys
from shared.schemas.bridge import payload_excerpt
from shared.schemas.experiment import (
    ExperimentError,
    ExperimentRecord,
    ExperimentState,
    Preference,
    PreferenceAck,
)
from shared.transport import JsonInbox, reliable_publisher, undeclare_all

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("gaitpref.experiment")

#: How long closing the node waits for the handlers still answering a message [s] (a handler
#: waits at most ``ExperimentStore.wait_written``'s 3 s for Redis, plus the store's calls).
HANDLER_DRAIN_S = 15.0

T = TypeVar("T")


class ExperimentNode:
    """Declares the experiment's zenoh entities on ``session`` and wires them to ``service``.

    Args:
        session: an open zenoh session (owned by the caller).
        service: the service; its ``on_state`` is replaced by this node's publisher.
    """

    def __init__(self, session: zenoh.Session, service: ExperimentService) -> None:
        self.session = session
        self.service = service
        eid = service.experiment_id
        self.key = {leaf: keys.experiment_key(eid, leaf) for leaf in keys.EXPERIMENT_LEAVES}
        self._intake: list[Any] = []  # subscribers and the queryable: undeclared first
        self._entities: list[Any] = []  # the publishers: undeclared once the handlers are done
        self._pub_lock = threading.Lock()
        self._idle = threading.Condition()
        self._in_flight = 0
        self.handled = 0

    def start(self) -> ExperimentNode:
        s, k = self.session, self.key
        self._pub_state = reliable_publisher(s, k[keys.EXPERIMENT_STATE_LEAF])
        self._pub_ack = reliable_publisher(s, k[keys.EXPERIMENT_ACK_LEAF], command=True)
        self._pub_err = reliable_publisher(s, k[keys.EXPERIMENT_ERRORS_LEAF])
        self._entities += [self._pub_state, self._pub_ack, self._pub_err]
        # the bare key (open deployments) and every operator's own preference/<operator>
        for pref_key in (k[keys.EXPERIMENT_PREFERENCE_LEAF],
                         f"{k[keys.EXPERIMENT_PREFERENCE_LEAF]}/*"):
            self._intake.append(s.declare_subscriber(pref_key, self._on_preference))
        self._intake.append(s.declare_queryable(k[keys.EXPERIMENT_STATE_LEAF], self._on_query))
        self.service._on_state = self.publish_state
        return self

    def close(self) -> None:
        """Stop taking messages in, let the handlers still running publish their answers (at
        most :data:`HANDLER_DRAIN_S`), then undeclare the publishers."""
        self.service._on_state = None
        undeclare_all(self._intake)
        deadline = time.monotonic() + HANDLER_DRAIN_S
        with self._idle:
            while self._in_flight and (left := deadline - time.monotonic()) > 0:
                self._idle.wait(left)
            if self._in_flight:
                log.warning("experiment %s: %d message(s) still being handled after %g s; "
                            "closing without their answers", self.service.experiment_id,
                            self._in_flight, HANDLER_DRAIN_S)
        undeclare_all(self._entities)

    def __enter__(self) -> ExperimentNode:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def publish_state(self, state: ExperimentState) -> None:
        with self._pub_lock:
            self._pub_state.put(state.model_dump_json())

    def _on_preference(self, sample: zenoh.Sample) -> None:
        with self._idle:
            self._in_flight += 1
        try:
            self._answer(sample)
        finally:
            with self._idle:
                self._in_flight -= 1
                self._idle.notify_all()

    def _answer(self, sample: zenoh.Sample) -> None:
        try:
            payload = sample.payload.to_bytes()
        except Exception:  # an unreadable sample is itself malformed
            payload = b""
        try:
            ack, err = self.service.handle_preference(payload, key_expr=str(sample.key_expr))
        except Exception as exc:  # a bug must not take the intake down: answer, keep serving
            log.exception("preference handling failed")
            ack, err = self._failure_answer(payload, str(sample.key_expr), exc)
        self.handled += 1
        with self._pub_lock:
            if err is not None:
                self._pub_err.put(err.model_dump_json())
            self._pub_ack.put(ack.model_dump_json())

    def _failure_answer(self, payload: bytes, key_expr: str, exc: Exception
                        ) -> tuple[PreferenceAck, ExperimentError]:
        """The answer to a message the service failed on (every message gets one)."""
        now = time.time()
        err = ExperimentError(
            experiment_id=self.service.experiment_id, key_expr=key_expr, field="payload",
            problem=f"the service failed on this message ({type(exc).__name__})",
            fix="report it with the payload excerpt; a well-formed preference still works",
            payload_excerpt=payload_excerpt(payload), t_unix_s=now)
        return PreferenceAck(experiment_id=self.service.experiment_id, message_id=None,
                             iteration=None, accepted=False, error=err, t_unix_s=now), err

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.key[keys.EXPERIMENT_STATE_LEAF],
                        self.service.state().model_dump_json())
        except Exception:
            log.exception("state query failed")


def run(
    *,
    settings: ExperimentSettings,
    stop: threading.Event | None = None,
    on_event: EventCallback | None = None,
) -> ExperimentRecord:
    """Run the experiment service of ``settings`` until it finishes or ``stop`` is set.

    Raises:
        ServiceUnavailableError: Redis, the workers or the robot stayed unreachable (run again
            to resume).
    """
    from services.learner.experiment_adapters import CelerySolveClient
    from services.learner.experiment_store import ExperimentStore
    from services.learner.telemetry_recorder import TelemetryRecorder
    from shared.robot_client import RobotClient
    from shared.transport import open_session

    settings.check_safe()
    store = ExperimentStore.from_settings(
        settings.redis, require_durable=settings.require_durable_store)
    solver = CelerySolveClient(settings.optimizer)
    with open_session(settings.zenoh) as session, \
            RobotClient(session, settings.robot_id) as robot, \
            TelemetryRecorder(session, store, experiment_id=settings.experiment_id,
                              robot_id=settings.robot_id):
        service = ExperimentService(
            experiment_id=settings.experiment_id,
            store=store,
            solver=solver,
            robot=robot,
            config=settings.experiment_config(),
            on_event=on_event,
            known_infeasible=solver.known_infeasible() if settings.use_feasibility_map else (),
        )
        stop = stop or threading.Event()
        with ExperimentNode(session, service):
            record = service.run(stop=stop)
            if record.status == "finished":  # the last answer's ack on its way, a repeat of it
                stop.wait(settings.finished_linger_s)
            return record


class ExperimentClient(JsonInbox):
    """An operator's client of one experiment: watch its state, send preferences, get acks.

    Args:
        session: an open zenoh session (owned by the caller).
        experiment_id: the experiment.
        operator: send as this operator, on its own ``preference/<operator>`` key (the one a
            locked-down router lets the user ``operator-<operator>`` publish on); ``None`` =
            the bare preference key (open deployments).
    """

    def __init__(self, session: zenoh.Session, experiment_id: str, *,
                 operator: str | None = None) -> None:
        super().__init__(
            session,
            peer=f"experiment {experiment_id}",
            fix="check that the experiment service runs (gaitpref experiment run) and that both "
            "join the same zenoh router (--connect)",
        )
        self.experiment_id = experiment_id
        self.operator = operator
        self.key = {leaf: keys.experiment_key(experiment_id, leaf)
                    for leaf in keys.EXPERIMENT_LEAVES}
        if operator is not None:
            self.key[keys.EXPERIMENT_PREFERENCE_LEAF] = keys.preference_key(experiment_id,
                                                                            operator)
        self.states: list[ExperimentState] = []
        self.acks: list[PreferenceAck] = []
        self.errors: list[ExperimentError] = []
        self._state_listeners: list[Callable[[ExperimentState], None]] = []

    def start(self) -> ExperimentClient:
        s, k = self.session, self.key
        self._pub = reliable_publisher(s, k[keys.EXPERIMENT_PREFERENCE_LEAF], command=True)
        self._entities.append(self._pub)
        self._subscribe(k[keys.EXPERIMENT_STATE_LEAF], ExperimentState, self.states,
                        self._notify_state)
        self._subscribe(k[keys.EXPERIMENT_ACK_LEAF], PreferenceAck, self.acks)
        self._subscribe(k[keys.EXPERIMENT_ERRORS_LEAF], ExperimentError, self.errors)
        return self

    def on_state(self, fn: Callable[[ExperimentState], None]) -> None:
        """Call ``fn`` with every state message (from zenoh's receive thread)."""
        self._state_listeners.append(fn)

    def _notify_state(self, msg: ExperimentState) -> None:
        for fn in self._state_listeners:
            fn(msg)

    def query_state(self, *, timeout_s: float = 5.0) -> ExperimentState | None:
        """The service's current state (zenoh ``get`` on the state key), or None if no reply."""
        for reply in self.session.get(self.key[keys.EXPERIMENT_STATE_LEAF], timeout=timeout_s):
            if reply.ok is not None:
                try:
                    return ExperimentState.model_validate_json(reply.ok.payload.to_bytes())
                except ValueError:
                    continue
        return None

    def wait_state(self, predicate: Callable[[ExperimentState], bool], *,
                   timeout_s: float = 60.0) -> ExperimentState:
        """The first state message (received so far or later) that satisfies ``predicate``."""
        return self.wait_for(lambda: next((s for s in self.states if predicate(s)), None),
                             timeout_s)

    def send_raw(self, payload: bytes) -> None:
        """Publish raw bytes on the preference key (for protocol tests)."""
        self._pub.put(payload)

    def prefer(self, preference: Preference, *, timeout_s: float = 10.0) -> PreferenceAck:
        """Publish ``preference`` and wait for the service's acknowledgement.

        Raises:
            ServiceUnavailableError: no acknowledgement within ``timeout_s``.
        """
        update: dict[str, object] = {"sent_at_unix_s": time.time()}
        if self.operator is not None:
            update["operator"] = self.operator
        pref = preference.model_copy(update=update)
        with self._cond:
            n_before = len(self.acks)
        self._pub.put(pref.model_dump_json())
        mid = pref.message_id
        return self.wait_for(
            lambda: next((a for a in self.acks[n_before:] if a.message_id == mid), None),
            timeout_s,
        )
