"""Recorded telemetry of an experiment's trials: a zenoh subscriber that keeps each trial's
frames, downsampled and bounded, in the experiment's Redis store.

The robot streams ``gaitpref/robots/<robot_id>/robot/telemetry`` at 1 kHz (binary
:class:`shared.schemas.bridge.TelemetryBatch`, published by the ``robot`` role; every
authenticated session may subscribe to it, :mod:`shared.zenoh_acl`). The experiment service
runs one :class:`TelemetryRecorder` on its own zenoh session
(:func:`services.learner.experiment_node.run`); it keeps the frames of *this* experiment's
trials (trial ids ``<experiment_id>-i<iteration>-<slot>-a<attempt>-<hex>``, see
:func:`is_experiment_trial`) and drops the rest.

Bounds (:class:`TrialDownsampler`): at most one frame per ``1 / rate_hz`` of the robot's clock
(100 Hz by default) plus the frame that ends the trial (a fall or its end), and at most
``max_frames`` per trial (6000 = 60 s at 100 Hz; an experiment trial of 10 steps is ~5 s, 500
frames, 44 kB). The event bits (step, fall, end) of dropped frames are carried to the next kept
frame, so every impact is still marked (at most one period late).

Redis layout (:mod:`shared.keys`, the record's prefix): ``gaitpref:experiment:<id>:telemetry``
= the set of recorded trial ids; ``...:telemetry:<trial_id>`` = a list of binary chunks, each
:func:`encode_recorded` of consecutive kept frames (read back by :func:`decode_recorded`). A
chunk is::

    header  struct "<4sHHI" (12 bytes): magic b"GPRT", version u16 1, columns u16 22, n u32
    body    float32[n, 22] little-endian, row-major, columns:
            t_s, q[7] (joint positions [m, rad], shared.robot_model.JOINT_NAMES order),
            v[7] (velocities [m/s, rad/s]), u_nm[4] (actuated torques [N m]), tau (phase),
            stance (0 right, 1 left), events (bits: 1 step, 2 fall, 4 end)

Recording is best effort and never holds up the experiment: the zenoh callback only decodes
and downsamples; a writer thread appends to Redis every ``flush_period_s``; a Redis error is
logged and counted (:attr:`TelemetryRecorder.write_errors`), the chunks dropped.
"""

from __future__ import annotations

import logging
import queue
import re
import struct
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from shared import keys
from shared.errors import GaitprefError, InputError
from shared.schemas.bridge import EVENT_END, EVENT_FALL, TelemetryBatch, decode_telemetry

if TYPE_CHECKING:
    import zenoh

    from services.learner.experiment_store import ExperimentStore

log = logging.getLogger("gaitpref.telemetry")

#: Default bounds of a recording: frames per second of the robot's clock, frames per trial.
DEFAULT_RATE_HZ = 100.0
DEFAULT_MAX_FRAMES = 6000

RECORDED_MAGIC = b"GPRT"
RECORDED_VERSION = 1
_HEADER = struct.Struct("<4sHHI")
#: Columns of a recorded frame: t, q (7), v (7), u (4), tau, stance, events.
RECORDED_COLUMNS = 1 + 7 + 7 + 4 + 1 + 1 + 1
#: Trials whose telemetry is remembered while they run (older ones are forgotten).
_MAX_OPEN_TRIALS = 16


@dataclass(frozen=True)
class RecordedTelemetry:
    """Downsampled frames of one trial.

    Attributes:
        trial_id: the trial.
        t_s: ``(n,)`` controller time since the trial's start [s].
        q: ``(n, 7)`` joint positions [m, rad] (``shared.robot_model.JOINT_NAMES`` order).
        v: ``(n, 7)`` joint velocities [m/s, rad/s].
        u_nm: ``(n, 4)`` actuated joint torques, q order [N m].
        tau: ``(n,)`` phase of the gait [-].
        stance: ``(n,)`` 0 = right leg in stance, 1 = left.
        events: ``(n,)`` bit flags (``shared.schemas.bridge.EVENT_*``), including those of the
            dropped frames since the previous kept one.
    """

    trial_id: str
    t_s: npt.NDArray[np.float64]
    q: npt.NDArray[np.float64]
    v: npt.NDArray[np.float64]
    u_nm: npt.NDArray[np.float64]
    tau: npt.NDArray[np.float64]
    stance: npt.NDArray[np.uint8]
    events: npt.NDArray[np.uint8]

    @property
    def n(self) -> int:
        return int(self.t_s.shape[0])

    def select(self, index: npt.NDArray[np.int64], *, events: npt.NDArray[np.uint8] | None = None
               ) -> RecordedTelemetry:
        """The frames ``index`` (``events`` replaces their event bits if given)."""
        return RecordedTelemetry(
            trial_id=self.trial_id, t_s=self.t_s[index], q=self.q[index], v=self.v[index],
            u_nm=self.u_nm[index], tau=self.tau[index], stance=self.stance[index],
            events=self.events[index] if events is None else events,
        )

    @classmethod
    def from_batch(cls, batch: TelemetryBatch) -> RecordedTelemetry:
        return cls(
            trial_id=batch.trial_id, t_s=np.asarray(batch.t_s, dtype=float),
            q=np.asarray(batch.q, dtype=float), v=np.asarray(batch.v, dtype=float),
            u_nm=np.asarray(batch.u_nm, dtype=float), tau=np.asarray(batch.tau, dtype=float),
            stance=np.asarray(batch.stance, dtype=np.uint8),
            events=np.asarray(batch.events, dtype=np.uint8),
        )

    @classmethod
    def concatenate(cls, trial_id: str, parts: list[RecordedTelemetry]) -> RecordedTelemetry:
        """One recording of ``parts`` in order (an empty one if there are none)."""
        if not parts:
            return cls(trial_id=trial_id, t_s=np.zeros(0), q=np.zeros((0, 7)),
                       v=np.zeros((0, 7)), u_nm=np.zeros((0, 4)), tau=np.zeros(0),
                       stance=np.zeros(0, np.uint8), events=np.zeros(0, np.uint8))
        return cls(
            trial_id=trial_id,
            t_s=np.concatenate([p.t_s for p in parts]),
            q=np.concatenate([p.q for p in parts]), v=np.concatenate([p.v for p in parts]),
            u_nm=np.concatenate([p.u_nm for p in parts]),
            tau=np.concatenate([p.tau for p in parts]),
            stance=np.concatenate([p.stance for p in parts]),
            events=np.concatenate([p.events for p in parts]),
        )


def encode_recorded(rec: RecordedTelemetry) -> bytes:
    """One chunk (module docstring) of the frames of ``rec``."""
    cols = np.column_stack([rec.t_s, rec.q, rec.v, rec.u_nm, rec.tau,
                            rec.stance.astype(float), rec.events.astype(float)])
    if cols.shape != (rec.n, RECORDED_COLUMNS):
        raise InputError("telemetry", f"frames of shape {cols.shape}",
                         f"give (n, {RECORDED_COLUMNS}) columns")
    body = np.ascontiguousarray(cols, dtype="<f4").tobytes()
    return _HEADER.pack(RECORDED_MAGIC, RECORDED_VERSION, RECORDED_COLUMNS, rec.n) + body


def decode_recorded(trial_id: str, chunks: list[bytes]) -> RecordedTelemetry:
    """The recording of ``trial_id`` from its stored chunks, oldest first.

    Raises:
        InputError: a chunk is not a version-1 recorded-telemetry chunk.
    """
    rows: list[npt.NDArray[np.float64]] = []
    for k, chunk in enumerate(chunks):
        if len(chunk) < _HEADER.size:
            raise InputError(f"telemetry[{k}]", f"{len(chunk)} bytes is shorter than a header",
                             "read chunks written by services.learner.telemetry_recorder")
        magic, version, ncol, n = _HEADER.unpack_from(chunk, 0)
        if (magic, version, ncol) != (RECORDED_MAGIC, RECORDED_VERSION, RECORDED_COLUMNS):
            raise InputError(f"telemetry[{k}]", f"header {magic!r} v{version} {ncol} columns "
                             f"is not {RECORDED_MAGIC!r} v{RECORDED_VERSION} "
                             f"{RECORDED_COLUMNS} columns", "upgrade the reader")
        if len(chunk) != _HEADER.size + 4 * n * ncol:
            raise InputError(f"telemetry[{k}]", f"{len(chunk)} bytes for {n} frames",
                             "store whole chunks")
        body = np.frombuffer(chunk, dtype="<f4", offset=_HEADER.size, count=n * ncol)
        rows.append(body.reshape(n, ncol).astype(float))
    m = np.concatenate(rows) if rows else np.zeros((0, RECORDED_COLUMNS))
    return RecordedTelemetry(
        trial_id=trial_id, t_s=m[:, 0], q=m[:, 1:8], v=m[:, 8:15], u_nm=m[:, 15:19],
        tau=m[:, 19], stance=np.rint(m[:, 20]).astype(np.uint8),
        events=np.rint(m[:, 21]).astype(np.uint8),
    )


class TrialDownsampler:
    """Keeps at most one frame per ``1 / rate_hz`` of the robot's clock, plus the frame that
    ends the trial (a fall or its end), and at most ``max_frames`` frames in all.

    Args:
        rate_hz: kept frames per second of the robot's clock.
        max_frames: cap of kept frames (past it, :attr:`truncated` is set and frames dropped).
    """

    def __init__(self, *, rate_hz: float = DEFAULT_RATE_HZ,
                 max_frames: int = DEFAULT_MAX_FRAMES) -> None:
        if not rate_hz > 0:
            raise InputError("rate_hz", f"is {rate_hz}", "pass a positive rate [Hz]")
        if max_frames < 1:
            raise InputError("max_frames", f"is {max_frames}", "pass at least 1")
        self.period_s = 1.0 / rate_hz
        self.max_frames = max_frames
        self.kept = 0
        self.seen = 0
        self.truncated = False
        self.ended = False
        self._next_t = -np.inf
        self._carry = 0

    def take(self, frames: RecordedTelemetry) -> RecordedTelemetry | None:
        """The frames of ``frames`` to keep (None if none), events of dropped ones carried."""
        keep: list[int] = []
        events: list[int] = []
        for i in range(frames.n):
            self.seen += 1
            ev = int(frames.events[i])
            self._carry |= ev
            final = bool(ev & (EVENT_END | EVENT_FALL))
            if final:
                self.ended = True
            # a microsecond of slack: float time stamps on a 1 ms grid (a 1 kHz robot)
            if float(frames.t_s[i]) < self._next_t - 1e-6 and not final:
                continue
            if self.kept >= self.max_frames:
                self.truncated = True
                continue
            keep.append(i)
            events.append(self._carry)
            self._carry = 0
            self.kept += 1
            self._next_t = float(frames.t_s[i]) + self.period_s
        if not keep:
            return None
        return frames.select(np.asarray(keep, dtype=np.int64),
                             events=np.asarray(events, dtype=np.uint8))


def trial_id_pattern(experiment_id: str) -> re.Pattern[str]:
    """The trial ids the experiment service gives ``experiment_id``'s trials
    (``<experiment_id>-i<iteration>-<slot>-a<attempt>-<hex>``,
    :meth:`services.learner.experiment.ExperimentService`)."""
    return re.compile(rf"^{re.escape(experiment_id)}-i\d+-[A-Z]-a\d+-[0-9a-f]+$")


def is_experiment_trial(experiment_id: str, trial_id: str) -> bool:
    """Whether ``trial_id`` is a trial of ``experiment_id`` (not of ``<experiment_id>-2``)."""
    return trial_id_pattern(experiment_id).match(trial_id) is not None


class TelemetryRecorder:
    """Records the telemetry of ``experiment_id``'s trials on robot ``robot_id`` into ``store``.

    Args:
        session: an open zenoh session (owned by the caller).
        store: the experiment store (its Redis client must return bytes).
        experiment_id: whose trials to keep.
        robot_id: whose telemetry to subscribe to.
        rate_hz, max_frames: bounds of each trial's recording (:class:`TrialDownsampler`).
        flush_period_s: longest time a kept frame waits before it is written [s].
    """

    def __init__(self, session: zenoh.Session, store: ExperimentStore, *, experiment_id: str,
                 robot_id: str, rate_hz: float = DEFAULT_RATE_HZ,
                 max_frames: int = DEFAULT_MAX_FRAMES, flush_period_s: float = 0.25) -> None:
        self.session = session
        self.store = store
        self.experiment_id = experiment_id
        self.key = keys.robot_key(robot_id, keys.ROBOT_TELEMETRY_LEAF)
        self.rate_hz = rate_hz
        self.max_frames = max_frames
        self.flush_period_s = flush_period_s
        self._pattern = trial_id_pattern(experiment_id)
        self._trials: OrderedDict[str, TrialDownsampler] = OrderedDict()
        self._queue: queue.Queue[tuple[str, bytes] | None] = queue.Queue()
        self._lock = threading.Lock()
        self._idle = threading.Condition(self._lock)
        self._pending = 0
        self._sub: Any = None
        self._writer = threading.Thread(target=self._write_loop, name="telemetry-recorder",
                                        daemon=True)
        #: Counters: frames kept, chunks written, malformed batches, Redis write failures.
        self.frames_recorded = 0
        self.chunks_written = 0
        self.malformed = 0
        self.write_errors = 0
        TrialDownsampler(rate_hz=rate_hz, max_frames=max_frames)  # bad bounds fail here

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self) -> TelemetryRecorder:
        self._writer.start()
        self._sub = self.session.declare_subscriber(self.key, self._on_batch)
        return self

    def close(self) -> None:
        """Stop listening, write what is queued, stop the writer."""
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # a closed session has undeclared it already
                log.debug("telemetry subscriber already undeclared", exc_info=True)
            self._sub = None
        if self._writer.is_alive():
            self._queue.put(None)
            self._writer.join(timeout=10.0)

    def __enter__(self) -> TelemetryRecorder:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def flush(self, *, timeout_s: float = 10.0) -> bool:
        """Wait until every kept frame so far is written (or failed); False on time-out."""
        with self._idle:
            return self._idle.wait_for(lambda: self._pending == 0, timeout=timeout_s)

    def truncated(self, trial_id: str) -> bool:
        """Whether the recording of ``trial_id`` (still remembered) hit its frame cap."""
        with self._lock:
            sampler = self._trials.get(trial_id)
            return sampler is not None and sampler.truncated

    # ---- zenoh callback (decode, filter, downsample: no I/O) -------------------------------
    def _on_batch(self, sample: zenoh.Sample) -> None:
        try:
            batch = decode_telemetry(sample.payload.to_bytes())
        except InputError:
            self.malformed += 1
            return
        except Exception:  # an unreadable sample is malformed too; never raise into zenoh
            self.malformed += 1
            return
        if self._pattern.match(batch.trial_id) is None:
            return
        with self._lock:
            sampler = self._trials.get(batch.trial_id)
            if sampler is None:
                sampler = TrialDownsampler(rate_hz=self.rate_hz, max_frames=self.max_frames)
                self._trials[batch.trial_id] = sampler
                while len(self._trials) > _MAX_OPEN_TRIALS:
                    self._trials.popitem(last=False)
            kept = sampler.take(RecordedTelemetry.from_batch(batch))
            if kept is None:
                return
            self.frames_recorded += kept.n
            self._pending += 1
        self._queue.put((batch.trial_id, encode_recorded(kept)))

    # ---- writer thread ---------------------------------------------------------------------
    def _write_loop(self) -> None:
        stopping = False
        while not stopping:
            item = self._queue.get()
            if item is None:
                stopping = True
                items: list[tuple[str, bytes]] = []
            else:
                items = [item]
                if self.flush_period_s > 0 and not stopping:
                    self._wait_for_more(items)
            # take whatever else is queued (also after the stop sentinel)
            while True:
                try:
                    more = self._queue.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    stopping = True
                else:
                    items.append(more)
            if items:
                self._write(items)

    def _wait_for_more(self, items: list[tuple[str, bytes]]) -> None:
        """Gather items for up to ``flush_period_s`` (one Redis round trip per period)."""
        deadline = time.monotonic() + self.flush_period_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                more = self._queue.get(timeout=left)
            except queue.Empty:
                return
            if more is None:
                self._queue.put(None)  # seen again by the loop
                return
            items.append(more)

    def _write(self, items: list[tuple[str, bytes]]) -> None:
        by_trial: dict[str, list[bytes]] = {}
        for tid, chunk in items:
            by_trial.setdefault(tid, []).append(chunk)
        try:
            self.store.append_telemetry(self.experiment_id, by_trial)
            self.chunks_written += len(items)
        except (GaitprefError, OSError) as exc:
            self.write_errors += 1
            log.warning("experiment %s: %d telemetry chunks not recorded: %s",
                        self.experiment_id, len(items), exc)
        except Exception:  # recording is best effort: a bug must not stop the writer
            self.write_errors += 1
            log.exception("experiment %s: telemetry not recorded", self.experiment_id)
        finally:
            with self._idle:
                self._pending -= len(items)
                self._idle.notify_all()


def load_recorded(store: ExperimentStore, experiment_id: str) -> dict[str, RecordedTelemetry]:
    """Every recorded trial of ``experiment_id`` in ``store``: trial id -> its recording.

    Raises:
        InputError: a stored chunk is malformed.
        ServiceUnavailableError: Redis unreachable.
    """
    return {tid: decode_recorded(tid, store.load_telemetry(experiment_id, tid))
            for tid in store.telemetry_trials(experiment_id)}
