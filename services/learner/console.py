"""``gaitpref operate --experiment ID``: the operator's full-screen console (Textual).

Just another zenoh client of the documented protocol (README "Protocols"): it watches the
experiment's ``state`` (and queries it once at start), sends :class:`Preference` messages through
:class:`~services.learner.experiment_node.ExperimentClient` and shows every ``ack``; it watches
the robot's ``trial/state``, ``trial/summary``, ``robot/status``, ``errors`` and
``robot/telemetry``, and publishes emergency stops on ``estop``. Under the locked-down router
(:mod:`shared.zenoh_acl`) an ``operator-<name>`` user may do exactly this: observe everything,
publish on ``preference/<name>`` of its experiments and on ``estop``.

Three layers, one direction:

* :class:`ConsoleModel` -- what the console knows (the last state, trial states and summaries,
  the telemetry strip, the feedback lines), fed from zenoh's threads under a lock;
* pure views of it: :func:`slot_rows`, :func:`header_text`, :func:`describe_ack`, and the key
  map :data:`KEYS` with :func:`preference_for` (a key press becomes a command, a command a
  message); no I/O;
* :class:`ConsoleLink` (the zenoh session's subscribers and publishers) and
  :class:`OperatorConsole` (the Textual app: widgets, bindings, a worker thread per answer).

Keys (:data:`KEYS`): ``a``...``p`` prefer that slot to the other gaits to judge, ``=`` no
preference, ``u`` undo the last answer, ``1``...``5`` rate the gait just walked, ``<-``/``->``
suggest it with a bit less/more of the chosen dimension (``tab`` cycles the dimension),
``space`` emergency stop (a priority binding: live whatever has focus), ``?`` help, ``q`` quit.
A new key is one :class:`KeySpec` in :data:`KEYS` and one ``action_<name>`` method.
"""

from __future__ import annotations

import collections
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from shared import keys
from shared.action_space import ActionSpace
from shared.errors import InputError, ServiceUnavailableError
from shared.robot_model import AmberParams
from shared.schemas.bridge import (
    ErrorReport,
    RobotStatus,
    TelemetryBatch,
    TrialState,
    TrialSummary,
    decode_telemetry,
)
from shared.schemas.experiment import (
    ExperimentState,
    Label,
    Preference,
    PreferenceAck,
    PreferencePair,
    SlotState,
    Suggestion,
    Undo,
)

if TYPE_CHECKING:
    import zenoh

#: Points kept in each telemetry sparkline (one per telemetry batch).
STRIP_POINTS = 150
#: Feedback lines kept on screen.
FEEDBACK_LINES = 6
#: Trial states and summaries kept (the oldest dropped: bounded memory).
MAX_TRIALS_KEPT = 64
#: Slots a key can prefer: ``a`` ... ``p`` (``q`` quits; later slots: ``gaitpref prefer``).
SLOT_KEYS = "abcdefghijklmnop"


# ---- keys -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KeySpec:
    """One key of the console: the Textual key name, the action it runs, what the help says."""

    key: str
    action: str
    label: str
    help: str
    #: Shown in the footer.
    show: bool = True
    #: Runs whatever has focus (Textual priority binding).
    priority: bool = False


KEYS: tuple[KeySpec, ...] = (
    *(KeySpec(k, f"prefer('{k.upper()}')", f"prefer {k.upper()}",
              f"prefer gait {k.upper()} to the other gaits to judge", show=k in "ab")
      for k in SLOT_KEYS),
    KeySpec("equals_sign", "no_preference", "no preference", "no preference between the gaits"),
    KeySpec("u", "undo", "undo", "undo the last answer (preference, label or suggestion)"),
    *(KeySpec(str(k), f"label({k})", f"label {k}",
              f"rate the gait just walked {k} (1 bad .. 5 good)", show=k in (1, 5))
      for k in range(1, 6)),
    KeySpec("left", "suggest(-1)", "less", "suggest the gait just walked with a bit less of "
            "the chosen dimension", priority=True),
    KeySpec("right", "suggest(1)", "more", "suggest the gait just walked with a bit more of "
            "the chosen dimension", priority=True),
    KeySpec("tab", "next_dimension", "dimension", "choose the dimension of the suggestions "
            "(cycles through the action parameters)", priority=True),
    KeySpec("space", "estop", "ESTOP", "emergency stop of the robot (always live)",
            priority=True),
    KeySpec("question_mark", "help", "help", "show or hide this help"),
    KeySpec("q", "quit", "quit", "leave the console (the experiment keeps running)"),
)


def help_text(keys_: Sequence[KeySpec] = KEYS) -> str:
    """The help panel: every key and what it does."""
    def shown(spec: KeySpec) -> str:
        return {"equals_sign": "=", "space": "space", "question_mark": "?", "left": "<-",
                "right": "->"}.get(spec.key, spec.key)

    slot_specs = [s for s in keys_ if s.action.startswith("prefer(")]
    label_specs = [s for s in keys_ if s.action.startswith("label(")]
    lines = []
    if slot_specs:
        keys_range = f"{shown(slot_specs[0])} ... {shown(slot_specs[-1])}"
        lines.append(f"  {keys_range:<9}  prefer that slot to every other gait to judge")
    grouped = slot_specs + label_specs
    for s in keys_:
        if s in grouped:
            if label_specs and s is label_specs[0]:
                keys_range = f"{shown(label_specs[0])} ... {shown(label_specs[-1])}"
                lines.append(f"  {keys_range:<9}  rate the gait just walked (1 bad .. 5 good)")
            continue
        lines.append(f"  {shown(s):<9}  {s.help}")
    lines.append("Every answer shows the experiment's acknowledgement or its rejection.")
    return "\n".join(lines)


def preference_for(
    state: ExperimentState | None, winner: str | None, *, operator: str = "",
    reason: str = "operator console",
) -> Preference:
    """The :class:`Preference` a key press sends: ``winner`` preferred to every other gait to
    judge (every other slot when the prompt names none), or no preference (``winner`` None).

    The message is built for the state's iteration and sent even when the experiment is not
    asking (the service then rejects it with its reason, which the console shows).

    Raises:
        InputError: no state received yet, or no other gait to compare ``winner`` with.
    """
    if state is None:
        raise InputError("state", "no state received from the experiment yet",
                         "wait for the experiment service (gaitpref experiment run) to publish")
    if winner is None:
        return Preference(experiment_id=state.experiment_id, iteration=state.iteration,
                          no_preference=True, operator=operator, reason=reason)
    pool = state.judge or [s.slot for s in state.slots]
    losers = [s for s in pool if s != winner]
    if not losers:
        raise InputError("slot", f"gait {winner} has no other gait to be compared with "
                         f"(iteration {state.iteration}, {state.phase})",
                         "wait for the prompt of an iteration with two gaits that walked")
    return Preference(experiment_id=state.experiment_id, iteration=state.iteration,
                      pairs=[PreferencePair(winner=winner, loser=lo) for lo in losers],
                      operator=operator, reason=reason)


_TRIAL_ID = re.compile(r"-i(?P<iteration>\d+)-(?P<slot>[A-Z])-a\d+-[0-9a-f]+$")


def gait_just_walked(model: ConsoleModel) -> tuple[int, str]:
    """``(iteration, slot)`` of the last gait that walked (the newest walked trial summary of
    this experiment, its trial id ``<experiment>-i<iteration>-<slot>-a<n>-<hex>``).

    Raises:
        InputError: no gait of this experiment has walked since the console started.
    """
    with model.lock:
        summaries = list(model.summaries.values())
    for summary in reversed(summaries):
        if not summary.walked or not summary.trial_id.startswith(model.experiment_id + "-"):
            continue
        m = _TRIAL_ID.search(summary.trial_id)
        if m is not None:
            return int(m["iteration"]), m["slot"]
    raise InputError("gait", "no gait has walked since the console started",
                     "rate or suggest after a trial (or use gaitpref label / gaitpref suggest "
                     "with --iteration and --slot)")


def label_for(model: ConsoleModel, level: int, *, operator: str = "",
              reason: str = "operator console") -> Label:
    """The :class:`Label` a digit key sends: ``level`` for the gait just walked."""
    iteration, slot = gait_just_walked(model)
    return Label(experiment_id=model.experiment_id, iteration=iteration, slot=slot,
                 level=level, operator=operator, reason=reason)


def suggestion_for(model: ConsoleModel, direction: int, *, operator: str = "",
                   reason: str = "operator console") -> Suggestion:
    """The :class:`Suggestion` an arrow key sends: the gait just walked, a bit more (+1) or
    less (-1) of the chosen dimension (:attr:`ConsoleModel.dimension`)."""
    iteration, slot = gait_just_walked(model)
    return Suggestion(experiment_id=model.experiment_id, iteration=iteration, slot=slot,
                      dimension=model.dimension_name, direction=direction, operator=operator,
                      reason=reason)


def undo_for(model: ConsoleModel, *, operator: str = "",
             reason: str = "operator console") -> Undo:
    """The :class:`Undo` the ``u`` key sends (the last answer, whichever it is)."""
    return Undo(experiment_id=model.experiment_id, operator=operator, reason=reason)


def describe_ack(ack: PreferenceAck, pref: Preference | Undo | Label | Suggestion | None = None
                 ) -> str:
    """One line: the service's acknowledgement of an answer, or its rejection with the reason."""
    from services.learner.operator_client import describe_message

    what = describe_message(pref) if pref is not None else f"iteration {ack.iteration}"
    if ack.accepted and ack.duplicate:
        return f"ack: {what} was already applied (duplicate, nothing changed)"
    if ack.accepted:
        a_star = "" if ack.a_star is None else " a* = " + _fmt_action(ack.a_star)
        return f"ack: {what} accepted.{a_star}"
    err = ack.error
    if err is None:
        return f"rejected: {what} (no reason given)"
    return f"rejected: {what}: {err.field}: {err.problem}. Fix: {err.fix}"


def _fmt_action(action: Sequence[float]) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in action) + "]"


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


# ---- the model --------------------------------------------------------------------------------


@dataclass
class TelemetryStrip:
    """The last trial's telemetry, one point per batch: base pitch [rad], hip height [m], largest
    absolute actuated torque [N m]."""

    trial_id: str | None = None
    pitch_rad: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=STRIP_POINTS))
    hip_height_m: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=STRIP_POINTS))
    torque_nm: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=STRIP_POINTS))
    frames: int = 0

    def add(self, batch: TelemetryBatch, *, torso_length_m: float) -> None:
        """Append one batch (a new trial id restarts the strip)."""
        if batch.trial_id != self.trial_id:
            self.trial_id = batch.trial_id
            for d in (self.pitch_rad, self.hip_height_m, self.torque_nm):
                d.clear()
            self.frames = 0
        pitch = batch.q[:, 2]
        hip = batch.q[:, 1] - torso_length_m * np.cos(pitch)
        self.pitch_rad.append(float(np.mean(pitch)))
        self.hip_height_m.append(float(np.mean(hip)))
        self.torque_nm.append(float(np.max(np.abs(batch.u_nm))))
        self.frames += batch.n


@dataclass
class SlotRow:
    """One gait of the current iteration, as the console's table shows it."""

    slot: str
    action: str
    status: str
    certificate: str
    walked: str
    steps: str
    velocity_mps: str
    mcot: str
    tracking_rad: str
    impact_mps: str
    judge: bool
    reason: str


SLOT_COLUMNS = ("slot", "action", "status", "certificate", "walked", "steps", "v [m/s]",
                "MCOT", "track [rad]", "impact [m/s]")


def _certificate(slot: SlotState) -> str:
    """The certificate figures of a slot, when the state carries them (``certified``,
    ``certificate_failures`` on :class:`SlotState`); ``-`` otherwise."""
    certified = getattr(slot, "certified", None)
    if certified is None:
        return "-"
    if certified:
        return "passed"
    failures = getattr(slot, "certificate_failures", None) or []
    if not failures:
        return "FAILED"
    first = failures[0] if len(failures[0]) <= CERTIFICATE_CHARS else (
        failures[0][:CERTIFICATE_CHARS - 3] + "...")
    more = f" (+{len(failures) - 1})" if len(failures) > 1 else ""
    return f"FAILED: {first}{more}"


#: The longest certificate failure shown in the table (the table must fit 160 columns; the
#: whole list is in the record and the export).
CERTIFICATE_CHARS = 24


class ConsoleModel:
    """What the console knows; every ``on_*`` is called from zenoh's threads.

    Args:
        experiment_id: the experiment watched.
        robot_id: its robot.
        clock: wall clock [s since the epoch] of the feedback lines.
    """

    def __init__(self, experiment_id: str, robot_id: str, *,
                 clock: Callable[[], float] = time.time,
                 params: AmberParams | None = None) -> None:
        self.experiment_id = experiment_id
        self.robot_id = robot_id
        self.clock = clock
        self.torso_length_m = (params or AmberParams()).torso_length_m
        self.lock = threading.Lock()
        self.state: ExperimentState | None = None
        self.trial_states: collections.OrderedDict[str, TrialState] = collections.OrderedDict()
        self.summaries: collections.OrderedDict[str, TrialSummary] = collections.OrderedDict()
        self.robot_status: RobotStatus | None = None
        self.strip = TelemetryStrip()
        self.feedback: collections.deque[str] = collections.deque(maxlen=FEEDBACK_LINES)
        #: Names of the action parameters (the paper's space) and the one the arrow keys
        #: suggest on (``tab`` cycles).
        self.dimension_names: tuple[str, ...] = ActionSpace.paper_default().names
        self.dimension = 0
        #: Bumped by every change (the app redraws when it moved).
        self.version = 0

    def _keep(self, d: collections.OrderedDict[str, Any], key: str, value: Any) -> None:
        d[key] = value
        d.move_to_end(key)
        while len(d) > MAX_TRIALS_KEPT:
            d.popitem(last=False)

    @property
    def dimension_name(self) -> str:
        return self.dimension_names[self.dimension]

    def next_dimension(self) -> str:
        """Choose the next dimension for the suggestions (cycles); its name."""
        with self.lock:
            self.dimension = (self.dimension + 1) % len(self.dimension_names)
            self.version += 1
        return self.dimension_name

    def note(self, text: str) -> None:
        stamp = time.strftime("%H:%M:%S", time.localtime(self.clock()))
        with self.lock:
            self.feedback.append(f"{stamp} {text}")
            self.version += 1

    def on_state(self, state: ExperimentState) -> None:
        with self.lock:
            if self.state is None or state.t_unix_s >= self.state.t_unix_s:
                self.state = state
                self.version += 1

    def on_trial_state(self, msg: TrialState) -> None:
        with self.lock:
            self._keep(self.trial_states, msg.trial_id, msg)
            self.version += 1
        if msg.state == "aborted":
            self.note(f"robot: trial {msg.trial_id} aborted: {msg.reason}")

    def on_summary(self, msg: TrialSummary) -> None:
        with self.lock:
            self._keep(self.summaries, msg.trial_id, msg)
            self.version += 1

    def on_robot_status(self, msg: RobotStatus) -> None:
        with self.lock:
            self.robot_status = msg
            self.version += 1
        if msg.state == "estopped":
            self.note(f"robot: emergency-stopped ({msg.reason or 'no reason'})")

    def on_error(self, msg: ErrorReport) -> None:
        self.note(f"{msg.source} rejected a message on {msg.key_expr}: {msg.reason}")

    def on_telemetry(self, batch: TelemetryBatch) -> None:
        with self.lock:
            self.strip.add(batch, torso_length_m=self.torso_length_m)
            self.version += 1

    def running_trial(self) -> str | None:
        """The trial the bridge says is running (its last state is ``running``), if any."""
        with self.lock:
            if not self.trial_states:
                return None
            tid, last = next(reversed(self.trial_states.items()))
        return tid if last.state == "running" else None


def slot_rows(model: ConsoleModel) -> list[SlotRow]:
    """The current iteration's gaits with their trial summaries (from ``trial/summary`` when
    the console saw it, else the state's own figures)."""
    with model.lock:
        state = model.state
        summaries = dict(model.summaries)
    if state is None:
        return []
    rows = []
    for s in state.slots:
        summ = summaries.get(s.trial_id or "")
        walked = "-" if summ is None else ("yes" if summ.walked else f"no ({summ.outcome})")
        if summ is None and s.status in ("walked", "fell"):
            walked = "yes" if s.status == "walked" or getattr(s, "walked", None) else "no"
        rows.append(SlotRow(
            slot=s.slot, action=_fmt_action(s.action), status=s.status,
            certificate=_certificate(s), walked=walked,
            steps=str(summ.steps_taken if summ else s.steps_taken if s.steps_taken is not None
                      else "-"),
            velocity_mps=_fmt(summ.mean_forward_velocity_mps if summ
                              else s.mean_forward_velocity_mps, ".3f"),
            mcot=_fmt(summ.mcot if summ else s.mcot, ".3f"),
            tracking_rad=_fmt(summ.tracking_error_rms_rad if summ
                              else getattr(s, "tracking_error_rms_rad", None), ".4f"),
            impact_mps=_fmt(summ.peak_impact_velocity_mps if summ
                            else getattr(s, "peak_impact_velocity_mps", None), ".3f"),
            judge=s.slot in state.judge, reason=s.reason,
        ))
    return rows


def header_text(model: ConsoleModel) -> str:
    """The iteration, phase, prompt and ``a*`` in two lines."""
    with model.lock:
        state = model.state
        status = model.robot_status
    robot = f"robot {model.robot_id}" + ("" if status is None else f" {status.state}")
    if state is None:
        return (f"experiment {model.experiment_id}: waiting for its state ...  |  {robot}\n"
                "(is gaitpref experiment run up, on the same zenoh router?)")
    its = f"{state.iterations_done}" + (f"/{state.max_iterations}" if state.max_iterations
                                        else "")
    line1 = (f"experiment {state.experiment_id}  |  iteration {state.iteration}  |  phase "
             f"{state.phase}  |  told {its}  |  {robot}")
    if state.phase == "awaiting_preference" and state.judge:
        ask = f"JUDGE: {' vs '.join(state.judge)}: press {'/'.join(s.lower() for s in state.judge)}"
        ask += " to prefer, = for no preference"
    else:
        ask = state.message or "no answer needed now"
    a_star = "" if state.a_star is None else f"  |  a* {_fmt_action(state.a_star)}"
    return f"{line1}  |  suggest on {model.dimension_name} (tab)\n{ask}{a_star}"


def strip_caption(model: ConsoleModel, running: str | None) -> str:
    with model.lock:
        strip = model.strip
        tid, frames = strip.trial_id, strip.frames
        last = [d[-1] if d else None for d in (strip.pitch_rad, strip.hip_height_m,
                                                strip.torque_nm)]
    if tid is None:
        return "telemetry: no trial yet"
    when = "RUNNING" if running == tid else "last trial"
    return (f"telemetry {when} {tid} ({frames} frames): pitch {_fmt(last[0], '+.3f')} rad, "
            f"hip height {_fmt(last[1], '.3f')} m, |torque| max {_fmt(last[2], '.1f')} N m")


# ---- zenoh ------------------------------------------------------------------------------------


class ConsoleLink:
    """The console's zenoh entities on ``session``: the experiment client and the robot's
    subscriptions and ``estop`` publisher, all feeding ``model``.

    Args:
        session: an open zenoh session (owned by the caller).
        model: what the subscriptions update.
        operator: send preferences on ``preference/<operator>`` (None: the bare key).
    """

    def __init__(self, session: zenoh.Session, model: ConsoleModel, *,
                 operator: str | None = None) -> None:
        from services.learner.experiment_node import ExperimentClient

        self.session = session
        self.model = model
        self.operator = operator
        self.client = ExperimentClient(session, model.experiment_id, operator=operator)
        self._entities: list[Any] = []

    def start(self) -> ConsoleLink:
        from shared.transport import reliable_publisher

        self.client.start()
        self.client.on_state(self.model.on_state)
        rid = self.model.robot_id

        def json_sub(leaf: str, model_cls: Any, fn: Callable[[Any], None]) -> None:
            def handler(sample: Any) -> None:
                try:
                    msg = model_cls.model_validate_json(sample.payload.to_bytes())
                except ValueError:
                    return
                fn(msg)

            self._entities.append(self.session.declare_subscriber(keys.robot_key(rid, leaf),
                                                                  handler))

        json_sub(keys.TRIAL_STATE_LEAF, TrialState, self.model.on_trial_state)
        json_sub(keys.TRIAL_SUMMARY_LEAF, TrialSummary, self.model.on_summary)
        json_sub(keys.ROBOT_STATUS_LEAF, RobotStatus, self.model.on_robot_status)
        json_sub(keys.ERRORS_LEAF, ErrorReport, self.model.on_error)

        def on_telemetry(sample: Any) -> None:
            try:
                batch = decode_telemetry(sample.payload.to_bytes())
            except InputError:
                return
            self.model.on_telemetry(batch)

        self._entities.append(self.session.declare_subscriber(
            keys.robot_key(rid, keys.ROBOT_TELEMETRY_LEAF), on_telemetry))
        self._estop = reliable_publisher(self.session, keys.robot_key(rid, keys.ESTOP_LEAF),
                                         urgent=True)
        self._entities.append(self._estop)
        return self

    def close(self) -> None:
        from shared.transport import undeclare_all

        undeclare_all(self._entities)
        self.client.close()

    def __enter__(self) -> ConsoleLink:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def query_state(self, *, timeout_s: float = 5.0) -> ExperimentState | None:
        state = self.client.query_state(timeout_s=timeout_s)
        if state is not None:
            self.model.on_state(state)
        return state

    def estop(self, reason: str) -> str:
        """Publish an emergency stop; the key it went on."""
        from shared.schemas.bridge import TrialControl

        msg = TrialControl(command="estop", reason=reason, sent_at_unix_s=time.time())
        self._estop.put(msg.model_dump_json())
        return keys.robot_key(self.model.robot_id, keys.ESTOP_LEAF)

    def prefer(self, pref: Preference, *, timeout_s: float) -> PreferenceAck:
        return self.client.prefer(pref, timeout_s=timeout_s)

    def send(self, msg: Undo | Label | Suggestion, *, timeout_s: float) -> PreferenceAck:
        """Send an undo, a label or a suggestion on the preference key; its ack."""
        from services.learner.operator_client import send_message

        return send_message(self.client, msg, timeout_s=timeout_s)


# ---- the app ----------------------------------------------------------------------------------


def build_app(link: Any, *, operator: str = "", ack_timeout_s: float = 10.0,
              refresh_s: float = 0.2) -> Any:
    """The Textual app over ``link`` (a started :class:`ConsoleLink`)."""
    from rich.text import Text
    from textual.app import App, ComposeResult
    from textual.binding import Binding
    from textual.containers import Horizontal, Vertical
    from textual.widgets import DataTable, Footer, Sparkline, Static

    model: ConsoleModel = link.model

    class OperatorConsole(App[None]):
        """The operator's console (module docstring)."""

        TITLE = "gaitpref operate"
        CSS = """
        #header { height: 3; padding: 0 1; background: $boost; }
        #slots { height: auto; max-height: 16; }
        #reasons { height: auto; padding: 0 1; color: $text-muted; }
        #strip-caption { height: 1; padding: 0 1; }
        #strips { height: auto; }
        .strip { height: 1; margin: 0 0 1 0; }
        .strip-label { width: 18; padding: 0 1; }
        Sparkline { width: 1fr; }
        #help { display: none; border: round $accent; padding: 0 1; height: auto; }
        #help.shown { display: block; }
        #feedback { height: auto; min-height: 4; border: round $primary; padding: 0 1; }
        """
        BINDINGS: ClassVar[list[Any]] = [
            Binding(k.key, k.action, k.label, show=k.show, priority=k.priority) for k in KEYS
        ]

        def __init__(self) -> None:
            super().__init__()
            self._seen = -1

        def compose(self) -> ComposeResult:
            yield Static(header_text(model), id="header", markup=False)
            table: DataTable[str] = DataTable(id="slots", cursor_type="none",
                                              zebra_stripes=True)
            yield table
            yield Static("", id="reasons", markup=False)
            yield Static("telemetry: no trial yet", id="strip-caption", markup=False)
            with Vertical(id="strips"):
                for wid, label in (("pitch", "pitch [rad]"), ("hip", "hip height [m]"),
                                   ("torque", "|torque| [N m]")):
                    with Horizontal(classes="strip"):
                        yield Static(label, classes="strip-label", markup=False)
                        yield Sparkline([], id=f"spark-{wid}", summary_function=max)
            yield Static(help_text(), id="help", markup=False)
            yield Static("", id="feedback", markup=False)
            yield Footer()

        def on_mount(self) -> None:
            table = self.query_one("#slots", DataTable)
            table.add_columns(*(Text(c) for c in SLOT_COLUMNS))
            self.set_interval(refresh_s, self.redraw)
            self.run_worker(self._first_state, thread=True, exit_on_error=False)
            model.note(f"watching experiment {model.experiment_id} and robot {model.robot_id}"
                       + (f" as operator {operator}" if operator else "")
                       + "; press ? for help")

        def _first_state(self) -> None:
            if link.query_state(timeout_s=5.0) is None and model.state is None:
                model.note("no answer to the state query: is the experiment service running?")

        def redraw(self) -> None:
            if model.version == self._seen:
                return
            self._seen = model.version
            self.query_one("#header", Static).update(header_text(model))
            table = self.query_one("#slots", DataTable)
            table.clear()
            rows = slot_rows(model)
            for r in rows:
                mark = "*" if r.judge else " "
                table.add_row(*(Text(c) for c in (
                    f"{mark}{r.slot}", r.action, r.status, r.certificate, r.walked, r.steps,
                    r.velocity_mps, r.mcot, r.tracking_rad, r.impact_mps)))
            reasons = [f"{r.slot}: {r.reason}" for r in rows if r.reason]
            self.query_one("#reasons", Static).update("\n".join(reasons))
            running = model.running_trial()
            self.query_one("#strip-caption", Static).update(strip_caption(model, running))
            with model.lock:
                data = {"pitch": list(model.strip.pitch_rad),
                        "hip": list(model.strip.hip_height_m),
                        "torque": list(model.strip.torque_nm)}
                feedback = "\n".join(model.feedback)
            for wid, values in data.items():
                self.query_one(f"#spark-{wid}", Sparkline).data = values
            self.query_one("#feedback", Static).update(feedback)

        # ---- actions (one per key of KEYS) ----------------------------------------------
        def action_prefer(self, slot: str) -> None:
            self._answer(slot)

        def action_no_preference(self) -> None:
            self._answer(None)

        def _answer(self, winner: str | None) -> None:
            self._send(lambda: preference_for(model.state, winner, operator=operator))

        def action_undo(self) -> None:
            self._send(lambda: undo_for(model, operator=operator))

        def action_label(self, level: int) -> None:
            self._send(lambda: label_for(model, int(level), operator=operator))

        def action_suggest(self, direction: int) -> None:
            self._send(lambda: suggestion_for(model, int(direction), operator=operator))

        def action_next_dimension(self) -> None:
            model.note(f"suggestions now on {model.next_dimension()} (<- less, -> more)")
            self.redraw()

        def _send(self, build: Callable[[], Preference | Undo | Label | Suggestion]) -> None:
            """Build one message (a reason not to is shown instead), send it on the operator's
            key from a worker thread and show the service's answer."""
            from services.learner.operator_client import describe_message

            try:
                msg = build()
            except InputError as exc:
                model.note(f"not sent: {exc}")
                self.redraw()
                return
            model.note(f"sent: {describe_message(msg)}; waiting for the ack ...")
            self.redraw()

            def send() -> None:
                try:
                    ack = (link.prefer(msg, timeout_s=ack_timeout_s) if isinstance(msg, Preference)
                           else link.send(msg, timeout_s=ack_timeout_s))
                except ServiceUnavailableError as exc:
                    model.note(f"no ack: {exc}")
                    return
                model.note(describe_ack(ack, msg))

            self.run_worker(send, thread=True, exit_on_error=False)

        def action_estop(self) -> None:
            key = link.estop(reason="operator console" + (f" ({operator})" if operator else ""))
            model.note(f"EMERGENCY STOP sent on {key}")
            self.redraw()

        def action_help(self) -> None:
            self.query_one("#help", Static).toggle_class("shown")

    return OperatorConsole()


def run(*, settings: Any, experiment_id: str, robot_id: str, operator: str | None,
        screenshot: str | None = None) -> None:
    """Open the session and run the console until ``q``.

    Args:
        settings: the :class:`~shared.zenoh_settings.ZenohSettings` of the session.
        screenshot: on quitting, save an SVG of the last screen there (Textual's
            ``save_screenshot``).
    """
    from pathlib import Path

    from shared.transport import open_session

    model = ConsoleModel(experiment_id, robot_id)
    with open_session(settings) as session, \
            ConsoleLink(session, model, operator=operator) as link:
        app = build_app(link, operator=operator or "")
        if screenshot is not None:
            path = Path(screenshot)

            def save_on_quit() -> None:
                app.save_screenshot(filename=path.name, path=str(path.parent or "."))
                app.exit()

            app.action_quit = save_on_quit
        app.run()

