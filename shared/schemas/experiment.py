"""Wire and storage schemas of a preference experiment (the learner's experiment service).

Key expressions (all JSON, see :mod:`shared.keys`), for an experiment ``<id>``:

* ``gaitpref/experiments/<id>/state`` -- service -> anyone: :class:`ExperimentState`, published
  on every change (what is being solved or run, and, in phase ``awaiting_preference``, which
  gaits to judge). The same key is a queryable: a ``get`` returns the current state.
* ``gaitpref/experiments/<id>/preference`` -- any client -> service: :class:`Preference`.
* ``gaitpref/experiments/<id>/ack`` -- service -> clients: :class:`PreferenceAck`, one per
  preference message (accepted, duplicate or rejected with the field and the fix).
* ``gaitpref/experiments/<id>/errors`` -- service -> anyone: :class:`ExperimentError` for every
  rejected message.

Gaits of one iteration are named by *slot*: ``A``, ``B``, ... in the order of the learner's
batch (``A`` = batch index 0). A preference is a list of ``(winner, loser)`` slot pairs, or
``no_preference``. Example (iteration 3, gait B preferred to gait A)::

    {"schema_name": "gaitpref.preference", "schema_version": 1, "experiment_id": "exp1",
     "iteration": 3, "pairs": [{"winner": "B", "loser": "A"}], "reason": "smoother",
     "message_id": "3b1f..."}

The service keeps one :class:`ExperimentRecord` per experiment in Redis (key
``gaitpref:experiment:<id>``), rewritten atomically after every change: the learner's JSON state,
every batch with the gait ids of its solves and the trial summaries, every preference and ``a*``
after every iteration.
"""

from __future__ import annotations

import string
import uuid
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from shared.schemas.bridge import (
    MAX_REASON_CHARS,
    MAX_TRIAL_STEPS,
    PayloadExcerpt,
    Reason,
    TrialSummary,
)

EXPERIMENT_SCHEMA_VERSION = 1

#: One key-expression chunk: letters, digits, ``-``, ``_``, ``.``.
ExperimentId = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]
#: ``A``, ``B``, ... (batch index 0, 1, ...).
SlotLabel = Annotated[str, Field(pattern=r"^[A-Z]$")]
MessageId = Annotated[str, Field(min_length=1, max_length=128)]
Action = Annotated[list[float], Field(min_length=1, max_length=32)]

SLOT_LABELS = string.ascii_uppercase


def slot_label(index: int) -> str:
    """``0 -> "A"``, ``1 -> "B"``, ... (at most 26 gaits per batch)."""
    return SLOT_LABELS[index]


def slot_index(label: str) -> int:
    """``"A" -> 0``, ``"B" -> 1``, ..."""
    return SLOT_LABELS.index(label)


def _new_message_id() -> str:
    return uuid.uuid4().hex


# ---- messages ---------------------------------------------------------------------------------


class PreferencePair(BaseModel):
    """One comparison: the gait in slot ``winner`` was preferred to the gait in ``loser``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    winner: SlotLabel
    loser: SlotLabel


class Preference(BaseModel):
    """client -> service: the operator's judgement of one iteration's gaits.

    Exactly one of ``pairs`` (non-empty) or ``no_preference = true``. ``message_id`` identifies
    the message: sending the same message again is acknowledged as a duplicate and changes
    nothing; reusing its id for other content (its ``sent_at_unix_s`` aside) is refused as a
    conflict on ``message_id``.
    """

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.preference"] = "gaitpref.preference"
    #: Strict fields (here and below): a JSON ``true`` or ``"3"`` is no integer and ``"yes"`` no
    #: boolean (lax coercion would turn a client's bug into an answer).
    schema_version: Literal[1] = 1
    experiment_id: ExperimentId
    iteration: Annotated[int, Field(ge=0, strict=True)]
    pairs: list[PreferencePair] = Field(default_factory=list, max_length=325)
    no_preference: Annotated[bool, Field(strict=True)] = False
    reason: Reason = ""
    operator: Annotated[str, Field(max_length=128)] = ""
    message_id: MessageId = Field(default_factory=_new_message_id)
    sent_at_unix_s: float | None = None

    @field_validator("schema_version", mode="before")
    @classmethod
    def _version_not_bool(cls, v: object) -> object:
        if isinstance(v, bool):  # Literal[1] would take true (True == 1)
            raise ValueError("Input should be 1 (a JSON integer, not a boolean)")
        return v

    @model_validator(mode="after")
    def _one_answer(self) -> Preference:
        if self.no_preference and self.pairs:
            raise ValueError(
                "pairs and no_preference are both set: send either pairs or no_preference=true"
            )
        if not self.no_preference and not self.pairs:
            raise ValueError(
                "no answer: send pairs=[{winner, loser}, ...] or no_preference=true"
            )
        for k, p in enumerate(self.pairs):
            if p.winner == p.loser:
                raise ValueError(f"pairs[{k}] compares slot {p.winner} with itself")
        return self


class Undo(BaseModel):
    """client -> service: undo the last operator answer of the experiment.

    Sent on the same key as a :class:`Preference` (the operator's own ``preference/<operator>``
    key, or the experiment's ``preference`` key); the service dispatches on ``schema_name``.
    The undone answer and this undo both stay in the record (:class:`UndoEntry`); the learner
    is rebuilt exactly as a replay of the log without the undone answer. Undoing iteration
    ``k``'s answer when iteration ``k + 1`` was proposed already archives ``k + 1``
    (:class:`ArchivedIteration`: its gaits and trials stay in the record, its solves and
    pre-solves are cancelled) and iteration ``k`` awaits its answer again. Refused while a
    gait of a later iteration is on the robot (send it again once that trial has ended).
    ``message_id`` makes it idempotent like a preference's.
    """

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.undo"] = "gaitpref.undo"
    schema_version: Literal[1] = 1
    experiment_id: ExperimentId
    #: Guard: the iteration whose answer the operator means to undo (None: the last answer,
    #: whichever iteration it was). Another one is refused, naming the last answered one.
    iteration: Annotated[int, Field(ge=0, strict=True)] | None = None
    reason: Reason = ""
    operator: Annotated[str, Field(max_length=128)] = ""
    message_id: MessageId = Field(default_factory=_new_message_id)
    sent_at_unix_s: float | None = None

    @field_validator("schema_version", mode="before")
    @classmethod
    def _version_not_bool(cls, v: object) -> object:
        if isinstance(v, bool):
            raise ValueError("Input should be 1 (a JSON integer, not a boolean)")
        return v


#: Ratings of the operator's ordinal scale: 1 (bad) .. 5 (good).
LABEL_LEVELS = 5


class Label(BaseModel):
    """client -> service: an ordinal rating (1 bad .. 5 good) of one gait that walked.

    The gait is named by its iteration (the current one, or the last one told) and slot; the
    learner adds the rating with an ordinal-probit likelihood (learned thresholds). Sent on
    the preference key like a :class:`Preference` (dispatched on ``schema_name``).
    """

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.label"] = "gaitpref.label"
    schema_version: Literal[1] = 1
    experiment_id: ExperimentId
    iteration: Annotated[int, Field(ge=0, strict=True)]
    slot: SlotLabel
    level: Annotated[int, Field(ge=1, le=LABEL_LEVELS, strict=True)]
    reason: Reason = ""
    operator: Annotated[str, Field(max_length=128)] = ""
    message_id: MessageId = Field(default_factory=_new_message_id)
    sent_at_unix_s: float | None = None

    @field_validator("schema_version", mode="before")
    @classmethod
    def _version_not_bool(cls, v: object) -> object:
        if isinstance(v, bool):
            raise ValueError("Input should be 1 (a JSON integer, not a boolean)")
        return v


class Suggestion(BaseModel):
    """client -> service: a coactive suggestion on one gait that walked ("a bit faster").

    ``dimension`` names an action parameter (``ActionSpace.names``), ``direction`` is +1 (more)
    or -1 (less): the learner takes it as a preference for the neighbour one grid step that way
    (inside the space) over the walked gait. Sent on the preference key (``schema_name``).
    """

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.suggestion"] = "gaitpref.suggestion"
    schema_version: Literal[1] = 1
    experiment_id: ExperimentId
    iteration: Annotated[int, Field(ge=0, strict=True)]
    slot: SlotLabel
    dimension: Annotated[str, Field(min_length=1, max_length=64)]
    #: +1 (more of ``dimension``) or -1 (less).
    direction: Annotated[int, Field(ge=-1, le=1, strict=True)]
    reason: Reason = ""
    operator: Annotated[str, Field(max_length=128)] = ""
    message_id: MessageId = Field(default_factory=_new_message_id)
    sent_at_unix_s: float | None = None

    @field_validator("schema_version", mode="before")
    @classmethod
    def _version_not_bool(cls, v: object) -> object:
        if isinstance(v, bool):
            raise ValueError("Input should be 1 (a JSON integer, not a boolean)")
        return v

    @field_validator("direction")
    @classmethod
    def _plus_or_minus_one(cls, v: int) -> int:
        if v == 0:
            raise ValueError("Input should be 1 (more) or -1 (less), not 0")
        return v


class ExperimentError(BaseModel):
    """service -> anyone: a rejected message; ``field`` is the offending field, ``fix`` what
    to send instead."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.experiment_error"] = "gaitpref.experiment_error"
    schema_version: Literal[1] = 1
    experiment_id: str
    key_expr: str
    field: Annotated[str, Field(max_length=MAX_REASON_CHARS)]
    problem: Reason
    fix: Reason
    message_id: str | None = None
    #: The first bytes of the offending payload (repr), for the log.
    payload_excerpt: PayloadExcerpt = ""
    t_unix_s: float


class PreferenceAck(BaseModel):
    """service -> clients: the answer to one :class:`Preference` message."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.preference_ack"] = "gaitpref.preference_ack"
    schema_version: Literal[1] = 1
    experiment_id: str
    #: The message's id (None if the payload was unreadable).
    message_id: str | None
    iteration: int | None
    accepted: bool
    #: The same message was already applied (nothing changed).
    duplicate: bool = False
    error: ExperimentError | None = None
    #: ``a*`` after this preference was told (accepted messages).
    a_star: Action | None = None
    t_unix_s: float


SlotStatus = Literal[
    "solving", "solve_failed", "ready", "running", "walked", "fell", "refused", "not_run"
]
ExperimentPhase = Literal[
    "proposing", "solving", "running", "awaiting_preference", "finished", "stopped"
]


class SlotState(BaseModel):
    """One gait of the current iteration, as shown to the operator."""

    model_config = ConfigDict(extra="forbid")

    slot: SlotLabel
    action: Action
    status: SlotStatus
    trial_id: str | None = None
    gait_id: str | None = None
    #: Why the solve failed, the bridge refused, or the trial did not walk.
    reason: str = ""
    steps_taken: int | None = None
    mean_forward_velocity_mps: float | None = None
    mcot: float | None = None
    walked: bool | None = None
    tracking_error_rms_rad: float | None = None
    peak_impact_velocity_mps: float | None = None
    #: The gait's certificate verdict (None: none, e.g. SolverOptions.certify=False) and why not.
    certified: bool | None = None
    certificate_failures: list[str] = Field(default_factory=list)


class ExperimentState(BaseModel):
    """service -> anyone: what the experiment is doing; in ``awaiting_preference`` the prompt.

    ``judge`` lists the slots the operator compares (the gaits that walked); failed gaits are
    handled by the learner's failed-gait policy and need no answer.
    """

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.experiment_state"] = "gaitpref.experiment_state"
    schema_version: Literal[1] = 1
    experiment_id: str
    iteration: int
    phase: ExperimentPhase
    slots: list[SlotState]
    judge: list[SlotLabel] = Field(default_factory=list)
    #: Key expression to publish the :class:`Preference` on.
    preference_key: str
    iterations_done: int
    max_iterations: int | None = None
    a_star: Action | None = None
    a_star_history: list[Action] = Field(default_factory=list)
    message: str = ""
    t_unix_s: float


# ---- storage ----------------------------------------------------------------------------------


#: The longest step a solved gait takes [s] (the solver's ``SolverOptions.step_time_bounds_s``
#: upper bound).
MAX_STEP_TIME_S = 1.4
#: From the gait command to the first step [s]: load, ``accepted``, ``start`` (the bridge's
#: ``start_timeout_s`` for the first telemetry frame is 2 s).
TRIAL_STARTUP_S = 2.0
#: The default trial timeout is this many times the longest trial ...
TRIAL_TIMEOUT_FACTOR = 3.0
#: ... and at least this [s] (a loaded machine runs the simulator slower than real time).
MIN_TRIAL_TIMEOUT_S = 60.0


class ExperimentConfig(BaseModel):
    """How an experiment runs (stored with it; a resumed service keeps it)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_per_iteration: Annotated[int, Field(ge=2, le=26)] = 2
    random_seed: int = 0
    #: ``default`` = ours (:class:`LearnerConfig()`), ``paper`` = the paper's algorithm.
    learner: Literal["default", "paper"] = "default"
    robot_id: Annotated[str, Field(min_length=1, max_length=64)] = "amber3m-sim"
    #: Steps of each trial on the robot (at most a gait command's ``MAX_TRIAL_STEPS``, 2000).
    trial_steps: Annotated[int, Field(ge=1, le=MAX_TRIAL_STEPS)] = 10
    #: Stop after this many told iterations (None = run until stopped).
    max_iterations: Annotated[int, Field(ge=1)] | None = None
    #: Longest wait for one batch of solves [s]; unfinished solves count as failed.
    solve_timeout_s: Annotated[float, Field(gt=0)] = 600.0
    #: Longest wait for one trial's summary [s]; None = :attr:`trial_timeout_limit_s`, a few
    #: times the longest such trial. Only a hung bridge or robot ever waits it out: a lost
    #: link (their liveliness tokens gone) aborts the trial at once, and it is retried.
    trial_timeout_s: Annotated[float, Field(gt=0)] | None = None
    #: Attempts of a trial whose bridge does not answer before it counts as not run.
    trial_attempts: Annotated[int, Field(ge=1, le=10)] = 3
    #: Pre-solve the learner's next batch of every possible answer (each single winner and "no
    #: preference", or the automatic answer when fewer than two gaits walk) as speculative,
    #: low-priority solves, from the moment the current batch is solved; the losers are
    #: cancelled once the answer is known, so the next gaits are ready when it arrives.
    presolve_next: bool = True
    #: Operator override: also send gaits that failed their certificate (or carry none, solved
    #: with ``SolverOptions.certify=False``) to the robot. Off: only certified gaits are run.
    #: Needs ``uncertified_override_by``; every gait sent under it is logged and recorded
    #: (``TrialRecord.uncertified_override_by``, ``certificate_failures``).
    allow_uncertified_gaits: bool = False
    #: Who allowed uncertified gaits (an operator's name), required with the override.
    uncertified_override_by: Annotated[str, Field(min_length=1, max_length=128)] | None = None

    @property
    def trial_timeout_limit_s(self) -> float:
        """The trial timeout in force [s]: ``trial_timeout_s``, or by default
        ``max(MIN_TRIAL_TIMEOUT_S, TRIAL_TIMEOUT_FACTOR * (trial_steps * MAX_STEP_TIME_S +
        TRIAL_STARTUP_S))``: 60 s for the default 10 steps (whose longest trial, 10 steps of
        1.4 s and 2 s to load and start, takes 16 s; 5 to 7 s is typical)."""
        if self.trial_timeout_s is not None:
            return self.trial_timeout_s
        longest_s = self.trial_steps * MAX_STEP_TIME_S + TRIAL_STARTUP_S
        return max(MIN_TRIAL_TIMEOUT_S, TRIAL_TIMEOUT_FACTOR * longest_s)

    @model_validator(mode="after")
    def _override_is_signed(self) -> ExperimentConfig:
        if self.allow_uncertified_gaits and not self.uncertified_override_by:
            raise ValueError(
                "allow_uncertified_gaits needs uncertified_override_by: name the operator who "
                "allows gaits without a passed certificate on the robot"
            )
        return self


SolveStatus = Literal["pending", "solved", "failed"]
IterationPhase = Literal["solving", "running", "awaiting_preference", "told"]


AbortKind = Literal["link_lost", "never_started", "unknown_to_bridge", "refused_busy"]


class AbortedAttempt(BaseModel):
    """One attempt of a trial given up (not a data point: the gait is run again)."""

    model_config = ConfigDict(extra="forbid")

    trial_id: str
    #: ``link_lost``: the bridge's or robot's liveliness token disappeared while it ran;
    #: ``never_started``: a restarted service found it accepted but not started;
    #: ``unknown_to_bridge``: a restarted service found the bridge does not know it;
    #: ``refused_busy``: refused while the service's own earlier attempt ran (adopted instead).
    kind: AbortKind
    reason: Reason
    #: When the loss was seen (``link_lost``) [s since the epoch].
    lost_at_unix_s: float | None = None
    #: When the abort was stored [s since the epoch].
    aborted_at_unix_s: float


class TrialRecord(BaseModel):
    """One gait of one iteration: its solve and its trial."""

    model_config = ConfigDict(extra="forbid")

    slot: SlotLabel
    action: Action
    #: Gait cache id of the solve (``GaitCache`` key), set once solved.
    gait_id: str | None = None
    solve_status: SolveStatus = "pending"
    solve_message: str = ""
    #: The solve failed only for lack of time (:func:`shared.schemas.gait.solve_timed_out`):
    #: no data point against the action (told to the learner as ``timed_out``).
    solve_timed_out: bool = False
    solve_wall_time_s: float | None = None
    solve_cache_hit: bool | None = None
    mcot_planned: float | None = None
    #: The solved gait passed its certificate (None: not solved yet or not converged).
    certified: bool | None = None
    #: Why the gait is uncertified (the certificate's failures; empty when it passed).
    certificate_failures: list[str] = Field(default_factory=list)
    #: Sent to the robot uncertified under this operator's override
    #: (``ExperimentConfig.uncertified_override_by``); None: not sent uncertified.
    uncertified_override_by: str | None = None
    trial_id: str | None = None
    trial_attempts: int = 0
    #: The bridge refused the gait (with the reason) or did not answer.
    not_run_reason: str = ""
    summary: TrialSummary | None = None
    #: The gait came from a pre-solve (a speculative solve submitted before the previous
    #: iteration's answer was known), not from a solve submitted after it.
    presolved: bool = False
    #: When the service had the finished solve [s since the epoch]; for a pre-solve, when the
    #: pre-solve finished (possibly before the answer). None: not solved yet (or an old record).
    solved_at_unix_s: float | None = None
    #: When this gait's command was handed to the robot client (first attempt) [s since the
    #: epoch].
    command_at_unix_s: float | None = None
    #: Attempts given up and retried (the link lost mid-trial, a trial left by a restarted
    #: service that the bridge never started or does not know), oldest first; each with why.
    #: ``trial_id`` is the attempt in flight or the last one run.
    aborted_attempts: list[AbortedAttempt] = Field(default_factory=list)

    @property
    def trial_done(self) -> bool:
        """Nothing more to do for this gait in this iteration."""
        return (
            self.solve_status == "failed" or self.summary is not None or bool(self.not_run_reason)
        )

    @property
    def walked(self) -> bool:
        return self.summary is not None and self.summary.walked

    @property
    def status(self) -> SlotStatus:
        if self.solve_status == "pending":
            return "solving"
        if self.solve_status == "failed":
            return "solve_failed"
        if self.summary is not None:
            return "walked" if self.summary.walked else "fell"
        if self.not_run_reason:
            return "refused"
        return "running" if self.trial_attempts else "ready"


class ToldFeedback(BaseModel):
    """What was told to the learner for one iteration (batch indices)."""

    model_config = ConfigDict(extra="forbid")

    prefs: list[tuple[int, int]]
    #: Gaits that fell or were aborted on the robot (each loses to every walking gait); in
    #: records written before ``solve_failed`` existed, failed solves too.
    failed: list[int]
    ties: list[tuple[int, int]] | None
    #: True when no operator answer was needed (fewer than two gaits walked).
    automatic: bool
    #: Gaits whose solve genuinely failed (no comparison; the learner's known-infeasible set).
    solve_failed: list[int] = Field(default_factory=list)
    #: Gaits with no evidence either way (a solve out of time, a gait never run).
    timed_out: list[int] = Field(default_factory=list)


class IterationRecord(BaseModel):
    """One iteration: the learner's batch, its gaits and trials, the preference, ``a*``."""

    model_config = ConfigDict(extra="forbid")

    iteration: int
    phase: IterationPhase = "solving"
    trials: list[TrialRecord]
    proposed_at_unix_s: float
    awaiting_since_unix_s: float | None = None
    told_at_unix_s: float | None = None
    preference: Preference | None = None
    told: ToldFeedback | None = None
    #: ``a*`` after this iteration was told.
    a_star: Action | None = None
    #: Posterior mean utility of ``a*`` after this iteration.
    a_star_mean: float | None = None
    #: When the operator's accepted preference arrived at the service [s since the epoch].
    preference_received_at_unix_s: float | None = None
    #: When this batch's first gait command was handed to the robot client [s since the epoch]
    #: (for the iteration after an answer: the end of the operator's wait).
    first_command_at_unix_s: float | None = None
    #: When every gait of this batch had finished solving (solved or failed: the last solve's
    #: end, before the answer for a batch pre-solved in full) [s since the epoch].
    batch_ready_at_unix_s: float | None = None

    @property
    def actions(self) -> list[list[float]]:
        return [t.action for t in self.trials]

    @property
    def presolve_hits(self) -> int:
        """Gaits of this batch served by a pre-solve."""
        return sum(1 for t in self.trials if t.presolved)


class Turnaround(BaseModel):
    """One operator answer and the wait that followed it (see
    :meth:`ExperimentRecord.turnarounds`)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    #: The answered iteration (the next batch is ``iteration + 1``).
    iteration: int
    #: From the answer's arrival to the next batch's first gait command [s].
    to_first_command_s: float
    #: From the answer's arrival to the whole next batch solved [s] (negative: before it).
    to_batch_ready_s: float | None
    #: Every gait of the next batch came from a pre-solve that had finished before the answer.
    fully_presolved: bool


class FeedbackEntry(BaseModel):
    """One applied :class:`Label` or :class:`Suggestion` (kept after an undo, marked)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["label", "suggestion"]
    message_id: str
    operator: str = ""
    reason: str = ""
    received_at_unix_s: float
    iteration: int
    slot: SlotLabel
    #: The walked gait's action [raw units].
    action: Action
    level: int | None = None
    dimension: str | None = None
    direction: int | None = None
    #: The suggested neighbour (one grid step along ``dimension``) [raw units].
    neighbour: Action | None = None
    #: The :class:`Undo` that took it back (None: in force).
    undone_by: str | None = None


LearnerOpKind = Literal["ask", "tell", "label", "suggest"]


class LearnerOpRecord(BaseModel):
    """One operation of the learner's ordered log (what an undo replays): ``ask``/``tell`` of
    ``iteration`` (the batch and the feedback are in its :class:`IterationRecord`), or a
    ``label``/``suggest`` (its :class:`FeedbackEntry`, by ``message_id``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    op: LearnerOpKind
    iteration: int
    message_id: str | None = None


class ArchivedIteration(BaseModel):
    """An iteration taken off the record's line by an undo (kept for the audit trail)."""

    model_config = ConfigDict(extra="forbid")

    record: IterationRecord
    archived_at_unix_s: float
    #: The :class:`Undo` that archived it.
    undo_message_id: str


class UndoEntry(BaseModel):
    """One applied :class:`Undo`: who undid what, when, and what was archived."""

    model_config = ConfigDict(extra="forbid")

    message_id: str
    operator: str = ""
    reason: str = ""
    received_at_unix_s: float
    #: What was undone (``preference``: an iteration's operator answer; ``label``,
    #: ``suggestion``: a :class:`FeedbackEntry`).
    undone_kind: Literal["preference", "label", "suggestion"] = "preference"
    undone_message_id: str
    undone_iteration: int
    #: The undone answer itself.
    undone_preference: Preference | None = None
    #: The undone iteration's feedback as it was told (``a*`` included).
    undone_told: ToldFeedback | None = None
    undone_a_star: Action | None = None
    #: Later iterations archived by this undo (their numbers).
    archived_iterations: list[int] = Field(default_factory=list)


class ExperimentRecord(BaseModel):
    """Everything about one experiment, as stored in Redis."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.experiment_record"] = "gaitpref.experiment_record"
    schema_version: Literal[1] = 1
    experiment_id: ExperimentId
    config: ExperimentConfig
    #: Incremented by every write (optimistic concurrency in the store).
    revision: int = 0
    status: Literal["running", "finished", "stopped"] = "running"
    created_at_unix_s: float
    updated_at_unix_s: float
    #: :meth:`LineCoSparNLP.state_dict` after the last change (includes the pending batch).
    learner_state: dict[str, Any]
    iterations: list[IterationRecord] = Field(default_factory=list)
    #: ids of every applied :class:`Preference` message (duplicates are recognized).
    applied_message_ids: list[str] = Field(default_factory=list)
    #: The learner's state before any feedback (what an undo replays from; None in older
    #: records: a fresh learner of the stored state's configuration).
    initial_learner_state: dict[str, Any] | None = None
    #: Every applied :class:`Undo`, oldest first.
    undos: list[UndoEntry] = Field(default_factory=list)
    #: Every applied :class:`Label` and :class:`Suggestion`, oldest first.
    feedback: list[FeedbackEntry] = Field(default_factory=list)
    #: The learner's operations in order (None in older records: each iteration's ask then
    #: tell, see :func:`learner_ops`).
    learner_ops: list[LearnerOpRecord] | None = None
    #: Iterations archived by undos, oldest first.
    archived_iterations: list[ArchivedIteration] = Field(default_factory=list)

    @property
    def current(self) -> IterationRecord | None:
        return self.iterations[-1] if self.iterations else None

    @property
    def iterations_done(self) -> int:
        return sum(1 for it in self.iterations if it.phase == "told")

    @property
    def a_star_history(self) -> list[list[float]]:
        return [it.a_star for it in self.iterations if it.a_star is not None]

    def ops(self) -> list[LearnerOpRecord]:
        """The learner's ordered operations (:attr:`learner_ops`, or for an older record each
        iteration's ask and, once told, its tell)."""
        if self.learner_ops is not None:
            return list(self.learner_ops)
        out: list[LearnerOpRecord] = []
        for it in self.iterations:
            out.append(LearnerOpRecord(op="ask", iteration=it.iteration))
            if it.phase == "told":
                out.append(LearnerOpRecord(op="tell", iteration=it.iteration))
        return out

    def turnarounds(self) -> list[Turnaround]:
        """Per operator answer followed by a batch that sent a gait command: how long the
        operator waited for the next gait (iterations without the timestamps, e.g. from an
        older record, are skipped)."""
        out: list[Turnaround] = []
        for a, b in zip(self.iterations, self.iterations[1:], strict=False):
            t0 = a.preference_received_at_unix_s
            if a.preference is None or t0 is None or b.first_command_at_unix_s is None:
                continue
            ready = b.batch_ready_at_unix_s
            full = bool(b.trials) and all(
                t.presolved and t.solved_at_unix_s is not None and t.solved_at_unix_s <= t0
                for t in b.trials
            )
            out.append(Turnaround(
                iteration=a.iteration, to_first_command_s=b.first_command_at_unix_s - t0,
                to_batch_ready_s=None if ready is None else ready - t0, fully_presolved=full,
            ))
        return out


JSON_SCHEMAS: tuple[type[BaseModel], ...] = (
    Preference,
    Undo,
    Label,
    Suggestion,
    PreferenceAck,
    ExperimentError,
    ExperimentState,
    ExperimentRecord,
)
