"""The learner's side of the bridge protocol: send gaits and trial control, wait for summaries.

A thin, blocking client over a zenoh session; it records the ``trial/state`` and
``trial/summary`` messages of the trials it runs, and the last ``errors`` of its robot, so
callers (the learner, tests, the benchmark) can wait for them. It keeps a trial's states only
once it sent that trial's gait, and its summary only once it started it: a message for a trial
it did not start, or one that arrived early, is dropped (never stored, so memory stays bounded
whatever is published).

The link: the client watches the liveliness tokens of the bridge (``alive/bridge``) and of the
robot (``alive/robot``). :meth:`RobotClient.run_trial` with ``require_link=True`` (the
experiment service) raises :class:`LinkLostError` as soon as either token disappears while it
waits (a SIGKILLed bridge or robot, a lost router: zenoh undeclares the tokens of a closed
session at once), instead of waiting out the trial timeout; :meth:`RobotClient.query_trial`
asks the bridge what became of a trial (``trial/query``) and :meth:`RobotClient.adopt`
takes over a trial sent by an earlier learner process.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from shared import keys
from shared.errors import ServiceUnavailableError
from shared.schemas.bridge import (
    ErrorReport,
    GaitCommand,
    TrialControl,
    TrialQuery,
    TrialQueryReply,
    TrialState,
    TrialSummary,
)
from shared.transport import JsonInbox, describe_error, parse_json, reliable_publisher

if TYPE_CHECKING:
    import zenoh

T = TypeVar("T")

log = logging.getLogger("gaitpref.robot_client")

#: The robot's last error reports kept (older ones are dropped).
MAX_ERRORS_KEPT = 256
#: How long ``run_trial(require_link=True)`` waits for both tokens before it gives up [s] (a
#: fresh session learns the tokens present within milliseconds).
LINK_SETTLE_S = 3.0
#: How long a ``watchdog`` summary waits for the loss of a token that caused it [s]: the
#: bridge's abort and the token's removal travel on different paths.
WATCHDOG_SETTLE_S = 0.5

_TOKENS = {
    keys.ALIVE_BRIDGE_LEAF: "the bridge's liveliness token alive/bridge is gone (bridge or router "
                            "down, or this session lost its router)",
    keys.ALIVE_ROBOT_LEAF: "the robot's liveliness token alive/robot is gone (controller down, or "
                           "its link to the router lost)",
}


class LinkLostError(ServiceUnavailableError):
    """The bridge's or the robot's liveliness token disappeared while a trial ran (or was
    absent when it was to start).

    Attributes:
        trial_id: the trial given up.
        reason: which token is gone, and what that means.
        lost_at_unix_s: when the loss was seen [s since the epoch].
        sent: the gait was published before the loss (the bridge may know the trial).
    """

    def __init__(self, trial_id: str, reason: str, lost_at_unix_s: float, *,
                 sent: bool) -> None:
        super().__init__(
            f"trial {trial_id}: link lost: {reason}. Fix: check the bridge, the robot and the "
            "zenoh router; the trial is retried once both tokens are back")
        self.trial_id = trial_id
        self.reason = reason
        self.lost_at_unix_s = lost_at_unix_s
        self.sent = sent


_LOST = object()


class RobotClient(JsonInbox):
    """Learner-side client of one robot's bridge.

    Args:
        session: an open zenoh session (owned by the caller).
        robot_id: the robot to talk to.
    """

    def __init__(self, session: zenoh.Session, robot_id: str) -> None:
        super().__init__(
            session,
            peer=f"robot {robot_id}",
            fix="check that the bridge and the robot are running and share an endpoint",
        )
        self.robot_id = robot_id
        self.key = {leaf: keys.robot_key(robot_id, leaf) for leaf in keys.ROBOT_LEAVES}
        self.states: list[TrialState] = []
        self.summaries: list[TrialSummary] = []
        self.errors: list[ErrorReport] = []
        #: Trials this client sent a gait for, and those it started.
        self.sent: set[str] = set()
        self.started: set[str] = set()
        #: The tokens present now (``alive/bridge``, ``alive/robot`` leaves).
        self.alive: set[str] = set()
        #: Count of token losses so far, and when the last one was seen [s since the epoch].
        self.link_losses = 0
        self.link_lost_at_unix_s: float | None = None

    def start(self) -> RobotClient:
        s, k = self.session, self.key
        self._pub_gait = reliable_publisher(s, k[keys.GAIT_LEAF], command=True)
        self._pub_ctl = reliable_publisher(s, k[keys.CONTROL_LEAF], urgent=True)
        self._pub_estop = reliable_publisher(s, k[keys.ESTOP_LEAF], urgent=True)
        self._entities += [self._pub_gait, self._pub_ctl, self._pub_estop]
        self._subscribe(k[keys.TRIAL_STATE_LEAF], TrialState, self.states,
                        accept=lambda m: m.trial_id in self.sent)
        self._subscribe(k[keys.TRIAL_SUMMARY_LEAF], TrialSummary, self.summaries,
                        accept=lambda m: m.trial_id in self.started)
        self._subscribe(k[keys.ERRORS_LEAF], ErrorReport, self.errors, max_kept=MAX_ERRORS_KEPT)
        self._entities.append(s.liveliness().declare_subscriber(
            f"{keys.ROBOTS_PREFIX}/{self.robot_id}/alive/*", self._on_alive, history=True))
        return self

    # ---- the link --------------------------------------------------------------------------
    def _on_alive(self, sample: Any) -> None:
        import zenoh

        leaf = str(sample.key_expr).removeprefix(f"{keys.ROBOTS_PREFIX}/{self.robot_id}/")
        if leaf not in _TOKENS:
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(leaf)
            elif leaf in self.alive:
                self.alive.discard(leaf)
                self.link_losses += 1
                self.link_lost_at_unix_s = time.time()
                log.warning("robot %s: %s", self.robot_id, _TOKENS[leaf])
            self._cond.notify_all()

    def link_problem(self) -> str:
        """Why the link is down ("" while both tokens are present)."""
        with self._cond:
            return "; ".join(why for leaf, why in _TOKENS.items() if leaf not in self.alive)

    def wait_link(self, *, timeout_s: float) -> str:
        """Wait until both tokens are present; "" then, else why the link is still down."""
        try:
            self.wait_for(lambda: True if not self.link_problem() else None, timeout_s)
        except ServiceUnavailableError:
            return self.link_problem() or "the link came back and went again"
        return ""

    # ---- trials of an earlier process --------------------------------------------------------
    def query_trial(self, trial_id: str, *, timeout_s: float = 3.0) -> TrialQueryReply | None:
        """Ask the bridge what became of ``trial_id`` (``trial/query``); None without an answer
        (no bridge, or one that does not know the query)."""
        ask = TrialQuery(trial_id=trial_id)
        try:
            replies = self.session.get(self.key[keys.TRIAL_QUERY_LEAF],
                                       payload=ask.model_dump_json(), timeout=timeout_s)
            for reply in replies:
                if reply.ok is None:
                    log.warning("trial query %s: error reply %s", trial_id,
                                reply.err.payload.to_string() if reply.err else "")
                    continue
                got = parse_json(TrialQueryReply, reply.ok.payload.to_bytes())
                if got.trial_id == trial_id:
                    return got
        except Exception as exc:  # no answer is an answer too: the caller decides
            log.warning("trial query %s failed: %s", trial_id, describe_error(exc))
        return None

    def adopt(self, trial_id: str) -> None:
        """Take over ``trial_id`` (sent and started by an earlier process): from now on its
        states and its summary count."""
        with self._cond:
            self.sent.add(trial_id)
            self.started.add(trial_id)

    # ---- sending ---------------------------------------------------------------------------
    def send_gait(self, command: GaitCommand) -> None:
        """Publish a gait (stamped with the send time); from now on its trial's states count."""
        cmd = command.model_copy(update={"sent_at_unix_s": time.time()})
        with self._cond:
            self.sent.add(cmd.trial_id)
        self._pub_gait.put(cmd.model_dump_json())

    def control(
        self,
        command: Literal["start", "stop", "estop"],
        trial_id: str | None = None,
        reason: str = "",
    ) -> None:
        """Publish ``start``, ``stop`` or ``estop``; after ``start`` its trial's summary counts.

        Raises:
            InputError: ``start`` of a trial whose gait this client did not send.
        """
        msg = TrialControl(
            trial_id=trial_id, command=command, reason=reason, sent_at_unix_s=time.time()
        )
        if command == "start":
            with self._cond:
                if trial_id not in self.sent:
                    from shared.errors import InputError

                    raise InputError("trial_id", f"{trial_id!r} was not sent by this client",
                                     "send its gait first (send_gait or run_trial)")
                self.started.add(trial_id)
        self._pub_ctl.put(msg.model_dump_json())

    def estop(self, reason: str = "") -> None:
        """Publish an emergency stop on ``estop``, the key every operator may use (whatever
        trial runs; ``control`` is the learner's alone)."""
        msg = TrialControl(command="estop", reason=reason, sent_at_unix_s=time.time())
        self._pub_estop.put(msg.model_dump_json())

    def put_raw(self, leaf: str, payload: bytes) -> None:
        """Publish raw bytes on one of the robot's keys (for protocol tests)."""
        self.session.put(self.key[leaf], payload)

    # ---- waiting ---------------------------------------------------------------------------
    def wait_state(self, trial_id: str, state: str, timeout_s: float = 10.0) -> TrialState:
        return self.wait_for(
            lambda: next(
                (s for s in self.states if s.trial_id == trial_id and s.state == state), None
            ),
            timeout_s,
        )

    def wait_summary(self, trial_id: str, timeout_s: float = 60.0, *,
                     require_link: bool = False) -> TrialSummary:
        """The summary of ``trial_id`` once it arrives.

        Raises:
            ServiceUnavailableError: none within ``timeout_s``.
            LinkLostError: with ``require_link``, a token disappeared meanwhile (or a
                ``watchdog`` summary came with the loss of a token).
        """
        return self._summary(trial_id, timeout_s, self.link_losses if require_link else None)

    def _summary(self, trial_id: str, timeout_s: float, losses: int | None) -> TrialSummary:
        summary: TrialSummary = self._wait_linked(
            lambda: next((s for s in self.summaries if s.trial_id == trial_id), None),
            timeout_s, trial_id, losses, sent=True)
        if losses is not None and summary.outcome == "watchdog":
            # aborted by the bridge: because the robot's link went? (its token may trail)
            def lost() -> bool:
                return self.link_losses != losses or bool(self.link_problem())

            with self._cond:
                self._cond.wait_for(lost, WATCHDOG_SETTLE_S)
            if lost() or "liveliness" in summary.reason:
                raise LinkLostError(
                    trial_id, f"{self.link_problem() or 'a liveliness token was lost'} (the "
                    f"bridge aborted the trial: {summary.reason})",
                    self.link_lost_at_unix_s or time.time(), sent=True)
        return summary

    def _wait_linked(self, predicate: Any, timeout_s: float, trial_id: str,
                     losses: int | None, *, sent: bool) -> Any:
        """:meth:`wait_for` ``predicate``; with ``losses`` (the loss count at the start),
        raise :class:`LinkLostError` once a token is lost."""
        if losses is None:
            return self.wait_for(predicate, timeout_s)

        def watched() -> object | None:
            got = predicate()
            if got is not None:
                return got
            return _LOST if self.link_losses != losses or self.link_problem() else None

        got = self.wait_for(watched, timeout_s)
        if got is _LOST:
            raise LinkLostError(trial_id, self.link_problem() or "a liveliness token was lost "
                                "(it is back already)", self.link_lost_at_unix_s or time.time(),
                                sent=sent)
        return got

    def run_trial(
        self, command: GaitCommand, *, timeout_s: float = 120.0, require_link: bool = False
    ) -> TrialSummary | TrialState:
        """Send the gait, start it once accepted and wait for its summary.

        Args:
            require_link: start only while the bridge's and the robot's tokens are present
                (waiting up to :data:`LINK_SETTLE_S` for them) and give up as soon as one is
                lost (the experiment service); without it, only the answers are waited for.

        Returns:
            The summary, or the ``refused`` :class:`TrialState` if the bridge refused the gait.

        Raises:
            ServiceUnavailableError: no answer in time.
            LinkLostError: with ``require_link``, the link was down or went down.
        """
        tid = command.trial_id
        losses: int | None = None
        if require_link:
            problem = self.wait_link(timeout_s=LINK_SETTLE_S)
            if problem:
                raise LinkLostError(tid, problem, time.time(), sent=False)
            losses = self.link_losses
        self.send_gait(command)
        ends = ("accepted", "refused")
        verdict = self._wait_linked(
            lambda: next((s for s in self.states if s.trial_id == tid and s.state in ends), None),
            10.0, tid, losses, sent=True,
        )
        if verdict.state == "refused":
            return verdict
        self.control("start", tid)
        return self._summary(tid, timeout_s, losses)
