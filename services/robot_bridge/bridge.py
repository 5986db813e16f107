"""The robot bridge: relays the learner's gaits and trial control to the robot-side controller,
tracks each trial, computes its summary from the telemetry and enforces the safety rules.

Safety:

* a gait for a model id other than the robot's is refused (``trial/state`` ``refused`` with the
  reason, and an ``errors`` report); the robot's model id comes from the settings or from the
  robot itself (``robot/info``, ``robot/status``);
* ``estop`` on ``control`` or on ``estop`` (the key operators may publish on; any other command
  there is refused) is relayed at once (real-time priority, express) whatever the state;
* a watchdog aborts a running trial (emergency stop to the robot, summary with outcome
  ``watchdog``) when telemetry stops for longer than ``watchdog_timeout_s`` (0.5 s, wall clock),
  when lost frames leave more than ``watchdog_timeout_s`` of the robot's own time uncovered (the
  telemetry ``t_s`` on either side of the gap), when the first frame does not come within
  ``start_timeout_s`` or when the robot's liveliness token disappears. The robot's clock is
  judged by what it reports (``robot/info`` ``clock``): a real robot (``"wall"``, also while
  unknown) keeps the wall-clock silence limit; a simulator (``"sim"``) starved of CPU stands
  still in its own time, so a wall-clock silence alone aborts it only after
  ``stalled_sim_timeout_s`` (a hung simulator), and a shorter one is judged by the time stamps of
  the telemetry that follows it;
* while a started trial is accepted or running, the bridge sends the controller a
  ``robot/heartbeat`` every ``heartbeat_period_s``; the controller stops the trial itself when
  the heartbeats or the bridge's liveliness token ``alive/bridge`` disappear
  (:mod:`services.robot_bridge.supervision`), so a dead or hung bridge never leaves the robot
  walking unsupervised;
* a gait sent while another trial runs is refused with ``running_trial_id`` naming that trial
  (a restarted learner tells its own earlier trial from a real refusal);
* ``trial/query`` (a queryable the router lets only the learner ask) answers what became of a
  trial id: ``running`` (accepted, and whether started), ``finished`` with its summary (the
  last :data:`MAX_SUMMARIES_KEPT` summaries are kept, oldest dropped first) or ``unknown``, so
  a restarted learner adopts its trial instead of walking it twice;
* a malformed message on any key is rejected with a logged reason and an ``errors`` report; no
  handler lets an exception escape. A malformed ``control`` message that asks for ``estop`` is
  still relayed as an emergency stop (fail safe).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from services.robot_bridge.settings import BridgeSettings
from services.robot_bridge.summary import TelemetryLog, TrialMetrics, summarize
from shared import keys
from shared.cli import exit_service
from shared.errors import InputError
from shared.robot_model import AmberParams, build_pinocchio_model
from shared.schemas.bridge import (
    BridgeHeartbeat,
    GaitCommand,
    RobotClock,
    RobotInfo,
    RobotStatus,
    TrialControl,
    TrialOutcome,
    TrialQuery,
    TrialQueryReply,
    TrialState,
    TrialStateName,
    TrialSummary,
    asks_for_estop,
    clip_reason,
    decode_telemetry,
)
from shared.transport import (
    Rejections,
    describe_error,
    parse_json,
    reliable_publisher,
    sample_payload,
    serve,
    undeclare_all,
)

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("gaitpref.bridge")

#: Summaries kept for ``trial/query`` (the oldest dropped first): far more than the trials a
#: restarted learner may ask about (its last one), bounded whatever runs.
MAX_SUMMARIES_KEPT = 256

_END_STATES: dict[str, TrialOutcome] = {
    "completed": "completed",
    "fell": "fell",
    "stopped": "stopped",
    "estopped": "estopped",
}


@dataclass
class Trial:
    """A trial the bridge knows about."""

    command: GaitCommand
    state: TrialStateName = "accepted"
    #: The robot confirmed it loaded the gait (``robot/status`` ``loaded``).
    loaded: bool = False
    started_at: float | None = None
    last_frame_at: float | None = None
    log: TelemetryLog = field(init=False)
    summary: TrialSummary | None = None
    #: The controller's end status ``(outcome, reason, frames_sent, when)``, kept until the
    #: last telemetry frames (which may travel behind it) have arrived.
    ending: tuple[TrialOutcome, str, int, float] | None = None

    def __post_init__(self) -> None:
        self.log = TelemetryLog(trial_id=self.command.trial_id, keep_frames=False)


class Bridge:
    """The bridge on a zenoh session.

    Args:
        session: an open zenoh session (owned by the caller).
        settings: robot id, endpoints, watchdog.
        params: the robot model parameters used to compute summaries.
        clock: monotonic clock [s] (injectable for tests).
    """

    def __init__(
        self,
        session: zenoh.Session,
        settings: BridgeSettings,
        *,
        params: AmberParams | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.session = session
        self.settings = settings
        self.params = params or AmberParams()
        self.model = build_pinocchio_model(self.params)
        self.clock = clock
        self.robot_id = settings.robot_id
        self.key = {leaf: keys.robot_key(self.robot_id, leaf) for leaf in keys.ROBOT_LEAVES}
        self.robot_model_id: str | None = settings.robot_model_id
        #: The robot's clock (``RobotInfo.clock``): "wall" (a real robot) until it says otherwise.
        self.robot_clock: RobotClock = "wall"
        self.robot_alive = False
        self.trial: Trial | None = None
        #: The last :data:`MAX_SUMMARIES_KEPT` summaries by trial id, oldest first.
        self.summaries: OrderedDict[str, TrialSummary] = OrderedDict()
        self.rejections = Rejections(robot_id=self.robot_id, source="bridge", log=log)
        self._lock = threading.RLock()
        self._closed = threading.Event()
        self._entities: list[Any] = []
        self._watchdog: threading.Thread | None = None
        self._heartbeat: threading.Thread | None = None
        self.heartbeats_sent = 0

    # ---- lifecycle -------------------------------------------------------------------------
    def start(self) -> Bridge:
        s, k = self.session, self.key
        self._pub_robot_gait = reliable_publisher(s, k[keys.ROBOT_GAIT_LEAF], command=True)
        self._pub_robot_ctl = reliable_publisher(s, k[keys.ROBOT_CONTROL_LEAF], urgent=True)
        self._pub_heartbeat = reliable_publisher(s, k[keys.ROBOT_HEARTBEAT_LEAF], urgent=True)
        self._pub_state = reliable_publisher(s, k[keys.TRIAL_STATE_LEAF])
        self._pub_summary = reliable_publisher(s, k[keys.TRIAL_SUMMARY_LEAF])
        self._pub_err = reliable_publisher(s, k[keys.ERRORS_LEAF])
        self.rejections.publisher = self._pub_err
        self._entities += [
            self._pub_robot_gait, self._pub_robot_ctl, self._pub_heartbeat, self._pub_state,
            self._pub_summary, self._pub_err,
        ]
        handlers = {
            keys.GAIT_LEAF: self._on_gait,
            keys.CONTROL_LEAF: self._on_control,
            keys.ESTOP_LEAF: self._on_estop,
            keys.ROBOT_TELEMETRY_LEAF: self._on_telemetry,
            keys.ROBOT_STATUS_LEAF: self._on_status,
        }
        for leaf, fn in handlers.items():
            self._entities.append(s.declare_subscriber(k[leaf], self.rejections.guard(fn)))
        self._entities.append(
            s.liveliness().declare_subscriber(
                k[keys.ALIVE_ROBOT_LEAF], self.rejections.guard(self._on_alive),
                history=True,
            )
        )
        self._entities.append(s.declare_queryable(k[keys.TRIAL_QUERY_LEAF], self._on_trial_query))
        self._entities.append(s.liveliness().declare_token(k[keys.ALIVE_BRIDGE_LEAF]))
        self._watchdog = threading.Thread(target=self._watch, name="bridge-watchdog", daemon=True)
        self._watchdog.start()
        self._heartbeat = threading.Thread(
            target=self._beat, name="bridge-heartbeat", daemon=True
        )
        self._heartbeat.start()
        threading.Thread(target=self.query_robot_info, name="bridge-info", daemon=True).start()
        log.info("bridge for robot %s up", self.robot_id)
        return self

    def close(self) -> None:
        self._closed.set()
        for thread in (self._watchdog, self._heartbeat):
            if thread is not None:
                thread.join(timeout=2.0)
        undeclare_all(self._entities)

    def __enter__(self) -> Bridge:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def query_robot_info(self) -> RobotInfo | None:
        """Ask the robot for its :class:`RobotInfo` (``robot/info``); remember its model id
        (unless the settings fix it) and its clock."""
        try:
            replies = self.session.get(
                self.key[keys.ROBOT_INFO_LEAF], timeout=self.settings.info_timeout_s
            )
            for reply in replies:
                if reply.ok is None:
                    continue
                info = parse_json(RobotInfo, reply.ok.payload.to_bytes())
                with self._lock:
                    if self.settings.robot_model_id is None:
                        self.robot_model_id = info.model_id
                    self.robot_clock = info.clock
                timeout_s = info.supervision_timeout_s
                if timeout_s is not None and self.settings.heartbeat_period_s > timeout_s / 3:
                    log.warning(
                        "heartbeat_period_s %.3g s is over a third of the robot's supervision "
                        "timeout %.3g s: one late heartbeat may stop its trials",
                        self.settings.heartbeat_period_s, timeout_s,
                    )
                return info
        except Exception as exc:  # the info query is best effort: status messages also work
            if not self._closed.is_set():
                log.warning("robot/info query failed: %s", describe_error(exc))
        return None

    # ---- helpers ---------------------------------------------------------------------------
    @property
    def finished(self) -> list[TrialSummary]:
        """The summaries kept, oldest first."""
        with self._lock:
            return list(self.summaries.values())

    @property
    def rejected(self) -> int:
        """Messages the bridge rejected so far."""
        return self.rejections.count

    def _state(self, trial_id: str, state: TrialStateName, reason: str = "",
               running_trial_id: str | None = None) -> None:
        msg = TrialState(robot_id=self.robot_id, trial_id=trial_id, state=state, reason=reason,
                         running_trial_id=running_trial_id)
        self._pub_state.put(msg.model_dump_json())

    def trial_status(self, trial_id: str) -> TrialQueryReply:
        """What this bridge knows of ``trial_id`` (the ``trial/query`` answer)."""
        with self._lock:
            summary = self.summaries.get(trial_id)
            trial = self.trial
            if summary is not None:
                state: TrialStateName = "aborted" if summary.outcome == "watchdog" else "finished"
                return TrialQueryReply(robot_id=self.robot_id, trial_id=trial_id,
                                       status="finished", state=state, summary=summary)
            if trial is not None and trial.command.trial_id == trial_id and trial.summary is None:
                return TrialQueryReply(robot_id=self.robot_id, trial_id=trial_id,
                                       status="running", state=trial.state,
                                       started=trial.started_at is not None)
        return TrialQueryReply(robot_id=self.robot_id, trial_id=trial_id, status="unknown")

    def _on_trial_query(self, query: zenoh.Query) -> None:
        """``trial/query``: reply with :meth:`trial_status` of the queried trial id (a malformed
        query gets an error reply naming the fix, and an ``errors`` report)."""
        key = self.key[keys.TRIAL_QUERY_LEAF]
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            try:
                ask = parse_json(TrialQuery, raw)
            except ValueError as exc:
                reason = clip_reason(f"malformed trial query: {describe_error(exc)} (send a "
                                     "gaitpref.trial_query with the trial_id as the payload)")
                self.rejections.reject(key, reason, raw)
                query.reply_err(reason)
                return
            query.reply(key, self.trial_status(ask.trial_id).model_dump_json())
        except Exception:  # a handler never lets an exception escape
            log.exception("trial query failed")

    # ---- learner side ----------------------------------------------------------------------
    def _on_gait(self, sample: zenoh.Sample) -> None:
        parsed = self.rejections.parse(GaitCommand, sample)
        if parsed is None:
            return
        cmd, payload = parsed
        key = str(sample.key_expr)
        with self._lock:
            refusal = self._refusal(cmd)
            if refusal:
                self.rejections.reject(key, refusal, payload, cmd.trial_id)
                running = self.trial
                busy = (running.command.trial_id
                        if running is not None and running.state == "running" else None)
                self._state(cmd.trial_id, "refused", refusal, running_trial_id=busy)
                return
            self.trial = Trial(command=cmd)
            self.trial.log.metrics = TrialMetrics(cmd, self.params, self.model)
        # "accepted" is published when the robot confirms it loaded the gait
        self._pub_robot_gait.put(payload)

    def _refusal(self, cmd: GaitCommand) -> str:
        if self.robot_model_id is None:
            return (
                "the robot's model id is unknown (no robot/info reply or status yet): start the "
                "robot, or set robot_model_id in the bridge settings"
            )
        if cmd.model_id != self.robot_model_id:
            return (
                f"gait model id {cmd.model_id!r} differs from the robot's {self.robot_model_id!r}:"
                " solve the gait for this robot's model"
            )
        if self.trial is not None and self.trial.state == "running":
            return f"trial {self.trial.command.trial_id!r} is running: stop it first"
        return ""

    def _on_control(self, sample: zenoh.Sample) -> None:
        parsed = self.rejections.parse(TrialControl, sample, on_malformed=self._malformed_estop)
        if parsed is None:
            return
        ctl, payload = parsed
        key = str(sample.key_expr)
        if ctl.command == "estop":
            self._pub_robot_ctl.put(payload)  # first, before any bookkeeping
            log.warning("emergency stop: %s", ctl.reason or "(no reason given)")
            return
        with self._lock:
            trial = self.trial
            known = trial is not None and ctl.trial_id in (None, trial.command.trial_id)
            if trial is None or not known:
                self.rejections.reject(
                    key, f"unknown trial {ctl.trial_id!r}: send its gait first", payload,
                    ctl.trial_id,
                )
                return
            if ctl.command == "start":
                if trial.state != "accepted" or not trial.loaded or trial.started_at is not None:
                    self.rejections.reject(
                        key, f"trial {trial.command.trial_id!r} is not startable (state "
                        f"{trial.state}, loaded {trial.loaded})", payload, ctl.trial_id,
                    )
                    return
                trial.started_at = self.clock()
        self._pub_robot_ctl.put(payload)

    def _malformed_estop(self, payload: bytes, problem: str) -> None:
        """Fail safe: a malformed ``control`` or ``estop`` that asks for an estop still stops."""
        if asks_for_estop(payload):
            reason = clip_reason(f"malformed estop relayed: {problem}")
            self._pub_robot_ctl.put(TrialControl(command="estop", reason=reason).model_dump_json())
            log.warning("emergency stop (malformed request): %s", reason)

    def _on_estop(self, sample: zenoh.Sample) -> None:
        """``estop``: the emergency stop of the learner or an operator (the router's ACL lets
        operators publish here, never on ``control``); any other command is refused."""
        payload = sample_payload(sample)
        try:
            ctl = parse_json(TrialControl, payload)
        except ValueError:
            ctl = None  # malformed: _on_control relays it if it asks for an estop, and reports
        if ctl is not None and ctl.command != "estop":
            self.rejections.reject(
                str(sample.key_expr), f"command {ctl.command!r} on estop: only estop is accepted "
                "here (start and stop go on control)", payload, ctl.trial_id,
            )
            return
        self._on_control(sample)

    # ---- robot side ------------------------------------------------------------------------
    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        payload = sample_payload(sample)
        try:
            batch = decode_telemetry(payload)
        except InputError as exc:
            self.rejections.reject(str(sample.key_expr), str(exc), payload)
            return
        with self._lock:
            trial = self.trial
            if trial is None or trial.command.trial_id != batch.trial_id:
                return  # telemetry of a trial this bridge did not start: listeners only
            if trial.state in ("finished", "aborted"):
                return
            uncovered_s = trial.log.uncovered_s(batch)
            trial.log.add(batch)
            trial.last_frame_at = self.clock()
            if trial.ending is not None:
                if trial.log.next_seq >= trial.ending[2]:
                    self._finish(trial, trial.ending[0], trial.ending[1])
            elif uncovered_s > self.settings.watchdog_timeout_s:
                self._abort(
                    trial,
                    f"telemetry lost for {uncovered_s:.3f} s of the robot's time "
                    f"(> {self.settings.watchdog_timeout_s} s)",
                )

    def _on_status(self, sample: zenoh.Sample) -> None:
        parsed = self.rejections.parse(RobotStatus, sample)
        if parsed is None:
            return
        status = parsed[0]
        with self._lock:
            if self.settings.robot_model_id is None:
                self.robot_model_id = status.model_id
            trial = self.trial
            if trial is None or status.trial_id != trial.command.trial_id:
                return
            if status.state == "loaded" and not trial.loaded:
                trial.loaded = True
                self._state(trial.command.trial_id, "accepted")
            elif status.state == "running" and trial.state == "accepted":
                trial.state = "running"
                if trial.started_at is None:
                    trial.started_at = self.clock()
                self._state(trial.command.trial_id, "running")
            elif status.state in _END_STATES and trial.state in ("accepted", "running"):
                outcome = _END_STATES[status.state]
                trial.ending = (outcome, status.reason, status.frames_sent, self.clock())
                if trial.log.next_seq >= status.frames_sent:
                    self._finish(trial, outcome, status.reason)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        import zenoh

        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self.robot_alive = alive
            if not alive:
                self.robot_clock = "wall"  # until the next controller says otherwise
            trial = self.trial
            if not alive and trial is not None and trial.state == "running":
                self._abort(trial, "robot liveliness token lost (controller gone)")
        if alive:  # a (new) controller: learn its model id and its clock
            threading.Thread(target=self.query_robot_info, daemon=True).start()

    # ---- trial end -------------------------------------------------------------------------
    def _finish(self, trial: Trial, outcome: TrialOutcome, reason: str) -> None:
        """Compute, store and publish the summary (called with the lock held)."""
        trial.state = "aborted" if outcome == "watchdog" else "finished"
        summary = summarize(
            trial.log, trial.command, robot_id=self.robot_id, outcome=outcome, reason=reason,
            params=self.params, model=self.model,
        )
        trial.summary = summary
        self._keep_summary(summary)
        self._pub_summary.put(summary.model_dump_json())
        self._state(trial.command.trial_id, trial.state, reason)

    def _keep_summary(self, summary: TrialSummary) -> None:
        """Keep ``summary`` for ``trial/query``, dropping the oldest beyond
        :data:`MAX_SUMMARIES_KEPT`."""
        with self._lock:
            self.summaries[summary.trial_id] = summary
            self.summaries.move_to_end(summary.trial_id)
            while len(self.summaries) > MAX_SUMMARIES_KEPT:
                self.summaries.popitem(last=False)

    def _abort(self, trial: Trial, reason: str) -> None:
        ctl = TrialControl(trial_id=trial.command.trial_id, command="estop", reason=reason)
        self._pub_robot_ctl.put(ctl.model_dump_json())
        log.error("trial %s aborted: %s", trial.command.trial_id, reason)
        self._finish(trial, "watchdog", reason)

    def _beat(self) -> None:
        """Send ``robot/heartbeat`` for the supervised trial every ``heartbeat_period_s``: from
        the relayed ``start`` while the trial is accepted or running."""
        period = self.settings.heartbeat_period_s
        seq = 0
        beating: str | None = None
        while not self._closed.wait(period):
            with self._lock:
                trial = self.trial
                supervised = (
                    trial is not None and trial.started_at is not None
                    and trial.state in ("accepted", "running")
                )
                tid = trial.command.trial_id if supervised and trial is not None else None
            if tid is None:
                beating = None
                continue
            if tid != beating:
                beating, seq = tid, 0
            beat = BridgeHeartbeat(
                robot_id=self.robot_id, trial_id=tid, seq=seq, period_s=period,
                sent_at_unix_s=time.time(),
            )
            self._pub_heartbeat.put(beat.model_dump_json())
            self.heartbeats_sent += 1
            seq += 1

    def _silence_limit_s(self) -> tuple[float, str]:
        """The longest wall-clock telemetry silence of a running trial [s] and what exceeding it
        means, by the robot's clock (called with the lock held)."""
        wall_s = self.settings.watchdog_timeout_s
        if self.robot_clock == "wall":
            return wall_s, ""
        return (
            max(wall_s, self.settings.stalled_sim_timeout_s),
            ": the simulated robot is hung (a shorter silence is a simulator starved of CPU, "
            "judged by its time stamps when it resumes)",
        )

    def _watch(self) -> None:
        period = self.settings.watchdog_period_s
        while not self._closed.wait(period):
            with self._lock:
                trial = self.trial
                if trial is None or trial.started_at is None:
                    continue
                if trial.state not in ("accepted", "running"):
                    continue
                now = self.clock()
                if trial.ending is not None:
                    outcome, reason, frames_sent, when = trial.ending
                    if now - when > self.settings.end_grace_s:
                        trial.log.frames_lost += max(0, frames_sent - trial.log.next_seq)
                        self._finish(trial, outcome, reason)
                    continue
                if trial.last_frame_at is None:
                    if now - trial.started_at > self.settings.start_timeout_s:
                        self._abort(
                            trial, f"no telemetry within {self.settings.start_timeout_s} s of start"
                        )
                else:
                    limit_s, meaning = self._silence_limit_s()
                    if now - trial.last_frame_at > limit_s:
                        self._abort(
                            trial,
                            f"telemetry stopped for {now - trial.last_frame_at:.3f} s "
                            f"(> {limit_s} s){meaning}",
                        )


def run(*, settings: BridgeSettings, stop: threading.Event | None = None) -> None:
    """Open a session and run the bridge until ``stop`` is set (or SIGTERM / Ctrl-C)."""
    serve(settings.zenoh, lambda session: Bridge(session, settings), stop=stop)


def main() -> None:
    """``python -m services.robot_bridge.bridge``: the bridge from its environment settings, inside
    the one error boundary (:func:`shared.cli.exit_service`)."""
    exit_service(BridgeSettings, run)


if __name__ == "__main__":
    main()
