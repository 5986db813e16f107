"""``gaitpref demo``: the whole product loop embedded on one machine, no pre-started services.

The composition root of the embedded system (every process started here is stopped here, by
pid, with :mod:`services.local.harness`):

* a ``redis-server`` subprocess on a free 127.0.0.1 port in the run folder (its data removed
  at the end): broker and result backend of the workers, the gait cache and the experiment
  store (with the recorded telemetry of every trial);
* one Celery optimizer worker subprocess with ``--workers`` pool processes (``OMP_NUM_THREADS=1``
  each; default :func:`default_workers`) on that Redis;
* in this process, each on its own zenoh session: the robot bridge (a zenoh router on a free
  loopback port, multicast scouting off), the simulated AMBER-3M controller (client), the
  experiment service (client) and a simulated operator (client) whose hidden utility over the
  action space answers each prompt with probit noise, over the same preference key any operator
  client uses.

The experiment pre-solves the next batch of every possible answer (``--no-presolve-next`` to
compare without). At the end it prints the figure that matters, answer -> next gait command
(median, p95: from the preference's arrival at the service to the next batch's first gait
command handed to the robot client), and ``--summary-json PATH`` writes :func:`demo_summary`.
It ends with the experiment's report (:mod:`services.learner.report`: the posterior, phase
portraits from the recorded telemetry, a* and the trials' figures per iteration, the failed
actions) written to ``--report DIR``, by default ``report/`` in its run folder (a new
``gaitpref-demo-*`` directory under the system's temporary directory, kept with the logs), and
prints where it is.

:class:`HiddenUtility` and :class:`SimulatedOperator` are reused by the end-to-end test and the
turnaround benchmark; :func:`demo` is the Typer command (:func:`register` adds it to an app).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import typer

from services.local.harness import EmbeddedRobot, RedisServer, WorkerProcess
from shared.action_space import ActionSpace
from shared.errors import ServiceUnavailableError
from shared.schemas.experiment import (
    ExperimentRecord,
    ExperimentState,
    Preference,
    PreferenceAck,
    PreferencePair,
)
from shared.schemas.gait import SolverOptions

FloatArray = npt.NDArray[np.float64]


class HiddenUtility:
    """A smooth unimodal utility over the action space, hidden from the learner.

    ``U(a) = exp(-0.5 |(n(a) - n(a0)) / w|^2)`` in normalized coordinates ``n`` (each range
    mapped to [0, 1]), optimum ``a0`` and widths ``w`` (>= 0.3 of each range) drawn from the
    seed. :meth:`normalized` is the benchmark's metric: ``(U(a) - min U) / (max U - min U)``
    over the grid.
    """

    def __init__(self, space: ActionSpace, *, random_seed: int = 0,
                 optimum: FloatArray | None = None) -> None:
        rng = np.random.default_rng(random_seed)
        self.space = space
        self.optimum = (np.asarray(optimum, dtype=float) if optimum is not None
                        else space.random_grid_actions(rng, 1)[0])
        self.widths = rng.uniform(0.3, 0.6, size=space.dim)
        grid_u = self(space.grid())
        self._lo, self._hi = float(np.min(grid_u)), float(np.max(grid_u))

    def __call__(self, actions: npt.ArrayLike) -> FloatArray:
        x = np.atleast_2d(np.asarray(actions, dtype=float))
        z = (self.space.normalized(x) - self.space.normalized(self.optimum[None, :])) / self.widths
        return np.asarray(np.exp(-0.5 * np.sum(z**2, axis=1)), dtype=float)

    def normalized(self, action: npt.ArrayLike) -> float:
        return float((self(action)[0] - self._lo) / (self._hi - self._lo))


class SimulatedOperator:
    """Answers every prompt of one experiment from a hidden utility, with probit noise.

    For each ``awaiting_preference`` state it compares the walking gaits pairwise:
    ``P(a > b) = Phi((U(a) - U(b)) / (sqrt(2) noise))``, and sends the pairs (or "no
    preference" when every difference is below ``tie_threshold``) as a :class:`Preference` on
    the experiment's preference key, like any client.

    Args:
        client: an open :class:`services.learner.experiment_node.ExperimentClient`.
        utility: the hidden utility.
        noise: probit noise [utility].
        random_seed: seed of the answers' noise.
        answer: optional override ``answer(state) -> Preference | None`` (None = skip).
        delay_s: time taken to judge, as a person would [s].
    """

    def __init__(self, client: Any, utility: HiddenUtility, *, noise: float = 0.02,
                 tie_threshold: float = 1e-4, random_seed: int = 0,
                 answer: Callable[[ExperimentState], Preference | None] | None = None,
                 delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.client = client
        self.utility = utility
        self.noise = noise
        self.tie_threshold = tie_threshold
        self.rng = np.random.default_rng(random_seed)
        self.answer_fn = answer
        self.answered: dict[int, Preference] = {}
        self.acks: list[PreferenceAck] = []
        self._queue: queue.Queue[ExperimentState | None] = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name="sim-operator", daemon=True)
        self.failures: list[str] = []

    def start(self) -> SimulatedOperator:
        self.client.on_state(self._queue.put)
        self._thread.start()
        return self

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=15)

    def __enter__(self) -> SimulatedOperator:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def judge(self, state: ExperimentState) -> Preference:
        """The noisy preference of this operator on the prompt ``state``."""
        actions = {s.slot: s.action for s in state.slots}
        u = {slot: float(self.utility(actions[slot])[0]) for slot in state.judge}
        pairs: list[PreferencePair] = []
        for i, a in enumerate(state.judge):
            for b in state.judge[i + 1:]:
                diff = u[a] - u[b]
                if abs(diff) < self.tie_threshold:
                    continue
                p = 0.5 * (1.0 + math.erf(diff / (2.0 * self.noise)))
                win, lose = (a, b) if self.rng.random() < p else (b, a)
                pairs.append(PreferencePair(winner=win, loser=lose))
        best = max(state.judge, key=lambda s: u[s])
        reason = "utilities " + ", ".join(f"{s}={u[s]:.3f}" for s in state.judge)
        if not pairs:
            return Preference(experiment_id=state.experiment_id, iteration=state.iteration,
                              no_preference=True, reason=reason, operator="simulated")
        return Preference(experiment_id=state.experiment_id, iteration=state.iteration,
                          pairs=pairs, reason=f"{reason}; best {best}", operator="simulated")

    def _loop(self) -> None:
        while True:
            state = self._queue.get()
            if state is None:
                return
            if state.phase != "awaiting_preference" or state.iteration in self.answered:
                continue
            if self.delay_s > 0:
                time.sleep(self.delay_s)
            pref = self.answer_fn(state) if self.answer_fn is not None else self.judge(state)
            if pref is None:
                continue
            self.answered[state.iteration] = pref
            try:
                self.acks.append(self.client.prefer(pref, timeout_s=30.0))
            except ServiceUnavailableError as exc:
                self.failures.append(str(exc))


@dataclass(frozen=True)
class DemoResult:
    record: ExperimentRecord
    utility: HiddenUtility
    #: :func:`demo_summary` of the run.
    summary: dict[str, Any] = dataclasses.field(default_factory=dict)
    #: The recorded telemetry of the experiment's trials (trial id -> recording).
    telemetry: dict[str, Any] = dataclasses.field(default_factory=dict)
    #: The report's ``index.html`` (None: no report written).
    report_index: Path | None = None


def _describe_iteration(record: ExperimentRecord, utility: HiddenUtility) -> str:
    it = record.iterations[-1]
    parts = [f"iteration {it.iteration}:"]
    for t in it.trials:
        if t.summary is not None:
            s = t.summary
            how = (f"walked {s.steps_taken} steps at {s.mean_forward_velocity_mps:.3f} m/s"
                   if s.walked else f"{s.outcome} after {s.steps_taken} steps")
        elif t.solve_status == "failed":
            how = f"solve failed ({t.solve_message[:40]})"
        else:
            how = t.not_run_reason or t.status
        src = "cache" if t.solve_cache_hit else f"{t.solve_wall_time_s or 0:.1f} s solve"
        parts.append(f"  {t.slot} {np.round(t.action, 3).tolist()} ({src}): {how}; "
                     f"U={utility.normalized(t.action):.3f}")
    if it.told is not None:
        if it.told.automatic:
            parts.append("  told automatically (fewer than two gaits walked)")
        elif it.preference is not None and it.preference.no_preference:
            parts.append("  operator: no preference")
        elif it.preference is not None:
            pairs = ", ".join(f"{p.winner} > {p.loser}" for p in it.preference.pairs)
            parts.append(f"  operator: {pairs}")
    if it.a_star is not None:
        parts.append(f"  a* = {np.round(it.a_star, 3).tolist()}  normalized U(a*) = "
                     f"{utility.normalized(it.a_star):.3f}")
    return "\n".join(parts)


#: Trial outcomes that ended a trial before it completed or fell (the watchdog, a stop).
ABORTED_OUTCOMES = frozenset({"watchdog", "stopped", "estopped"})


def default_workers(cpu_count: int | None = None, *, n_per_iteration: int = 2) -> int:
    """Optimizer worker processes of the demo: one per gait of a batch, at most one per core.

    A batch's gaits are solved in parallel (the first one reaches the robot while the other
    solves), and the pre-solves of the next batch keep every process busy while the operator
    judges; processes beyond the cores only time-slice the same CPU (every solve slower) and
    take it from the simulated robot, which must keep real time. 2 on a 2-core machine.
    """
    cores = cpu_count if cpu_count is not None else (os.cpu_count() or 1)
    return max(1, min(n_per_iteration, cores))


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def demo_summary(record: ExperimentRecord, utility: HiddenUtility, **extra: Any
                 ) -> dict[str, Any]:
    """The machine-readable summary of a demo run (``--summary-json``).

    Keys: ``turnaround_s`` (per answered iteration followed by a gait command: seconds from the
    answer's arrival to the next batch's first gait command), ``turnaround_p50_s``,
    ``turnaround_p95_s``, ``batch_ready_s`` (answer -> whole next batch solved, negative when
    it was ready before the answer), ``fully_presolved`` (per answer: the whole next batch was
    pre-solved before it) and ``fully_presolved_fraction``, ``a_star_utility`` (per told
    iteration, the hidden utility's normalized value of ``a*``), ``auto_told`` (iterations told
    without the operator), ``aborted_trials`` (trials ended by the watchdog or a stop),
    ``presolve_hits`` (gaits served by a pre-solve), ``iterations_done``, plus ``extra``.
    """
    turns = record.turnarounds()
    wait = [t.to_first_command_s for t in turns]
    full = [t.fully_presolved for t in turns]
    trials = [t for it in record.iterations for t in it.trials]
    return {
        "experiment_id": record.experiment_id,
        "iterations_done": record.iterations_done,
        "turnaround_s": wait,
        "turnaround_p50_s": _percentile(wait, 50),
        "turnaround_p95_s": _percentile(wait, 95),
        "batch_ready_s": [t.to_batch_ready_s for t in turns],
        "fully_presolved": full,
        "fully_presolved_fraction": (sum(full) / len(full)) if full else None,
        "a_star_utility": [utility.normalized(a) for a in record.a_star_history],
        "auto_told": sum(1 for it in record.iterations
                         if it.told is not None and it.told.automatic),
        "aborted_trials": sum(1 for t in trials
                              if t.summary is not None and t.summary.outcome in ABORTED_OUTCOMES),
        "presolve_hits": sum(it.presolve_hits for it in record.iterations),
        **extra,
    }


def run_demo(
    *,
    iterations: int = 3,
    random_seed: int = 0,
    trial_steps: int = 10,
    real_time_factor: float = 0.0,
    operator_delay_s: float = 0.0,
    presolve_next: bool = True,
    workers: int | None = None,
    solver_options: SolverOptions | None = None,
    allow_uncertified_by: str | None = None,
    summary_json: Path | None = None,
    echo: Callable[[str], None] = print,
    workdir: Path | None = None,
    report: Path | None = None,
    write_report: bool = True,
) -> DemoResult:
    """Run the embedded system for ``iterations`` iterations; return the stored record.

    Args:
        workers: optimizer worker processes (None: :func:`default_workers`).
        solver_options: the workers' solver options (None: their default, certified gaits).
        allow_uncertified_by: run uncertified gaits too, under this operator's override (only
            with cheap ``solver_options`` without the certificate, e.g. in tests).
        summary_json: write :func:`demo_summary` there.
        workdir: the run folder (logs, Redis data, the report); None = a new
            ``gaitpref-demo-*`` directory under the temporary directory, kept at the end (its
            Redis data removed).
        report: the report's directory (None: ``report/`` in the run folder).
        write_report: write the report at the end (False: only record the telemetry).

    Raises:
        ServiceUnavailableError: redis-server missing, or a piece did not start.
    """
    from services.learner.experiment_node import ExperimentClient
    from services.learner.experiment_node import run as run_service
    from services.learner.experiment_settings import ExperimentSettings
    from services.learner.experiment_store import ExperimentStore
    from services.learner.telemetry_recorder import load_recorded
    from services.optimizer_worker.settings import OptimizerClientSettings
    from shared.transport import open_session
    from shared.zenoh_settings import ZenohSettings

    space = ActionSpace.paper_default()
    utility = HiddenUtility(space, random_seed=random_seed + 1)
    experiment_id = f"demo-{random_seed}"
    n_workers = workers if workers is not None else default_workers()
    load_before = os.getloadavg()
    with ExitStack() as stack:
        tmp = workdir or Path(tempfile.mkdtemp(prefix="gaitpref-demo-"))
        if workdir is None:  # runs after the server stops: the run folder keeps logs and report
            stack.callback(shutil.rmtree, tmp / "redis", ignore_errors=True)
        (tmp / "redis").mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        rds = stack.enter_context(RedisServer(tmp / "redis"))
        echo(f"redis-server pid {rds.pid} on {rds.url}")
        worker = stack.enter_context(
            WorkerProcess(rds.url, log_path=tmp / "worker.log", name=f"demo-{os.getpid()}",
                          concurrency=n_workers, solver_options=solver_options))
        echo(f"optimizer worker pid {worker.pid} with {n_workers} processes "
             f"(log {tmp / 'worker.log'}), building their NLPs")
        robot = stack.enter_context(EmbeddedRobot.running(real_time_factor=real_time_factor))
        echo(f"robot bridge (zenoh router {robot.endpoint}) and simulated AMBER-3M up")
        worker.wait_ready()
        echo(f"worker ready after {time.monotonic() - t0:.1f} s")
        operator_zenoh = ZenohSettings.client([robot.endpoint])
        osess = stack.enter_context(open_session(operator_zenoh))
        client = stack.enter_context(ExperimentClient(osess, experiment_id))
        operator = stack.enter_context(SimulatedOperator(
            client, utility, random_seed=random_seed, delay_s=operator_delay_s))
        optimizer = OptimizerClientSettings(redis=rds.settings())
        if solver_options is not None:
            optimizer = optimizer.model_copy(update={"solver_options": solver_options})
        settings = ExperimentSettings(
            experiment_id=experiment_id, redis=rds.settings(), optimizer=optimizer,
            zenoh=operator_zenoh, robot_id=robot.robot_id, random_seed=random_seed,
            trial_steps=trial_steps, max_iterations=iterations, presolve_next=presolve_next,
            allow_uncertified_gaits=allow_uncertified_by is not None,
            uncertified_override_by=allow_uncertified_by,
        )
        echo(f"hidden utility optimum {np.round(utility.optimum, 3).tolist()}; "
             f"experiment {experiment_id}, {iterations} iterations")

        def on_event(event: str, record: ExperimentRecord) -> None:
            if event == "told":
                echo(_describe_iteration(record, utility))
            elif event == "awaiting":
                echo(f"iteration {record.iterations[-1].iteration}: awaiting the operator")

        record = run_service(settings=settings, on_event=on_event)
        if operator.failures:
            echo(f"operator errors: {operator.failures}")
        store = ExperimentStore.from_url(rds.url)
        stored = store.load(experiment_id) or record
        telemetry = load_recorded(store, experiment_id)
        elapsed = time.monotonic() - t0
        summary = demo_summary(
            stored, utility, random_seed=random_seed, workers=n_workers,
            presolve_next=presolve_next, real_time_factor=real_time_factor,
            operator_delay_s=operator_delay_s, trial_steps=trial_steps, elapsed_s=elapsed,
            cpu_count=os.cpu_count(), load_average_before=list(load_before),
            load_average_after=list(os.getloadavg()),
        )
        waits = summary["turnaround_s"]
        if waits:
            full = summary["fully_presolved_fraction"]
            echo(f"answer -> next gait command: median {summary['turnaround_p50_s']:.2f} s, "
                 f"p95 {summary['turnaround_p95_s']:.2f} s over {len(waits)} answers "
                 f"({'pre-solve on' if presolve_next else 'pre-solve off'}; next batch fully "
                 f"pre-solved {full:.0%} of the time, {summary['presolve_hits']} gaits "
                 "from pre-solves)")
        echo(f"done in {elapsed:.1f} s: {stored.iterations_done} iterations "
             f"({summary['auto_told']} told automatically, {summary['aborted_trials']} trials "
             f"aborted), a* utility {[round(u, 3) for u in summary['a_star_utility']]}")
        if summary_json is not None:
            summary_json.parent.mkdir(parents=True, exist_ok=True)
            summary_json.write_text(json.dumps(summary, indent=2) + "\n")
            echo(f"summary written to {summary_json}")
        index = None
        if write_report:
            from services.learner.report import write_report as write_report_files

            out = report if report is not None else tmp / "report"
            files = write_report_files(stored, out, telemetry=telemetry)
            index = files.index
            echo(f"report written to {index} ({len(files.figures)} figures, telemetry of "
                 f"{len(telemetry)} trials)")
        return DemoResult(record=stored, utility=utility, summary=summary, telemetry=telemetry,
                          report_index=index)
    raise AssertionError("unreachable")  # pragma: no cover


def demo(
    iterations: Annotated[int, typer.Option("--iterations", min=1)] = 3,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    trial_steps: Annotated[int, typer.Option("--trial-steps", min=1)] = 10,
    real_time_factor: Annotated[
        float, typer.Option("--real-time-factor", min=0.0, help="0 = as fast as possible")
    ] = 0.0,
    operator_delay_s: Annotated[
        float, typer.Option("--operator-delay-s", min=0.0, help="time the operator judges [s]")
    ] = 0.0,
    presolve_next: Annotated[
        bool, typer.Option("--presolve-next/--no-presolve-next",
                           help="pre-solve the next batch of every possible answer")
    ] = True,
    workers: Annotated[
        int | None, typer.Option(
            "--workers", min=1,
            help="optimizer worker processes (default: one per gait of a batch, at most one "
                 "per core)")
    ] = None,
    summary_json: Annotated[
        Path | None, typer.Option("--summary-json", help="write a JSON summary of the run")
    ] = None,
    report: Annotated[
        Path | None, typer.Option(
            "--report", help="write the experiment's report (PNGs and index.html) there "
                             "(default: report/ in the run folder)")
    ] = None,
) -> None:
    """Run the whole loop embedded: redis-server, workers, bridge, robot, operator."""
    logging.basicConfig(level=logging.WARNING)
    run_demo(iterations=iterations, random_seed=seed, trial_steps=trial_steps,
             real_time_factor=real_time_factor, operator_delay_s=operator_delay_s,
             presolve_next=presolve_next, workers=workers, summary_json=summary_json,
             report=report, echo=typer.echo)


def register(app: typer.Typer) -> None:
    """Add ``gaitpref demo`` to ``app``."""
    app.command("demo")(demo)
