"""The learner's side of the bridge protocol: send gaits and trial control, wait for summaries.

A thin, blocking client over a zenoh session; it records the ``trial/state`` and
``trial/summary`` messages of the trials it runs, and the last ``errors`` of its robot, so
callers (the learner, tests, the benchmark) can wait for them. It keeps a trial's states only
once it sent that trial's gait, and its summary only once it started it: a message for a trial
it did not start, or one that arrived early, is dropped (never stored, so memory stays bounded
whatever is published).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Literal, TypeVar

from shared import keys
from shared.schemas.bridge import (
    ErrorReport,
    GaitCommand,
    TrialControl,
    TrialState,
    TrialSummary,
)
from shared.transport import JsonInbox, reliable_publisher

if TYPE_CHECKING:
    import zenoh

T = TypeVar("T")

#: The robot's last error reports kept (older ones are dropped).
MAX_ERRORS_KEPT = 256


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
        return self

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

    def wait_summary(self, trial_id: str, timeout_s: float = 60.0) -> TrialSummary:
        return self.wait_for(
            lambda: next((s for s in self.summaries if s.trial_id == trial_id), None), timeout_s
        )

    def run_trial(
        self, command: GaitCommand, *, timeout_s: float = 120.0
    ) -> TrialSummary | TrialState:
        """Send the gait, start it once accepted and wait for its summary.

        Returns:
            The summary, or the ``refused`` :class:`TrialState` if the bridge refused the gait.
        """
        tid = command.trial_id
        self.send_gait(command)
        ends = ("accepted", "refused")
        verdict = self.wait_for(
            lambda: next((s for s in self.states if s.trial_id == tid and s.state in ends), None),
            10.0,
        )
        if verdict.state == "refused":
            return verdict
        self.control("start", tid)
        return self.wait_summary(tid, timeout_s)
