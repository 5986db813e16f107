"""The experiment service core: learner -> solves -> trials -> operator preference -> learner.

One :class:`ExperimentService` runs one experiment (paper: Tucker et al., ICRA 2021, Sec. V,
Algorithm 1 on hardware). Each iteration:

1. **propose**: ``learner.ask()`` gives the batch; its gaits get the slots ``A``, ``B``, ...;
2. **solve**: the whole batch goes to the solve client at once (the optimizer workers solve the
   gaits in parallel); gaits pre-solved while the previous iteration was judged are taken from
   their pre-solve instead (see 4);
3. **run**: each gait goes to the robot as soon as it is solved, whichever slot that is, while
   the others are still solving (the slots keep their labels; the state message names the slot
   on the robot and the ones still solving); the bridge's
   :class:`~shared.schemas.bridge.TrialSummary` is recorded. Only *certified* gaits are sent
   (``GaitResult.certificate.certified``: drift, Poincare, toe height, friction and timing
   margins, 1 kHz replays); an uncertified one counts as failed to solve, unless the operator
   set ``ExperimentConfig.allow_uncertified_gaits`` (signed ``uncertified_override_by``): then
   it is sent, logged as a warning and recorded with its failures and the override's name;
4. **judge**: the service publishes an :class:`~shared.schemas.experiment.ExperimentState` with
   phase ``awaiting_preference`` and waits for a
   :class:`~shared.schemas.experiment.Preference` from any client. With ``presolve_next`` (the
   default) the next batch of every possible answer (each single winner and "no preference";
   the automatic answer when fewer than two gaits walk) is pre-solved as speculative,
   low-priority solves from the batch's first finished solve (assuming the others solve and
   every gait walks; planned again when one does not), submitted likeliest answer first
   (:func:`answer_probabilities` from the learner's posterior at the batch, ordered by
   :func:`presolve_order`). Once the answer is known the pre-solves of its next batch are kept
   and the others cancelled at once;
5. **tell**: the validated preference is told to the learner, and each gait that did not walk by
   what its outcome says (:func:`outcomes_of`): one that fell loses to every walking gait, a
   genuine solve failure joins the learner's known-infeasible set without a comparison, a solve
   out of time or a gait never run is no evidence either way; if fewer than two gaits walked
   there is nothing to compare and the iteration is told at once.

The record (:class:`~shared.schemas.experiment.ExperimentRecord`, learner state included) is
written to the store after every change, so a restarted service continues exactly where the
last one stopped: the same pending batch, the trials not yet run, the prompt not yet answered.

Trials are idempotent across restarts and watched by liveness, not timeouts:

* a trial id is stored before its gait is sent. A service that finds one with no outcome (left
  by a killed service, or unanswered) asks the bridge (``trial/query``) before anything else:
  a finished trial's summary is adopted, a started one is adopted and its summary awaited, one
  never started or unknown to the bridge is recorded as an aborted attempt and the gait is
  sent again. So a gait never walks twice, and a restart never refuses its own gait;
* a refusal because a trial is running (``TrialState.running_trial_id``) is never stored as
  the gait's outcome: the service's own earlier attempt is adopted, another one waited out;
* the robot client watches the bridge's and the robot's liveliness tokens: a token lost while a
  trial runs marks the attempt aborted with the reason at once (an
  :class:`~shared.schemas.experiment.AbortedAttempt`, not a data point), and the gait is run
  again, under a new trial id, once both tokens are back. ``trial_timeout_s`` (a few times the
  longest trial) only bounds a hung bridge or robot.
A preference is told on a copy of the learner and adopted only once the record holding it is
stored: a failed write loses nothing and changes nothing.

The service has no I/O of its own: the store, the solve client, the robot, the publisher of its
state and the clock are injected (see :mod:`services.learner.experiment_adapters` and
:mod:`services.learner.experiment_node` for the Redis, Celery and zenoh edges).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import queue
import secrets
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from itertools import combinations
from typing import Any, Literal, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError
from scipy.special import ndtr

from services.learner.experiment_store import ExperimentStore, StaleRecordError
from services.learner.linecospar import LineCoSparNLP
from services.learner.replay import (
    AskOp,
    LabelOp,
    LearnerOp,
    SuggestOp,
    TellOp,
    replay_ops,
    replay_until_mismatch,
)
from shared import keys
from shared.action_space import ActionSpace
from shared.errors import BatchTimeoutError, InputError, ServiceUnavailableError
from shared.robot_client import LinkLostError
from shared.schemas.bridge import (
    GaitCommand,
    TrialQueryReply,
    TrialState,
    TrialSummary,
    clip_reason,
    payload_excerpt,
)
from shared.schemas.experiment import (
    AbortedAttempt,
    AbortKind,
    ArchivedIteration,
    ExperimentConfig,
    ExperimentError,
    ExperimentPhase,
    ExperimentRecord,
    ExperimentState,
    FeedbackEntry,
    IterationRecord,
    Label,
    LearnerOpRecord,
    Preference,
    PreferenceAck,
    SlotState,
    Suggestion,
    ToldFeedback,
    TrialRecord,
    Undo,
    UndoEntry,
    slot_index,
    slot_label,
)
from shared.schemas.gait import (
    TIMED_OUT_ERROR_PREFIX,
    UNCERTIFIED_STATUS,
    GaitResult,
    solve_timed_out,
)

log = logging.getLogger("gaitpref.experiment")

FloatArray = npt.NDArray[np.float64]


# ---- injected pieces --------------------------------------------------------------------------


@dataclass(frozen=True)
class SolvedGait:
    """One finished solve of a submitted batch.

    Attributes:
        index: position in the submitted list of actions.
        result: the solver's result (``success`` may be False), or None if the task failed.
        gait_id: the gait cache id of a successful solve.
        error: why there is no result (e.g. the hard time limit).
    """

    index: int
    result: GaitResult | None
    gait_id: str | None = None
    error: str | None = None

    @property
    def success(self) -> bool:
        return self.result is not None and self.result.success


class SolveBatch(Protocol):
    """A submitted batch of solves, used from one thread at a time (the service waits for it
    and cancels it in the same thread, see :func:`drain`)."""

    def as_completed(self, *, timeout_s: float) -> Iterator[SolvedGait]:
        """Yield each solve as it finishes; raise :class:`BatchTimeoutError` past the timeout
        (called again, it goes on with the solves not yielded yet)."""
        ...

    def cancel(self) -> None:
        """Revoke the solves not started yet (and stop a speculative batch's running ones)."""
        ...

    def promote(self) -> None:
        """A speculative batch becomes a real one (its answer was given): its queued solves go
        ahead of every speculative one."""
        ...


class SolveClient(Protocol):
    """Submits batches of actions to the optimizer (e.g. the Celery workers)."""

    def submit(
        self, actions: Sequence[Sequence[float]], *, speculative: bool = False
    ) -> SolveBatch:
        """Submit the solves of ``actions`` (cached gaits come back at once).

        Args:
            actions: ``(n, dim)`` actions.
            speculative: a pre-solve of a batch no one waits for yet: served only when no
                real solve waits (low priority), and :meth:`SolveBatch.cancel` also stops it
                while it runs.
        """
        ...


class TrialRunner(Protocol):
    """Runs one gait on the robot (e.g. :class:`shared.robot_client.RobotClient`)."""

    def run_trial(
        self, command: GaitCommand, *, timeout_s: float = 120.0, require_link: bool = False
    ) -> TrialSummary | TrialState:
        """Run the gait; the summary, or the ``refused`` state if the bridge refused it.

        Raises ``ServiceUnavailableError`` if the bridge does not answer in time, and its
        subclass ``LinkLostError`` (with ``require_link``) once the bridge's or the robot's
        liveliness token is lost."""
        ...

    def wait_link(self, *, timeout_s: float) -> str:
        """Wait for the bridge's and the robot's tokens; "" once present, else why not."""
        ...

    def query_trial(self, trial_id: str, *, timeout_s: float = 3.0) -> TrialQueryReply | None:
        """What the bridge knows of ``trial_id``; None without an answer."""
        ...

    def adopt(self, trial_id: str) -> None:
        """Take over a trial an earlier process sent (its states and summary count)."""
        ...

    def wait_summary(self, trial_id: str, timeout_s: float = 60.0, *,
                     require_link: bool = False) -> TrialSummary:
        """The summary of an adopted trial (``ServiceUnavailableError`` / ``LinkLostError``
        as :meth:`run_trial`)."""
        ...


StateCallback = Callable[[ExperimentState], None]
EventCallback = Callable[[str, ExperimentRecord], None]


#: How often a waiting thread checks whether its batch is to be cancelled [s].
CANCEL_CHECK_S = 0.1
#: One cancel or promote at a time per process (each is a broker round trip).
_cancel_lock = threading.Lock()


def drain(batch: SolveBatch, *, timeout_s: float, cancel: threading.Event,
          promote: threading.Event | None = None,
          clock: Callable[[], float] = time.monotonic) -> Iterator[SolvedGait]:
    """Yield the solves of ``batch`` as they finish; once ``cancel`` is set, cancel the batch
    and stop; once ``promote`` is set, promote it (a pre-solve whose answer was given). Both in
    this thread: a batch's result subscription must not be closed under the thread reading it.

    Raises:
        BatchTimeoutError: not every solve finished within ``timeout_s`` seconds.
    """
    deadline = clock() + timeout_s
    promoted = False
    while not cancel.is_set():
        if promote is not None and promote.is_set() and not promoted:
            promoted = True
            with _cancel_lock:
                try:
                    batch.promote()
                except ServiceUnavailableError:
                    log.warning("could not promote a pre-solve (broker unreachable)")
        try:
            yield from batch.as_completed(timeout_s=max(0.0, min(CANCEL_CHECK_S,
                                                                  deadline - clock())))
            return
        except BatchTimeoutError:
            if clock() >= deadline:
                raise
    with _cancel_lock:
        try:
            batch.cancel()
        except ServiceUnavailableError:
            log.warning("could not cancel a batch of solves (broker unreachable)")


def make_learner(config: ExperimentConfig, space: ActionSpace) -> LineCoSparNLP:
    """The learner an experiment with ``config`` starts from."""
    if config.learner == "paper":
        return LineCoSparNLP.paper(space, config.n_per_iteration, config.random_seed)
    return LineCoSparNLP(space, n_per_iteration=config.n_per_iteration,
                         random_seed=config.random_seed)


class PreferenceRejectedError(InputError):
    """A preference message the service refuses (the field, the problem, the fix)."""


# ---- the service -------------------------------------------------------------------------------


class ExperimentService:
    """Runs one preference experiment.

    Args:
        experiment_id: the experiment (one key-expression chunk).
        store: where the record lives (resumed from if it exists).
        solver: submits batches of solves.
        robot: runs trials.
        config: configuration of a *new* experiment (a stored experiment keeps its own).
        space: the action space (default: the paper's Table I).
        clock: wall clock [s since the epoch] for the record's timestamps.
        on_state: called with every new :class:`ExperimentState` (the zenoh edge publishes it).
        on_event: progress callback ``(event, record)``: ``proposed``, ``solved``,
            ``trial``, ``aborted`` (an attempt given up, see :class:`AbortedAttempt`),
            ``awaiting``, ``told``, ``finished``.
        known_infeasible: actions a *new* experiment leaves out of its proposals (e.g. a
            precompute's feasibility map, :meth:`LineCoSparNLP.set_known_infeasible`); in its
            initial learner state, so an undo's replay keeps them. A stored experiment keeps
            its own.
    """

    def __init__(
        self,
        *,
        experiment_id: str,
        store: ExperimentStore,
        solver: SolveClient,
        robot: TrialRunner,
        config: ExperimentConfig | None = None,
        space: ActionSpace | None = None,
        clock: Callable[[], float] = time.time,
        on_state: StateCallback | None = None,
        on_event: EventCallback | None = None,
        known_infeasible: Sequence[Sequence[float]] = (),
    ) -> None:
        keys.experiment_key(experiment_id, keys.EXPERIMENT_STATE_LEAF)  # validates the id
        self.experiment_id = experiment_id
        self.store = store
        self.solver = solver
        self.robot = robot
        self.space = space or ActionSpace.paper_default()
        self.clock = clock
        self._new_config = config or ExperimentConfig()
        self._new_known_infeasible = [list(a) for a in known_infeasible]
        self._on_state = on_state
        self._on_event = on_event
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._record: ExperimentRecord | None = None
        self._learner: LineCoSparNLP | None = None
        self._phase: ExperimentPhase = "proposing"
        self._message = ""
        #: Pre-solves of the current iteration's possible next batches, by action.
        self._presolves: dict[ActionKey, _Presolve] = {}
        #: Pre-solves of the told answer's next batch, taken by its solve.
        self._adopted: dict[ActionKey, _Presolve] = {}
        #: ``(iteration, walking slots, the others by outcome)`` the pre-solves were planned for.
        self._presolve_plan: tuple[Any, ...] | None = None
        self._plan_lock = threading.Lock()
        #: Trial ids this process sent or settled (asked the bridge about), and adopted.
        self._settled: set[str] = set()
        self._trials_adopted: set[str] = set()
        #: Set by an undo: the iteration being solved and run was archived, stop it.
        self._abandon = threading.Event()
        self.preference_key = keys.experiment_key(experiment_id, keys.EXPERIMENT_PREFERENCE_LEAF)

    # ---- state -----------------------------------------------------------------------------
    @property
    def record(self) -> ExperimentRecord:
        """The current record (as stored)."""
        if self._record is None:
            raise InputError("service", "not opened", "call open() or run() first")
        return self._record

    @property
    def learner(self) -> LineCoSparNLP:
        if self._learner is None:
            raise InputError("service", "not opened", "call open() or run() first")
        return self._learner

    @property
    def config(self) -> ExperimentConfig:
        return self.record.config

    def open(self) -> ExperimentRecord:
        """Load the experiment from the store (resume) or create it.

        Raises:
            StoreNotDurableError: the store's Redis has no append-only file (see
                :meth:`ExperimentStore.check_durable`).
            LostRecordError: the experiment existed but its record is gone (not re-created).
        """
        with self._lock:
            self.store.check_durable()
            rec = self.store.load(self.experiment_id)
            if rec is None:
                learner = make_learner(self._new_config, self.space)
                if self._new_known_infeasible:  # in the initial state: replayed exactly
                    learner.set_known_infeasible(self._new_known_infeasible)
                now = self.clock()
                rec = self.store.save(
                    ExperimentRecord(
                        experiment_id=self.experiment_id,
                        config=self._new_config,
                        created_at_unix_s=now,
                        updated_at_unix_s=now,
                        learner_state=learner.state_dict(),
                        initial_learner_state=learner.state_dict(),
                    )
                )
                log.info("experiment %s created%s", self.experiment_id,
                         f" ({len(self._new_known_infeasible)} actions known infeasible from "
                         "the feasibility map left out of its proposals)"
                         if self._new_known_infeasible else "")
            else:
                learner = LineCoSparNLP.from_state(rec.learner_state)
                if rec.config != self._new_config:
                    log.warning(
                        "experiment %s keeps its stored configuration %s (given: %s)",
                        self.experiment_id, rec.config.model_dump(),
                        self._new_config.model_dump(),
                    )
                log.info(
                    "experiment %s resumed at revision %d (%d iterations told)",
                    self.experiment_id, rec.revision, rec.iterations_done,
                )
            self._record = rec
            self._learner = learner
            self._phase = self._phase_of(rec)
            self._publish()
            return rec

    def _phase_of(self, rec: ExperimentRecord) -> ExperimentPhase:
        if rec.status == "finished":
            return "finished"
        cur = rec.current
        if cur is None or cur.phase == "told":
            return "proposing"
        if cur.phase == "awaiting_preference":
            return "awaiting_preference"
        return "running" if any(t.trial_attempts for t in cur.trials) else "solving"

    def _save(self, rec: ExperimentRecord, event: str | None = None,
              log_entries: list[dict[str, Any]] | None = None) -> ExperimentRecord:
        rec = rec.model_copy(update={"updated_at_unix_s": self.clock()})
        stored = self.store.save(rec, log=log_entries)
        self._record = stored
        self._changed.notify_all()
        if event is not None and self._on_event is not None:
            self._on_event(event, stored)
        return stored

    def _update_current(self, it: IterationRecord) -> IterationRecord:
        rec = self.record
        iterations = [*rec.iterations[:-1], it]
        self._save(rec.model_copy(update={"iterations": iterations}))
        return it

    # ---- the prompt ------------------------------------------------------------------------
    def state(self) -> ExperimentState:
        """The :class:`ExperimentState` now (what the zenoh queryable answers)."""
        with self._lock:
            rec = self.record
            cur = rec.current
            slots: list[SlotState] = []
            judge: list[str] = []
            iteration = rec.iterations_done
            if cur is not None and cur.phase != "told":
                iteration = cur.iteration
                for t in cur.trials:
                    s = t.summary
                    reason = t.solve_message if t.solve_status == "failed" else t.not_run_reason
                    if not t.trial_done and t.aborted_attempts:  # being run again: say why
                        last = t.aborted_attempts[-1]
                        reason = clip_reason(f"run again ({last.kind}): {last.reason}")
                    if s is not None and not s.walked:
                        reason = f"{s.outcome}: {s.reason}" if s.reason else s.outcome
                    slots.append(
                        SlotState(
                            slot=t.slot, action=t.action, status=t.status,
                            trial_id=t.trial_id, gait_id=t.gait_id, reason=reason,
                            steps_taken=None if s is None else s.steps_taken,
                            mean_forward_velocity_mps=(
                                None if s is None else s.mean_forward_velocity_mps
                            ),
                            mcot=None if s is None else s.mcot,
                            walked=None if s is None else s.walked,
                            tracking_error_rms_rad=(
                                None if s is None else s.tracking_error_rms_rad
                            ),
                            peak_impact_velocity_mps=(
                                None if s is None else s.peak_impact_velocity_mps
                            ),
                            certified=t.certified,
                            certificate_failures=t.certificate_failures,
                        )
                    )
                if cur.phase == "awaiting_preference":
                    judge = [t.slot for t in cur.trials if t.walked]
            history = rec.a_star_history
            return ExperimentState(
                experiment_id=rec.experiment_id,
                iteration=iteration,
                phase=self._phase,
                slots=slots,
                judge=judge,
                preference_key=self.preference_key,
                iterations_done=rec.iterations_done,
                max_iterations=rec.config.max_iterations,
                a_star=history[-1] if history else None,
                a_star_history=history,
                message=self._message,
                t_unix_s=self.clock(),
            )

    def _publish(self, message: str = "") -> None:
        self._message = message
        if self._on_state is not None:
            try:
                self._on_state(self.state())
            except Exception:  # a publisher failure must not stop the experiment
                log.exception("publishing the experiment state failed")

    # ---- running ---------------------------------------------------------------------------
    def run(self, *, stop: threading.Event | None = None) -> ExperimentRecord:
        """Run the experiment until ``max_iterations`` are told or ``stop`` is set.

        Raises:
            ServiceUnavailableError: the store, the workers or the robot stayed unreachable
                (the record holds everything done so far; run again to resume).
        """
        stop = stop or threading.Event()
        if self._record is None:
            self.open()
        while not stop.is_set():
            if not self.advance(stop=stop):
                break
            with self._lock:
                while self._phase == "awaiting_preference" and not stop.is_set():
                    self._changed.wait(0.2)
        with self._lock:
            if self._phase != "finished":
                self._phase = "stopped"
                self._publish("stopped; run the service again to resume")
            self._cancel_presolves()
        return self.record

    def advance(self, *, stop: threading.Event | None = None) -> bool:
        """Take the experiment to its next operator prompt (or the end).

        Returns:
            False once the experiment is finished, else True (the phase is then
            ``awaiting_preference``, or the iteration was told automatically).
        """
        stop = stop or threading.Event()
        with self._lock:
            rec = self.record
            cur = rec.current
            limit = rec.config.max_iterations
            if rec.status == "finished" or (
                (cur is None or cur.phase == "told") and limit is not None
                and rec.iterations_done >= limit
            ):
                if rec.status != "finished":
                    self._save(rec.model_copy(update={"status": "finished"}), "finished")
                self._phase = "finished"
                self._publish(f"finished after {self.record.iterations_done} iterations")
                return False
            if cur is None or cur.phase == "told":
                cur = self._propose()
            if cur.phase == "awaiting_preference":
                self._phase = "awaiting_preference"
                self._publish(self._prompt_message(cur))
                self._request_presolve_plan()  # resumed at the prompt
                return True
        iteration = cur.iteration
        self._solve_and_run(iteration, stop)
        with self._lock:
            cur = self.record.current
            assert cur is not None
            if cur.iteration != iteration or cur.phase == "awaiting_preference":
                return True  # undone meanwhile: the earlier iteration awaits its answer again
            if stop.is_set() or not all(t.trial_done for t in cur.trials):
                return True
            walking = [i for i, t in enumerate(cur.trials) if t.walked]
            if len(walking) < 2:
                self._tell(cur, prefs=[], preference=None, automatic=True)
                return True
            cur = self._update_current(
                cur.model_copy(
                    update={"phase": "awaiting_preference",
                            "awaiting_since_unix_s": self.clock()}
                )
            )
            self._phase = "awaiting_preference"
            if self._on_event is not None:
                self._on_event("awaiting", self.record)
            self._publish(self._prompt_message(cur))
            self._request_presolve_plan()  # planned already unless a trial fell
            return True

    def _prompt_message(self, it: IterationRecord) -> str:
        judge = [t.slot for t in it.trials if t.walked]
        return (
            f"iteration {it.iteration}: compare gaits {', '.join(judge)} and publish a "
            f"gaitpref.preference on {self.preference_key}"
        )

    def _propose(self) -> IterationRecord:
        rec = self.record
        learner = self.learner
        batch = learner.ask()
        it = IterationRecord(
            iteration=len(rec.iterations),
            trials=[
                TrialRecord(slot=slot_label(i), action=[float(v) for v in a])
                for i, a in enumerate(batch)
            ],
            proposed_at_unix_s=self.clock(),
        )
        self._save(
            rec.model_copy(
                update={"iterations": [*rec.iterations, it],
                        "learner_state": learner.state_dict(),
                        "learner_ops": [*rec.ops(),
                                        LearnerOpRecord(op="ask", iteration=it.iteration)]}
            ),
            "proposed",
        )
        self._phase = "solving"
        self._publish(f"iteration {it.iteration}: solving {len(batch)} gaits")
        return it

    def _trial_command(self, it: IterationRecord, k: int, result: GaitResult,
                       trial_id: str) -> GaitCommand:
        t = it.trials[k]
        return GaitCommand.from_gait_result(
            result, trial_id=trial_id, n_steps=self.config.trial_steps, gait_id=t.gait_id,
            allow_uncertified=t.uncertified_override_by is not None,
        )

    def _solve_and_run(self, iteration: int, stop: threading.Event) -> None:
        """Solve the gaits of the batch not done yet and run each on the robot as soon as it
        is ready, whichever slot that is (the others keep solving meanwhile)."""
        with self._lock:
            cur = self.record.current
            assert cur is not None and cur.iteration == iteration
            todo = [k for k, t in enumerate(cur.trials) if not t.trial_done]
            if not todo:
                return
            adopted: dict[int, _Presolve] = {}
            for k in todo:
                p = self._adopted.pop(_action_key(cur.trials[k].action), None)
                if p is not None:
                    adopted[k] = p
            leftovers, self._adopted = list(self._adopted.values()), {}
            real = [k for k in todo if k not in adopted]
            actions = [cur.trials[k].action for k in real]
            self._abandon = abandon = threading.Event()
        for p in leftovers:
            p.cancel.set()
        finished: queue.Queue[tuple[int, GaitResult | None] | BaseException] = queue.Queue()
        cancel = threading.Event()
        if real:
            batch = self.solver.submit(actions)
            _start(self._collect, batch, real, finished, cancel)
        for k, p in adopted.items():
            _start(self._collect_presolve, k, p, finished, cancel)
        pending = set(todo)
        complete = False
        try:
            while pending:
                if stop.is_set() or abandon.is_set():
                    return
                try:
                    item = finished.get(timeout=0.2)
                except queue.Empty:
                    continue
                if isinstance(item, BaseException):
                    raise item
                k, result = item
                pending.discard(k)
                if result is not None:
                    self._run_trial(k, result, stop, solving=sorted(pending))
            complete = True
        finally:
            if not complete:  # stopped, or failed: the solves still running are not wanted
                cancel.set()
                for p in adopted.values():
                    p.cancel.set()

    def _collect(self, batch: SolveBatch, ks: list[int],
                 out: queue.Queue[tuple[int, GaitResult | None] | BaseException],
                 cancel: threading.Event) -> None:
        """Record each solve of ``batch`` (slots ``ks``) as it finishes; hand it to the runner."""
        seen: set[int] = set()
        try:
            for got in drain(batch, timeout_s=self.config.solve_timeout_s, cancel=cancel):
                seen.add(got.index)
                k = ks[got.index]
                out.put((k, self._record_solve(k, got)))
        except BatchTimeoutError as exc:
            with contextlib.suppress(ServiceUnavailableError):
                batch.cancel()
            for pos, k in enumerate(ks):
                if pos not in seen:
                    self._record_solve(k, SolvedGait(
                        pos, None, error=f"{TIMED_OUT_ERROR_PREFIX}solve batch: {exc}"))
                    out.put((k, None))
        except Exception as exc:  # handed to the runner thread, which raises it
            out.put(exc)

    def _collect_presolve(
        self, k: int, p: _Presolve,
        out: queue.Queue[tuple[int, GaitResult | None] | BaseException],
        cancel: threading.Event,
    ) -> None:
        """Slot ``k`` from its pre-solve; solved for real if the pre-solve gave no result."""
        while not p.done.wait(0.02):
            if cancel.is_set():
                return
        got = p.outcome
        if got is not None and got.result is not None:
            try:
                result = self._record_solve(k, dataclasses.replace(got, index=0),
                                            presolved=True, solved_at=p.solved_at_unix_s)
            except Exception as exc:  # handed to the runner thread, which raises it
                out.put(exc)
                return
            out.put((k, result))
            return
        log.info("experiment %s: the pre-solve of gait %s gave no result (%s); solving it",
                 self.experiment_id, slot_label(k), None if got is None else got.error)
        try:
            batch = self.solver.submit([p.action])
        except Exception as exc:  # handed to the runner thread, which raises it
            out.put(exc)
            return
        self._collect(batch, [k], out, cancel)

    def _record_solve(self, k: int, got: SolvedGait, *, presolved: bool = False,
                      solved_at: float | None = None) -> GaitResult | None:
        """Record one finished solve; the result to run if the gait may go to the robot."""
        with self._lock:
            cur = self.record.current
            assert cur is not None
            if cur.phase in ("awaiting_preference", "told"):  # its iteration was undone
                log.info("experiment %s: a solve of an archived iteration is dropped",
                         self.experiment_id)
                return None
            t = cur.trials[k]
            r = got.result
            certified, failures = certification_of(r)
            override = self.config.uncertified_override_by
            # converged, but failed its certificate: sent only under the operator's override
            uncertified = r is not None and not certified and _converged(r)
            sendable = certified or (uncertified and self.config.allow_uncertified_gaits)
            if uncertified:
                assert r is not None
                if self.config.allow_uncertified_gaits:
                    log.warning(
                        "experiment %s: gait %s (action %s) is uncertified (%s) and will be "
                        "sent to the robot under the override of %s", self.experiment_id,
                        t.slot, r.action, clip_reason("; ".join(failures)), override,
                    )
                else:
                    log.info("experiment %s: gait %s not sent, uncertified: %s",
                             self.experiment_id, t.slot, clip_reason("; ".join(failures)))
            if sendable:
                assert r is not None
                upd: dict[str, Any] = {
                    "solve_status": "solved", "gait_id": got.gait_id,
                    "solve_message": r.message, "solve_wall_time_s": r.wall_time_s,
                    "solve_cache_hit": r.cache_hit, "mcot_planned": r.mcot,
                    "certified": certified, "certificate_failures": failures,
                    "uncertified_override_by": None if certified else override,
                }
            elif uncertified:
                assert r is not None
                upd = {
                    "solve_status": "failed", "solve_wall_time_s": r.wall_time_s,
                    "solve_timed_out": r.timed_out,  # uncertified only for checks not run
                    "certified": False, "certificate_failures": failures,
                    "solve_message": clip_reason(
                        "uncertified, not sent to the robot: " + "; ".join(failures)
                        + " (an operator may override: ExperimentConfig.allow_uncertified_gaits"
                        " with uncertified_override_by)"
                    ),
                }
            else:
                msg = got.error or (f"{r.status}: {r.message}" if r is not None else "no result")
                upd = {
                    "solve_status": "failed", "solve_message": msg,
                    "solve_wall_time_s": None if r is None else r.wall_time_s,
                    "solve_timed_out": solve_timed_out(r, got.error),
                }
            now = self.clock()
            upd["presolved"] = presolved
            upd["solved_at_unix_s"] = solved_at if solved_at is not None else now
            trials = list(cur.trials)
            trials[k] = t.model_copy(update=upd)
            it_upd: dict[str, Any] = {"trials": trials}
            batch_ready = all(x.solve_status != "pending" for x in trials)
            if batch_ready and cur.batch_ready_at_unix_s is None:
                # the last solve's end (a batch pre-solved in full was ready before its answer)
                it_upd["batch_ready_at_unix_s"] = max(
                    now if x.solved_at_unix_s is None else x.solved_at_unix_s for x in trials)
            self._update_current(cur.model_copy(update=it_upd))
            if self._on_event is not None:
                self._on_event("solved", self.record)
            self._publish(f"gait {t.slot} {'solved' if sendable else 'failed to solve'}"
                          f"{' (pre-solved)' if presolved else ''}")
        self._request_presolve_plan()  # a worker is free now: start (or re-plan) pre-solving
        return r if sendable else None

    def _set_trial(self, k: int, it_update: dict[str, Any] | None = None,
                   **upd: Any) -> TrialRecord:
        cur = self.record.current
        assert cur is not None
        trials = list(cur.trials)
        trials[k] = trials[k].model_copy(update=upd)
        self._update_current(cur.model_copy(update={**(it_update or {}), "trials": trials}))
        return trials[k]

    def _run_trial(self, k: int, result: GaitResult, stop: threading.Event,
                   *, solving: Sequence[int] = ()) -> None:
        """Run gait ``k`` on the robot: settle the attempt left in flight first (adopt it or
        record it aborted), retry while the bridge does not answer or the link is lost.

        Args:
            solving: the slots of the batch still solving meanwhile (for the state message).
        """
        last_error = ""
        while True:
            with self._lock:
                cur = self.record.current
                assert cur is not None
                t = cur.trials[k]
                if t.trial_done:
                    return
                unanswered = t.trial_attempts - len(t.aborted_attempts)
                if unanswered >= self.config.trial_attempts:
                    raise ServiceUnavailableError(
                        f"experiment {self.experiment_id}: gait {t.slot} of iteration "
                        f"{cur.iteration} got no trial summary in {unanswered} attempts "
                        f"({last_error or 'no answer'}). Fix: start the robot bridge and the "
                        "robot (gaitpref bridge, gaitpref sim-robot), then run the service "
                        "again: it resumes with this trial"
                    )
                previous = t.trial_id
            if stop.is_set():
                return
            if previous is not None and previous not in self._settled:
                self._settle(k, previous, stop)
                continue
            self._wait_for_link(stop)
            if stop.is_set():
                return
            with self._lock:
                cur = self.record.current
                assert cur is not None
                t = cur.trials[k]
                # readable prefix, unguessable suffix: no one can address a trial in advance
                tid = (f"{self.experiment_id}-i{cur.iteration}-{t.slot}-a{t.trial_attempts}-"
                       f"{secrets.token_hex(8)}")
                t = self._set_trial(k, trial_id=tid, trial_attempts=t.trial_attempts + 1)
                self._settled.add(tid)
                self._phase = "running"
                if t.uncertified_override_by is not None:
                    log.warning(
                        "experiment %s: trial %s runs gait %s (action %s) UNCERTIFIED by the "
                        "override of %s: %s", self.experiment_id, tid, t.slot, t.action,
                        t.uncertified_override_by, clip_reason("; ".join(t.certificate_failures)),
                    )
                still = [slot_label(j) for j in solving
                         if cur.trials[j].solve_status == "pending"]
                meanwhile = f"; {', '.join(still)} still solving" if still else ""
                self._publish(f"iteration {cur.iteration}: running gait {t.slot} ({tid})"
                              f"{meanwhile}")
                command = self._trial_command(cur, k, result, tid)
            sent_at = self.clock()
            try:
                outcome = self.robot.run_trial(command, timeout_s=self.config.trial_timeout_limit_s,
                                               require_link=True)
            except LinkLostError as exc:
                with self._lock:
                    self._stamp_command(k, sent_at)
                    self._abort_attempt(k, tid, "link_lost", exc.reason, exc.lost_at_unix_s)
                if exc.sent:  # asked about once the link is back: it may have ended well
                    self._settled.discard(tid)
                continue
            except ServiceUnavailableError as exc:
                last_error = str(exc)
                log.warning("trial %s: %s", tid, exc)
                with self._lock:
                    self._stamp_command(k, sent_at)
                continue
            busy = outcome.running_trial_id if isinstance(outcome, TrialState) else None
            if busy is not None:  # never final: a trial of ours (adopted) or another one runs
                assert isinstance(outcome, TrialState)
                last_error = f"refused: {outcome.reason}"
                with self._lock:
                    self._stamp_command(k, sent_at)
                    own = busy == previous or busy in self._attempt_ids(k)
                if own and busy not in self._trials_adopted:
                    log.info("trial %s refused while our earlier trial %s runs: adopting it",
                             tid, busy)
                    with self._lock:
                        self._abort_attempt(k, tid, "refused_busy", outcome.reason, None)
                    self._adopt_running(k, busy, stop)
                else:
                    log.warning("trial %s: %s; waiting for trial %s to end", tid,
                                outcome.reason, busy)
                    self._wait_trial_end(busy, stop)
                continue
            with self._lock:
                self._store_outcome(k, outcome, sent_at)
                walked = isinstance(outcome, TrialSummary) and outcome.walked
            if not walked:  # the possible answers changed: pre-solve for the new ones
                self._request_presolve_plan()
            return

    def _attempt_ids(self, k: int) -> set[str]:
        """The trial ids of gait ``k``'s attempts on record (called with the lock held)."""
        cur = self.record.current
        assert cur is not None
        t = cur.trials[k]
        return {a.trial_id for a in t.aborted_attempts} | ({t.trial_id} if t.trial_id else set())

    def _store_outcome(self, k: int, outcome: TrialSummary | TrialState,
                       sent_at: float | None, trial_id: str | None = None) -> None:
        """Store the final outcome of gait ``k``'s trial (called with the lock held)."""
        it_upd, t_upd = ({}, {}) if sent_at is None else self._command_stamps(k, sent_at)
        if trial_id is not None:
            t_upd["trial_id"] = trial_id
        if isinstance(outcome, TrialState):
            t = self._set_trial(k, it_upd, not_run_reason=f"refused: {outcome.reason}", **t_upd)
        else:
            t = self._set_trial(k, it_upd, summary=outcome, **t_upd)
        if self._on_event is not None:
            self._on_event("trial", self.record)
        self._publish(f"gait {t.slot}: trial finished")

    def _abort_attempt(self, k: int, trial_id: str, kind: AbortKind, reason: str,
                       lost_at: float | None) -> None:
        """Record an attempt of gait ``k`` as aborted (called with the lock held; once per
        trial id): not a data point, the gait is run again."""
        cur = self.record.current
        assert cur is not None
        t = cur.trials[k]
        if any(a.trial_id == trial_id for a in t.aborted_attempts):
            return
        entry = AbortedAttempt(trial_id=trial_id, kind=kind, reason=clip_reason(reason),
                               lost_at_unix_s=lost_at, aborted_at_unix_s=self.clock())
        t = self._set_trial(k, aborted_attempts=[*t.aborted_attempts, entry])
        log.warning("experiment %s: trial %s of gait %s aborted (%s): %s; the gait is run "
                    "again", self.experiment_id, trial_id, t.slot, kind, reason)
        if self._on_event is not None:
            self._on_event("aborted", self.record)
        self._publish(f"gait {t.slot}: trial {trial_id} aborted ({reason}); run again once "
                      "the bridge and the robot are alive")

    def _wait_for_link(self, stop: threading.Event) -> None:
        """Wait until the bridge's and the robot's tokens are present (or ``stop``).

        Raises:
            ServiceUnavailableError: still down after the trial timeout.
        """
        deadline = time.monotonic() + self.config.trial_timeout_limit_s
        told = False
        while not stop.is_set():
            problem = self.robot.wait_link(timeout_s=0.5)
            if not problem:
                return
            if not told:
                told = True
                log.warning("experiment %s: waiting for the robot link: %s",
                            self.experiment_id, problem)
                with self._lock:
                    self._publish(f"waiting for the robot link: {problem}")
            if time.monotonic() > deadline:
                raise ServiceUnavailableError(
                    f"experiment {self.experiment_id}: the robot link is down for "
                    f"{self.config.trial_timeout_limit_s:g} s ({problem}). Fix: start the robot "
                    "bridge, the robot and the zenoh router (gaitpref bridge, gaitpref "
                    "sim-robot), then run the service again: it resumes with this trial")

    def _settle(self, k: int, trial_id: str, stop: threading.Event) -> None:
        """Settle the attempt ``trial_id`` of gait ``k`` left without an outcome (by an
        earlier process, a lost link or no answer): adopt its summary or the running trial,
        or record it aborted."""
        self._settled.add(trial_id)
        self._wait_for_link(stop)
        if stop.is_set():
            return
        self.robot.adopt(trial_id)  # before asking: a summary sent meanwhile is kept
        reply = self.robot.query_trial(trial_id)
        with self._lock:
            cur = self.record.current
            assert cur is not None
            t = cur.trials[k]
            link_lost = any(a.trial_id == trial_id and a.kind == "link_lost"
                            for a in t.aborted_attempts)
        if reply is None:
            log.warning("trial %s: the bridge did not answer trial/query", trial_id)
            with self._lock:
                self._abort_attempt(k, trial_id, "unknown_to_bridge",
                                    "the bridge did not answer trial/query", None)
        elif reply.status == "finished":
            assert reply.summary is not None
            if link_lost and not reply.summary.walked:
                return  # stopped with the link (watchdog, supervision), recorded: run again
            log.info("trial %s finished meanwhile: its summary is adopted", trial_id)
            with self._lock:
                self._store_outcome(k, reply.summary, None, trial_id=trial_id)
        elif reply.status == "running" and reply.started:
            log.info("trial %s still runs: adopted, waiting for its summary", trial_id)
            self._adopt_running(k, trial_id, stop)
        elif reply.status == "running":
            with self._lock:
                self._abort_attempt(k, trial_id, "never_started",
                                    f"accepted by the bridge ({reply.state}) but never started "
                                    "(the service stopped first): sent again", None)
        elif not link_lost:
            with self._lock:
                self._abort_attempt(k, trial_id, "unknown_to_bridge",
                                    "the bridge does not know it (never received, or the bridge "
                                    "restarted): sent again", None)

    def _adopt_running(self, k: int, trial_id: str, stop: threading.Event) -> None:
        """Wait for the summary of our running trial ``trial_id`` and store it as gait ``k``'s
        outcome (once per trial id; a lost link records it aborted)."""
        self._trials_adopted.add(trial_id)
        self._settled.add(trial_id)
        self.robot.adopt(trial_id)
        try:
            summary = self.robot.wait_summary(
                trial_id, self.config.trial_timeout_limit_s, require_link=True)
        except LinkLostError as exc:
            with self._lock:
                self._abort_attempt(k, trial_id, "link_lost", exc.reason, exc.lost_at_unix_s)
            return
        except ServiceUnavailableError as exc:
            log.warning("adopted trial %s: %s", trial_id, exc)
            return
        with self._lock:
            self._store_outcome(k, summary, None, trial_id=trial_id)
        if not summary.walked:
            self._request_presolve_plan()

    def _wait_trial_end(self, trial_id: str, stop: threading.Event) -> None:
        """Wait (at most the trial timeout) until the bridge no longer runs ``trial_id``."""
        deadline = time.monotonic() + self.config.trial_timeout_limit_s
        while not stop.is_set() and time.monotonic() < deadline:
            reply = self.robot.query_trial(trial_id)
            if reply is None or reply.status != "running":
                return
            stop.wait(0.5)

    def _command_stamps(self, k: int, sent_at: float) -> tuple[dict[str, Any], dict[str, Any]]:
        """Updates of the iteration and of trial ``k`` for a command handed over at
        ``sent_at`` (the first one of each is kept)."""
        cur = self.record.current
        assert cur is not None
        it_upd = {} if cur.first_command_at_unix_s is not None else {
            "first_command_at_unix_s": sent_at}
        t_upd = {} if cur.trials[k].command_at_unix_s is not None else {
            "command_at_unix_s": sent_at}
        return it_upd, t_upd

    def _stamp_command(self, k: int, sent_at: float) -> None:
        it_upd, t_upd = self._command_stamps(k, sent_at)
        if it_upd or t_upd:
            self._set_trial(k, it_upd, **t_upd)

    # ---- preferences -----------------------------------------------------------------------
    def handle_preference(self, payload: bytes, *, key_expr: str | None = None
                          ) -> tuple[PreferenceAck, ExperimentError | None]:
        """Validate one preference message and tell it (never raises on bad input).

        The key carries other operator messages too, dispatched on ``schema_name``:
        ``gaitpref.undo`` (:class:`Undo`, see :meth:`_undo`); anything else is parsed as a
        :class:`Preference`.

        Args:
            payload: the message bytes (JSON :class:`Preference` or :class:`Undo`).
            key_expr: the key it arrived on (for the error report). On an operator's own
                ``preference/<operator>`` key (:func:`shared.keys.preference_key`) that operator
                is the preference's ``operator``: a locked-down router lets only the
                authenticated user ``operator-<operator>`` publish there.

        Returns:
            The acknowledgement, and the error report if the message was rejected.
        """
        key_expr = key_expr or self.preference_key
        now = self.clock()
        message_id: str | None = None
        iteration: int | None = None
        try:
            msg = _parse_message(payload)
            message_id, iteration = msg.message_id, msg.iteration
            sender = keys.operator_of_preference_key(key_expr)
            if sender is not None:
                if msg.operator not in ("", sender):
                    raise InputError(
                        "operator", f"is {msg.operator!r}, but the message came from "
                        f"operator {sender!r} (its key)",
                        f"leave operator empty or send {sender!r}")
                msg = msg.model_copy(update={"operator": sender})
            if isinstance(msg, Undo):
                with self._lock:
                    ack = self._handle_undo(msg, now)
                return self._written(ack), None
            if isinstance(msg, (Label, Suggestion)):
                with self._lock:
                    ack = self._handle_feedback(msg, now)
                return self._written(ack), None
            pref = msg
            assert iteration is not None
            with self._lock:
                undone = _undo_of(self.record, message_id)
                if undone is not None:
                    raise PreferenceRejectedError(
                        "message_id", f"{message_id!r} was answered and then undone (undo "
                        f"{undone.message_id!r} by {undone.operator or 'an operator'})",
                        "send the answer again as a new message (a new message_id)")
                if message_id in self.record.applied_message_ids:
                    if _conflicting(self.record, pref):
                        raise PreferenceRejectedError(
                            "message_id", f"{message_id!r} is already used for a different "
                            "preference", "use a new message_id (send the same message again "
                            "only to repeat it unchanged)")
                    return PreferenceAck(
                        experiment_id=self.experiment_id, message_id=message_id,
                        iteration=iteration, accepted=True, duplicate=True,
                        a_star=self._a_star_of(iteration), t_unix_s=now,
                    ), None
                cur, feedback = self._check_preference(pref)
                self._tell(cur, preference=pref, payload=payload, received_at=now,
                           **feedback)
                a_star = self._a_star_of(iteration)
            return self._written(PreferenceAck(
                experiment_id=self.experiment_id, message_id=message_id, iteration=iteration,
                accepted=True, a_star=a_star, t_unix_s=now,
            )), None
        except (ServiceUnavailableError, StaleRecordError) as exc:
            store_err = InputError(
                "store", f"the preference could not be stored ({exc})",
                "send the same message again (same message_id) once the store is back",
            )
            return self._rejection(store_err, payload, key_expr, now, message_id, iteration)
        except InputError as exc:
            return self._rejection(exc, payload, key_expr, now, message_id, iteration)
        except Exception as exc:  # a bug must still answer the message (and keep serving)
            log.exception("preference handling failed")
            bug = InputError(
                "payload", f"the service failed on this message ({type(exc).__name__})",
                "report it with the payload excerpt; a well-formed preference still works")
            return self._rejection(bug, payload, key_expr, now, message_id, iteration)

    def _written(self, ack: PreferenceAck) -> PreferenceAck:
        """``ack``, once the store's Redis has written what it acknowledges to its append-only
        file (:meth:`ExperimentStore.wait_written`): an acked answer then survives a crash of
        the Redis process, even while a slow fsync holds Redis's writes back."""
        if ack.accepted and not ack.duplicate and not self.store.wait_written():
            log.warning("experiment %s: message %s acknowledged before Redis wrote it to its "
                        "append-only file (its fsync is stalled)", self.experiment_id,
                        ack.message_id)
        return ack

    def _handle_undo(self, undo: Undo, now: float) -> PreferenceAck:
        """Apply (or acknowledge again) one :class:`Undo` (called with the lock held)."""
        rec = self.record
        if undo.message_id in rec.applied_message_ids:
            done = next((u for u in rec.undos if u.message_id == undo.message_id), None)
            if done is None:
                raise PreferenceRejectedError(
                    "message_id", f"{undo.message_id!r} is already used for a preference",
                    "use a new message_id for the undo")
            return PreferenceAck(
                experiment_id=self.experiment_id, message_id=undo.message_id,
                iteration=done.undone_iteration, accepted=True, duplicate=True,
                t_unix_s=now,
            )
        entry = self._undo(undo, now)
        return PreferenceAck(
            experiment_id=self.experiment_id, message_id=undo.message_id,
            iteration=entry.undone_iteration, accepted=True, a_star=self._last_a_star(),
            t_unix_s=now,
        )

    def _last_a_star(self) -> list[float] | None:
        history = self.record.a_star_history
        return history[-1] if history else None

    def _undo(self, undo: Undo, now: float) -> UndoEntry:
        """Undo the last operator entry: a preference, a label or a suggestion (called with the
        lock held).

        Semantics:

        * the learner is rebuilt as a replay of its ordered op log (ask, tell, label,
          suggest) from its initial state, without the undone entry: exactly the state it
          would have had, the replay checking every batch it proposes again;
        * a *preference* of iteration ``j``: ``j`` goes back to ``awaiting_preference`` (its
          gaits and trials stay: only its answer is taken back) and every later iteration
          (the next batch, proposed when ``j`` was told, and any told automatically since) is
          archived in :attr:`ExperimentRecord.archived_iterations`, its solves and
          pre-solves cancelled;
        * a *label* or *suggestion*: it is marked undone (``undone_by``); a batch proposed
          after it that the learner no longer proposes without it is archived likewise and
          proposed again;
        * refused while a gait of an iteration to archive is on the robot.

        Raises:
            PreferenceRejectedError: nothing to undo, not the iteration the operator meant, a
                trial running, or the log does not replay.
        """
        if undo.experiment_id != self.experiment_id:
            raise PreferenceRejectedError(
                "experiment_id", f"is {undo.experiment_id!r} but this is experiment "
                f"{self.experiment_id!r}", f"set experiment_id={self.experiment_id!r} (or send "
                "the undo to its own experiment)")
        rec = self.record
        if rec.status == "finished":
            raise PreferenceRejectedError("schema_name", "the experiment is finished: nothing "
                                          "can be undone", "start a new experiment")
        ops = rec.ops()
        last = next((i for i in range(len(ops) - 1, -1, -1) if self._by_operator(rec, ops[i])),
                    None)
        if last is None:
            raise PreferenceRejectedError(
                "schema_name", "there is no operator answer to undo",
                "send an undo only after an accepted preference, label or suggestion")
        op = ops[last]
        if undo.iteration is not None and undo.iteration != op.iteration:
            raise PreferenceRejectedError(
                "iteration", f"is {undo.iteration} but the last answer is iteration "
                f"{op.iteration}'s ({self._op_kind(op)})",
                f"send iteration={op.iteration} (or leave it out to undo the last answer)")
        asked_after = [o.iteration for o in ops[last + 1:] if o.op == "ask"]
        for it in rec.iterations:
            if it.iteration not in asked_after:
                continue
            for t in it.trials:
                if t.trial_id is not None and not t.trial_done:
                    raise PreferenceRejectedError(
                        "iteration", f"gait {t.slot} of iteration {it.iteration} is on the "
                        f"robot (trial {t.trial_id})",
                        "send the undo again once that trial has ended (or stop the robot)")
        initial = self._initial_learner(rec)
        upd: dict[str, Any] = {}
        if op.op == "tell":  # an iteration's answer: it awaits its answer again
            j = op.iteration
            target = rec.iterations[j]
            assert target.preference is not None
            kept = ops[:last]
            learner = replay_ops(initial, [self._replay_op(rec, o) for o in kept])
            entry = UndoEntry(
                message_id=undo.message_id, operator=undo.operator, reason=undo.reason,
                received_at_unix_s=now, undone_kind="preference",
                undone_message_id=target.preference.message_id, undone_iteration=j,
                undone_preference=target.preference, undone_told=target.told,
                undone_a_star=target.a_star,
                archived_iterations=[it.iteration for it in rec.iterations[j + 1:]],
            )
            reopened = target.model_copy(update={
                "phase": "awaiting_preference", "preference": None, "told": None,
                "a_star": None, "a_star_mean": None, "told_at_unix_s": None,
                "preference_received_at_unix_s": None, "awaiting_since_unix_s": now,
            })
            keep_iterations = [*rec.iterations[:j], reopened]
            archive = rec.iterations[j + 1:]
            phase: ExperimentPhase = "awaiting_preference"
            message = self._prompt_message(reopened)
        else:  # a label or a suggestion: replayed without it
            fb = next(f for f in rec.feedback if f.message_id == op.message_id)
            rest = [*ops[:last], *ops[last + 1:]]
            learner, stop_at = replay_until_mismatch(
                initial, [self._replay_op(rec, o) for o in rest])
            cut = len(rec.iterations)
            if stop_at is not None:  # a later batch changed: archived and proposed again
                cut = rest[stop_at].iteration
                rest = rest[:stop_at]
            keep_iterations = list(rec.iterations[:cut])
            archive = rec.iterations[cut:]
            kept = rest
            entry = UndoEntry(
                message_id=undo.message_id, operator=undo.operator, reason=undo.reason,
                received_at_unix_s=now, undone_kind=fb.kind, undone_message_id=fb.message_id,
                undone_iteration=fb.iteration,
                archived_iterations=[it.iteration for it in archive],
            )
            upd["feedback"] = [f.model_copy(update={"undone_by": undo.message_id})
                               if f.message_id == fb.message_id else f for f in rec.feedback]
            cur = keep_iterations[-1] if keep_iterations else None
            phase = self._phase if not archive else "proposing"
            if cur is not None and cur.phase == "awaiting_preference":
                phase = "awaiting_preference"
            message = (self._prompt_message(cur) if phase == "awaiting_preference" and cur
                       else f"{fb.kind} of gait {fb.slot} (iteration {fb.iteration}) undone")
        archived = [ArchivedIteration(record=it, archived_at_unix_s=now,
                                      undo_message_id=undo.message_id) for it in archive]
        self._save(
            rec.model_copy(update={
                **upd,
                "iterations": keep_iterations,
                "learner_state": learner.state_dict(),
                "learner_ops": list(kept),
                "applied_message_ids": [*rec.applied_message_ids, undo.message_id],
                "undos": [*rec.undos, entry],
                "archived_iterations": [*rec.archived_iterations, *archived],
            }),
            log_entries=[{
                "kind": "undo", "t_unix_s": now, "message_id": undo.message_id,
                "operator": undo.operator, "reason": undo.reason,
                "undone_kind": entry.undone_kind, "iteration": entry.undone_iteration,
                "undone_message_id": entry.undone_message_id,
                "archived_iterations": entry.archived_iterations,
            }],
        )
        self._learner = learner
        if archive:
            self._abandon.set()
        if archive or op.op == "tell":
            self._cancel_presolves()  # planned for answers, or a batch, no longer current
        else:
            self._presolve_plan = None  # a label's or suggestion's: planned again below
        self._phase = phase
        log.info("experiment %s: %s of iteration %d undone by %s (%s); iterations %s "
                 "archived", self.experiment_id, entry.undone_kind, entry.undone_iteration,
                 undo.operator or "an operator", undo.message_id, entry.archived_iterations)
        if self._on_event is not None:
            self._on_event("undone", self.record)
        who = undo.operator or "an operator"
        self._publish(f"iteration {entry.undone_iteration}'s {entry.undone_kind} undone by "
                      f"{who}; {message}")
        if phase != "proposing":
            self._request_presolve_plan()
        return entry

    @staticmethod
    def _by_operator(rec: ExperimentRecord, op: LearnerOpRecord) -> bool:
        """Whether ``op`` is an operator's entry (a preference's tell, a label, a suggestion)."""
        if op.op in ("label", "suggest"):
            return True
        return (op.op == "tell" and 0 <= op.iteration < len(rec.iterations)
                and rec.iterations[op.iteration].preference is not None)

    @staticmethod
    def _op_kind(op: LearnerOpRecord) -> str:
        return {"tell": "preference", "label": "label", "suggest": "suggestion"}.get(op.op,
                                                                                  op.op)

    def _replay_op(self, rec: ExperimentRecord, op: LearnerOpRecord) -> LearnerOp:
        """The replayable operation of a logged one (its data from the record)."""
        if op.op in ("label", "suggest"):
            fb = next((f for f in rec.feedback if f.message_id == op.message_id), None)
            if fb is None:
                raise PreferenceRejectedError(
                    "learner_ops", f"names {op.message_id!r}, which is not in the feedback",
                    "the record is inconsistent: report it")
            if fb.kind == "label":
                assert fb.level is not None
                return LabelOp(fb.action, fb.level)
            assert fb.dimension is not None and fb.direction is not None
            return SuggestOp(fb.action, self.learner.space.names.index(fb.dimension),
                             fb.direction)
        it = rec.iterations[op.iteration]
        if op.op == "ask":
            return AskOp(it.iteration, it.actions)
        told = it.told
        if told is None:
            raise PreferenceRejectedError(
                f"iterations[{it.iteration}].told", "is missing in the record",
                "undo only in a record whose earlier iterations were told")
        return _tell_op(it.iteration, told)

    # ---- labels and suggestions ------------------------------------------------------------
    def _handle_feedback(self, msg: Label | Suggestion, now: float) -> PreferenceAck:
        """Apply (or acknowledge again) one :class:`Label` or :class:`Suggestion` (called with
        the lock held): told to the learner (on a copy), stored, then adopted."""
        rec = self.record
        kind: Literal["label", "suggestion"] = (
            "label" if isinstance(msg, Label) else "suggestion")
        if msg.message_id in rec.applied_message_ids:
            done = next((f for f in rec.feedback if f.message_id == msg.message_id), None)
            if done is None or done.kind != kind or done.iteration != msg.iteration \
                    or done.slot != msg.slot:
                raise PreferenceRejectedError(
                    "message_id", f"{msg.message_id!r} is already used for another message",
                    "use a new message_id (send the same message again only to repeat it)")
            if done.undone_by is not None:
                raise PreferenceRejectedError(
                    "message_id", f"{msg.message_id!r} was applied and then undone (undo "
                    f"{done.undone_by!r})", "send it again as a new message (a new message_id)")
            return PreferenceAck(
                experiment_id=self.experiment_id, message_id=msg.message_id,
                iteration=msg.iteration, accepted=True, duplicate=True, t_unix_s=now,
            )
        if msg.experiment_id != self.experiment_id:
            raise PreferenceRejectedError(
                "experiment_id", f"is {msg.experiment_id!r} but this is experiment "
                f"{self.experiment_id!r}", f"set experiment_id={self.experiment_id!r}")
        if rec.status == "finished":
            raise PreferenceRejectedError("iteration", "the experiment is finished",
                                          "start a new experiment")
        cur = rec.current
        allowed = [] if cur is None else [cur.iteration, cur.iteration - 1]
        allowed = [i for i in allowed if i >= 0]
        if msg.iteration not in allowed:
            raise PreferenceRejectedError(
                "iteration", f"is {msg.iteration}: only a gait of the current or the last "
                f"iteration can be rated (iterations {allowed})",
                f"send iteration={allowed[0] if allowed else 0} with a gait that walked")
        it = rec.iterations[msg.iteration]
        slots = [t.slot for t in it.trials]
        if msg.slot not in slots:
            raise PreferenceRejectedError(
                "slot", f"slot {msg.slot} is not in iteration {it.iteration} (slots "
                f"{', '.join(slots)})", f"use one of the slots that walked: "
                f"{[t.slot for t in it.trials if t.walked]}")
        t = it.trials[slot_index(msg.slot)]
        if not t.walked:
            raise PreferenceRejectedError(
                "slot", f"gait {msg.slot} of iteration {it.iteration} has not walked "
                f"({t.status})", "rate or suggest on a gait once it has walked")
        learner = LineCoSparNLP.from_state(self.learner.state_dict())
        neighbour: list[float] | None = None
        try:
            if isinstance(msg, Label):
                learner.label(t.action, msg.level)
                op = LearnerOpRecord(op="label", iteration=it.iteration,
                                     message_id=msg.message_id)
            else:
                names = list(learner.space.names)
                if msg.dimension not in names:
                    raise PreferenceRejectedError(
                        "dimension", f"is {msg.dimension!r}, not an action parameter",
                        f"use one of {names}")
                dim = names.index(msg.dimension)
                got = learner.suggest(t.action, dim, msg.direction)
                neighbour = [float(v) for v in got]
                op = LearnerOpRecord(op="suggest", iteration=it.iteration,
                                     message_id=msg.message_id)
        except PreferenceRejectedError:
            raise
        except InputError as exc:
            raise PreferenceRejectedError(exc.field, exc.problem, exc.fix) from exc
        entry = FeedbackEntry(
            kind=kind, message_id=msg.message_id, operator=msg.operator, reason=msg.reason,
            received_at_unix_s=now, iteration=it.iteration, slot=msg.slot, action=t.action,
            level=msg.level if isinstance(msg, Label) else None,
            dimension=msg.dimension if isinstance(msg, Suggestion) else None,
            direction=msg.direction if isinstance(msg, Suggestion) else None,
            neighbour=neighbour,
        )
        self._save(
            rec.model_copy(update={
                "learner_state": learner.state_dict(),
                "learner_ops": [*rec.ops(), op],
                "feedback": [*rec.feedback, entry],
                "applied_message_ids": [*rec.applied_message_ids, msg.message_id],
            }),
            log_entries=[{"kind": kind, "t_unix_s": now, "message_id": msg.message_id,
                          "operator": msg.operator, "iteration": it.iteration,
                          "slot": msg.slot, "payload": msg.model_dump_json()}],
        )
        self._learner = learner
        if self._presolves or self._presolve_plan is not None:
            # the possible next batches changed: planned again (the pre-solves still wanted
            # are kept, the others cancelled)
            self._presolve_plan = None
            self._request_presolve_plan()
        if self._on_event is not None:
            self._on_event(kind, self.record)
        what = (f"label {msg.level}" if isinstance(msg, Label)
                else f"suggestion {msg.dimension} {'+' if msg.direction > 0 else '-'}")
        self._publish(f"{what} of gait {msg.slot} (iteration {it.iteration}) told"
                      + (f" by {msg.operator}" if msg.operator else ""))
        best = learner.best()
        return PreferenceAck(
            experiment_id=self.experiment_id, message_id=msg.message_id,
            iteration=msg.iteration, accepted=True, a_star=[float(v) for v in best],
            t_unix_s=now,
        )

    def _initial_learner(self, rec: ExperimentRecord) -> LineCoSparNLP:
        """The learner before any feedback: the stored one, else (older records) a fresh one
        of the stored state's space, batch size, seed and configuration."""
        if rec.initial_learner_state is not None:
            return LineCoSparNLP.from_state(rec.initial_learner_state)
        now = LineCoSparNLP.from_state(rec.learner_state)
        return LineCoSparNLP(now.space, now.n_per_iteration, now.random_seed, config=now.config)

    def _rejection(self, exc: InputError, payload: bytes, key_expr: str, now: float,
                   message_id: str | None, iteration: int | None
                   ) -> tuple[PreferenceAck, ExperimentError]:
        if message_id is None:
            message_id, iteration = _salvage_ids(payload)
        err = ExperimentError(
            experiment_id=self.experiment_id, key_expr=key_expr, field=clip_reason(exc.field),
            problem=clip_reason(exc.problem), fix=clip_reason(exc.fix), message_id=message_id,
            payload_excerpt=payload_excerpt(payload), t_unix_s=now,
        )
        log.warning("preference rejected: %s", clip_reason(str(exc)))
        try:
            self.store.append_log(self.experiment_id, {
                "kind": "rejected", "t_unix_s": now, "error": err.model_dump(mode="json"),
                "payload": _stored_excerpt(payload), "payload_bytes": len(payload),
            })
        except ServiceUnavailableError:
            log.exception("could not log the rejected preference")
        return PreferenceAck(
            experiment_id=self.experiment_id, message_id=message_id, iteration=iteration,
            accepted=False, error=err, t_unix_s=now,
        ), err

    def _a_star_of(self, iteration: int) -> list[float] | None:
        its = self.record.iterations
        if 0 <= iteration < len(its):
            return its[iteration].a_star
        return None

    def _check_preference(self, pref: Preference) -> tuple[IterationRecord, dict[str, Any]]:
        if pref.experiment_id != self.experiment_id:
            raise PreferenceRejectedError(
                "experiment_id", f"is {pref.experiment_id!r} but this is experiment "
                f"{self.experiment_id!r}", f"publish on {keys.EXPERIMENTS_PREFIX}/"
                f"{pref.experiment_id}/preference, or set experiment_id={self.experiment_id!r}",
            )
        rec = self.record
        cur = rec.current
        if rec.status == "finished":
            raise PreferenceRejectedError("iteration", "the experiment is finished",
                                     "start a new experiment")
        told = cur is not None and (
            pref.iteration < cur.iteration
            or (pref.iteration == cur.iteration and cur.phase == "told")
        )
        if told:
            raise PreferenceRejectedError(
                "iteration", f"iteration {pref.iteration} was already told",
                "answer the current iteration once the state message shows it awaiting a "
                "preference",
            )
        if cur is None or pref.iteration != cur.iteration or cur.phase != "awaiting_preference":
            now_it = -1 if cur is None else cur.iteration
            phase = "proposing" if cur is None else cur.phase
            raise PreferenceRejectedError(
                "iteration",
                f"iteration {pref.iteration} is not awaiting a preference (the experiment is "
                f"at iteration {now_it}, phase {phase})",
                "wait for the state message with phase 'awaiting_preference' and answer its "
                "iteration",
            )
        n = len(cur.trials)
        labels = ", ".join(t.slot for t in cur.trials)
        judge = [t.slot for t in cur.trials if t.walked]
        prefs: list[tuple[int, int]] = []
        for k, pair in enumerate(pref.pairs):
            for role in ("winner", "loser"):
                label = getattr(pair, role)
                idx = slot_index(label)
                field = f"pairs[{k}].{role}"
                if idx >= n:
                    raise PreferenceRejectedError(
                        field, f"slot {label} is not in iteration {cur.iteration} (slots "
                        f"{labels})", f"use one of the slots {judge}",
                    )
                t = cur.trials[idx]
                if not t.walked and (role == "winner" or not _fell(t)):
                    raise PreferenceRejectedError(
                        field, f"gait {label} did not walk ({t.status})",
                        f"compare only the gaits that walked: {judge} (a gait that fell "
                        "already loses to every walking gait; one that was not walked is no "
                        "evidence either way)",
                    )
            prefs.append((slot_index(pair.winner), slot_index(pair.loser)))
        ties: list[tuple[int, int]] | None = None
        if pref.no_preference:
            ties = list(combinations([slot_index(s) for s in judge], 2))
        return cur, {"prefs": prefs, "ties": ties}

    def _tell(
        self,
        cur: IterationRecord,
        *,
        prefs: list[tuple[int, int]],
        ties: list[tuple[int, int]] | None = None,
        preference: Preference | None,
        automatic: bool = False,
        payload: bytes | None = None,
        received_at: float | None = None,
    ) -> None:
        """Tell the learner (on a copy), store the record, then adopt the copy (and the
        pre-solves of its next batch). The gaits that did not walk are told by what their
        outcome says (:func:`outcomes_of`)."""
        outcomes = outcomes_of(cur.trials)
        if automatic or (ties is None and not prefs):
            ties = ties if ties is not None else []
        learner = LineCoSparNLP.from_state(self.learner.state_dict())
        try:
            learner.tell(prefs, ties=ties, **outcomes)
        except InputError as exc:
            raise PreferenceRejectedError(
                f"learner.{exc.field}", exc.problem, exc.fix
            ) from exc
        a_star: list[float] | None = None
        a_star_mean: float | None = None
        try:
            post = learner.posterior()
            a_star = [float(v) for v in learner.best()]
            a_star_mean = float(post.mean[post.best_index])
        except InputError:  # nothing walked yet (every gait so far failed to solve): no a*
            pass
        it = cur.model_copy(
            update={
                "phase": "told",
                "told_at_unix_s": self.clock(),
                "preference": preference,
                "told": ToldFeedback(prefs=prefs, ties=ties, automatic=automatic, **outcomes),
                "a_star": a_star,
                "a_star_mean": a_star_mean,
                "preference_received_at_unix_s": received_at,
            }
        )
        rec = self.record
        applied = list(rec.applied_message_ids)
        entries: list[dict[str, Any]] = []
        if preference is not None:
            applied.append(preference.message_id)
            entries.append({
                "kind": "accepted", "t_unix_s": self.clock(), "iteration": cur.iteration,
                "message_id": preference.message_id,
                "payload": (payload or preference.model_dump_json().encode()).decode(
                    "utf-8", errors="replace"),
            })
        else:
            entries.append({"kind": "automatic", "t_unix_s": self.clock(),
                            "iteration": cur.iteration, **outcomes})
        self._save(
            rec.model_copy(
                update={
                    "iterations": [*rec.iterations[:-1], it],
                    "learner_state": learner.state_dict(),
                    "applied_message_ids": applied,
                    "learner_ops": [*rec.ops(),
                                    LearnerOpRecord(op="tell", iteration=cur.iteration)],
                }
            ),
            log_entries=entries,
        )
        self._learner = learner
        self._phase = "proposing"
        self._adopt_presolves(learner)
        if self._on_event is not None:
            self._on_event("told", self.record)
        how = "automatically" if automatic else "from the operator"
        self._publish(f"iteration {cur.iteration} told {how}; a* = {it.a_star}")

    # ---- pre-solving the next batch --------------------------------------------------------
    def _request_presolve_plan(self) -> None:
        """(Re)plan the pre-solves of the current iteration, in a thread of its own (the
        learner's what-ifs take tens of milliseconds: never on the way of a trial)."""
        if self._record is None or not self.config.presolve_next:
            return
        _start(self._plan_presolves_logged)

    def _plan_presolves_logged(self) -> None:
        try:
            self._plan_presolves()
        except Exception:  # pre-solving is an optimization: it must never stop the experiment
            log.exception("experiment %s: planning the pre-solves failed", self.experiment_id)

    def _plan_presolves(self) -> None:
        """Submit the next batch of every possible answer of the current iteration as
        speculative solves, likeliest first; cancel the pre-solves no answer needs any more.

        Planned from the first finished solve of the batch (a worker process is free from then
        on; the speculative solves never delay the batch's own, which have the real priority),
        assuming the gaits still solving will solve and every solved gait not run yet will
        walk; planned again whenever that changes (a solve fails, a gait falls: with fewer
        than two walking gaits the iteration is told automatically, and that answer alone is
        pre-solved). Nothing is pre-solved after the last iteration.
        """
        with self._plan_lock:
            with self._lock:
                rec = self.record
                cur = rec.current
                limit = rec.config.max_iterations
                if (cur is None or cur.phase == "told" or rec.status == "finished"
                        or all(t.solve_status == "pending" for t in cur.trials)
                        or (limit is not None and rec.iterations_done + 1 >= limit)):
                    return
                walks, outcomes = _expected_outcome(cur)
                plan = (cur.iteration, tuple(walks),
                        tuple(tuple(outcomes[k]) for k in sorted(outcomes)))
                if plan == self._presolve_plan:
                    return
                state = self.learner.state_dict()
            try:
                answers = possible_answers(
                    LineCoSparNLP.from_state(state), [t.action for t in cur.trials],
                    walks=walks, **outcomes,
                )
            except InputError as exc:
                log.warning("experiment %s: no pre-solve (%s)", self.experiment_id, exc)
                return
            order = presolve_order(answers)
            with self._lock:
                now = self.record.current
                if now is None or now.iteration != cur.iteration or now.phase == "told":
                    return  # answered meanwhile: the adopted pre-solves are already chosen
                self._presolve_plan = plan
                wanted = {_action_key(a) for a in order}
                stale = [p for key, p in self._presolves.items() if key not in wanted]
                self._presolves = {k: p for k, p in self._presolves.items() if k in wanted}
                submitted = 0
                for action in order:
                    key = _action_key(action)
                    if key in self._presolves:
                        continue
                    try:
                        handle = self.solver.submit([action], speculative=True)
                    except ServiceUnavailableError as exc:
                        log.warning("pre-solve skipped (workers unreachable: %s)", exc)
                        break
                    p = _Presolve(action=list(action), handle=handle)
                    self._presolves[key] = p
                    _start(self._watch_presolve, p)
                    submitted += 1
            for p in stale:
                p.cancel.set()
            log.info(
                "experiment %s, iteration %d: pre-solving %d answers (%s): %d gaits submitted, "
                "%d kept, %d cancelled", self.experiment_id, cur.iteration, len(answers),
                ", ".join(f"{a.label} {a.probability:.2f}" for a in answers), submitted,
                len(self._presolves) - submitted, len(stale),
            )

    def _watch_presolve(self, p: _Presolve) -> None:
        """Wait for one pre-solve (cancelled here once ``p.cancel`` is set); keep its outcome
        and when it finished."""
        try:
            for got in drain(p.handle, timeout_s=self.config.solve_timeout_s, cancel=p.cancel,
                             promote=p.promote):
                p.outcome = got
                p.solved_at_unix_s = self.clock()
        except BatchTimeoutError as exc:
            p.outcome = SolvedGait(0, None, error=f"pre-solve timed out: {exc}")
        except Exception as exc:  # Redis gone, say: the real solve covers it
            log.warning("pre-solve of %s ended without a result: %s", p.action, exc)
        finally:
            p.done.set()

    def _adopt_presolves(self, learner: LineCoSparNLP) -> None:
        """The answer is known (``learner`` is told): keep the pre-solves of its next batch and
        promote them to real solves (their queued tasks overtake every speculative one), cancel
        the others at once."""
        wanted = {_action_key(a) for a in learner.ask()}
        stale = [p for key, p in self._presolves.items() if key not in wanted]
        self._adopted.update({k: p for k, p in self._presolves.items() if k in wanted})
        for p in self._adopted.values():
            p.promote.set()
        stale += [p for key, p in self._adopted.items() if key not in wanted]
        self._adopted = {k: p for k, p in self._adopted.items() if k in wanted}
        self._presolves = {}
        self._presolve_plan = None
        for p in stale:
            p.cancel.set()
        if self._adopted or stale:
            log.info("experiment %s: %d pre-solved gaits adopted, %d pre-solves cancelled",
                     self.experiment_id, len(self._adopted), len(stale))

    def _cancel_presolves(self) -> None:
        """Cancel every pre-solve (the service stops)."""
        for p in [*self._presolves.values(), *self._adopted.values()]:
            p.cancel.set()
        self._presolves, self._adopted, self._presolve_plan = {}, {}, None


@dataclass
class _Presolve:
    """One speculative solve (one action) and, once finished, its outcome."""

    action: list[float]
    handle: SolveBatch
    #: Set to cancel it (its watching thread does, within :data:`CANCEL_CHECK_S`).
    cancel: threading.Event = dataclasses.field(default_factory=threading.Event)
    #: Set to promote it to a real solve (its answer was given), likewise.
    promote: threading.Event = dataclasses.field(default_factory=threading.Event)
    #: Set once it finished, was cancelled or failed (``outcome`` None: no result).
    done: threading.Event = dataclasses.field(default_factory=threading.Event)
    outcome: SolvedGait | None = None
    solved_at_unix_s: float | None = None


ActionKey = tuple[float, ...]


def _action_key(action: Sequence[float] | FloatArray) -> ActionKey:
    return tuple(float(v) for v in action)


def _start(target: Callable[..., None], *args: Any) -> threading.Thread:
    thread = threading.Thread(target=target, args=args, daemon=True)
    thread.start()
    return thread


def _expected_outcome(cur: IterationRecord) -> tuple[list[int], dict[str, list[int]]]:
    """Slots that walked or are expected to (solving, or solved and not run yet); what the
    others tell the learner (:func:`outcomes_of`)."""
    walks = [i for i, t in enumerate(cur.trials)
             if t.walked or (t.solve_status in ("pending", "solved") and not t.trial_done)]
    outcomes = outcomes_of(cur.trials)
    return walks, {kind: [i for i in idx if i not in walks] for kind, idx in outcomes.items()}


@dataclass(frozen=True)
class PossibleAnswer:
    """One answer the operator may give, as the learner would be told it.

    Attributes:
        label: the winning slot, ``"none"`` (no preference) or ``"automatic"`` (fewer than two
            gaits walk: told without asking).
        prefs, failed, ties, solve_failed, timed_out: the learner's feedback (batch indices, as
            :meth:`_tell` gives it).
        probability: the posterior probability of this answer.
        next_batch: the learner's next batch after it.
    """

    label: str
    prefs: list[tuple[int, int]]
    failed: list[int]
    ties: list[tuple[int, int]] | None
    probability: float
    next_batch: list[list[float]]
    solve_failed: list[int] = dataclasses.field(default_factory=list)
    timed_out: list[int] = dataclasses.field(default_factory=list)


def answer_probabilities(mean: FloatArray, cov: FloatArray, *, preference_noise: float
                         ) -> tuple[FloatArray, float]:
    """The posterior probability of each single-winner answer and of "no preference".

    For gaits with posterior utility ``mean (n,)``, ``cov (n, n)`` [utility] and the probit
    link's noise ``c_p`` [utility]: ``P(i > j) = Phi((mu_i - mu_j) / sqrt(var(U_i - U_j) +
    2 c_p^2))`` (the predictive probability of the learner's likelihood); "no preference" is the
    probability that every pairwise difference lies within ``+-c_p`` (a difference the operator
    cannot feel), the product over the pairs; the single winners share the rest in proportion
    to ``prod_j P(i > j)``.

    Returns:
        ``p_win (n,)`` and ``p_none``; together they sum to 1.
    """
    mu = np.asarray(mean, dtype=float)
    S = np.asarray(cov, dtype=float)
    n = mu.size
    c = float(preference_noise)
    score = np.ones(n)
    p_none = 1.0
    for i, j in combinations(range(n), 2):
        d = mu[i] - mu[j]
        var = max(S[i, i] + S[j, j] - 2.0 * S[i, j], 0.0)
        p_ij = float(ndtr(d / np.sqrt(var + 2.0 * c**2)))
        score[i] *= p_ij
        score[j] *= 1.0 - p_ij
        sd = max(np.sqrt(var), 1e-12)
        p_none *= float(ndtr((c - d) / sd) - ndtr((-c - d) / sd))
    total = float(np.sum(score))
    p_win = score / total if total > 0.0 else np.full(n, 1.0 / n)
    return (1.0 - p_none) * p_win, p_none


def possible_answers(learner: LineCoSparNLP, actions: Sequence[Sequence[float]], *,
                     walks: Sequence[int], failed: Sequence[int],
                     solve_failed: Sequence[int] = (), timed_out: Sequence[int] = (),
                     ) -> list[PossibleAnswer]:
    """Every answer to the batch ``actions`` (the learner's pending batch) whose gaits ``walks``
    walk and ``failed`` failed, likeliest first, each with the learner's next batch after it.

    ``learner`` is only read (each answer is told to a copy).
    """
    walks, failed = list(walks), list(failed)
    unwalked = {"solve_failed": list(solve_failed), "timed_out": list(timed_out)}
    Ties = list[tuple[int, int]] | None
    feedback: list[tuple[str, list[tuple[int, int]], Ties, float]]
    if len(walks) < 2:
        feedback = [("automatic", [], [], 1.0)]
    else:
        mean, cov = learner.predict([actions[i] for i in walks])
        p_win, p_none = answer_probabilities(
            mean, cov, preference_noise=learner.config.preference_noise)
        feedback = [
            (slot_label(w), [(w, l) for l in walks if l != w], None, float(p))
            for w, p in zip(walks, p_win, strict=True)
        ]
        feedback.append(("none", [], list(combinations(walks, 2)), p_none))
    state = learner.state_dict()
    out = []
    for label, prefs, ties, prob in feedback:
        clone = LineCoSparNLP.from_state(state)
        clone.tell(prefs, failed=failed, ties=ties, **unwalked)
        out.append(PossibleAnswer(
            label=label, prefs=prefs, failed=failed, ties=ties, probability=prob, **unwalked,
            next_batch=[[float(v) for v in a] for a in clone.ask()],
        ))
    return sorted(out, key=lambda a: -a.probability)


def presolve_order(answers: Sequence[PossibleAnswer]) -> list[list[float]]:
    """The distinct actions of the answers' next batches in submission order.

    Gait ``k`` (batch index) of an answer of probability ``p`` has the priority ``p / (k + 1)``
    (an action several answers share takes its highest): the first gaits of the likeliest
    answers go first, and the second gait of a likely answer goes before the first gait of a
    far less likely one. On equal priorities the earlier gait goes first, then the answers'
    order.
    """
    best: dict[ActionKey, tuple[float, int, int, list[float]]] = {}
    for j, ans in enumerate(answers):
        for k, action in enumerate(ans.next_batch):
            key = _action_key(action)
            prio = ans.probability / (k + 1)
            if key not in best or prio > best[key][0]:
                best[key] = (prio, k, j, list(action))
    return [v[3] for v in sorted(best.values(), key=lambda v: (-v[0], v[1], v[2]))]


def certification_of(result: GaitResult | None) -> tuple[bool, list[str]]:
    """Whether ``result`` is a certified gait, and the reasons when it is not."""
    if result is None:
        return False, ["no result"]
    cert = result.certificate
    if cert is None:
        return False, ["no certificate (solved with SolverOptions.certify=False or not converged)"]
    return cert.certified and result.success, list(cert.failures)


def _converged(result: GaitResult) -> bool:
    """A gait to run: a success, or a converged solve that failed its certificate."""
    return result.success or result.status == UNCERTIFIED_STATUS


def _fell(t: TrialRecord) -> bool:
    """A gait that ran on the robot and did not walk (fell, aborted): it loses to every walking
    gait of its batch."""
    return t.summary is not None and not t.summary.walked


def outcomes_of(trials: Sequence[TrialRecord]) -> dict[str, list[int]]:
    """What the batch's gaits that did not walk tell the learner (:meth:`LineCoSparNLP.tell`'s
    keywords): ``failed``, the gaits that fell (each loses to every walking gait: the operator
    saw it); ``solve_failed``, the genuine solve failures, uncertified gaits included (no
    comparison, the action joins the learner's known-infeasible set); ``timed_out``, the gaits
    with no evidence either way (a solve out of time, a gait never run: refused, no answer)."""
    out: dict[str, list[int]] = {"failed": [], "solve_failed": [], "timed_out": []}
    for i, t in enumerate(trials):
        if _fell(t):
            out["failed"].append(i)
        elif t.solve_status == "failed":
            out["timed_out" if t.solve_timed_out else "solve_failed"].append(i)
        elif not t.walked:
            out["timed_out"].append(i)
    return out


_FIXES = {
    "experiment_id": "set experiment_id to the experiment's id (letters, digits, '.', '-', '_')",
    "iteration": "set iteration to the 'iteration' of the state message awaiting a preference "
                 "(a JSON integer, not a string or boolean)",
    "pairs": "send pairs as a list of {\"winner\": \"A\", \"loser\": \"B\"} with slot letters",
    "no_preference": "send no_preference=true (a JSON boolean, and no pairs) when neither gait "
                     "is better",
    "schema_name": "set schema_name to 'gaitpref.preference' (or 'gaitpref.undo', "
                   "'gaitpref.label', 'gaitpref.suggestion')",
    "schema_version": "set schema_version to 1 (a JSON integer)",
    "message_id": "give a unique message_id (1..128 characters) or leave it out",
    "reason": "shorten the reason to at most 500 characters",
    "operator": "shorten the operator name to at most 128 characters",
    "slot": "set slot to the slot letter (A, B, ...) of a gait that walked",
    "level": "set level to an integer from 1 (bad) to 5 (good)",
    "dimension": "set dimension to an action parameter's name (e.g. velocity_mps)",
    "direction": "set direction to 1 (more) or -1 (less), a JSON integer",
}

#: Bytes of a rejected payload kept in the experiment's log (the rest is dropped; its length is
#: stored), so a flood of large rejected messages cannot grow the store.
MAX_STORED_PAYLOAD_BYTES = 1024


def _stored_excerpt(payload: bytes) -> str:
    """The head of ``payload`` as text of at most :data:`MAX_STORED_PAYLOAD_BYTES` UTF-8 bytes
    (invalid UTF-8 replaced by U+FFFD; a character cut at the end is dropped)."""
    text = payload[:MAX_STORED_PAYLOAD_BYTES].decode("utf-8", errors="replace")
    return text.encode()[:MAX_STORED_PAYLOAD_BYTES].decode("utf-8", errors="ignore")


#: Largest preference payload parsed (bytes): 325 pairs and a 500-character reason fit with room
#: to spare; a bigger one is answered with an error naming this cap, unparsed.
MAX_PREFERENCE_BYTES = 16 * 1024
#: Deepest ``[``/``{`` nesting parsed (a preference needs 3): checked before any JSON parser
#: runs, so no payload can reach a parser's recursion limit.
MAX_PREFERENCE_DEPTH = 32


def _json_depth(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` in ``text`` outside JSON strings (a linear scan;
    malformed text gets a depth too: the parser rejects it afterwards)."""
    depth = deepest = 0
    in_str = escaped = False
    for ch in text:
        if in_str:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth = max(depth - 1, 0)
    return deepest


def _precheck(payload: bytes) -> str:
    """``payload`` as text once its size, encoding and nesting are parseable; else raise
    :class:`PreferenceRejectedError` naming the cap."""
    if len(payload) > MAX_PREFERENCE_BYTES:
        raise PreferenceRejectedError(
            "payload", f"is {len(payload)} bytes, over the cap of {MAX_PREFERENCE_BYTES} bytes "
            "(MAX_PREFERENCE_BYTES)", f"send one preference of at most {MAX_PREFERENCE_BYTES} "
            "bytes (a typical preference is under 1 kB)")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise PreferenceRejectedError(
            "payload", f"is not UTF-8 JSON (byte 0x{payload[exc.start]:02x} at offset "
            f"{exc.start} is not UTF-8)",
            "send the JSON as UTF-8 text") from None
    depth = _json_depth(text)
    if depth > MAX_PREFERENCE_DEPTH:
        raise PreferenceRejectedError(
            "payload", f"nests {depth} levels deep, over the cap of {MAX_PREFERENCE_DEPTH} "
            "(MAX_PREFERENCE_DEPTH)", "send one flat gaitpref.preference object (it nests 3 "
            "levels: object, pairs list, pair)")
    return text


def _tell_op(iteration: int, told: ToldFeedback) -> TellOp:
    """The replayable ``tell`` of an iteration's recorded feedback."""
    return TellOp(iteration, [(w, l) for w, l in told.prefs], told.failed,
                  None if told.ties is None else [(a, b) for a, b in told.ties],
                  solve_failed=told.solve_failed, timed_out=told.timed_out)


def _ops_before(rec: ExperimentRecord, j: int) -> list[LearnerOp]:
    """The learner's op log up to awaiting iteration ``j``'s answer: ask and tell of each
    iteration before ``j`` (all told), then ask for ``j``'s batch."""
    ops: list[LearnerOp] = []
    for it in rec.iterations[:j]:
        told = it.told
        if told is None:
            raise PreferenceRejectedError(
                f"iterations[{it.iteration}].told", "is missing in the record",
                "undo only in a record whose earlier iterations were told")
        ops.append(AskOp(it.iteration, it.actions))
        ops.append(_tell_op(it.iteration, told))
    ops.append(AskOp(j, rec.iterations[j].actions))
    return ops


def _undo_of(rec: ExperimentRecord, message_id: str) -> UndoEntry | None:
    """The undo that took back the answer ``message_id`` (None: not undone)."""
    return next((u for u in rec.undos if u.undone_message_id == message_id), None)


def _conflicting(rec: ExperimentRecord, pref: Preference) -> bool:
    """Whether an applied message with ``pref``'s id carried other content (its sent time
    aside). A record that did not keep that message (older records) treats it as the same."""
    for it in rec.iterations:
        old = it.preference
        if old is not None and old.message_id == pref.message_id:
            return _canonical(old) != _canonical(pref)
    return False


def _canonical(pref: Preference) -> dict[str, Any]:
    return pref.model_dump(mode="json", exclude={"sent_at_unix_s"})


def _parse_preference(payload: bytes) -> Preference:
    """Parse a preference payload; raise :class:`PreferenceRejectedError` naming the field."""
    msg = _parse_message(payload, only_preference=True)
    assert isinstance(msg, Preference)
    return msg


#: Messages accepted on the preference keys besides :class:`Preference`, by ``schema_name``.
OperatorMessage = Preference | Undo | Label | Suggestion
_OTHER_MESSAGES: dict[str, type[Undo] | type[Label] | type[Suggestion]] = {
    "gaitpref.undo": Undo, "gaitpref.label": Label, "gaitpref.suggestion": Suggestion}


def _schema_name_of(text: str) -> str | None:
    import json

    try:
        data = json.loads(text)
    except (ValueError, RecursionError):
        return None
    name = data.get("schema_name") if isinstance(data, dict) else None
    return name if isinstance(name, str) else None


def _parse_message(payload: bytes, *, only_preference: bool = False) -> OperatorMessage:
    """Parse a message of the preference key (dispatched on ``schema_name``); raise
    :class:`PreferenceRejectedError` naming the field."""
    text = _precheck(payload)
    model: type[OperatorMessage] = Preference
    if not only_preference:
        model = _OTHER_MESSAGES.get(_schema_name_of(text) or "", Preference)
    try:
        return model.model_validate_json(text)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = [str(p) for p in err.get("loc", ())]
        field = ""
        for part in loc:
            field += f"[{part}]" if part.isdigit() else (f".{part}" if field else part)
        msg = str(err.get("msg", "invalid"))
        if err.get("type") == "json_invalid":
            raise PreferenceRejectedError(
                "payload", f"is not JSON ({msg})", "send one JSON object (a gaitpref.preference)"
            ) from None
        if not field:
            field = "pairs" if "pairs" in msg or "no answer" in msg else "payload"
            if "compares slot" in msg:
                field = "pairs"
        head = loc[0] if loc else field.split(".")[0].split("[")[0]
        fix = _FIXES.get(head, "send a gaitpref.preference v1 message (shared/schemas/"
                               "experiment.py; gaitpref experiment schemas)")
        if err.get("type") == "extra_forbidden":
            fix = f"remove {field} (a {model.__name__.lower()} message v1 has no such field)"
        got = err.get("input")
        problem = msg if field == "payload" or got is None or isinstance(got, dict) else (
            f"{msg} (got {got!r:.60})"
        )
        raise PreferenceRejectedError(field, problem, fix) from None


def _salvage_ids(payload: bytes) -> tuple[str | None, int | None]:
    """Message id and iteration of a rejected payload, where readable (for the ack)."""
    import json

    try:
        data = json.loads(_precheck(payload))
    except (ValueError, RecursionError):  # a rejected precheck is an InputError (ValueError)
        return None, None
    if not isinstance(data, dict):
        return None, None
    mid = data.get("message_id")
    it = data.get("iteration")
    return (
        mid if isinstance(mid, str) and 0 < len(mid) <= 128 else None,
        it if isinstance(it, int) and not isinstance(it, bool) else None,
    )
